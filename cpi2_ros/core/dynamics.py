"""The plant and the impedance control law: one definition, used by the engine and the nodes.

The arithmetic lives once, in the per-step laws of :mod:`~cpi2_ros.core.laws`, generated for
each dimension :math:`D` from one template and written with ``+ - * /`` and comparisons only.
The same functions therefore run on Python floats (the ROS nodes, one step at a time), on numpy
arrays (the batched numpy engine, via :func:`impedance_command` and :meth:`PointMass.step`) and
compiled by numba (the engine's kernels), and all three give the same floating-point results.
:func:`impedance_command_xy`, :func:`point_mass_step_xy` and :func:`field_force_xy` are the laws
for :math:`D = 2`, the planar skills the ROS graph runs.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property

import numpy as np

from .laws import laws
from .settings import push_problem

_PLANE = laws(2)
impedance_command_xy = _PLANE.command
impedance_command_xy.__name__ = impedance_command_xy.__qualname__ = "impedance_command_xy"
impedance_command_xy.__doc__ = """Eq. (1) of the paper by components, for D = 2:
:math:`\\ddot x_{t,d} = K_t(x_{t,d} - x_t) + \\kappa^V(\\dot x_{t,d} - \\dot x_t)`.

``impedance_command_xy(K00, K01, K10, K11, xr0, xr1, vr0, vr1, kappa, x0, x1, v0, v1)`` returns
the two components of the desired acceleration (:func:`cpi2_ros.core.laws.command_source`)."""
point_mass_step_xy = _PLANE.step
point_mass_step_xy.__name__ = point_mass_step_xy.__qualname__ = "point_mass_step_xy"
point_mass_step_xy.__doc__ = """A semi-implicit Euler step of the point mass by components (D = 2).

``point_mass_step_xy(m, d, dt, x0, x1, v0, v1, a0, a1, f0=0.0, f1=0.0)`` returns
``x0, x1, v0, v1``:

.. math::
    u = m\\ddot x_d + d\\dot x,\\quad \\ddot x = (u - d\\dot x + f)/m,\\quad
    \\dot x' = \\dot x + \\Delta t\\,\\ddot x,\\quad x' = x + \\Delta t\\,\\dot x'

``f0, f1`` is the external force :math:`f = F(x)` of a :class:`ForceField` at the current
position; without one the step is the paper's plant, :math:`\\ddot x = \\ddot x_d`."""
field_force_xy = _PLANE.force
field_force_xy.__name__ = field_force_xy.__qualname__ = "field_force_xy"
field_force_xy.__doc__ = """The force :math:`F(x)` of a :class:`ForceField` at ``x0, x1`` (D = 2).

``field`` is :attr:`ForceField.params` (:func:`cpi2_ros.core.laws.field_layout`).  With
:math:`r = x - o`, :math:`s = e^T r`, :math:`y = n^T r` and :math:`n = (-e_1, e_0)`, inside the
stretch :math:`s_{on} \\le s < s_{off}`

.. math::
    F(x) = f_e\\,e + \\Big(\\frac{\\beta\\,y}{1 + (y/w)^2} + f_n\\Big)\\,n

and zero outside (:func:`cpi2_ros.core.laws.force_source`)."""


def across_basis(e: np.ndarray) -> np.ndarray:
    r"""Return an orthonormal basis :math:`n_1..n_{D-1}` (rows) across the unit axis ``e``.

    In the plane :math:`n_1 = (-e_2, e_1)`, the across direction of a planar push; in
    :math:`D \ge 3` the right singular vectors of :math:`e^T` beyond the first (the ridge is radial
    and a push across is given as a vector, so nothing depends on which basis it is).
    """
    e = np.asarray(e, float)
    D = e.shape[0]
    if D == 1:
        return np.zeros((0, 1))
    if D == 2:
        return np.array([[-e[1], e[0]]])
    return np.linalg.svd(e[None, :])[2][1:]


@dataclass(frozen=True)
class ForceField:
    r"""An unmodelled force field on a stretch of a straight axis: a divergent ridge and a push.

    The axis runs from ``start`` towards ``end`` (points of :math:`D` numbers); the field acts
    where the along-distance :math:`s` from ``start`` lies in ``stretch``.  Across the axis it
    pushes *away* from it with gradient ``divergence`` :math:`\beta` [N/m] at the axis, saturating
    beyond ``width`` :math:`w` (peak :math:`\beta w/2` at distance :math:`w`), plus a constant
    ``push`` [N] (see :func:`~cpi2_ros.core.laws.force_source`): ``(f_e, p_1, .., p_D)``, the push
    along the axis and the push across it as a :math:`D`-vector perpendicular to the axis; or, in
    the plane, ``(f_e, f_n)`` with one number across, along :math:`n = (-e_2, e_1)`.  A mass on the
    ridge is unstable unless its stiffness across the axis exceeds :math:`\beta`.
    """

    start: tuple = (0.0, 0.0)
    end: tuple = (1.0, 1.0)
    divergence: float = 0.0
    width: float = 0.05
    push: tuple = (0.0, 0.0)
    stretch: tuple = (0.0, 0.0)

    def __post_init__(self):
        D = len(self.start)
        vals = [*self.start, *self.end, self.divergence, self.width, *self.push, *self.stretch]
        if (
            D < 1
            or len(self.end) != D
            or len(self.stretch) != 2
            or not all(math.isfinite(v) for v in vals)
        ):
            raise ValueError(
                "force field: start and end of D numbers, stretch of 2, every number finite; got "
                f"{self}"
            )
        if math.hypot(*(b - a for a, b in zip(self.start, self.end))) <= 0:
            raise ValueError("force field: 'start' and 'end' of the axis must differ")
        if not self.width > 0 or self.divergence < 0 or self.stretch[0] > self.stretch[1]:
            raise ValueError(
                "force field: needs width > 0, divergence >= 0 and stretch [on, off] with on <= "
                "off"
            )
        problem = push_problem(self.push, self.axis)
        if problem:
            raise ValueError(f"force field: {problem}")

    @classmethod
    def from_settings(cls, field) -> "ForceField | None":
        """Return the field of ``settings['plant']['field']``, or None when it exerts no force."""
        ff = cls(
            tuple(field["start"]),
            tuple(field["end"]),
            float(field["divergence"]),
            float(field["width"]),
            tuple(field["push"]),
            tuple(field["stretch"]),
        )
        return ff if ff.active else None  # an idle field's points need not be of the rollouts' D

    @property
    def n_dof(self) -> int:
        return len(self.start)

    @property
    def active(self) -> bool:
        return (self.divergence > 0 or any(p != 0 for p in self.push)) and self.stretch[
            1
        ] > self.stretch[0]

    @cached_property
    def axis(self) -> np.ndarray:
        """The unit direction :math:`e` of the axis."""
        d = [b - a for a, b in zip(self.start, self.end)]
        length = math.hypot(*d)
        return np.array([c / length for c in d])

    @cached_property
    def across(self) -> np.ndarray:
        """The across basis :math:`n_1..n_{D-1}` (:func:`across_basis`), rows of shape (D-1, D)."""
        return across_basis(self.axis)

    @cached_property
    def params(self) -> tuple:
        """The numbers the force law takes (:func:`~cpi2_ros.core.laws.field_layout`), cached."""
        n = self.across
        if (
            len(self.push) == 2 and self.n_dof != 1
        ):  # the planar form (f_e, f_n), or a zero push across
            fn = [float(self.push[1])] + [0.0] * (self.n_dof - 2)
        else:
            p = np.asarray(self.push[1:], float)
            fn = [float(sum(float(nk[i]) * float(p[i]) for i in range(self.n_dof))) for nk in n]
        return (
            *(float(v) for v in self.start),
            *(float(v) for v in self.axis),
            float(self.divergence),
            float(self.width),
            float(self.push[0]),
            *fn,
            *(float(v) for v in n.ravel()),
            float(self.stretch[0]),
            float(self.stretch[1]),
        )

    @property
    def push_across(self) -> np.ndarray:
        r"""The push across the axis as a :math:`D`-vector, :math:`\sum_k f_{n,k} n_k` [N]."""
        D = self.n_dof
        return np.asarray(self.params[2 * D + 3 : 3 * D + 2]) @ self.across

    def force(self, x: np.ndarray) -> np.ndarray:
        """:math:`F(x)` for positions of shape (..., D)."""
        f = laws(self.n_dof).force(self.params, *(x[..., i] for i in range(self.n_dof)))
        return np.stack([np.broadcast_to(c, x.shape[:-1]) for c in f], -1)


@dataclass(frozen=True)
class PointMass:
    r"""Point mass in :math:`D` dimensions, :math:`\ddot x = (u - d\dot x + F(x))/m`.

    The command is :math:`u = m\ddot x_d + d\dot x`, integrated with semi-implicit (symplectic)
    Euler at step ``dt`` (:func:`point_mass_step_xy` in the plane).  ``field`` is an optional
    :class:`ForceField` :math:`F(x)` the controller does not know of; without one (the paper's
    plant) :math:`F = 0`.
    """

    mass: float = 1.0
    damping: float = 1.0
    dt: float = 0.002
    field: ForceField | None = None

    def step(
        self, x: np.ndarray, v: np.ndarray, a_des: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Advance states ``x, v`` (..., D) one step under the desired acceleration ``a_des``."""
        D = x.shape[-1]
        law = laws(D)
        xs = [x[..., i] for i in range(D)]
        f = () if self.field is None else law.force(self.field.params, *xs)
        out = law.step(
            self.mass,
            self.damping,
            self.dt,
            *xs,
            *(v[..., i] for i in range(D)),
            *(a_des[..., i] for i in range(D)),
            *f,
        )
        return np.stack(out[:D], -1), np.stack(out[D:], -1)


def impedance_command(
    K: np.ndarray, x_ref: np.ndarray, v_ref: np.ndarray, kappa: float, x: np.ndarray, v: np.ndarray
) -> np.ndarray:
    r"""Desired acceleration of the impedance law, eq. (1), for arrays.

    For a C-DMP :math:`\dot x_{t,d} = 0`, which is eq. (1) as printed; the per-DoF DMP baseline
    tracks its reference velocity.

    Parameters
    ----------
    K : ndarray, shape (..., D, D)
        Stiffness :math:`K_t` at this step.
    x_ref, v_ref : ndarray, shape (..., D)
        Reference position and velocity at this step.
    kappa : float
        Damping :math:`\kappa^V`.
    x, v : ndarray, shape (..., D)
        Current position and velocity.
    """
    D = x.shape[-1]
    a = laws(D).command(
        *(K[..., i, j] for i in range(D) for j in range(D)),
        *(x_ref[..., i] for i in range(D)),
        *(v_ref[..., i] for i in range(D)),
        kappa,
        *(x[..., i] for i in range(D)),
        *(v[..., i] for i in range(D)),
    )
    return np.stack(a, -1)
