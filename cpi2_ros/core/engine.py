"""Batched in-process rollouts.

Two interchangeable paths give the same numbers: a plain numpy loop over steps that calls
:func:`~cpi2_ros.core.dynamics.impedance_command` and :meth:`PointMass.step`, and a numba kernel
that calls numba-compiled versions of the very same per-step functions the ROS nodes call
(:func:`impedance_command_xy`, :func:`point_mass_step_xy`, :func:`field_force_xy`).  The tests check they agree.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .dynamics import ForceField, PointMass, field_force_xy, impedance_command, impedance_command_xy, point_mass_step_xy
from .policies import Schedules

try:  # numba is optional (the `fast` extra)
    import numba
except ImportError:  # pragma: no cover - depends on the environment
    numba = None


@dataclass
class Trajectory:
    """A batch of executed rollouts.

    Attributes
    ----------
    x, v : ndarray, shape (B, N+1, 2)
        States :math:`x_{t_i}, \\dot x_{t_i}` for i = 0..N (state i is seen by command i).
    a : ndarray, shape (B, N, 2)
        Commands :math:`\\ddot x_{t_i,d}`.
    K : ndarray, shape (B, N, 2, 2)
        Applied stiffness :math:`K_{t_i}`.
    x_ref : ndarray, shape (B, N, 2)
        Reference :math:`x_{t_i,d}`.
    """

    x: np.ndarray
    v: np.ndarray
    a: np.ndarray
    K: np.ndarray
    x_ref: np.ndarray


def _rollout_numpy(xr, vr, K, kappa, plant: PointMass, x0, v0):
    B, N = xr.shape[:2]
    x = np.empty((B, N + 1, 2))
    v = np.empty((B, N + 1, 2))
    a = np.empty((B, N, 2))
    x[:, 0], v[:, 0] = x0, v0
    for i in range(N):
        a[:, i] = impedance_command(K[:, i], xr[:, i], vr[:, i], kappa, x[:, i], v[:, i])
        x[:, i + 1], v[:, i + 1] = plant.step(x[:, i], v[:, i], a[:, i])
    return x, v, a


def _make_kernel(command, step, force):
    """The batched rollout loop around the given per-step functions (numba-compiled ones).

    ``field`` is :attr:`ForceField.params`; ``has_field`` False skips it (the paper's plant).
    """

    def kernel(xr, vr, K, kappa, m, d, dt, x0, v0, x, v, a, field, has_field):  # pragma: no cover - compiled
        B, N = xr.shape[0], xr.shape[1]
        for b in range(B):
            p0, p1, q0, q1 = x0[0], x0[1], v0[0], v0[1]
            x[b, 0, 0], x[b, 0, 1], v[b, 0, 0], v[b, 0, 1] = p0, p1, q0, q1
            for i in range(N):
                a0, a1 = command(K[b, i, 0, 0], K[b, i, 0, 1], K[b, i, 1, 0], K[b, i, 1, 1], xr[b, i, 0],
                                 xr[b, i, 1], vr[b, i, 0], vr[b, i, 1], kappa, p0, p1, q0, q1)
                a[b, i, 0], a[b, i, 1] = a0, a1
                if has_field:
                    f0, f1 = force(field, p0, p1)
                    p0, p1, q0, q1 = step(m, d, dt, p0, p1, q0, q1, a0, a1, f0, f1)
                else:
                    p0, p1, q0, q1 = step(m, d, dt, p0, p1, q0, q1, a0, a1)
                x[b, i + 1, 0], x[b, i + 1, 1], v[b, i + 1, 0], v[b, i + 1, 1] = p0, p1, q0, q1

    return kernel


_compiled = None
_NO_FIELD = ForceField(stretch=(0.0, 1.0)).params  # a placeholder of the right type; skipped


def numba_available() -> bool:
    return numba is not None


def _kernel():
    """Compile (once per process) the loop with numba versions of the shared per-step functions."""
    global _compiled
    if _compiled is None:
        jit = numba.njit(cache=False, nogil=True)
        _compiled = jit(_make_kernel(jit(impedance_command_xy), jit(point_mass_step_xy), jit(field_force_xy)))
    return _compiled


def rollout(schedules: Schedules, kappa: float, plant: PointMass, x0, v0, engine: str = "auto") -> Trajectory:
    """Run a batch of rollouts from ``x0, v0`` under ``schedules``.

    Parameters
    ----------
    engine : {"auto", "numba", "numpy"}
        ``"auto"`` uses the compiled kernel when numba is installed.
    """
    xr = np.ascontiguousarray(schedules.x_ref, float)
    vr = np.ascontiguousarray(schedules.v_ref, float)
    K = np.ascontiguousarray(schedules.K, float)
    x0, v0 = np.asarray(x0, float), np.asarray(v0, float)
    if engine == "numba" or (engine == "auto" and numba is not None):
        if numba is None:
            raise RuntimeError("engine 'numba' requested but numba is not installed (pip install '.[fast]')")
        B, N = xr.shape[:2]
        x, v, a = np.empty((B, N + 1, 2)), np.empty((B, N + 1, 2)), np.empty((B, N, 2))
        field = plant.field.params if plant.field is not None else _NO_FIELD
        _kernel()(xr, vr, K, float(kappa), plant.mass, plant.damping, plant.dt, x0, v0, x, v, a, field,
                  plant.field is not None)
    elif engine in ("numpy", "auto"):
        x, v, a = _rollout_numpy(xr, vr, K, float(kappa), plant, x0, v0)
    else:
        raise ValueError(f"unknown engine {engine!r}")
    return Trajectory(x=x, v=v, a=a, K=K, x_ref=xr)


def plant_from_settings(settings) -> PointMass:
    """The plant of ``settings['plant']``, its force field included."""
    p = settings["plant"]
    return PointMass(p["mass"], p["damping"], p["dt"], ForceField.from_settings(p["field"]))


def command_deviation(schedules: Schedules, kappa: float, x: np.ndarray, v: np.ndarray, a: np.ndarray) -> np.ndarray:
    """How far recorded commands are from the impedance law applied to the recorded states.

    .. math:: \\max_i \\frac{\\lVert a_i - \\ddot x_{t_i,d}(x_i, \\dot x_i)\\rVert_\\infty}{1 + \\lVert \\ddot x_{t_i,d}\\rVert_\\infty}

    with :math:`\\ddot x_{t_i,d}` from eq. (1) (:func:`impedance_command`).  A controller that
    applied ``schedules`` gives 0 exactly (the same per-step arithmetic); so the graph learner can
    take :math:`K_t` and :math:`x_{t,d}` from the policy it sent instead of recording them.

    Parameters
    ----------
    schedules : Schedules
        References of B rollouts, arrays (B, N, ...).
    x, v : ndarray, shape (B, N+1, 2) or (B, N, 2)
        Recorded states; state i is the one command i answered.
    a : ndarray, shape (B, N, 2)
        Recorded commands.

    Returns
    -------
    ndarray, shape (B,)
    """
    N = a.shape[1]
    want = impedance_command(schedules.K, schedules.x_ref, schedules.v_ref, float(kappa), x[:, :N], v[:, :N])
    return np.max(np.abs(a - want) / (1.0 + np.abs(want)), axis=(1, 2))


def plant_deviation(plant: PointMass, x0, v0, x: np.ndarray, v: np.ndarray, a: np.ndarray) -> np.ndarray:
    """How far recorded states are from the plant driven by the recorded commands from ``x0, v0``.

    .. math:: \\max_i \\frac{\\lVert (x_{i+1}, \\dot x_{i+1}) - f(x_i, \\dot x_i, a_i)\\rVert_\\infty}
              {1 + \\lVert f(x_i, \\dot x_i, a_i)\\rVert_\\infty}

    with :math:`f` one :meth:`PointMass.step`, and state 0 compared with ``x0, v0`` alike.  Our
    simulator gives 0 exactly (the same per-step arithmetic).  With :func:`command_deviation`
    this pins a reported rollout down completely: states that follow the plant under commands
    that follow the policy are the rollout of that policy.

    Parameters
    ----------
    x, v : ndarray, shape (B, N+1, 2)
        Recorded states, the final one included.
    a : ndarray, shape (B, N, 2)
        Recorded commands.

    Returns
    -------
    ndarray, shape (B,)
    """
    xn, vn = plant.step(x[:, :-1], v[:, :-1], a)
    want = np.concatenate([np.broadcast_to(np.concatenate([x0, v0]), (x.shape[0], 1, 4)),
                           np.concatenate([xn, vn], -1)], 1)
    got = np.concatenate([x, v], -1)
    return np.max(np.abs(got - want) / (1.0 + np.abs(want)), axis=(1, 2))
