"""The engine worker's protocol without DDS: its reports are the lockstep pair's, bit for bit."""

import numpy as np
import pytest

from cpi2_ros.core.engine import plant_from_settings
from cpi2_ros.core.policies import build_policy, make_policy, policy_fields
from cpi2_ros.core.settings import load_settings
from cpi2_ros.core.validation import Bounds, checked_laws, validate_policy
from cpi2_ros.graph.engine_worker import EngineWorker
from cpi2_ros.graph.protocol import (
    DONE_ABORTED,
    DONE_INVALID_COMMAND,
    DONE_INVALID_STATE,
    DONE_OK,
    NS,
)
from cpi2_ros.graph.rollout_guard import policy_check, start_record

TOKEN = 4242


class Rig:
    """An engine worker for a task's settings, and the records a learner would send it."""

    def __init__(self, task="via-points", bounds=Bounds()):
        self.s = load_settings(task)
        self.policy, self.theta0 = make_policy(self.s, "cdmp")
        self.plant = plant_from_settings(self.s)
        p = self.s["plant"]
        self.x0, self.v0 = p["x0"], p["v0"]
        self.rejected = []
        self.w = EngineWorker(
            self.plant,
            self.x0,
            self.v0,
            bounds,
            TOKEN,
            lambda c, r: self.rejected.append(c),
        )
        self.w.policy_bounds = Bounds(max_stiffness=self.s["policy"]["max_stiffness"])
        self.n = self.policy.basis.n_steps

    def theta(self, k):
        return self.theta0 + 0.002 * np.random.default_rng(k).standard_normal(self.theta0.shape)

    def fields(self, rid, theta, token=TOKEN):
        f = policy_fields(self.policy, theta, rid)
        f["token"] = np.array([float(token)])
        f["check"] = np.array([policy_check(token, f, self.policy.kind)])
        return f

    def start(self, rid, floor=0, queue=0, n=None):
        return list(start_record(TOKEN, rid, self.n if n is None else n, floor, queue))

    def lockstep(self, rid, theta, t_first):
        """Return what a simulator and a controller report for this rollout (their steps)."""
        f = {k: v for k, v in self.fields(rid, theta).items() if k not in ("token", "check")}
        checked = validate_policy(self.policy.kind, f, self.w.policy_bounds)
        policy = build_policy(self.policy.kind, checked["structure"])
        sch = policy.schedules(policy.join(checked["params"])[None])
        S = np.concatenate([sch.K[0].reshape(self.n, 4), sch.x_ref[0], sch.v_ref[0]], 1).tolist()
        f = self.plant.field
        mdt, field = (self.plant.mass, self.plant.damping, self.plant.dt), f and f.params
        command, step = checked_laws(2)  # what the controller and simulator machines call
        xv, rows, t, bounds = (*self.x0, *self.v0), [], t_first, Bounds()
        for i in range(self.n):
            a = command(*S[i], policy.kappa, *xv, bounds)
            rows.extend((t / NS, *xv, *a))
            xv = step(*mdt, *xv, *a, bounds, field)
            t += int(round(self.plant.dt * NS))
        return xv, rows


@pytest.mark.parametrize("task", ["via-points", "coupling"])  # coupling: a force field
def test_reports_are_the_lockstep_pairs_bit_for_bit(task):
    rig = Rig(task)
    dt = int(round(rig.plant.dt * NS))
    t = 0
    for rid, floor in ((1, 0), (2, 0), (5, 10**9)):  # sim time runs on, or jumps to the floor
        th = rig.theta(rid)
        assert rig.w.on_policy(rig.policy.kind, rig.fields(rid, th), 0.0) == []
        (r,) = rig.w.on_start(rig.start(rid, floor), 0.0)
        t_first = max(t, floor) + dt
        final, rows = rig.lockstep(rid, th, t_first)
        assert (r.rollout_id, r.status) == (rid, DONE_OK)
        assert r.rows.tolist() == rows and r.final == final  # exact equality of every float
        t = r.t_end_ns
        assert t == t_first + rig.n * dt
    assert rig.rejected == []


def test_a_start_waits_for_its_policy_and_a_queued_one_follows():
    rig = Rig()
    assert rig.w.on_start(rig.start(1), 0.0) == []  # its policy is on the way
    assert rig.w.on_start(rig.start(2, queue=1), 0.0) == []
    assert rig.w.on_policy(rig.policy.kind, rig.fields(2, rig.theta(2)), 0.0) == []
    reports = rig.w.on_policy(rig.policy.kind, rig.fields(1, rig.theta(1)), 0.0)
    assert [(r.rollout_id, r.status) for r in reports] == [(1, DONE_OK), (2, DONE_OK)]
    assert reports[1].rows[0] > reports[0].rows[-7]  # the second began after the first ended
    assert rig.rejected == []


def test_refused_records_and_a_replaced_start():
    rig = Rig()
    k = rig.policy.kind
    assert rig.w.on_policy(k, rig.fields(1, rig.theta(1), token=99), 0.0) == []
    bad = rig.fields(1, rig.theta(1))
    bad["mu"] = bad["mu"] + 1e-3  # its check no longer holds
    assert rig.w.on_policy(k, bad, 0.0) == []
    assert rig.rejected == ["policy_token", "policy_check"]
    assert rig.w.on_start(rig.start(3), 0.0) == []  # waits for a policy that never comes
    assert rig.w.on_start(rig.start(3), 0.0) == []  # its copy acts not
    assert rig.rejected[-1] == "start_stale"
    assert rig.w.on_policy(k, rig.fields(2, rig.theta(2)), 0.0) == []  # older than the start
    assert rig.rejected[-1] == "policy_stale"
    (aborted,) = rig.w.on_start(rig.start(4), 0.0)  # a newer start replaces the waiting one
    assert (aborted.rollout_id, aborted.status, aborted.rows.tolist()) == (3, DONE_ABORTED, [])
    (r,) = rig.w.on_policy(k, rig.fields(4, rig.theta(4)), 0.0)
    assert (r.rollout_id, r.status) == (4, DONE_OK)
    assert rig.w.on_policy(k, rig.fields(4, rig.theta(4)), 0.0) == []  # already run
    assert rig.rejected[-1] == "policy_stale"


@pytest.mark.parametrize(
    "bounds,status,category",
    [
        (Bounds(max_acceleration=5.0), DONE_INVALID_COMMAND, "command_range"),
        (Bounds(max_velocity=0.05), DONE_INVALID_STATE, "state_range"),
    ],
)
def test_a_rollout_beyond_the_bounds_reports_the_steps_before(bounds, status, category):
    rig = Rig(bounds=bounds)
    th = rig.theta(1)
    rig.w.on_policy(rig.policy.kind, rig.fields(1, th), 0.0)
    (r,) = rig.w.on_start(rig.start(1), 0.0)
    _, rows = Rig().lockstep(1, th, int(round(rig.plant.dt * NS)))
    steps = len(r.rows) // 7
    assert r.status == status and rig.rejected == [category]
    assert 0 < steps < rig.n and r.rows.tolist() == rows[: 7 * steps]
    a = np.array(rows).reshape(-1, 7)
    if status == DONE_INVALID_COMMAND:
        assert np.all(np.abs(a[:steps, 5:]) <= 5.0) and np.any(np.abs(a[steps, 5:]) > 5.0)
    assert r.final == tuple(a[steps, 1:5])  # the state the refused step started from


def test_a_start_longer_than_its_policy_is_refused():
    rig = Rig()
    rig.w.on_policy(rig.policy.kind, rig.fields(1, rig.theta(1)), 0.0)
    (r,) = rig.w.on_start(rig.start(1, n=rig.n + 1), 0.0)
    assert (
        r.status == DONE_INVALID_COMMAND
        and r.rows.tolist() == []
        and rig.rejected == ["state_order"]
    )
