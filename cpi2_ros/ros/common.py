"""What the three nodes share: topic names, QoS profiles, parameters, diagnostics, ``main()``."""

from __future__ import annotations

import json
import os
import sys
import threading
from contextlib import contextmanager
from typing import Any, Callable, Iterator, Sequence

import rclpy
from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor, SetParametersResult
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.task import Future
from std_msgs.msg import String

from .run_files import STEP_RELIABILITY_CHOICES

# Relative names, so that a namespace (/worker_3) makes a separate worker.
STATE, COMMAND, STIFFNESS, DESIRED = "state", "command", "stiffness", "desired"
POLICY, ROLLOUT_START, ROLLOUT_DONE = "policy", "rollout/start", "rollout/done"
DIAGNOSTICS = "diagnostics"
CLOCK = "/clock"
NOISELESS_COST, LEARNED_POLICY, ROLLOUT_COSTS = "learning/noiseless_cost", "learning/policy", "learning/costs"

# Per-step topics (state, command, stiffness, desired).  Lockstep keeps one message in flight and
# is its own acknowledgement: the simulator sends a state again when its command does not come
# (resend_s), and the controller answers a repeated state again.  So their publishers offer
# best effort by default; Fast DDS's reliable writer cost about 30 us of CPU per round trip
# here (a bare ping-pong: 8,200 against 14,100 round trips/s).  A learner that records
# per-step topics needs every step: `cpi2 run --record ...` then starts the workers with
# step_reliability:=reliable.  Subscriptions always take best effort, which matches either
# offer.  A keep-last history longer than a rollout lets a lagging reader lose no step.
STEP_RELIABILITIES = dict(zip(STEP_RELIABILITY_CHOICES, (ReliabilityPolicy.BEST_EFFORT, ReliabilityPolicy.RELIABLE)))


def step_qos(reliability: str = "best_effort") -> QoSProfile:
    """The per-step topics' QoS with ``reliability`` (a key of :data:`STEP_RELIABILITIES`)."""
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1000, reliability=STEP_RELIABILITIES[reliability],
                      durability=DurabilityPolicy.VOLATILE)


STEP_QOS = step_qos("best_effort")  # what per-step subscriptions ask for
RELIABLE_STEP_QOS = step_qos("reliable")
# Per-rollout events (start, done, diagnostics): rare, and each one matters.
EVENT_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=50, reliability=ReliabilityPolicy.RELIABLE,
                       durability=DurabilityPolicy.VOLATILE)
# A late-joining controller still gets the current rollout's policy.
LATCHED_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1, reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.TRANSIENT_LOCAL)
# The policy topic: a worker's current rollout and the next one, handed over while it runs.
POLICY_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=2, reliability=ReliabilityPolicy.RELIABLE,
                        durability=DurabilityPolicy.TRANSIENT_LOCAL)
# The controller's end of it: a reader's history is shared by every writer on the topic, and two
# deep, other publishers' messages (refused, but queued first) could push the learner's out.
POLICY_READER_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=64, reliability=ReliabilityPolicy.RELIABLE,
                               durability=DurabilityPolicy.TRANSIENT_LOCAL)
CLOCK_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1000, reliability=ReliabilityPolicy.RELIABLE,
                       durability=DurabilityPolicy.VOLATILE)

# rollout/done status codes
DONE_OK, DONE_INVALID_COMMAND, DONE_INVALID_STATE, DONE_ABORTED = 0, 1, 2, 3
DONE_STATUS = {DONE_OK: "ok", DONE_INVALID_COMMAND: "invalid command", DONE_INVALID_STATE: "invalid state",
               DONE_ABORTED: "aborted"}


def declare(node: Node, name: str, default: Any, description: str, *, low: float | None = None,
            high: float | None = None, read_only: bool = False) -> Any:
    """Declare a parameter with a descriptor (and a range, enforced by rclpy on every set)."""
    d = ParameterDescriptor(description=description, read_only=read_only)
    if low is not None or high is not None:
        if isinstance(default, bool):
            raise TypeError("a bool parameter takes no range")
        if isinstance(default, int):
            d.integer_range = [IntegerRange(from_value=int(low), to_value=int(high), step=0)]
        else:
            d.floating_point_range = [FloatingPointRange(from_value=float(low), to_value=float(high), step=0.0)]
    return node.declare_parameter(name, default, d).value


def declare_step_reliability(node: Node) -> str:
    """The ``step_reliability`` parameter of a node that publishes per-step topics (checked)."""
    value = declare(node, "step_reliability", "best_effort", "QoS reliability of the per-step topics this node "
                    f"publishes: {' or '.join(STEP_RELIABILITIES)} (a learner recording them needs reliable)",
                    read_only=True)
    if value not in STEP_RELIABILITIES:
        raise StartupError(f"parameter 'step_reliability' must be one of {', '.join(STEP_RELIABILITIES)}, "
                           f"got {value!r}")
    return value


def reject_changes_while(node: Node, busy: Callable[[], bool], names: Sequence[str]) -> None:
    """Refuse, with a reason, to change ``names`` while ``busy()`` (e.g. mid-rollout)."""

    def check(params):
        for p in params:
            if p.name in names and busy():
                return SetParametersResult(successful=False, reason=f"'{p.name}' cannot change during a rollout")
        return SetParametersResult(successful=True)

    node.add_on_set_parameters_callback(check)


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
        self._msg.data = json.dumps({"node": self.node.get_fully_qualified_name(), "category": category,
                                     "reason": reason, "counts": self.counts})
        self.pub.publish(self._msg)


def make_executor(kind: str = "events"):
    """The EventsExecutor (about 2x the round trips here) unless ``kind`` or ``CPI2_EXECUTOR`` is "single"."""
    if kind != "single" and os.environ.get("CPI2_EXECUTOR", "events") != "single":
        try:
            from rclpy.experimental import EventsExecutor

            return EventsExecutor()
        except ImportError:  # pragma: no cover - older rclpy
            pass
    return SingleThreadedExecutor()


def executor_name() -> str:
    return type(make_executor()).__name__ if rclpy.ok() else os.environ.get("CPI2_EXECUTOR", "events")


SPIN_SLICE_S = 0.05  # how long one executor call spins: the longest a node's exit_code waits to be seen
SHUTDOWN_TIMEOUT_S = 5.0  # a node process's ROS 2 shutdown takes 0.1 to 2 s here; see exit_if_stuck


@contextmanager
def exit_if_stuck(seconds: float | None, code: int, done: str) -> Iterator[None]:
    """End the process with ``code`` (``os._exit``) if the block takes longer than ``seconds``.

    For the ROS 2 shutdown of a process whose work is over: Fast DDS 3.2 can deadlock a
    participant's destruction against a discovery callback for a peer that leaves at that
    moment (seen here once in about 40 replays: ``rmw_fastrtps_shared_cpp::destroy_participant``
    polling in ``DomainParticipant::set_listener`` while a receive thread waits for a mutex in
    ``on_reader_discovery``).  ``done`` says in the warning what had been done.  None: wait.
    """
    if seconds is None:
        yield
        return

    def give_up() -> None:
        print(f"[WARN] the ROS 2 shutdown did not finish within {seconds:g} s (a Fast DDS participant can "
              f"deadlock while a peer leaves); {done}; exiting with status {code}", file=sys.stderr, flush=True)
        sys.stdout.flush()
        os._exit(code)

    timer = threading.Timer(seconds, give_up)
    timer.daemon = True
    timer.start()
    try:
        yield
    finally:
        timer.cancel()


def run_node(factory: Callable[[], Node], args: Sequence[str] | None = None) -> int:
    """Init rclpy, spin the node from ``factory`` and shut down cleanly on Ctrl-C or SIGTERM.

    A node that cannot start (for example a parameter out of its range) logs one line and
    exits with status 2 instead of a traceback.
    """
    return run_nodes((factory,), args)


def run_nodes(factories: Sequence[Callable[[], Node]], args: Sequence[str] | None = None,
              shutdown_timeout_s: float | None = SHUTDOWN_TIMEOUT_S) -> int:
    """:func:`run_node` for several nodes in one process: one context, one executor.

    This is manual composition (ros2/demos' ``manual_composition``): the nodes share a DDS
    participant, and Fast DDS hands a message from one to another inside the process.  The
    process ends when any node sets ``exit_code``, or on Ctrl-C / SIGTERM; a node that cannot
    start stops them all (status 2).  A shutdown that takes longer than ``shutdown_timeout_s``
    ends the process with the same status (:func:`exit_if_stuck`): it is meant for a node's
    own process (its ``main``), never one that has other work to do.
    """
    rclpy.init(args=args)
    nodes: list[Node] = []
    code = 0
    try:
        for factory in factories:
            nodes.append(factory())
        kinds = {k() if callable(k) else k for k in (getattr(n, "executor_kind", "events") for n in nodes)}
        executor = make_executor("single" if "single" in kinds else "events")
        for node in nodes:
            executor.add_node(node)
        # One call handles every event for up to SPIN_SLICE_S; between calls the nodes' exit codes
        # are read.  A spin_once per event cost the bare ping-pong about 10 us of CPU per side and
        # message (session 7, 5 paired rounds: 10,204 against 13,399 round trips/s).
        # (EventsExecutor.spin() busy-waits at 100% CPU and ignores signals here.)
        never = Future()
        while rclpy.ok() and all(getattr(n, "exit_code", None) is None for n in nodes):
            executor.spin_until_future_complete(never, timeout_sec=SPIN_SLICE_S)
        code = next((n.exit_code for n in nodes if getattr(n, "exit_code", None)), 0)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except StartupError as exc:
        print(f"[FATAL] {exc}", file=sys.stderr)
        code = 2
    except rclpy.exceptions.InvalidParameterValueException as exc:
        print(f"[FATAL] invalid parameter: {exc}", file=sys.stderr)
        code = 2
    finally:
        for node in nodes:  # files still being written finish first, however slow the disk: the
            # watchdog below is for the ROS 2 shutdown only
            try:
                getattr(node, "close_files", lambda: None)()
            except Exception as exc:  # noqa: BLE001 - reported with the status, the shutdown goes on
                print(f"[ERROR] {node.get_name()}: writing its files failed: {exc!r}", file=sys.stderr)
                code = code or 1
        with exit_if_stuck(shutdown_timeout_s, code, f"{', '.join(n.get_name() for n in nodes) or 'no node'} had stopped"):
            for node in reversed(nodes):
                node.destroy_node()
            rclpy.try_shutdown()
    return code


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
    """``(publisher, Watch)``: a publisher whose subscriber count is tracked by matched events."""
    from rclpy.event_handler import PublisherEventCallbacks

    watch = Watch()
    try:
        watch.pub = node.create_publisher(msg_type, topic, qos,
                                          event_callbacks=PublisherEventCallbacks(matched=watch.on_matched))
    except Exception:  # noqa: BLE001 - pragma: no cover - an rclpy or rmw without matched events
        watch.pub, watch.polled = node.create_publisher(msg_type, topic, qos), True
        node.create_timer(poll_s, watch.poll)
    return watch.pub, watch


class StartupError(RuntimeError):
    """A node cannot start; the message says why."""


class TrustedPublishers:
    """Accept messages on a topic only from publishers of the expected node (name and namespace).

    The graph API maps endpoint GIDs to node names; :meth:`accepts` compares a message's
    ``publisher_gid`` with that set and re-reads the graph, at most every ``refresh_s``, when
    an unknown publisher shows up (a restarted peer, or an impostor).
    """

    def __init__(self, node: Node, topic: str, node_name: str, namespace: str, refresh_s: float = 0.5):
        import time

        self._node, self._topic = node, node.resolve_topic_name(topic)
        self._name, self._ns = node_name, namespace.rstrip("/") or "/"
        self._gids: set[bytes] = set()
        self._refresh_s, self._last = refresh_s, -1e9
        self._clock = time.monotonic

    def refresh(self) -> None:
        self._last = self._clock()
        self._gids = {bytes(i.endpoint_gid) for i in self._node.get_publishers_info_by_topic(self._topic)
                      if i.node_name == self._name and (i.node_namespace.rstrip("/") or "/") == self._ns}

    def accepts(self, info) -> bool:
        gid = info["publisher_gid"]["data"] if info and info.get("publisher_gid") else None
        if gid in self._gids:
            return True
        if self._clock() - self._last > self._refresh_s:
            self.refresh()
            return gid in self._gids
        return False
