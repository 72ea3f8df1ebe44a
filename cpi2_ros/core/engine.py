"""Batched in-process rollouts.

Two interchangeable paths give the same numbers: a plain numpy loop over steps that calls
:func:`~cpi2_ros.core.dynamics.impedance_command` and :meth:`PointMass.step`, and numba kernels
(:mod:`~cpi2_ros.core.kernels`) that call numba-compiled versions of the very same per-step laws
the ROS nodes call (:mod:`~cpi2_ros.core.laws`).  :func:`rollout` runs given schedules;
:func:`run_policy` runs whole rollouts, parameters in, schedules computed inside the kernel.  The
tests check that every path agrees bit for bit.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .dynamics import ForceField, PointMass, impedance_command
from .kernels import kernels, no_field, numba, numba_available
from .policies import Policy, Schedules

__all__ = [
    "Trajectory",
    "command_deviation",
    "numba_available",
    "plant_deviation",
    "plant_from_settings",
    "rollout",
    "run_policy",
]


@dataclass
class Trajectory:
    r"""A batch of executed rollouts in :math:`D` dimensions.

    Attributes
    ----------
    x, v : ndarray, shape (B, N+1, D)
        States :math:`x_{t_i}, \dot x_{t_i}` for i = 0..N (state i is seen by command i).  ``v``,
        ``K`` and ``x_ref`` are None in a learning loop's rollouts whose task does not read them
        (:func:`run_policy` with ``keep``).
    a : ndarray, shape (B, N, D)
        Commands :math:`\ddot x_{t_i,d}`.
    K : ndarray, shape (B, N, D, D)
        Applied stiffness :math:`K_{t_i}`.
    x_ref : ndarray, shape (B, N, D)
        Reference :math:`x_{t_i,d}`.
    """

    x: np.ndarray
    v: np.ndarray
    a: np.ndarray
    K: np.ndarray
    x_ref: np.ndarray

    def __getitem__(self, b) -> "Trajectory":
        """Return the rollouts ``b`` (a slice keeps the batch axis); fields not kept stay None."""
        v, K, x_ref = self.v, self.K, self.x_ref  # no generator: an epoch slices every rollout
        return Trajectory(
            None if self.x is None else self.x[b],
            None if v is None else v[b],
            None if self.a is None else self.a[b],
            None if K is None else K[b],
            None if x_ref is None else x_ref[b],
        )


def _rollout_numpy(xr, vr, K, kappa, plant: PointMass, x0, v0):
    B, N, D = xr.shape
    x = np.empty((B, N + 1, D))
    v = np.empty((B, N + 1, D))
    a = np.empty((B, N, D))
    x[:, 0], v[:, 0] = x0, v0
    for i in range(N):
        a[:, i] = impedance_command(K[:, i], xr[:, i], vr[:, i], kappa, x[:, i], v[:, i])
        x[:, i + 1], v[:, i + 1] = plant.step(x[:, i], v[:, i], a[:, i])
    return x, v, a


def _use_numba(engine: str) -> bool:
    if engine == "numba" and numba is None:
        raise RuntimeError(
            "engine 'numba' requested but numba is not installed (pip install '.[fast]')"
        )
    if engine not in ("auto", "numba", "numpy"):
        raise ValueError(f"unknown engine {engine!r}")
    return engine == "numba" or (engine == "auto" and numba is not None)


def _field_args(plant: PointMass, D: int) -> tuple:
    if plant.field is not None and plant.field.n_dof != D:
        raise ValueError(
            f"the force field is {plant.field.n_dof}-dimensional, the rollouts {D}-dimensional"
        )
    return (
        plant.field.params if plant.field is not None else no_field(D)
    ), plant.field is not None


def rollout(
    schedules: Schedules,
    kappa: float,
    plant: PointMass,
    x0,
    v0,
    engine: str = "auto",
    out: Trajectory | None = None,
) -> Trajectory:
    """Run a batch of rollouts from ``x0, v0`` under ``schedules``.

    Parameters
    ----------
    engine : {"auto", "numba", "numpy"}
        ``"auto"`` uses the compiled kernel when numba is installed.
    out : Trajectory, optional
        A trajectory of the same shapes whose state and command arrays the kernel writes over (see
        :func:`run_policy`); the numpy path ignores it.
    """
    xr = np.ascontiguousarray(schedules.x_ref, float)
    vr = np.ascontiguousarray(schedules.v_ref, float)
    K = np.ascontiguousarray(schedules.K, float)
    x0, v0 = np.asarray(x0, float), np.asarray(v0, float)
    B, N, D = xr.shape
    if _use_numba(engine):
        if out is not None and out.x.shape == (B, N + 1, D):
            x, v, a = out.x, out.v, out.a
        else:
            x, v, a = np.empty((B, N + 1, D)), np.empty((B, N + 1, D)), np.empty((B, N, D))
        kernels(D).schedules(
            xr,
            vr,
            K,
            float(kappa),
            plant.mass,
            plant.damping,
            plant.dt,
            x0,
            v0,
            x,
            v,
            a,
            *_field_args(plant, D),
            True,
        )
    else:
        _field_args(plant, D)
        x, v, a = _rollout_numpy(xr, vr, K, float(kappa), plant, x0, v0)
    return Trajectory(x=x, v=v, a=a, K=K, x_ref=xr)


def run_policy(
    policy: Policy,
    thetas: np.ndarray,
    plant: PointMass,
    x0,
    v0,
    engine: str = "auto",
    out: Trajectory | None = None,
    keep: frozenset | set | None = None,
) -> Trajectory:
    """Whole rollouts of parameters ``thetas`` (B, dim).

    The schedules of ``policy``, then :func:`rollout`.

    With numba the schedules are computed inside the kernel, a block of rollouts at a time (the
    same sums in the same order as :meth:`Policy.schedules`, so the same bits as the numpy path).

    Parameters
    ----------
    out : Trajectory, optional
        A trajectory of this policy from an earlier call, whose arrays (where their shapes fit, or
        hold more rollouts: then their first ones) are written over instead of allocating new ones:
        a learning loop spares the allocations and the first touches of its rollouts' memory.
    keep : set of str, optional
        The fields of :class:`Trajectory` to fill (default: all).  ``x`` and ``a`` always are,
        ``K`` and ``x_ref`` go together; the ones left out are None (a task that reads none of them
        spares the memory traffic).  The numpy path ignores ``out`` and ``keep``.
    """
    thetas = np.ascontiguousarray(np.atleast_2d(thetas), float)
    if not _use_numba(engine):
        return rollout(policy.schedules(thetas), policy.kappa, plant, x0, v0, "numpy")
    D, P, B = policy.n_dof, policy.n_basis, thetas.shape[0]
    N = policy.basis.n_steps
    keep_v, keep_refs = (
        keep is None or "v" in keep,
        keep is None or bool({"K", "x_ref"} & set(keep)),
    )
    x, a = _buffer(out, "x", (B, N + 1, D), True), _buffer(out, "a", (B, N, D), True)
    v, xr = _buffer(out, "v", (B, N + 1, D), keep_v), _buffer(out, "x_ref", (B, N, D), keep_refs)
    # a C-DMP's kernel writes every entry of K_t, a DMP's the diagonal only
    K = _buffer(out, "K", (B, N, D, D), keep_refs, np.empty if policy.kind == "cdmp" else np.zeros)
    x0, v0 = np.asarray(x0, float), np.asarray(v0, float)
    rest = (
        float(policy.kappa),
        plant.mass,
        plant.damping,
        plant.dt,
        x0,
        v0,
        x,
        v,
        a,
        K,
        xr,
        *_field_args(plant, D),
        keep_v,
        keep_refs,
    )
    # contiguous copies: one compiled specialisation of the kernel for every batch
    a_part = np.ascontiguousarray(thetas[:, : D * P]).reshape(B, P, D)
    k_part = np.ascontiguousarray(thetas[:, D * P :]).reshape(B, P, (thetas.shape[1] - D * P) // P)
    if policy.kind == "cdmp":
        kernels(D).cdmp((policy.basis_T, a_part, k_part), *rest)
    elif policy.kind == "dmp":
        tmp = np.empty((3 * D, N))
        kernels(D).dmp((*policy.kernel_arrays, a_part, k_part, policy.feedforward, tmp), *rest)
    else:  # pragma: no cover - every policy is one of the two
        raise ValueError(f"no kernel for policy kind {policy.kind!r}")
    return Trajectory(
        x, v if keep_v else None, a, K if keep_refs else None, xr if keep_refs else None
    )


def _buffer(
    out: Trajectory | None, name: str, shape: tuple, kept: bool, make=np.empty
) -> np.ndarray:
    """Return the array the kernel writes ``name`` into: ``out``'s when it fits, else a new one.

    ``out``'s fits when it has the shape, or the shape of more rollouts (its first ones are
    written).  A small dummy the kernel never writes when the field is not kept.
    """
    shape = shape if kept else (1, 1) + shape[2:]
    have = None if out is None else getattr(out, name)
    if have is None or have.shape[1:] != shape[1:] or have.shape[0] < shape[0]:
        return make(shape)
    return have if have.shape[0] == shape[0] else have[: shape[0]]


def plant_from_settings(settings) -> PointMass:
    """Return the plant of ``settings['plant']``, its force field included."""
    p = settings["plant"]
    return PointMass(p["mass"], p["damping"], p["dt"], ForceField.from_settings(p["field"]))


def command_deviation(
    schedules: Schedules, kappa: float, x: np.ndarray, v: np.ndarray, a: np.ndarray
) -> np.ndarray:
    r"""How far recorded commands are from the impedance law applied to the recorded states.

    .. math:: \max_i \frac{\lVert a_i - \ddot x_{t_i,d}(x_i, \dot x_i)\rVert_\infty}{1 + \lVert
    \ddot x_{t_i,d}\rVert_\infty}

    with :math:`\ddot x_{t_i,d}` from eq. (1) (:func:`impedance_command`).  A controller that
    applied ``schedules`` gives 0 exactly (the same per-step arithmetic); so the graph learner can
    take :math:`K_t` and :math:`x_{t,d}` from the policy it sent instead of recording them.

    Parameters
    ----------
    schedules : Schedules
        References of B rollouts, arrays (B, N, ...).
    x, v : ndarray, shape (B, N+1, D) or (B, N, D)
        Recorded states; state i is the one command i answered.
    a : ndarray, shape (B, N, D)
        Recorded commands.

    Returns
    -------
    ndarray, shape (B,)
    """
    N = a.shape[1]
    want = impedance_command(
        schedules.K, schedules.x_ref, schedules.v_ref, float(kappa), x[:, :N], v[:, :N]
    )
    return np.max(np.abs(a - want) / (1.0 + np.abs(want)), axis=(1, 2))


def plant_deviation(
    plant: PointMass, x0, v0, x: np.ndarray, v: np.ndarray, a: np.ndarray
) -> np.ndarray:
    r"""How far recorded states are from the plant driven by the recorded commands from ``x0, v0``.

    .. math:: \max_i \frac{\lVert (x_{i+1}, \dot x_{i+1}) - f(x_i, \dot x_i, a_i)\rVert_\infty}
              {1 + \lVert f(x_i, \dot x_i, a_i)\rVert_\infty}

    with :math:`f` one :meth:`PointMass.step`, and state 0 compared with ``x0, v0`` alike.  Our
    simulator gives 0 exactly (the same per-step arithmetic).  With :func:`command_deviation`
    this pins a reported rollout down completely: states that follow the plant under commands
    that follow the policy are the rollout of that policy.

    Parameters
    ----------
    x, v : ndarray, shape (B, N+1, D)
        Recorded states, the final one included.
    a : ndarray, shape (B, N, D)
        Recorded commands.

    Returns
    -------
    ndarray, shape (B,)
    """
    xn, vn = plant.step(x[:, :-1], v[:, :-1], a)
    want = np.concatenate(
        [
            np.broadcast_to(np.concatenate([x0, v0]), (x.shape[0], 1, 2 * x.shape[-1])),
            np.concatenate([xn, vn], -1),
        ],
        1,
    )
    got = np.concatenate([x, v], -1)
    return np.max(np.abs(got - want) / (1.0 + np.abs(want)), axis=(1, 2))
