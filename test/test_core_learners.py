"""PI² and PoWER updates against hand computations, convergence and rollout reuse."""

import numpy as np
import pytest

from cpi2_ros.core.basis import make_basis
from cpi2_ros.core.exploration import decayed_scale
from cpi2_ros.core.learners import PI2, PoWER, make_learner
from cpi2_ros.core.policies import CDMP
from cpi2_ros.core.settings import load_settings

N, P = 5, 2
D = 5 * P


def small_policy(n_steps=N, n_basis=P):
    return CDMP(make_basis(n_steps, 0.1, n_basis, 0.5), 10.0, 1.0)


def theta_init(n_basis=P):
    return np.concatenate(
        [np.linspace(0.0, 1.0, 2 * n_basis), np.tile([150.0, 5.0, 120.0], n_basis)]
    )


SCALE = np.concatenate([np.full(2 * P, 0.03), np.full(3 * P, 10.0)])


def basis_of(d):
    """Basis index of parameter d in the C-DMP layout [mu_1..mu_P, k_1..k_P]."""
    return d // 2 if d < 2 * P else (d - 2 * P) // 3


def pi2_hand_update(mean, thetas, costs, psi, h_lambda):
    """Eq. (4)-(5) written out with loops: per-step probabilities, then (N-i) psi averaging."""
    K, n = costs.shape
    prob = np.zeros((K, n))
    for i in range(n):
        S = np.array([sum(costs[k, j] for j in range(i, n)) for k in range(K)])
        lo, hi = S.min(), S.max()
        E = np.exp(-h_lambda * (S - lo) / (hi - lo)) if hi > lo else np.ones(K)
        prob[:, i] = E / E.sum()
    new = mean.copy()
    for d in range(mean.size):
        j = basis_of(d)
        dtheta_i = [sum(prob[k, i] * (thetas[k, d] - mean[d]) for k in range(K)) for i in range(n)]
        num = sum((n - i) * psi[i, j] * dtheta_i[i] for i in range(n))
        den = sum((n - i) * psi[i, j] for i in range(n))
        new[d] += num / den
    return new


def test_pi2_update_matches_hand_computation_and_reuses_best():
    """Two PI² updates equal the hand formulas.

    The 2nd ask has K-sigma rollouts, reusing the best sigma.
    """
    policy = small_policy()
    K, sigma, gamma, hl = 4, 2, 0.9, 10.0
    lr = PI2(policy, theta_init(), SCALE, gamma, [np.random.default_rng(5)], K, sigma, hl)
    replay = np.random.default_rng(5)
    th1 = lr.ask()
    assert th1.shape == (1, K, D)
    assert lr.ask() is th1  # asking twice returns the same batch
    np.testing.assert_array_equal(th1[0], theta_init() + replay.standard_normal((K, D)) * SCALE)
    cost_rng = np.random.default_rng(11)
    c1 = cost_rng.uniform(0.0, 5.0, (1, K, N))
    lr.tell(c1)
    m1 = pi2_hand_update(theta_init(), th1[0], c1[0], policy.basis.psi, hl)
    np.testing.assert_allclose(lr.mean[0], m1, rtol=1e-12, atol=1e-14)
    assert not np.allclose(m1, theta_init())

    th2 = lr.ask()
    assert th2.shape == (1, K - sigma, D)
    np.testing.assert_allclose(
        th2[0], m1 + replay.standard_normal((K - sigma, D)) * SCALE * gamma, rtol=1e-13, atol=0
    )
    c2 = cost_rng.uniform(0.0, 5.0, (1, K - sigma, N))
    lr.tell(c2)
    best = np.argsort(c1[0].sum(axis=1))[:sigma]
    worst = np.argsort(c1[0].sum(axis=1))[-sigma:]

    def reusing(kept):  # the hand update with the rollouts ``kept`` of the first batch reused
        thetas, costs = (
            np.concatenate([th1[0, kept], th2[0]]),
            np.concatenate([c1[0, kept], c2[0]]),
        )
        return pi2_hand_update(m1, thetas, costs, policy.basis.psi, hl)

    m2 = reusing(best)
    np.testing.assert_allclose(lr.mean[0], m2, rtol=1e-12, atol=1e-14)
    # the check discriminates: reusing the worst sigma (or none) would give another mean
    m_worst = reusing(worst)
    assert np.abs(m_worst - m2).max() > 1e-6
    assert (
        lr.ask().shape == (1, K - sigma, D)
        and lr.rollouts_used == K + K - sigma
        and lr.n_updates == 2
    )


def test_pi2_tied_step_gives_uniform_weights():
    """Rollouts with the same cost-to-go at a step (max = min) weigh equally there."""
    policy = small_policy()
    lr = PI2(policy, theta_init(), SCALE, 1.0, [np.random.default_rng(2)], 3, 1, 10.0)
    th = lr.ask()
    c = np.random.default_rng(3).uniform(0, 1, (1, 3, N))
    c[..., -2:] = 0.0  # S_i is 0 for every rollout at the last two steps
    lr.tell(c)
    np.testing.assert_allclose(
        lr.mean[0],
        pi2_hand_update(theta_init(), th[0], c[0], policy.basis.psi, 10.0),
        rtol=1e-12,
        atol=1e-14,
    )


def test_pi2_reuse_over_several_updates():
    """Every later ask has K - sigma rollouts; the update uses the best sigma of the last batch.

    The best by total cost.
    """
    policy = small_policy()
    K, sigma = 6, 3
    lr = PI2(policy, theta_init(), SCALE, 0.99, [np.random.default_rng(0)], K, sigma, 10.0)
    rng = np.random.default_rng(1)
    prev_th, prev_c = None, None
    for u in range(5):
        th = lr.ask()
        assert th.shape[1] == (K if u == 0 else K - sigma)
        c = rng.uniform(0.0, 1.0, th.shape[:2] + (N,))
        mean = lr.mean[0].copy()
        lr.tell(c)
        if prev_th is None:
            all_th, all_c = th[0], c[0]
        else:
            all_th, all_c = np.concatenate([prev_th, th[0]]), np.concatenate([prev_c, c[0]])
        np.testing.assert_allclose(
            lr.mean[0],
            pi2_hand_update(mean, all_th, all_c, policy.basis.psi, 10.0),
            rtol=1e-11,
            atol=1e-13,
        )
        order = np.argsort(all_c.sum(axis=1), kind="stable")[:sigma]
        prev_th, prev_c = all_th[order], all_c[order]
    assert lr.rollouts_used == K + 4 * (K - sigma)


def quadratic_problem(n_basis=3):
    policy = small_policy(20, n_basis)
    theta0 = np.concatenate([np.zeros(2 * n_basis), np.tile([150.0, 0.0, 150.0], n_basis)])
    scale = policy.noise_scale({"mu": 0.03, "stiffness": 10.0})
    target = theta0 + scale * np.random.default_rng(7).choice([-5.0, 5.0], size=theta0.size)
    return policy, theta0, scale, target, lambda th: (((th - target) / scale) ** 2).sum(-1)


@pytest.mark.parametrize("seed", [0, 1])
def test_pi2_converges_on_quadratic(seed):
    """With a final-step quadratic cost in parameter space, the distance to the optimum shrinks.

    By more than 10x.
    """
    policy, theta0, scale, target, cost = quadratic_problem()
    lr = PI2(policy, theta0, scale, 0.99, [np.random.default_rng(seed)], 10, 5, 10.0)
    d0 = np.linalg.norm((theta0 - target) / scale)
    for _ in range(150):
        th = lr.ask()
        c = np.zeros(th.shape[:2] + (20,))
        c[..., -1] = cost(th)
        lr.tell(c)
    assert np.linalg.norm((lr.mean[0] - target) / scale) < 0.1 * d0


def power_hand_update(mean, history, n_best):
    """Theta <- theta + sum Q_k eps_k / sum Q_k over the best n_best (theta, Q) seen so far."""
    best = sorted(history, key=lambda tq: -tq[1])[:n_best]
    q = np.array([b[1] for b in best])
    eps = np.array([b[0] - mean for b in best])
    return mean + (q[:, None] * eps).sum(0) / q.sum()


@pytest.mark.parametrize("decay,divisor", [("fractional", 4.0), ("literal", 4.0)])
def test_power_update_matches_hand_computation(decay, divisor):
    """Each PoWER update equals the importance-weighted average over the best sigma.

    Exploration decays as set.
    """
    policy = small_policy()
    gamma, sigma = 0.9, 3
    lr = PoWER(
        policy, theta_init(), SCALE, gamma, [np.random.default_rng(4)], sigma, decay, divisor
    )
    replay, rew_rng = np.random.default_rng(4), np.random.default_rng(9)
    mean, history = theta_init(), []
    for u in range(8):
        th = lr.ask()
        assert th.shape == (1, 1, D)
        std = SCALE * (gamma ** (u / divisor) if decay == "fractional" else gamma**u / divisor)
        np.testing.assert_allclose(
            th[0, 0], mean + replay.standard_normal((1, D))[0] * std, rtol=1e-13, atol=0
        )
        r = rew_rng.uniform(0.0, 1.0, (1, 1, N))
        lr.tell(r)
        history.append((th[0, 0].copy(), r.sum()))
        mean = power_hand_update(mean, history, sigma)
        np.testing.assert_allclose(lr.mean[0], mean, rtol=1e-12, atol=1e-13)
    assert lr.rollouts_used == 8 and lr.n_updates == 8


def test_power_ignores_zero_rewards():
    """With all best returns zero the PoWER mean does not move (no 0/0)."""
    policy = small_policy()
    lr = PoWER(policy, theta_init(), SCALE, 0.99, [np.random.default_rng(0)], 3)
    lr.ask()
    lr.tell(np.zeros((1, 1, N)))
    assert np.array_equal(lr.mean[0], theta_init())


@pytest.mark.parametrize("seed", [0, 1])
def test_power_converges_to_reward_peak(seed):
    """With reward exp(-quadratic) at the final step, PoWER's mean approaches the peak by > 10x."""
    policy, theta0, scale, target, cost = quadratic_problem()
    lr = PoWER(policy, theta0, scale, 0.99, [np.random.default_rng(seed)], 5, "fractional", 4.0)
    d0 = np.linalg.norm((theta0 - target) / scale)
    for _ in range(600):
        th = lr.ask()
        r = np.zeros(th.shape[:2] + (20,))
        r[..., -1] = np.exp(-cost(th) / 50.0)
        lr.tell(r)
    assert np.linalg.norm((lr.mean[0] - target) / scale) < 0.1 * d0


def test_decayed_scale_modes():
    """power: xi g^v; fractional: xi g^(v/div); literal: xi g^v / div; unknown mode raises."""
    xi = np.array([0.03, 10.0])
    np.testing.assert_allclose(decayed_scale(xi, 0.99, 40), xi * 0.99**40)
    np.testing.assert_allclose(decayed_scale(xi, 0.99, 40, "fractional", 4.0), xi * 0.99**10)
    np.testing.assert_allclose(decayed_scale(xi, 0.99, 40, "literal", 4.0), xi * 0.99**40 / 4)
    with pytest.raises(ValueError):
        decayed_scale(xi, 0.99, 1, "bogus")


def test_make_learner_uses_settings():
    """make_learner wires K, sigma, h_lambda, gamma and PoWER's K - sigma - 1 from the settings."""
    s = load_settings(
        "via-points",
        overrides={
            "learner": {"n_rollouts": 12, "n_reuse": 4, "h_lambda": 7.0},
            "exploration": {"decay": 0.95},
        },
    )
    policy = small_policy()
    lr = make_learner("cpi2", policy, theta_init(), s, [1, 2])
    assert isinstance(lr, PI2) and (lr.K, lr.sigma, lr.h_lambda, lr.gamma, lr.n_seeds) == (
        12,
        4,
        7.0,
        0.95,
        2,
    )
    pw = make_learner("power", policy, theta_init(), s, [1])
    assert isinstance(pw, PoWER) and (pw.sigma, pw.divisor, pw.decay) == (4, 7.0, "fractional")


def test_tell_validates_input():
    """tell() without ask, with the wrong shape or with non-finite costs raises."""
    lr = PI2(small_policy(), theta_init(), SCALE, 0.99, [np.random.default_rng(0)], 4, 2)
    with pytest.raises(RuntimeError):
        lr.tell(np.zeros((1, 4, N)))
    lr.ask()
    with pytest.raises(ValueError):
        lr.tell(np.zeros((1, 3, N)))
    bad = np.zeros((1, 4, N))
    bad[0, 0, 0] = np.nan
    with pytest.raises(ValueError):
        lr.tell(bad)
    lr.tell(np.ones((1, 4, N)))
    assert lr.n_updates == 1


def test_state_dict_roundtrip_continues_identically():
    """Restoring a checkpoint (RNG included) makes the next asks and updates identical."""
    policy = small_policy()
    a = PI2(policy, theta_init(), SCALE, 0.99, [np.random.default_rng(0)], 4, 2)
    rng = np.random.default_rng(1)
    for _ in range(2):
        th = a.ask()
        a.tell(rng.uniform(0, 1, th.shape[:2] + (N,)))
    b = PI2(policy, theta_init(), SCALE, 0.99, [np.random.default_rng(99)], 4, 2)
    b.load_state_dict(a.state_dict())
    ta, tb = a.ask(), b.ask()
    assert np.array_equal(ta, tb)
    c = rng.uniform(0, 1, ta.shape[:2] + (N,))
    a.tell(c)
    b.tell(c)
    assert np.array_equal(a.mean, b.mean)
