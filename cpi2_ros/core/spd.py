r"""Symmetric stiffness matrices by their free entries, and the projection that keeps them SPS.

A symmetric :math:`D \times D` matrix :math:`K_j` has :math:`D(D+1)/2` free entries, stored in
row-major upper-triangle order :math:`(k_{11}, k_{12}, .., k_{1D}, k_{22}, .., k_{DD})`; for
:math:`D = 2` that is :math:`(k_{11}, k_{12}, k_{22})`.  The projection clips eigenvalues at a
floor (see :func:`project_spd`); in the plane the smallest eigenvalue has a closed form, which
the projection's test uses there (its bits are the ones every result so far was computed with).
"""

from __future__ import annotations

import functools
import math

import numpy as np


def n_free(n_dof: int) -> int:
    r""":math:`D(D+1)/2`, the number of free entries of a symmetric :math:`D \times D` matrix."""
    return n_dof * (n_dof + 1) // 2


@functools.lru_cache(maxsize=None)
def dof_of_free(count: int) -> int:
    """Return the :math:`D` with :math:`D(D+1)/2 =` ``count``; ValueError if there is none."""
    D = int(round((math.sqrt(8 * count + 1) - 1) / 2))
    if D < 1 or n_free(D) != count:
        raise ValueError(f"{count} free entries are not those of a symmetric matrix")
    return D


@functools.lru_cache(maxsize=None)
def free_index(n_dof: int) -> tuple[np.ndarray, np.ndarray]:
    """Row and column of each free entry (row-major upper triangle), as read-only arrays."""
    rows, cols = np.triu_indices(n_dof)
    rows.setflags(write=False)
    cols.setflags(write=False)
    return rows, cols


@functools.lru_cache(maxsize=None)
def diagonal_free(n_dof: int) -> np.ndarray:
    """Return which free entries lie on the diagonal (a read-only bool mask, D(D+1)/2 long)."""
    rows, cols = free_index(n_dof)
    mask = rows == cols
    mask.setflags(write=False)
    return mask


@functools.lru_cache(maxsize=None)
def _sym_index(count: int) -> np.ndarray:
    r"""For each entry of the flattened :math:`D \times D` matrix, its free entry (read-only)."""
    D = dof_of_free(count)
    rows, cols = free_index(D)
    index = np.empty((D, D), int)
    index[rows, cols] = index[cols, rows] = np.arange(count)
    index = index.ravel()
    index.setflags(write=False)
    return index


def _sym(k: np.ndarray) -> np.ndarray:
    """(..., D(D+1)/2) free entries -> (..., D, D) symmetric matrices (a fresh array)."""
    D = dof_of_free(k.shape[-1])
    return np.take(k, _sym_index(k.shape[-1]), axis=-1).reshape(k.shape[:-1] + (D, D))


def free_entries(K: np.ndarray) -> np.ndarray:
    """(..., D, D) -> (..., D(D+1)/2): the diagonal, and :math:`(K_{ij} + K_{ji})/2` off it."""
    rows, cols = free_index(K.shape[-1])
    return 0.5 * (K[..., rows, cols] + K[..., cols, rows])


def min_eigenvalue_2x2(K: np.ndarray) -> np.ndarray:
    """Smallest eigenvalue of symmetric 2x2 matrices, closed form."""
    a, b, c = K[..., 0, 0], K[..., 0, 1], K[..., 1, 1]
    return 0.5 * (a + c) - np.hypot(0.5 * (a - c), b)


def min_eigenvalue_free(k: np.ndarray) -> np.ndarray:
    """:func:`min_eigenvalue` of the matrices with free entries ``k`` (..., D(D+1)/2).

    In the plane straight from :math:`(k_{11}, k_{12}, k_{22})`, the same numbers as from the
    matrix.
    """
    if k.shape[-1] == 3:
        a, b, c = k[..., 0], k[..., 1], k[..., 2]
        return 0.5 * (a + c) - np.hypot(0.5 * (a - c), b)
    return min_eigenvalue(_sym(k))


def min_eigenvalue(K: np.ndarray) -> np.ndarray:
    """Return the smallest eigenvalue of symmetric (..., D, D) matrices (closed form, D <= 2)."""
    D = K.shape[-1]
    if D == 1:
        return K[..., 0, 0].copy()
    if D == 2:
        return min_eigenvalue_2x2(K)
    if K.size == 0:
        return np.zeros(K.shape[:-2])
    return np.linalg.eigvalsh(K)[..., 0]


def eigenvalue_range(K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Smallest and largest eigenvalues of symmetric (..., D, D) matrices."""
    D = K.shape[-1]
    if D == 2:
        mid = 0.5 * (K[..., 0, 0] + K[..., 1, 1])
        rad = np.hypot(0.5 * (K[..., 0, 0] - K[..., 1, 1]), K[..., 0, 1])
        return mid - rad, mid + rad
    if D == 1:
        return K[..., 0, 0], K[..., 0, 0]
    lam = np.linalg.eigvalsh(K)
    return lam[..., 0], lam[..., -1]


def project_spd(k: np.ndarray, floor: float) -> np.ndarray:
    r"""Clip the eigenvalues of symmetric matrices, given by free entries ``k``, at ``floor``.

    ``k`` is (..., D(D+1)/2).

    .. math:: K \mapsto V\,\max(\Lambda, \lambda_{min} I)\,V^T,\qquad K = V\Lambda V^T

    Matrices already at or above the floor are returned bit for bit unchanged.
    """
    low = min_eigenvalue_free(k) < floor
    if not low.any():
        return k
    w, V = np.linalg.eigh(_sym(k[low]))
    Kc = np.einsum("...ij,...j,...kj->...ik", V, np.maximum(w, floor), V)
    # Rounding can leave the rebuilt matrix a hair under the floor: lift it until it is not,
    # so that projection is idempotent and the floor holds exactly.
    out = k.copy()
    out[low] = _lift_to_floor(free_entries(Kc), floor)
    return out


def _lift_to_floor(kc: np.ndarray, floor: float) -> np.ndarray:
    """Shift matrices (n, D(D+1)/2) by :math:`sI` until their smallest eigenvalue is ``floor``.

    At least ``floor``.
    """
    diag = diagonal_free(dof_of_free(kc.shape[-1]))
    for _ in range(8):
        short = floor - min_eigenvalue_free(kc)
        if not np.any(short > 0):
            break
        lift = np.where(short > 0, short + 4 * np.finfo(float).eps * np.abs(kc).max(-1), 0.0)
        kc[:, diag] += lift[:, None]
    return kc


def project_spd_diagonal(k: np.ndarray, floor: float) -> np.ndarray:
    """Like :func:`project_spd` for the ``diagonal`` structure.

    The off-diagonal entries never change.

    A matrix with no off-diagonal term gets its diagonal clipped at ``floor`` (its eigenvalue
    clip); one with frozen off-diagonal terms and an eigenvalue below the floor is shifted,
    :math:`K + sI` with :math:`s` the shortfall, which lifts the smallest eigenvalue onto the floor
    and keeps the eigenvectors.  Matrices at or above the floor are returned bit for bit.
    """
    low = min_eigenvalue_free(k) < floor
    if not np.any(low):
        return k
    diag = diagonal_free(dof_of_free(k.shape[-1]))
    kl = k[low].copy()
    zero = np.all(kl[:, ~diag] == 0, axis=-1)
    kl[np.ix_(zero, diag)] = np.maximum(kl[np.ix_(zero, diag)], floor)
    out = k.copy()
    out[low] = _lift_to_floor(kl, floor)  # the shift (a no-op on the clipped ones)
    return out
