"""The worker nodes' parameters mean what they say, set at run time through the parameter service.

Each parameter of ``simulator_node`` and ``impedance_controller_node`` is either read-only (a
set fails) or applied when set: the test sets every writable one on the running node with
rclpy's ``SetParameters`` client and checks that the behaviour changed, and that a change which
would invalidate the rollout the node holds is refused with a reason.  ``use_sim_time`` is
rclpy's own (it switches the node's ROS clock, which neither node times anything with), and
so is the read-only ``start_type_description_service``.
"""

from __future__ import annotations

import json
import subprocess
import time

import numpy as np
import pytest

from graph_util import BIN, fresh_domain_id, reap, rclpy_context, ros_env

pytestmark = pytest.mark.graph  # every test here starts ROS 2 nodes

READ_ONLY = {
    "simulator": {
        "n_dof",
        "clock_topic",
        "run_token",
        "resend_s",
        "step_reliability",
        *(f"field_{k}" for k in ("start", "end", "divergence", "width", "push", "stretch")),
    },
    "impedance_controller": {"n_dof", "run_token", "step_reliability"},
}
WRITABLE = {
    "simulator": {
        "mass",
        "damping",
        "dt",
        "x0",
        "v0",
        "max_position",
        "max_velocity",
        "max_acceleration",
        "max_steps",
    },
    "impedance_controller": {"max_stiffness", "max_position", "max_velocity", "max_acceleration"},
}
RCLPY_OWN = {"use_sim_time", "start_type_description_service"}  # rclpy's, on every node
# A constant push along x everywhere: with it the plant's mass shows in every step.
FIELD = {
    "field_start": "[0.0,0.0]",
    "field_end": "[1.0,0.0]",
    "field_push": "[3.0,0.0]",
    "field_stretch": "[-10.0,10.0]",
}


class Probe:
    """One rclpy node that talks to a worker node: its parameter services and its topics."""

    def __init__(self, node, ns: str, name: str):
        from rcl_interfaces.srv import (
            DescribeParameters,
            GetParameters,
            ListParameters,
            SetParameters,
        )
        from rclpy.executors import SingleThreadedExecutor
        from std_msgs.msg import String

        from cpi2_ros.graph.protocol import DIAGNOSTICS

        self.node, self.ns = node, ns
        self.executor = SingleThreadedExecutor(context=node.context)
        self.executor.add_node(node)
        base = f"{ns}/{name}"
        self.set_client = node.create_client(SetParameters, f"{base}/set_parameters")
        self.list_client = node.create_client(ListParameters, f"{base}/list_parameters")
        self.get_client = node.create_client(GetParameters, f"{base}/get_parameters")
        self.describe_client = node.create_client(
            DescribeParameters, f"{base}/describe_parameters"
        )
        self.diagnostics: dict[str, int] = {}
        self.sub(String, DIAGNOSTICS, self._on_diag)

    def sub(self, msg_type, topic, callback, qos=None):
        from cpi2_ros.ros.qos import EVENT_QOS

        self.node.create_subscription(msg_type, f"{self.ns}/{topic}", callback, qos or EVENT_QOS)

    def _on_diag(self, msg):
        self.diagnostics = json.loads(msg.data)["counts"]

    def spin_until(self, done, timeout: float = 30.0):
        end = time.monotonic() + timeout
        while not done():
            assert time.monotonic() < end, "timed out"
            self.executor.spin_once(timeout_sec=0.05)

    def call(self, client, request):
        assert client.wait_for_service(timeout_sec=60.0), client.srv_name
        future = client.call_async(request)
        self.executor.spin_until_future_complete(future, timeout_sec=30.0)
        assert future.done(), client.srv_name
        return future.result()

    def set(self, name: str, value):
        """Set one parameter; return the ``SetParametersResult``."""
        from rcl_interfaces.srv import SetParameters
        from rclpy.parameter import Parameter

        req = SetParameters.Request(parameters=[Parameter(name, value=value).to_parameter_msg()])
        return self.call(self.set_client, req).results[0]

    def ok(self, name: str, value) -> None:
        res = self.set(name, value)
        assert res.successful, (name, value, res.reason)

    def refused(self, name: str, value, reason: str) -> None:
        res = self.set(name, value)
        assert not res.successful and reason in res.reason, (name, value, res.reason)

    def get(self, name: str):
        from rcl_interfaces.srv import GetParameters
        from rclpy.parameter import parameter_value_to_python

        got = self.call(self.get_client, GetParameters.Request(names=[name])).values[0]
        return parameter_value_to_python(got)

    def parameters(self) -> dict[str, bool]:
        """Every parameter of the node and whether it is read-only."""
        from rcl_interfaces.srv import DescribeParameters, ListParameters

        names = list(self.call(self.list_client, ListParameters.Request()).result.names)
        got = self.call(self.describe_client, DescribeParameters.Request(names=names))
        return {d.name: d.read_only for d in got.descriptors}

    def wait_count(self, category: str, n: int) -> None:
        self.spin_until(lambda: self.diagnostics.get(category, 0) >= n)
        assert self.diagnostics[category] == n, self.diagnostics


def _start_node(exe: str, ns: str, domain: int, *params: str) -> subprocess.Popen:
    args = ["-p", "step_reliability:=reliable", *(a for p in params for a in ("-p", p))]
    return subprocess.Popen(
        [str(BIN / exe), "--ros-args", "-r", f"__ns:={ns}", *args],
        env=ros_env(domain),
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )


def _check_descriptors(probe: Probe, name: str) -> None:
    """Check that the node's parameters are the listed ones, with the listed read-only flags."""
    described = probe.parameters()
    assert set(described) == READ_ONLY[name] | WRITABLE[name] | RCLPY_OWN
    assert {n for n, ro in described.items() if ro and n not in RCLPY_OWN} == READ_ONLY[name]
    for p in sorted(READ_ONLY[name]):  # a set of a read-only parameter fails, even to its value
        value = probe.get(p)
        probe.refused(
            p,
            list(value) if isinstance(value, (list, tuple)) or hasattr(value, "tolist") else value,
            "read-only",
        )


class SimulatorProbe(Probe):
    """A probe that drives the simulator: rollout starts and commands, states and reports."""

    def __init__(self, node, ns: str):
        from geometry_msgs.msg import AccelStamped
        from std_msgs.msg import Float64MultiArray, UInt64MultiArray

        from cpi2_ros.graph.protocol import COMMAND, ROLLOUT_DONE, ROLLOUT_START, STATE
        from cpi2_ros.ros.qos import EVENT_QOS, RELIABLE_STEP_QOS
        from msg_helpers import make_command_msg, parse_done, parse_state

        super().__init__(node, ns, "simulator")
        self.states, self.dones, self.cmd = [], [], make_command_msg()
        self.sub(
            Float64MultiArray,
            STATE,
            lambda m: self.states.append(parse_state(m)),
            RELIABLE_STEP_QOS,
        )
        self.sub(Float64MultiArray, ROLLOUT_DONE, lambda m: self.dones.append(parse_done(m)))
        self.pub_start = node.create_publisher(
            UInt64MultiArray, f"{ns}/{ROLLOUT_START}", EVENT_QOS
        )
        self.pub_cmd = node.create_publisher(AccelStamped, f"{ns}/{COMMAND}", RELIABLE_STEP_QOS)
        self.spin_until(
            lambda: (
                self.pub_start.get_subscription_count() and self.pub_cmd.get_subscription_count()
            )
        )

    def send_start(self, rid: int, n: int) -> None:
        from std_msgs.msg import UInt64MultiArray

        from cpi2_ros.graph.rollout_guard import start_record

        self.pub_start.publish(UInt64MultiArray(data=start_record(0, rid, n, 0, 0)))

    def start(self, rid: int, n: int):
        """Start rollout ``rid`` of ``n`` steps; return its state 0."""
        count = len(self.states)
        self.send_start(rid, n)
        self.spin_until(lambda: len(self.states) > count)
        return self.states[-1]

    def command(self, a) -> None:
        """Answer the last state with ``a``; wait for the next state or the report."""
        from cpi2_ros.graph.protocol import NS
        from msg_helpers import fill_command

        count, done = len(self.states), len(self.dones)
        self.pub_cmd.publish(fill_command(self.cmd, int(round(self.states[-1][2] * NS)), a))
        self.spin_until(lambda: len(self.states) > count or len(self.dones) > done)


def _simulator_plant(sim: SimulatorProbe) -> None:
    """Check the plant and start state: applied from the next rollout, refused during one."""
    from cpi2_ros.core.dynamics import ForceField, PointMass
    from cpi2_ros.graph.protocol import NS

    sim.refused("x0", [0.0], "D = 2")  # bad values are refused with a reason, not applied
    sim.refused("v0", [0.0, float("nan")], "finite")
    new = {"mass": 2.0, "damping": 1e6, "dt": 0.004, "x0": [0.1, 0.2], "v0": [0.123, -0.2]}
    for k, v in new.items():
        sim.ok(k, v)
    rid, step, t, x, v = sim.start(1, 3)
    assert (x.tolist(), v.tolist(), round(t * NS)) == (new["x0"], new["v0"], 4_000_000)
    other = {"mass": 1.5, "damping": 1.5, "dt": 0.003, "x0": [0.0, 0.0], "v0": [0.0, 0.0]}
    for k, value in other.items():  # a rollout runs: the plant and the start state stay
        sim.refused(k, value, "during a rollout")
    sim.refused("max_steps", 2, "below a rollout held")
    a = [0.1, 0.0]
    sim.command(a)
    field = ForceField((0.0, 0.0), (1.0, 0.0), push=(3.0, 0.0), stretch=(-10.0, 10.0))

    def predicted(mass=2.0, damping=1e6, dt=0.004, x0=new["x0"], v0=new["v0"]):
        plant = PointMass(mass, damping, dt, field)
        xn, vn = plant.step(np.array(x0), np.array(v0), np.array(a))
        return [*xn, *vn]

    got = [*sim.states[-1][3], *sim.states[-1][4]]
    assert got == predicted()
    defaults = {"mass": 1.0, "damping": 1.0, "dt": 0.002, "x0": [0.0] * 2, "v0": [0.0] * 2}
    for k, old in defaults.items():  # each new value shows in the step
        assert predicted(**{k: old}) != got, k
    assert round(sim.states[-1][2] * NS) == 8_000_000  # the new dt: 4 ms per step


def _simulator_bounds(sim: SimulatorProbe) -> None:
    """Check the bounds: states and commands from the next step, lengths from the next start."""
    sim.ok("max_acceleration", 1.0)
    sim.command([5.0, 0.0])
    assert sim.dones[-1][:2] == (1, 1)  # invalid command: rollout 1 ends
    sim.wait_count("command_range", 1)
    sim.ok("max_acceleration", 1e5)
    sim.start(2, 3)
    sim.ok("max_velocity", 0.5)
    sim.command([100.0, 0.0])  # 0.123 + 0.004 * 101.5 = 0.529 m/s
    assert sim.dones[-1][:2] == (2, 2)  # invalid state
    sim.wait_count("state_range", 1)
    sim.ok("max_velocity", 1000.0)
    sim.start(3, 3)
    sim.ok("max_position", 0.2005)
    sim.command([0.0, 100.0])  # x_1 = 0.2 + 0.004 * 0.2 = 0.2008 m
    assert sim.dones[-1][:2] == (3, 2)
    sim.wait_count("state_range", 2)
    sim.ok("max_position", 100.0)
    sim.ok("max_steps", 2)
    sim.send_start(4, 3)
    sim.wait_count("start_range", 1)
    assert sim.start(5, 2)[0] == 5


def test_every_simulator_parameter_is_read_only_or_applied_when_set():
    domain, ns = fresh_domain_id(), "/params_sim"
    proc = _start_node("simulator_node", ns, domain, *(f"{k}:={v}" for k, v in FIELD.items()))
    try:
        with rclpy_context(domain) as node:
            sim = SimulatorProbe(node, ns)
            _check_descriptors(sim, "simulator")
            _simulator_plant(sim)
            _simulator_bounds(sim)
    finally:
        reap(proc)


class ControllerProbe(Probe):
    """A probe that drives the controller: policies and states in, commands out."""

    def __init__(self, node, ns: str):
        from geometry_msgs.msg import AccelStamped
        from std_msgs.msg import Float64MultiArray

        from cpi2_ros.core.experiment import Session
        from cpi2_ros.core.policies import policy_fields
        from cpi2_ros.core.settings import load_settings
        from cpi2_ros.graph.protocol import COMMAND, POLICY, STATE
        from cpi2_ros.ros.qos import POLICY_QOS, RELIABLE_STEP_QOS
        from msg_helpers import make_state_msg, parse_command

        super().__init__(node, ns, "impedance_controller")
        session = Session(load_settings("via-points"), "cpi2", [0])
        self.fields = policy_fields(session.policy, session.learner.mean[0], 0)
        self.commands, self.msg = [], make_state_msg()
        self.sub(
            AccelStamped,
            COMMAND,
            lambda m: self.commands.append(parse_command(m)),
            RELIABLE_STEP_QOS,
        )
        self.pub_policy = node.create_publisher(Float64MultiArray, f"{ns}/{POLICY}", POLICY_QOS)
        self.pub_state = node.create_publisher(
            Float64MultiArray, f"{ns}/{STATE}", RELIABLE_STEP_QOS
        )
        self.spin_until(
            lambda: (
                self.pub_policy.get_subscription_count()
                and self.pub_state.get_subscription_count()
            )
        )

    def policy(self, rid: int) -> None:
        from cpi2_ros.graph.rollout_guard import policy_check
        from msg_helpers import pack_record

        f = {**self.fields, "rollout_id": np.array([float(rid)]), "token": np.array([0.0])}
        f["check"] = np.array([policy_check(0, f, "cdmp")])
        self.pub_policy.publish(pack_record("cdmp", f))

    def state(self, step: int, x=(0.0, 0.0), v=(0.0, 0.0), answered: bool = True) -> None:
        """Send rollout 2's state ``step``; wait for its command (or, unanswered, for 1 s)."""
        from msg_helpers import fill_state

        count = len(self.commands)
        self.pub_state.publish(fill_state(self.msg, 2, step, 0.002 * (step + 1), x, v))
        if answered:
            self.spin_until(lambda: len(self.commands) > count)
        else:
            end = time.monotonic() + 1.0
            self.spin_until(lambda: time.monotonic() > end)
            assert len(self.commands) == count


def test_every_controller_parameter_is_read_only_or_applied_when_set():
    from cpi2_ros.core.validation import validate_policy

    domain, ns = fresh_domain_id(), "/params_ctl"
    proc = _start_node("impedance_controller_node", ns, domain)
    try:
        with rclpy_context(domain) as node:
            ctl = ControllerProbe(node, ns)
            _check_descriptors(ctl, "impedance_controller")
            policy = {**ctl.fields, "rollout_id": np.array([1.0])}
            stiffness = validate_policy("cdmp", policy)["stiffness"]
            # max_stiffness: for the next policy, refused below the one held
            ctl.ok("max_stiffness", stiffness / 2)
            ctl.policy(1)
            ctl.wait_count("policy_stiffness", 1)
            ctl.ok("max_stiffness", 5000.0)
            ctl.policy(2)
            ctl.state(0)  # rollout 2's policy took over
            ctl.refused("max_stiffness", stiffness / 2, "below the stiffness")
            # max_position, max_velocity: for the next state
            ctl.state(1, x=(0.6, 0.0))
            ctl.ok("max_position", 0.5)
            ctl.state(2, x=(0.6, 0.0), answered=False)
            ctl.wait_count("state_range", 1)
            ctl.state(2, x=(0.4, 0.0))
            ctl.state(3, v=(0.6, 0.0))
            ctl.ok("max_velocity", 0.5)
            ctl.state(4, v=(0.6, 0.0), answered=False)
            ctl.wait_count("state_range", 2)
            ctl.state(4, v=(0.1, 0.0))
            # max_acceleration: for the next command
            ctl.ok("max_acceleration", 1e-9)
            ctl.state(5, x=(0.3, 0.3), answered=False)
            ctl.wait_count("command_range", 1)
            ctl.ok("max_acceleration", 1e5)
            ctl.state(5, x=(0.3, 0.3))
    finally:
        reap(proc)
