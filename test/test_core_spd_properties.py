"""Property tests: perturbed, projected and learned stiffness matrices stay SPD."""

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings, strategies as st

from cpi2_ros.core.basis import make_basis
from cpi2_ros.core.exploration import perturb
from cpi2_ros.core.learners import PI2, PoWER
from cpi2_ros.core.policies import CDMP, GainScheduledDMP, _sym, min_eigenvalue_2x2, project_spd

P = 4
N = 12
BASIS = make_basis(N, 0.01, P, 0.5)
HYP = settings(
    max_examples=150, deadline=None, database=None, suppress_health_check=[HealthCheck.too_slow]
)

entry = st.floats(-300.0, 500.0, allow_nan=False)
floor_st = st.sampled_from([1e-6, 0.5, 1.0, 10.0, 50.0])


@st.composite
def k_free(draw):
    """Free entries (k11, k12, k22): random (often indefinite) or near-singular PSD."""
    kind = draw(st.sampled_from(["random", "singular", "negative"]))
    if kind == "random":
        return [draw(entry), draw(entry), draw(entry)]
    a = draw(st.floats(0.0, 400.0))
    c = draw(st.floats(0.0, 400.0))
    s = draw(st.sampled_from([-1.0, 1.0]))
    b = s * np.sqrt(a * c) * (1.0 + draw(st.floats(-1e-6, 1e-6)))
    if kind == "negative":
        return [-a, b, -c]
    return [a, b, c]


def thetas(draw, n_theta):
    out = []
    for _ in range(n_theta):
        mu = draw(st.lists(st.floats(-2.0, 2.0), min_size=2 * P, max_size=2 * P))
        ks = [draw(k_free()) for _ in range(P)]
        out.append(np.concatenate([mu, np.ravel(ks)]))
    return np.array(out, float)


def tol(K):
    """Return the rounding allowance of an eigenvalue clip: a few hundred ulps of the scale."""
    return 1e-12 * (1.0 + np.abs(K).max(axis=(-2, -1)))


def assert_spd_floor(K, floor):
    assert np.array_equal(K, np.swapaxes(K, -1, -2))
    lam = np.linalg.eigvalsh(K)[..., 0]
    assert np.all(lam >= floor - tol(K)), (lam.min(), floor)


@pytest.mark.slow
@HYP
@given(data=st.data(), floor=floor_st, n=st.integers(1, 12), seed=st.integers(0, 2**32 - 1))
def test_perturb_gives_spd_above_floor(data, floor, n, seed):
    """Every perturbed K_j is symmetric with min eigenvalue >= min_eigenvalue.

    Mu noise is untouched.
    """
    policy = CDMP(BASIS, 10.0, floor)
    mean = thetas(data.draw, 2)
    std = np.array(data.draw(st.lists(st.floats(0.0, 100.0), min_size=5 * P, max_size=5 * P)))
    out = perturb(
        policy, mean, std, [np.random.default_rng(seed), np.random.default_rng(seed + 1)], n
    )
    assert out.shape == (2, n, 5 * P)
    assert_spd_floor(policy.stiffness_matrices(out), floor)
    # the same draws, unprojected: the attractors and already valid K_j must be bit-identical
    raw_rngs = [np.random.default_rng(seed), np.random.default_rng(seed + 1)]
    raw = mean[:, None, :] + np.stack([r.standard_normal((n, 5 * P)) for r in raw_rngs]) * std
    assert np.array_equal(out[..., : 2 * P], raw[..., : 2 * P])
    k_raw, k_out = raw[..., 2 * P :].reshape(2, n, P, 3), out[..., 2 * P :].reshape(2, n, P, 3)
    valid = min_eigenvalue_2x2(_sym(k_raw)) >= floor
    assert np.array_equal(k_out[valid], k_raw[valid])


@pytest.mark.slow
@HYP
@given(data=st.data(), floor=floor_st)
def test_project_spd_keeps_valid_bit_identical(data, floor):
    """project_spd returns already-valid rows bit for bit, in all-valid and in mixed batches."""
    n = data.draw(st.integers(1, 20))
    lam1 = np.array(data.draw(st.lists(st.floats(0.0, 1e4), min_size=n, max_size=n)))
    lam2 = np.array(data.draw(st.lists(st.floats(0.0, 1e4), min_size=n, max_size=n)))
    ang = np.array(data.draw(st.lists(st.floats(0.0, np.pi), min_size=n, max_size=n)))
    c, s = np.cos(ang), np.sin(ang)
    l1, l2 = floor * (1 + 1e-9) + lam1, floor * (1 + 1e-9) + lam2
    k = np.stack([c * c * l1 + s * s * l2, c * s * (l1 - l2), s * s * l1 + c * c * l2], -1)
    ok = min_eigenvalue_2x2(_sym(k)) >= floor
    k = k[ok]
    if k.shape[0] == 0:
        return
    before = k.copy()
    out = project_spd(k, floor)
    assert np.array_equal(out, before) and np.array_equal(k, before)
    bad = np.array([[-5.0, 0.0, 3.0], [floor * 0.5, 0.0, floor * 0.5]])
    mixed = np.concatenate([k, bad])
    out = project_spd(mixed, floor)
    assert np.array_equal(out[: k.shape[0]], before)
    assert not np.array_equal(out[k.shape[0] :], bad)
    assert_spd_floor(_sym(out), floor)
    assert np.array_equal(mixed[k.shape[0] :], bad)  # the input is not modified in place


@HYP
@given(data=st.data(), floor=floor_st, seed=st.integers(0, 2**32 - 1))
def test_dmp_perturb_keeps_gains_above_floor(data, floor, seed):
    """Perturbed per-DoF DMP gains are clipped at the floor.

    Forcing weights and valid gains are untouched.
    """
    policy = GainScheduledDMP(BASIS, 10.0, [0, 0], [1, 1], 25.0, 6.25, 0.01, 0.01, floor)
    mean = np.array(
        [data.draw(st.lists(st.floats(-300.0, 500.0), min_size=4 * P, max_size=4 * P))]
    )
    std = np.array(data.draw(st.lists(st.floats(0.0, 100.0), min_size=4 * P, max_size=4 * P)))
    out = perturb(policy, mean, std, [np.random.default_rng(seed)], 8)
    raw = mean[:, None] + np.random.default_rng(seed).standard_normal((8, 4 * P))[None] * std
    assert np.all(out[..., 2 * P :] >= floor)
    assert np.array_equal(out[..., : 2 * P], raw[..., : 2 * P])
    ok = raw[..., 2 * P :] >= floor
    assert np.array_equal(out[..., 2 * P :][ok], raw[..., 2 * P :][ok])
    assert np.all(out[..., 2 * P :][~ok] == floor)


def test_project_spd_clips_eigenvalues_only():
    """An indefinite matrix keeps its eigenvectors and its valid eigenvalue.

    The low one becomes the floor.
    """
    c, s = np.cos(0.3), np.sin(0.3)
    V = np.array([[c, -s], [s, c]])
    K = V @ np.diag([-40.0, 120.0]) @ V.T
    k = np.array([[K[0, 0], K[0, 1], K[1, 1]]])
    out = _sym(project_spd(k, 2.0))[0]
    np.testing.assert_allclose(out, V @ np.diag([2.0, 120.0]) @ V.T, rtol=0, atol=1e-12)


def test_project_spd_exact_floor():
    """Projected matrices have min eigenvalue >= floor exactly and are fixed by project_spd."""
    k = np.random.default_rng(0).standard_normal((2000, 3)) * 100.0
    out = project_spd(k, 1.0)
    assert np.all(min_eigenvalue_2x2(_sym(out)) >= 1.0)
    assert np.array_equal(project_spd(out, 1.0), out)


def _check_learner_mean(learner, policy, floor):
    assert_spd_floor(policy.stiffness_matrices(learner.mean), floor)


@pytest.mark.slow
@HYP
@given(data=st.data(), floor=floor_st, seed=st.integers(0, 2**32 - 1), n_updates=st.integers(1, 5))
def test_pi2_mean_stays_spd(data, floor, seed, n_updates):
    """After PI2 updates with random costs every mean K_j is SPD (from an indefinite start too)."""
    policy = CDMP(BASIS, 10.0, floor)
    theta0 = thetas(data.draw, 1)[0]
    scale = np.array(data.draw(st.lists(st.floats(0.0, 100.0), min_size=5 * P, max_size=5 * P)))
    K = data.draw(st.integers(2, 10))
    sigma = data.draw(st.integers(0, K - 1))
    lr = PI2(
        policy,
        theta0,
        scale,
        0.99,
        [np.random.default_rng(seed)],
        K,
        sigma,
        data.draw(st.floats(0.1, 100.0)),
    )
    rng = np.random.default_rng(seed + 7)
    for _ in range(n_updates):
        th = lr.ask()
        costs = rng.exponential(1.0, th.shape[:2] + (N,)) * 10.0 ** rng.uniform(-3, 10)
        lr.tell(costs)
        _check_learner_mean(lr, policy, floor)


@pytest.mark.slow
@HYP
@given(
    data=st.data(), floor=floor_st, seed=st.integers(0, 2**32 - 1), n_updates=st.integers(1, 12)
)
def test_power_mean_stays_spd(data, floor, seed, n_updates):
    """After PoWER updates with random positive rewards, every K_j of the mean is SPD."""
    policy = CDMP(BASIS, 10.0, floor)
    theta0 = thetas(data.draw, 1)[0]
    scale = np.array(data.draw(st.lists(st.floats(0.0, 100.0), min_size=5 * P, max_size=5 * P)))
    lr = PoWER(
        policy, theta0, scale, 0.99, [np.random.default_rng(seed)], data.draw(st.integers(1, 6))
    )
    rng = np.random.default_rng(seed + 7)
    for _ in range(n_updates):
        th = lr.ask()
        lr.tell(rng.uniform(1e-6, 1.0, th.shape[:2] + (N,)) * 10.0 ** rng.uniform(-3, 3))
        _check_learner_mean(lr, policy, floor)
