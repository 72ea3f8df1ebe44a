"""Publishers that know, without asking the graph every step, whether anyone subscribes."""

from __future__ import annotations

from rclpy.node import Node
from rclpy.qos import QoSProfile


class Watch:
    """Whether a publisher has subscribers, kept up to date by its *matched* events.

    The per-step path reads :attr:`on` (a plain attribute) instead of querying the graph with
    ``get_subscription_count()`` every step.  On an rclpy without matched events a timer of
    ``poll_s`` refreshes it from that query.
    """

    def __init__(self):
        self.count = 0
        self.on = False
        self.pub = None
        self.polled = False

    def on_matched(self, info) -> None:
        self.count = info.current_count
        self.on = self.count > 0

    def poll(self) -> None:
        self.count = self.pub.get_subscription_count()
        self.on = self.count > 0

    def active(self) -> bool:
        if self.polled:
            self.poll()
        return self.on


def watched_publisher(node: Node, msg_type, topic: str, qos: QoSProfile, poll_s: float = 0.2):
    """Return ``(publisher, Watch)``: a publisher whose subscriber count matched events track."""
    from rclpy.event_handler import PublisherEventCallbacks

    watch = Watch()
    try:
        watch.pub = node.create_publisher(
            msg_type, topic, qos, event_callbacks=PublisherEventCallbacks(matched=watch.on_matched)
        )
    except Exception:  # noqa: BLE001 - pragma: no cover - an rclpy or rmw without matched events
        watch.pub, watch.polled = node.create_publisher(msg_type, topic, qos), True
        node.create_timer(poll_s, watch.poll)
    return watch.pub, watch
