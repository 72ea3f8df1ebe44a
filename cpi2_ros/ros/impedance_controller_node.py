"""``impedance_controller_node``: applies the current rollout's C-DMP (or DMP) policy.

The node declares its parameters, converts messages and delegates to
:class:`~cpi2_ros.graph.controller.ControllerMachine`: a policy message (rollout id, structure,
parameters, run token and check value, :func:`~cpi2_ros.graph.rollout_guard.policy_check`) is
validated and its schedules precomputed; each ``state`` of that rollout is answered on
``command`` (stamped with the state's sim time) with eq. (1), and the applied :math:`K_t` goes
on ``stiffness`` and :math:`x_{t,d}` on ``desired`` while these have a subscriber.

Parameters are read-only or applied when set: ``max_stiffness`` from the next policy (refused
below a policy the node holds), ``max_position``, ``max_velocity`` and ``max_acceleration`` from
the next state.
"""

from __future__ import annotations

import sys

from geometry_msgs.msg import AccelStamped, PointStamped
from rcl_interfaces.msg import SetParametersResult
from rclpy.node import Node
from std_msgs.msg import Float64MultiArray

from msg_helpers import MessageError
from msg_helpers.raw import (
    RecordDecoder,
    command_decoder,
    point_decoder,
    state_decoder,
    stiffness_decoder,
)

from ..core.validation import Bounds
from ..graph.controller import ControllerMachine
from ..graph.protocol import COMMAND, DESIRED, POLICY, STATE, STIFFNESS
from .diagnostics import Diagnostics
from .params import (
    declare_n_dof,
    declare_run_token,
    declare_step_reliability,
    declare_table,
    dof_keywords,
)
from .qos import POLICY_READER_QOS, STEP_QOS, step_qos
from .spin import run_node
from .watch import bytes_publisher, watched_publisher

# name, default, description, range
BOUND_PARAMETERS = (
    ("max_stiffness", 5000.0, "refuse policies with a stiffness eigenvalue above [N/m]", 0.0, 1e9),
    ("max_position", 100.0, "refuse states beyond |x| [m]", 0.0, 1e9),
    ("max_velocity", 1000.0, "refuse states beyond |v| [m/s]", 0.0, 1e9),
    ("max_acceleration", 1.0e5, "never command beyond |a| [m/s^2]", 0.0, 1e12),
)
BOUNDS = tuple(p[0] for p in BOUND_PARAMETERS)


class ImpedanceControllerNode(Node):
    """The controller node; parameters bound what it accepts and what it may command."""

    machine_class = ControllerMachine

    def __init__(self, **kwargs):
        super().__init__("impedance_controller", **kwargs)
        self.D = D = declare_n_dof(self)
        bounds = Bounds(**declare_table(self, BOUND_PARAMETERS))
        token = declare_run_token(self, "policies")
        self.machine = self.machine_class(D, bounds, token)
        self.diag = Diagnostics(self)
        self.add_on_set_parameters_callback(self._check_params)
        self.add_post_set_parameters_callback(self._apply_params)
        kw = dof_keywords(D, state_decoder, command_decoder, stiffness_decoder, point_decoder)
        # what goes out per step goes as the bytes the encoders pack: no message conversion
        self._cmd_pack, self._cmd = command_decoder(**kw).packer(D), b""  # the rest goes as 0
        self._stiff_pack = stiffness_decoder(**kw).pack
        self._des_pack = point_decoder(**kw).packer(D)
        offer = step_qos(declare_step_reliability(self))
        self.pub_cmd = bytes_publisher(self, AccelStamped, COMMAND, offer)
        self.pub_stiff, self._stiff_watch = watched_publisher(
            self, Float64MultiArray, STIFFNESS, offer
        )
        self.pub_des, self._des_watch = watched_publisher(self, PointStamped, DESIRED, offer)
        # Raw subscriptions: our own decoding is faster, and undecodable bytes get counted too.
        self._state_unpack, self._policy_decoder = state_decoder(**kw).unpack, RecordDecoder()
        self.create_subscription(
            Float64MultiArray, POLICY, self.on_policy, POLICY_READER_QOS, raw=True
        )
        self.create_subscription(Float64MultiArray, STATE, self.on_state, STEP_QOS, raw=True)
        self.get_logger().info(
            f"waiting for a policy on {self.resolve_topic_name(POLICY)} (D={D})"
        )

    @property
    def rollout_id(self) -> int:
        return self.machine.rollout_id

    def _check_params(self, params) -> SetParametersResult:
        """Refuse a ``max_stiffness`` below a policy the node holds (it would invalidate it)."""
        held = self.machine.held_stiffness()
        for p in params:
            if p.name == "max_stiffness" and p.value < held:
                return SetParametersResult(
                    successful=False,
                    reason=f"'max_stiffness' {p.value} is below the stiffness {held:.4g} N/m "
                    "of a policy held for a rollout",
                )
        return SetParametersResult(successful=True)

    def _apply_params(self, params) -> None:
        changed = {p.name: p.value for p in params if p.name in BOUNDS}
        if changed:
            self.machine.set_bounds(**changed)

    def _publish(self, events: list[tuple]) -> None:
        for ev in events:
            if ev[0] == "command":
                self._send(*ev[1:])
            elif ev[0] == "resend":  # the simulator sent its state again: our command was lost
                self.pub_cmd.publish(self._cmd)
            else:
                self.diag.reject(ev[1], ev[2])

    def _send(self, stamp: int, a: tuple, row: list) -> None:
        self._cmd = self._cmd_pack(stamp, *a)
        self.pub_cmd.publish(self._cmd)
        if self._stiff_watch.on or self._des_watch.on:
            self._show(stamp, row)

    def _show(self, stamp: int, row: list) -> None:
        # The gains are for watching (ros2 topic echo, a recorder); unwatched, they would cost the
        # loop two publishes per step.  Matched events keep the watch, not a graph query per step.
        DD = self.D * self.D
        if self._stiff_watch.on:  # K_t row-major, as the schedule row begins
            self.pub_stiff.publish(self._stiff_pack(*row[:DD]))
        if self._des_watch.on:
            self.pub_des.publish(self._des_pack(stamp, *row[DD : DD + self.D]))

    def on_policy(self, data: bytes) -> None:
        record = self.diag.decoded("policy_layout", self._policy_decoder.decode, data)
        if record is not None:
            self._publish(self.machine.policy(*record))

    def on_state(self, data: bytes) -> None:
        try:
            r, s, t, *xv = self._state_unpack(data)
        except MessageError as exc:
            self.diag.reject("state_layout", str(exc))
            return
        m = self.machine
        a = m.state(r, s, t, xv)
        if a is None:
            self._publish(m.drain())
            return
        # _send, inline: the per-step path
        self._cmd = cmd = self._cmd_pack(m.last_stamp, *a)
        self.pub_cmd.publish(cmd)
        if self._stiff_watch.on or self._des_watch.on:
            self._show(m.last_stamp, m.row)


def main(args=None) -> int:
    return run_node(ImpedanceControllerNode, args if args is not None else sys.argv)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
