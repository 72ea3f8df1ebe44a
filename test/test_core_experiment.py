"""Sessions: determinism, independence from seed batching, evaluation bookkeeping."""

import numpy as np
import pytest

from cpi2_ros.core.experiment import Evaluations, Session, reproduce, summarise
from cpi2_ros.core.settings import load_settings

SMALL = {"experiment": {"rollouts": 100, "seeds": 2}}


def test_reproduce_is_deterministic():
    """The same seeds and settings give identical results twice; another seed offset does not."""
    s = load_settings("via-points", overrides=SMALL)
    r1, _ = reproduce(s)
    r2, _ = reproduce(s)
    assert r1 == r2
    assert set(r1["algorithms"]) == {"cpi2", "pi2", "power"}
    for name, r in r1["algorithms"].items():
        assert np.asarray(r["noiseless_cost"]).shape[0] == 2
        assert r["seeds"] == [0, 1]
        assert r["eval_rollouts"][-1] <= 100
    r3, _ = reproduce(
        load_settings(
            "via-points", overrides={"experiment": {"rollouts": 100, "seeds": 2, "seed_offset": 5}}
        )
    )
    assert r3["algorithms"]["cpi2"]["noiseless_cost"] != r1["algorithms"]["cpi2"]["noiseless_cost"]


@pytest.mark.parametrize("algorithm", ["cpi2", "pi2", "power"])
def test_seed_result_independent_of_batching(algorithm):
    """Seed 3 run alone equals seed 3 inside the batch [2, 3, 4], bit for bit."""
    s = load_settings("via-points", overrides={"experiment": {"rollouts": 100}})
    alone = Session(s, algorithm, [3]).run_all()
    batch = Session(s, algorithm, [2, 3, 4]).run_all()
    assert alone.evaluations.eval_rollouts == batch.evaluations.eval_rollouts
    assert np.array_equal(
        np.array(alone.evaluations.noiseless_cost)[:, 0],
        np.array(batch.evaluations.noiseless_cost)[:, 1],
    )
    assert np.array_equal(
        np.array(alone.evaluations.errors)[:, 0], np.array(batch.evaluations.errors)[:, 1]
    )
    assert np.array_equal(np.array(alone.mean_history)[:, 0], np.array(batch.mean_history)[:, 1])
    # the seeds really differ (otherwise the comparison proves nothing)
    assert not np.array_equal(batch.learner.mean[0], batch.learner.mean[1])


def test_session_budget_and_eval_counts():
    """PI² spends 10 then 5 per update within the budget; PoWER updates after every rollout."""
    s = load_settings("via-points", overrides={"experiment": {"rollouts": 32}})
    pi2 = Session(s, "cpi2", [0]).run_all()
    assert pi2.evaluations.eval_rollouts == [10, 15, 20, 25, 30]
    assert pi2.learner.rollouts_used == 30 and len(pi2.mean_history) == 5
    pw = Session(s, "power", [0]).run_all()
    assert pw.evaluations.eval_rollouts == list(range(1, 33))


def test_learning_lowers_cost():
    """After 100 rollouts every algorithm's noiseless cost is below its initial one, both seeds."""
    s = load_settings("via-points", overrides=SMALL)
    results, _ = reproduce(s)
    for name, r in results["algorithms"].items():
        assert all(c < r["initial_noiseless_cost"] for c in r["final_noiseless_cost"]), name


def test_rollouts_to_task_requires_lasting_success():
    """rollouts_to_task: the first evaluation from which every later one succeeds, else None."""
    ev = Evaluations(
        eval_rollouts=[10, 15, 20, 25],
        success=[
            np.array([False, True, False]),
            np.array([True, False, False]),
            np.array([False, True, False]),
            np.array([True, True, False]),
        ],
    )
    assert ev.rollouts_to_task() == [25, 20, None]
    assert Evaluations().rollouts_to_task() == []


def test_summarise_handles_unreached_seeds():
    """The median and quartiles ignore nothing.

    A never-reached seed counts as infinite, not as nan.
    """
    res = {
        "algorithms": {
            "cpi2": {
                "rollouts_to_task": [100, 200, None],
                "final_noiseless_cost": [1.0, 2.0, 3.0],
            },
            "pi2": {"rollouts_to_task": [100, 150, 200, 300], "final_noiseless_cost": [1.0] * 4},
        }
    }
    rows = {r["algorithm"]: r for r in summarise(res)}
    assert rows["cpi2"]["rollouts_to_task_median"] == 200.0 and rows["cpi2"]["reached"] == 2
    assert rows["cpi2"]["rollouts_to_task_q75"] == np.inf
    assert rows["pi2"]["rollouts_to_task_median"] == 175.0 and rows["pi2"]["reached"] == 4
    assert rows["cpi2"]["final_cost_median"] == 2.0
