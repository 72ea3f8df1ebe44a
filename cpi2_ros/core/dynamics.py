"""The plant and the impedance control law: one definition, used by the engine and the nodes.

Both functions work on one state (shape ``(2,)``) or on a batch (shape ``(B, 2)``); their
arithmetic is written element by element so that the compiled engine kernel can repeat it
operation for operation and give the same floating-point results.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class PointMass:
    """2D point mass :math:`\\ddot x = (u - d\\dot x)/m` with :math:`u = m\\ddot x_d + d\\dot x`.

    Integrated with semi-implicit (symplectic) Euler at step ``dt``.
    """

    mass: float = 1.0
    damping: float = 1.0
    dt: float = 0.002

    def step(self, x: np.ndarray, v: np.ndarray, a_des: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Advance one step under the desired acceleration ``a_des`` (the policy's command).

        .. math::
            u = m\\ddot x_d + d\\dot x,\\quad \\ddot x = (u - d\\dot x)/m,\\quad
            \\dot x' = \\dot x + \\Delta t\\,\\ddot x,\\quad x' = x + \\Delta t\\,\\dot x'
        """
        u = self.mass * a_des + self.damping * v
        acc = (u - self.damping * v) / self.mass
        v_next = v + self.dt * acc
        x_next = x + self.dt * v_next
        return x_next, v_next


def impedance_command(K: np.ndarray, x_ref: np.ndarray, v_ref: np.ndarray, kappa: float,
                      x: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Desired acceleration of the impedance law, eq. (1) of the paper.

    .. math:: \\ddot x_{t,d} = K_t (x_{t,d} - x_t) + \\kappa^V (\\dot x_{t,d} - \\dot x_t)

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
    e0 = x_ref[..., 0] - x[..., 0]
    e1 = x_ref[..., 1] - x[..., 1]
    a = np.empty(np.broadcast_shapes(x.shape, x_ref.shape))
    a[..., 0] = (K[..., 0, 0] * e0 + K[..., 0, 1] * e1) + kappa * (v_ref[..., 0] - v[..., 0])
    a[..., 1] = (K[..., 1, 0] * e0 + K[..., 1, 1] * e1) + kappa * (v_ref[..., 1] - v[..., 1])
    return a
