"""Policies: the Correlated DMP (C-DMP) and the per-DoF DMP with a diagonal gain schedule.

A policy maps a flat parameter vector :math:`\\theta` to per-step *schedules*
(reference position, reference velocity, stiffness :math:`K_t`).  One control law,
:func:`cpi2_ros.core.dynamics.impedance_command`, turns schedules and state into the desired
acceleration, in the engine and in the controller node alike.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Mapping

import numpy as np

from .basis import Basis, make_basis
from .settings import n_steps


@dataclass(frozen=True)
class Schedules:
    """Per-step references of a batch of policies.

    Attributes
    ----------
    x_ref, v_ref : ndarray, shape (B, N, 2)
        :math:`x_{t,d}` and :math:`\\dot x_{t,d}` (zero for a C-DMP).
    K : ndarray, shape (B, N, 2, 2)
        :math:`K_t`.
    """

    x_ref: np.ndarray
    v_ref: np.ndarray
    K: np.ndarray

    def __getitem__(self, b) -> "Schedules":
        return Schedules(self.x_ref[b], self.v_ref[b], self.K[b])


def minimum_jerk(start, goal, duration: float, t: np.ndarray):
    """Minimum-jerk path from ``start`` to ``goal``: position, velocity, acceleration at ``t``.

    .. math:: x(t) = x_0 + (g - x_0)(10 s^3 - 15 s^4 + 6 s^5),\\quad s = t/T
    """
    start, goal = np.asarray(start, float), np.asarray(goal, float)
    s = np.clip(t / duration, 0.0, 1.0)[:, None]
    d = goal - start
    x = start + d * (10 * s**3 - 15 * s**4 + 6 * s**5)
    v = d * (30 * s**2 - 60 * s**3 + 30 * s**4) / duration
    a = d * (60 * s - 180 * s**2 + 120 * s**3) / duration**2
    return x, v, a


def _sym(k: np.ndarray) -> np.ndarray:
    """(..., 3) free entries (k11, k12, k22) -> (..., 2, 2) symmetric matrices."""
    out = np.empty(k.shape[:-1] + (2, 2))
    out[..., 0, 0] = k[..., 0]
    out[..., 0, 1] = out[..., 1, 0] = k[..., 1]
    out[..., 1, 1] = k[..., 2]
    return out


def min_eigenvalue_2x2(K: np.ndarray) -> np.ndarray:
    """Smallest eigenvalue of symmetric 2x2 matrices, closed form."""
    a, b, c = K[..., 0, 0], K[..., 0, 1], K[..., 1, 1]
    return 0.5 * (a + c) - np.hypot(0.5 * (a - c), b)


def project_spd(k: np.ndarray, floor: float) -> np.ndarray:
    """Clip the eigenvalues of symmetric matrices given by free entries ``k`` (..., 3) at ``floor``.

    Matrices already at or above the floor are returned bit for bit unchanged.
    """
    K = _sym(k)
    low = min_eigenvalue_2x2(K) < floor
    if not np.any(low):
        return k
    w, V = np.linalg.eigh(K[low])
    Kc = np.einsum("...ij,...j,...kj->...ik", V, np.maximum(w, floor), V)
    kc = np.stack([Kc[..., 0, 0], 0.5 * (Kc[..., 0, 1] + Kc[..., 1, 0]), Kc[..., 1, 1]], -1)
    # Rounding can leave the rebuilt matrix a hair under the floor: lift it until it is not,
    # so that projection is idempotent and the floor holds exactly.
    out = k.copy()
    out[low] = _lift_to_floor(kc, floor)
    return out


def _lift_to_floor(kc: np.ndarray, floor: float) -> np.ndarray:
    """Shift matrices (n, 3) by :math:`sI` until their smallest eigenvalue is at least ``floor``."""
    for _ in range(8):
        short = floor - min_eigenvalue_2x2(_sym(kc))
        if not np.any(short > 0):
            break
        lift = np.where(short > 0, short + 4 * np.finfo(float).eps * np.abs(kc).max(-1), 0.0)
        kc[:, 0] += lift
        kc[:, 2] += lift
    return kc


def project_spd_diagonal(k: np.ndarray, floor: float) -> np.ndarray:
    """Like :func:`project_spd` for the ``diagonal`` structure: ``k12`` (..., 1) is never changed.

    A matrix with :math:`k_{12} = 0` gets its diagonal clipped at ``floor`` (its eigenvalue clip);
    one with a frozen :math:`k_{12} \\ne 0` and an eigenvalue below the floor is shifted,
    :math:`K + sI` with :math:`s` the shortfall, which lifts the smaller eigenvalue onto the floor
    and keeps the eigenvectors.  Matrices at or above the floor are returned bit for bit.
    """
    K = _sym(k)
    low = min_eigenvalue_2x2(K) < floor
    if not np.any(low):
        return k
    kl = k[low].copy()
    zero = kl[:, 1] == 0
    kl[zero, 0] = np.maximum(kl[zero, 0], floor)
    kl[zero, 2] = np.maximum(kl[zero, 2], floor)
    out = k.copy()
    out[low] = _lift_to_floor(kl, floor)  # the shift (a no-op on the clipped ones)
    return out


STIFFNESS_STRUCTURES = ("full", "diagonal", "fixed")
# which of a C-DMP's free stiffness entries (k11, k12, k22) each structure explores and learns
_FREE_ENTRIES = {"full": (1.0, 1.0, 1.0), "diagonal": (1.0, 0.0, 1.0), "fixed": (0.0, 0.0, 0.0)}


class Policy:
    """Common interface of the two policy classes.

    Attributes
    ----------
    kind : str
        ``"cdmp"`` or ``"dmp"``; names the parameter layout in policy messages.
    basis : Basis
    kappa : float
        :math:`\\kappa^V`.
    dim : int
        Length of :math:`\\theta`.
    param_basis : ndarray of int, shape (dim,)
        The basis function :math:`j` each parameter belongs to (for PI²'s temporal averaging).
    """

    kind: str
    basis: Basis
    kappa: float
    dim: int
    param_basis: np.ndarray
    structure: dict  # set by build_policy
    stiffness_structure: str = "full"  # which stiffness entries the learners explore (set by make_policy)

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
        """The per-basis stiffness matrices (..., P, 2, 2) of ``theta``."""
        raise NotImplementedError


class CDMP(Policy):
    """Correlated DMP: P attractors :math:`\\mu_j` and full SPS stiffness matrices :math:`K_j`.

    .. math::
        x_{t,d} = \\sum_j h_{t,j}\\,\\mu_j,\\qquad K_t = \\sum_j h_{t,j} K_j,\\qquad
        \\ddot x_{t,d} = K_t (x_{t,d} - x_t) - \\kappa^V \\dot x_t

    :math:`\\theta = [\\mu_1 .. \\mu_P,\\ (k_{11}, k_{12}, k_{22})_1 .. (k_{11}, k_{12}, k_{22})_P]`,
    so ``dim = 5 P``.  :attr:`stiffness_structure` ``"diagonal"`` or ``"fixed"`` leaves
    :math:`k_{12}` or the whole :math:`K_j` at its initial value: the exploration noise of the
    frozen entries is zero (the same random numbers are drawn, so the :math:`\\mu_j` noise does
    not change) and the projection never touches them.
    """

    kind = "cdmp"

    def __init__(self, basis: Basis, kappa: float, min_eigenvalue: float = 1.0):
        self.basis, self.kappa, self.min_eigenvalue = basis, float(kappa), float(min_eigenvalue)
        P = basis.n_basis
        self.n_basis = P
        self.dim = 5 * P
        self.param_basis = np.concatenate([np.repeat(np.arange(P), 2), np.repeat(np.arange(P), 3)])

    def _mu_k(self, theta):
        P = self.n_basis
        return theta[..., : 2 * P].reshape(theta.shape[:-1] + (P, 2)), theta[..., 2 * P:].reshape(theta.shape[:-1] + (P, 3))

    def stiffness_matrices(self, theta):
        return _sym(self._mu_k(theta)[1])

    def split(self, theta):
        mu, _ = self._mu_k(np.asarray(theta, float))
        return {"mu": mu.copy(), "K": self.stiffness_matrices(np.asarray(theta, float))}

    def join(self, fields):
        mu = np.asarray(fields["mu"], float).reshape(self.n_basis, 2)
        K = np.asarray(fields["K"], float).reshape(self.n_basis, 2, 2)
        k = np.stack([K[:, 0, 0], 0.5 * (K[:, 0, 1] + K[:, 1, 0]), K[:, 1, 1]], -1)
        return np.concatenate([mu.ravel(), k.ravel()])

    def schedules(self, theta):
        theta = np.atleast_2d(theta)
        mu, k = self._mu_k(theta)
        h = self.basis.h
        x_ref = np.einsum("np,bpd->bnd", h, mu)
        K = _sym(np.einsum("np,bpe->bne", h, k))
        return Schedules(x_ref, np.zeros_like(x_ref), K)

    def project(self, theta):
        if self.stiffness_structure == "fixed":
            return theta
        mu, k = self._mu_k(theta)
        if self.stiffness_structure == "diagonal":
            k2 = project_spd_diagonal(k, self.min_eigenvalue)
        else:
            k2 = project_spd(k, self.min_eigenvalue)
        if k2 is k:
            return theta
        return np.concatenate([mu.reshape(theta.shape[:-1] + (-1,)), k2.reshape(theta.shape[:-1] + (-1,))], -1)

    def noise_scale(self, exploration):
        P = self.n_basis
        free = np.tile(_FREE_ENTRIES[self.stiffness_structure], P)
        return np.concatenate([np.full(2 * P, exploration["mu"]), free * exploration["stiffness"]])

    def fit(self, x, v, a, K_j: np.ndarray) -> np.ndarray:
        """Fit the attractors to a demonstration for given stiffness matrices ``K_j`` (P, 2, 2).

        Inverting eq. (1) for the desired position gives, at every step,
        :math:`\\sum_j h_{t,j}\\mu_j = K_t^{-1}(\\ddot x_t + \\kappa^V \\dot x_t) + x_t`, solved for
        the :math:`\\mu_j` by least squares.  Returns :math:`\\theta`.
        """
        h = self.basis.h
        N = h.shape[0]
        K_t = np.einsum("np,pij->nij", h, K_j)
        y = np.linalg.solve(K_t, (a[:N] + self.kappa * v[:N])[..., None])[..., 0] + x[:N]
        mu = np.linalg.lstsq(h, y, rcond=None)[0]
        k = np.stack([K_j[:, 0, 0], K_j[:, 0, 1], K_j[:, 1, 1]], -1)
        return np.concatenate([mu.ravel(), k.ravel()])


class GainScheduledDMP(Policy):
    """Per-DoF Ijspeert DMP tracked by a diagonal gain schedule (the PI² baseline).

    Each DoF :math:`d` integrates, with :math:`\\tau = T` and phase
    :math:`s_t = \\nu_{end}^{t/T}`,

    .. math::
        \\tau\\dot z = \\alpha_z(\\beta_z(g - y) - z) + s_t \\sum_j h_{t,j} w_{j,d},\\qquad
        \\tau\\dot y = z

    and the plant tracks :math:`y` without acceleration feed-forward,
    :math:`\\ddot x_{t,d} = K^d_t (y_t - x_t) + \\kappa^V(\\dot y_t - \\dot x_t)` with
    :math:`K^d_t = \\mathrm{diag}(\\sum_j h_{t,j} k_{j,d})`.  With ``feedforward`` the law adds
    the reference acceleration, :math:`\\ddot y_t + K^d_t(y_t - x_t) + \\ldots`, written as the
    shifted reference :math:`x_{t,d} = y_t + (K^d_t)^{-1}\\ddot y_t` so that the controller's
    law (eq. 1 with a reference velocity) stays the one of every policy.
    The reference is linear in :math:`w`: :math:`y = y^{free} + M w` (semi-implicit Euler at
    ``dt``), which makes fitting exact and schedules a single product.
    :math:`\\theta = [w_1 .. w_P, k_1 .. k_P]` with :math:`w_j, k_j \\in R^2`, ``dim = 4 P``.
    :attr:`stiffness_structure` ``"fixed"`` freezes the gains (``"full"`` and ``"diagonal"`` both
    learn them: the per-DoF DMP has no coupling term).
    """

    kind = "dmp"

    def __init__(self, basis: Basis, kappa: float, start, goal, alpha_z: float, beta_z: float,
                 nu_end: float, dt: float, min_gain: float = 1.0, feedforward: bool = False):
        self.basis, self.kappa, self.min_gain = basis, float(kappa), float(min_gain)
        self.feedforward = bool(feedforward)
        P, N = basis.n_basis, basis.n_steps
        self.n_basis, self.dim = P, 4 * P
        self.param_basis = np.concatenate([np.repeat(np.arange(P), 2), np.repeat(np.arange(P), 2)])
        tau = N * dt
        s = nu_end ** (basis.t / tau)
        # Columns: the free response (forcing 0, per DoF) then one unit weight per basis function.
        start, goal = np.asarray(start, float), np.asarray(goal, float)
        forcing = np.concatenate([np.zeros((N, 1)), s[:, None] * basis.h], axis=1)  # (N, 1+P)
        y = np.zeros((2, 1 + P))
        y[:, 0] = start
        z = np.zeros((2, 1 + P))
        g = np.zeros((2, 1 + P))
        g[:, 0] = goal  # the goal and start act only on the free response (superposition)
        ys, zs, zds = np.empty((N, 2, 1 + P)), np.empty((N, 2, 1 + P)), np.empty((N, 2, 1 + P))
        for i in range(N):
            ys[i], zs[i] = y, z
            zds[i] = alpha_z * (beta_z * (g - y) - z) + forcing[i]  # tau * z'
            z = z + (dt / tau) * zds[i]
            y = y + (dt / tau) * z
        self.y_free, self.yd_free = ys[:, :, 0], zs[:, :, 0] / tau  # (N, 2)
        self.M, self.Md = ys[:, 0, 1:], zs[:, 0, 1:] / tau  # (N, P), the same for both DoFs
        self.ydd_free, self.Mdd = zds[:, :, 0] / tau**2, zds[:, 0, 1:] / tau**2  # the reference acceleration

    def _w_k(self, theta):
        P = self.n_basis
        return theta[..., : 2 * P].reshape(theta.shape[:-1] + (P, 2)), theta[..., 2 * P:].reshape(theta.shape[:-1] + (P, 2))

    def stiffness_matrices(self, theta):
        k = self._w_k(np.asarray(theta, float))[1]
        K = np.zeros(k.shape[:-1] + (2, 2))
        K[..., 0, 0], K[..., 1, 1] = k[..., 0], k[..., 1]
        return K

    def split(self, theta):
        w, k = self._w_k(np.asarray(theta, float))
        return {"w": w.copy(), "k": k.copy()}

    def join(self, fields):
        w = np.asarray(fields["w"], float).reshape(self.n_basis, 2)
        k = np.asarray(fields["k"], float).reshape(self.n_basis, 2)
        return np.concatenate([w.ravel(), k.ravel()])

    def schedules(self, theta):
        theta = np.atleast_2d(theta)
        w, k = self._w_k(theta)
        x_ref = self.y_free + np.einsum("np,bpd->bnd", self.M, w)
        v_ref = self.yd_free + np.einsum("np,bpd->bnd", self.Md, w)
        kd = np.einsum("np,bpd->bnd", self.basis.h, k)
        if self.feedforward:
            x_ref = x_ref + (self.ydd_free + np.einsum("np,bpd->bnd", self.Mdd, w)) / kd
        K = np.zeros(kd.shape[:-1] + (2, 2))
        K[..., 0, 0], K[..., 1, 1] = kd[..., 0], kd[..., 1]
        return Schedules(x_ref, v_ref, K)

    def project(self, theta):
        w, k = self._w_k(theta)
        if self.stiffness_structure == "fixed" or np.all(k >= self.min_gain):
            return theta
        return np.concatenate([w.reshape(theta.shape[:-1] + (-1,)),
                               np.maximum(k, self.min_gain).reshape(theta.shape[:-1] + (-1,))], -1)

    def noise_scale(self, exploration):
        P = self.n_basis
        gains = 0.0 if self.stiffness_structure == "fixed" else exploration["dmp_gains"]
        return np.concatenate([np.full(2 * P, exploration["dmp_weights"]), np.full(2 * P, gains)])

    def fit(self, x, gains: np.ndarray) -> np.ndarray:
        """Forcing weights by least squares on :math:`y^{free} + M w = x_{demo}`; ``gains`` (P, 2)."""
        N = self.basis.n_steps
        w = np.linalg.lstsq(self.M, x[:N] - self.y_free, rcond=None)[0]
        return np.concatenate([w.ravel(), np.asarray(gains, float).ravel()])


def demonstrations(settings: Mapping, t: np.ndarray):
    """The demonstrations: one minimum-jerk path, or ``demo.n_demos`` jittered ones.

    Jitter adds :math:`\\sin(\\pi t/T)\\,\\delta_m` with :math:`\\delta_m \\sim N(0, diag(jitter^2))`,
    giving the variability from which the initial stiffness can be fitted.  The movement takes
    ``demo.duration`` (default: the whole rollout, ``plant.duration``) and rests at the goal after.
    Returns ``x, v, a`` of shape (M, len(t), 2).
    """
    demo = settings["demo"]
    T = settings["plant"]["duration"] if demo["duration"] is None else demo["duration"]
    x, v, a = minimum_jerk(demo["start"], demo["goal"], T, t)
    if not settings["policy"]["fit_stiffness"]:
        return x[None], v[None], a[None]
    rng = np.random.default_rng(demo["seed"])
    delta = rng.standard_normal((demo["n_demos"], 2)) * np.asarray(demo["jitter"])
    w = np.pi / T
    moving = t <= T  # the bump ends with the movement
    bump = np.where(moving, np.sin(w * t), 0.0)
    dbump = np.where(moving, w * np.cos(w * t), 0.0)
    ddbump = np.where(moving, -w * w * np.sin(w * t), 0.0)
    xs = x[None] + bump[None, :, None] * delta[:, None]
    vs = v[None] + dbump[None, :, None] * delta[:, None]
    as_ = a[None] + ddbump[None, :, None] * delta[:, None]
    return xs, vs, as_


def stiffness_from_variability(xs: np.ndarray, h: np.ndarray, low: float, high: float,
                               regularisation: float = 1e-4) -> np.ndarray:
    """Initial :math:`K_j` from the demonstrations' variability (Calinon et al.'s approach).

    :math:`\\Sigma_j = \\sum_t h_{t,j}\\,\\mathrm{cov}_m(x_{t}) / \\sum_t h_{t,j} + rI`, then
    :math:`K_j = \\Sigma_j^{-1}` with its eigenvalues mapped log-linearly from their overall range
    onto ``[low, high]`` (eigenvectors kept).  Returns (P, 2, 2).
    """
    N = h.shape[0]
    d = xs[:, :N] - xs[:, :N].mean(axis=0)
    cov_t = np.einsum("mni,mnj->nij", d, d) / (xs.shape[0] - 1)
    cov_j = np.einsum("np,nij->pij", h, cov_t) / h.sum(axis=0)[:, None, None] + regularisation * np.eye(2)
    lam, V = np.linalg.eigh(np.linalg.inv(cov_j))
    ll = np.log(lam)
    span = ll.max() - ll.min()
    frac = (ll - ll.min()) / span if span > 0 else np.zeros_like(ll)
    lam2 = np.exp(np.log(low) + frac * (np.log(high) - np.log(low)))
    return np.einsum("pij,pj,pkj->pik", V, lam2, V)


def policy_structure(settings: Mapping, kind: str) -> dict:
    """Everything besides :math:`\\theta` that defines a policy of ``kind``, as plain numbers.

    The learner node sends it with every policy message, so the controller needs no config of
    its own and cannot disagree with the learner.
    """
    plant, pol = settings["plant"], settings["policy"]
    st = {"n_steps": n_steps(settings), "dt": plant["dt"], "n_basis": pol["n_basis"], "width": pol["width"],
          "kappa_v": pol["kappa_v"], "min_eigenvalue": pol["min_eigenvalue"]}
    if kind == "dmp":
        if pol["dmp_width"] is not None:
            st["width"] = pol["dmp_width"]
        if pol["dmp_damping"] == "critical":
            st["kappa_v"] = 2.0 * math.sqrt(dmp_stiffness_init(settings))
        st.update(alpha_z=pol["dmp_alpha_z"], beta_z=pol["dmp_beta_z"], nu_end=pol["dmp_nu_end"],
                  start=list(settings["demo"]["start"]), goal=list(settings["demo"]["goal"]),
                  feedforward=float(pol["dmp_feedforward"]))
    elif kind != "cdmp":
        raise ValueError(f"unknown policy kind {kind!r}")
    return st


def dmp_stiffness_init(settings: Mapping) -> float:
    """K0 of the PI² baseline's gains: ``policy.dmp_stiffness_init``, else ``policy.stiffness_init``."""
    pol = settings["policy"]
    return pol["stiffness_init"] if pol["dmp_stiffness_init"] is None else pol["dmp_stiffness_init"]


def build_policy(kind: str, structure: Mapping) -> Policy:
    """The policy of ``kind`` from :func:`policy_structure` output."""
    st = structure
    basis = make_basis(int(st["n_steps"]), float(st["dt"]), int(st["n_basis"]), float(st["width"]))
    if kind == "cdmp":
        policy: Policy = CDMP(basis, st["kappa_v"], st["min_eigenvalue"])
    elif kind == "dmp":
        policy = GainScheduledDMP(basis, st["kappa_v"], st["start"], st["goal"], st["alpha_z"], st["beta_z"],
                                  st["nu_end"], float(st["dt"]), st["min_eigenvalue"], bool(st["feedforward"]))
    else:
        raise ValueError(f"unknown policy kind {kind!r}")
    policy.structure = dict(structure)
    return policy


def make_policy(settings: Mapping, kind: str) -> tuple[Policy, np.ndarray]:
    """Build the policy of ``kind`` (``"cdmp"`` or ``"dmp"``) and its initial :math:`\\theta_0`,
    fitted to the demonstration(s)."""
    policy = build_policy(kind, policy_structure(settings, kind))
    pol, P = settings["policy"], settings["policy"]["n_basis"]
    policy.stiffness_structure = pol["stiffness_structure"]
    xs, vs, as_ = demonstrations(settings, policy.basis.t)
    x, v, a = xs.mean(0), vs.mean(0), as_.mean(0)
    if pol["fit_stiffness"]:
        K_j = stiffness_from_variability(xs, policy.basis.h, *pol["stiffness_range"])
    else:
        k0 = pol["stiffness_init"] if kind == "cdmp" else dmp_stiffness_init(settings)
        K_j = np.repeat(k0 * np.eye(2)[None], P, axis=0)
    if kind == "cdmp":
        return policy, policy.fit(x, v, a, K_j)
    return policy, policy.fit(x, np.stack([K_j[:, 0, 0], K_j[:, 1, 1]], -1))


def policy_fields(policy: Policy, theta: np.ndarray, rollout_id: int) -> dict[str, np.ndarray]:
    """The named arrays of a policy message: rollout id, structure and :math:`\\theta`'s parts."""
    fields: dict[str, np.ndarray] = {"rollout_id": np.array([float(rollout_id)])}
    for key, value in policy.structure.items():
        fields[key] = np.atleast_1d(np.asarray(value, float))
    fields.update(policy.split(theta))
    return fields
