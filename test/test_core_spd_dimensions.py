"""Property tests in D = 1..6.

Perturbed, projected and learned K_j stay SPS, frozen entries stay put.
"""

import numpy as np
import pytest
from hypothesis import given, strategies as st

from cpi2_ros.core.exploration import perturb
from cpi2_ros.core.learners import PI2, PoWER
from cpi2_ros.core.policies import (
    CDMP,
    GainScheduledDMP,
    _sym,
    min_eigenvalue,
    project_spd,
    project_spd_diagonal,
)
from cpi2_ros.core.spd import diagonal_free, dof_of_free, free_entries, free_index, n_free
from test_core_spd_properties import BASIS, HYP, N, P, assert_spd_floor, floor_st

DOF = st.integers(1, 6)
EXPLORATION = st.fixed_dictionaries(
    {"mu": st.floats(0.0, 0.1), "stiffness": st.floats(0.0, 100.0)}
)


def random_free(rng, n, D, kind):
    """Return (n, D(D+1)/2) free entries: indefinite, near-singular PSD, or SPD, much coupled."""
    V = np.linalg.qr(rng.standard_normal((n, D, D)))[0]
    if kind == "indefinite":
        lam = rng.uniform(-300.0, 500.0, (n, D))
    elif kind == "singular":
        lam = rng.uniform(0.0, 400.0, (n, D)) * (rng.uniform(size=(n, D)) < 0.5)
    else:
        lam = rng.uniform(2.0, 500.0, (n, D))
    return free_entries(np.einsum("nij,nj,nkj->nik", V, lam, V))


def random_theta(rng, D, kind, n=1):
    mu = rng.uniform(-2.0, 2.0, (n, P * D))
    return np.concatenate([mu, random_free(rng, n * P, D, kind).reshape(n, -1)], -1)


def cdmp(D, floor, structure="full"):
    policy = CDMP(BASIS, 10.0, floor, D)
    policy.stiffness_structure = structure
    return policy


def k_part(policy, theta):
    return theta[..., policy.n_dof * P :].reshape(theta.shape[:-1] + (P, policy.n_free))


def test_free_entries_layout():
    """Row-major upper triangle: (k11, k12, k22) in the plane.

    _sym and free_entries invert each other.
    """
    assert [list(a) for a in free_index(2)] == [[0, 0, 1], [0, 1, 1]]
    assert diagonal_free(3).tolist() == [True, False, False, True, False, True]
    for D in range(1, 8):
        assert dof_of_free(n_free(D)) == D
        k = np.random.default_rng(D).standard_normal((4, n_free(D)))
        K = _sym(k)
        assert np.array_equal(K, np.swapaxes(K, -1, -2)) and np.array_equal(free_entries(K), k)


@HYP
@given(
    D=DOF,
    floor=floor_st,
    kind=st.sampled_from(["indefinite", "singular", "spd"]),
    n=st.integers(1, 8),
    seed=st.integers(0, 2**32 - 1),
    scale=st.floats(0.0, 100.0),
)
def test_perturb_gives_spd_in_any_dimension(D, floor, kind, n, seed, scale):
    """Every perturbed K_j is SPS with min eigenvalue >= the floor.

    The attractors and valid K_j are the raw draws.
    """
    rng = np.random.default_rng(seed)
    policy = cdmp(D, floor)
    mean = random_theta(rng, D, kind, 2)
    std = rng.uniform(0.0, scale, policy.dim)
    out = perturb(
        policy, mean, std, [np.random.default_rng(seed), np.random.default_rng(seed + 1)], n
    )
    assert out.shape == (2, n, policy.dim)
    assert_spd_floor(policy.stiffness_matrices(out), floor)
    raw = (
        mean[:, None, :]
        + np.stack(
            [np.random.default_rng(s).standard_normal((n, policy.dim)) for s in (seed, seed + 1)]
        )
        * std
    )
    assert np.array_equal(out[..., : D * P], raw[..., : D * P])
    valid = min_eigenvalue(_sym(k_part(policy, raw))) >= floor
    assert np.array_equal(k_part(policy, out)[valid], k_part(policy, raw)[valid])
    assert np.array_equal(policy.project(out), out)  # idempotent


@HYP
@given(D=DOF, floor=floor_st, seed=st.integers(0, 2**32 - 1))
def test_projections_in_any_dimension(D, floor, seed):
    """project_spd and project_spd_diagonal.

    SPS above the floor, valid rows bit for bit, inputs untouched, off-diagonal entries exactly
    kept by the diagonal one, both idempotent.
    """
    rng = np.random.default_rng(seed)
    k = np.concatenate(
        [random_free(rng, 6, D, kind) for kind in ("indefinite", "singular", "spd")]
    )
    before = k.copy()
    valid = min_eigenvalue(_sym(k)) >= floor
    for project in (project_spd, project_spd_diagonal):
        out = project(k, floor)
        assert np.array_equal(k, before)
        assert_spd_floor(_sym(out), floor)
        assert np.array_equal(out[valid], k[valid])
        assert np.array_equal(project(out, floor), out)
    off = ~diagonal_free(D)
    assert np.array_equal(project_spd_diagonal(k, floor)[:, off], k[:, off])


@pytest.mark.slow
@HYP
@given(D=DOF, ex=EXPLORATION, n=st.integers(1, 8), seed=st.integers(0, 2**32 - 1))
def test_structures_freeze_their_entries_in_any_dimension(D, ex, n, seed):
    """full, diagonal and fixed draw the same attractor noise.

    Diagonal keeps every off-diagonal entry, fixed the whole K_j, exactly the mean's.
    """
    mean = random_theta(np.random.default_rng(seed), D, "spd")
    out = {}
    for structure in ("full", "diagonal", "fixed"):
        policy = cdmp(D, 1.0, structure)
        out[structure] = perturb(
            policy, mean, policy.noise_scale(ex), [np.random.default_rng(seed)], n
        )
        assert_spd_floor(policy.stiffness_matrices(out[structure]), 1.0)
    assert np.array_equal(out["full"][..., : D * P], out["diagonal"][..., : D * P])
    assert np.array_equal(out["full"][..., : D * P], out["fixed"][..., : D * P])
    policy = cdmp(D, 1.0)
    k0, off = k_part(policy, mean[0]), ~diagonal_free(D)
    assert np.array_equal(
        k_part(policy, out["diagonal"])[..., off],
        np.broadcast_to(k0[:, off], (1, n, P, int(off.sum()))),
    )
    assert np.array_equal(k_part(policy, out["fixed"]), np.broadcast_to(k0, (1, n) + k0.shape))


@HYP
@given(
    D=DOF,
    floor=floor_st,
    structure=st.sampled_from(["full", "diagonal", "fixed"]),
    algorithm=st.sampled_from(["pi2", "power"]),
    seed=st.integers(0, 2**32 - 1),
    n_updates=st.integers(1, 6),
)
@pytest.mark.slow
def test_learner_means_stay_spd_in_any_dimension(D, floor, structure, algorithm, seed, n_updates):
    """Check that PI² / PoWER updates keep every mean K_j SPS above the floor.

    With random costs or rewards, from an indefinite start too; frozen entries never move.
    """
    rng = np.random.default_rng(seed)
    policy = cdmp(D, floor, structure)
    theta0 = random_theta(
        rng, D, "spd" if structure != "full" else rng.choice(["indefinite", "spd"])
    )[0]
    scale = policy.noise_scale({"mu": 0.05, "stiffness": float(rng.uniform(0.0, 100.0))})
    if algorithm == "pi2":
        lr = PI2(policy, theta0, scale, 0.99, [np.random.default_rng(seed)], 6, 3, 10.0)
    else:
        lr = PoWER(policy, theta0, scale, 0.99, [np.random.default_rng(seed)], 3)
    frozen = {
        "full": np.zeros(policy.n_free, bool),
        "diagonal": ~diagonal_free(D),
        "fixed": np.ones(policy.n_free, bool),
    }[structure]
    for _ in range(n_updates):
        th = lr.ask()
        if algorithm == "pi2":
            lr.tell(rng.exponential(1.0, th.shape[:2] + (N,)) * 10.0 ** rng.uniform(-3, 10))
        else:
            lr.tell(rng.uniform(1e-6, 1.0, th.shape[:2] + (N,)))
        K = policy.stiffness_matrices(lr.mean)
        if structure == "full" or np.all(
            min_eigenvalue(_sym(k_part(policy, theta0[None]))) >= floor
        ):
            assert_spd_floor(K, floor)
        assert np.array_equal(
            k_part(policy, lr.mean)[..., frozen], k_part(policy, theta0[None])[..., frozen]
        )


@HYP
@given(D=DOF, floor=floor_st, seed=st.integers(0, 2**32 - 1))
def test_dmp_gains_stay_above_the_floor_in_any_dimension(D, floor, seed):
    """The per-DoF DMP of D gain schedules.

    Perturbed gains are clipped at the floor, weights untouched.
    """
    rng = np.random.default_rng(seed)
    policy = GainScheduledDMP(BASIS, 10.0, np.zeros(D), np.ones(D), 25.0, 6.25, 0.01, 0.01, floor)
    assert policy.dim == 2 * P * D and policy.stiffness_matrices(np.ones(policy.dim)).shape == (
        P,
        D,
        D,
    )
    mean = rng.uniform(-300.0, 500.0, (1, policy.dim))
    std = rng.uniform(0.0, 100.0, policy.dim)
    out = perturb(policy, mean, std, [np.random.default_rng(seed)], 8)
    raw = mean[:, None] + np.random.default_rng(seed).standard_normal((8, policy.dim))[None] * std
    assert np.all(out[..., D * P :] >= floor)
    assert np.array_equal(out[..., : D * P], raw[..., : D * P])
    ok = raw[..., D * P :] >= floor
    assert np.array_equal(out[..., D * P :][ok], raw[..., D * P :][ok])
