"""The composed worker's intra-process hand-over (:mod:`cpi2_ros.ros.local_link`).

The trampoline and the hand-over's watch without ROS; then a linked simulator and controller
in-process (no DDS traffic: the rollout runs in the calls); then composed graph runs watched
from outside the process.
"""

from __future__ import annotations

import json
import sys
import time

import numpy as np
import pytest

from cpi2_ros.ros.local_link import Handover, Trampoline, n_args
from test_handover import _policy_bytes, ros  # noqa: F401 - ros: the rclpy context fixture

from graph_util import cpi2_run, fresh_domain_id, inprocess_result, rclpy_context, reap


class FakePublisher:
    topic_name = "/worker_0/state"

    def __init__(self):
        self.sent = []

    def publish(self, data):
        self.sent.append(data)


class FakeWatch:
    on = False


def _depth() -> int:
    frame, n = sys._getframe(1), 0
    while frame is not None:
        frame, n = frame.f_back, n + 1
    return n


def test_a_ping_pong_runs_flat_in_the_outermost_call():
    """10,000 hand-overs each way run one after the other, at one stack depth, in order.

    (Recursion would pass the interpreter's recursion limit of 1000 frames long before.)
    """
    t, seen, depths = Trampoline(), [], set()

    def ping(k):
        depths.add((_depth(), t.queued()))
        seen.append(("ping", k))
        if k < 10_000:
            t.send(pong, k)

    def pong(k):
        depths.add((_depth(), t.queued()))
        seen.append(("pong", k))
        t.send(ping, k + 1)

    t.send(ping, 0)  # outside any callback: drains at once
    assert seen[:4] == [("ping", 0), ("pong", 0), ("ping", 1), ("pong", 1)]
    assert len(seen) == 20_001 and seen[-1] == ("ping", 10_000)
    assert len(depths) == 1 and next(iter(depths))[1] == 0  # one depth, nothing left waiting


def test_a_callback_finishes_before_its_hand_overs_run():
    t, seen = Trampoline(), []

    def handler(data):
        seen.append(("handler", data))

    def callback(msg):
        t.send(handler, msg)
        seen.append(("after send", msg))  # e.g. the stiffness after the command

    t.entry(callback, 1)(b"m")
    assert seen == [("after send", b"m"), ("handler", b"m")]
    info_seen = []
    t.entry(lambda msg, info: info_seen.append((msg, info)), 2)(b"x", {"i": 1})
    t.entry(lambda: info_seen.append("timer"), 0)()
    assert info_seen == [(b"x", {"i": 1}), "timer"]


def test_a_failing_handler_leaves_the_trampoline_clean():
    t, seen = Trampoline(), []

    def bad(data):
        t.send(seen.append, b"queued behind the failure")
        raise RuntimeError("boom")

    with pytest.raises(RuntimeError):
        t.send(bad, b"x")
    assert seen == []
    t.send(seen.append, b"next")  # not busy any more, and nothing stale ran
    assert seen == [b"next"]


def test_a_handover_copies_to_dds_only_while_watched():
    t, pub, watch, got = Trampoline(), FakePublisher(), FakeWatch(), []
    h = Handover(pub, watch, t, got.append)
    h.publish(b"s0")
    watch.on = True
    h.publish(b"s1")
    watch.on = False
    h.publish(b"s2")
    assert got == [b"s0", b"s1", b"s2"] and pub.sent == [b"s1"]
    assert h.topic_name == "/worker_0/state"  # the rest is the publisher's


def test_n_args():
    assert [n_args(f) for f in (lambda: 0, lambda a: 0, lambda a, b: 0, lambda a, b, c: 0)] == [
        0,
        1,
        2,
        None,
    ]
    assert n_args(lambda a, b=1: 0) == 1


# ---------------------------------------------------------------- a linked pair, in-process


@pytest.fixture
def pair(ros):  # noqa: F811 - the fixture imported above
    from cpi2_ros.core.experiment import Session
    from cpi2_ros.core.settings import load_settings
    from cpi2_ros.ros.impedance_controller_node import ImpedanceControllerNode
    from cpi2_ros.ros.local_link import link
    from cpi2_ros.ros.simulator_node import SimulatorNode

    sim, ctl = SimulatorNode(context=ros), ImpedanceControllerNode(context=ros)
    trampoline = link(sim, ctl)
    out = {"done": [], "state": [], "command": []}
    sim.pub_done.publish = out["done"].append
    sim.pub_state.pub.publish = out["state"].append
    ctl.pub_cmd.pub.publish = out["command"].append
    session = Session(load_settings("via-points"), "cpi2", [0])
    yield sim, ctl, trampoline, out, session
    ctl.destroy_node()
    sim.destroy_node()


def _policy(session, rid):
    return _policy_bytes(session, rid)


def _start(sim, rid, queue=0):
    from rclpy.serialization import serialize_message
    from std_msgs.msg import UInt64MultiArray

    from cpi2_ros.graph.rollout_guard import start_record

    sim.on_start(serialize_message(UInt64MultiArray(data=start_record(0, rid, 250, 0, queue))))


def _done(data) -> tuple[int, int, int]:
    """Return a rollout/done's rollout id, status and number of steps."""
    from msg_helpers.raw import DoneDecoder

    rid, status, _, rows = DoneDecoder(250).decode(data)
    return rid, status, len(rows)


@pytest.mark.graph
def test_the_pair_has_no_reader_of_each_other(pair):
    sim, ctl, *_ = pair
    assert "/state" not in {s.topic_name for s in ctl.subscriptions}
    assert "/command" not in {s.topic_name for s in sim.subscriptions}
    assert {"/policy"} <= {s.topic_name for s in ctl.subscriptions}
    assert {"/rollout/start"} <= {s.topic_name for s in sim.subscriptions}
    assert sim.pub_state.topic_name == "/state" and ctl.pub_cmd.topic_name == "/command"


@pytest.mark.graph
def test_a_pair_remapped_apart_keeps_that_topic_on_dds(ros):  # noqa: F811 - the fixture
    from cpi2_ros.ros.impedance_controller_node import ImpedanceControllerNode
    from cpi2_ros.ros.local_link import link
    from cpi2_ros.ros.simulator_node import SimulatorNode

    sim = SimulatorNode(context=ros)
    ctl = ImpedanceControllerNode(context=ros, cli_args=["--ros-args", "-r", "state:=elsewhere"])
    try:
        link(sim, ctl)
        assert not isinstance(sim.pub_state, Handover) and isinstance(ctl.pub_cmd, Handover)
        assert "/elsewhere" in {s.topic_name for s in ctl.subscriptions}
        assert "/command" not in {s.topic_name for s in sim.subscriptions}
    finally:
        ctl.destroy_node()
        sim.destroy_node()


@pytest.mark.graph
def test_a_rollout_runs_in_the_start_that_sets_it_going(pair):
    """With the policy held, the start runs all 250 steps; DDS gets copies only while watched."""
    sim, ctl, trampoline, out, session = pair
    ctl.on_policy(_policy(session, 1))
    _start(sim, 1)
    assert len(out["done"]) == 1 and not sim.machine.active
    assert _done(out["done"][0]) == (1, 0, 250)
    assert out["state"] == out["command"] == [] and trampoline.queued() == 0
    sim.pub_state.watch.on = ctl.pub_cmd.watch.on = True  # someone outside subscribes
    ctl.on_policy(_policy(session, 2))
    _start(sim, 2)
    assert len(out["done"]) == 2 and len(out["state"]) == len(out["command"]) == 250
    assert ctl.diag.counts == {} and sim.diag.counts == {}


@pytest.mark.graph
def test_a_late_policy_and_the_resend_timer(pair):
    """A rollout without its policy waits (resent states go unanswered); the policy runs it."""
    sim, ctl, _, out, session = pair
    _start(sim, 1)
    assert sim.machine.active and sim.machine.step == 0 and out["done"] == []
    sim._check_stall()
    sim._check_stall()  # no command for two ticks: the state goes again, to the controller
    assert sim.machine.resends == 1 and sim.machine.step == 0
    ctl.on_policy(_policy(session, 1))
    assert len(out["done"]) == 1 and _done(out["done"][0]) == (1, 0, 250)
    assert ctl.diag.counts == {} and sim.diag.counts == {}


@pytest.mark.graph
def test_a_start_aborts_a_waiting_rollout_and_a_queued_one_follows(pair):
    from cpi2_ros.graph.protocol import DONE_ABORTED

    sim, ctl, _, out, session = pair
    _start(sim, 1)  # its policy never comes
    _start(sim, 2)  # starts now: rollout 1 is aborted
    assert _done(out["done"][0])[:2] == (1, DONE_ABORTED)
    ctl.on_policy(_policy(session, 2))
    ctl.on_policy(_policy(session, 3))  # handed over early
    # rollout 2 ran in the policy's call; the queued start of 3 finds it done and runs at once
    _start(sim, 3, queue=1)
    assert [_done(d) for d in out["done"][1:]] == [(2, 0, 250), (3, 0, 250)]


# ---------------------------------------------------------------- composed graph runs


@pytest.mark.graph
def test_a_recording_learner_sees_every_step_of_a_composed_worker(tmp_path):
    """The learner's recorder is outside the worker's process: it gets every state and command.

    And the numbers are the in-process run's.
    """
    from cpi2_ros.bags import bag_summary

    out = tmp_path / "run"
    code, stdout = cpi2_run(
        *("--rollouts", "20", "--seed", "3", "--out", str(out), "--compose"),
        *("--record", "state", "command", "stiffness"),
    )
    assert code == 0, stdout
    info = json.loads((out / "run.json").read_text())
    assert info["worker_kind"] == "composed" and info["step_reliability"] == "reliable"
    r = json.loads((out / "results.json").read_text())["algorithms"]["cpi2"]
    ref = inprocess_result(20, 3)
    assert r["eval_rollouts"] == ref["eval_rollouts"]
    np.testing.assert_allclose(r["noiseless_cost"], ref["noiseless_cost"], rtol=1e-9, atol=0)
    for bag in sorted((out / "bags").glob("*.mcap")):
        counts = bag_summary(bag)["counts"]
        steps = counts["/rollout/done"] * 250
        assert counts["/state"] == counts["/command"] == counts["/stiffness"] == steps


@pytest.mark.graph
def test_an_outside_subscriber_to_state_sees_every_step(tmp_path):
    """A probe drives a hand-started composed worker rollout by rollout, and watches ``state``.

    Once matched (the first rollout may begin unseen), it sees every state: the reports' numbers.
    """
    import subprocess

    import rclpy
    from std_msgs.msg import Float64MultiArray, UInt64MultiArray

    from cpi2_ros.core.experiment import Session
    from cpi2_ros.core.settings import load_settings
    from cpi2_ros.ros.qos import EVENT_QOS, POLICY_QOS, RECORD_QOS
    from graph_util import BIN, ros_env
    from msg_helpers.raw import DoneDecoder, state_decoder

    domain = fresh_domain_id()
    worker = subprocess.Popen(
        [str(BIN / "worker"), "--ros-args", "-p", "step_reliability:=reliable"],
        env=ros_env(domain),
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    session = Session(load_settings("via-points"), "cpi2", [0])
    states, dones = [], []
    try:
        with rclpy_context(domain) as node:
            sub = node.create_subscription(
                Float64MultiArray, "/state", states.append, RECORD_QOS, raw=True
            )
            node.create_subscription(
                Float64MultiArray, "/rollout/done", dones.append, EVENT_QOS, raw=True
            )
            pub_policy = node.create_publisher(Float64MultiArray, "/policy", POLICY_QOS)
            pub_start = node.create_publisher(UInt64MultiArray, "/rollout/start", EVENT_QOS)
            ex = rclpy.executors.SingleThreadedExecutor(context=node.context)
            ex.add_node(node)

            def spin_until(ready, what):
                end = time.monotonic() + 60
                while not ready():
                    assert time.monotonic() < end, what
                    ex.spin_once(timeout_sec=0.05)

            spin_until(
                lambda: (
                    pub_policy.get_subscription_count()
                    and pub_start.get_subscription_count()
                    and sub.get_publisher_count()
                ),
                "the worker never matched",
            )
            for rid in range(1, 7):
                pub_policy.publish(_policy_msg(session, rid))
                time.sleep(0.05)  # the policy first: no resent state 0
                pub_start.publish(_start_msg(rid))
                if rid == 1:
                    _until_answered(ex, lambda: pub_start.publish(_start_msg(1)), states, dones)
                spin_until(lambda: len(dones) == rid, f"no report of rollout {rid}")
            # the reports can overtake the states in the probe's executor: take what is left
            end = time.monotonic() + 5
            while len(states) < 6 * 250 and time.monotonic() < end:
                ex.spin_once(timeout_sec=0.05)
    finally:
        reap(worker)
    unpack = state_decoder().unpack
    seen: dict[int, list] = {}
    for data in states:
        r, step, *txv = unpack(data)
        seen.setdefault(int(r), []).append((int(step), *txv))
    reports = [DoneDecoder(250).decode(d) for d in dones]
    assert [(r[0], r[1]) for r in reports] == [(rid, 0) for rid in range(1, 7)]
    first = min(seen)
    assert first <= 2 and list(seen) == list(range(first, 7))
    for rid, status, _, rows in reports[first - 1 :]:
        got = np.array(seen[rid])
        # the worker may take the match in mid-rollout: the first rollout seen may lack its start
        steps = list(range(250 - len(got), 250)) if rid == first else list(range(250))
        assert got[:, 0].tolist() == steps, rid
        assert np.array_equal(got[:, 1:], rows[steps, :5])  # t, x, v: what the report says


def _until_answered(ex, send, states: list, dones: list) -> None:
    """Send again every 2 s (for 60 s at most) until a state or a report comes.

    A publisher sees a reader matched before the reader has matched it back: the first start
    may be lost (a second copy of one that came is refused as stale).
    """
    again, end = time.monotonic() + 2.0, time.monotonic() + 60
    while not (dones or states) and time.monotonic() < end:
        if time.monotonic() > again:
            send()
            again += 2.0
        ex.spin_once(timeout_sec=0.05)


def _policy_msg(session, rid):
    from rclpy.serialization import deserialize_message
    from std_msgs.msg import Float64MultiArray

    return deserialize_message(_policy(session, rid), Float64MultiArray)


def _start_msg(rid):
    from std_msgs.msg import UInt64MultiArray

    from cpi2_ros.graph.rollout_guard import start_record

    return UInt64MultiArray(data=start_record(0, rid, 250, 0, 0))
