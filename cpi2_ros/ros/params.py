"""Node parameters: declared with descriptors and ranges, and checked; D and its keyword."""

from __future__ import annotations

import inspect
from typing import Any, Callable

from rcl_interfaces.msg import (
    FloatingPointRange,
    IntegerRange,
    ParameterDescriptor,
)
from rclpy.node import Node

from .qos import STEP_RELIABILITIES


class StartupError(RuntimeError):
    """A node cannot start; the message says why."""


def declare(
    node: Node,
    name: str,
    default: Any,
    description: str,
    *,
    low: float | None = None,
    high: float | None = None,
    read_only: bool = False,
) -> Any:
    """Declare a parameter with a descriptor (and a range, enforced by rclpy on every set)."""
    d = ParameterDescriptor(description=description, read_only=read_only)
    if low is not None or high is not None:
        if isinstance(default, bool):
            raise TypeError("a bool parameter takes no range")
        if isinstance(default, int):
            d.integer_range = [IntegerRange(from_value=int(low), to_value=int(high), step=0)]
        else:
            d.floating_point_range = [
                FloatingPointRange(from_value=float(low), to_value=float(high), step=0.0)
            ]
    return node.declare_parameter(name, default, d).value


def declare_table(node: Node, table, read_only: bool = False) -> dict:
    """Declare every ``(name, default, description, low, high)`` row; return name -> value."""
    return {
        name: declare(node, name, default, doc, low=low, high=high, read_only=read_only)
        for name, default, doc, low, high in table
    }


def declare_run_token(node: Node, what: str) -> int:
    """Declare the read-only ``run_token``: the node obeys only ``what`` carrying it (0: any)."""
    return declare(
        node,
        "run_token",
        0,
        f"accept only {what} carrying this token (0: any); cpi2 run sets one per run",
        low=0,
        high=2**48,
        read_only=True,
    )


def declare_step_reliability(node: Node) -> str:
    """Declare the ``step_reliability`` of a node that publishes per-step topics (checked)."""
    value = declare(
        node,
        "step_reliability",
        "best_effort",
        "QoS reliability of the per-step topics this node "
        f"publishes: {' or '.join(STEP_RELIABILITIES)} (a learner recording them needs reliable)",
        read_only=True,
    )
    if value not in STEP_RELIABILITIES:
        raise StartupError(
            f"parameter 'step_reliability' must be one of {', '.join(STEP_RELIABILITIES)}, "
            f"got {value!r}"
        )
    return value


def declare_n_dof(node: Node) -> int:
    """Declare the read-only ``n_dof``, :math:`D` (the launcher's: the length of the settings' x0).

    At most 3: a command is a geometry_msgs/AccelStamped.
    """
    return declare(
        node,
        "n_dof",
        2,
        "D, the dimension of positions, commands and policies",
        low=1,
        high=3,
        read_only=True,
    )


def dof_keywords(D: int, *helpers: Callable) -> dict:
    """Return the ``n_dof`` keyword for message helpers that cannot infer :math:`D` (D = 2: {}).

    Raises :class:`StartupError` if one of ``helpers`` takes no ``n_dof`` (carries the plane only).
    """
    if D == 2:
        return {}
    for h in helpers:
        if "n_dof" not in inspect.signature(h).parameters:
            raise StartupError(f"n_dof = {D}: msg_helpers' {h.__name__} carries D = 2 only")
    return {"n_dof": D}
