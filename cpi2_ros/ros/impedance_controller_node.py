"""``impedance_controller_node``: applies the current rollout's C-DMP (or DMP) policy.

The policy message carries the rollout id, the policy's structure and its parameters; the
node validates it with the core validator, builds the core policy and precomputes its
schedules.  Each ``state`` of that rollout is answered with the core's
:func:`~cpi2_ros.core.dynamics.impedance_command_xy` (through
:func:`~cpi2_ros.core.validation.checked_impedance_command`), published on ``command``
(stamped with the state's sim time), together with the applied :math:`K_t` on ``stiffness`` and :math:`x_{t,d}` on ``desired`` (these
two only while they have a subscriber).
A policy that arrives while the current rollout still runs is kept as the next one, and
takes over with that rollout's first state (the learner hands a worker its next rollout early).
A rejected policy is logged with its reason and the last good one is kept.  A policy must carry the
check value of its fields (:func:`~cpi2_ros.ros.rollout_guard.policy_check`): a corrupted copy of one is refused.
"""

from __future__ import annotations

import sys

import numpy as np
from geometry_msgs.msg import AccelStamped, PointStamped
from rclpy.node import Node
from std_msgs.msg import Float64MultiArray

from msg_helpers import (
    MessageError,
    fill_point,
    fill_stiffness,
    make_point_msg,
    make_stiffness_msg,
)
from msg_helpers.raw import RecordDecoder, command_decoder, state_decoder

from ..core.policies import build_policy
from ..core.validation import Bounds, ValidationError, checked_impedance_command, validate_policy
from ..graph.protocol import COMMAND, DESIRED, NS, POLICY, STATE, STIFFNESS
from .diagnostics import Diagnostics
from .params import declare, declare_step_reliability
from .qos import POLICY_READER_QOS, STEP_QOS, step_qos
from ..graph.rollout_guard import policy_check_holds
from .spin import run_node
from .watch import watched_publisher

MAX_STAMP_NS = 2**31 * NS  # the largest sim time a state may carry
NO_STATE = (None, None, None, 0, 0)  # no state is expected next: the full check decides


class ImpedanceControllerNode(Node):
    """The controller node; parameters bound what it accepts and what it may command."""

    def __init__(self, **kwargs):
        super().__init__("impedance_controller", **kwargs)
        self.bounds = Bounds(
            max_stiffness=declare(
                self,
                "max_stiffness",
                5000.0,
                "refuse policies with a stiffness eigenvalue above [N/m]",
                low=0.0,
                high=1e9,
            ),
            max_position=declare(
                self, "max_position", 100.0, "refuse states beyond |x| [m]", low=0.0, high=1e9
            ),
            max_velocity=declare(
                self, "max_velocity", 1000.0, "refuse states beyond |v| [m/s]", low=0.0, high=1e9
            ),
            max_acceleration=declare(
                self,
                "max_acceleration",
                1.0e5,
                "never command beyond |a| [m/s^2]",
                low=0.0,
                high=1e12,
            ),
        )
        self.diag = Diagnostics(self)
        self.token = declare(
            self,
            "run_token",
            0,
            "accept only policies carrying this token (0: any); "
            "cpi2 run sets a random one per run",
            low=0,
            high=2**48,
            read_only=True,
        )
        self._structures: dict = {}  # (kind, structure) -> core policy, built once
        self.rollout_id = -1
        self.schedule = None  # (per-step rows, kappa, n_steps) of the current rollout
        self._upcoming: dict = {}  # rollout_id -> (rollout_id, schedule, dt_ns) of later ones, sent while this runs
        self.next_step = 0
        self._last_stamp, self._dt_ns = -1, 0
        self._expect = (
            NO_STATE  # (r, s, t) of the state the last command leads to, its step and stamp
        )
        self._pending_state: tuple | None = (
            None  # (rollout_id, bytes) of a state that came before its policy
        )
        self._stiff, self._des = make_stiffness_msg(), make_point_msg()
        # commands go out as the bytes the encoder packs: no message conversion per step
        self._cmd_pack, self._cmd = command_decoder().pack, b""
        offer = step_qos(declare_step_reliability(self))
        self.pub_cmd = self.create_publisher(AccelStamped, COMMAND, offer)
        self.pub_stiff, self._stiff_watch = watched_publisher(
            self, Float64MultiArray, STIFFNESS, offer
        )
        self.pub_des, self._des_watch = watched_publisher(self, PointStamped, DESIRED, offer)
        # Raw subscriptions: our own decoding is faster, and undecodable bytes get counted too.
        self._state_unpack, self._policy_decoder = state_decoder().unpack, RecordDecoder()
        self.create_subscription(
            Float64MultiArray, POLICY, self.on_policy, POLICY_READER_QOS, raw=True
        )
        self.create_subscription(Float64MultiArray, STATE, self.on_state, STEP_QOS, raw=True)
        self.get_logger().info(f"waiting for a policy on {self.resolve_topic_name(POLICY)}")

    def on_policy(self, data: bytes) -> None:
        try:
            kind, fields = self._policy_decoder.decode(data)
            token = fields.get("token", np.zeros(1))
            if (
                (self.token and token.tolist() != [float(self.token)])
                or token.shape != (1,)
                or not 0.0 <= token[0] <= 2.0**48
                or token[0] != int(token[0])
            ):
                self.diag.reject(
                    "policy_token", "policy without this run's token (not from this run's learner)"
                )
                return
            if not policy_check_holds(int(token[0]), fields, kind):
                self.diag.reject(
                    "policy_check", "policy whose check value does not match its fields"
                )
                return
            checked = validate_policy(
                kind, {k: v for k, v in fields.items() if k not in ("token", "check")}, self.bounds
            )
        except MessageError as exc:
            self.diag.reject("policy_layout", str(exc))
            return
        except ValidationError as exc:
            self.diag.reject(exc.category, str(exc))
            return
        rid = checked["rollout_id"]
        if rid <= self.rollout_id:
            self.diag.reject(
                "policy_stale",
                f"policy for rollout {rid} is not newer than rollout {self.rollout_id}",
            )
            return
        key = (
            kind,
            tuple(
                (k, tuple(v) if isinstance(v, list) else v)
                for k, v in sorted(checked["structure"].items())
            ),
        )
        policy = self._structures.get(key)
        if policy is None:
            policy = self._structures[key] = build_policy(kind, checked["structure"])
        sch = policy.schedules(policy.join(checked["params"]))
        n = policy.basis.n_steps
        # One list of 8 floats per step (K_t row-major, x_d, xdot_d): the hot path then unpacks one
        # row into plain floats, and one tolist() is the cheapest conversion.
        rows = np.concatenate(
            [sch.K[0].reshape(n, 4), sch.x_ref[0], sch.v_ref[0]], axis=1
        ).tolist()
        entry = (rid, (rows, policy.kappa, n), int(round(checked["structure"]["dt"] * NS)))
        pending = self._pending_state
        if self.schedule is None or (pending and pending[0] == rid):
            self._activate(entry)
        else:  # a later rollout, handed over early: it takes over with its first state
            self._upcoming[rid] = entry
            while len(self._upcoming) > 4:  # a worker restarted under us: keep the newest
                del self._upcoming[min(self._upcoming)]

    def _activate(self, entry) -> None:
        self.rollout_id, self.schedule, self._dt_ns = entry
        self.next_step = 0
        self._expect = NO_STATE
        self._upcoming = {r: e for r, e in self._upcoming.items() if r > self.rollout_id}
        pending, self._pending_state = self._pending_state, None
        if pending is not None and pending[0] == self.rollout_id:
            self.on_state(pending[1])

    def on_state(self, data: bytes) -> None:
        try:
            r, s, t, x0, x1, v0, v1 = self._state_unpack(data)
        except MessageError as exc:
            self.diag.reject("state_layout", str(exc))
            return
        e = self._expect
        if r == e[0] and s == e[1] and t == e[2]:
            # The very state the last command leads to: its ids, order and time were checked when
            # that command went out (NaN compares unequal and takes the full path).
            step, stamp = e[3], e[4]
        else:
            got = self._admit(r, s, t, data)
            if got is None:
                return
            step, stamp = got
        S, kappa, n = self.schedule
        try:
            a0, a1 = checked_impedance_command(S[step], kappa, x0, x1, v0, v1, self.bounds)
        except ValidationError as exc:
            self.diag.reject(exc.category, f"rollout {self.rollout_id} step {step}: {exc}")
            return
        nxt = step + 1
        self.next_step, self._last_stamp = nxt, stamp
        t_next = stamp + self._dt_ns
        self._expect = (
            (r, s + 1.0, t_next / NS, nxt, t_next)
            if nxt < n and t_next < MAX_STAMP_NS
            else NO_STATE
        )
        self._cmd = self._cmd_pack(stamp, a0, a1, 0.0, 0.0, 0.0, 0.0)
        self.pub_cmd.publish(self._cmd)
        # The gains are for watching (ros2 topic echo, a recorder); unwatched, they would cost the
        # loop two publishes per step.  Matched events keep the watch, not a graph query per step.
        if self._stiff_watch.on:
            row = S[step]
            self.pub_stiff.publish(fill_stiffness(self._stiff, (row[0:2], row[2:4])))
        if self._des_watch.on:
            self.pub_des.publish(fill_point(self._des, stamp, S[step][4:6]))

    def _admit(self, r: float, s: float, t: float, data: bytes) -> tuple[int, int] | None:
        """``(step, stamp_ns)`` of a state to answer, or None: any state but the expected next one."""
        # chained comparisons: NaN and inf fail them (and int() would raise on them)
        if (
            not (-(2.0**53) < r < 2.0**53 and 0.0 <= s < 2.0**31 and 0.0 <= t < 2.0**31)
            or (rid := int(r)) != r
            or (step := int(s)) != s
        ):
            self.diag.reject(
                "state_layout",
                f"state ids/time must be finite integers / seconds, got {[r, s, t]}",
            )
            return None
        if rid != self.rollout_id:
            if rid < self.rollout_id:
                self.diag.reject(
                    "state_stale", f"state of old rollout {rid} (current {self.rollout_id})"
                )
                return None
            # Only a rollout's first state, later than any answered, moves the controller on: a copy
            # of an earlier state with its rollout id changed (a corrupted or replayed message)
            # must not make it drop the rollout that runs.
            if step != 0 or int(round(t * NS)) <= self._last_stamp:
                self.diag.reject(
                    "state_order",
                    f"state step {step} of rollout {rid} at {t} s cannot begin it "
                    f"(current {self.rollout_id}, last stamp {self._last_stamp} ns)",
                )
                return None
            if rid in self._upcoming:  # the simulator moved on to a rollout handed over early
                self._activate(self._upcoming[rid])
            else:  # its policy is still on the way
                self._pending_state = (rid, data)
                return None
        n = self.schedule[2]
        if step != self.next_step or step >= n:
            if step == self.next_step - 1 and int(round(t * NS)) == self._last_stamp:
                # the simulator sent the state again: our command was lost, or is late
                self.pub_cmd.publish(self._cmd)
                return None
            self.diag.reject(
                "state_order",
                f"rollout {rid}: state step {step}, expected {self.next_step} (< {n})",
            )
            return None
        stamp = int(round(t * NS))
        # Sim time advances by exactly dt per step, and never goes back between rollouts.
        if (step > 0 and stamp != self._last_stamp + self._dt_ns) or (
            step == 0 and stamp <= self._last_stamp
        ):
            self.diag.reject(
                "state_time",
                f"rollout {rid} step {step}: stamp {stamp} ns does not follow "
                f"{self._last_stamp} ns",
            )
            return None
        return step, stamp


def main(args=None) -> int:
    return run_node(ImpedanceControllerNode, args if args is not None else sys.argv)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
