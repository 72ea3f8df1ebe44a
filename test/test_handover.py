"""Rollouts back to back, node by node in-process.

The simulator's queued start and the controller's policies handed over early (no DDS traffic is
needed: publishers are captured).  Over 500 lines: every hand-over case of both nodes, sharing
the captured nodes and their message builders.
"""

import math
import os

import numpy as np
import pytest
from rclpy.serialization import deserialize_message, serialize_message
from std_msgs.msg import UInt64MultiArray

from cpi2_ros.graph.protocol import NS
from msg_helpers import (
    fill_command,
    fill_state,
    make_command_msg,
    make_state_msg,
    pack_record,
    parse_done,
)

pytestmark = pytest.mark.graph  # every test here starts ROS 2 nodes
N = 5


@pytest.fixture(scope="module")
def ros():
    import rclpy
    from rclpy.context import Context

    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    ctx = Context()
    rclpy.init(context=ctx, domain_id=91)
    yield ctx
    ctx.try_shutdown()


def _capture(pub, sink):
    """Keep what ``pub`` publishes, as messages.

    The per-step topics go out as serialized bytes, which must deserialize to the publisher's type.
    """
    pub.publish = lambda msg: sink.append(
        deserialize_message(msg, pub.msg_type) if isinstance(msg, bytes) else msg
    )


@pytest.fixture
def sim(ros):
    from cpi2_ros.ros.simulator_node import SimulatorNode

    node = SimulatorNode(context=ros)
    node.out = {"state": [], "done": []}
    _capture(node.pub_state, node.out["state"])
    _capture(node.pub_done, node.out["done"])
    yield node
    node.destroy_node()


def _start(node, rid, queue=0, n=N, token=0):
    from cpi2_ros.graph.rollout_guard import start_record

    node.on_start(serialize_message(UInt64MultiArray(data=start_record(token, rid, n, 0, queue))))


def _answer(node, steps):
    """Answer the simulator's last ``steps`` states with zero commands."""
    cmd = make_command_msg()
    for _ in range(steps):
        node.on_command(serialize_message(fill_command(cmd, node.machine.t_ns, (0.5, -0.5))))


def test_queued_start_waits_for_the_running_rollout(sim):
    _start(sim, 1, queue=1)  # idle: queued or not, it starts at once
    assert sim.machine.active and sim.machine.rollout_id == 1 and len(sim.out["state"]) == 1
    _answer(sim, 2)
    _start(sim, 2, queue=1)
    assert sim.machine.rollout_id == 1 and sim.machine.step == 2  # still rollout 1
    _answer(sim, N - 2)
    done = [parse_done(m) for m in sim.out["done"]]
    assert [(r, s, len(rows)) for r, s, _, rows in done] == [(1, 0, N)]
    assert (
        sim.machine.active and sim.machine.rollout_id == 2 and sim.machine.step == 0
    )  # started by the end of rollout 1
    last = sim.out["state"][-1].data
    assert (
        list(last[:2]) == [2.0, 0.0] and last[2] * NS > done[0][3][-1, 0] * NS
    )  # state 0, later in sim time
    _answer(sim, N)
    assert [parse_done(m)[:2] for m in sim.out["done"]] == [
        (1, 0),
        (2, 0),
    ] and not sim.machine.active


def test_a_start_now_aborts_and_drops_the_queued_one(sim):
    _start(sim, 1)
    _start(sim, 2, queue=1)
    _start(sim, 3, queue=0)
    assert [parse_done(m)[:2] for m in sim.out["done"]] == [(1, 3)]  # rollout 1 aborted
    assert sim.machine.rollout_id == 3
    _answer(sim, N)
    assert [parse_done(m)[0] for m in sim.out["done"]] == [1, 3]  # rollout 2 never ran
    assert not sim.machine.active


def test_a_bad_queue_flag_is_refused(sim):
    _start(sim, 1, queue=2)
    assert not sim.machine.active and sim.diag.counts.get("start_layout") == 1


def _mutations(record):
    """Every copy of a start record with one field changed (small and large changes)."""
    for i in range(len(record)):
        for delta in (1, -1, 2**40):
            d = list(record)
            d[i] = (d[i] + delta) % 2**64
            yield i, d


def test_a_changed_copy_of_a_start_aborts_nothing(sim):
    """Check that copies of a captured start change nothing.

    Each field changed (token kept or not), or the start sent again unchanged: the running rollout
    goes on, nothing is queued, each copy is counted.
    """
    from cpi2_ros.graph.rollout_guard import start_record

    _start(sim, 5)
    _answer(sim, 2)
    for queue in (0, 1):
        captured = start_record(0, 6, N, 0, queue)
        copies = [d for _, d in _mutations(captured)] + [list(start_record(0, 5, N, 0, queue))]
        for d in copies:
            sim.on_start(serialize_message(UInt64MultiArray(data=d)))
            assert (
                sim.machine.active
                and sim.machine.rollout_id == 5
                and sim.machine.step == 2
                and sim.machine.queued is None
            ), d
    assert sim.out["done"] == [] and sum(sim.diag.counts.values()) == 2 * (3 * 6 + 1)
    assert set(sim.diag.counts) <= {"start_check", "start_stale", "start_layout"}, sim.diag.counts
    # a stalled rollout gives way to other valid starts, not to a copy of its own or a changed
    # layout
    sim._check_stall()
    sim._check_stall()
    assert sim.machine.stalled
    own = UInt64MultiArray(data=start_record(0, 5, N, 0, 0))
    offset = UInt64MultiArray(data=start_record(0, 4, N, 0, 0))
    offset.layout.data_offset = 1
    for m in (own, offset):
        sim.on_start(serialize_message(m))
        assert sim.machine.active and sim.machine.rollout_id == 5 and sim.out["done"] == []
    _answer(sim, 1)
    _start(sim, 6, queue=1)  # the learner's own start is taken
    assert sim.machine.queued == (6, N, 0)


def test_starts_must_carry_newer_rollout_ids(sim):
    _start(sim, 3)
    _start(sim, 2)  # an older id: no abort
    _start(sim, 3, queue=1)
    assert (
        sim.machine.rollout_id == 3
        and sim.machine.queued is None
        and sim.diag.counts == {"start_stale": 2}
    )
    _start(sim, 4, queue=1)
    _start(sim, 4)  # a copy of the queued one
    assert (
        sim.machine.rollout_id == 3
        and sim.machine.queued[0] == 4
        and sim.diag.counts["start_stale"] == 3
    )
    _answer(sim, N)
    assert sim.machine.rollout_id == 4 and sim.machine.active
    _answer(sim, N)
    assert not sim.machine.active
    _start(sim, 1)  # idle: any id whose check holds (a resumed learner counts from its checkpoint)
    assert sim.machine.active and sim.machine.rollout_id == 1


def test_a_changed_copy_of_a_policy_is_refused(ctl):
    """Check that a policy with any number changed by one ulp never reaches the schedules.

    The copy keeps the token; the original is taken.
    """
    from cpi2_ros.core.experiment import Session
    from cpi2_ros.core.settings import load_settings

    session = Session(load_settings("via-points"), "cpi2", [0])
    good = _policy_bytes(session, 2, token=77)
    msg_type = ctl._policy_decoder._type
    n = len(deserialize_message(good, msg_type).data)
    for j in range(n):
        m = deserialize_message(good, msg_type)
        m.data[j] = np.nextafter(m.data[j], np.inf)
        ctl.on_policy(serialize_message(m))
    assert ctl.machine.schedule is None and ctl.machine.upcoming == {}
    assert sum(ctl.diag.counts.values()) == n and set(ctl.diag.counts) <= {
        "policy_check",
        "policy_token",
    }
    assert ctl.diag.counts["policy_check"] >= n - 1  # all but the token itself
    ctl.on_policy(good)
    assert ctl.rollout_id == 2 and sum(ctl.diag.counts.values()) == n


@pytest.fixture
def ctl(ros):
    from cpi2_ros.ros.impedance_controller_node import ImpedanceControllerNode

    node = ImpedanceControllerNode(context=ros)
    node.out = []
    _capture(node.pub_cmd, node.out)
    yield node
    node.destroy_node()


def _policy_bytes(session, rid, scale=1.0, token=0):
    """Return a policy record as the learner sends it: with the token and the check value."""
    from cpi2_ros.core.policies import policy_fields
    from cpi2_ros.graph.rollout_guard import policy_check

    f = policy_fields(session.policy, session.learner.mean[0] * scale, rid)
    f["token"] = np.array([float(token)])
    f["check"] = np.array([policy_check(token, f, session.policy.kind)])
    return serialize_message(pack_record(session.policy.kind, f))


def test_controller_keeps_a_later_policy_until_its_first_state(ctl):
    from cpi2_ros.core.experiment import Session
    from cpi2_ros.core.settings import load_settings

    session = Session(load_settings("via-points"), "cpi2", [0])
    n = session.policy.basis.n_steps
    st = make_state_msg()

    def state(rid, step, t_ns):
        ctl.on_state(
            serialize_message(fill_state(st, rid, step, t_ns / NS, (0.01 * step, 0.0), (0.1, 0.0)))
        )

    ctl.on_policy(_policy_bytes(session, 1))
    state(1, 0, 2_000_000)
    ctl.on_policy(_policy_bytes(session, 2, scale=0.9))  # handed over while rollout 1 runs
    ctl.on_policy(_policy_bytes(session, 3, scale=0.8))
    assert ctl.rollout_id == 1
    for i in range(1, n):
        state(1, i, 2_000_000 * (i + 1))
    assert ctl.rollout_id == 1 and len(ctl.out) == n and ctl.diag.counts == {}
    t0 = 2_000_000 * (n + 2)
    state(3, 0, t0)  # the simulator skipped rollout 2 (it was re-run elsewhere): 3 takes over
    assert ctl.rollout_id == 3 and len(ctl.out) == n + 1 and 2 not in ctl.machine.upcoming
    # the command follows policy 3's own schedule
    sch = session.policy.schedules((session.learner.mean[0] * 0.8)[None])
    K, xr = sch.K[0, 0], sch.x_ref[0, 0]
    want = K @ (xr - np.array([0.0, 0.0])) + session.policy.kappa * (
        sch.v_ref[0, 0] - np.array([0.1, 0.0])
    )
    got = deserialize_message(serialize_message(ctl.out[-1]), type(ctl.out[-1])).accel.linear
    np.testing.assert_allclose([got.x, got.y], want, rtol=1e-12)
    state(2, 0, t0 + 2_000_000)
    assert ctl.diag.counts.get("state_stale") == 1  # older than the current rollout


def _state_sender(ctl):
    """Return ``state(rid, step, t_ns)``: the controller takes a state at rest at the origin."""
    st = make_state_msg()

    def state(rid, step, t_ns):
        ctl.on_state(
            serialize_message(fill_state(st, rid, step, t_ns / NS, (0.0, 0.0), (0.0, 0.0)))
        )

    return state


def test_a_policy_after_the_handed_over_one_does_not_overtake_it(ctl):
    """Rollout 1 has ended, rollout 2 was handed over early but has not begun.

    The policy of rollout 3 (handed over next) must not replace it: 2's states are answered, not
    refused.
    """
    from cpi2_ros.core.experiment import Session
    from cpi2_ros.core.settings import load_settings

    session = Session(load_settings("via-points"), "cpi2", [0])
    n = session.policy.basis.n_steps
    state = _state_sender(ctl)
    ctl.on_policy(_policy_bytes(session, 1))
    ctl.on_policy(_policy_bytes(session, 2, scale=0.9))
    for i in range(n):
        state(1, i, 2_000_000 * (i + 1))
    ctl.on_policy(_policy_bytes(session, 3, scale=0.8))  # rollout 1 is over, 2 has not begun
    state(2, 0, 2_000_000 * (n + 2))
    assert ctl.rollout_id == 2 and len(ctl.out) == n + 1 and ctl.diag.counts == {}
    assert 3 in ctl.machine.upcoming


def test_a_state_copy_with_another_rollout_id_does_not_move_the_controller_on(ctl):
    """Check copies of the running rollout's states with the rollout id changed.

    The id is the one handed over early (or a later one): the controller stays on its rollout and
    answers its next state; only the next rollout's own first state (later in sim time) moves it
    on.
    """
    from cpi2_ros.core.experiment import Session
    from cpi2_ros.core.settings import load_settings

    session = Session(load_settings("via-points"), "cpi2", [0])
    state = _state_sender(ctl)
    ctl.on_policy(_policy_bytes(session, 1))
    ctl.on_policy(_policy_bytes(session, 2, scale=0.9))
    state(1, 0, 2_000_000)
    state(1, 1, 4_000_000)
    for rid, step, t in (
        (2, 1, 4_000_000),
        (2, 0, 2_000_000),
        (2, 0, 4_000_000),
        (9, 0, 4_000_000),
    ):
        state(rid, step, t)
        assert ctl.rollout_id == 1 and ctl.machine.pending is None, (rid, step, t)
    assert ctl.diag.counts == {"state_order": 4} and len(ctl.out) == 2
    state(1, 2, 6_000_000)
    assert ctl.rollout_id == 1 and len(ctl.out) == 3  # rollout 1 goes on
    state(2, 0, 10_000_000)
    assert ctl.rollout_id == 2 and len(ctl.out) == 4


def test_a_state_without_an_answer_is_sent_again(sim):
    """Check that the simulator sends a state again after about resend_s without a command.

    A fresh graph may lose the first state (the simulator and the controller have not matched
    yet).
    """
    sim._check_stall()
    assert sim.out["state"] == [] and sim.machine.resends == 0  # idle: nothing to resend
    _start(sim, 1)
    first = list(sim.out["state"][-1].data)
    sim._check_stall()  # the first tick only notes where the rollout is
    assert len(sim.out["state"]) == 1
    sim._check_stall()  # no progress since the last tick: resend
    assert len(sim.out["state"]) == 2 and sim.machine.resends == 1
    assert list(sim.out["state"][-1].data) == first
    _answer(sim, 1)  # progress: the next tick does not resend
    sim._check_stall()
    assert len(sim.out["state"]) == 3 and sim.machine.resends == 1
    _answer(sim, N - 1)
    sim._check_stall()
    sim._check_stall()
    assert not sim.machine.active and sim.machine.resends == 1 and len(sim.out["done"]) == 1


def test_controller_answers_a_resent_state_again(ros):
    from cpi2_ros.core.experiment import Session
    from cpi2_ros.core.settings import load_settings
    from cpi2_ros.ros.impedance_controller_node import ImpedanceControllerNode

    node = ImpedanceControllerNode(context=ros)
    sent = []
    node.pub_cmd.publish = lambda msg: sent.append(
        msg if isinstance(msg, bytes) else serialize_message(msg)
    )
    try:
        session = Session(load_settings("via-points"), "cpi2", [0])
        st = make_state_msg()

        def state(step, x):
            node.on_state(
                serialize_message(
                    fill_state(st, 1, step, 2_000_000 * (step + 1) / NS, (x, 0.0), (0.1, 0.0))
                )
            )

        node.on_policy(_policy_bytes(session, 1))
        state(0, 0.0)
        state(1, 0.01)
        state(1, 0.01)  # sent again: the same command again, and no rejection
        from msg_helpers.raw import command_decoder

        cmds = [
            command_decoder().decode(b) for b in sent
        ]  # (stamp, values); the padding bytes may differ
        assert len(sent) == 3 and cmds[2][0] == cmds[1][0] != cmds[0][0]
        assert np.array_equal(cmds[2][1], cmds[1][1])
        assert node.diag.counts == {}
        state(0, 0.0)  # an older step than the last answered one is still refused
        assert len(sent) == 3 and node.diag.counts.get("state_order") == 1
        state(2, 0.02)
        assert len(sent) == 4
    finally:
        node.destroy_node()


def test_simulator_parameters_change_between_rollouts_only(sim):
    """Rclpy publishes a parameter event with the node's own clock: the node must not shadow it."""
    from rclpy.parameter import Parameter

    assert sim.set_parameters([Parameter("mass", value=2.0)])[0].successful
    assert sim.plant.mass == 2.0
    _start(sim, 1)
    res = sim.set_parameters([Parameter("mass", value=3.0)])[0]
    assert not res.successful and "during a rollout" in res.reason and sim.plant.mass == 2.0


def test_the_expected_next_state_is_checked_like_any_other(ctl):
    """The controller takes the state its last command leads to by a short path.

    A bad value, a wrong time or a step past the end must still be refused there, and each command
    must be the impedance law of the state it answers.
    """
    from cpi2_ros.core.dynamics import impedance_command_xy
    from cpi2_ros.core.experiment import Session
    from cpi2_ros.core.settings import load_settings
    from msg_helpers.raw import command_decoder

    session = Session(load_settings("via-points"), "cpi2", [0])
    n = session.policy.basis.n_steps
    sch = session.policy.schedules(session.learner.mean[0][None])
    st = make_state_msg()
    dec = command_decoder()
    sent = []
    ctl.pub_cmd.publish = lambda b: sent.append(dec.decode(b))

    def state(step, t_ns, x=(0.0, 0.0), rid=1):
        ctl.on_state(serialize_message(fill_state(st, rid, step, t_ns / NS, x, (0.1, -0.1))))

    ctl.on_policy(_policy_bytes(session, 1))
    state(0, 2_000_000)
    state(1, 4_000_000, (math.nan, 0.0))  # the expected ids and time, a non-finite position
    state(1, 4_000_000, (1e6, 0.0))  # beyond max_position
    assert len(sent) == 1 and ctl.diag.counts == {"state_nonfinite": 1, "state_range": 1}
    state(1, 4_000_001)  # 1 ns late
    assert len(sent) == 1 and ctl.diag.counts["state_time"] == 1
    for i in range(1, n):
        state(i, 2_000_000 * (i + 1), (0.001 * i, -0.002 * i))
    assert len(sent) == n and set(ctl.diag.counts) == {
        "state_nonfinite",
        "state_range",
        "state_time",
    }
    state(n, 2_000_000 * (n + 1))  # no step n: the rollout is over
    assert len(sent) == n and ctl.diag.counts["state_order"] == 1
    for i, (stamp, values) in enumerate(sent):
        K, xr, vr = sch.K[0, i], sch.x_ref[0, i], sch.v_ref[0, i]
        want = impedance_command_xy(
            *K.ravel(), *xr, *vr, session.policy.kappa, 0.001 * i, -0.002 * i, 0.1, -0.1
        )
        assert stamp == 2_000_000 * (i + 1) and values[:2].tolist() == list(want)


def test_a_stalled_rollout_gives_way_to_any_valid_start(sim):
    """Check that a start whose rollout cannot run does not wedge the simulator.

    The start has a high rollout id and no controller answers it: once its state has gone
    unanswered and been sent again, a start with a lower id (a restarted learner's) takes over.
    """
    _start(sim, 10**9)
    _start(sim, 7)
    assert sim.machine.rollout_id == 10**9 and sim.diag.counts == {"start_stale": 1}
    sim._check_stall()
    sim._check_stall()  # no command for two ticks: the state goes out again
    assert sim.machine.resends == 1
    _start(sim, 7)
    assert (
        sim.machine.rollout_id == 7
        and sim.machine.step == 0
        and [parse_done(m)[:2] for m in sim.out["done"]] == [(10**9, 3)]
    )
    _answer(sim, 1)  # progress: ids must increase again
    _start(sim, 6)
    assert sim.machine.rollout_id == 7 and sim.diag.counts == {"start_stale": 2}


def test_an_aborted_rollout_is_sent_again_at_once(ros, tmp_path):
    """A report that the running rollout was aborted (another start took the worker).

    The learner re-queues it and sends it again in the same callback, with a new rollout id, not
    after a timeout.
    """
    from rclpy.parameter import Parameter

    from msg_helpers import make_done_msg
    from msg_helpers.raw import start_decoder

    from cpi2_ros.graph.protocol import DONE_ABORTED
    from cpi2_ros.ros.learner_node import LearnerNode

    node = LearnerNode(
        context=ros,
        parameter_overrides=[
            Parameter("out_dir", value=str(tmp_path / "run")),
            Parameter("rollouts", value=10),
            Parameter("write_figures", value=False),
        ],
    )
    try:
        w = node.workers[0]
        w.ready = lambda: True
        sent, dec = [], start_decoder()
        w.pub_start.publish = lambda b: sent.append(dec.decode(b)[1].tolist())
        w.pub_policy.publish = lambda b: None
        node._started = True
        node._advance()
        assert [(d[0], d[4]) for d in sent] == [(1, 0), (2, 1)]  # rollout 1 runs, 2 is handed over
        job = node.sched.current(0)
        assert (job.epoch, job.index, job.attempts) == (0, 0, 1)
        rows = [0.002, 0.0, 0.0, 0.0, 0.0, 1.0, 1.0]  # one step done before the abort
        node.on_done(
            w, serialize_message(make_done_msg(1, DONE_ABORTED, (0.0, 0.0, 0.0, 0.0), rows))
        )
        assert [(d[0], d[4]) for d in sent[2:]] == [(3, 0), (4, 1)]  # sent again at once, both
        assert (
            node.sched.current(0) is job
            and job.attempts == 2
            and node.sched.queued(0).index == 1
            and node.sched.reruns == 2
        )
        assert np.array_equal(node.sched.current(0).theta, job.theta)
    finally:
        node.destroy_node()
