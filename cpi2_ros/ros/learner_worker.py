"""The learner's end of one simulator + controller pair: its topics, and its recorded steps.

:class:`Worker` holds the publishers (policy, start), the ``rollout/done`` subscription and,
for each recorded per-step topic, a subscription whose callback keeps the raw bytes of the
current rollout's messages.  All are ordinary subscriptions spun by the executor.
:class:`RecordedSteps` turns those bytes into the rollout's per-step records for the bag,
each step's message checked against the report (the pairing is
:func:`cpi2_ros.graph.verifier.match_steps`).
"""

from __future__ import annotations

import functools
import time


from geometry_msgs.msg import AccelStamped, PointStamped
from rclpy.qos import ReliabilityPolicy
from rosgraph_msgs.msg import Clock
from std_msgs.msg import Float64MultiArray, UInt64MultiArray


from ..graph.protocol import (
    CLOCK,
    COMMAND,
    DESIRED,
    POLICY,
    ROLLOUT_DONE,
    ROLLOUT_START,
    STATE,
    STIFFNESS,
)
from ..graph.run_files import PER_STEP
from .qos import EVENT_QOS, POLICY_QOS, RECORD_QOS
from .trust import TrustedPublishers
from .watch import bytes_publisher

TOPICS = (
    ("state", STATE),
    ("command", COMMAND),
    ("stiffness", STIFFNESS),
    ("desired", DESIRED),
    ("policy", POLICY),
    ("start", ROLLOUT_START),
    ("done", ROLLOUT_DONE),
)
TYPES = {
    "state": Float64MultiArray,
    "command": AccelStamped,
    "stiffness": Float64MultiArray,
    "desired": PointStamped,
}
#: How long a worker found ready is taken to stay so before the graph is asked again [s].  Its
#: peers leaving shows within that (a crashed one takes DDS longer to notice); the stall timeout
#: re-runs what went out meanwhile, as it does for a rollout sent just before a peer left.
READY_RECHECK_S = 0.25
OWNER = {
    "state": "simulator",
    "done": "simulator",
    "command": "impedance_controller",
    "stiffness": "impedance_controller",
    "desired": "impedance_controller",
}


class Worker:
    """Topics and raw recordings of the worker in namespace ``ns`` (index ``index``)."""

    def __init__(self, learner, index: int, ns: str):
        node = self.node = learner
        self.index, self.ns = index, ns.rstrip("/")
        # One worker publishes the global /clock; several each publish their own (ns)/clock.
        many = len(node.p.workers) > 1
        clock_topic = node.p.clock_topic or (self.ns + "/clock" if self.ns and many else CLOCK)
        p = (self.ns + "/") if self.ns else ""
        self.topics = {k: node.resolve_topic_name(p + t) for k, t in TOPICS}
        self.recorded = [k for k in PER_STEP if k in node.p.record and k != "clock"]
        self.trust = {
            k: TrustedPublishers(node, self.topics[k], n, self.ns or "/")
            for k, n in OWNER.items()
            if k in (*self.recorded, "done")
        }
        # the learner publishes serialized bytes only: straight to the handle (watch.py)
        pub = functools.partial(bytes_publisher, node)
        self.pub_policy = pub(Float64MultiArray, self.topics["policy"], POLICY_QOS)
        self.pub_start = pub(UInt64MultiArray, self.topics["start"], EVENT_QOS)
        self.raw: dict[str, list[bytes]] = {k: [] for k in self.recorded}
        self.subs = [
            node.create_subscription(
                TYPES[k], self.topics[k], self._recorder(k), RECORD_QOS, raw=True
            )
            for k in self.recorded
        ]
        self.sub_done = node.create_subscription(
            Float64MultiArray, self.topics["done"], self._on_done(), EVENT_QOS, raw=True
        )
        self.clock_topic = node.resolve_topic_name(clock_topic)
        self.clock_raw: list[bytes] = []  # kept across rollouts: a clock may arrive after its done
        if "clock" in node.p.record:
            self.subs.append(
                node.create_subscription(
                    Clock, self.clock_topic, self.clock_raw.append, RECORD_QOS, raw=True
                )
            )
        self.warned_offers: set[str] = set()  # see explain_unmatched
        self.met = False  # this worker's own simulator and controller were seen on its topics
        self.prev_clock_end = -1  # end stamp of the previous rollout: its last clock may be late
        self._ready_until = -1.0  # time.monotonic() until which ready() holds without asking

    def _recorder(self, key: str):
        raw, trust, node = self.raw[key], self.trust[key], self.node

        def record(data: bytes) -> None:
            job = node.sched.current(self.index)
            if job is not None:
                raw.append(data)
                node.sched.touch(self.index, time.monotonic())  # the rollout is alive
                if "report" in job.data and self.complete(node.n_steps):
                    node.complete(job)

        def record_trusted(data: bytes, info) -> None:
            if trust.accepts(info):
                record(data)
            elif node.sched.current(self.index) is not None:
                node.diag.reject(
                    "untrusted_publisher",
                    f"{self.topics[key]} from a node this learner did not start",
                )

        return record_trusted if node.p.trust_peers else record

    def _on_done(self):
        trust, node = self.trust["done"], self.node

        def on_done_trusted(data: bytes, info) -> None:
            if trust.accepts(info):
                node.on_done(self, data)
            else:
                node.diag.reject(
                    "untrusted_publisher",
                    f"{self.topics['done']} from a node this learner did not start",
                )

        return on_done_trusted if node.p.trust_peers else functools.partial(node.on_done, self)

    def complete(self, n_steps: int) -> bool:
        """Tell whether every recorded topic holds ``n_steps`` or more messages of this rollout."""
        return all(len(v) >= n_steps for v in self.raw.values())

    def clear(self) -> None:
        """Forget the recorded messages (a new attempt starts)."""
        for v in self.raw.values():
            v.clear()

    def ready(self) -> bool:
        """Tell whether the worker's own simulator and controller are matched on every topic.

        Once they are, the graph is asked again only after ``READY_RECHECK_S``: each question
        costs a few calls into the middleware, and the scheduler asks before every send.
        """
        now = time.monotonic()
        if now < self._ready_until:
            return True
        ok = self._matched()
        self._ready_until = now + READY_RECHECK_S if ok else -1.0
        return ok

    def _matched(self) -> bool:
        """Ask the graph what :meth:`ready` tells."""
        if not (
            self.pub_policy.get_subscription_count() > 0
            and self.pub_start.get_subscription_count() > 0
            and self.sub_done.get_publisher_count() > 0
        ):
            return False
        if not all(s.get_publisher_count() > 0 for s in self.subs):
            self.explain_unmatched()
            return False
        if not self.met:
            # Matched endpoints can be anyone's (a monitor, a fuzzer, a recorder): before the first
            # rollout the graph must show this worker's own simulator and controller on them.
            self.met = self._own_nodes_seen()
            if not self.met:
                return False
        if not self.node.p.trust_peers:
            return True
        for t in self.trust.values():  # the graph must also know whose each publisher is
            t.refresh()
        return all(t._gids for t in self.trust.values())

    def _own_nodes_seen(self) -> bool:
        ns, n = self.ns or "/", self.node

        def has(infos, name: str) -> bool:
            return any(
                i.node_name == name and (i.node_namespace.rstrip("/") or "/") == ns for i in infos
            )

        return (
            has(n.get_subscriptions_info_by_topic(self.topics["policy"]), "impedance_controller")
            and has(n.get_subscriptions_info_by_topic(self.topics["start"]), "simulator")
            and has(n.get_publishers_info_by_topic(self.topics["done"]), "simulator")
        )

    def explain_unmatched(self) -> None:
        """Say once what to set when a recorded per-step topic is published best effort.

        Recording needs every step, so its subscriptions are reliable and never match a
        per-step publisher that offers best effort (the workers' default).
        """
        for key in self.recorded:
            topic = self.topics[key]
            lossy = sorted(
                {
                    i.node_name
                    for i in self.node.get_publishers_info_by_topic(topic)
                    if i.qos_profile.reliability != ReliabilityPolicy.RELIABLE
                }
            )
            if lossy and topic not in self.warned_offers:
                self.warned_offers.add(topic)
                self.node.get_logger().error(
                    f"{topic} is published best effort (by {', '.join(lossy)}); recording it "
                    "needs every step: start that worker's simulator and controller with "
                    "-p step_reliability:=reliable (cpi2 run --record does)"
                )
