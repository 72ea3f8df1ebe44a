"""Tasks: per-step cost (PI² family), per-step reward (PoWER) and the success test.

A task reads a :class:`~cpi2_ros.core.engine.Trajectory` (positions ``x`` (B, N+1, 2), commands
``a`` (B, N, 2), applied stiffness ``K`` (B, N, 2, 2)), whether it came from the engine or was
rebuilt from recorded ROS messages.  All coordinates come from the settings.
"""

from __future__ import annotations

from typing import Mapping

import numpy as np


class Task:
    """Base class: via times on the step grid and the quadratic control cost.

    :math:`r_t = q_t + \\frac12 \\ddot x_{t,d}^T R\\,\\ddot x_{t,d}` with :math:`R = rI`; the Dirac
    deltas of the paper become the steps :math:`i = t_v/\\Delta t`.
    """

    name = "task"

    def __init__(self, settings: Mapping):
        t, dt = settings["task"], settings["plant"]["dt"]
        self.via_times = np.asarray(t["via_times"], float)
        self.via_steps = np.rint(self.via_times / dt).astype(int)
        self.control_weight = float(t["control_weight"])
        self.power_lambda = float(settings["learner"]["power_lambda"])

    def errors(self, traj) -> np.ndarray:  # pragma: no cover - overridden
        """Per-via error (B, V): distance [m] or Frobenius norm [N/m]."""
        raise NotImplementedError

    def state_costs(self, traj) -> np.ndarray:  # pragma: no cover - overridden
        """:math:`q_t` at the via steps, (B, V)."""
        raise NotImplementedError

    def step_costs(self, traj) -> np.ndarray:
        """:math:`r_t` for every step, shape (B, N)."""
        a = traj.a
        r = 0.5 * self.control_weight * np.einsum("bnd,bnd->bn", a, a)
        np.add.at(r, (slice(None), self.via_steps), self.state_costs(traj))  # via times may coincide
        return r

    def step_rewards(self, traj) -> np.ndarray:
        """PoWER's reward :math:`\\tilde r_t = \\sum_v \\delta(t - t_v) \\exp(-q_v/\\lambda)`, (B, N)."""
        r = np.zeros(traj.a.shape[:2])
        np.add.at(r, (slice(None), self.via_steps), np.exp(-self.state_costs(traj) / self.power_lambda))
        return r

    def total_cost(self, traj) -> np.ndarray:
        """:math:`\\sum_t r_t`, the cost reported as the noiseless cost, shape (B,)."""
        return self.step_costs(traj).sum(axis=-1)

    def success(self, traj) -> np.ndarray:  # pragma: no cover - overridden
        raise NotImplementedError


class ViaPoints(Task):
    """Pass :math:`p_v` at :math:`t_v`: :math:`q = w\\|p_v - x_{t_v}\\|^2`; success within ``tolerance``."""

    name = "via-points"

    def __init__(self, settings):
        super().__init__(settings)
        t = settings["task"]
        self.points = np.asarray(t["via_points"], float)
        self.weight, self.tolerance = float(t["weight"]), float(t["tolerance"])

    def errors(self, traj):
        return np.linalg.norm(traj.x[:, self.via_steps] - self.points, axis=-1)

    def state_costs(self, traj):
        d = traj.x[:, self.via_steps] - self.points
        return self.weight * np.einsum("bvd,bvd->bv", d, d)

    def success(self, traj):
        return np.all(self.errors(traj) <= self.tolerance, axis=-1)


class ViaPointsBoolean(ViaPoints):
    """Via-points with a cost built only from boolean success tests.

    :math:`q_v = w \\sum_\\ell [\\|p_v - x_{t_v}\\| > \\rho_\\ell]` over the radii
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
    """Reach :math:`K_v` at :math:`t_v`: :math:`q = w\\|K_v - K_{t_v}\\|_F^2`; success within ``gain_tolerance``."""

    name = "via-gains"

    def __init__(self, settings):
        super().__init__(settings)
        t = settings["task"]
        self.gains = np.asarray(t["via_gains"], float)
        self.weight, self.tolerance = float(t["gain_weight"]), float(t["gain_tolerance"])

    def errors(self, traj):
        return np.linalg.norm(traj.K[:, self.via_steps] - self.gains, axis=(-2, -1))

    def state_costs(self, traj):
        return self.weight * self.errors(traj) ** 2

    def success(self, traj):
        return np.all(self.errors(traj) <= self.tolerance, axis=-1)


TASK_CLASSES = {c.name: c for c in (ViaPoints, ViaPointsBoolean, ViaGains)}


def make_task(settings: Mapping) -> Task:
    """The task named ``settings['task']['name']``."""
    return TASK_CLASSES[settings["task"]["name"]](settings)
