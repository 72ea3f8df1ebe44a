"""The per-step publishers: bytes without rclpy's per-call checks, and who subscribes.

A :class:`BytesPublisher` sends serialized messages straight to rclpy's publisher handle; a
watched publisher knows, without asking the graph every step, whether anyone subscribes.
"""

from __future__ import annotations

from rclpy.node import Node
from rclpy.publisher import Publisher
from rclpy.qos import QoSProfile


class BytesPublisher(Publisher):
    """A :class:`~rclpy.publisher.Publisher` whose serialized messages go straight out.

    ``Publisher.publish`` enters the handle's context and tests the message against the
    message type (an ``isinstance`` through the message's metaclass) on every call, which costs
    about as much CPU as the publish itself here.  Bytes (what the per-step codecs pack) go to
    the handle's ``publish_raw`` directly: on a destroyed publisher it raises ``RCLError`` where
    the context would raise ``InvalidHandle``.  Anything else takes ``Publisher.publish``.
    """

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self._publish_raw = self.handle.publish_raw

    def publish(self, msg) -> None:
        if msg.__class__ is bytes:
            self._publish_raw(msg)
        else:
            super().publish(msg)


def bytes_publisher(node: Node, msg_type, topic: str, qos: QoSProfile, **kwargs) -> Publisher:
    """Return ``node.create_publisher(...)`` of a :class:`BytesPublisher`."""
    return node.create_publisher(msg_type, topic, qos, publisher_class=BytesPublisher, **kwargs)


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
    """Return ``(publisher, Watch)``: a :class:`BytesPublisher` and what its matched events say."""
    from rclpy.event_handler import PublisherEventCallbacks

    watch = Watch()
    try:
        watch.pub = bytes_publisher(
            node,
            msg_type,
            topic,
            qos,
            event_callbacks=PublisherEventCallbacks(matched=watch.on_matched),
        )
    except Exception:  # noqa: BLE001 - pragma: no cover - an rclpy or rmw without matched events
        watch.pub, watch.polled = bytes_publisher(node, msg_type, topic, qos), True
        node.create_timer(poll_s, watch.poll)
    return watch.pub, watch
