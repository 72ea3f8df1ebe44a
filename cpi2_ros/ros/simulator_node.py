"""``simulator_node``: the point mass in :math:`D` dimensions, in lockstep, owning ``/clock``.

The node declares its parameters, converts messages and delegates to
:class:`~cpi2_ros.graph.simulator.SimulatorMachine` (the protocol: ``rollout/start`` resets the
plant and sends state 0, each ``command`` answering the current state advances one step, the
last step sends ``rollout/done`` with the whole trajectory, see :func:`msg_helpers.make_done_msg`).
Sim time is published on ``/clock`` while anyone subscribes to it.

Parameters are read-only or applied when set: the plant (``mass``, ``damping``, ``dt``) and the
start state (``x0``, ``v0``) from the next rollout (refused during one), ``max_position``,
``max_velocity`` and ``max_acceleration`` from the next step, ``max_steps`` from the next start
(refused below a rollout the node holds).
"""

from __future__ import annotations

import sys

from geometry_msgs.msg import AccelStamped
from rcl_interfaces.msg import SetParametersResult
from rclpy.clock import Clock as RosClock
from rclpy.clock import ClockType
from rclpy.node import Node
from rosgraph_msgs.msg import Clock
from std_msgs.msg import Float64MultiArray, UInt64MultiArray

from msg_helpers import MessageError
from msg_helpers.raw import DoneDecoder, clock_decoder, command_decoder, start_decoder
from msg_helpers.raw import state_decoder

from ..core.dynamics import PointMass
from ..graph.protocol import COMMAND, NS, ROLLOUT_DONE, ROLLOUT_START, STATE
from ..graph.simulator import SimulatorMachine
from .diagnostics import Diagnostics
from .params import (
    declare,
    declare_n_dof,
    declare_run_token,
    declare_step_reliability,
    dof_keywords,
)
from .plant_params import BOUND_PARAMETERS, declare_plant, start_problem
from .qos import CLOCK_QOS, EVENT_QOS, STEP_QOS, step_qos
from .spin import run_node
from .watch import bytes_publisher, watched_publisher

RESEND = ("resend_s", 0.2, "send the current state again after this long without its command [s]")
PLANT = ("mass", "damping", "dt", "x0", "v0")  # applied from the next rollout
BOUNDS = tuple(p[0] for p in BOUND_PARAMETERS)


class SimulatorNode(Node):
    """The plant node: the plant, its start state, the force field ``field_*`` and the bounds."""

    def __init__(self, **kwargs):
        super().__init__("simulator", **kwargs)
        self.D = D = declare_n_dof(self)
        p = declare_plant(self, D)
        self.field = p.field
        token = declare_run_token(self, "rollout/start events")
        self.machine = SimulatorMachine(p.plant(), p.x0, p.v0, p.bounds, token)
        self.diag = Diagnostics(self)
        self.add_on_set_parameters_callback(self._check_params)
        self.add_post_set_parameters_callback(self._apply_params)
        self._kw = kw = dof_keywords(D, state_decoder, command_decoder, DoneDecoder)
        # state and /clock go out as the bytes the encoders pack: no message conversion per step
        self._state_pack, self._clock_pack = state_decoder(**kw).pack, clock_decoder().pack
        self._done_enc: DoneDecoder | None = None  # the report's layout for n_steps rows
        offer = step_qos(declare_step_reliability(self))
        self.pub_state = bytes_publisher(self, Float64MultiArray, STATE, offer)
        self.pub_clock, self._clock_watch = watched_publisher(
            self, Clock, p.clock_topic, CLOCK_QOS
        )
        self.pub_done = self.create_publisher(Float64MultiArray, ROLLOUT_DONE, EVENT_QOS)
        # Raw subscriptions: our own decoding is faster, and undecodable bytes get counted too.
        self._cmd_unpack = command_decoder(**kw).unpacker(D)  # stamp, a_0 .. a_(D-1)
        self._start_decoder = start_decoder()
        sub = self.create_subscription
        sub(AccelStamped, COMMAND, self.on_command, STEP_QOS, raw=True)
        sub(UInt64MultiArray, ROLLOUT_START, self.on_start, EVENT_QOS, raw=True)
        # A state lost in transit would stall the loop (the learner cannot see whether simulator
        # and controller have matched yet): a state unanswered for two ticks is sent again.
        self.resend_s = s = declare(self, *RESEND, low=0.01, high=60.0, read_only=True)
        steady = RosClock(clock_type=ClockType.STEADY_TIME)
        self.create_timer(s / 2, self._check_stall, clock=steady)
        self.get_logger().info(
            f"point mass m={p.mass} d={p.damping} dt={p.dt} D={D}"
            f"{'' if self.field is None else f', {self.field}'}; "
            f"waiting for {self.resolve_topic_name(ROLLOUT_START)}"
        )

    def _plant(self) -> PointMass:
        g = self.get_parameter
        return PointMass(g("mass").value, g("damping").value, g("dt").value, self.field)

    @property
    def plant(self) -> PointMass:
        return self.machine.plant

    def _check_params(self, params) -> SetParametersResult:
        """Refuse, with a reason, a change that would invalidate what the node holds."""
        m = self.machine
        for p in params:
            reason = start_problem(p.name, p.value, self.D) if p.name in ("x0", "v0") else ""
            if p.name in PLANT and m.active:
                reason = f"'{p.name}' cannot change during a rollout"
            elif p.name == "max_steps" and p.value < m.held_steps():
                reason = f"'max_steps' {p.value} is below a rollout held ({m.held_steps()})"
            if reason:
                return SetParametersResult(successful=False, reason=reason)
        return SetParametersResult(successful=True)

    def _apply_params(self, params) -> None:
        names = {p.name for p in params}
        if names & {"mass", "damping", "dt"}:
            self.machine.set_plant(self._plant())
        if names & {"x0", "v0"}:
            self.machine.set_start(self.get_parameter("x0").value, self.get_parameter("v0").value)
        changed = {p.name: p.value for p in params if p.name in BOUNDS}
        if changed:
            self.machine.set_bounds(**changed)

    def _check_stall(self) -> None:
        m = self.machine
        if not m.tick():
            return
        if m.resends == 1 or m.resends % 100 == 0:
            self.get_logger().info(
                f"rollout {m.rollout_id} step {m.step}: no command after {self.resend_s} s; "
                f"sending the state again (resend #{m.resends})"
            )
        rid, step, t_ns, xv = m.current_state()
        self.pub_state.publish(self._state_pack(rid, step, t_ns / NS, *xv))

    def _publish(self, events: list[tuple]) -> None:
        for ev in events:
            kind = ev[0]
            if kind == "state":
                self.pub_state.publish(self._state_pack(ev[1], ev[2], ev[3] / NS, *ev[4]))
            elif kind == "clock":
                # Unwatched, /clock would cost the loop a publish per step.
                if self._clock_watch.on:
                    self.pub_clock.publish(self._clock_pack(ev[1]))
            elif kind == "done":
                rid, status, xv, rows, n = ev[1:]
                if self._done_enc is None or self._done_enc.steps != n:
                    self._done_enc = DoneDecoder(n, **self._kw)
                self.pub_done.publish(self._done_enc.encode(rid, status, xv, rows))
            else:
                self.diag.reject(ev[1], ev[2])

    def on_start(self, data: bytes) -> None:
        start = self.diag.decoded("start_layout", self._start_decoder.decode, data)
        if start is not None:
            self._publish(self.machine.start(start[1].tolist()))

    def on_command(self, data: bytes) -> None:
        try:
            stamp, *a = self._cmd_unpack(data)
        except MessageError as exc:
            self.diag.reject("command_layout", str(exc))
            return
        m = self.machine
        y = m.command(stamp, a)
        if y is None:
            self._publish(m.drain())
            return
        # The state first: it is what the controller waits for; /clock follows at the same time.
        t = m.t_ns
        self.pub_state.publish(self._state_pack(m.rollout_id, m.step, t / NS, *y))
        if self._clock_watch.on:
            self.pub_clock.publish(self._clock_pack(t))


def main(args=None) -> int:
    return run_node(SimulatorNode, args if args is not None else sys.argv)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
