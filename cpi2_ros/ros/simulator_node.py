"""``simulator_node``: the 2D point mass, integrated in lockstep, owning ``/clock``.

Protocol per rollout: ``rollout/start`` [rollout_id, n_steps, t_floor_ns, token, queue, check] resets the plant to
its start state and publishes state 0 (with queue = 1 while a rollout runs, it waits for that one to end: the
learner hands over the next rollout early, and no round trip separates the two).  A start acts only if its check
value holds and its rollout id is above every one the simulator holds (:class:`~cpi2_ros.ros.rollout_guard.StartGate`):
a corrupted or replayed start aborts nothing.  Every ``command`` whose stamp equals the current state's stamp
advances one step with the core's :func:`~cpi2_ros.core.dynamics.point_mass_step_xy` (through
:func:`~cpi2_ros.core.validation.checked_point_mass_step`) and publishes the next state; after
step n_steps - 1 it publishes ``rollout/done``: the status, the final state and the whole
trajectory (each step's state and the command it applied; see :func:`msg_helpers.make_done_msg`),
so that nobody else needs to listen to the per-step topics.
Sim time runs on across rollouts (one ``dt`` per step, one more at each start); ``/clock`` is
published at each new time while anyone subscribes to it.
"""

from __future__ import annotations

import sys

import numpy as np
from rclpy.clock import Clock as RosClock
from rclpy.clock import ClockType
from rclpy.node import Node
from rosgraph_msgs.msg import Clock
from std_msgs.msg import Float64MultiArray, UInt64MultiArray

from geometry_msgs.msg import AccelStamped
from msg_helpers import MessageError
from msg_helpers.raw import (
    DoneDecoder,
    clock_decoder,
    command_decoder,
    start_decoder,
    state_decoder,
)

from ..core.dynamics import ForceField, PointMass
from ..core.validation import Bounds, ValidationError, checked_point_mass_step
from ..graph.protocol import (
    CLOCK,
    COMMAND,
    DONE_ABORTED,
    DONE_INVALID_COMMAND,
    DONE_INVALID_STATE,
    DONE_OK,
    NS,
    ROLLOUT_DONE,
    ROLLOUT_START,
    STATE,
)
from .diagnostics import Diagnostics
from .params import StartupError, declare, declare_step_reliability, reject_changes_while
from .qos import CLOCK_QOS, EVENT_QOS, STEP_QOS, step_qos
from ..graph.rollout_guard import StartGate
from .spin import run_node
from .watch import watched_publisher

# The force field's parameters: name (field_<name>), default (no force), description
FIELD_PARAMETERS = (
    ("start", [0.0, 0.0], "the axis runs from here [m]"),
    ("end", [1.0, 1.0], "towards here [m]"),
    ("divergence", 0.0, "outward force per metre off the axis [N/m]"),
    ("width", 0.05, "ridge width [m]"),
    ("push", [0.0, 0.0], "constant force along and across the axis [N]"),
    ("stretch", [0.0, 0.0], "along-distance from start where the field acts, [on, off) [m]"),
)


class SimulatorNode(Node):
    """The plant node; parameters ``mass``, ``damping``, ``dt``, ``x0``, ``v0``, the force field
    ``field_*`` (the settings' ``plant.field``; read-only) and bounds.
    """

    def __init__(self, **kwargs):
        super().__init__("simulator", **kwargs)
        mass = declare(self, "mass", 1.0, "point mass m [kg]", low=1e-6, high=1e6)
        damping = declare(self, "damping", 1.0, "viscous damping d [N s/m]", low=0.0, high=1e6)
        dt = declare(
            self,
            "dt",
            0.002,
            "integration step [s]; also the sim-time increment",
            low=1e-6,
            high=1.0,
        )
        x0 = declare(self, "x0", [0.0, 0.0], "start position [m], reset at every rollout")
        v0 = declare(self, "v0", [0.0, 0.0], "start velocity [m/s]")
        self.bounds = Bounds(
            max_position=declare(
                self, "max_position", 100.0, "abort beyond |x| [m]", low=0.0, high=1e9
            ),
            max_velocity=declare(
                self, "max_velocity", 1000.0, "abort beyond |v| [m/s]", low=0.0, high=1e9
            ),
            max_acceleration=declare(
                self,
                "max_acceleration",
                1.0e5,
                "refuse commands beyond |a| [m/s^2]",
                low=0.0,
                high=1e12,
            ),
            max_steps=declare(
                self, "max_steps", 1_000_000, "longest accepted rollout", low=1, high=10**9
            ),
        )
        clock_topic = declare(
            self, "clock_topic", CLOCK, "where sim time is published ('/clock')", read_only=True
        )
        field = {
            key: declare(
                self,
                f"field_{key}",
                default,
                f"force field (settings plant.field.{key}): {doc}",
                read_only=True,
            )
            for key, default, doc in FIELD_PARAMETERS
        }
        for name, value in (
            ("x0", x0),
            ("v0", v0),
            *((f"field_{k}", field[k]) for k in ("start", "end", "push", "stretch")),
        ):
            if len(value) != 2 or not np.all(np.isfinite(value)):
                raise StartupError(
                    f"parameter '{name}' must hold 2 finite numbers, got {list(value)}"
                )
        try:
            self.field = ForceField.from_settings(field)
        except ValueError as exc:
            raise StartupError(f"parameters 'field_*': {exc}") from None
        self.plant = PointMass(mass, damping, dt, self.field)
        self._mdt = self._step_numbers()
        self.x0, self.v0 = np.array(x0, float), np.array(v0, float)
        self.dt_ns = int(round(dt * NS))
        self.diag = Diagnostics(self)
        self.token = declare(
            self,
            "run_token",
            0,
            "accept only rollout/start events carrying this token (0: any); "
            "cpi2 run sets a random one per run",
            low=0,
            high=2**48,
            read_only=True,
        )
        self._gate = StartGate(self.token)
        reject_changes_while(self, lambda: self.active, ("mass", "damping", "dt", "x0", "v0"))
        self.add_post_set_parameters_callback(self._on_params)

        self.t_ns = 0
        self.active = False
        self.rollout_id = -1
        self.n_steps = 0
        self.step = 0
        self.xv = (*self.x0.tolist(), *self.v0.tolist())  # the plant state x0, x1, v0, v1
        # state and /clock go out as the bytes the encoders pack: no message conversion per step
        self._state_pack, self._clock_pack = state_decoder().pack, clock_decoder().pack
        self._done_enc: DoneDecoder | None = None  # the report's layout for n_steps rows
        self._rows: list[float] = []  # the rollout so far, DONE_ROW_LABEL per step
        self._queued: tuple | None = (
            None  # (rollout_id, n_steps, t_floor) of a start waiting for this rollout
        )
        self.pub_state = self.create_publisher(
            Float64MultiArray, STATE, step_qos(declare_step_reliability(self))
        )
        self.pub_clock, self._clock_watch = watched_publisher(self, Clock, clock_topic, CLOCK_QOS)
        self.pub_done = self.create_publisher(Float64MultiArray, ROLLOUT_DONE, EVENT_QOS)
        # Raw subscriptions: our own decoding is faster, and undecodable bytes get counted too.
        self._cmd_unpack, self._start_decoder = (
            command_decoder().unpacker(2),
            start_decoder(),
        )  # stamp, ax, ay
        self.create_subscription(AccelStamped, COMMAND, self.on_command, STEP_QOS, raw=True)
        self.create_subscription(
            UInt64MultiArray, ROLLOUT_START, self.on_start, EVENT_QOS, raw=True
        )
        # A state lost in transit would stall the loop: the learner sees this node's endpoints and
        # the controller's, not whether the two have matched each other yet (a fresh graph), so a
        # state that got no answer for two ticks is sent again (the controller answers it again).
        self.resend_s = declare(
            self,
            "resend_s",
            0.2,
            "send the current state again after this long without its command [s]",
            low=0.01,
            high=60.0,
            read_only=True,
        )
        self.resends = 0
        self._stalled = False  # the current state was sent again: no command came for it
        self._watched = (-1, -1)
        self.create_timer(
            self.resend_s / 2, self._check_stall, clock=RosClock(clock_type=ClockType.STEADY_TIME)
        )
        self.get_logger().info(
            f"point mass m={mass} d={damping} dt={dt}{'' if self.field is None else f', {self.field}'}; "
            f"waiting for {self.resolve_topic_name(ROLLOUT_START)}"
        )

    def _step_numbers(self) -> tuple:
        """The plant's numbers as checked_point_mass_step takes them: (m, d, dt[, field])."""
        p = self.plant
        return (
            (p.mass, p.damping, p.dt)
            if self.field is None
            else (p.mass, p.damping, p.dt, self.field.params)
        )

    def _check_stall(self) -> None:
        now = (self.rollout_id, self.step) if self.active else (-1, -1)
        if now != self._watched or not self.active:
            self._watched = now
            return
        self._watched = (-1, -1)  # the next resend comes two ticks later
        self.resends += 1
        self._stalled = True
        if self.resends == 1 or self.resends % 100 == 0:
            self.get_logger().info(
                f"rollout {self.rollout_id} step {self.step}: no command after "
                f"{self.resend_s} s; sending the state again (resend #{self.resends})"
            )
        self._publish_state()

    def _on_params(self, params):
        p = {q.name: q.value for q in params}
        if {"mass", "damping", "dt"} & set(p):
            self.plant = PointMass(
                self.get_parameter("mass").value,
                self.get_parameter("damping").value,
                self.get_parameter("dt").value,
                self.field,
            )
            self._mdt = self._step_numbers()
            self.dt_ns = int(round(self.plant.dt * NS))
        if "x0" in p:
            self.x0 = np.array(p["x0"], float)
        if "v0" in p:
            self.v0 = np.array(p["v0"], float)

    def on_start(self, data: bytes) -> None:
        try:
            d = self._start_decoder.decode(data)[1].tolist()
        except MessageError as exc:
            self.diag.reject("start_layout", str(exc))
            return
        held = ((self.rollout_id,) if self.active else ()) + (
            (self._queued[0],) if self._queued else ()
        )
        refused = self._gate.judge(d, held, stalled=self._stalled)
        if refused is not None:
            self.diag.reject(*refused)
            return
        rid, n = int(d[0]), int(d[1])
        if not 1 <= n <= self.bounds.max_steps:
            self.diag.reject(
                "start_range", f"rollout/start n_steps {n} outside [1, {self.bounds.max_steps}]"
            )
            return
        if d[2] >= 2**62:
            self.diag.reject("start_range", f"rollout/start time floor {d[2]} ns out of range")
            return
        floor = int(d[2])
        if d[4] == 1 and self.active:
            self._queued = (rid, n, floor)  # started the moment the current rollout ends
            return
        self._queued = None
        if self.active:
            self._finish(DONE_ABORTED)
        self._begin(rid, n, floor)

    def _begin(self, rid: int, n: int, floor: int) -> None:
        self.t_ns = max(
            self.t_ns, floor
        )  # a restarted simulator resumes sim time where the run left it
        self.rollout_id, self.n_steps, self.step = rid, n, 0
        self._stalled = False
        self.xv = (*self.x0.tolist(), *self.v0.tolist())  # the plant state x0, x1, v0, v1
        self._rows = []
        self.t_ns += self.dt_ns
        self.active = True
        self._publish_clock()
        self._publish_state()

    def _publish_state(self) -> None:
        self.pub_state.publish(
            self._state_pack(self.rollout_id, self.step, self.t_ns / NS, *self.xv)
        )

    def _publish_clock(self) -> None:
        # Unwatched, /clock would cost the loop a publish per step (about 3 us of ~140).
        if self._clock_watch.on:
            self.pub_clock.publish(self._clock_pack(self.t_ns))

    def _finish(self, status: int) -> None:
        self.active = False
        if self._done_enc is None or self._done_enc.steps != self.n_steps:
            self._done_enc = DoneDecoder(self.n_steps)
        self.pub_done.publish(self._done_enc.encode(self.rollout_id, status, self.xv, self._rows))
        queued, self._queued = self._queued, None
        if queued is not None and status != DONE_ABORTED:
            self._begin(*queued)

    def on_command(self, data: bytes) -> None:
        try:
            stamp, a0, a1 = self._cmd_unpack(data)
        except MessageError as exc:
            self.diag.reject("command_layout", str(exc))
            return
        t = self.t_ns
        if stamp != t or not self.active:
            self.diag.reject(
                "command_stale",
                f"command stamped {stamp} ns does not answer the current state "
                f"({t} ns, {'active' if self.active else 'idle'})",
            )
            return
        x0, x1, v0, v1 = self.xv
        try:
            # Never let a bad command reach the plant, nor a bad state leave it; the learner re-runs the rollout.
            self.xv = y0, y1, w0, w1 = checked_point_mass_step(
                self._mdt, x0, x1, v0, v1, a0, a1, self.bounds
            )
        except ValidationError as exc:
            self.diag.reject(exc.category, f"rollout {self.rollout_id} step {self.step}: {exc}")
            self._finish(
                DONE_INVALID_COMMAND if exc.category.startswith("command") else DONE_INVALID_STATE
            )
            return
        self._rows.extend((t / NS, x0, x1, v0, v1, a0, a1))
        self._stalled = False
        self.step = step = self.step + 1
        self.t_ns = t = t + self.dt_ns
        # The state first: it is what the controller waits for; /clock follows at the same time.
        # At the end /clock goes first: a queued rollout starts inside _finish.
        if step < self.n_steps:
            self.pub_state.publish(self._state_pack(self.rollout_id, step, t / NS, y0, y1, w0, w1))
            if self._clock_watch.on:
                self.pub_clock.publish(self._clock_pack(t))
        else:
            self._publish_clock()
            self._finish(DONE_OK)


def main(args=None) -> int:
    return run_node(SimulatorNode, args if args is not None else sys.argv)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
