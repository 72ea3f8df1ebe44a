r"""The simulator's lockstep plant as a plain state machine: no ROS, plain numbers in and out.

:class:`SimulatorMachine` owns the point mass's state :math:`x_t, \\dot x_t` and sim time (integer
nanoseconds).  A ``rollout/start`` record resets the plant to its start state and yields state 0
(with ``queue = 1`` while a rollout runs it waits for that one to end); a start acts only if
:class:`~cpi2_ros.graph.rollout_guard.StartGate` lets it.  Every command stamped with the current
state's time advances one step with the core's laws (:func:`~cpi2_ros.core.laws.laws`: the force
field :math:`F(x)`, then the semi-implicit Euler step), between
:func:`~cpi2_ros.core.validation.validate_command` and
:func:`~cpi2_ros.core.validation.validate_state` (fused into one call generated from the law,
:func:`~cpi2_ros.core.validation.checked_laws`): a bad command never reaches the plant, a bad
state never leaves it.  After step ``n_steps - 1`` the rollout is done.  Sim time runs on across
rollouts: one ``dt`` per step, one more at each start.

What a call leads to comes back as plain tuples (:meth:`SimulatorMachine.command` returns the next
state of a running rollout directly, the per-step path); every other outcome is an event in
:attr:`SimulatorMachine.events`, in the order a node publishes them:

- ``("reject", category, reason)``: an input refused (a diagnostics counter and its reason);
- ``("state", rollout_id, step, t_ns, xv)``: a state to send (``xv``: :math:`x, \\dot x`);
- ``("clock", t_ns)``: sim time moved on;
- ``("done", rollout_id, status, xv, rows, n_steps)``: a rollout of ``n_steps`` ended with
  ``status`` (see :mod:`~cpi2_ros.graph.protocol`); ``rows`` is the flat list of the steps it
  ran, each :math:`t, x_t, \\dot x_t, \\ddot x_{t,d}`.
"""

from __future__ import annotations

import dataclasses
from typing import Sequence

from ..core.dynamics import PointMass
from ..core.validation import Bounds, ValidationError, checked_laws
from .protocol import DONE_ABORTED, DONE_INVALID_COMMAND, DONE_INVALID_STATE, DONE_OK, NS
from .rollout_guard import StartGate


class SimulatorMachine:
    """The plant of one worker in lockstep with its controller.

    Parameters
    ----------
    plant : PointMass
        Mass, damping, ``dt`` and the force field; :math:`D` is that of ``x0``.
    x0, v0 : sequence of float
        The start state every rollout is reset to.
    bounds : Bounds
        ``max_position``, ``max_velocity`` (states), ``max_acceleration`` (commands) and
        ``max_steps`` (starts); replaced at run time with :meth:`set_bounds`.
    token : int
        The run token starts must carry (0: any).
    """

    def __init__(self, plant: PointMass, x0, v0, bounds: Bounds = Bounds(), token: int = 0):
        self.D = len(x0)
        self._step = checked_laws(self.D)[1]  # the law between the validators, fused
        self.bounds = bounds
        self._gate = StartGate(token)
        self.set_plant(plant)
        self.set_start(x0, v0)
        self.t_ns = 0
        self.active = False
        self.rollout_id, self.n_steps, self.step = -1, 0, 0
        self.xv: tuple = (*self.x0, *self.v0)
        self.rows: list[float] = []
        self.queued: tuple | None = None  # (rollout_id, n_steps, t_floor_ns) waiting for this one
        self.stalled = False  # the current state went unanswered and was sent again
        self.resends = 0
        self._watched = (-1, -1)
        self.events: list[tuple] = []

    # ------------------------------------------------------------------ configuration
    def set_plant(self, plant: PointMass) -> None:
        """Use ``plant`` from the next step on (a node refuses this during a rollout)."""
        if plant.field is not None and plant.field.n_dof != self.D:
            raise ValueError(
                f"the force field is {plant.field.n_dof}-dimensional, the plant {self.D}"
            )
        self.plant = plant
        self._mdt = (plant.mass, plant.damping, plant.dt)
        self._field = None if plant.field is None else plant.field.params
        self.dt_ns = int(round(plant.dt * NS))

    def set_start(self, x0: Sequence[float], v0: Sequence[float]) -> None:
        """Reset later rollouts to ``x0, v0`` (each of :math:`D` numbers)."""
        if len(x0) != self.D or len(v0) != self.D:
            raise ValueError(f"x0 and v0 must hold D = {self.D} numbers each")
        self.x0, self.v0 = tuple(map(float, x0)), tuple(map(float, v0))

    def set_bounds(self, **changes) -> None:
        """Change bounds: states and commands are checked against them from the next step on."""
        self.bounds = dataclasses.replace(self.bounds, **changes)

    def held_steps(self) -> int:
        """Return the longest rollout held (running or queued), 0 when idle."""
        held = [self.n_steps] if self.active else []
        return max(held + ([self.queued[1]] if self.queued else []), default=0)

    # ------------------------------------------------------------------ inputs
    def drain(self) -> list[tuple]:
        """Return the events so far, oldest first, and empty the list."""
        out, self.events = self.events, []
        return out

    def start(self, d: Sequence[int]) -> list[tuple]:
        """Take a ``rollout/start``: ``[rollout_id, n_steps, t_floor_ns, token, queue, check]``."""
        held = ((self.rollout_id,) if self.active else ()) + (
            (self.queued[0],) if self.queued else ()
        )
        refused = self._gate.judge(d, held, stalled=self.stalled)
        if refused is None:
            refused = self._start_range(d)
        if refused is not None:
            self.events.append(("reject", *refused))
            return self.drain()
        rid, n, floor = int(d[0]), int(d[1]), int(d[2])
        if d[4] == 1 and self.active:
            self.queued = (rid, n, floor)  # begins the moment the running rollout ends
            return self.drain()
        self.queued = None
        if self.active:
            self._finish(DONE_ABORTED)
        self._begin(rid, n, floor)
        return self.drain()

    def _start_range(self, d: Sequence[int]) -> tuple[str, str] | None:
        if not 1 <= d[1] <= self.bounds.max_steps:
            return (
                "start_range",
                f"rollout/start n_steps {d[1]} outside [1, {self.bounds.max_steps}]",
            )
        if d[2] >= 2**62:
            return "start_range", f"rollout/start time floor {d[2]} ns out of range"
        return None

    def command(self, stamp_ns: int, a: Sequence[float]) -> tuple | None:
        r"""Apply a commanded acceleration :math:`\ddot x_{t,d}` stamped ``stamp_ns``.

        Returns the next state ``xv`` while the rollout goes on (it is step :attr:`step` at
        :attr:`t_ns`), else None with the outcome in :attr:`events`.
        """
        t = self.t_ns
        if stamp_ns != t or not self.active:
            self.events.append(
                (
                    "reject",
                    "command_stale",
                    f"command stamped {stamp_ns} ns does not answer the current state "
                    f"({t} ns, {'active' if self.active else 'idle'})",
                )
            )
            return None
        xv = self.xv
        try:
            y = self._step(*self._mdt, *xv, *a, self.bounds, self._field)
        except ValidationError as exc:
            self.events.append(
                ("reject", exc.category, f"rollout {self.rollout_id} step {self.step}: {exc}")
            )
            self._finish(
                DONE_INVALID_COMMAND if exc.category.startswith("command") else DONE_INVALID_STATE
            )
            return None
        self.rows.extend((t / NS, *xv, *a))
        self.xv, self.stalled = y, False
        self.step += 1
        self.t_ns = t + self.dt_ns
        if self.step < self.n_steps:
            return y
        self.events.append(("clock", self.t_ns))  # before the report: a queued start follows it
        self._finish(DONE_OK)
        return None

    def tick(self) -> bool:
        """Count a resend period; True if the current state went unanswered for two of them.

        The node then sends it again, and the controller answers it again.
        """
        now = (self.rollout_id, self.step) if self.active else (-1, -1)
        if now != self._watched or not self.active:
            self._watched = now
            return False
        self._watched = (-1, -1)  # the next resend comes two ticks later
        self.resends += 1
        self.stalled = True
        return True

    def current_state(self) -> tuple:
        """Return ``(rollout_id, step, t_ns, xv)`` of the state waiting for its command."""
        return self.rollout_id, self.step, self.t_ns, self.xv

    # ------------------------------------------------------------------ transitions
    def _begin(self, rid: int, n: int, floor: int) -> None:
        self.t_ns = max(self.t_ns, floor)  # a restarted simulator resumes where the run left off
        self.rollout_id, self.n_steps, self.step = rid, n, 0
        self.stalled = False
        self.xv = (*self.x0, *self.v0)
        self.rows = []
        self.t_ns += self.dt_ns
        self.active = True
        self.events.append(("clock", self.t_ns))
        self.events.append(("state", rid, 0, self.t_ns, self.xv))

    def _finish(self, status: int) -> None:
        self.active = False
        self.events.append(("done", self.rollout_id, status, self.xv, self.rows, self.n_steps))
        queued, self.queued = self.queued, None
        if queued is not None and status != DONE_ABORTED:
            self._begin(*queued)
