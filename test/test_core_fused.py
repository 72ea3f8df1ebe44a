"""The compiled loops of core.fused give the bits of the numpy code they replace."""

import numpy as np
import pytest

from cpi2_ros.core import fused
from cpi2_ros.core.engine import Trajectory, numba_available
from cpi2_ros.core.experiment import Session
from cpi2_ros.core.settings import load_settings
from cpi2_ros.core.tasks import ViaPoints, _norms, _squares

needs_numba = pytest.mark.skipif(not numba_available(), reason="numba not installed")


@needs_numba
@pytest.mark.parametrize("shape", [(1, 10, 250), (10, 10, 250), (3, 2, 7), (2, 6, 1)])
def test_cost_to_go_and_exponents_match_numpy(shape):
    rng = np.random.default_rng(sum(shape))
    S, K, N = shape
    costs = np.abs(rng.standard_normal((S, K - K // 2, N))) * 10.0 ** rng.integers(-3, 4)
    reused = rng.standard_normal((S, K // 2, N))
    a, b = np.empty(shape), np.empty(shape)
    fused.cost_to_go(reused, costs, a)
    fused.cost_to_go_numpy(reused, costs, b)
    assert a.tobytes() == b.tobytes()
    a[:, :, : N // 2] = a[:, :1, : N // 2]  # steps where every rollout agrees: span 0
    x, y = np.empty(shape), np.empty(shape)
    got, want = fused.exponents(a, 10.0, x), fused.exponents_numpy(a, 10.0, y)
    assert got.tobytes() == want.tobytes()
    assert np.all(got <= 0) and np.isfinite(got).all()


@needs_numba
def test_via_costs_match_numpy():
    task = ViaPoints(load_settings("via-points"))
    rng = np.random.default_rng(3)
    x, a = rng.standard_normal((7, 251, 2)), rng.standard_normal((7, 250, 2)) * 50
    r, sq = fused.via_costs(task, x, a)
    d = x[:, task.via_steps] - task.points
    want = 0.5 * task.control_weight * _squares(a)
    want[:, task.via_steps] += task.weight * _squares(d)
    assert r.tobytes() == want.tobytes()
    assert np.sqrt(sq).tobytes() == _norms(d).tobytes()
    traj = Trajectory(x, None, a, None, None)
    cost, _, errors, _ = task.evaluate(traj)
    assert cost.tobytes() == want.sum(axis=-1).tobytes()
    assert fused.via_costs(task, x[:, :, :1].copy(), None) is None  # not the plane


@needs_numba
@pytest.mark.parametrize("algorithm", ["cpi2", "pi2", "power"])
def test_sessions_match_the_numpy_fallback(monkeypatch, algorithm):
    """A short learning run gives the same bits with the compiled loops and without them."""
    s = load_settings("via-points", overrides={"experiment": {"rollouts": 60}})

    def run():
        sess = Session(s, algorithm, [0, 1, 2]).run_all()
        ev = sess.evaluations
        return [np.array(ev.noiseless_cost), np.array(ev.errors), np.array(sess.mean_history)]

    compiled = run()
    monkeypatch.setattr(fused, "_compiled", lambda: None)
    plain = run()
    assert all(a.tobytes() == b.tobytes() for a, b in zip(compiled, plain))
    assert compiled[0].shape[0] > 3


@needs_numba
def test_power_update_matches_numpy_with_ties_and_failing_seeds():
    rng = np.random.default_rng(5)
    S, m, n, D = 4, 5, 3, 12
    best_theta, thetas = rng.standard_normal((S, m, D)), rng.standard_normal((S, n, D))
    best_q, q = rng.random((S, m)), rng.random((S, n))
    q[0, 1] = best_q[0, 2]  # a tie: the carried rollout stays first
    best_q[1], q[1] = 0.0, 0.0  # nothing to weigh: that seed's mean stays
    mean = rng.standard_normal((S, D))
    got_mean = mean.copy()
    got_theta, got_q = fused.power_update(best_theta, best_q, thetas, q, got_mean, 5)
    all_theta = np.concatenate([best_theta, thetas], 1)
    all_q = np.concatenate([best_q, q], 1)
    order = np.negative(all_q).argsort(axis=1, kind="stable")[:, :5]
    rows = np.arange(S)[:, None]
    want_theta, want_q = all_theta[rows, order], all_q[rows, order]
    total = np.add.reduce(want_q, axis=1)
    step = np.einsum("sk,skd->sd", want_q, want_theta - mean[:, None, :])
    ok = total > 0
    mean[ok] = mean[ok] + step[ok] / total[ok, None]
    assert got_theta.tobytes() == want_theta.tobytes() and got_q.tobytes() == want_q.tobytes()
    assert got_mean.tobytes() == mean.tobytes()
    assert not ok[1] and ok.sum() == S - 1


@needs_numba
def test_any_below_plane_decides_as_min_eigenvalue_free():
    from cpi2_ros.core.spd import min_eigenvalue_free

    rng = np.random.default_rng(7)
    P = 4
    for _ in range(200):
        theta = rng.standard_normal((3, P * 5))
        theta[:, 2 * P :] = np.abs(theta[:, 2 * P :]) * rng.choice([1.0, 30.0])
        k = theta[:, 2 * P :].reshape(3, P, 3)
        floor = float(np.sort(min_eigenvalue_free(k).ravel())[rng.integers(0, 3 * P)])
        for f in (floor, np.nextafter(floor, np.inf), np.nextafter(floor, -np.inf)):
            want = bool((min_eigenvalue_free(k) < f).any())
            assert fused.any_below_plane(theta, 2 * P, f) is want


@needs_numba
@pytest.mark.parametrize("seeds", [1, 4])
def test_pi2_update_matches_numpy_with_ties_and_nan_costs_to_go(monkeypatch, seeds):
    """The compiled PI² update gives numpy's mean and reused rollouts, ties and NaN included."""
    from cpi2_ros.core.learners import PI2
    from cpi2_ros.core.policies import make_policy

    s = load_settings("via-points")
    policy, theta0 = make_policy(s, "cdmp")
    scale = policy.noise_scale(s["exploration"])
    rng = np.random.default_rng(11)
    N = policy.basis.n_steps
    batches = [np.abs(rng.standard_normal((seeds, n, N))) for n in (10, 5, 5)]
    batches[1][:, 1] = batches[1][:, 3]  # equal costs-to-go: the earlier rollout first
    batches[2][0, 2, [0, -1]] = -np.inf, np.inf  # a NaN cost-to-go, sorted last

    def run():
        learner = PI2(
            policy, theta0, scale, 0.99, [np.random.default_rng(k) for k in range(seeds)]
        )
        out = []
        for costs in batches:
            learner._update(learner.ask(), costs)
            learner._pending, learner.n_updates = None, learner.n_updates + 1
            out += [learner.mean.copy(), learner._reuse_theta.copy(), learner._reuse_cost.copy()]
            out.append(learner._reuse_to_go[1].copy())
        return out

    with np.errstate(invalid="ignore"):  # the NaN cost-to-go
        compiled = run()
        monkeypatch.setattr(fused, "_compiled", lambda: None)
        plain = run()
    assert all(a.tobytes() == b.tobytes() for a, b in zip(compiled, plain))
    assert len(compiled) == 12 and not np.isnan(compiled[-1][..., 0]).any()


@needs_numba
def test_the_compiled_pi2_choice_of_reused_rollouts_is_numpys_stable_sort():
    """Ties keep their order and NaN costs-to-go come last, as in numpy's stable argsort."""
    rng = np.random.default_rng(12)
    S_, r, n, N, dim = 3, 4, 6, 5, 7
    S = rng.integers(0, 4, (S_, r + n, N)).astype(float)
    S[rng.random((S_, r + n)) < 0.4, 0] = np.nan
    reuse_theta, thetas = rng.standard_normal((S_, r, dim)), rng.standard_normal((S_, n, dim))
    reuse_cost, costs = rng.standard_normal((S_, r, N)), rng.standard_normal((S_, n, N))
    pw, mean, index = np.zeros((S_, r + n, 1)), np.zeros((S_, dim)), np.zeros(dim, np.int64)
    for sigma in (0, 3, 8, 12):
        _, theta, cost, to_go = fused._compiled().pi2_finish(
            reuse_theta, thetas, mean, pw, S, reuse_cost, costs, index, sigma
        )
        order = S[..., 0].argsort(axis=1, kind="stable")[:, :sigma]
        rows = np.arange(S_)[:, None]
        assert theta.tobytes() == np.concatenate([reuse_theta, thetas], 1)[rows, order].tobytes()
        assert cost.tobytes() == np.concatenate([reuse_cost, costs], 1)[rows, order].tobytes()
        assert to_go.tobytes() == S[rows, order].tobytes()


def test_the_exploration_shift_is_numpys_and_falls_back_on_other_shapes():
    """The shift in one pass gives numpy's bits; a broadcast scale takes numpy's code."""
    rng = np.random.default_rng(14)
    mean, eps, std = rng.standard_normal((3, 7)), rng.standard_normal((3, 4, 7)), rng.random(7)
    want = mean[:, None, :] + eps * std
    assert fused.explore(mean, eps.copy(), std).tobytes() == want.tobytes()
    scalar = np.array([0.5])  # broadcast over the parameters: not the compiled loop's shape
    assert (
        fused.explore(mean, eps.copy(), scalar).tobytes()
        == (mean[:, None, :] + eps * 0.5).tobytes()
    )
