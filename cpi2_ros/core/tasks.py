r"""Tasks: per-step cost (PI² family), per-step reward (PoWER) and the success test.

A task reads a :class:`~cpi2_ros.core.engine.Trajectory` (positions ``x`` (B, N+1, D), commands
``a`` (B, N, D), applied stiffness ``K`` (B, N, D, D)), whether it came from the engine or was
rebuilt from recorded ROS messages.  All coordinates come from the settings, points of
:math:`D` numbers and :math:`D \times D` set points.
"""

from __future__ import annotations

from typing import Mapping

import numpy as np

from . import fused
from .dynamics import across_basis


def _norms(d: np.ndarray) -> np.ndarray:
    """``np.linalg.norm(d, axis=-1)``: its operations (so its bits), without its checks."""
    return np.sqrt(np.add.reduce(d * d, axis=-1))


def _squares(a: np.ndarray) -> np.ndarray:
    r""":math:`\sum_d a_d^2` over the last axis: ``np.einsum("...d,...d->...", a, a)``.

    In the plane as :math:`a_0^2 + a_1^2` directly, the two rounded squares and their rounded sum
    that the einsum adds (its lanes hold one square each), without its per-element loop calls
    (squared in one contiguous pass: strided passes over large batches cost more than they save).
    """
    if a.shape[-1] == 2:
        sq = a * a
        return sq[..., 0] + sq[..., 1]
    return np.einsum("...d,...d->...", a, a)


class Task:
    r"""Base class: via times on the step grid, the quadratic control cost and the terminal cost.

    :math:`r_t = q_t + \frac12 \ddot x_{t,d}^T R\,\ddot x_{t,d}` with :math:`R = rI`; the Dirac
    deltas of the paper become the steps :math:`i = t_v/\Delta t`.  The terminal cost of eq. (4),
    :math:`\phi_{t_N} = w_g\|g - x_{t_N}\|^2` on the final state (``task.goal_weight``, goal
    ``demo.goal``), is added to the last step's cost; the paper's tasks have none (:math:`w_g =
    0`).
    """

    name = "task"

    def __init__(self, settings: Mapping):
        t, dt = settings["task"], settings["plant"]["dt"]
        self.via_times = np.asarray(t["via_times"], float)
        self.via_steps = np.rint(self.via_times / dt).astype(int)
        # distinct via steps take their costs by a plain indexed add, coinciding ones by add.at
        self._distinct_via = np.unique(self.via_steps).size == self.via_steps.size
        self.control_weight = float(t["control_weight"])
        self.power_lambda = float(settings["learner"]["power_lambda"])
        self.goal = np.asarray(settings["demo"]["goal"], float)
        self.goal_weight = float(t["goal_weight"])
        # the Trajectory fields the task reads: positions and commands; the last reference for a
        # goal
        self.fields = frozenset({"x", "a"} | ({"x_ref"} if self.goal_weight else set()))

    def goal_error(self, traj) -> np.ndarray:
        r""":math:`\|g - x_{t_N}\|` [m], the distance of the final state from the goal, (B,)."""
        return _norms(traj.x[:, -1] - self.goal)

    def terminal_cost(self, traj) -> np.ndarray:
        r""":math:`\phi_{t_N} = w_g(\|g - x_{t_N}\|^2 + \|g - x_{t_{N-1},d}\|^2)`, shape (B,).

        The second term is on the last reference: held with the last stiffness, it is where the
        mass comes to rest, so the motion ends *at* the goal rather than passing through it.
        """
        d = traj.x[:, -1] - self.goal
        dr = traj.x_ref[:, -1] - self.goal
        return self.goal_weight * (_squares(d) + _squares(dr))

    def errors(self, traj) -> np.ndarray:  # pragma: no cover - overridden
        """Per-via error (B, V): distance [m] or Frobenius norm [N/m]."""
        raise NotImplementedError

    def state_costs(self, traj) -> np.ndarray:  # pragma: no cover - overridden
        """:math:`q_t` at the via steps, (B, V)."""
        raise NotImplementedError

    def step_costs(self, traj) -> np.ndarray:
        """:math:`r_t` for every step, shape (B, N)."""
        a = traj.a
        r = 0.5 * self.control_weight * _squares(a)
        self._add_at_via(r, self.state_costs(traj))
        if self.goal_weight:
            r[:, -1] += self.terminal_cost(traj)
        return r

    def step_rewards(self, traj) -> np.ndarray:
        r"""PoWER's reward :math:`\tilde r_t = \sum_v \delta(t - t_v) \exp(-q_v/\lambda)`, (B, N).

        With a terminal cost, :math:`\exp(-\phi_{t_N}/\lambda)` is added at the last step.
        """
        r = np.zeros(traj.a.shape[:2])
        self._add_at_via(r, np.exp(-self.state_costs(traj) / self.power_lambda))
        if self.goal_weight:
            r[:, -1] += np.exp(-self.terminal_cost(traj) / self.power_lambda)
        return r

    def _add_at_via(self, r: np.ndarray, values: np.ndarray) -> None:
        """Add per-via ``values`` (B, V) to the per-step ``r`` (B, N) at the via steps."""
        if self._distinct_via:
            r[:, self.via_steps] += values
        else:
            np.add.at(r, (slice(None), self.via_steps), values)

    def total_cost(self, traj) -> np.ndarray:
        r""":math:`\sum_t r_t`, the cost reported as the noiseless cost, shape (B,)."""
        return self.step_costs(traj).sum(axis=-1)

    def success(self, traj) -> np.ndarray:
        """Whether each rollout achieves the task, (B,)."""
        return self.succeeded(self.errors(traj))

    def succeeded(self, errors: np.ndarray) -> np.ndarray:
        """:meth:`success` from the :meth:`errors` already computed.

        Every error within the tolerance.
        """
        return (errors <= self.tolerance).all(axis=-1)

    def evaluate(
        self, traj, costs: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """:meth:`total_cost`, :meth:`success`, :meth:`errors` and :meth:`goal_error` at once.

        ``costs``: the :meth:`step_costs` of ``traj`` when they are already at hand.
        """
        errors = self.errors(traj)
        total = self.total_cost(traj) if costs is None else costs.sum(axis=-1)
        return total, self.succeeded(errors), errors, self.goal_error(traj)


class ViaPoints(Task):
    r"""Pass :math:`p_v \in R^D` at :math:`t_v`: :math:`q = w\|p_v - x_{t_v}\|^2`.

    Success within ``tolerance``.
    """

    name = "via-points"

    def __init__(self, settings):
        super().__init__(settings)
        t = settings["task"]
        self.points = np.asarray(t["via_points"], float)
        self.weight, self.tolerance = float(t["weight"]), float(t["tolerance"])

    def errors(self, traj):
        found = fused.via_costs(self, traj.x, None)
        if found is not None:  # in the plane sqrt(d0^2 + d1^2), _norms' operations
            return np.sqrt(found[1])
        return _norms(traj.x[:, self.via_steps] - self.points)

    def state_costs(self, traj):
        found = fused.via_costs(self, traj.x, None)
        if found is not None:
            return self.weight * found[1]
        d = traj.x[:, self.via_steps] - self.points
        return self.weight * _squares(d)

    def _fused_step_costs(self, traj, with_costs: bool):
        """Return (step costs with the terminal cost, or None; squared distances), or None.

        One compiled pass in the plane (:func:`~cpi2_ros.core.fused.via_costs`); None where it
        does not apply (a subclass, another D), for the numpy code.
        """
        a = traj.a if with_costs else None
        found = fused.via_costs(self, traj.x, a) if type(self) is ViaPoints else None
        if found is None:
            return None
        r, sq = found
        if with_costs and self.goal_weight:
            r[:, -1] += self.terminal_cost(traj)
        return (r if with_costs else None), sq

    def step_costs(self, traj):
        found = self._fused_step_costs(traj, True)
        return super().step_costs(traj) if found is None else found[0]

    def evaluate(self, traj, costs=None):
        """:meth:`Task.evaluate`; in the plane the costs and errors of one compiled pass."""
        found = self._fused_step_costs(traj, costs is None)
        if found is None:
            return super().evaluate(traj, costs)
        r, sq = found
        costs = r if costs is None else costs
        errors = np.sqrt(sq)
        return costs.sum(axis=-1), self.succeeded(errors), errors, self.goal_error(traj)


class ViaPointsBoolean(ViaPoints):
    r"""Via-points with a cost built only from boolean success tests.

    :math:`q_v = w \sum_\ell [\|p_v - x_{t_v}\| > \rho_\ell]` over the radii
    ``task.boolean_levels``: piecewise constant, with no gradient anywhere.  A single boolean
    (one radius) gives no learning signal from a demonstration that misses every via-point, so
    the cost counts failed tests over halving radii.  Success is the ordinary ``tolerance`` test.
    """

    name = "via-points-boolean"

    def __init__(self, settings):
        super().__init__(settings)
        self.levels = np.asarray(settings["task"]["boolean_levels"], float)

    def state_costs(self, traj):
        return self.weight * (self.errors(traj)[..., None] > self.levels).sum(axis=-1)


class ViaGains(Task):
    r"""Reach :math:`K_v \in R^{D \times D}` at :math:`t_v`: :math:`q = w\|K_v - K_{t_v}\|_F^2`.

    Success within ``gain_tolerance``.
    """

    name = "via-gains"

    def __init__(self, settings):
        super().__init__(settings)
        t = settings["task"]
        self.gains = np.asarray(t["via_gains"], float)
        self.weight, self.tolerance = float(t["gain_weight"]), float(t["gain_tolerance"])
        self.fields = self.fields | {"K"}

    def errors(self, traj):
        return np.linalg.norm(traj.K[:, self.via_steps] - self.gains, axis=(-2, -1))

    def state_costs(self, traj):
        return self.weight * self.errors(traj) ** 2


class Coupling(Task):
    r"""Move along a slanted corridor, cheaply: a task where the coupling term of :math:`K_t` pays.

    With the corridor's start :math:`c`, an orthonormal basis :math:`n_1..n_{D-1}` of the
    directions across it (in the plane its unit normal :math:`n = (-e_2, e_1)`), the squared
    across-distance :math:`y_{t_i}^2 = \sum_k (n_k^T(x_{t_{i+1}} - c))^2` of the state each
    command leads to, the same :math:`y_{t_i,d}^2` of the reference :math:`x_{t_i,d}`, and the
    goal :math:`g` (``demo.goal``),

    .. math::
        r_{t_i} = w_c\,(y_{t_i}^2 + y_{t_i,d}^2) + w_K\,\mathrm{tr}\,K_{t_i}
                  + \tfrac12\ddot x_{t_i,d}^T R\,\ddot x_{t_i,d},\qquad
        \phi_{t_N} = w_g\|g - x_{t_N}\|^2

    (``task.corridor_weight``, ``task.stiffness_weight``, ``task.control_weight``,
    ``task.goal_weight``).  Deviation *along* the corridor costs nothing, stiffness costs in every
    direction.  Success: :math:`\max_i |y_{t_i}| \le` ``task.corridor_tolerance`` and
    :math:`\|g - x_{t_N}\| \le` ``task.goal_tolerance``.  PoWER's reward is
    :math:`\tilde r_t = \exp(-r_t/\lambda)` at every step (the terminal cost in the last one).
    """

    name = "coupling"

    def __init__(self, settings):
        super().__init__(settings)
        t = settings["task"]
        c, end = np.asarray(t["corridor"], float)
        e = (end - c) / np.linalg.norm(end - c)
        self.corridor_start, self.across_basis = c, across_basis(e)
        self.corridor_weight, self.stiffness_weight = (
            float(t["corridor_weight"]),
            float(t["stiffness_weight"]),
        )
        self.fields = self.fields | {"K", "x_ref"}
        self.tolerance, self.goal_tolerance = (
            float(t["corridor_tolerance"]),
            float(t["goal_tolerance"]),
        )

    def _across_squared(self, x: np.ndarray) -> np.ndarray:
        r""":math:`\sum_k (n_k^T(x - c))^2` for positions (..., D), summed in :math:`k` order."""
        r = x - self.corridor_start
        y2 = np.zeros(x.shape[:-1])
        for k, n in enumerate(self.across_basis):
            y = r @ n
            y2 = y * y if k == 0 else y2 + y * y
        return y2

    def across(self, traj) -> np.ndarray:
        """:math:`y_{t_i}`, the distance across the corridor after each command, (B, N).

        Signed (along :math:`n`) in the plane.
        """
        if len(self.across_basis) == 1:
            return (traj.x[:, 1:] - self.corridor_start) @ self.across_basis[0]
        return np.sqrt(self._across_squared(traj.x[:, 1:]))

    def errors(self, traj):
        """Per rollout: the largest across-distance [m] and the goal error [m], (B, 2)."""
        return np.stack([np.abs(self.across(traj)).max(axis=-1), self.goal_error(traj)], -1)

    def step_costs(self, traj):
        a, K = traj.a, traj.K
        trace = K[..., 0, 0]
        for d in range(1, K.shape[-1]):
            trace = trace + K[..., d, d]
        r = (
            self.corridor_weight
            * (self._across_squared(traj.x[:, 1:]) + self._across_squared(traj.x_ref))
            + self.stiffness_weight * trace
            + 0.5 * self.control_weight * _squares(a)
        )
        r[:, -1] += self.terminal_cost(traj)
        return r

    def step_rewards(self, traj):
        return np.exp(-self.step_costs(traj) / self.power_lambda)

    def succeeded(self, errors):
        return (errors[:, 0] <= self.tolerance) & (errors[:, 1] <= self.goal_tolerance)


TASK_CLASSES = {c.name: c for c in (ViaPoints, ViaPointsBoolean, ViaGains, Coupling)}


def make_task(settings: Mapping) -> Task:
    """Return the task named ``settings['task']['name']``."""
    return TASK_CLASSES[settings["task"]["name"]](settings)
