"""Short learning runs: via-points from the config steer C-PI²; C-PI² solves the default task."""

import numpy as np

from cpi2_ros.core.experiment import Session
from cpi2_ros.core.settings import load_settings

DEFAULT_POINTS = np.array([[0.4, 0.2], [0.6, 0.8]])


def _via_positions(session):
    traj = session.run(session.learner.mean)
    return traj.x[:, session.task.via_steps]  # (S, V, 2) noiseless positions at the via times


def test_config_via_points_change_learned_trajectory(tmp_path):
    """New via-points in a YAML config are learned.

    After 200 C-PI² rollouts the path passes within 2 cm of them.
    """
    new = np.array(
        [[0.25, 0.5], [0.9, 1.0]]
    )  # ~0.3 m from the defaults, reachable (demo at ~0.32 / ~0.94)
    cfg = tmp_path / "via.yaml"
    cfg.write_text(f"task:\n  via_points: {new.tolist()}\nexperiment:\n  rollouts: 200\n")
    s = load_settings("via-points", config=cfg)
    assert s["task"]["via_points"] == new.tolist()
    sess = Session(s, "cpi2", [0, 1]).run_all()
    pos = _via_positions(sess)
    err_new = np.linalg.norm(pos - new, axis=-1)
    err_default = np.linalg.norm(pos - DEFAULT_POINTS, axis=-1)
    initial = np.linalg.norm(sess.run(sess.theta0[None]).x[:, sess.task.via_steps] - new, axis=-1)
    assert np.all(err_new < 0.02), err_new
    assert np.all(err_new < 0.1 * err_default)
    assert np.all(err_new < 0.25 * initial)  # learned, not already there from the demo


def test_short_reproduction_cpi2_reaches_task_with_coupling():
    """3 seeds x 400 rollouts.

    C-PI² reaches the 1 cm task for most seeds and learns |K12| > 10 N/m.
    """
    s = load_settings("via-points", overrides={"experiment": {"rollouts": 400}})
    sess = Session(s, "cpi2", [0, 1, 2]).run_all()
    reached = sess.evaluations.rollouts_to_task()
    assert sum(r is not None for r in reached) >= 2, reached
    assert (
        np.sum(
            np.all(np.linalg.norm(_via_positions(sess) - DEFAULT_POINTS, axis=-1) <= 0.01, axis=-1)
        )
        >= 2
    )
    K_t = sess.policy.schedules(sess.learner.mean).K  # (S, N, 2, 2)
    assert np.array_equal(K_t[..., 0, 1], K_t[..., 1, 0])
    assert np.abs(K_t[..., 0, 1]).max() > 10.0
    assert np.all(np.linalg.eigvalsh(K_t)[..., 0] > 0)
    # the initial policy had no coupling at all: the off-diagonal terms were learned
    assert np.all(sess.policy.schedules(sess.theta0[None]).K[..., 0, 1] == 0)
