"""The plant and the impedance control law: one definition, used by the engine and the nodes.

The arithmetic lives once, in :func:`impedance_command_xy`, :func:`point_mass_step_xy` and
:func:`field_force_xy`, written component by component with ``+ - * /`` and comparisons only.  The same two functions therefore run
on Python floats (the ROS nodes, one step at a time), on numpy arrays (the batched numpy
engine, via :func:`impedance_command` and :meth:`PointMass.step`) and compiled by numba (the
fast engine kernel), and all three give the same floating-point results.  The nodes' per-step
checks (:func:`~cpi2_ros.core.validation.checked_impedance_command`,
:func:`~cpi2_ros.core.validation.checked_point_mass_step`) write the same expressions out, to
spare the lockstep loop two Python frames per step; a test holds them to these, bit for bit.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


def impedance_command_xy(K00, K01, K10, K11, xr0, xr1, vr0, vr1, kappa, x0, x1, v0, v1):
    """Eq. (1) of the paper by components: :math:`\\ddot x_{t,d} = K_t(x_{t,d} - x_t) + \\kappa^V(\\dot x_{t,d} - \\dot x_t)`.

    Returns the two components of the desired acceleration.
    """
    e0 = xr0 - x0
    e1 = xr1 - x1
    return (K00 * e0 + K01 * e1) + kappa * (vr0 - v0), (K10 * e0 + K11 * e1) + kappa * (vr1 - v1)


def point_mass_step_xy(m, d, dt, x0, x1, v0, v1, a0, a1, f0=0.0, f1=0.0):
    """One semi-implicit Euler step of the point mass by components; returns ``x0, x1, v0, v1``.

    .. math::
        u = m\\ddot x_d + d\\dot x,\\quad \\ddot x = (u - d\\dot x + f)/m,\\quad
        \\dot x' = \\dot x + \\Delta t\\,\\ddot x,\\quad x' = x + \\Delta t\\,\\dot x'

    ``f0, f1`` is the external force :math:`f = F(x)` of a :class:`ForceField` at the current
    position; without one the step is the paper's plant, :math:`\\ddot x = \\ddot x_d`.
    """
    u0 = m * a0 + d * v0
    u1 = m * a1 + d * v1
    w0 = v0 + dt * ((u0 - d * v0 + f0) / m)
    w1 = v1 + dt * ((u1 - d * v1 + f1) / m)
    return x0 + dt * w0, x1 + dt * w1, w0, w1


def field_force_xy(field, x0, x1):
    """The force :math:`F(x)` of a :class:`ForceField` at ``x0, x1``, by components.

    ``field`` is :attr:`ForceField.params`, ``(o0, o1, e0, e1, beta, w, f_e, f_n, s_on, s_off)``.
    With :math:`r = x - o`, along-coordinate :math:`s = e^T r` and across-coordinate
    :math:`y = n^T r` (:math:`n = (-e_1, e_0)`), inside the stretch
    :math:`s_{on} \\le s < s_{off}`

    .. math::
        F(x) = f_e\\,e + \\Big(\\frac{\\beta\\,y}{1 + (y/w)^2} + f_n\\Big)\\,n

    and zero outside.  Only ``+ - * /`` and comparisons, so that Python floats, numpy arrays and
    numba give the same bits.
    """
    o0, o1, e0, e1, beta, w, fe, fn, s_on, s_off = field
    r0 = x0 - o0
    r1 = x1 - o1
    s = e0 * r0 + e1 * r1
    y = e0 * r1 - e1 * r0
    inside = (s >= s_on) * (s < s_off)
    q = y / w
    fy = inside * (beta * y / (1.0 + q * q) + fn)
    fs = inside * fe
    return fs * e0 - fy * e1, fs * e1 + fy * e0


@dataclass(frozen=True)
class ForceField:
    """An unmodelled force field on a stretch of a straight axis: a divergent ridge and a push.

    The axis runs from ``start`` towards ``end``; the field acts where the along-distance
    :math:`s` from ``start`` lies in ``stretch``.  Across the axis it pushes *away* from the
    centreline with gradient ``divergence`` :math:`\\beta` [N/m] at the centreline, saturating
    beyond ``width`` :math:`w` (peak :math:`\\beta w/2` at :math:`|y| = w`), plus a constant
    ``push`` :math:`(f_e, f_n)` [N] along and across (see :func:`field_force_xy`).  A mass on the
    ridge is unstable unless its stiffness across the axis exceeds :math:`\\beta`.
    """

    start: tuple[float, float] = (0.0, 0.0)
    end: tuple[float, float] = (1.0, 1.0)
    divergence: float = 0.0
    width: float = 0.05
    push: tuple[float, float] = (0.0, 0.0)
    stretch: tuple[float, float] = (0.0, 0.0)

    def __post_init__(self):
        vals = [*self.start, *self.end, self.divergence, self.width, *self.push, *self.stretch]
        if len(vals) != 10 or not all(math.isfinite(v) for v in vals):
            raise ValueError(f"force field: every number must be finite, got {self}")
        if math.hypot(self.end[0] - self.start[0], self.end[1] - self.start[1]) <= 0:
            raise ValueError("force field: 'start' and 'end' of the axis must differ")
        if not self.width > 0 or self.divergence < 0 or self.stretch[0] > self.stretch[1]:
            raise ValueError("force field: needs width > 0, divergence >= 0 and stretch [on, off] with on <= off")

    @classmethod
    def from_settings(cls, field) -> "ForceField | None":
        """The field of ``settings['plant']['field']``, or None when it exerts no force."""
        ff = cls(tuple(field["start"]), tuple(field["end"]), float(field["divergence"]), float(field["width"]),
                 tuple(field["push"]), tuple(field["stretch"]))
        return ff if ff.active else None

    @property
    def active(self) -> bool:
        return (self.divergence > 0 or self.push != (0.0, 0.0)) and self.stretch[1] > self.stretch[0]

    @property
    def params(self) -> tuple:
        """The numbers :func:`field_force_xy` takes; the unit axis is computed here, once."""
        d0, d1 = self.end[0] - self.start[0], self.end[1] - self.start[1]
        length = math.hypot(d0, d1)
        return (float(self.start[0]), float(self.start[1]), d0 / length, d1 / length, float(self.divergence),
                float(self.width), float(self.push[0]), float(self.push[1]), float(self.stretch[0]),
                float(self.stretch[1]))

    def force(self, x: np.ndarray) -> np.ndarray:
        """:math:`F(x)` for positions of shape (..., 2)."""
        f0, f1 = field_force_xy(self.params, x[..., 0], x[..., 1])
        return np.stack([np.broadcast_to(f0, x.shape[:-1]), np.broadcast_to(f1, x.shape[:-1])], -1)


@dataclass(frozen=True)
class PointMass:
    """2D point mass :math:`\\ddot x = (u - d\\dot x + F(x))/m` with :math:`u = m\\ddot x_d + d\\dot x`.

    Integrated with semi-implicit (symplectic) Euler at step ``dt`` (:func:`point_mass_step_xy`).
    ``field`` is an optional :class:`ForceField` :math:`F(x)` the controller does not know of;
    without one (the paper's plant) :math:`F = 0`.
    """

    mass: float = 1.0
    damping: float = 1.0
    dt: float = 0.002
    field: ForceField | None = None

    def step(self, x: np.ndarray, v: np.ndarray, a_des: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Advance states ``x, v`` of shape (..., 2) one step under the desired acceleration ``a_des``."""
        f = () if self.field is None else field_force_xy(self.field.params, x[..., 0], x[..., 1])
        x0, x1, v0, v1 = point_mass_step_xy(self.mass, self.damping, self.dt, x[..., 0], x[..., 1], v[..., 0],
                                            v[..., 1], a_des[..., 0], a_des[..., 1], *f)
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
