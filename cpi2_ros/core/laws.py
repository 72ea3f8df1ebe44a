"""The per-step laws of the controller, the plant and the force field, for any dimension D.

Each law is written once, below, as a template in :math:`D`; :func:`laws` turns it into plain
Python functions of scalar components for one :math:`D` (built once per process and cached).
The functions use ``+ - * /`` and comparisons only, each sum accumulated in index order from its
first term, so the same function gives the same bits on Python floats (the ROS nodes, one step at
a time), on numpy arrays (the numpy engine) and compiled by numba (the engine's kernels).  For
:math:`D = 2` the generated code is, expression for expression, the planar law the project has
always used (``impedance_command_xy``, ``point_mass_step_xy``, ``field_force_xy`` in
:mod:`~cpi2_ros.core.dynamics` are these functions); :func:`law_source` shows it.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Callable


def _k(i: int, j: int, D: int) -> str:
    return f"K{i}{j}" if D <= 10 else f"K{i}_{j}"


def _names(prefix: str, D: int) -> list[str]:
    return [f"{prefix}{d}" for d in range(D)]


def _ret(exprs: list[str]) -> str:
    return "return " + ", ".join(exprs) + ("," if len(exprs) == 1 else "")


def _def(name: str, args: list[str], body: list[str], exprs: list[str]) -> str:
    return "\n    ".join([f"def {name}({', '.join(args)}):", *body, _ret(exprs)]) + "\n"


def command_source(D: int) -> str:
    r"""Eq. (1): :math:`\ddot x_{t,d} = K_t(x_{t,d} - x_t) + \kappa^V(\dot x_{t,d} - \dot x_t)`.

    With :math:`e = x_{t,d} - x_t`, component :math:`i` is
    :math:`(\sum_j K_{ij} e_j) + \kappa^V(\dot x_{t,d,i} - \dot x_{t,i})`.  Arguments: the
    :math:`D^2` entries of :math:`K_t` row-major, :math:`x_{t,d}`, :math:`\dot x_{t,d}`,
    :math:`\kappa^V`, :math:`x_t`, :math:`\dot x_t`.
    """
    K = [[_k(i, j, D) for j in range(D)] for i in range(D)]
    args = (
        [k for row in K for k in row]
        + _names("xr", D)
        + _names("vr", D)
        + ["kappa"]
        + _names("x", D)
        + _names("v", D)
    )
    body = [f"e{d} = xr{d} - x{d}" for d in range(D)]
    exprs = [
        f"({' + '.join(f'{K[i][j]} * e{j}' for j in range(D))}) + kappa * (vr{i} - v{i})"
        for i in range(D)
    ]
    return _def("command", args, body, exprs)


def step_source(D: int) -> str:
    r"""One semi-implicit Euler step of the point mass; returns :math:`x', \dot x'`.

    .. math::
        u = m\ddot x_d + d\dot x,\quad \ddot x = (u - d\dot x + f)/m,\quad
        \dot x' = \dot x + \Delta t\,\ddot x,\quad x' = x + \Delta t\,\dot x'

    ``f`` is the external force :math:`F(x)` (default 0: the paper's plant, :math:`\ddot x = \ddot
    x_d`).
    """
    args = (
        ["m", "d", "dt"]
        + _names("x", D)
        + _names("v", D)
        + _names("a", D)
        + [f"f{i}=0.0" for i in range(D)]
    )
    body = [f"u{i} = m * a{i} + d * v{i}" for i in range(D)]
    body += [f"w{i} = v{i} + dt * ((u{i} - d * v{i} + f{i}) / m)" for i in range(D)]
    return _def("step", args, body, [f"x{i} + dt * w{i}" for i in range(D)] + _names("w", D))


def field_layout(D: int) -> list[str]:
    r"""Return the names of :attr:`ForceField.params <cpi2_ros.core.dynamics.ForceField.params>`.

    In order: ``o`` the axis' start, ``e`` its unit direction, ``beta`` :math:`\beta`, ``w`` the
    width, ``fe`` the push along, ``fn`` the push across in the across basis, ``n`` that basis
    (:math:`D-1` unit vectors, row-major), ``s_on, s_off`` the stretch.
    """
    n = [f"n{k}{i}" if D <= 10 else f"n{k}_{i}" for k in range(D - 1) for i in range(D)]
    return (
        _names("o", D)
        + _names("e", D)
        + ["beta", "w", "fe"]
        + _names("fn", D - 1)
        + n
        + ["s_on", "s_off"]
    )


def force_source(D: int) -> str:
    r"""Return the force field :math:`F(x)`.

    A divergent ridge across a straight axis and a constant push.

    With :math:`r = x - o`, along-coordinate :math:`s = e^T r`, across-coordinates :math:`y_k =
    n_k^T r` in an orthonormal basis :math:`n_1..n_{D-1}` of the complement of :math:`e`, and
    :math:`q^2 = \sum_k (y_k/w)^2`, inside the stretch :math:`s_{on} \le s < s_{off}`

    .. math::
        F(x) = f_e\,e + \sum_k \Big(\frac{\beta\,y_k}{1 + q^2} + f_{n,k}\Big)\,n_k

    and zero outside: the ridge pushes away from the axis with gradient :math:`\beta` at the axis,
    peaking at distance :math:`w`.  In the plane :math:`n_1 = (-e_2, e_1)`.
    """
    names = field_layout(D)
    n = [names[2 * D + 3 + D - 1 + k * D : 2 * D + 3 + D - 1 + (k + 1) * D] for k in range(D - 1)]
    body = [f"{', '.join(names)}{',' if len(names) == 1 else ''} = field"]
    body += [f"r{i} = x{i} - o{i}" for i in range(D)]
    body.append("s = " + " + ".join(f"e{i} * r{i}" for i in range(D)))
    body += [f"y{k} = " + " + ".join(f"{n[k][i]} * r{i}" for i in range(D)) for k in range(D - 1)]
    body.append("inside = (s >= s_on) * (s < s_off)")
    if D > 1:
        body += [f"q{k} = y{k} / w" for k in range(D - 1)]
        body.append("qq = " + " + ".join(f"q{k} * q{k}" for k in range(D - 1)))
        body += [f"fy{k} = inside * (beta * y{k} / (1.0 + qq) + fn{k})" for k in range(D - 1)]
    body.append("fs = inside * fe")
    exprs = [
        " + ".join([f"fs * e{i}"] + [f"fy{k} * {n[k][i]}" for k in range(D - 1)]) for i in range(D)
    ]
    return _def("force", ["field"] + _names("x", D), body, exprs)


@dataclass(frozen=True)
class Laws:
    """The per-step laws for one :math:`D`, as plain Python functions of scalar components.

    Attributes
    ----------
    command : callable
        ``command(K00, .., K(D-1)(D-1), xr0.., vr0.., kappa, x0.., v0..) -> (a0, ..)``, eq. (1).
    step : callable
        ``step(m, d, dt, x0.., v0.., a0.., f0=0.0, ..) -> (x0', .., v0', ..)``, the plant.
    force : callable
        ``force(field, x0..) -> (f0, ..)`` with ``field`` :attr:`ForceField.params`.
    """

    n_dof: int
    command: Callable
    step: Callable
    force: Callable


def law_source(D: int) -> str:
    """Return the Python source of the three laws for :math:`D` (what :func:`laws` executes)."""
    if not isinstance(D, int) or D < 1:
        raise ValueError(f"the dimension D must be an integer >= 1, got {D!r}")
    return "\n".join([command_source(D), step_source(D), force_source(D)])


@functools.lru_cache(maxsize=None)
def laws(D: int) -> Laws:
    """Return the laws for :math:`D`, built once per process from :func:`law_source`."""
    namespace: dict = {}
    exec(compile(law_source(D), f"<cpi2_ros.core.laws D={D}>", "exec"), namespace)  # noqa: S102 - our own template
    return Laws(D, namespace["command"], namespace["step"], namespace["force"])
