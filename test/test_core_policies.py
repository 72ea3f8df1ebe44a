"""Demonstration fitting and reproduction by the C-DMP and the per-DoF DMP."""

import numpy as np
import pytest

from cpi2_ros.core import engine
from cpi2_ros.core.policies import (
    CDMP,
    GainScheduledDMP,
    demonstrations,
    make_policy,
    minimum_jerk,
    stiffness_from_variability,
)
from cpi2_ros.core.settings import load_settings, n_steps


def _rollout(settings, policy, theta, eng="auto"):
    p = settings["plant"]
    return engine.rollout(
        policy.schedules(theta),
        policy.kappa,
        engine.plant_from_settings(settings),
        p["x0"],
        p["v0"],
        eng,
    )


def _demo(settings):
    t = np.arange(n_steps(settings) + 1) * settings["plant"]["dt"]
    xs, vs, as_ = demonstrations(settings, t)
    return xs.mean(0)


def test_minimum_jerk_boundary_conditions():
    """The min-jerk demo starts and ends at rest at start and goal, with consistent derivatives."""
    t = np.linspace(0.0, 0.5, 2001)
    x, v, a = minimum_jerk([0.0, 0.0], [1.0, 2.0], 0.5, t)
    np.testing.assert_allclose(x[0], [0, 0], atol=1e-15)
    np.testing.assert_allclose(x[-1], [1, 2], atol=1e-12)
    np.testing.assert_allclose(v[[0, -1]], 0.0, atol=1e-12)
    np.testing.assert_allclose(a[[0, -1]], 0.0, atol=1e-9)
    np.testing.assert_allclose(np.gradient(x, t, axis=0)[1:-1], v[1:-1], atol=1e-5)
    np.testing.assert_allclose(np.gradient(v, t, axis=0)[1:-1], a[1:-1], atol=1e-3)


@pytest.mark.parametrize(
    "eng",
    [
        "numpy",
        pytest.param(
            "numba",
            marks=pytest.mark.skipif(not engine.numba_available(), reason="numba not installed"),
        ),
    ],
)
def test_cdmp_reproduces_demo_within_3mm(eng):
    """The C-DMP fitted to the min-jerk demo, rolled out in the engine, stays within 3 mm of it."""
    s = load_settings("via-points")
    policy, theta0 = make_policy(s, "cdmp")
    traj = _rollout(s, policy, theta0, eng)
    err = np.linalg.norm(traj.x[0] - _demo(s), axis=-1)
    assert err.max() <= 3e-3
    np.testing.assert_allclose(traj.x[0, -1], s["demo"]["goal"], atol=3e-3)
    np.testing.assert_allclose(
        policy.stiffness_matrices(theta0), np.repeat(150.0 * np.eye(2)[None], 10, 0)
    )


@pytest.mark.parametrize("anisotropic", [False, True])
def test_cdmp_fit_is_exact_for_realisable_path(anisotropic):
    """A path executed by a C-DMP is fitted back (given its K_j) to attractors with its x_ref."""
    s = load_settings("via-points")
    policy, theta0 = make_policy(s, "cdmp")
    theta = theta0 + np.concatenate([np.random.default_rng(3).normal(0, 0.05, 20), np.zeros(30)])
    if anisotropic:  # K_j varying along the movement, with couplings
        P = policy.n_basis
        k = np.stack(
            [np.linspace(100, 250, P), np.linspace(-40, 40, P), np.linspace(220, 120, P)], -1
        )
        theta[2 * P :] = k.ravel()
    sched = policy.schedules(theta)
    traj = _rollout(s, policy, theta, "numpy")
    a = traj.a[0]
    fitted = policy.fit(
        traj.x[0], traj.v[0], np.concatenate([a, a[-1:]]), policy.stiffness_matrices(theta)
    )
    np.testing.assert_allclose(policy.stiffness_matrices(fitted), policy.stiffness_matrices(theta))
    np.testing.assert_allclose(policy.schedules(fitted).x_ref, sched.x_ref, atol=1e-8)


def test_dmp_reference_reproduces_demo_within_1mm():
    """The per-DoF DMP's x_ref reproduces the demo within 1 mm and its K_t is diagonal."""
    s = load_settings("via-points")
    policy, theta0 = make_policy(s, "dmp")
    assert isinstance(policy, GainScheduledDMP)
    sched = policy.schedules(theta0)
    N = n_steps(s)
    err = np.linalg.norm(sched.x_ref[0] - _demo(s)[:N], axis=-1)
    assert err.max() <= 1e-3
    assert np.all(sched.K[..., 0, 1] == 0) and np.all(sched.K[..., 1, 0] == 0)
    np.testing.assert_allclose(sched.K[..., 0, 0], 150.0)
    assert np.abs(sched.v_ref).max() > 1.0  # the DMP tracks a moving reference velocity


def test_dmp_reference_is_linear_in_weights():
    """Y = y_free + M w: schedules of a sum of weight offsets superpose."""
    s = load_settings("via-points")
    policy, theta0 = make_policy(s, "dmp")
    rng = np.random.default_rng(0)
    d1, d2 = np.zeros_like(theta0), np.zeros_like(theta0)
    d1[:20], d2[:20] = rng.normal(0, 20, 20), rng.normal(0, 20, 20)
    x0 = policy.schedules(theta0).x_ref
    x1, x2 = policy.schedules(theta0 + d1).x_ref, policy.schedules(theta0 + d2).x_ref
    x12 = policy.schedules(theta0 + d1 + d2).x_ref
    np.testing.assert_allclose(x12 - x0, (x1 - x0) + (x2 - x0), atol=1e-10)
    assert np.abs(x1 - x0).max() > 1e-3


def test_fitted_stiffness_is_spd_within_range():
    """With policy.fit_stiffness the K_j are SPD, not isotropic, within policy.stiffness_range."""
    s = load_settings(
        "via-points",
        overrides={"policy": {"fit_stiffness": True, "stiffness_range": [80.0, 260.0]}},
    )
    policy, theta0 = make_policy(s, "cdmp")
    K = policy.stiffness_matrices(theta0)
    assert np.array_equal(K, np.swapaxes(K, -1, -2))
    lam = np.linalg.eigvalsh(K)
    assert lam.min() >= 80.0 * (1 - 1e-9) and lam.max() <= 260.0 * (1 + 1e-9)
    # the log-linear map spans the whole range, and the jitter makes K_j anisotropic
    assert lam.min() == pytest.approx(80.0, rel=1e-9) and lam.max() == pytest.approx(
        260.0, rel=1e-9
    )
    assert np.abs(K[:, 0, 1]).max() > 1.0


def test_stiffness_from_variability_is_stiff_where_demos_agree():
    """Low variance along an axis gives the high stiffness along it (inverse covariance)."""
    n, N = 6, 40
    rng = np.random.default_rng(0)
    xs = np.zeros((n, N, 2))
    xs[..., 0] = rng.normal(0, 0.1, (n, 1))  # wide along x
    xs[..., 1] = rng.normal(0, 0.001, (n, 1))  # narrow along y
    h = np.full((N, 2), 0.5)
    K = stiffness_from_variability(xs, h, 100.0, 200.0)
    assert np.all(K[:, 1, 1] > K[:, 0, 0])
    np.testing.assert_allclose(np.linalg.eigvalsh(K)[:, 0], 100.0, rtol=1e-6)


def test_cdmp_with_fitted_stiffness_reproduces_demo_within_3mm():
    """With stiffness fitted from variability, the C-DMP reproduces its mean demo within 3 mm."""
    for kappa in (10.0, 25.0):
        s = load_settings("via-gains", overrides={"policy": {"kappa_v": kappa}})
        policy, theta0 = make_policy(s, "cdmp")
        traj = _rollout(s, policy, theta0)
        assert np.linalg.norm(traj.x[0] - _demo(s), axis=-1).max() <= 3e-3


def test_split_join_roundtrip():
    """Split and join are inverses for both policy layouts."""
    s = load_settings("via-points")
    for kind in ("cdmp", "dmp"):
        policy, theta0 = make_policy(s, kind)
        theta = theta0 + np.random.default_rng(1).normal(0, 1, theta0.shape)
        np.testing.assert_array_equal(policy.join(policy.split(theta)), theta)


def test_cdmp_schedules_follow_basis():
    """x_ref = sum_j h_j mu_j, K_t = sum_j h_j K_j and v_ref = 0 for a C-DMP."""
    s = load_settings("via-points")
    policy, theta0 = make_policy(s, "cdmp")
    assert isinstance(policy, CDMP)
    theta = theta0 + np.random.default_rng(2).normal(0, 5, theta0.shape)
    sch = policy.schedules(theta)
    f = policy.split(theta)
    np.testing.assert_allclose(sch.x_ref[0], policy.basis.h @ f["mu"], atol=1e-12)
    np.testing.assert_allclose(
        sch.K[0], np.einsum("np,pij->nij", policy.basis.h, f["K"]), atol=1e-10
    )
    assert np.all(sch.v_ref == 0)
