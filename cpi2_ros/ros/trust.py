"""Accepting a topic's messages only from the expected node's publishers (by GID)."""

from __future__ import annotations

import time

from rclpy.node import Node


class TrustedPublishers:
    """Accept messages on a topic only from publishers of the expected node (name and namespace).

    The graph API maps endpoint GIDs to node names; :meth:`accepts` compares a message's
    ``publisher_gid`` with that set and re-reads the graph, at most every ``refresh_s``, when
    an unknown publisher shows up (a restarted peer, or an impostor).
    """

    def __init__(
        self, node: Node, topic: str, node_name: str, namespace: str, refresh_s: float = 0.5
    ):
        self._node, self._topic = node, node.resolve_topic_name(topic)
        self._name, self._ns = node_name, namespace.rstrip("/") or "/"
        self._gids: set[bytes] = set()
        self._refresh_s, self._last = refresh_s, -1e9
        self._clock = time.monotonic

    def refresh(self) -> None:
        self._last = self._clock()
        self._gids = {
            bytes(i.endpoint_gid)
            for i in self._node.get_publishers_info_by_topic(self._topic)
            if i.node_name == self._name and (i.node_namespace.rstrip("/") or "/") == self._ns
        }

    def accepts(self, info) -> bool:
        gid = info["publisher_gid"]["data"] if info and info.get("publisher_gid") else None
        if gid in self._gids:
            return True
        if self._clock() - self._last > self._refresh_s:
            self.refresh()
            return gid in self._gids
        return False
