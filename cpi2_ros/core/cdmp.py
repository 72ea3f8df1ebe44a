"""The Correlated DMP (C-DMP): attractors and full SPS stiffness matrices in D dimensions."""

from __future__ import annotations

import numpy as np

from . import fused
from .basis import Basis
from .kernels import basis_sum
from .schedules import Policy, Schedules
from .spd import (
    _sym,
    diagonal_free,
    free_entries,
    free_index,
    n_free,
    project_spd,
    project_spd_diagonal,
)

STIFFNESS_STRUCTURES = ("full", "diagonal", "fixed")


def free_mask(structure: str, n_dof: int) -> np.ndarray:
    """Return which free entries of a :math:`K_j` a structure learns (1.0) or freezes (0.0).

    ``full``: all :math:`D(D+1)/2`; ``diagonal``: the :math:`D` diagonal ones; ``fixed``: none.
    """
    if structure not in STIFFNESS_STRUCTURES:
        raise ValueError(f"unknown stiffness structure {structure!r}")
    if structure == "full":
        return np.ones(n_free(n_dof))
    if structure == "diagonal":
        return diagonal_free(n_dof).astype(float)
    return np.zeros(n_free(n_dof))


class CDMP(Policy):
    r"""Correlated DMP.

    P attractors :math:`\mu_j \in R^D` and full SPS stiffness matrices :math:`K_j`.

    .. math::
        x_{t,d} = \sum_j h_{t,j}\,\mu_j,\qquad K_t = \sum_j h_{t,j} K_j,\qquad
        \ddot x_{t,d} = K_t (x_{t,d} - x_t) - \kappa^V \dot x_t

    :math:`\theta = [\mu_1 .. \mu_P,\ k_1 .. k_P]` with :math:`k_j` the :math:`D(D+1)/2` free
    entries of :math:`K_j` (row-major upper triangle; :math:`(k_{11}, k_{12}, k_{22})` in the
    plane), so ``dim = P (D + D(D+1)/2)``.  :attr:`stiffness_structure` ``"diagonal"`` or
    ``"fixed"`` leaves the off-diagonal entries or the whole :math:`K_j` at its initial value: the
    exploration noise of the frozen entries is zero (the same random numbers are drawn, so the
    :math:`\mu_j` noise does not change) and the projection never touches them.
    """

    kind = "cdmp"

    def __init__(self, basis: Basis, kappa: float, min_eigenvalue: float = 1.0, n_dof: int = 2):
        self.basis, self.kappa, self.min_eigenvalue = basis, float(kappa), float(min_eigenvalue)
        if int(n_dof) < 1:
            raise ValueError(f"a C-DMP needs D >= 1 degrees of freedom, got {n_dof!r}")
        P, D = basis.n_basis, int(n_dof)
        self.n_basis, self.n_dof, self.n_free = P, D, n_free(D)
        self.dim = P * (D + self.n_free)
        self.param_basis = np.concatenate(
            [np.repeat(np.arange(P), D), np.repeat(np.arange(P), self.n_free)]
        )

    def _mu_k(self, theta):
        P, D = self.n_basis, self.n_dof
        lead = theta.shape[:-1]
        return theta[..., : D * P].reshape(lead + (P, D)), theta[..., D * P :].reshape(
            lead + (P, self.n_free)
        )

    def stiffness_matrices(self, theta):
        return _sym(self._mu_k(theta)[1])

    def split(self, theta):
        mu, k = self._mu_k(np.asarray(theta, float))
        return {"mu": mu.copy(), "K": _sym(k)}

    def join(self, fields):
        mu = np.asarray(fields["mu"], float).reshape(self.n_basis, self.n_dof)
        K = np.asarray(fields["K"], float).reshape(self.n_basis, self.n_dof, self.n_dof)
        return np.concatenate([mu.ravel(), free_entries(K).ravel()])

    def schedules(self, theta):
        theta = np.atleast_2d(theta)
        mu, k = self._mu_k(theta)
        h = self.basis.h
        x_ref = basis_sum(h, mu)
        return Schedules(x_ref, np.zeros_like(x_ref), _sym(basis_sum(h, k)))

    def project(self, theta):
        if self.stiffness_structure == "fixed":
            return theta
        if self.n_dof == 2:  # the common case, every matrix above the floor, in one pass
            low = fused.any_below_plane(theta, self.n_basis * 2, self.min_eigenvalue)
            if low is False:
                return theta
        mu, k = self._mu_k(theta)
        if self.stiffness_structure == "diagonal":
            k2 = project_spd_diagonal(k, self.min_eigenvalue)
        else:
            k2 = project_spd(k, self.min_eigenvalue)
        if k2 is k:
            return theta
        return np.concatenate(
            [mu.reshape(theta.shape[:-1] + (-1,)), k2.reshape(theta.shape[:-1] + (-1,))], -1
        )

    def noise_scale(self, exploration):
        P = self.n_basis
        free = np.tile(free_mask(self.stiffness_structure, self.n_dof), P)
        return np.concatenate(
            [np.full(self.n_dof * P, exploration["mu"]), free * exploration["stiffness"]]
        )

    def fit(self, x, v, a, K_j: np.ndarray) -> np.ndarray:
        r"""Fit the attractors to a demonstration for given stiffness matrices ``K_j`` (P, D, D).

        Inverting eq. (1) for the desired position gives, at every step,
        :math:`\sum_j h_{t,j}\mu_j = K_t^{-1}(\ddot x_t + \kappa^V \dot x_t) + x_t`, solved for
        the :math:`\mu_j` by least squares.  Returns :math:`\theta`.
        """
        h = self.basis.h
        N = h.shape[0]
        K_t = np.einsum("np,pij->nij", h, K_j)
        y = np.linalg.solve(K_t, (a[:N] + self.kappa * v[:N])[..., None])[..., 0] + x[:N]
        mu = np.linalg.lstsq(h, y, rcond=None)[0]
        rows, cols = free_index(self.n_dof)
        return np.concatenate([mu.ravel(), K_j[:, rows, cols].ravel()])
