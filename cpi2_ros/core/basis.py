r"""Time grid and normalised Gaussian basis functions.

The paper's symbols: :math:`t_i = i\,\Delta t` for :math:`i = 0..N-1`,
:math:`\psi_{t_i,j} = \mathcal N(t_i; \mu^T_j, \Sigma^T_j)` with centres equally spaced on
:math:`[0, T]`, and :math:`h_{t_i,j} = \psi_{t_i,j} / \sum_l \psi_{t_i,l}`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Basis:
    r"""Gaussians in time on the rollout's step grid.

    Attributes
    ----------
    t : ndarray, shape (N,)
        Step times :math:`t_i`.
    psi : ndarray, shape (N, P)
        Unnormalised Gaussians :math:`\psi_{t_i,j}` (peak 1); PI²'s temporal averaging uses them.
    h : ndarray, shape (N, P)
        Normalised activations :math:`h_{t_i,j}`; each row sums to 1.
    """

    t: np.ndarray
    psi: np.ndarray
    h: np.ndarray

    @property
    def n_steps(self) -> int:
        return self.t.shape[0]

    @property
    def n_basis(self) -> int:
        return self.h.shape[1]


def make_basis(n_steps: int, dt: float, n_basis: int, width: float) -> Basis:
    """Build :class:`Basis` for ``n_steps`` steps of ``dt`` with ``n_basis`` Gaussians.

    ``width`` is the Gaussian standard deviation as a fraction of the centre spacing
    :math:`T / (P - 1)`, so that the basis does not depend on the step size.
    """
    t = np.arange(n_steps) * dt
    duration = n_steps * dt
    centres = np.linspace(0.0, duration, n_basis)
    sigma = width * duration / (n_basis - 1)
    psi = np.exp(-0.5 * ((t[:, None] - centres[None, :]) / sigma) ** 2)
    # Guard the far tails against underflow so every row stays normalisable.
    psi = np.maximum(psi, 1e-300)
    h = psi / psi.sum(axis=1, keepdims=True)
    return Basis(t=t, psi=psi, h=h)
