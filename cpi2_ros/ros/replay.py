"""``cpi2 replay BAG``: publish a bag's messages on their topics at their recorded times.

:func:`replay_bag` reads a bag (finished ``.mcap`` or recovered ``.mcap.partial``), creates
one publisher per recorded topic with the recorded type and the QoS the recorder saw offered
(the channel's ``offered_qos_profiles``), and publishes every message's recorded CDR bytes
unchanged (rclpy raw publishing, ``Publisher.publish(bytes)``) in log-time order, paced by the
log times divided by ``rate``.  The bag's ``/clock`` messages are replayed with the rest, so
nodes with ``use_sim_time`` follow the recorded simulation time.  A bag without a clock topic
(the learner's default recording: its log times are the sim-time stamps) gets a ``/clock`` at
each new log time instead, which is where the simulator published one.

The learner records each rollout's trajectory once, in its ``rollout/done`` report, rather than
per step.  For a bag without a namespace's ``state`` or ``command`` topic, the replay publishes
the reported states and commands on those topics at their sim times (``steps=True``), so
watching the replay looks like watching the run; with ``steps=False`` only what the bag holds
is published.

The replay node lives in its own rclpy context, so calling :func:`replay_bag` from a process
that already uses rclpy does not disturb it.  Ctrl-C (or SIGTERM) stops the replay between two
messages and shuts down cleanly.

Over 500 lines: the replay node, its pacing, the synthesized steps and the clean stop.
"""

from __future__ import annotations

import math
import os
import signal
import sys
import threading
import time
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

import yaml

from ..bags import bag_summary, message_class, read_raw
from ..bags.rosbag2 import DURATION_INFINITE
from ..graph.protocol import CLOCK, COMMAND, NS, ROLLOUT_DONE, STATE

__all__ = ['qos_from_offered', 'replay_bag']

# after every publisher has a subscriber, before the first message (see replay_bag's delay)
SETTLE_S = 0.5
CLOCK_TYPE = 'rosgraph_msgs/msg/Clock'

#: Return codes of :func:`replay_bag`.
OK, NOTHING, INTERRUPTED = 0, 1, 130


def _warn(text: str) -> None:
    print(f'[replay] warning: {text}', file=sys.stderr, flush=True)


def _duration(value):
    from rclpy.duration import Duration

    if not isinstance(value, dict):
        return None
    try:
        sec, nsec = int(value.get('sec', 0)), int(value.get('nsec', 0))
    except (TypeError, ValueError):
        return None
    if (sec, nsec) == DURATION_INFINITE or (sec == 0 and nsec == 0) or sec < 0 or nsec < 0:
        return None  # infinite / unset: keep rclpy's default
    return Duration(seconds=sec, nanoseconds=nsec)


def qos_from_offered(text: str):
    """Return an rclpy QoSProfile for replaying a topic, from its ``offered_qos_profiles`` YAML.

    Follows rosbag2's player: with several recorded publishers the offer is reliable only if
    all of them were, and transient-local only if all of them were; history and depth come
    from the first profile.  Unparseable or empty metadata gives rosbag2's default
    (keep_last 10, reliable, volatile) and a second return value saying why.

    Returns
    -------
    (rclpy.qos.QoSProfile, str or None)
        The profile and a warning (None when the metadata was usable).
    """
    from rclpy.qos import (
        DurabilityPolicy,
        HistoryPolicy,
        LivelinessPolicy,
        QoSProfile,
        ReliabilityPolicy,
    )

    default = QoSProfile(
        history=HistoryPolicy.KEEP_LAST,
        depth=10,
        reliability=ReliabilityPolicy.RELIABLE,
        durability=DurabilityPolicy.VOLATILE,
    )
    if not text:
        return default, 'no offered_qos_profiles recorded; using keep_last 10, reliable, volatile'
    try:
        profiles = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        return (
            default,
            f'unparseable offered_qos_profiles ({exc}); using keep_last 10, reliable, volatile',
        )
    if (
        not isinstance(profiles, list)
        or not profiles
        or not all(isinstance(p, dict) for p in profiles)
    ):
        return (
            default,
            'offered_qos_profiles is not a list of profiles; using keep_last 10, reliable, '
            'volatile',
        )
    first = profiles[0]
    rel = [str(p.get('reliability', 'reliable')).lower() for p in profiles]
    dur = [str(p.get('durability', 'volatile')).lower() for p in profiles]
    history = str(first.get('history', 'keep_last')).lower()
    try:
        depth = int(first.get('depth', 10))
    except (TypeError, ValueError):
        depth = 10
    if history == 'keep_last' and depth < 1:
        depth = 1
    kwargs: dict[str, Any] = {
        'history': HistoryPolicy.KEEP_ALL if history == 'keep_all' else HistoryPolicy.KEEP_LAST,
        'depth': max(depth, 1),
        'reliability': ReliabilityPolicy.BEST_EFFORT
        if 'best_effort' in rel
        else ReliabilityPolicy.RELIABLE,
        'durability': DurabilityPolicy.TRANSIENT_LOCAL
        if all(d == 'transient_local' for d in dur)
        else DurabilityPolicy.VOLATILE,
    }
    if str(first.get('liveliness', 'automatic')).lower() == 'manual_by_topic':
        kwargs['liveliness'] = LivelinessPolicy.MANUAL_BY_TOPIC
    for key in ('deadline', 'lifespan', 'liveliness_lease_duration'):
        d = _duration(first.get(key))
        if d is not None:
            kwargs[key] = d
    if first.get('avoid_ros_namespace_conventions') is True:
        kwargs['avoid_ros_namespace_conventions'] = True
    return QoSProfile(**kwargs), None


def _select(types: dict[str, str], topics: Iterable[str] | None, clock: bool) -> list[str]:
    chosen = list(types)
    if topics is not None:
        wanted = {t if t.startswith('/') else '/' + t for t in topics}
        missing = sorted(wanted - set(types))
        if missing:
            _warn(f'topics not in the bag: {", ".join(missing)}')
        chosen = [t for t in chosen if t in wanted]
    if not clock:
        chosen = [t for t in chosen if types[t] != CLOCK_TYPE]
    return chosen


class _Stop(Exception):
    pass


SYNTH_CLOCK = CLOCK
# the simulator's
SYNTH_CLOCK_QOS = (
    '- history: keep_last\n  depth: 1000\n  reliability: reliable\n  durability: volatile\n'
)


def _with_clock(messages: list) -> tuple[list, int]:
    """Insert a ``/clock`` at each new log time, ahead of that time's messages."""
    from msg_helpers import clock_decoder

    pack, out, last = clock_decoder().pack, [], -1
    for m in messages:
        if m[0] > last:
            last = m[0]
            out.append((last, SYNTH_CLOCK, pack(last)))
        out.append(m)
    return out, len(out) - len(messages)


DONE_TYPE = 'std_msgs/msg/Float64MultiArray'
STEP_TYPES = {STATE: 'std_msgs/msg/Float64MultiArray', COMMAND: 'geometry_msgs/msg/AccelStamped'}


def _with_steps(messages: list, types: dict[str, str]) -> tuple[list, dict[str, str], int]:
    """Add the states and commands of each ``rollout/done`` report whose topics the bag lacks.

    Each report is read for the D its layout carries (:func:`msg_helpers.done_dof`), and its
    steps are published in that D's layouts.
    """
    from std_msgs.msg import Float64MultiArray

    from msg_helpers import (
        decode,
        done_dof,
        encode,
        fill_command,
        fill_state,
        make_command_msg,
        make_state_msg,
        parse_done,
    )

    out, added, new_types = [], 0, {}
    st, cmd = make_state_msg(), make_command_msg()
    for m in messages:
        out.append(m)
        topic = m[1]
        if not topic.endswith(ROLLOUT_DONE) or types.get(topic) != DONE_TYPE:
            continue
        prefix = topic[: -len(ROLLOUT_DONE)]
        targets = {k: prefix + k for k in STEP_TYPES if prefix + k not in types}
        if not targets:
            continue
        try:
            msg = decode(m[2], Float64MultiArray)
            D = done_dof(msg)
            rid, _status, _final, rows = parse_done(msg, D)
        except Exception as exc:  # noqa: BLE001 - a damaged report is skipped, not fatal
            _warn(f'{topic}: cannot expand a report into steps ({type(exc).__name__}: {exc})')
            continue
        for i, row in enumerate(rows.tolist()):
            t_ns = int(round(row[0] * NS))
            if STATE in targets:
                out.append(
                    (
                        t_ns,
                        targets[STATE],
                        encode(
                            fill_state(st, rid, i, row[0], row[1 : 1 + D], row[1 + D : 1 + 2 * D])
                        ),
                    )
                )
            if COMMAND in targets:
                out.append(
                    (t_ns, targets[COMMAND], encode(fill_command(cmd, t_ns, row[1 + 2 * D :])))
                )
            added += len(targets)
        new_types.update({t: STEP_TYPES[k] for k, t in targets.items()})
    out.sort(
        key=lambda m: m[0]
    )  # stable: a step's state before its command, the report after them
    return out, new_types, added


def replay_bag(
    path,
    rate: float = 1.0,
    clock: bool = True,
    topics: Sequence[str] | None = None,
    node_name: str = 'cpi2_replay',
    *,
    delay: float = 1.0,
    ack_timeout: float = 30.0,
    lossless: bool = True,
    quiet: bool = False,
    steps: bool = True,
    exit_watchdog_s: float | None = None,
) -> int:
    """Publish every message of a bag on its recorded topic, at its recorded time over ``rate``.

    Parameters
    ----------
    path : str or os.PathLike
        A ``.mcap`` bag, or a ``.mcap.partial`` (what can be recovered is replayed; warned).
    rate : float, optional
        Speed factor: 2 replays twice as fast; 0 or ``inf`` as fast as possible.
    clock : bool, optional
        Replay the recorded ``rosgraph_msgs/Clock`` topics, or publish ``/clock`` at every new log
        time of a bag that has none. Default True.
    topics : sequence of str, optional
        Only these topics (default: all).
    node_name : str, optional
        Name of the replay node.
    delay : float, optional
        Wait up to this long [s] after creating the publishers for subscribers to be
        discovered (``ros2 bag play --delay``), ending ``SETTLE_S`` (0.5 s) after every
        publisher has one: each subscriber's end of the match follows its publisher's.
    ack_timeout : float, optional
        At the end, wait up to this long [s] in all for the reliable subscribers to
        acknowledge every message (default 30; 0: do not wait).  What is unacknowledged when
        the node goes is lost to its subscriber, and acknowledgements follow the writers'
        heartbeats (seconds apart once the writing stops): a subscriber behind needs the wait.
    lossless : bool, optional
        Publish *volatile* topics with keep-all history (default True).  The recorded keep-last
        depth only bounds the unacknowledged samples a publisher holds: replayed faster than a
        reliable subscriber takes them, samples would be overwritten (measured: tens to
        hundreds of an epoch's 2750 states at ``rate=50`` into a Python subscriber, even with a
        depth of 1000); with keep-all a slow reliable subscriber slows the replay down instead.
        Reliability, durability and transient-local topics' history stay as recorded; False
        keeps every topic's recorded history and depth.
    quiet : bool, optional
        Do not print the summary line.
    steps : bool, optional
        Publish the states and commands of each ``rollout/done`` report on the ``state`` and
        ``command`` topics of its namespace, at their sim times, where the bag does not hold
        those topics (default True; only without ``topics``).
    exit_watchdog_s : float, optional
        For a process that only replays (``cpi2 replay``): if destroying the node and the
        context takes longer than this [s], warn and end the process with the replay's status
        (:func:`~cpi2_ros.ros.spin.exit_if_stuck`: Fast DDS 3.2 can deadlock a participant's
        destruction while a peer leaves).  Default None: wait.

    Returns
    -------
    int
        0 on success, 1 if there was nothing to replay, 130 if interrupted.

    Raises
    ------
    ValueError
        For a negative or NaN ``rate``.
    """
    rate = _checked_rate(rate)
    p = Path(os.fspath(path))
    summary = _readable_summary(p)
    plan = None if summary is None else _plan(p, summary['types'], topics, clock, steps)
    if plan is None:
        return NOTHING
    run = _Run(plan, summary['qos'], rate)
    with _sigterm_as_interrupt():
        run.play(node_name, delay, ack_timeout, lossless, exit_watchdog_s)
    if not quiet:
        run.print_summary(summary['complete'])
    return run.code


def _checked_rate(rate) -> float:
    """Return ``rate`` as a float; ValueError for a negative or NaN one."""
    rate = float(rate)
    if math.isnan(rate) or rate < 0:
        raise ValueError(f'rate must be >= 0 (0 or inf: as fast as possible), got {rate!r}')
    return rate


def _readable_summary(p: Path) -> dict | None:
    """Return the bag's summary (None, said, for no bag), warning that an incomplete one is cut."""
    summary = bag_summary(p)
    if not p.exists():
        _warn(f'{p} does not exist')
        return None
    if not summary['complete']:
        _warn(
            f'bag is INCOMPLETE ({summary["reason"]}); replaying the {summary["message_count"]} '
            'message(s) that could be recovered'
        )
    return summary


@dataclass
class _Plan:
    """What to publish.

    ``(t_ns, topic, data)`` in order, each topic's message class and recorded type.
    """

    messages: list
    classes: dict[str, Any]
    types: dict[str, str]
    expanded: int = 0  # state/command messages made from the rollout/done reports
    synthesized: int = 0  # /clock messages made from the log times


def _plan(
    p: Path, types: dict[str, str], topics: Sequence[str] | None, clock: bool, steps: bool
) -> _Plan | None:
    """Return the messages to replay, with the added steps and clock.

    None (and a warning) if there are none.
    """
    classes: dict[str, Any] = {}
    for t in _select(types, topics, clock):
        try:
            classes[t] = message_class(types[t])
        except (ImportError, AttributeError, ValueError) as exc:
            _warn(f'skipping {t}: message type {types[t]!r} is not installed ({exc})')
    messages = []
    for topic, _typ, t_ns, data in read_raw(p):
        if topic in classes:
            messages.append((t_ns, topic, data if isinstance(data, bytes) else bytes(data)))
    messages.sort(key=lambda m: m[0])  # stable: file order among equal times
    if not messages:
        _warn(f'nothing to replay in {p}')
        return None
    plan = _Plan(messages, classes, types)
    if steps and topics is None:
        plan.messages, step_types, plan.expanded = _with_steps(plan.messages, types)
        for t, typ in step_types.items():
            classes[t] = message_class(typ)
    if clock and CLOCK_TYPE not in types.values() and topics is None:
        plan.messages, plan.synthesized = _with_clock(plan.messages)
        classes[SYNTH_CLOCK] = message_class(CLOCK_TYPE)
    return plan


@contextmanager
def _sigterm_as_interrupt():
    """SIGTERM stops like Ctrl-C (in the main thread).

    Our own context installs no rclpy signal handlers.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def _on_term(signum, frame):
        raise KeyboardInterrupt

    old_term = signal.signal(signal.SIGTERM, _on_term)
    try:
        yield
    finally:
        if old_term is not None:
            signal.signal(signal.SIGTERM, old_term)


class _Run:
    """One replay: a node in its own context, a publisher per topic, the messages paced out."""

    def __init__(self, plan: _Plan, qos: Mapping[str, str], rate: float):
        self.plan, self.qos, self.rate = plan, qos, rate
        self.timed = 0 < rate < math.inf
        self.published = self.failed = 0
        self.unacked: list[str] = []  # topics not acknowledged by every subscriber at the end
        self.sent_topics: set[str] = set()
        self.code = OK
        self.wall = 0.0

    def play(
        self,
        node_name: str,
        delay: float,
        ack_timeout: float,
        lossless: bool,
        exit_watchdog_s: float | None,
    ) -> None:
        import rclpy
        from rclpy.context import Context
        from rclpy.node import Node

        from .spin import exit_if_stuck

        ctx, node = Context(), None
        n = len(self.plan.messages)
        wall0 = time.monotonic()
        try:
            rclpy.init(context=ctx)
            node = Node(node_name, context=ctx)
            pubs = self._publishers(node, lossless)
            _await_subscribers(pubs, delay)
            wall0 = time.monotonic()
            self._publish_all(ctx, pubs, wall0)
            self.unacked = _await_acks(pubs, ack_timeout)
        except (KeyboardInterrupt, _Stop):
            self.code = INTERRUPTED
            _warn(f'interrupted after {self.published} of {n} messages')
        finally:
            self.wall = time.monotonic() - wall0
            with exit_if_stuck(
                exit_watchdog_s, self.code, f'{self.published} of {n} messages were published'
            ):
                if node is not None:
                    node.destroy_node()
                try:
                    ctx.try_shutdown()
                except Exception:  # noqa: BLE001 - already shut down
                    pass

    def _publishers(self, node, lossless: bool) -> dict:
        """Return a publisher per topic that has messages to replay.

        Each has the QoS its recorder saw offered.
        """
        from rclpy.qos import DurabilityPolicy, HistoryPolicy

        pubs = {}
        for t, cls in self.plan.classes.items():
            qos, why = qos_from_offered(
                self.qos.get(t, SYNTH_CLOCK_QOS if t not in self.plan.types else '')
            )
            if why:
                _warn(f'{t}: {why}')
            if lossless and qos.durability == DurabilityPolicy.VOLATILE:
                qos.history = HistoryPolicy.KEEP_ALL
            pubs[t] = node.create_publisher(cls, t, qos)
        used = {m[1] for m in self.plan.messages}
        return {t: pub for t, pub in pubs.items() if t in used}

    def _publish_all(self, ctx, pubs: dict, wall0: float) -> None:
        """Every message at its log time over the rate (or at once), counting what went out."""
        messages = self.plan.messages
        t_first = messages[0][0]
        scale = 1.0 / (self.rate * NS) if self.timed else 0.0
        for t_ns, topic, data in messages:
            if self.timed:
                target = wall0 + (t_ns - t_first) * scale
                while True:
                    remaining = target - time.monotonic()
                    if remaining <= 0:
                        break
                    time.sleep(min(remaining, 0.1))
            if not ctx.ok():
                raise _Stop
            try:
                pubs[topic].publish(data)
            except Exception as exc:  # noqa: BLE001 - e.g. a keep-all publisher timing out
                self.failed += 1
                if self.failed == 1:
                    _warn(f'publishing on {topic} failed: {type(exc).__name__}: {exc}')
                continue
            self.published += 1
            self.sent_topics.add(topic)

    def print_summary(self, complete: bool) -> None:
        plan, messages = self.plan, self.plan.messages
        span = (messages[-1][0] - messages[0][0]) / NS
        speed = f'rate {self.rate:g}' if self.timed else 'as fast as possible'
        print(
            f'replayed {self.published} of {len(messages)} messages on {len(self.sent_topics)} '
            'topics in '
            f'{self.wall:.3f} s wall ({span:.3f} s recorded, {speed})'
            + (f', {self.failed} failed' if self.failed else '')
            + (f', {len(self.unacked)} topic(s) not acknowledged' if self.unacked else '')
            + (
                f' (with {plan.expanded} state/command messages from the rollout/done reports)'
                if plan.expanded
                else ''
            )
            + (
                f' (with {plan.synthesized} /clock messages made from the log times)'
                if plan.synthesized
                else ''
            )
            + ('' if complete else ' [INCOMPLETE bag]'),
            flush=True,
        )


def _await_subscribers(pubs: dict, delay: float) -> None:
    """Wait up to ``delay`` for every publisher to have a subscriber, then ``SETTLE_S`` more."""
    deadline = time.monotonic() + max(0.0, float(delay))
    while time.monotonic() < deadline:
        if all(pub.get_subscription_count() > 0 for pub in pubs.values()):
            # That is the publishers' end of each match; the subscribers' end can follow later,
            # and a volatile subscriber drops what comes before it.
            time.sleep(min(SETTLE_S, max(0.0, deadline - time.monotonic())))
            break
        time.sleep(0.02)


def _await_acks(pubs: dict, ack_timeout: float) -> list[str]:
    """Wait up to ``ack_timeout`` in all for the reliable subscribers' acknowledgements.

    Returns the topics that some subscriber had not acknowledged in time.
    """
    from rclpy.duration import Duration

    end = time.monotonic() + max(0.0, float(ack_timeout))
    late = []
    for pub in pubs.values():
        left = max(0.0, end - time.monotonic())
        if not pub.wait_for_all_acked(Duration(nanoseconds=int(left * NS))):
            late.append(pub.topic_name)
            _warn(f'{pub.topic_name}: not every message was acknowledged within {ack_timeout} s')
    return late
