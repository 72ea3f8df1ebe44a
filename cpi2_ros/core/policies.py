r"""Policies.

The Correlated DMP (C-DMP) and the per-DoF DMP with a diagonal gain schedule, in D dimensions.

A policy maps a flat parameter vector :math:`\theta` to per-step *schedules*
(reference position, reference velocity, stiffness :math:`K_t`).  One control law,
:func:`cpi2_ros.core.dynamics.impedance_command`, turns schedules and state into the desired
acceleration, in the engine and in the controller node alike.  The classes live in
:mod:`~cpi2_ros.core.cdmp` and :mod:`~cpi2_ros.core.dmp`, the stiffness matrices' helpers in
:mod:`~cpi2_ros.core.spd`; this module fits them to the demonstrations and builds them from the
settings or from a policy message's structure.  :math:`D` is the length of ``demo.start``.
"""

from __future__ import annotations

import math
from typing import Mapping

import numpy as np

from .basis import make_basis
from .cdmp import CDMP, STIFFNESS_STRUCTURES, free_mask
from .dmp import GainScheduledDMP
from .schedules import Policy, Schedules
from .settings import n_dof, n_steps
from .spd import _sym, min_eigenvalue, min_eigenvalue_2x2, project_spd, project_spd_diagonal

__all__ = [
    "PolicyCache",
    "CDMP",
    "GainScheduledDMP",
    "Policy",
    "STIFFNESS_STRUCTURES",
    "Schedules",
    "build_policy",
    "demonstrations",
    "dmp_stiffness_init",
    "free_mask",
    "make_policy",
    "min_eigenvalue",
    "min_eigenvalue_2x2",
    "minimum_jerk",
    "policy_fields",
    "structure_fields",
    "policy_structure",
    "project_spd",
    "project_spd_diagonal",
    "stiffness_from_variability",
    "_sym",
]


def minimum_jerk(start, goal, duration: float, t: np.ndarray):
    r"""Minimum-jerk path from ``start`` to ``goal``: position, velocity, acceleration at ``t``.

    .. math:: x(t) = x_0 + (g - x_0)(10 s^3 - 15 s^4 + 6 s^5),\quad s = t/T
    """
    start, goal = np.asarray(start, float), np.asarray(goal, float)
    s = np.clip(t / duration, 0.0, 1.0)[:, None]
    d = goal - start
    x = start + d * (10 * s**3 - 15 * s**4 + 6 * s**5)
    v = d * (30 * s**2 - 60 * s**3 + 30 * s**4) / duration
    a = d * (60 * s - 180 * s**2 + 120 * s**3) / duration**2
    return x, v, a


def demonstrations(settings: Mapping, t: np.ndarray):
    r"""Return the demonstrations: one minimum-jerk path, or ``demo.n_demos`` jittered ones.

    Jitter adds :math:`\sin(\pi t/T)\,\delta_m` with :math:`\delta_m \sim N(0, diag(jitter^2))`,
    giving the variability from which the initial stiffness can be fitted.  The movement takes
    ``demo.duration`` (default: the whole rollout, ``plant.duration``) and rests at the goal after.
    Returns ``x, v, a`` of shape (M, len(t), D).
    """
    demo = settings["demo"]
    T = settings["plant"]["duration"] if demo["duration"] is None else demo["duration"]
    x, v, a = minimum_jerk(demo["start"], demo["goal"], T, t)
    if not settings["policy"]["fit_stiffness"]:
        return x[None], v[None], a[None]
    rng = np.random.default_rng(demo["seed"])
    delta = rng.standard_normal((demo["n_demos"], len(demo["start"]))) * np.asarray(demo["jitter"])
    w = np.pi / T
    moving = t <= T  # the bump ends with the movement
    bump = np.where(moving, np.sin(w * t), 0.0)
    dbump = np.where(moving, w * np.cos(w * t), 0.0)
    ddbump = np.where(moving, -w * w * np.sin(w * t), 0.0)
    xs = x[None] + bump[None, :, None] * delta[:, None]
    vs = v[None] + dbump[None, :, None] * delta[:, None]
    as_ = a[None] + ddbump[None, :, None] * delta[:, None]
    return xs, vs, as_


def stiffness_from_variability(
    xs: np.ndarray, h: np.ndarray, low: float, high: float, regularisation: float = 1e-4
) -> np.ndarray:
    r"""Compute the initial :math:`K_j` from the demonstrations' variability (Calinon et al.).

    :math:`\Sigma_j = \sum_t h_{t,j}\,\mathrm{cov}_m(x_{t}) / \sum_t h_{t,j} + rI`, then
    :math:`K_j = \Sigma_j^{-1}` with its eigenvalues mapped log-linearly from their overall range
    onto ``[low, high]`` (eigenvectors kept).  Returns (P, D, D).
    """
    N = h.shape[0]
    d = xs[:, :N] - xs[:, :N].mean(axis=0)
    cov_t = np.einsum("mni,mnj->nij", d, d) / (xs.shape[0] - 1)
    cov_j = np.einsum("np,nij->pij", h, cov_t) / h.sum(axis=0)[
        :, None, None
    ] + regularisation * np.eye(xs.shape[-1])
    lam, V = np.linalg.eigh(np.linalg.inv(cov_j))
    ll = np.log(lam)
    span = ll.max() - ll.min()
    frac = (ll - ll.min()) / span if span > 0 else np.zeros_like(ll)
    lam2 = np.exp(np.log(low) + frac * (np.log(high) - np.log(low)))
    return np.einsum("pij,pj,pkj->pik", V, lam2, V)


def policy_structure(settings: Mapping, kind: str) -> dict:
    r"""Everything besides :math:`\theta` that defines a policy of ``kind``, as plain numbers.

    The learner node sends it with every policy message, so the controller needs no config of
    its own and cannot disagree with the learner.
    """
    plant, pol = settings["plant"], settings["policy"]
    st = {
        "n_steps": n_steps(settings),
        "dt": plant["dt"],
        "n_basis": pol["n_basis"],
        "width": pol["width"],
        "kappa_v": pol["kappa_v"],
        "min_eigenvalue": pol["min_eigenvalue"],
    }
    if kind == "dmp":
        if pol["dmp_width"] is not None:
            st["width"] = pol["dmp_width"]
        if pol["dmp_damping"] == "critical":
            st["kappa_v"] = 2.0 * math.sqrt(dmp_stiffness_init(settings))
        st.update(
            alpha_z=pol["dmp_alpha_z"],
            beta_z=pol["dmp_beta_z"],
            nu_end=pol["dmp_nu_end"],
            start=list(settings["demo"]["start"]),
            goal=list(settings["demo"]["goal"]),
            feedforward=float(pol["dmp_feedforward"]),
        )
    elif kind != "cdmp":
        raise ValueError(f"unknown policy kind {kind!r}")
    return st


def dmp_stiffness_init(settings: Mapping) -> float:
    """K0 of the PI² baseline's gains.

    ``policy.dmp_stiffness_init``, else ``policy.stiffness_init``.
    """
    pol = settings["policy"]
    return (
        pol["stiffness_init"] if pol["dmp_stiffness_init"] is None else pol["dmp_stiffness_init"]
    )


def build_policy(kind: str, structure: Mapping, n_dof: int | None = None) -> Policy:
    """Return the policy of ``kind`` from :func:`policy_structure` output, in :math:`D` dimensions.

    A DMP's :math:`D` is the length of its ``start`` (``n_dof``, if given, must agree); a C-DMP's
    structure does not hold it (its messages' shapes do): ``n_dof``, by default 2.
    """
    st = structure
    basis = make_basis(int(st["n_steps"]), float(st["dt"]), int(st["n_basis"]), float(st["width"]))
    if kind == "cdmp":
        policy: Policy = CDMP(
            basis, st["kappa_v"], st["min_eigenvalue"], 2 if n_dof is None else n_dof
        )
    elif kind == "dmp":
        if n_dof is not None and len(st["start"]) != n_dof:
            raise ValueError(
                f"a DMP structure with a start of {len(st['start'])} numbers is not "
                f"{n_dof}-dimensional"
            )
        policy = GainScheduledDMP(
            basis,
            st["kappa_v"],
            st["start"],
            st["goal"],
            st["alpha_z"],
            st["beta_z"],
            st["nu_end"],
            float(st["dt"]),
            st["min_eigenvalue"],
            bool(st["feedforward"]),
        )
    else:
        raise ValueError(f"unknown policy kind {kind!r}")
    policy.structure = dict(structure)
    return policy


class PolicyCache:
    """Core policies by kind and structure (:func:`policy_structure` output), each built once.

    A worker receives the same structure with every policy of a run: it builds its policy (basis
    and all) once and only joins each message's parameters to it.
    """

    def __init__(self, n_dof: int | None = None):
        self.n_dof, self._built = n_dof, {}

    def get(self, kind: str, structure: Mapping) -> Policy:
        """Return the policy of ``kind`` and ``structure`` in ``n_dof`` dimensions."""
        key = (
            kind,
            tuple(
                (k, tuple(v) if isinstance(v, list) else v) for k, v in sorted(structure.items())
            ),
        )
        policy = self._built.get(key)
        if policy is None:
            policy = self._built[key] = build_policy(kind, structure, self.n_dof)
        return policy


def make_policy(settings: Mapping, kind: str) -> tuple[Policy, np.ndarray]:
    r"""Build the policy of ``kind`` and its initial :math:`\theta_0`, fitted to the demos.

    ``kind`` is ``"cdmp"`` or ``"dmp"``.
    """
    D = n_dof(settings)
    policy = build_policy(kind, policy_structure(settings, kind), D)
    pol, P = settings["policy"], settings["policy"]["n_basis"]
    policy.stiffness_structure = pol["stiffness_structure"]
    xs, vs, as_ = demonstrations(settings, policy.basis.t)
    x, v, a = xs.mean(0), vs.mean(0), as_.mean(0)
    if pol["fit_stiffness"]:
        K_j = stiffness_from_variability(xs, policy.basis.h, *pol["stiffness_range"])
    else:
        k0 = pol["stiffness_init"] if kind == "cdmp" else dmp_stiffness_init(settings)
        K_j = np.repeat(k0 * np.eye(D)[None], P, axis=0)
    if kind == "cdmp":
        return policy, policy.fit(x, v, a, K_j)
    return policy, policy.fit(x, np.diagonal(K_j, axis1=1, axis2=2))


def structure_fields(policy: Policy) -> dict[str, np.ndarray]:
    """Return the structure's named arrays of a policy message (the same for every rollout)."""
    return {k: np.atleast_1d(np.asarray(v, float)) for k, v in policy.structure.items()}


def policy_fields(
    policy: Policy, theta: np.ndarray, rollout_id: int, structure: dict | None = None
) -> dict[str, np.ndarray]:
    r"""Return the named arrays of a policy message.

    Rollout id, structure and :math:`\theta`'s parts.  ``structure``: the
    :func:`structure_fields` of ``policy`` computed once (shared, not copied), else made here.
    """
    fields: dict[str, np.ndarray] = {"rollout_id": np.array([float(rollout_id)])}
    fields.update(structure_fields(policy) if structure is None else structure)
    fields.update(policy.split(theta))
    return fields
