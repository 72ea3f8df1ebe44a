"""The options of the science studies.

Defaults pinned, goal and terminal cost, the coupling cost, the PI² baseline's options, a
demonstration shorter than the rollout, results fields.
"""

import math

import numpy as np
import pytest

from cpi2_ros.core.dynamics import impedance_command
from cpi2_ros.core.engine import Trajectory
from cpi2_ros.core.experiment import Session
from cpi2_ros.core.policies import demonstrations, make_policy
from cpi2_ros.core.settings import SettingsError, load_settings
from cpi2_ros.core.tasks import make_task

# Seed 3's noiseless costs after updates 1, 6 and 12, recorded with the defaults before the
# stiffness structures, the force field and the terminal cost existed: new options must leave them.
PINNED = {
    ("via-points", "cpi2"): [1363036906.4468248, 690536710.3963827, 180064909.21024472],
    ("via-points", "pi2"): [2198464265.4935417, 1493408047.1324205, 1243438965.7292714],
    ("via-points", "power"): [1346690069.3579366, 1281545242.6001918, 1237390026.8152618],
    ("via-gains", "cpi2"): [2323668531.1889653, 1715417082.784306, 1597318998.91264],
    ("via-gains", "power"): [2667481055.461479, 2567137479.246091, 2236956439.550225],
    ("via-points-boolean", "cpi2"): [460000000000.0, 320000000000.0, 150000000000.0],
}


@pytest.mark.parametrize("task, algorithm", sorted(PINNED))
def test_default_numbers_are_pinned(task, algorithm):
    s = load_settings(task, overrides={"experiment": {"rollouts": 65}})
    cost = np.array(Session(s, algorithm, [3]).run_all().evaluations.noiseless_cost)[:, 0]
    np.testing.assert_allclose(cost[[0, 5, 11]], PINNED[(task, algorithm)], rtol=1e-12, atol=0)


def _traj(B=2, N=6, seed=0):
    rng = np.random.default_rng(seed)
    K = np.tile(np.diag([100.0, 200.0]), (B, N, 1, 1))
    return Trajectory(
        x=rng.normal(size=(B, N + 1, 2)),
        v=rng.normal(size=(B, N + 1, 2)),
        a=rng.normal(size=(B, N, 2)),
        K=K,
        x_ref=rng.normal(size=(B, N, 2)),
    )


def test_terminal_cost_on_the_final_state_and_the_last_reference():
    """Phi = w_g (||g - x_N||^2 + ||g - x_{N-1,d}||^2) at the last step.

    PoWER gets exp(-phi/lambda) there.
    """
    s = load_settings(
        "via-points",
        overrides={
            "task": {"goal_weight": 1e6, "via_times": [0.004, 0.008]},
            "plant": {"duration": 0.012},
        },
    )
    task = make_task(s)
    tr = _traj()
    plain = make_task(
        load_settings(
            "via-points",
            overrides={"task": {"via_times": [0.004, 0.008]}, "plant": {"duration": 0.012}},
        )
    )
    g = np.array(s["demo"]["goal"])
    phi = 1e6 * (((tr.x[:, -1] - g) ** 2).sum(-1) + ((tr.x_ref[:, -1] - g) ** 2).sum(-1))
    diff = task.step_costs(tr) - plain.step_costs(tr)
    assert np.array_equal(diff[:, :-1], np.zeros((2, 5)))
    np.testing.assert_allclose(diff[:, -1], phi, rtol=1e-12)
    rdiff = task.step_rewards(tr) - plain.step_rewards(tr)
    np.testing.assert_allclose(rdiff[:, -1], np.exp(-phi / 1e9), rtol=1e-12)
    np.testing.assert_allclose(task.goal_error(tr), np.linalg.norm(tr.x[:, -1] - g, axis=-1))


def test_coupling_cost_is_the_documented_equation():
    """R = w_c (y^2 + y_d^2) + w_K tr K + 1/2 r |a|^2, phi at the end.

    Success on max |y| and the goal.
    """
    s = load_settings(
        "coupling",
        overrides={
            "plant": {"duration": 0.012},
            "demo": {"duration": 0.01},
            "task": {"via_times": [0.004, 0.008]},
        },
    )
    task, tr = make_task(s), _traj()
    n = np.array([-1.0, 1.0]) / math.sqrt(2)
    y, yd = tr.x[:, 1:] @ n, tr.x_ref @ n
    t = s["task"]
    want = (
        t["corridor_weight"] * (y**2 + yd**2)
        + t["stiffness_weight"] * 300.0
        + 0.5 * t["control_weight"] * (tr.a**2).sum(-1)
    )
    want[:, -1] += task.terminal_cost(tr)
    np.testing.assert_allclose(task.step_costs(tr), want, rtol=1e-12)
    np.testing.assert_allclose(task.errors(tr)[:, 0], np.abs(y).max(-1))
    ok = (np.abs(y).max(-1) <= t["corridor_tolerance"]) & (
        task.goal_error(tr) <= t["goal_tolerance"]
    )
    assert np.array_equal(task.success(tr), ok)
    np.testing.assert_allclose(
        task.step_rewards(tr), np.exp(-task.step_costs(tr) / s["learner"]["power_lambda"])
    )


def test_dmp_feedforward_adds_the_reference_acceleration():
    """With feed-forward the command is y'' + K(y - x) + kappa (y' - x'), whatever the state."""
    s = load_settings("via-points", overrides={"policy": {"dmp_feedforward": True}})
    policy, theta = make_policy(s, "dmp")
    plain, _ = make_policy(load_settings("via-points"), "dmp")
    sch, ref = policy.schedules(theta), plain.schedules(theta)
    ydd = policy.ydd_free + policy.Mdd @ theta[: 2 * policy.n_basis].reshape(-1, 2)
    x, v = np.random.default_rng(1).normal(size=(2, 1, policy.basis.n_steps, 2))
    got = impedance_command(sch.K, sch.x_ref, sch.v_ref, policy.kappa, x, v)
    want = ydd + impedance_command(ref.K, ref.x_ref, ref.v_ref, plain.kappa, x, v)
    np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-9)
    # the reference acceleration is the derivative of the reference velocity
    np.testing.assert_allclose(
        np.diff(ref.v_ref[0], axis=0) / s["plant"]["dt"], ydd[:-1], rtol=1e-6, atol=1e-6
    )
    assert policy.structure["feedforward"] == 1.0 and plain.structure["feedforward"] == 0.0


def test_dmp_damping_stiffness_and_width_options():
    """critical: kappa = 2 sqrt(K0); dmp_stiffness_init and dmp_width reach only the baseline.

    Null inherits.
    """
    s = load_settings(
        "via-points",
        overrides={
            "policy": {"dmp_damping": "critical", "dmp_stiffness_init": 400.0, "dmp_width": 1.5}
        },
    )
    dmp, theta = make_policy(s, "dmp")
    cdmp, theta_c = make_policy(s, "cdmp")
    assert dmp.kappa == 2 * math.sqrt(400.0) and cdmp.kappa == 10.0
    assert np.all(theta[2 * dmp.n_basis :] == 400.0) and dmp.structure["width"] == 1.5
    assert cdmp.structure["width"] == 0.5 and np.all(
        cdmp.stiffness_matrices(theta_c)[:, 0, 0] == 150.0
    )
    d = load_settings("via-points")
    assert (
        d["policy"]["dmp_stiffness_init"] is None
        and make_policy(d, "dmp")[0].structure["width"] == 0.5
    )


def test_demonstration_shorter_than_the_rollout_rests_at_the_goal():
    s = load_settings(
        "via-points", overrides={"plant": {"duration": 0.75}, "demo": {"duration": 0.5}}
    )
    t = np.arange(375) * 0.002
    x, v, a = demonstrations(s, t)
    assert np.all(x[0, t >= 0.5] == 1.0) and np.all(v[0, t >= 0.5] == 0.0)
    assert np.all(np.diff(x[0, t < 0.5, 0]) > 0)
    with pytest.raises(SettingsError, match="demo.duration"):
        load_settings("via-points", overrides={"demo": {"duration": 0.6}})


def test_results_report_goal_errors_and_initial_errors():
    """Results hold every algorithm's goal error at T and at rest, and the initial errors.

    At rest: with the final reference and stiffness held.
    """
    s = load_settings("via-points", overrides={"experiment": {"rollouts": 30}})
    sess = Session(s, "cpi2", [0, 1]).run_all()
    r = sess.result()
    final = sess.run(sess.learner.mean)
    np.testing.assert_allclose(
        r["final_goal_error"], np.linalg.norm(final.x[:, -1] - [1.0, 1.0], axis=-1)
    )
    # without a field the held motion comes to rest at the last reference
    rest = np.linalg.norm(final.x_ref[:, -1] - [1.0, 1.0], axis=-1)
    np.testing.assert_allclose(r["settled_goal_error"], rest, atol=2e-3)
    np.testing.assert_allclose(r["initial_errors"], [0.1439, 0.3696], atol=5e-4)
    assert r["initial_goal_error"] < 0.003


def test_yaml_exponent_without_sign_gets_a_hint():
    with pytest.raises(SettingsError, match=r"task.goal_weight.*1\.0e\+6"):
        load_settings("via-points", overrides={"task": {"goal_weight": "1.0e6"}})


@pytest.mark.parametrize(
    "override, key",
    [
        ({"policy": {"stiffness_structure": "upper"}}, "stiffness_structure"),
        ({"policy": {"dmp_damping": "over"}}, "dmp_damping"),
        ({"policy": {"dmp_width": 0.0}}, "dmp_width"),
        ({"plant": {"field": {"stretch": [2.0, 1.0]}}}, "plant.field.stretch"),
        ({"plant": {"field": {"end": [0.0, 0.0]}}}, "plant.field.start"),
        ({"plant": {"field": {"colour": 1}}}, "plant.field.colour"),
        ({"task": {"corridor": [[0.0, 0.0]]}}, "task.corridor"),
    ],
)
def test_new_settings_are_checked(override, key):
    with pytest.raises(SettingsError, match=key.replace(".", r"\.")):
        load_settings("via-points", overrides=override)


def test_config_defaults_file_lists_every_default():
    """config/defaults.yaml is the schema's defaults, key for key, and loads as a config."""
    import yaml
    from pathlib import Path

    from cpi2_ros.core.settings import DEFAULTS

    path = Path(__file__).resolve().parents[1] / "config" / "defaults.yaml"
    assert yaml.safe_load(path.read_text()) == DEFAULTS
    assert load_settings("via-points", config=path) == load_settings("via-points")
