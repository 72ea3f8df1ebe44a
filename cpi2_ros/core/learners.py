r"""Ask/tell policy-search learners, batched over independent seeds.

``ask()`` returns the parameters of the next rollouts, shape (S, n, D); the caller runs them
and hands the per-step costs (or rewards, see :attr:`Learner.objective`) back with
``tell(values)`` of shape (S, n, N).  One object serves the in-process engine (S seeds at
once) and the ROS learner node (S = 1, rollouts arriving from topics).

Symbols follow the paper: K rollouts per update, sigma reused (PI²) or best (PoWER) rollouts,
:math:`h_\lambda`, decay :math:`\gamma`.
"""

from __future__ import annotations

from typing import Any, Mapping, Sequence

import numpy as np

from . import fused
from .exploration import decayed_scale, perturb
from .policies import Policy


class Learner:
    r"""Common state of the learners.

    Attributes
    ----------
    mean : ndarray, shape (S, D)
        The current (noiseless) policy parameters of each seed.
    n_updates : int
        :math:`\vartheta`, the number of updates made.
    rollouts_used : int
        Rollouts spent per seed (evaluation rollouts are not counted).
    objective : str
        ``"cost"`` (PI² family: per-step costs :math:`r_t`) or ``"reward"`` (PoWER).
    """

    objective = "cost"

    def __init__(
        self,
        policy: Policy,
        theta0: np.ndarray,
        noise_scale: np.ndarray,
        gamma: float,
        rngs: Sequence[np.random.Generator],
    ):
        self.policy = policy
        self.rngs = list(rngs)
        self.mean = np.tile(np.asarray(theta0, float), (len(self.rngs), 1))
        self.noise_scale = np.asarray(noise_scale, float)
        self.gamma = float(gamma)
        self.n_updates = 0
        self.rollouts_used = 0
        self._pending: np.ndarray | None = None
        self._seed_rows = np.arange(self.n_seeds)[:, None]  # indexes (S, sigma) picks per seed
        fused.prepare()  # the compiled loops of the updates and the costs, before the first one

    @property
    def has_pending(self) -> bool:
        """True between :meth:`ask` and :meth:`tell`."""
        return self._pending is not None

    @property
    def n_seeds(self) -> int:
        return len(self.rngs)

    def exploration_std(self) -> np.ndarray:  # pragma: no cover - overridden
        raise NotImplementedError

    def batch_size(self) -> int:  # pragma: no cover - overridden
        """Rollouts per seed that the next :meth:`ask` returns."""
        raise NotImplementedError

    def ask(self) -> np.ndarray:
        """Return the next rollouts' parameters (S, n, D); asking twice returns the same batch."""
        if self._pending is None:
            self._pending = perturb(
                self.policy, self.mean, self.exploration_std(), self.rngs, self.batch_size()
            )
        return self._pending

    def tell(self, values: np.ndarray) -> None:
        """Feed back the per-step costs/rewards (S, n, N) of the batch from :meth:`ask`."""
        if self._pending is None:
            raise RuntimeError("tell() without a pending ask()")
        values = np.asarray(values, float)
        if values.shape[:2] != self._pending.shape[:2] or values.ndim != 3:
            raise ValueError(
                f"tell() expects values of shape {self._pending.shape[:2] + ('N',)}, got "
                f"{values.shape}"
            )
        if not np.isfinite(values).all():
            raise ValueError("tell() got non-finite costs")
        thetas, self._pending = self._pending, None
        self.rollouts_used += thetas.shape[1]
        self._update(thetas, values)
        self.n_updates += 1

    def _update(
        self, thetas: np.ndarray, values: np.ndarray
    ) -> None:  # pragma: no cover - overridden
        raise NotImplementedError

    # Checkpointing: everything that determines the future, RNG states included.
    #: The arrays ``_NAME`` an update carries over to the next (saved as ``NAME``).
    carried: tuple[str, ...] = ()

    def state_dict(self) -> dict[str, Any]:
        return {
            "mean": self.mean.copy(),
            "n_updates": self.n_updates,
            "rollouts_used": self.rollouts_used,
            "pending": None if self._pending is None else self._pending.copy(),
            "rng": [r.bit_generator.state for r in self.rngs],
            **{name: getattr(self, f"_{name}").copy() for name in self.carried},
        }

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        self.mean = np.array(state["mean"], float)
        self.n_updates, self.rollouts_used = int(state["n_updates"]), int(state["rollouts_used"])
        self._pending = None if state["pending"] is None else np.array(state["pending"], float)
        for r, st in zip(self.rngs, state["rng"]):
            r.bit_generator.state = st
        for name in self.carried:
            setattr(self, f"_{name}", np.array(state[name], float))


class PI2(Learner):
    r"""PI² with rollout reuse; C-PI² when the policy is a :class:`~cpi2_ros.core.policies.CDMP`.

    Per time step :math:`i` and rollout :math:`k`, with :math:`S(\tau^k_i) = \sum_{j\ge i}
    r^k_{t_j}`,

    .. math::
        P(\tau^k_i) = \frac{\exp(-h_\lambda \frac{S^k_i - \min_k S_i}{\max_k S_i - \min_k S_i})}
                           {\sum_l \exp(\cdot)},\qquad
        \delta\theta_{t_i} = \sum_k P(\tau^k_i)\,\epsilon^k,

    then per basis function :math:`j` :math:`\delta\theta_j = \sum_i
    (N-i)\psi_{t_i,j}\delta\theta_{t_i,j} / \sum_i (N-i)\psi_{t_i,j}` and :math:`\theta_j
    \leftarrow \theta_j + \delta\theta_j` (eq. 5). The first update uses K rollouts; each later one
    K - sigma new rollouts plus the best sigma of the previous update's batch, whose noise is
    re-expressed as parameters minus the current mean.  Exploration is :math:`\xi\gamma^\vartheta`.
    """

    carried = ("reuse_theta", "reuse_cost")  # the best sigma rollouts, reused

    def __init__(
        self,
        policy,
        theta0,
        noise_scale,
        gamma,
        rngs,
        n_rollouts: int = 10,
        n_reuse: int = 5,
        h_lambda: float = 10.0,
    ):
        super().__init__(policy, theta0, noise_scale, gamma, rngs)
        self.K, self.sigma, self.h_lambda = int(n_rollouts), int(n_reuse), float(h_lambda)
        N = policy.basis.n_steps
        w = (N - np.arange(N))[:, None] * policy.basis.psi  # (N, P)
        # (N, P): parameter d's column is that of its basis function, param_basis[d]
        self._basis_weights = np.ascontiguousarray(w / w.sum(axis=0))
        self._param_basis = np.asarray(policy.param_basis)
        self._param_index = np.ascontiguousarray(self._param_basis, np.int64)  # the fused update's
        self._reuse_theta = np.zeros((self.n_seeds, 0, policy.dim))
        self._reuse_cost = np.zeros((self.n_seeds, 0, N))
        self._reuse_to_go = (None, None)  # (the _reuse_cost they sum, their cost-to-go)
        self._scratch: dict[str, np.ndarray] = {}  # see _buffer

    def exploration_std(self):
        return decayed_scale(self.noise_scale, self.gamma, self.n_updates)

    def batch_size(self):
        return self.K if self.n_updates == 0 else self.K - self.sigma

    def _update(self, thetas, costs):
        S = self._cost_to_go(costs)  # S(tau_i), (S, K, N)
        found = fused.pi2_update(
            self._reuse_theta,
            thetas,
            self.mean,
            S,
            self._buffer("x", S.shape),
            self._basis_weights,
            self._reuse_cost,
            costs,
            self._param_index,
            self.sigma,
            self.h_lambda,
        )
        if found is not None:  # the same operations in fewer passes
            self.mean, self._reuse_theta, self._reuse_cost, to_go = found
            self._reuse_to_go = (self._reuse_cost, to_go)
            return
        thetas = np.concatenate([self._reuse_theta, thetas], axis=1)
        eps = thetas - self.mean[:, None, :]
        # the (S, K, N) arrays are worked on in buffers kept across updates (fresh ones cost
        # cache misses, and the batch's shape is the same every update), by fused loops
        # (core.fused): a small batch's update is mostly per-call overhead
        x = fused.exponents(S, self.h_lambda, self._buffer("x", S.shape))
        e = np.exp(x, out=x)
        p = np.divide(e, np.add.reduce(e, axis=1, keepdims=True), out=e)  # P(tau_i^k)
        # sum_i W[i,d] sum_k P[k,i] eps[k,d], reordered to avoid the (S, N, D) intermediate;
        # the parameters of one basis function share its column of W, so P is weighted per
        # basis function (one (K, N) x (N, P) product per seed) and spread to the parameters
        pw = np.matmul(p, self._basis_weights)[..., self._param_basis]
        self.mean = self.mean + np.einsum("skd,skd->sd", eps, pw)
        order = S[..., 0].argsort(axis=1, kind="stable")[:, : self.sigma]
        seeds = self._seed_rows
        costs = np.concatenate([self._reuse_cost, costs], axis=1)
        self._reuse_theta, self._reuse_cost = thetas[seeds, order], costs[seeds, order]
        self._reuse_to_go = (self._reuse_cost, S[seeds, order])

    def _buffer(self, name: str, shape: tuple) -> np.ndarray:
        """Return the scratch array ``name`` of ``shape``: the last update's if its shape fits."""
        buf = self._scratch.get(name)
        if buf is None or buf.shape != shape:
            buf = self._scratch[name] = np.empty(shape)
        return buf

    def _cost_to_go(self, costs: np.ndarray) -> np.ndarray:
        r""":math:`S(\tau_i)` of the reused rollouts followed by the new ones, (S, K, N).

        The reused rollouts' come from the update that chose them (the same sums) unless the
        carried state was replaced since (:meth:`load_state_dict`).  The array is a buffer that
        the next update overwrites.
        """
        reused, to_go = self._reuse_to_go
        if reused is not self._reuse_cost:
            reused, to_go = self._reuse_cost, np.empty_like(self._reuse_cost)
            np.add.accumulate(reused[..., ::-1], axis=-1, out=to_go[..., ::-1])
        n = to_go.shape[1]
        S = self._buffer("S", costs.shape[:1] + (n + costs.shape[1],) + costs.shape[2:])
        fused.cost_to_go(to_go, costs, S)
        return S


class PoWER(Learner):
    r"""PoWER with importance sampling over the best sigma rollouts so far, updating per rollout.

    With returns :math:`Q_k = \sum_t \tilde r^k_t` and :math:`\epsilon_k = \theta_k - \theta`,

    .. math:: \theta \leftarrow \theta + \frac{\sum_{k \in best} Q_k\,\epsilon_k}{\sum_{k \in best}
    Q_k}

    Decay ``"fractional"`` (default) uses :math:`\xi\gamma^{\vartheta/(K-\sigma-1)}`;
    ``"literal"`` uses the paper's printed :math:`\xi\gamma^\vartheta/(K-\sigma-1)`, which
    collapses exploration after a few hundred rollouts (docs/science.md).
    """

    objective = "reward"

    carried = ("best_theta", "best_q")  # the best sigma rollouts so far

    def __init__(
        self,
        policy,
        theta0,
        noise_scale,
        gamma,
        rngs,
        n_best: int = 5,
        decay: str = "fractional",
        divisor: float = 4.0,
    ):
        super().__init__(policy, theta0, noise_scale, gamma, rngs)
        self.sigma, self.decay, self.divisor = int(n_best), decay, float(divisor)
        self._best_theta = np.zeros((self.n_seeds, 0, policy.dim))
        self._best_q = np.zeros((self.n_seeds, 0))

    def exploration_std(self):
        return decayed_scale(
            self.noise_scale, self.gamma, self.n_updates, self.decay, self.divisor
        )

    def batch_size(self):
        return 1

    def _update(self, thetas, rewards):
        q = np.add.reduce(rewards, axis=-1)  # (S, n); as PI2's, the reductions called directly
        found = fused.power_update(
            self._best_theta, self._best_q, thetas, q, self.mean, self.sigma
        )
        if found is not None:  # the same operations in one compiled pass; the mean in place
            self._best_theta, self._best_q = found
            return
        all_theta = np.concatenate([self._best_theta, thetas], axis=1)
        all_q = np.concatenate([self._best_q, q], axis=1)
        order = np.negative(all_q).argsort(axis=1, kind="stable")[:, : self.sigma]
        seeds = self._seed_rows
        self._best_theta, self._best_q = all_theta[seeds, order], all_q[seeds, order]
        total = np.add.reduce(self._best_q, axis=1)
        eps = self._best_theta - self.mean[:, None, :]
        step = np.einsum("sk,skd->sd", self._best_q, eps)
        ok = total > 0
        if ok.all():
            self.mean += step / total[:, None]
        else:
            self.mean[ok] = self.mean[ok] + step[ok] / total[ok, None]


ALGORITHM_POLICY = {"cpi2": "cdmp", "pi2": "dmp", "power": "cdmp"}


def make_learner(
    algorithm: str, policy: Policy, theta0: np.ndarray, settings: Mapping, seeds: Sequence[int]
) -> Learner:
    """Return the learner for ``algorithm`` with one RNG per seed, ``default_rng(seed)``."""
    rngs = [np.random.default_rng(int(s)) for s in seeds]
    lr, ex = settings["learner"], settings["exploration"]
    scale = policy.noise_scale(ex)
    if algorithm in ("cpi2", "pi2"):
        return PI2(
            policy,
            theta0,
            scale,
            ex["decay"],
            rngs,
            lr["n_rollouts"],
            lr["n_reuse"],
            lr["h_lambda"],
        )
    if algorithm == "power":
        return PoWER(
            policy,
            theta0,
            scale,
            ex["decay"],
            rngs,
            lr["n_reuse"],
            lr["power_decay"],
            max(lr["n_rollouts"] - lr["n_reuse"] - 1, 1),
        )
    raise ValueError(f"unknown algorithm {algorithm!r}")
