"""The plant and the impedance control law: one definition, used by the engine and the nodes.

The arithmetic lives once, in :func:`impedance_command_xy` and :func:`point_mass_step_xy`,
written component by component with ``+ - * /`` only.  The same two functions therefore run
on Python floats (the ROS nodes, one step at a time), on numpy arrays (the batched numpy
engine, via :func:`impedance_command` and :meth:`PointMass.step`) and compiled by numba (the
fast engine kernel), and all three give the same floating-point results.  The nodes' per-step
checks (:func:`~cpi2_ros.core.validation.checked_impedance_command`,
:func:`~cpi2_ros.core.validation.checked_point_mass_step`) write the same expressions out, to
spare the lockstep loop two Python frames per step; a test holds them to these, bit for bit.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


def impedance_command_xy(K00, K01, K10, K11, xr0, xr1, vr0, vr1, kappa, x0, x1, v0, v1):
    """Eq. (1) of the paper by components: :math:`\\ddot x_{t,d} = K_t(x_{t,d} - x_t) + \\kappa^V(\\dot x_{t,d} - \\dot x_t)`.

    Returns the two components of the desired acceleration.
    """
    e0 = xr0 - x0
    e1 = xr1 - x1
    return (K00 * e0 + K01 * e1) + kappa * (vr0 - v0), (K10 * e0 + K11 * e1) + kappa * (vr1 - v1)


def point_mass_step_xy(m, d, dt, x0, x1, v0, v1, a0, a1):
    """One semi-implicit Euler step of the point mass by components; returns ``x0, x1, v0, v1``.

    .. math::
        u = m\\ddot x_d + d\\dot x,\\quad \\ddot x = (u - d\\dot x)/m,\\quad
        \\dot x' = \\dot x + \\Delta t\\,\\ddot x,\\quad x' = x + \\Delta t\\,\\dot x'
    """
    u0 = m * a0 + d * v0
    u1 = m * a1 + d * v1
    w0 = v0 + dt * ((u0 - d * v0) / m)
    w1 = v1 + dt * ((u1 - d * v1) / m)
    return x0 + dt * w0, x1 + dt * w1, w0, w1


@dataclass(frozen=True)
class PointMass:
    """2D point mass :math:`\\ddot x = (u - d\\dot x)/m` with :math:`u = m\\ddot x_d + d\\dot x`.

    Integrated with semi-implicit (symplectic) Euler at step ``dt`` (:func:`point_mass_step_xy`).
    """

    mass: float = 1.0
    damping: float = 1.0
    dt: float = 0.002

    def step(self, x: np.ndarray, v: np.ndarray, a_des: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Advance states ``x, v`` of shape (..., 2) one step under the desired acceleration ``a_des``."""
        x0, x1, v0, v1 = point_mass_step_xy(self.mass, self.damping, self.dt, x[..., 0], x[..., 1], v[..., 0],
                                            v[..., 1], a_des[..., 0], a_des[..., 1])
        return np.stack([x0, x1], -1), np.stack([v0, v1], -1)


def impedance_command(K: np.ndarray, x_ref: np.ndarray, v_ref: np.ndarray, kappa: float,
                      x: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Desired acceleration of the impedance law, eq. (1), for arrays.

    For a C-DMP :math:`\\dot x_{t,d} = 0`, which is eq. (1) as printed; the per-DoF DMP baseline
    tracks its reference velocity.

    Parameters
    ----------
    K : ndarray, shape (..., 2, 2)
        Stiffness :math:`K_t` at this step.
    x_ref, v_ref : ndarray, shape (..., 2)
        Reference position and velocity at this step.
    kappa : float
        Damping :math:`\\kappa^V`.
    x, v : ndarray, shape (..., 2)
        Current position and velocity.
    """
    a0, a1 = impedance_command_xy(K[..., 0, 0], K[..., 0, 1], K[..., 1, 0], K[..., 1, 1], x_ref[..., 0],
                                  x_ref[..., 1], v_ref[..., 0], v_ref[..., 1], kappa, x[..., 0], x[..., 1],
                                  v[..., 0], v[..., 1])
    return np.stack([a0, a1], -1)
