"""The PI² baseline's policy.

A per-DoF DMP in :math:`D` dimensions tracked by a diagonal gain schedule.
"""

from __future__ import annotations

from functools import cached_property

import numpy as np

from .basis import Basis
from .kernels import basis_sum
from .schedules import Policy, Schedules


class GainScheduledDMP(Policy):
    r"""Per-DoF Ijspeert DMP tracked by a diagonal gain schedule (the PI² baseline).

    Each DoF :math:`d = 1..D` integrates, with :math:`\tau = T` and phase
    :math:`s_t = \nu_{end}^{t/T}`,

    .. math::
        \tau\dot z = \alpha_z(\beta_z(g - y) - z) + s_t \sum_j h_{t,j} w_{j,d},\qquad
        \tau\dot y = z

    and the plant tracks :math:`y` without acceleration feed-forward, :math:`\ddot x_{t,d} = K^d_t
    (y_t - x_t) + \kappa^V(\dot y_t - \dot x_t)` with :math:`K^d_t = \mathrm{diag}(\sum_j h_{t,j}
    k_{j,d})`, one gain schedule per DoF.  With ``feedforward`` the law adds the reference
    acceleration, :math:`\ddot y_t + K^d_t(y_t - x_t) + \ldots`, written as the shifted reference
    :math:`x_{t,d} = y_t + (K^d_t)^{-1}\ddot y_t` so that the controller's law (eq. 1 with a
    reference velocity) stays the one of every policy. The reference is linear in :math:`w`:
    :math:`y = y^{free} + M w` (semi-implicit Euler at ``dt``), which makes fitting exact and
    schedules a single product. :math:`\theta = [w_1 .. w_P, k_1 .. k_P]` with :math:`w_j, k_j \in
    R^D`, ``dim = 2 P D``. :attr:`stiffness_structure` ``"fixed"`` freezes the gains (``"full"``
    and ``"diagonal"`` both learn them: the per-DoF DMP has no coupling term).
    """

    kind = "dmp"

    def __init__(
        self,
        basis: Basis,
        kappa: float,
        start,
        goal,
        alpha_z: float,
        beta_z: float,
        nu_end: float,
        dt: float,
        min_gain: float = 1.0,
        feedforward: bool = False,
    ):
        self.basis, self.kappa, self.min_gain = basis, float(kappa), float(min_gain)
        self.feedforward = bool(feedforward)
        start, goal = np.asarray(start, float).ravel(), np.asarray(goal, float).ravel()
        if start.size < 1 or start.shape != goal.shape:
            raise ValueError(
                f"a DMP needs start and goal of the same D >= 1 numbers, got {start} and {goal}"
            )
        P, N, D = basis.n_basis, basis.n_steps, start.size
        self.n_basis, self.n_dof, self.dim = P, D, 2 * P * D
        self.param_basis = np.concatenate([np.repeat(np.arange(P), D), np.repeat(np.arange(P), D)])
        tau = N * dt
        s = nu_end ** (basis.t / tau)
        # Columns: the free response (forcing 0, per DoF) then one unit weight per basis function.
        forcing = np.concatenate([np.zeros((N, 1)), s[:, None] * basis.h], axis=1)  # (N, 1+P)
        y = np.zeros((D, 1 + P))
        y[:, 0] = start
        z = np.zeros((D, 1 + P))
        g = np.zeros((D, 1 + P))
        g[:, 0] = goal  # the goal and start act only on the free response (superposition)
        ys, zs, zds = np.empty((N, D, 1 + P)), np.empty((N, D, 1 + P)), np.empty((N, D, 1 + P))
        for i in range(N):
            ys[i], zs[i] = y, z
            zds[i] = alpha_z * (beta_z * (g - y) - z) + forcing[i]  # tau * z'
            z = z + (dt / tau) * zds[i]
            y = y + (dt / tau) * z
        self.y_free, self.yd_free = ys[:, :, 0], zs[:, :, 0] / tau  # (N, D)
        self.M, self.Md = ys[:, 0, 1:], zs[:, 0, 1:] / tau  # (N, P), the same for every DoF
        self.ydd_free, self.Mdd = (
            zds[:, :, 0] / tau**2,
            zds[:, 0, 1:] / tau**2,
        )  # the reference acceleration

    @cached_property
    def kernel_arrays(self) -> tuple:
        """What the engine's DMP kernel reads.

        :math:`M^T, M_d^T, M_{dd}^T, h^T` (P, N) and the free responses.
        """
        c = np.ascontiguousarray
        return (
            c(self.M.T),
            c(self.Md.T),
            c(self.Mdd.T),
            self.basis_T,
            c(self.y_free),
            c(self.yd_free),
            c(self.ydd_free),
        )

    def _w_k(self, theta):
        P, D = self.n_basis, self.n_dof
        lead = theta.shape[:-1]
        return theta[..., : D * P].reshape(lead + (P, D)), theta[..., D * P :].reshape(
            lead + (P, D)
        )

    def stiffness_matrices(self, theta):
        k = self._w_k(np.asarray(theta, float))[1]
        K = np.zeros(k.shape[:-1] + (self.n_dof, self.n_dof))
        idx = np.arange(self.n_dof)
        K[..., idx, idx] = k
        return K

    def split(self, theta):
        w, k = self._w_k(np.asarray(theta, float))
        return {"w": w.copy(), "k": k.copy()}

    def join(self, fields):
        w = np.asarray(fields["w"], float).reshape(self.n_basis, self.n_dof)
        k = np.asarray(fields["k"], float).reshape(self.n_basis, self.n_dof)
        return np.concatenate([w.ravel(), k.ravel()])

    def schedules(self, theta):
        theta = np.atleast_2d(theta)
        w, k = self._w_k(theta)
        x_ref = self.y_free + basis_sum(self.M, w)
        v_ref = self.yd_free + basis_sum(self.Md, w)
        kd = basis_sum(self.basis.h, k)
        if self.feedforward:
            x_ref = x_ref + (self.ydd_free + basis_sum(self.Mdd, w)) / kd
        K = np.zeros(kd.shape[:-1] + (self.n_dof, self.n_dof))
        idx = np.arange(self.n_dof)
        K[..., idx, idx] = kd
        return Schedules(x_ref, v_ref, K)

    def project(self, theta):
        w, k = self._w_k(theta)
        if self.stiffness_structure == "fixed" or np.all(k >= self.min_gain):
            return theta
        return np.concatenate(
            [
                w.reshape(theta.shape[:-1] + (-1,)),
                np.maximum(k, self.min_gain).reshape(theta.shape[:-1] + (-1,)),
            ],
            -1,
        )

    def noise_scale(self, exploration):
        P, D = self.n_basis, self.n_dof
        gains = 0.0 if self.stiffness_structure == "fixed" else exploration["dmp_gains"]
        return np.concatenate([np.full(D * P, exploration["dmp_weights"]), np.full(D * P, gains)])

    def fit(self, x, gains: np.ndarray) -> np.ndarray:
        """Fit the forcing weights by least squares on :math:`y^{free} + M w = x_{demo}`.

        ``gains`` is (P, D).
        """
        N = self.basis.n_steps
        w = np.linalg.lstsq(self.M, x[:N] - self.y_free, rcond=None)[0]
        return np.concatenate([w.ravel(), np.asarray(gains, float).ravel()])
