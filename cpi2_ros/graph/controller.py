r"""The impedance controller as a plain state machine: no ROS, plain numbers in and out.

:class:`ControllerMachine` admits a rollout's policy (its run token and check value, then
:func:`~cpi2_ros.core.validation.validate_policy` against the bounds), builds the core policy and
its schedules :math:`K_t, x_{t,d}, \\dot x_{t,d}`, and answers each state of that rollout with
eq. (1),

.. math::
    \\ddot x_{t,d} = K_t(x_{t,d} - x_t) + \\kappa^V(\\dot x_{t,d} - \\dot x_t),

the core's law (:func:`~cpi2_ros.core.laws.laws`) between
:func:`~cpi2_ros.core.validation.validate_state` and
:func:`~cpi2_ros.core.validation.validate_command` (fused into one call generated from the law,
:func:`~cpi2_ros.core.validation.checked_laws`).  A policy that arrives while a rollout runs
is kept and takes over with its rollout's first state (the learner hands a worker its next
rollout early); a refused one leaves the last good one in place.

:meth:`ControllerMachine.state` returns the command of a state directly (the per-step path);
every other outcome is an event in :attr:`ControllerMachine.events`:

- ``("reject", category, reason)``: an input refused;
- ``("command", stamp_ns, a, row)``: a command for a state that came before its policy
  (``row``: :math:`K_t` row-major, :math:`x_{t,d}`, :math:`\\dot x_{t,d}`);
- ``("resend", stamp_ns, a)``: the simulator sent its state again: the same command again.
"""

from __future__ import annotations

import dataclasses
from typing import Mapping

import numpy as np

from ..core.policies import PolicyCache
from ..core.validation import Bounds, ValidationError, checked_laws
from .protocol import NS
from .rollout_guard import admit_policy

MAX_STAMP_NS = 2**31 * NS  # the largest sim time a state may carry
NO_STATE = (None, None, None, 0, 0)  # no state is expected next: the full check decides


@dataclasses.dataclass(frozen=True)
class Schedule:
    r"""One admitted rollout's schedules, one row per step.

    A row holds :math:`K_t` (row-major), :math:`x_{t,d}`, :math:`\dot x_{t,d}`; with them
    :math:`\kappa^V`, the rollout's length, step [ns] and largest stiffness [N/m].
    """

    rollout_id: int
    rows: list
    kappa: float
    n_steps: int
    dt_ns: int
    stiffness: float


class ControllerMachine:
    """The controller of one worker.

    Parameters
    ----------
    n_dof : int
        :math:`D`: policies of another dimension are refused.
    bounds : Bounds
        ``max_stiffness`` (policies), ``max_position``, ``max_velocity`` (states),
        ``max_acceleration`` (commands); replaced at run time with :meth:`set_bounds`.
    token : int
        The run token policies must carry (0: any).
    """

    def __init__(self, n_dof: int = 2, bounds: Bounds = Bounds(), token: int = 0):
        self.D, self.bounds, self.token = n_dof, bounds, int(token)
        self._command = checked_laws(n_dof)[0]  # eq. (1) between the validators, fused
        self._policies = PolicyCache(n_dof)
        self.rollout_id = -1
        self.schedule: Schedule | None = None
        self.upcoming: dict[int, Schedule] = {}  # later rollouts, handed over early
        self.next_step = 0
        self.last_stamp = -1  # of the last command
        self.last_command: tuple = ()
        self.row: list = []  # the schedule row of the last command
        self._expect = NO_STATE  # (r, s, t) of the state the last command leads to, step, stamp
        self.pending: tuple | None = None  # (rollout_id, state) that came before its policy
        self.events: list[tuple] = []

    def drain(self) -> list[tuple]:
        """Return the events so far, oldest first, and empty the list."""
        out, self.events = self.events, []
        return out

    def set_bounds(self, **changes) -> None:
        """Change bounds: for the next policy, state and command."""
        self.bounds = dataclasses.replace(self.bounds, **changes)

    def held_stiffness(self) -> float:
        """Return the largest stiffness of the policies held, running or handed over (0: none)."""
        running = self.schedule is not None and self.next_step < self.schedule.n_steps
        held = [self.schedule] if running else []
        return max((s.stiffness for s in held + list(self.upcoming.values())), default=0.0)

    # ------------------------------------------------------------------ policies
    def policy(self, kind: str, fields: Mapping[str, np.ndarray]) -> list[tuple]:
        """Take a decoded policy record (with its ``token`` and ``check`` fields)."""
        try:
            checked = self._checked(kind, fields)
        except ValidationError as exc:
            self.events.append(("reject", exc.category, str(exc)))
            return self.drain()
        rid = checked["rollout_id"]
        if rid <= self.rollout_id:
            self.events.append(
                (
                    "reject",
                    "policy_stale",
                    f"policy for rollout {rid} is not newer than rollout {self.rollout_id}",
                )
            )
            return self.drain()
        entry = self._schedule(kind, checked)
        if self.schedule is None or (self.pending and self.pending[0] == rid):
            self._activate(entry)
        else:  # a later rollout, handed over early: it takes over with its first state
            self.upcoming[rid] = entry
            while len(self.upcoming) > 4:  # a worker restarted under us: keep the newest
                del self.upcoming[min(self.upcoming)]
        return self.drain()

    def _checked(self, kind: str, fields: Mapping[str, np.ndarray]) -> dict:
        return admit_policy(self.token, kind, fields, self.bounds, self.D)

    def _schedule(self, kind: str, checked: dict) -> Schedule:
        """Compute the core policy's schedules of an admitted policy, one row per step."""
        st = checked["structure"]
        policy = self._policies.get(kind, st)
        sch = policy.schedules(policy.join(checked["params"]))
        n, D = policy.basis.n_steps, self.D
        # One list of floats per step: the per-step path unpacks a row into the law's arguments.
        rows = np.concatenate([sch.K[0].reshape(n, D * D), sch.x_ref[0], sch.v_ref[0]], 1)
        return Schedule(
            checked["rollout_id"],
            rows.tolist(),
            float(policy.kappa),
            n,
            int(round(st["dt"] * NS)),
            checked["stiffness"],
        )

    def _activate(self, entry: Schedule) -> None:
        self.rollout_id, self.schedule = entry.rollout_id, entry
        self.next_step = 0
        self._expect = NO_STATE
        self.upcoming = {r: e for r, e in self.upcoming.items() if r > self.rollout_id}
        pending, self.pending = self.pending, None
        if pending is not None and pending[0] == self.rollout_id:
            a = self.state(*pending[1])
            if a is not None:
                self.events.append(("command", self.last_stamp, a, self.row))

    # ------------------------------------------------------------------ states
    def state(self, r: float, s: float, t: float, xv) -> tuple | None:
        r"""Answer a state: rollout id, step, time [s] and :math:`x_t, \dot x_t` (``xv``).

        Returns the command :math:`\\ddot x_{t,d}` (stamped :attr:`last_stamp`, from schedule row
        :attr:`row`), or None with the outcome in :attr:`events`.
        """
        e = self._expect
        if r == e[0] and s == e[1] and t == e[2]:
            # The very state the last command leads to: its ids, order and time were checked when
            # that command went out (NaN compares unequal and takes the full path).
            step, stamp = e[3], e[4]
        else:
            got = self._admit(r, s, t, xv)
            if got is None:
                return None
            step, stamp = got
        sch = self.schedule
        row = sch.rows[step]
        try:
            a = self._command(*row, sch.kappa, *xv, self.bounds)
        except ValidationError as exc:
            self.events.append(
                ("reject", exc.category, f"rollout {self.rollout_id} step {step}: {exc}")
            )
            return None
        nxt = step + 1
        self.next_step, self.last_stamp, self.last_command, self.row = nxt, stamp, a, row
        t_next = stamp + sch.dt_ns
        self._expect = (
            (r, s + 1.0, t_next / NS, nxt, t_next)
            if nxt < sch.n_steps and t_next < MAX_STAMP_NS
            else NO_STATE
        )
        return a

    def _reject(self, category: str, reason: str) -> None:
        self.events.append(("reject", category, reason))

    def _admit(self, r: float, s: float, t: float, xv) -> tuple[int, int] | None:
        """Return ``(step, stamp_ns)`` of a state to answer, or None (the full check)."""
        # chained comparisons: NaN and inf fail them (and int() would raise on them)
        if (
            not (-(2.0**53) < r < 2.0**53 and 0.0 <= s < 2.0**31 and 0.0 <= t < 2.0**31)
            or (rid := int(r)) != r
            or (step := int(s)) != s
        ):
            self._reject(
                "state_layout",
                f"state ids/time must be finite integers / seconds, got {[r, s, t]}",
            )
            return None
        stamp = int(round(t * NS))
        if (rid != self.rollout_id or self.schedule is None) and not self._move_on(
            rid, step, stamp, (r, s, t, xv)
        ):
            return None
        n = self.schedule.n_steps
        if step != self.next_step or step >= n:
            if step == self.next_step - 1 and stamp == self.last_stamp:
                # the simulator sent the state again: our command was lost, or is late
                self.events.append(("resend", self.last_stamp, self.last_command))
                return None
            self._reject(
                "state_order",
                f"rollout {rid}: state step {step}, expected {self.next_step} (< {n})",
            )
            return None
        # Sim time advances by exactly dt per step, and never goes back between rollouts.
        if (step > 0 and stamp != self.last_stamp + self.schedule.dt_ns) or (
            step == 0 and stamp <= self.last_stamp
        ):
            self._reject(
                "state_time",
                f"rollout {rid} step {step}: stamp {stamp} ns does not follow "
                f"{self.last_stamp} ns",
            )
            return None
        return step, stamp

    def _move_on(self, rid: int, step: int, stamp: int, state: tuple) -> bool:
        """Tell whether a state of another rollout moves the controller on to that rollout."""
        if rid < self.rollout_id:
            self._reject("state_stale", f"state of old rollout {rid} (current {self.rollout_id})")
            return False
        # Only a rollout's first state, later than any answered, moves the controller on: a copy
        # of an earlier state with its rollout id changed (a corrupted or replayed message) must
        # not make it drop the rollout that runs.
        if step != 0 or stamp <= self.last_stamp:
            self._reject(
                "state_order",
                f"state step {step} of rollout {rid} at {state[2]} s cannot begin it "
                f"(current {self.rollout_id}, last stamp {self.last_stamp} ns)",
            )
            return False
        if rid in self.upcoming:  # the simulator moved on to a rollout handed over early
            self._activate(self.upcoming[rid])
            return True
        self.pending = (rid, state)  # its policy is still on the way
        return False
