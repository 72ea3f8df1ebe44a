"""The plant's node parameters, declared alike by the simulator and the engine worker.

Both stand for the same plant under the same names, defaults, ranges and descriptions: the point
mass, its start state, the bounds it enforces, its clock topic and the force field ``field_*``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from rclpy.node import Node

from ..core.dynamics import ForceField, PointMass
from ..core.validation import Bounds
from ..graph.protocol import CLOCK
from .params import StartupError, declare, declare_table

# The force field's parameters: name (field_<name>), default (no force), description
FIELD_PARAMETERS = (
    ("start", [0.0, 0.0], "the axis runs from here [m]"),
    ("end", [1.0, 1.0], "towards here [m]"),
    ("divergence", 0.0, "outward force per metre off the axis [N/m]"),
    ("width", 0.05, "ridge width [m]"),
    ("push", [0.0, 0.0], "force along the axis, then across it (1 or D numbers) [N]"),
    ("stretch", [0.0, 0.0], "along-distance from start where the field acts, [on, off) [m]"),
)
# name, default, description, range
PLANT_PARAMETERS = (
    ("mass", 1.0, "point mass m [kg]", 1e-6, 1e6),
    ("damping", 1.0, "viscous damping d [N s/m]", 0.0, 1e6),
    ("dt", 0.002, "integration step [s]; the sim-time increment", 1e-6, 1.0),
)
BOUND_PARAMETERS = (
    ("max_position", 100.0, "abort beyond |x| [m]", 0.0, 1e9),
    ("max_velocity", 1000.0, "abort beyond |v| [m/s]", 0.0, 1e9),
    ("max_acceleration", 1.0e5, "refuse commands beyond |a| [m/s^2]", 0.0, 1e12),
    ("max_steps", 1_000_000, "longest accepted rollout", 1, 10**9),
)


@dataclass
class PlantParameters:
    """The declared values: the plant's, the start state, the bounds, the clock topic."""

    mass: float
    damping: float
    dt: float
    x0: list
    v0: list
    bounds: Bounds
    clock_topic: str
    field: ForceField | None

    def plant(self) -> PointMass:
        return PointMass(self.mass, self.damping, self.dt, self.field)


def start_problem(name: str, value, D: int) -> str:
    """Why ``value`` is no start position / velocity in D dimensions ('' if it is one)."""
    try:
        if len(value) == D and np.all(np.isfinite(np.asarray(value, float))):
            return ""
    except (TypeError, ValueError):
        pass
    return f"parameter '{name}' must hold D = {D} finite numbers, got {value!r}"


def declare_plant(node: Node, D: int, read_only: bool = False) -> PlantParameters:
    """Declare the plant's parameters in D dimensions; :class:`StartupError` for a bad one.

    ``read_only`` covers the plant and the start state, for a node that applies no change.
    """
    mass, damping, dt = declare_table(node, PLANT_PARAMETERS, read_only).values()
    x0 = declare(
        node, "x0", [0.0] * D, "start position [m] (D numbers), every rollout", read_only=read_only
    )
    v0 = declare(node, "v0", [0.0] * D, "start velocity [m/s] (D numbers)", read_only=read_only)
    for name, value in (("x0", x0), ("v0", v0)):
        if start_problem(name, value, D):
            raise StartupError(start_problem(name, value, D))
    bounds = Bounds(**declare_table(node, BOUND_PARAMETERS))
    clock_topic = declare(
        node, "clock_topic", CLOCK, "where sim time goes ('/clock')", read_only=True
    )
    return PlantParameters(mass, damping, dt, x0, v0, bounds, clock_topic, declare_field(node, D))


def declare_field(node: Node, D: int) -> ForceField | None:
    """Declare the read-only force field ``field_*`` (settings ``plant.field``); checked."""
    field = {
        key: declare(
            node,
            f"field_{key}",
            default,
            f"force field (settings plant.field.{key}): {doc}",
            read_only=True,
        )
        for key, default, doc in FIELD_PARAMETERS
    }
    for key, value in field.items():
        if not np.all(np.isfinite(value)) or (key == "stretch" and len(value) != 2):
            raise StartupError(f"parameter 'field_{key}' must hold finite numbers: {value}")
    if len(field["push"]) not in (2, D + 1):
        raise StartupError(f"parameter 'field_push' must hold 2 or D + 1 = {D + 1} numbers")
    try:
        ff = ForceField.from_settings(field)
    except ValueError as exc:
        raise StartupError(f"parameters 'field_*': {exc}") from None
    if ff is not None and ff.n_dof != D:
        raise StartupError(f"parameters 'field_start', 'field_end' must hold D = {D}")
    return ff
