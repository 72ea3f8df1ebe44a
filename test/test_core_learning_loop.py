"""The learning loop's fast paths give the numbers of the plain ones.

Run_all against step(), the rollouts that keep only what the task reads, and reused buffers.
"""

import numpy as np
import pytest

from cpi2_ros.core import engine
from cpi2_ros.core.engine import run_policy
from cpi2_ros.core.experiment import Session
from cpi2_ros.core.settings import load_settings

needs_numba = pytest.mark.skipif(not engine.numba_available(), reason="numba not installed")


def _stepped(s, algorithm, seeds):
    sess = Session(s, algorithm, seeds)
    while not sess.done():
        sess.step()
    return sess


@pytest.mark.parametrize(
    "task, algorithm",
    [
        ("via-points", "cpi2"),
        ("via-points", "pi2"),
        ("via-points", "power"),
        ("coupling", "cpi2"),
        ("via-gains", "power"),
    ],
)
def test_run_all_evaluates_with_the_next_batch_and_changes_nothing(task, algorithm):
    """run_all = step() repeated.

    run_all evaluates each mean in one engine call with the next exploration batch.
    """
    s = load_settings(task, overrides={"experiment": {"rollouts": 45}})
    a, b = Session(s, algorithm, [0, 4]).run_all(), _stepped(s, algorithm, [0, 4])
    assert a.evaluations.eval_rollouts == b.evaluations.eval_rollouts
    for name in ("noiseless_cost", "success", "errors", "goal_errors"):
        assert np.array_equal(
            np.array(getattr(a.evaluations, name)), np.array(getattr(b.evaluations, name))
        ), name
    assert np.array_equal(np.array(a.mean_history), np.array(b.mean_history))
    assert a.result() == b.result()


@pytest.mark.parametrize("engine_name", ["auto", "numpy"])
def test_run_all_reuses_the_evaluation_of_an_unchanged_mean(engine_name):
    """A PoWER mean left bit for bit as it was keeps its figures: those step() computes again."""
    ex = {"rollouts": 150, "engine": engine_name}
    s = load_settings("via-points", overrides={"experiment": ex})
    a, b = Session(s, "power", [0, 1, 2]).run_all(), _stepped(s, "power", [0, 1, 2])
    means = np.array(a.mean_history)
    unchanged = (means[1:] == means[:-1]).all(axis=-1)
    assert unchanged.any() and not unchanged.all(axis=-1).all()  # some seeds, not every one
    for name in ("noiseless_cost", "success", "errors", "goal_errors"):
        got, want = np.array(getattr(a.evaluations, name)), np.array(getattr(b.evaluations, name))
        assert got.tobytes() == want.tobytes(), name
    assert means.tobytes() == np.array(b.mean_history).tobytes()


@needs_numba
@pytest.mark.parametrize(
    "task, kind", [("via-points", "cdmp"), ("via-points", "dmp"), ("coupling", "cdmp")]
)
def test_rollouts_that_keep_what_the_task_reads(task, kind):
    """keep=task.fields: x and a as in a full rollout, the rest None unless the task reads it.

    Reusing the buffers (other batch sizes in between) gives the same numbers again.
    """
    s = load_settings(task)
    sess = Session(s, "cpi2" if kind == "cdmp" else "pi2", [0, 1, 2])
    th = sess.learner.ask().reshape(-1, sess.policy.dim)[:7]
    full = run_policy(sess.policy, th, sess.plant, sess.x0, sess.v0)
    lean = run_policy(sess.policy, th, sess.plant, sess.x0, sess.v0, keep=sess.task.fields)
    assert np.array_equal(full.x, lean.x) and np.array_equal(full.a, lean.a) and lean.v is None
    assert (lean.K is None) == ("K" not in sess.task.fields)
    if lean.K is not None:
        assert np.array_equal(full.K, lean.K) and np.array_equal(full.x_ref, lean.x_ref)
    assert np.array_equal(sess.task.step_costs(full), sess.task.step_costs(lean))
    again = sess.run(th, reuse="t")
    sess.run(th[:3], reuse="t")  # another size: new buffers
    sess.run(th, reuse="t")
    assert np.array_equal(sess.run(th, reuse="t").x, again.x) and np.array_equal(again.x, full.x)


@needs_numba
def test_trajectory_rows_keep_missing_fields_missing():
    s = load_settings("via-points")
    sess = Session(s, "cpi2", [0])
    tr = sess.run(np.repeat(sess.theta0[None], 4, 0), reuse="r")[1:3]
    assert tr.x.shape[0] == 2 and tr.v is None and tr.K is None


@needs_numba
def test_a_smaller_batch_writes_the_first_rows_of_a_reused_buffer():
    s = load_settings("via-points")
    sess = Session(s, "cpi2", [0])
    rng = np.random.default_rng(2)
    thetas = sess.theta0 + rng.standard_normal((9, sess.theta0.size)) * 0.01
    big = sess.run(thetas, reuse="b")
    small = sess.run(thetas[:3], reuse="b")
    assert small.x.base is big.x and small.x.shape[0] == 3
    fresh = run_policy(sess.policy, thetas[:3], sess.plant, sess.x0, sess.v0)
    assert small.x.tobytes() == fresh.x.tobytes() and small.a.tobytes() == fresh.a.tobytes()
    assert sess.run(thetas, reuse="b").x is big.x  # the larger arrays stay the buffer
