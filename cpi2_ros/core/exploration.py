r"""Exploration noise that keeps every perturbed stiffness matrix symmetric positive definite.

Noise is drawn once per rollout (constant over the rollout, as in the paper): Gaussian on each
attractor :math:`\epsilon^X_j \sim N(0, \xi^{X2} I)` and on the three free entries of each
symmetric :math:`K_j` with std :math:`\xi^P`.  The perturbed :math:`K_j + \Xi_j` is projected
onto the SPD cone by clipping its eigenvalues at a floor; learners then use the *effective*
noise (projected parameters minus the mean), so that every update is a convex combination of
SPD matrices and stays SPD.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

from . import fused
from .policies import Policy


def decayed_scale(
    scale: np.ndarray, gamma: float, n_updates: int, mode: str = "power", divisor: float = 1.0
) -> np.ndarray:
    r"""Exploration std after ``n_updates`` updates.

    ``mode="power"``: :math:`\xi\gamma^{\vartheta}` (PI², C-PI²);
    ``"fractional"``: :math:`\xi\gamma^{\vartheta/divisor}`;
    ``"literal"``: :math:`\xi\gamma^{\vartheta}/divisor` (the paper's PoWER formula as printed).
    """
    if mode == "power":
        return scale * gamma**n_updates
    if mode == "fractional":
        return scale * gamma ** (n_updates / divisor)
    if mode == "literal":
        return scale * gamma**n_updates / divisor
    raise ValueError(f"unknown decay mode {mode!r}")


def perturb(
    policy: Policy, mean: np.ndarray, std: np.ndarray, rngs: Sequence[np.random.Generator], n: int
) -> np.ndarray:
    r"""Draw ``n`` perturbed parameter vectors per seed.

    Parameters
    ----------
    mean : ndarray, shape (S, D)
        The current policy parameters of each of the S seeds.
    std : ndarray, shape (D,)
        Per-parameter exploration std.
    rngs : sequence of S generators
        Seed s draws only from ``rngs[s]``, so results do not depend on how seeds are batched.

    Returns
    -------
    ndarray, shape (S, n, D)
        Projected (valid) parameters :math:`\theta + \epsilon`.
    """
    eps = np.empty((len(rngs), n, mean.shape[-1]))
    for row, rng in zip(eps, rngs):  # drawn in place: the numbers of standard_normal((n, D))
        rng.standard_normal(out=row)
    return policy.project(fused.explore(mean, eps, std))  # mean + eps * std
