"""The rollout protocol's guards, without DDS.

Check values, the simulator's start gate, the stall timeout.
"""

import numpy as np
import pytest

from cpi2_ros.core.experiment import Session
from cpi2_ros.core.policies import policy_fields, structure_fields
from cpi2_ros.core.settings import load_settings
from cpi2_ros.graph.rollout_guard import (
    START_FIELDS,
    PolicyRecords,
    StallTimeout,
    StartGate,
    policy_check,
    policy_check_holds,
    start_check,
    start_record,
)


def test_every_field_of_a_start_is_in_its_check():
    rec = start_record(123456789, 42, 250, 10**9, 1)
    assert len(rec) == START_FIELDS and rec[:5] == (42, 250, 10**9, 123456789, 1)
    gate = StartGate(123456789)
    assert gate.judge(list(rec), ()) is None
    for i in range(START_FIELDS):
        for new in (rec[i] ^ 1, rec[i] ^ (1 << 63), 0):
            if new == rec[i]:
                continue
            d = list(rec)
            d[i] = new
            verdict = gate.judge(d, ())
            assert verdict is not None and verdict[0] in (
                "start_check",
                "start_token",
                "start_layout",
            ), (i, new)
    assert start_check(1, 42, 250, 0, 0) != start_check(2, 42, 250, 0, 0)  # keyed by the token


def test_gate_orders_rollout_ids_and_reads_the_token():
    any_learner, mine = StartGate(0), StartGate(7)
    assert (
        any_learner.judge(list(start_record(99, 5, 250, 0, 0)), ()) is None
    )  # token 0: any learner's
    assert mine.judge(list(start_record(99, 5, 250, 0, 0)), ())[0] == "start_token"
    assert mine.judge(list(start_record(7, 5, 250, 0, 0)), (5,))[0] == "start_stale"
    assert mine.judge(list(start_record(7, 5, 250, 0, 1)), (3, 5))[0] == "start_stale"
    assert mine.judge(list(start_record(7, 6, 250, 0, 1)), (3, 5)) is None
    assert mine.judge(list(start_record(7, 6, 250, 0, 0))[:5], ())[0] == "start_layout"
    bad_queue = list(start_record(7, 6, 250, 0, 2))
    assert mine.judge(bad_queue, ())[0] == "start_layout"
    # a stalled rollout gives way to any start whose check holds, but not to a changed one
    assert mine.judge(list(start_record(7, 2, 250, 0, 0)), (5,), stalled=True) is None
    assert (
        mine.judge(list(start_record(7, 5, 250, 0, 0)), (5,), stalled=True)[0] == "start_stale"
    )  # its own copy
    changed = list(start_record(7, 2, 250, 0, 0))
    changed[1] += 1
    assert mine.judge(changed, (5,), stalled=True)[0] == "start_check"


def test_policy_check_covers_names_shapes_values_and_token():
    f = {
        "rollout_id": np.array([3.0]),
        "mu": np.arange(6.0).reshape(3, 2),
        "token": np.array([5.0]),
    }
    c = policy_check(5, f, "cdmp")
    assert c == int(c) and 0 <= c < 2**48
    good = {**f, "check": np.array([c])}
    assert policy_check_holds(5, good, "cdmp")
    assert not policy_check_holds(6, good, "cdmp") and not policy_check_holds(5, good, "dmp")
    assert not policy_check_holds(5, f, "cdmp")  # no check at all
    changed = {**good, "mu": good["mu"].copy()}
    changed["mu"][2, 1] = np.nextafter(5.0, 6.0)
    assert not policy_check_holds(5, changed, "cdmp")
    assert not policy_check_holds(5, {**good, "mu": good["mu"].reshape(2, 3)}, "cdmp")
    assert not policy_check_holds(5, {**good, "mu2": good.pop("mu")}, "cdmp")


@pytest.mark.parametrize(
    "preset,algorithm", [("via-points", "cpi2"), ("via-points", "pi2"), ("coupling", "cpi2")]
)
def test_policy_records_of_a_batch_are_those_of_each_row(preset, algorithm):
    s = Session(load_settings(preset), algorithm, [4])
    records = PolicyRecords(s.policy, 77, structure_fields(s.policy))
    thetas = s.learner.ask()[0].copy()
    thetas[1, -1] = -0.0  # the bytes of each number, not its value
    thetas[2] = np.nextafter(thetas[2], np.inf)
    prepared = records.prepare(thetas) + records.prepare(thetas[:1])
    assert records.prepare(thetas[:0]) == []
    checks, rids = set(), [2**40 if k == 3 else 5 + k for k in range(len(prepared))]
    assert len(prepared) == len(thetas) + 1

    def reference(theta, rid):
        want = policy_fields(s.policy, theta, rid)
        want["token"] = np.array([77.0])
        want["check"] = np.array([policy_check(77, want, s.policy.kind)])
        return want, np.concatenate([a.ravel() for a in want.values()]).astype("<f8").tobytes()

    for theta, one, rid in zip([*thetas, thetas[0]], prepared, rids):
        want, numbers = reference(theta, rid)
        assert records.finish(one, rid) == numbers
        assert records.finish(one, rid + 2**20) == reference(theta, rid + 2**20)[1]  # a re-run
        assert records.finish(one, rid) == numbers  # a prepared record serves every attempt
        assert list(records.fields) == list(want)
        assert all(records.fields[k].shape == want[k].shape for k in want)
        checks.add(float(want["check"][0]))
    assert len(checks) == len(prepared)


def test_stall_timeout_follows_the_median_within_its_bounds():
    st = StallTimeout(cap=10.0)
    assert st.limit() == 10.0 and st.median is None  # nothing measured: the upper bound
    for d in (0.03, 0.031, 0.029):
        st.observe(d)
    assert st.median == pytest.approx(0.03) and st.limit() == 0.6 == pytest.approx(20 * 0.03)
    assert (
        st.limit(attempts=2) == pytest.approx(1.2) and st.limit(attempts=30) == 10.0
    )  # doubles per re-run
    st2 = StallTimeout(cap=10.0)
    for _ in range(5):
        st2.observe(0.001)
    assert st2.limit() == 0.5  # the floor
    for _ in range(200):  # a machine that slowed down: the window forgets the fast rollouts
        st2.observe(2.0)
    assert st2.median == 2.0 and st2.limit() == 10.0 and len(st2._sorted) == 51
