"""Stiffness structures (full / diagonal / fixed).

The same random draws, frozen entries untouched, K SPS.
"""

import numpy as np
import pytest
from hypothesis import given, strategies as st

from cpi2_ros.core.exploration import perturb
from cpi2_ros.core.experiment import Session
from cpi2_ros.core.learners import PI2, PoWER
from cpi2_ros.core.policies import (
    CDMP,
    GainScheduledDMP,
    _sym,
    min_eigenvalue_2x2,
    project_spd_diagonal,
)
from cpi2_ros.core.settings import load_settings
from test_core_spd_properties import BASIS, HYP, N, P, assert_spd_floor, floor_st, k_free, thetas

EXPLORATION = st.fixed_dictionaries(
    {"mu": st.floats(0.0, 0.1), "stiffness": st.floats(0.0, 100.0)}
)


def cdmp(structure, floor=1.0):
    policy = CDMP(BASIS, 10.0, floor)
    policy.stiffness_structure = structure
    return policy


def k_part(theta, n_basis=P):
    return theta[..., 2 * n_basis :].reshape(theta.shape[:-1] + (n_basis, 3))


def spd_mean(draw):
    """Return a parameter vector whose K_j are SPD (as every learner mean is), with any k12."""
    theta = thetas(draw, 1)[0]
    k = k_part(theta)
    k[:, 0] = np.abs(k[:, 0]) + np.abs(k[:, 1]) + 2.0
    k[:, 2] = np.abs(k[:, 2]) + np.abs(k[:, 1]) + 2.0
    return theta


@HYP
@given(
    data=st.data(),
    ex=EXPLORATION,
    floor=floor_st,
    n=st.integers(1, 10),
    seed=st.integers(0, 2**32 - 1),
)
@pytest.mark.slow
def test_structures_draw_the_same_mu_noise_and_freeze_their_entries(data, ex, floor, n, seed):
    """Perturbing with full, diagonal and fixed K_j.

    Identical mu_j, frozen entries exactly the mean's, K SPS.
    """
    mean = spd_mean(data.draw)[None]
    out = {}
    for structure in ("full", "diagonal", "fixed"):
        policy = cdmp(structure, min(floor, 1.0))
        out[structure] = perturb(
            policy, mean, policy.noise_scale(ex), [np.random.default_rng(seed)], n
        )
        assert_spd_floor(policy.stiffness_matrices(out[structure]), min(floor, 1.0))
    assert np.array_equal(out["full"][..., : 2 * P], out["diagonal"][..., : 2 * P])
    assert np.array_equal(out["full"][..., : 2 * P], out["fixed"][..., : 2 * P])
    k0 = k_part(mean[0])
    assert np.array_equal(k_part(out["diagonal"])[..., 1], np.broadcast_to(k0[:, 1], (1, n, P)))
    assert np.array_equal(k_part(out["fixed"]), np.broadcast_to(k0, (1, n, P, 3)))
    if ex["stiffness"] >= 0.01:  # the free entries do move
        assert not np.array_equal(
            k_part(out["diagonal"])[..., 0], np.broadcast_to(k0[:, 0], (1, n, P))
        )


@pytest.mark.slow
@HYP
@given(data=st.data(), floor=floor_st)
def test_project_spd_diagonal_never_touches_k12(data, floor):
    """Any (often indefinite) K_j comes out SPS above the floor with k12 exactly kept.

    Valid rows bit for bit.
    """
    k = np.array([data.draw(k_free()) for _ in range(data.draw(st.integers(1, 12)))])
    before = k.copy()
    out = project_spd_diagonal(k, floor)
    assert np.array_equal(k, before)  # not modified in place
    assert np.array_equal(out[:, 1], k[:, 1])
    assert_spd_floor(_sym(out), floor)
    valid = min_eigenvalue_2x2(_sym(k)) >= floor
    assert np.array_equal(out[valid], k[valid])
    assert np.array_equal(project_spd_diagonal(out, floor), out)  # idempotent


def test_project_spd_diagonal_clips_a_diagonal_matrix():
    """With k12 = 0 the projection is the eigenvalue clip: only the low diagonal entry moves."""
    out = project_spd_diagonal(np.array([[-3.0, 0.0, 250.0], [0.5, 0.0, 0.2]]), 1.0)
    assert out.tolist() == [[1.0, 0.0, 250.0], [1.0, 0.0, 1.0]]


@HYP
@given(
    data=st.data(),
    structure=st.sampled_from(["diagonal", "fixed"]),
    algorithm=st.sampled_from(["pi2", "power"]),
    seed=st.integers(0, 2**32 - 1),
    n_updates=st.integers(1, 6),
)
@pytest.mark.slow
def test_learners_keep_frozen_entries_and_spd(data, structure, algorithm, seed, n_updates):
    """PI² and PoWER updates under random costs move only the free entries.

    Every mean K_j stays SPS.
    """
    policy = cdmp(structure)
    theta0 = spd_mean(data.draw)
    scale = policy.noise_scale(
        {"mu": data.draw(st.floats(0.0, 0.1)), "stiffness": data.draw(st.floats(1.0, 100.0))}
    )
    rngs = [np.random.default_rng(seed)]
    lr = (
        PI2(policy, theta0, scale, 0.99, rngs, 6, 3)
        if algorithm == "pi2"
        else PoWER(policy, theta0, scale, 0.99, rngs, 3)
    )
    rng = np.random.default_rng(seed + 1)
    for _ in range(n_updates):
        th = lr.ask()
        lr.tell(rng.uniform(1e-3, 1.0, th.shape[:2] + (N,)) * 10.0 ** rng.uniform(-3, 6))
        assert_spd_floor(policy.stiffness_matrices(lr.mean), 1.0)
    k, k0 = k_part(lr.mean[0]), k_part(theta0)
    frozen = [1] if structure == "diagonal" else [0, 1, 2]
    assert np.array_equal(k[:, frozen], k0[:, frozen])


@HYP
@given(data=st.data(), seed=st.integers(0, 2**32 - 1))
def test_dmp_fixed_structure_freezes_the_gains(data, seed):
    """The per-DoF DMP with 'fixed' explores no gain; its weight noise is that of 'full'."""
    draws = {}
    for structure in ("full", "fixed"):
        policy = GainScheduledDMP(BASIS, 10.0, [0, 0], [1, 1], 25.0, 6.25, 0.01, 0.01)
        policy.stiffness_structure = structure
        mean = np.concatenate([np.zeros(2 * P), np.full(2 * P, 150.0)])[None]
        draws[structure] = perturb(
            policy,
            mean,
            policy.noise_scale({"dmp_weights": 20.0, "dmp_gains": 10.0}),
            [np.random.default_rng(seed)],
            5,
        )
    assert np.array_equal(draws["full"][..., : 2 * P], draws["fixed"][..., : 2 * P])
    assert np.all(draws["fixed"][..., 2 * P :] == 150.0)
    assert not np.all(draws["full"][..., 2 * P :] == 150.0)


@pytest.mark.parametrize("structure", ["diagonal", "fixed"])
def test_session_with_structure_learns_only_the_free_entries(structure):
    """A short via-points session: the settings key reaches the policy.

    Frozen entries end where they began.
    """
    s = load_settings(
        "via-points",
        overrides={"policy": {"stiffness_structure": structure}, "experiment": {"rollouts": 60}},
    )
    sess = Session(s, "cpi2", [0, 1]).run_all()
    assert sess.policy.stiffness_structure == structure
    P10 = sess.policy.n_basis
    k, k0 = k_part(sess.learner.mean, P10), k_part(sess.theta0, P10)
    assert np.all(k[..., 1] == 0.0)
    if structure == "fixed":
        assert np.array_equal(k, np.broadcast_to(k0, k.shape))
    else:
        assert not np.array_equal(k[..., 0], np.broadcast_to(k0[:, 0], k[..., 0].shape))
    assert not np.array_equal(
        sess.learner.mean[:, : 2 * P10], np.broadcast_to(sess.theta0[: 2 * P10], (2, 2 * P10))
    )
