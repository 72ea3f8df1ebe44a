"""A node's rejections of bad input: counted, logged sparingly, published on ``diagnostics``."""

from __future__ import annotations

import json
from typing import Any, Callable

from rclpy.node import Node
from std_msgs.msg import String

from msg_helpers import MessageError

from ..graph.protocol import DIAGNOSTICS
from .qos import EVENT_QOS


class Diagnostics:
    """Counts rejections by category; logs each category's first occurrence and every 100th.

    Publishes a JSON summary on ``diagnostics`` (std_msgs/String) at each rejection, so that
    ``ros2 topic echo diagnostics`` shows the counters.
    """

    def __init__(self, node: Node):
        self.node = node
        self.counts: dict[str, int] = {}
        self.pub = node.create_publisher(String, DIAGNOSTICS, EVENT_QOS)
        self._msg = String()

    def reject(self, category: str, reason: str) -> None:
        n = self.counts.get(category, 0) + 1
        self.counts[category] = n
        if n == 1 or n % 100 == 0:
            self.node.get_logger().warning(f"rejected ({category}, #{n}): {reason}")
        self._msg.data = json.dumps(
            {
                "node": self.node.get_fully_qualified_name(),
                "category": category,
                "reason": reason,
                "counts": self.counts,
            }
        )
        self.pub.publish(self._msg)

    def decoded(self, category: str, decode: Callable[[bytes], Any], data: bytes) -> Any:
        """Return ``decode(data)``, or None with its :class:`MessageError` counted as ``category``.

        For the per-rollout messages (starts, policies); the per-step paths decode inline.
        """
        try:
            return decode(data)
        except MessageError as exc:
            self.reject(category, str(exc))
            return None
