r"""What every policy gives the control law: per-step schedules, and the policy interface.

A policy maps a flat parameter vector :math:`\theta` to per-step *schedules* (reference
position, reference velocity, stiffness :math:`K_t`) in :math:`D` dimensions.  One control law,
:func:`cpi2_ros.core.dynamics.impedance_command`, turns schedules and state into the desired
acceleration, in the engine and in the controller node alike.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from typing import Mapping

import numpy as np

from .basis import Basis


@dataclass(frozen=True)
class Schedules:
    r"""Per-step references of a batch of policies.

    Attributes
    ----------
    x_ref, v_ref : ndarray, shape (B, N, D)
        :math:`x_{t,d}` and :math:`\dot x_{t,d}` (zero for a C-DMP).
    K : ndarray, shape (B, N, D, D)
        :math:`K_t`.
    """

    x_ref: np.ndarray
    v_ref: np.ndarray
    K: np.ndarray

    def __getitem__(self, b) -> "Schedules":
        return Schedules(self.x_ref[b], self.v_ref[b], self.K[b])


class Policy:
    r"""Common interface of the two policy classes.

    Attributes
    ----------
    kind : str
        ``"cdmp"`` or ``"dmp"``; names the parameter layout in policy messages.
    basis : Basis
    kappa : float
        :math:`\kappa^V`.
    n_dof : int
        :math:`D`, the number of Cartesian degrees of freedom.
    dim : int
        Length of :math:`\theta`.
    param_basis : ndarray of int, shape (dim,)
        The basis function :math:`j` each parameter belongs to (for PI²'s temporal averaging).
    """

    kind: str
    basis: Basis
    kappa: float
    n_dof: int
    n_basis: int
    dim: int
    param_basis: np.ndarray
    structure: dict  # set by build_policy
    stiffness_structure: str = (
        "full"  # which stiffness entries the learners explore (set by make_policy)
    )

    @cached_property
    def basis_T(self) -> np.ndarray:
        """:math:`h^T`, (P, N) contiguous, as the engine's kernels read it."""
        return np.ascontiguousarray(self.basis.h.T)

    def schedules(self, theta: np.ndarray) -> Schedules:  # pragma: no cover - interface
        raise NotImplementedError

    def project(self, theta: np.ndarray) -> np.ndarray:  # pragma: no cover - interface
        raise NotImplementedError

    def noise_scale(self, exploration: Mapping) -> np.ndarray:  # pragma: no cover - interface
        raise NotImplementedError

    def split(self, theta: np.ndarray) -> dict[str, np.ndarray]:  # pragma: no cover - interface
        """Named parameter arrays of one ``theta`` (for messages and plots)."""
        raise NotImplementedError

    def join(self, fields: Mapping[str, np.ndarray]) -> np.ndarray:  # pragma: no cover - interface
        """Inverse of :meth:`split`."""
        raise NotImplementedError

    def stiffness_matrices(self, theta: np.ndarray) -> np.ndarray:  # pragma: no cover - interface
        """Return the per-basis stiffness matrices (..., P, D, D) of ``theta``."""
        raise NotImplementedError
