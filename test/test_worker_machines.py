"""The worker's state machines (no ROS): the simulator and the controller in lockstep, in-process.

A whole rollout driven machine to machine equals the core engine's rollout of the same policy,
bit for bit, in D = 1, 2 and 3; starts, commands, states, policies and bound changes are
refused or applied as the nodes' protocol says.
"""

import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given
from hypothesis import settings as hyp_settings
from hypothesis import strategies as st

from cpi2_ros.core.dynamics import ForceField, PointMass, impedance_command
from cpi2_ros.core.engine import plant_from_settings, run_policy
from cpi2_ros.core.laws import laws
from cpi2_ros.core.experiment import Session
from cpi2_ros.core.policies import policy_fields
from cpi2_ros.core.settings import load_settings, n_dof
from cpi2_ros.core.validation import Bounds, ValidationError, validate_command, validate_state
from cpi2_ros.graph.controller import ControllerMachine, Schedule
from cpi2_ros.graph.protocol import DONE_ABORTED, DONE_INVALID_STATE, DONE_OK, NS
from cpi2_ros.graph.rollout_guard import policy_check, start_record
from cpi2_ros.graph.simulator import SimulatorMachine

ROOT = Path(__file__).resolve().parents[1]
PRESETS = ROOT / "config" / "presets"
CASES = {
    "via-points D=2": ("via-points", None),
    "coupling D=2 (force field)": ("coupling", None),
    "via-points D=1": ("via-points", PRESETS / "via-points-1d.yaml"),
    "via-points D=3": ("via-points", PRESETS / "via-points-3d.yaml"),
    "coupling D=3 (force field)": ("coupling", PRESETS / "coupling-3d.yaml"),
    "via-points D=2 (DMP)": ("via-points", None),
}
TOKEN = 77


def policy_record(session, theta, rid, token=TOKEN):
    """Return the policy fields the learner sends for rollout ``rid``, token and check included."""
    f = policy_fields(session.policy, theta, rid)
    f["token"] = np.array([float(token)])
    f["check"] = np.array([policy_check(token, f, session.policy.kind)])
    return session.policy.kind, f


def machines(settings, token=TOKEN, **bounds):
    p = settings["plant"]
    sim = SimulatorMachine(
        plant_from_settings(settings), p["x0"], p["v0"], Bounds(**bounds), token
    )
    ctl = ControllerMachine(
        n_dof(settings), Bounds(max_stiffness=settings["policy"]["max_stiffness"]), token
    )
    return sim, ctl


def lockstep(sim, ctl, rid, n, queue=0, floor=0):
    """Run rollout ``rid`` from its start to its report; return the simulator's events."""
    events = sim.start(start_record(TOKEN, rid, n, floor, queue))
    seen = []
    while True:
        state = [e for e in events if e[0] == "state"]
        seen += [e for e in events if e[0] != "state"]
        if not state:
            return seen
        _, r, s, t_ns, xv = state[-1]
        while True:
            a = ctl.state(float(r), float(s), t_ns / NS, list(xv))
            assert a is not None, ctl.drain()
            y = sim.command(ctl.last_stamp, list(a))
            if y is None:
                events = sim.drain()
                break
            s, t_ns, xv = sim.step, sim.t_ns, y


def rows_of(done, D):
    return np.array(done[4]).reshape(-1, 1 + 3 * D)


@pytest.mark.parametrize("case", list(CASES))
def test_a_whole_rollout_equals_the_core_engine_bit_for_bit(case):
    task, config = CASES[case]
    settings = load_settings(task, config)
    algorithm = "pi2" if "DMP" in case else "cpi2"
    session = Session(settings, algorithm, [0])
    D, N = n_dof(settings), session.policy.basis.n_steps
    rng = np.random.default_rng(1)
    theta = session.learner.mean[0] + 0.01 * rng.standard_normal(session.learner.mean[0].shape)
    sim, ctl = machines(settings)
    assert ctl.policy(*policy_record(session, theta, 1)) == []
    events = lockstep(sim, ctl, 1, N)
    done = [e for e in events if e[0] == "done"]
    assert len(done) == 1 and done[0][1:3] == (1, DONE_OK) and done[0][5] == N
    rows = rows_of(done[0], D)
    x0, v0 = settings["plant"]["x0"], settings["plant"]["v0"]
    for engine in ("numpy", "auto"):
        traj = run_policy(session.policy, theta[None], session.plant, x0, v0, engine)
        assert np.array_equal(rows[:, 1 : 1 + D], traj.x[0, :-1]), engine
        assert np.array_equal(rows[:, 1 + D : 1 + 2 * D], traj.v[0, :-1]), engine
        assert np.array_equal(rows[:, 1 + 2 * D :], traj.a[0]), engine
        assert list(done[0][3]) == [*traj.x[0, -1], *traj.v[0, -1]], engine
    dt_ns = int(round(settings["plant"]["dt"] * NS))
    assert [int(round(t * NS)) for t in rows[:3, 0]] == [dt_ns, 2 * dt_ns, 3 * dt_ns]


@pytest.mark.slow
def test_machines_import_no_ros():
    """The machines, the core and a whole rollout in a fresh interpreter load no rclpy."""
    code = (
        "import sys; sys.path.insert(0, 'test');"
        "import test_worker_machines as t;"
        "t.test_a_whole_rollout_equals_the_core_engine_bit_for_bit('via-points D=3');"
        "assert 'rclpy' not in sys.modules, 'rclpy imported';"
        "assert not any(m.startswith(('rclpy', 'msg_helpers')) for m in sys.modules);"
        "print('no ros')"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=300
    )
    assert out.returncode == 0 and out.stdout.strip() == "no ros", out.stderr


@pytest.fixture(scope="module")
def plane():
    settings = load_settings("via-points")
    return settings, Session(settings, "cpi2", [0])


def test_rollouts_back_to_back_queue_and_abort(plane):
    settings, session = plane
    N = session.policy.basis.n_steps
    sim, ctl = machines(settings)
    theta = session.learner.mean[0]
    ctl.policy(*policy_record(session, theta, 1))
    ctl.policy(*policy_record(session, theta, 2))  # handed over early: kept for rollout 2
    assert ctl.rollout_id == 1 and list(ctl.upcoming) == [2]
    first = lockstep(sim, ctl, 1, N)
    assert [e[0] for e in first] == ["clock", "clock", "done"]
    second = lockstep(sim, ctl, 2, N)
    assert second[-1][1:3] == (2, DONE_OK) and ctl.rollout_id == 2
    assert rows_of(second[-1], 2)[0, 0] > rows_of(first[-1], 2)[-1, 0]  # sim time runs on
    sim.start(start_record(TOKEN, 3, N, 0, 0))
    assert sim.start(start_record(TOKEN, 4, N, 0, 1)) == [] and sim.queued[0] == 4
    events = sim.start(start_record(TOKEN, 5, N, 0, 0))  # now: 3 aborted, 4 dropped
    assert [e[:3] for e in events if e[0] == "done"] == [("done", 3, DONE_ABORTED)]
    assert sim.rollout_id == 5 and sim.queued is None
    assert sim.start(start_record(TOKEN, 5, N, 0, 0))[0][:2] == ("reject", "start_stale")


def test_refusals_name_their_category(plane):
    settings, session = plane
    sim, ctl = machines(settings)
    kind, f = policy_record(session, session.learner.mean[0], 1, token=5)
    assert ctl.policy(kind, f)[0][:2] == ("reject", "policy_token")
    kind, f = policy_record(session, session.learner.mean[0], 1)
    f["check"] = f["check"] + 1.0
    assert ctl.policy(kind, f)[0][:2] == ("reject", "policy_check")
    assert sim.start(start_record(TOKEN, 1, 0, 0, 0))[0][:2] == ("reject", "start_range")
    assert sim.command(0, [0.0, 0.0]) is None
    assert sim.drain()[0][:2] == ("reject", "command_stale")
    sim.start(start_record(TOKEN, 1, 5, 0, 0))
    assert sim.command(sim.t_ns, [math.nan, 0.0]) is None
    events = sim.drain()
    assert events[0][:2] == ("reject", "command_nonfinite") and events[1][2] == 1  # invalid
    assert ctl.state(1.0, 0.0, 0.002, [0.0, 0.0, 0.0, 0.0]) is None  # no policy yet: held
    assert ctl.pending is not None and ctl.drain() == []


def test_simulator_bounds_apply_from_the_next_step(plane):
    settings, _ = plane
    sim, _ = machines(settings)
    sim.start(start_record(TOKEN, 1, 10, 0, 0))
    assert sim.command(sim.t_ns, [100.0, 0.0]) is not None  # 0.2 m/s after one step
    sim.set_bounds(max_velocity=0.3)
    assert sim.command(sim.t_ns, [100.0, 0.0]) is None  # 0.4 m/s: beyond the new bound
    events = sim.drain()
    assert events[0][1] == "state_range" and events[-1][:3] == ("done", 1, DONE_INVALID_STATE)
    sim.set_bounds(max_steps=5)
    assert sim.start(start_record(TOKEN, 2, 6, 0, 0))[0][:2] == ("reject", "start_range")
    assert sim.held_steps() == 0
    sim.start(start_record(TOKEN, 3, 5, 0, 0))
    assert sim.held_steps() == 5


def test_controller_bounds_apply_to_the_next_policy_and_state(plane):
    settings, session = plane
    _, ctl = machines(settings)
    theta = session.learner.mean[0]
    ctl.policy(*policy_record(session, theta, 1))
    held = ctl.held_stiffness()
    assert 0 < held <= settings["policy"]["max_stiffness"]
    ctl.set_bounds(max_stiffness=held / 2)
    assert ctl.policy(*policy_record(session, theta, 2))[0][:2] == ("reject", "policy_stiffness")
    ctl.set_bounds(max_position=0.5)
    assert ctl.state(1.0, 0.0, 0.002, [0.6, 0.0, 0.0, 0.0]) is None
    assert ctl.drain()[0][1] == "state_range"
    assert ctl.state(1.0, 0.0, 0.002, [0.4, 0.0, 0.0, 0.0]) is not None
    ctl.set_bounds(max_acceleration=1e-9)
    assert ctl.state(1.0, 1.0, 0.004, [0.4, 0.0, 0.0, 0.0]) is None
    assert ctl.drain()[0][1] == "command_range"


# Each machine's step is the core's law between the validators, and nothing else: the same
# outcome, refusal and floats as the three calls, bit for bit.
SPECIAL = st.sampled_from([math.nan, math.inf, -math.inf, 0.0, -0.0, 1e308, 5e-324])
VALUE = st.one_of(st.floats(-200.0, 200.0), SPECIAL)
LIMIT = st.one_of(st.floats(0.0, 1e3), st.just(math.inf))


def _outcome(fn):
    try:
        return "ok", fn()
    except ValidationError as exc:
        return exc.category, str(exc)


def _same(got, want):
    if got[0] != "ok" or want[0] != "ok":
        return got == want
    return all(g == w or (math.isnan(g) and math.isnan(w)) for g, w in zip(got[1], want[1]))


@pytest.mark.slow
@hyp_settings(max_examples=300, deadline=None)
@given(st.integers(1, 3), st.booleans(), st.data(), LIMIT, LIMIT, LIMIT)
def test_the_simulator_step_is_the_law_between_the_validators(D, field, data, p, v, m):
    xv = data.draw(st.lists(st.floats(-50.0, 50.0), min_size=2 * D, max_size=2 * D))
    a = data.draw(st.lists(VALUE, min_size=D, max_size=D))
    ff = ForceField((0.0,) * D, (1.0,) * D, 30.0, 0.1, (2.0,) + (0.0,) * D, (0.0, 5.0))
    plant = PointMass(1.5, 0.7, 0.002, ff if field else None)
    b = Bounds(max_position=p, max_velocity=v, max_acceleration=m)
    sim = SimulatorMachine(plant, [0.0] * D, [0.0] * D, b)
    sim.start(start_record(0, 1, 10, 0, 0))
    sim.xv = tuple(xv)
    law = laws(D)

    def three_calls():
        validate_command(a, b)
        f = law.force(ff.params, *xv[:D]) if field else ()
        y = law.step(1.5, 0.7, 0.002, *xv, *a, *f)
        validate_state(y[:D], y[D:], b)
        return y

    want = _outcome(three_calls)
    y = sim.command(sim.t_ns, a)
    events = sim.drain()
    got = ("ok", y) if y is not None else (events[0][1], events[0][2].split(": ", 1)[1])
    assert _same(got, want), (got, want)
    if want[0] == "ok" and field:  # the plant's own step (the numpy engine's) agrees
        xn, vn = plant.step(np.array(xv[:D]), np.array(xv[D:]), np.array(a))
        assert list(y) == [*xn, *vn]


@pytest.mark.slow
@hyp_settings(max_examples=300, deadline=None)
@given(st.integers(1, 3), st.data(), st.floats(0.0, 100.0), LIMIT, LIMIT, LIMIT)
def test_the_controller_command_is_eq_1_between_the_validators(D, data, kappa, p, v, m):
    row = data.draw(st.lists(st.floats(-1e3, 1e3), min_size=D * D + 2 * D, max_size=D * D + 2 * D))
    xv = data.draw(st.lists(VALUE, min_size=2 * D, max_size=2 * D))
    b = Bounds(max_position=p, max_velocity=v, max_acceleration=m)
    ctl = ControllerMachine(D, b)
    ctl.schedule = Schedule(1, [row], kappa, 1, 2_000_000, 0.0)
    ctl.rollout_id = 1

    def three_calls():
        validate_state(xv[:D], xv[D:], b)
        a = laws(D).command(*row, kappa, *xv)
        validate_command(a, b)
        return a

    want = _outcome(three_calls)
    a = ctl.state(1.0, 0.0, 0.002, xv)
    got = (
        ("ok", a) if a is not None else (lambda e: (e[1], e[2].split(": ", 1)[1]))(ctl.drain()[0])
    )
    assert _same(got, want), (got, want)
    if want[0] == "ok":  # and the array form of eq. (1), the numpy engine's
        K = np.array(row[: D * D]).reshape(D, D)
        xr, vr = np.array(row[D * D : D * D + D]), np.array(row[D * D + D :])
        ref = impedance_command(K, xr, vr, kappa, np.array(xv[:D]), np.array(xv[D:]))
        assert list(a) == ref.tolist()
