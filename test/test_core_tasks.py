"""Task cost, reward and success on hand-made trajectories."""

import numpy as np

from cpi2_ros.core.engine import Trajectory
from cpi2_ros.core.settings import load_settings
from cpi2_ros.core.tasks import ViaGains, ViaPoints, ViaPointsBoolean, make_task

N = 5  # duration 0.01 s at dt 0.002 s; via steps 2 and 4
SHORT = {"plant": {"duration": 0.01}, "task": {"via_times": [0.004, 0.008]}}


def settings(task="via-points", **task_keys):
    over = {"plant": dict(SHORT["plant"]), "task": dict(SHORT["task"], **task_keys)}
    return load_settings(task, overrides=over)


def traj(x, a=None, K=None):
    x = np.asarray(x, float)
    B = x.shape[0]
    a = np.zeros((B, N, 2)) if a is None else np.asarray(a, float)
    K = np.zeros((B, N, 2, 2)) if K is None else np.asarray(K, float)
    return Trajectory(x=x, v=np.zeros_like(x), a=a, K=K, x_ref=np.zeros((B, N, 2)))


def test_via_points_cost_reward_success():
    """Q = w ||p - x_tv||^2 at the via steps only, plus 0.5 r |a|^2 at every step.

    Reward exp(-q/lambda).
    """
    s = settings(
        via_points=[[0.4, 0.2], [0.6, 0.8]], weight=100.0, control_weight=0.5, tolerance=0.01
    )
    s["learner"]["power_lambda"] = 50.0
    task = make_task(s)
    assert isinstance(task, ViaPoints) and list(task.via_steps) == [2, 4]
    x = np.full((2, N + 1, 2), 9.0)  # far away except exactly at the via steps
    x[0, 2], x[0, 4] = [0.403, 0.204], [0.6, 0.79]  # errors 5 mm and 10 mm
    x[1, 2], x[1, 4] = [0.4, 0.2], [0.6, 0.82]  # errors 0 and 20 mm
    a = np.zeros((2, N, 2))
    a[0, 1] = [2.0, 0.0]
    a[1, 3] = [1.0, 1.0]
    tr = traj(x, a)
    np.testing.assert_allclose(task.errors(tr), [[0.005, 0.01], [0.0, 0.02]], atol=1e-15)
    expected = np.zeros((2, N))
    expected[0, 2], expected[0, 4], expected[0, 1] = 100 * 0.005**2, 100 * 0.01**2, 0.5 * 0.5 * 4.0
    expected[1, 4], expected[1, 3] = 100 * 0.02**2, 0.5 * 0.5 * 2.0
    np.testing.assert_allclose(task.step_costs(tr), expected, rtol=1e-12, atol=1e-18)
    np.testing.assert_allclose(task.total_cost(tr), expected.sum(1), rtol=1e-12)
    rew = np.zeros((2, N))
    rew[0, 2], rew[0, 4] = np.exp(-100 * 0.005**2 / 50), np.exp(-100 * 0.01**2 / 50)
    rew[1, 2], rew[1, 4] = 1.0, np.exp(-100 * 0.02**2 / 50)
    np.testing.assert_allclose(task.step_rewards(tr), rew, rtol=1e-12)
    s2 = settings(via_points=[[0.4, 0.2], [0.6, 0.8]], tolerance=0.0101)
    assert list(make_task(s2).success(tr)) == [True, False]
    x[0, 4] = [0.6, 0.7895]  # 10.5 mm > 10.1 mm
    assert list(make_task(s2).success(traj(x, a))) == [False, False]


def test_via_points_uses_state_at_via_time():
    """The via-point error reads x[t_v / dt] (the state the command at t_v sees), no neighbour."""
    task = make_task(settings(via_points=[[1.0, 1.0], [2.0, 2.0]]))
    x = np.zeros((1, N + 1, 2))
    x[0, 2], x[0, 4] = [1.0, 1.0], [2.0, 2.0]
    assert task.errors(traj(x))[0].tolist() == [0.0, 0.0]
    x2 = np.roll(x, 1, axis=1)
    assert np.all(task.errors(traj(x2))[0] > 1.0)


def test_via_gains_frobenius():
    """Q = w ||K_v - K_tv||_F^2 on the applied stiffness at the via steps.

    Success within gain_tolerance.
    """
    K1 = [[250.0, 20.0], [20.0, 150.0]]
    K2 = [[150.0, -20.0], [-20.0, 250.0]]
    s = settings(
        "via-gains", via_gains=[K1, K2], gain_weight=2.0, control_weight=0.0, gain_tolerance=5.0
    )
    task = make_task(s)
    assert isinstance(task, ViaGains)
    K = np.zeros((2, N, 2, 2))
    K[:, 2], K[:, 4] = K1, K2
    K[0, 2] += [[3.0, 0.0], [0.0, 4.0]]  # Frobenius 5
    K[1, 4] += [[0.0, 4.0], [4.0, 0.0]]  # off-diagonals count twice: sqrt(32)
    K[:, [0, 1, 3]] = 1e6  # other steps do not matter
    tr = traj(np.zeros((2, N + 1, 2)), K=K)
    np.testing.assert_allclose(task.errors(tr), [[5.0, 0.0], [0.0, np.sqrt(32.0)]], rtol=1e-12)
    np.testing.assert_allclose(task.total_cost(tr), [2.0 * 25.0, 2.0 * 32.0], rtol=1e-12)
    assert list(task.success(tr)) == [True, False]


def test_boolean_staircase_counts_failed_radii():
    """Boolean cost = w times the number of radii the error exceeds; flat between radii."""
    s = settings(
        "via-points-boolean",
        via_points=[[0.0, 0.0], [1.0, 0.0]],
        weight=10.0,
        boolean_levels=[0.01, 0.02, 0.04, 0.08],
    )
    task = make_task(s)
    assert isinstance(task, ViaPointsBoolean) and task.control_weight == 0.0
    x = np.zeros((4, N + 1, 2))
    x[:, 4] = [1.0, 0.0]
    x[:, 2, 0] = [0.005, 0.035, 0.039, 0.5]  # exceeds 0, 2, 2 and 4 radii
    a = np.ones((4, N, 2))  # no control cost in the boolean preset
    tr = traj(x, a)
    np.testing.assert_allclose(task.state_costs(tr), [[0, 0], [20, 0], [20, 0], [40, 0]])
    np.testing.assert_allclose(task.total_cost(tr), [0.0, 20.0, 20.0, 40.0])
    assert list(task.success(tr)) == [True, False, False, False]


def test_shared_via_time_counts_both_points():
    """Two via-points at the same time both contribute to the step cost."""
    task = make_task(
        settings(
            via_points=[[0.1, 0.0], [0.0, 0.2]],
            via_times=[0.004, 0.004],
            weight=1.0,
            control_weight=0.0,
        )
    )
    tr = traj(np.zeros((1, N + 1, 2)))
    np.testing.assert_allclose(task.total_cost(tr), [0.01 + 0.04])
    np.testing.assert_allclose(
        task.step_rewards(tr).sum(), np.exp(-0.01 / 1e9) + np.exp(-0.04 / 1e9)
    )
