"""``learner_node``: runs a core learning :class:`~cpi2_ros.core.experiment.Session` through the graph.

For each rollout it publishes the policy (to the controller) and a start event (to the
simulator) of an idle worker.  The simulator's ``rollout/done`` reports the whole trajectory;
the learner checks it (every command must follow from its state by the policy's impedance
law, and it must agree with whatever per-step topics are recorded), rebuilds the rollout's
:class:`~cpi2_ros.core.engine.Trajectory`, scores it with the core task and tells the core
learner.  Keeping the learner off the per-step path leaves the lockstep loop to the simulator
and the controller alone.  After every update it runs the noiseless evaluation rollout through
the graph too, publishes the updated parameters and the noiseless cost, closes that epoch's
MCAP bag and writes a checkpoint.  Epoch e+1's rollouts start while epoch e's evaluation
runs, so several workers stay busy; results do not depend on the number of workers.
"""

from __future__ import annotations

import json
import os
import sys
import time
from collections import deque
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
from geometry_msgs.msg import AccelStamped, PointStamped
from rclpy.clock import Clock as RosClock
from rclpy.clock import ClockType
from rclpy.node import Node
from rclpy.qos import ReliabilityPolicy
from rclpy.serialization import serialize_message
from rosgraph_msgs.msg import Clock
from std_msgs.msg import Float64, Float64MultiArray, UInt64MultiArray

from msg_helpers import MessageError, pack_record
from msg_helpers.raw import (
    DoneDecoder,
    RecordEncoder,
    clock_decoder,
    command_decoder,
    point_decoder,
    start_decoder,
    state_decoder,
    stiffness_decoder,
)

from ..core.engine import Trajectory, command_deviation, plant_deviation
from ..core.experiment import Session
from ..core.policies import policy_fields
from ..core.validation import Bounds
from ..core.settings import ALGORITHMS, TASKS, SettingsError, load_settings, n_steps
from ..bags import EpochBagWriter
from ..graph.protocol import (
    CLOCK,
    COMMAND,
    DESIRED,
    DONE_ABORTED,
    DONE_OK,
    DONE_STATUS,
    LEARNED_POLICY,
    NOISELESS_COST,
    NS,
    POLICY,
    ROLLOUT_COSTS,
    ROLLOUT_DONE,
    ROLLOUT_START,
    STATE,
    STIFFNESS,
)
from .diagnostics import Diagnostics
from .params import StartupError, declare
from .qos import CLOCK_QOS, EVENT_QOS, LATCHED_QOS, POLICY_QOS, RECORD_QOS, RELIABLE_STEP_QOS
from ..graph.rollout_guard import StallTimeout, policy_check, start_record
from ..graph.run_files import (
    CHECKPOINT,
    CRASH_AFTER_ENV,
    DEFAULT_RECORD,
    HISTORY,
    PER_STEP,
    RECORDABLE,
    RESULTS,
    EpochCommit,
    OrderedWrites,
    atomic_write_json,
    atomic_write_text,
    bag_path,
    decode_state,
    encode_state,
    finished_bags,
    parse_crash_after,
    read_json_lines,
    recover_run_folder,
)
from .spin import run_node
from .trust import TrustedPublishers


def _hide(node: Node, sub) -> bool:
    """Take ``sub`` out of the list the executors scan (``_subscriptions`` in rclpy 9; a private
    ``__subscriptions`` before).  False if this rclpy keeps it elsewhere: it is then spun.
    """
    for name in ("_subscriptions", "_Node__subscriptions"):
        subs = getattr(node, name, None)
        if isinstance(subs, list) and sub in subs:
            subs.remove(sub)
            return True
    return False  # pragma: no cover - depends on the rclpy version


def _spun(sink, with_info: bool):
    """The callback for a recording subscription that could not be hidden from the executor."""
    if with_info:  # two parameters: rclpy then passes the message info
        return lambda data, info: sink(data, info)
    return lambda data: sink(data, None)


RESUME_ID_GAP = 1_000_000  # more than the rollouts an epoch can issue before its checkpoint
COMMAND_TOLERANCE = (
    1e-9  # relative; our controller gives 0 exactly, another implementation a few ulps
)


class CommandMismatch(MessageError):
    """The rollout/done report cannot be the rollout of the policy sent: no waiting helps.

    ``category`` is the diagnostics category it is counted under.
    """

    def __init__(self, text: str, category: str = "command_mismatch"):
        super().__init__(text)
        self.category = category


@dataclass
class Job:
    """One rollout to run: exploration rollout ``index`` of ``epoch``, or its evaluation (index -1)."""

    epoch: int
    index: int
    theta: np.ndarray
    rollout_id: int = -1
    worker: "Worker | None" = None
    started: float = 0.0
    attempts: int = 0
    final: np.ndarray | None = None  # the final state, once rollout/done arrived
    rows: np.ndarray | None = None  # the trajectory rollout/done reports (DONE_ROW_LABEL)
    reach: int = 0  # sim time the attempt cannot pass: its start's bound + (n_steps + 2) dt
    done_deadline: float = 0.0
    done_at: float = 0.0  # when its rollout/done arrived
    sent: tuple = ()  # the serialized policy and start messages, for the bag
    done_bytes: bytes = b""
    raw: dict = field(
        default_factory=lambda: {
            k: [] for k in ("state", "command", "stiffness", "desired", "clock")
        }
    )


@dataclass
class Epoch:
    """Bookkeeping of one update: its rollouts' feedback, the evaluation and the bag."""

    index: int
    n: int
    values: list = field(default_factory=list)
    costs: list = field(default_factory=list)
    thetas: np.ndarray | None = None
    snapshot: dict | None = None  # learner state right after this epoch's tell()
    eval_traj: Trajectory | None = None
    bag: EpochBagWriter | None = None


class Worker:
    """The learner's end of one simulator + controller pair in namespace ``ns``."""

    def __init__(self, node: "LearnerNode", ns: str, clock_topic: str):
        self.node, self.ns = node, ns.rstrip("/")
        p = (self.ns + "/") if self.ns else ""
        self.topics = {
            k: node.resolve_topic_name(p + t)
            for k, t in (
                ("state", STATE),
                ("command", COMMAND),
                ("stiffness", STIFFNESS),
                ("desired", DESIRED),
                ("policy", POLICY),
                ("start", ROLLOUT_START),
                ("done", ROLLOUT_DONE),
            )
        }
        self.recorded = [k for k in PER_STEP if k in node.record and k != "clock"]
        owner = {
            "state": "simulator",
            "done": "simulator",
            "command": "impedance_controller",
            "stiffness": "impedance_controller",
            "desired": "impedance_controller",
        }
        owner = {k: n for k, n in owner.items() if k in (*self.recorded, "done")}
        self.trust = {
            k: TrustedPublishers(node, self.topics[k], n, self.ns or "/") for k, n in owner.items()
        }
        self.pub_policy = node.create_publisher(
            Float64MultiArray, self.topics["policy"], POLICY_QOS
        )
        self.pub_start = node.create_publisher(UInt64MultiArray, self.topics["start"], EVENT_QOS)
        types = {
            "state": Float64MultiArray,
            "command": AccelStamped,
            "stiffness": Float64MultiArray,
            "desired": PointStamped,
        }
        # The per-step subscriptions are polled (see drain), not spun: no executor wake-up and no
        # Python callback per message.  A deep reader queue holds what arrives between polls.
        self.sinks = [self._recorder(k) for k in self.recorded]
        self.subs = [
            node.create_subscription(
                types[k], self.topics[k], _spun(sink, node.trust), RECORD_QOS, raw=True
            )
            for k, sink in zip(self.recorded, self.sinks)
        ]
        # Raw: a complete report is read straight from its bytes, and those bytes go to the bag.
        self.sub_done = node.create_subscription(
            Float64MultiArray,
            self.topics["done"],
            self.on_done_trusted if node.trust else self.on_done,
            EVENT_QOS,
            raw=True,
        )
        self.clock_topic = node.resolve_topic_name(clock_topic)
        self.clock_raw: list[
            bytes
        ] = []  # kept across rollouts: a step's clock may arrive after its done
        if "clock" in node.record:
            self.sinks.append(self._record_clock)
            self.subs.append(
                node.create_subscription(
                    Clock,
                    self.clock_topic,
                    _spun(self._record_clock, node.trust),
                    RECORD_QOS,
                    raw=True,
                )
            )
        # hidden from the executor: drain() takes their messages (else the executor does)
        self.hidden = [sub for sub in self.subs if _hide(node, sub)]
        self.job: Job | None = None
        self.queued: Job | None = (
            None  # the next rollout, already sent: the simulator starts it when job ends
        )
        self.warned_offers: set[str] = set()  # see _explain_unmatched
        self.met = False  # this worker's own simulator and controller were seen on its topics
        self.last_activity = 0.0
        self.prev_clock_end = (
            -1
        )  # end stamp of the previous rollout: its last clock may arrive late

    def _recorder(self, key):
        trust = self.trust[key]

        def record(data: bytes, info) -> None:
            job = self.job
            if job is not None:
                job.raw[key].append(data)

        def record_trusted(data: bytes, info) -> None:
            if trust.accepts(info):
                record(data, info)
            elif self.job is not None:
                self.node.diag.reject(
                    "untrusted_publisher",
                    f"{self.topics[key]} from a node this learner did not start",
                )

        return record_trusted if self.node.trust else record

    def _record_clock(self, data: bytes, info) -> None:
        self.clock_raw.append(data)  # the clock filter in _take_clocks judges stamps, not senders

    def drain(self) -> int:
        """Take every message waiting on the per-step subscriptions; return how many."""
        n = 0
        for sub, sink in zip(self.subs, self.sinks):
            handle, typ = sub.handle, sub.msg_type
            with handle:
                while (got := handle.take_message(typ, True)) is not None:
                    sink(*got)
                    n += 1
        if n:
            self.last_activity = time.monotonic()
        return n

    def destroy(self) -> None:
        for sub in self.hidden:
            sub.destroy()

    def ready(self) -> bool:
        if not (
            self.pub_policy.get_subscription_count() > 0
            and self.pub_start.get_subscription_count() > 0
            and self.sub_done.get_publisher_count() > 0
        ):
            return False
        if not all(s.get_publisher_count() > 0 for s in self.subs):  # matched publishers
            self._explain_unmatched()
            return False
        if not self.met:
            # Matched endpoints can be anyone's (a monitor, a fuzzer, a recorder): before the first
            # rollout the graph must show this worker's own simulator and controller on them.
            self.met = self._own_nodes_seen()
            if not self.met:
                return False
        if not self.node.trust:
            return True
        for (
            t
        ) in self.trust.values():  # the graph must also know which node each publisher belongs to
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

    def _explain_unmatched(self) -> None:
        """Recording needs every step, so its subscriptions are reliable and never match a per-step
        publisher that offers best effort (the workers' default): say once what to set.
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
                    f"{topic} is published best effort (by {', '.join(lossy)}); recording it needs every step: "
                    "start that worker's simulator and controller with -p step_reliability:=reliable "
                    "(cpi2 run --record does)"
                )

    def on_done(self, data: bytes) -> None:
        self.node.on_done(self, data)

    def on_done_trusted(self, data: bytes, info) -> None:
        if self.trust["done"].accepts(info):
            self.node.on_done(self, data)
        else:
            self.node.diag.reject(
                "untrusted_publisher",
                f"{self.topics['done']} from a node this learner did not start",
            )


class LearnerNode(Node):
    """The learner; see the module docstring and the README's parameter table."""

    def executor_kind(self) -> str:
        """Checking senders needs message info, which the EventsExecutor cannot deliver here."""
        return "single" if self.trust else "events"

    def __init__(self, **kwargs):
        super().__init__("learner", **kwargs)
        task = declare(self, "task", "via-points", f"one of {', '.join(TASKS)}", read_only=True)
        algorithm = declare(
            self, "algorithm", "cpi2", f"one of {', '.join(ALGORITHMS)}", read_only=True
        )
        seed = declare(
            self, "seed", 0, "seed of the learner's RNG", low=0, high=2**31 - 1, read_only=True
        )
        rollouts = declare(
            self,
            "rollouts",
            60,
            "rollout budget (exploration rollouts)",
            low=1,
            high=10**7,
            read_only=True,
        )
        out_dir = declare(
            self,
            "out_dir",
            "cpi2_run",
            "output folder: results.json, bags/, checkpoint",
            read_only=True,
        )
        settings_file = declare(
            self,
            "settings_file",
            "",
            "YAML with nested settings (the CLI's --config)",
            read_only=True,
        )
        workers = declare(
            self,
            "workers",
            [""],
            "namespaces of the simulator+controller pairs ('' is the root)",
            read_only=True,
        )
        self.rollout_timeout = declare(
            self,
            "rollout_timeout",
            10.0,
            "upper bound of the stall timeout [s]: a "
            "rollout without its report for min(rollout_timeout, max(0.5 s, 20 x the median "
            "duration of this run's last 51 rollouts)) is re-run, each re-run of it with "
            "twice that allowance (this bound alone until 3 rollouts are measured)",
            low=0.1,
            high=3600.0,
            read_only=True,
        )
        self.stall = StallTimeout(self.rollout_timeout)
        self.discovery_timeout = declare(
            self,
            "discovery_timeout",
            60.0,
            "give up waiting for workers after [s]",
            low=0.1,
            high=3600.0,
        )
        self.done_grace = declare(
            self,
            "done_grace",
            5.0,
            "wait this long for messages trailing rollout/done [s]",
            low=0.0,
            high=60.0,
        )
        self.record_bags = declare(
            self, "record_bags", True, "write one MCAP bag per epoch", read_only=True
        )
        self.record = declare(
            self,
            "record",
            list(DEFAULT_RECORD),
            "what to record, from "
            f"{list(RECORDABLE)}: 'rollout' (policy, start and the rollout/done trajectory) is "
            "always recorded; the others are per-step topics, subscribed to, checked against "
            "the trajectory and written to the bags. Without stiffness and desired, K_t and x_d "
            "are the policy's",
            read_only=True,
        )
        self.write_figures = declare(
            self, "write_figures", True, "write the figures at the end", read_only=True
        )
        self.trust = declare(
            self,
            "trust_peers",
            False,
            "record only messages whose publisher is the simulator or "
            "controller of a worker namespace (the learner then spins a SingleThreadedExecutor, "
            "for the message info of rollout/done)",
            read_only=True,
        )
        self.token = declare(
            self,
            "run_token",
            0,
            "token sent with every policy and start event; the workers "
            "of this run accept only those",
            low=0,
            high=2**48,
            read_only=True,
        )
        resume = declare(
            self, "resume", False, "continue from out_dir/checkpoint.json", read_only=True
        )
        clock_topic = declare(
            self,
            "clock_topic",
            "",
            "sim-time topic to record ('': /clock, or ns/clock per worker when there are several)",
            read_only=True,
        )
        if algorithm not in ALGORITHMS:
            raise StartupError(
                f"parameter 'algorithm' must be one of {', '.join(ALGORITHMS)}, got {algorithm!r}"
            )
        if task not in TASKS:
            raise StartupError(f"parameter 'task' must be one of {', '.join(TASKS)}, got {task!r}")
        if not set(self.record) <= set(RECORDABLE) or len(set(self.record)) != len(self.record):
            raise StartupError(
                f"parameter 'record' must list distinct names of {list(RECORDABLE)}, "
                f"got {list(self.record)}"
            )
        self.record = ["rollout", *(k for k in self.record if k != "rollout")]
        if not workers or len(set(workers)) != len(workers):
            raise StartupError(
                f"parameter 'workers' must list distinct namespaces, got {list(workers)}"
            )
        try:
            self.settings = load_settings(
                task,
                settings_file or None,
                {
                    "experiment": {
                        "seeds": 1,
                        "seed_offset": seed,
                        "rollouts": rollouts,
                        "algorithms": [algorithm],
                    }
                },
            )
        except SettingsError as exc:
            raise StartupError(str(exc)) from None
        self.out = Path(out_dir).expanduser().resolve()
        self.out.mkdir(parents=True, exist_ok=True)
        (self.out / "bags").mkdir(exist_ok=True)
        self.session = Session(self.settings, algorithm, [seed])
        self.algorithm, self.n_steps = algorithm, n_steps(self.settings)
        self.dt_ns = int(round(self.settings["plant"]["dt"] * NS))
        self.diag = Diagnostics(self)
        self.bounds = Bounds(max_stiffness=self.settings["policy"]["max_stiffness"])

        self.epochs: dict[int, Epoch] = {}
        self.next_epoch = 0
        self.next_finalize = 0
        self.next_rollout_id = 1
        self.t_floor = 0
        self.queue: deque[Job] = deque()
        self.stats = {"rollouts": 0, "reruns": 0, "steps": 0, "busy_s": 0.0}
        self.files = OrderedWrites()  # each epoch's commit (self.commit), epoch after epoch
        try:
            self.commit = EpochCommit(self.out, parse_crash_after(os.environ.get(CRASH_AFTER_ENV)))
        except ValueError as exc:
            raise StartupError(str(exc)) from None
        self.replace_bags: set[int] = set()  # finished bags past the checkpoint: written again
        if resume:
            self._load_checkpoint()
            self._recover(self.next_epoch - 1)
        else:
            self._refuse_old_run()
        if self.next_epoch == 0:  # a fresh start: no history from an earlier run in this folder
            (self.out / HISTORY).unlink(missing_ok=True)

        self._decoders = {
            "state": state_decoder(),
            "stiffness": stiffness_decoder(),
            "command": command_decoder(),
            "desired": point_decoder(),
            "clock": clock_decoder(),
        }
        self._done_decoder = DoneDecoder(self.n_steps)
        self._policy_enc, self._start_enc = (
            RecordEncoder(),
            start_decoder(),
        )  # what _send publishes, as bytes
        self.pub_cost = self.create_publisher(Float64, NOISELESS_COST, LATCHED_QOS)
        self.pub_mean = self.create_publisher(Float64MultiArray, LEARNED_POLICY, LATCHED_QOS)
        self.pub_costs = self.create_publisher(Float64MultiArray, ROLLOUT_COSTS, EVENT_QOS)
        # One worker publishes the global /clock; several each publish their own (ns)/clock.
        clock_for = (
            (lambda ns: clock_topic or CLOCK)
            if len(workers) == 1
            else (lambda ns: clock_topic or (ns.rstrip("/") + "/clock" if ns else CLOCK))
        )
        self.workers = [Worker(self, ns, clock_for(ns)) for ns in workers]
        self._steady = RosClock(clock_type=ClockType.STEADY_TIME)
        self._t_begin = time.monotonic()
        self._started = False
        self.exit_code: int | None = None  # set when the node should stop (run_node checks it)
        self.create_timer(0.05, self._tick, clock=self._steady)
        self.get_logger().info(
            f"{algorithm} on {task}, seed {seed}, {rollouts} rollouts, workers "
            f"{[w.ns or '/' for w in self.workers]}; output {self.out}"
        )

    # ------------------------------------------------------------------ scheduling

    def _tick(self) -> None:
        now = time.monotonic()
        if not self._started:
            if all(w.ready() for w in self.workers):
                self._started = True
                self.get_logger().info(f"workers discovered after {now - self._t_begin:.1f} s")
                self._t_begin = now
                self._advance()
            elif now - self._t_begin > self.discovery_timeout:
                self.get_logger().error(
                    f"no complete worker after {self.discovery_timeout} s; check the namespaces "
                    f"{[w.ns or '/' for w in self.workers]} and ROS_DOMAIN_ID"
                )
                self.exit_code = 3
            return
        for w in self.workers:
            if w.job is not None:
                w.drain()
            job = w.job
            if job is not None and job.final is not None:
                self._complete(job)
            elif job is not None and now - max(job.started, w.last_activity) > (
                limit := self.stall.limit(job.attempts)
            ):
                median = self.stall.median
                self.get_logger().warning(
                    f"rollout {job.rollout_id} on {w.ns or '/'} silent for {limit:.3g} s "
                    f"(median rollout {'unmeasured' if median is None else f'{median:.3g} s'}, "
                    f"attempt {job.attempts}); re-running it"
                )
                self._abandon(w)
        self._dispatch()

    def _advance(self, evaluation: Job | None = None) -> None:
        """Ask for the next epoch as soon as the learner has been told the last one; finish at the end.

        ``evaluation``, the noiseless rollout of the mean just updated, queues behind the next
        epoch's rollouts: no update needs its cost, so a worker runs it while the learner waits
        for the last of those and updates, and no worker waits for an update.
        """
        learner = self.session.learner
        if not learner.has_pending and not self.session.done():
            e = self.next_epoch
            thetas = learner.ask()[0]
            ep = self.epochs[e] = Epoch(
                e, len(thetas), [None] * len(thetas), [None] * len(thetas), thetas
            )
            self.queue.extend(Job(e, k, thetas[k]) for k in range(len(thetas)))
            self.next_epoch += 1
            if evaluation is not None:
                self.queue.append(evaluation)
                evaluation = None
            self._dispatch()
            if (
                self.record_bags
            ):  # after the dispatch: none of this epoch's rollouts can finish before it
                ep.bag = self._open_bag(e)
        if evaluation is not None:  # the last epoch's
            self.queue.append(evaluation)
        self._dispatch()
        if (
            self.session.done()
            and self.next_finalize == self.next_epoch
            and not self.queue
            and all(w.job is None for w in self.workers)
        ):
            self._finish()

    def _dispatch(self) -> None:
        # Idle workers first: after an update every worker waits, and each send takes a while.
        for w in self.workers:
            if not self.queue:
                return
            if w.job is None and w.ready():
                self._send(w, self.queue.popleft())
        for w in self.workers:
            # Hand over the next rollout while this one runs (unless per-step messages must be
            # told apart by rollout): the simulator starts it without waiting for a round trip.
            # Only while there is a job for every worker: the last ones of an epoch go to whichever
            # worker is free first rather than wait behind a running rollout.
            if (
                len(self.queue) >= len(self.workers)
                and w.job is not None
                and w.queued is None
                and not w.subs
            ):
                self._send(w, self.queue.popleft(), queued=True)

    def _send(self, w: Worker, job: Job, queued: bool = False) -> None:
        job.rollout_id, self.next_rollout_id = self.next_rollout_id, self.next_rollout_id + 1
        job.worker, job.started, job.attempts, job.final, job.rows = (
            w,
            time.monotonic(),
            job.attempts + 1,
            None,
            None,
        )
        # The simulator starts a job at the latest of its own time and the floor sent; it is at
        # most at the floor when idle, and a queued job starts where the running one ends.
        job.reach = (w.job.reach if queued else self.t_floor) + (self.n_steps + 2) * self.dt_ns
        for v in job.raw.values():
            v.clear()
        if queued:
            w.queued = job
        else:
            w.job, w.last_activity = job, job.started
        fields = policy_fields(self.session.policy, job.theta, job.rollout_id)
        fields["token"] = np.array([float(self.token)])
        fields["check"] = np.array([policy_check(self.token, fields, self.session.policy.kind)])
        job.sent = (
            self._policy_enc.encode(self.session.policy.kind, fields),
            self._start_enc.pack(
                *start_record(self.token, job.rollout_id, self.n_steps, self.t_floor, int(queued))
            ),
        )
        w.pub_policy.publish(job.sent[0])  # the bytes the bag keeps, serialized once
        w.pub_start.publish(job.sent[1])

    def _release(self, w: Worker, rerun: bool, job: Job | None = None) -> None:
        """Done with ``job`` (by default ``w``'s current one); re-queue it if ``rerun``.

        If it was ``w``'s current job, the queued one, which the simulator has started by now,
        becomes current.
        """
        job = job or w.job
        if w.job is job:
            w.job, w.queued = w.queued, None
            if w.job is not None:
                w.job.started = w.last_activity = time.monotonic()
        if job is not None and rerun:
            self._requeue(job)

    def _requeue(self, job: Job) -> None:
        self.stats["reruns"] += 1
        self.queue.appendleft(job)
        # Sim time must stay ahead of every stamp the aborted attempt reached (a restarted
        # simulator starts from this floor); one second more covers messages still in flight.
        self.t_floor = max(self.t_floor, job.reach) + NS

    def _abandon(self, w: Worker) -> None:
        """A silent worker: re-run its current and queued jobs, and start afresh (not queued) next time."""
        for job in (w.queued, w.job):
            if job is not None:
                self._requeue(job)
        w.job = w.queued = None

    # ------------------------------------------------------------------ rollouts

    def on_done(self, w: Worker, data: bytes) -> None:
        job = w.job
        try:
            rid, status, final, rows = self._done_decoder.decode(data)
        except MessageError as exc:
            self.diag.reject("done_layout", str(exc))
            return
        if job is None or rid != job.rollout_id:
            self.diag.reject(
                "done_unexpected",
                f"rollout/done for rollout {rid} on {w.ns or '/'} matches no running rollout",
            )
            return
        if job.final is not None:
            self.diag.reject("done_duplicate", f"second rollout/done for rollout {job.rollout_id}")
            return
        if status != DONE_OK:
            self.get_logger().warning(
                f"rollout {job.rollout_id} ended: {DONE_STATUS.get(status, status)}; re-running it"
            )
            if (
                status == DONE_ABORTED
            ):  # another start interrupted it, and the simulator dropped any queued one
                self._abandon(w)
            else:  # the simulator has started the queued rollout, if any
                self._release(w, rerun=True)
            self._dispatch()
            return
        job.final, job.rows = final, rows
        job.done_bytes = data
        job.done_at = time.monotonic()
        job.done_deadline = job.done_at + self.done_grace
        if (
            rows.size and 0.0 <= rows[-1, 0] < 2.0**31
        ):  # before the next start: sim time has got this far
            self.t_floor = max(self.t_floor, int(round(rows[-1, 0] * NS)) + 2 * self.dt_ns)
        if not w.subs:
            # The report is all there is: free the worker before checking it, so that the next
            # rollout runs meanwhile (a refused report re-queues the job).
            self._release(w, rerun=False)
            self._dispatch()
            self._complete(job)
            return
        # The rollout's last per-step messages are usually queued by now; if not, wait a little
        # here (the executor has nothing else to do meanwhile), then let the tick retry.
        for _ in range(20):
            w.drain()
            if self._complete(job):
                return
            time.sleep(0.0005)

    def _complete(self, job: Job) -> bool:
        """Check and score a finished rollout; recorded per-step messages may trail its report briefly.

        Returns False while it waits for more messages.
        """
        w = job.worker
        last_try = w.job is not job or time.monotonic() >= job.done_deadline
        try:
            traj, records = self._assemble(job, report=last_try)
        except MessageError as exc:
            mismatch = isinstance(exc, CommandMismatch)
            if not (last_try or mismatch):
                return False  # retried on the worker's next tick
            self.diag.reject(
                exc.category if mismatch else "rollout_incomplete",
                f"rollout {job.rollout_id}: {exc}; re-running it",
            )
            self._release(w, rerun=True, job=job)
            self._dispatch()
            return True
        values = self.session.feedback(traj)[0]
        if not np.all(np.isfinite(values)):
            self.diag.reject(
                "rollout_cost", f"rollout {job.rollout_id} has a non-finite cost; re-running it"
            )
            self._release(w, rerun=True, job=job)
            self._dispatch()
            return True
        self.stall.observe(job.done_at - job.started)
        # Free the worker first: the next rollout runs while this one is written and scored.
        self._release(w, rerun=False, job=job)
        self._dispatch()
        self.stats["rollouts"] += 1
        self.stats["steps"] += self.n_steps
        ep = self.epochs[job.epoch]
        if job.index >= 0:
            ep.values[job.index] = values
            ep.costs[job.index] = float(self.session.task.total_cost(traj)[0])
            if all(v is not None for v in ep.values):
                self.session.learner.tell(np.array(ep.values)[None])
                ep.snapshot = self.session.learner.state_dict()
                # hand out the next rollouts before the bag work
                self._advance(evaluation=Job(ep.index, -1, self.session.learner.mean[0].copy()))
            if ep.bag is not None:
                self._write_rollout(ep.bag, w, job, records)
        else:
            if ep.bag is not None:
                self._write_rollout(ep.bag, w, job, records)
            ep.eval_traj = traj
            self._finalize_ready()
        self._advance()
        return True

    def _assemble(self, job: Job, report: bool = True):
        """The rollout as ``rollout/done`` reports it, checked; raise MessageError if it does not hold.

        Recorded per-step messages must agree with the report; each step's agreeing message goes
        to the bag, others are counted (when ``report``, i.e. once).  A step without one is
        still missing: the caller waits for it, then re-runs the rollout.
        """
        N, rows, final = self.n_steps, job.rows, job.final
        reject = self.diag.reject if report else (lambda category, reason: None)
        if rows.shape[0] != N:
            raise CommandMismatch(
                f"rollout/done reports {rows.shape[0]} of {N} steps", "done_report"
            )
        if not (np.all(np.isfinite(rows)) and np.all(np.isfinite(final))):
            raise CommandMismatch("non-finite values in rollout/done", "done_report")
        if not (0.0 <= rows[0, 0] and rows[-1, 0] < 2.0**31):
            raise CommandMismatch(
                f"rollout/done sim times {rows[0, 0]} .. {rows[-1, 0]} s out of range",
                "done_report",
            )
        stamps = np.rint(rows[:, 0] * NS).astype(np.int64)
        if np.any(np.diff(stamps) != self.dt_ns):
            raise CommandMismatch(
                f"rollout/done sim times are not {self.dt_ns} ns apart", "done_report"
            )
        if np.any(np.abs(rows[:, 5:7]) > self.bounds.max_acceleration):
            raise CommandMismatch(
                "rollout/done reports commands beyond max_acceleration", "done_report"
            )
        records = {"t": stamps.tolist()}
        step_of = (
            {t: i for i, t in enumerate(records["t"])}
            if {"command", "desired"} & set(self.record)
            else {}
        )
        if "state" in self.record:
            expect = np.column_stack(
                [np.full(N, float(job.rollout_id)), np.arange(N, dtype=float), rows[:, :5]]
            )
            records["state"] = self._matching(
                job, "state", expect, reject, lambda v: v[:, 1], rows=True
            )
        if "command" in self.record:
            expect = np.column_stack([rows[:, 5:7], np.zeros((N, 4))])
            records["command"] = self._matching(job, "command", expect, reject, step_of)
        x = np.concatenate([rows[:, 1:3], final[None, :2]])[None]
        v = np.concatenate([rows[:, 3:5], final[None, 2:]])[None]
        a = rows[None, :, 5:7].copy()
        # K_t and x_d as recorded, or else the policy's; either way every command must follow from
        # them and its state by the impedance law.
        sch = self.session.policy.schedules(job.theta[None])
        if "stiffness" in self.record:
            K, records["stiffness"] = self._recorded_stiffness(job, report)
            sch = replace(sch, K=K)
        if "desired" in self.record:
            x_ref, records["desired"] = self._recorded_desired(job, step_of, reject)
            sch = replace(sch, x_ref=x_ref)
        dev = command_deviation(sch, self.session.policy.kappa, x, v, a)[0]
        if not dev <= COMMAND_TOLERANCE:
            raise CommandMismatch(
                f"rollout {job.rollout_id}: the commands deviate from the impedance law by "
                f"{dev:.3g} (relative; allowed {COMMAND_TOLERANCE:g})"
            )
        s = self.session
        dev = plant_deviation(s.plant, s.x0, s.v0, x, v, a)[0]
        if not dev <= COMMAND_TOLERANCE:
            raise CommandMismatch(
                f"rollout {job.rollout_id}: the states deviate from the plant of the settings "
                f"(mass, damping, dt, x0, v0) under the commands by {dev:.3g} (relative; "
                f"allowed {COMMAND_TOLERANCE:g})",
                "plant_mismatch",
            )
        self.t_floor = max(self.t_floor, records["t"][-1] + 2 * self.dt_ns)
        return Trajectory(x=x, v=v, a=a, K=sch.K, x_ref=sch.x_ref), records

    def _matching(
        self, job: Job, key: str, expect: np.ndarray, reject, step_of, rows: bool = False
    ) -> list[bytes]:
        """For each step, the first recorded ``key`` message whose values equal ``expect[step]``.

        ``step_of`` maps a message to its step: a stamp dict, or (``rows``) a function of the
        decoded values.  Messages of this rollout that contradict the report are counted as
        ``{key}_conflict``; a step without an agreeing message raises MessageError.
        """
        N, raw = self.n_steps, job.raw[key]
        stamps, vals, errors = self._decoders[key].decode_many(raw)
        for _i, exc in errors:
            reject(f"{key}_layout", str(exc))
        if rows:
            mine = np.flatnonzero(vals[:, 0] == job.rollout_id)
            steps = vals[mine, 1]
            ok = (steps >= 0) & (steps < N) & (steps == np.floor(steps))
            mine, steps = mine[ok], steps[ok].astype(int)
        else:
            pairs = [(j, step_of[t]) for j, t in enumerate(stamps.tolist()) if t in step_of]
            mine = np.array([j for j, _ in pairs], int)
            steps = np.array([i for _, i in pairs], int)
        agree = np.all(vals[mine] == expect[steps], axis=1) if mine.size else np.zeros(0, bool)
        for j, i in zip(mine[~agree].tolist(), steps[~agree].tolist()):
            reject(
                f"{key}_conflict",
                f"{job.worker.topics[key]} message for step {i} of rollout {job.rollout_id} "
                "differs from its rollout/done",
            )
        chosen: list[bytes | None] = [None] * N
        for j, i in zip(mine[agree].tolist(), steps[agree].tolist()):
            if chosen[i] is None:
                chosen[i] = raw[j]
        missing = sum(c is None for c in chosen)
        if missing:
            raise MessageError(f"{missing} of {N} {key} messages missing")
        return chosen

    def _recorded_desired(self, job: Job, step_of: dict, reject):
        """x_d (1, N, 2) and the messages, from the recorded desired topic (matched by stamp)."""
        N, raw = self.n_steps, job.raw["desired"]
        stamps, vals, errors = self._decoders["desired"].decode_many(raw)
        for _i, exc in errors:
            reject("desired_layout", str(exc))
        out: list = [None] * N
        in_range = np.all(np.isfinite(vals) & (np.abs(vals) <= self.bounds.max_position), axis=1)
        for j, (t, good) in enumerate(zip(stamps.tolist(), in_range.tolist())):
            i = step_of.get(t)
            if i is None:
                continue
            if not good:
                reject(
                    "desired_range", f"desired at step {i} out of range: {vals[j, :2].tolist()}"
                )
            elif out[i] is None:
                out[i] = (vals[j], raw[j])
            elif not np.array_equal(out[i][0], vals[j]):
                # Our controller sends one per step: a second, different one means another publisher.
                raise MessageError(f"two different desired messages for step {i}")
        if any(c is None for c in out):
            raise MessageError(f"{sum(c is None for c in out)} desired messages missing")
        return np.array([c[0][:2] for c in out])[None], [c[1] for c in out]

    def _recorded_stiffness(self, job: Job, report: bool):
        """K_t (1, N, 2, 2) and the messages, from the recorded stiffness topic (in arrival order)."""
        N, raw = self.n_steps, job.raw["stiffness"]
        reject = self.diag.reject if report else (lambda category, reason: None)
        _, k, errors = self._decoders["stiffness"].decode_many(raw)
        for _i, exc in errors:
            reject("stiffness_layout", str(exc))
        bad = {i for i, _ in errors}
        good = np.all(np.isfinite(k) & (np.abs(k) <= self.bounds.max_stiffness), axis=1) & (
            k[:, 1] == k[:, 2]
        )
        for i in np.flatnonzero(~good):
            if int(i) not in bad:
                reject(
                    "stiffness_range",
                    f"stiffness {k[i].tolist()} is not a bounded symmetric matrix",
                )
        ok = np.flatnonzero(good)
        if ok.size != N:
            raise MessageError(f"{ok.size} of {N} stiffness messages recorded")
        return k[ok].reshape(1, N, 2, 2), [raw[i] for i in ok]

    # ------------------------------------------------------------------ epochs, bags, checkpoints

    def _open_bag(self, e: int) -> EpochBagWriter:
        path = bag_path(self.out, e)
        # A bag past the checkpoint that an interrupted run finished is replaced (os.replace) when
        # this epoch's bag commits: until then a reader finds the old one, never a torn file.
        bag = EpochBagWriter(
            path,
            {
                "epoch": e,
                "algorithm": self.algorithm,
                "task": self.settings["task"]["name"],
                "seed": self.session.seeds[0],
            },
            overwrite=e in self.replace_bags,
        )
        # Each topic with the QoS its publisher offers, so that a replay offers the same.
        for w in self.workers:
            # a recorded per-step topic is published reliably (see Worker._explain_unmatched)
            for key, typ, qos in (
                ("state", "std_msgs/msg/Float64MultiArray", RELIABLE_STEP_QOS),
                ("command", "geometry_msgs/msg/AccelStamped", RELIABLE_STEP_QOS),
                ("stiffness", "std_msgs/msg/Float64MultiArray", RELIABLE_STEP_QOS),
                ("desired", "geometry_msgs/msg/PointStamped", RELIABLE_STEP_QOS),
                ("policy", "std_msgs/msg/Float64MultiArray", POLICY_QOS),
                ("start", "std_msgs/msg/UInt64MultiArray", EVENT_QOS),
                ("done", "std_msgs/msg/Float64MultiArray", EVENT_QOS),
            ):
                if key in w.recorded or key in ("policy", "start", "done"):
                    bag.add_topic(w.topics[key], typ, qos)
            if "clock" in self.record and w.clock_topic not in bag.topics:
                bag.add_topic(w.clock_topic, "rosgraph_msgs/msg/Clock", CLOCK_QOS)
        for t, typ, qos in (
            (NOISELESS_COST, "std_msgs/msg/Float64", LATCHED_QOS),
            (LEARNED_POLICY, "std_msgs/msg/Float64MultiArray", LATCHED_QOS),
            (ROLLOUT_COSTS, "std_msgs/msg/Float64MultiArray", EVENT_QOS),
        ):
            bag.add_topic(self.resolve_topic_name(t), typ, qos)
        return bag

    def _write_rollout(self, bag: EpochBagWriter, w: Worker, job: Job, rec: dict) -> None:
        t = rec["t"]
        t0 = t[0]
        out = [(w.topics["policy"], job.sent[0], t0), (w.topics["start"], job.sent[1], t0)]
        clocks = (
            sorted(self._take_clocks(w, {*t, t[-1] + self.dt_ns}, t[-1] + self.dt_ns))
            if "clock" in self.record
            else []
        )
        steps = [(w.topics[k], rec[k]) for k in w.recorded]
        ci = 0
        if steps or clocks:  # else the rollout is its policy, start and report
            for i in range(self.n_steps):
                while ci < len(clocks) and clocks[ci][0] <= t[i]:
                    out.append((w.clock_topic, clocks[ci][1], clocks[ci][0]))
                    ci += 1
                ti = t[i]
                out.extend((topic, msgs[i], ti) for topic, msgs in steps)
            out.extend((w.clock_topic, b, ts) for ts, b in clocks[ci:])
        out.append((w.topics["done"], job.done_bytes, t[-1] + self.dt_ns))
        bag.write_many(out)
        bag.flush()

    def _take_clocks(self, w: Worker, stamps: set[int], hi: int) -> list[tuple[int, bytes]]:
        """The worker's clock messages of this rollout (or the last one of its previous rollout).

        The simulator publishes /clock exactly at the rollout's state stamps and at its end;
        any other time (a foreign publisher) is refused.  Later ones wait for the next rollout.
        """
        out, keep, lo = [], [], min(stamps)
        for b in w.clock_raw:
            try:
                ts = self._decoders["clock"].decode(b)[0]
            except MessageError as exc:
                self.diag.reject("clock_layout", str(exc))
                continue
            if ts > hi:
                keep.append(b)
            elif ts in stamps or ts == w.prev_clock_end:
                out.append((ts, b))
            elif (
                ts >= lo
            ):  # inside this rollout but off its steps; older ones are an aborted attempt's
                self.diag.reject(
                    "clock_foreign",
                    f"{w.clock_topic} at {ts} ns is no step of rollout on {w.ns or '/'}",
                )
        w.clock_raw[:] = keep
        w.prev_clock_end = hi
        return out

    def _finalize_ready(self) -> None:
        while (
            self.next_finalize in self.epochs
            and self.epochs[self.next_finalize].eval_traj is not None
        ):
            ep = self.epochs.pop(self.next_finalize)
            s = self.session
            s.evaluations.add(ep.snapshot["rollouts_used"], s.task, ep.eval_traj)
            mean = np.array(ep.snapshot["mean"])
            s.mean_history.append(mean)
            cost = float(s.evaluations.noiseless_cost[-1][0])
            ok = bool(s.evaluations.success[-1][0])
            t_end = int(max(self.t_floor, 1))
            # serialized once: the same bytes are published and recorded
            for pub, topic, msg in (
                (self.pub_cost, NOISELESS_COST, Float64(data=cost)),
                (
                    self.pub_mean,
                    LEARNED_POLICY,
                    pack_record(s.policy.kind, policy_fields(s.policy, mean[0], 0)),
                ),
                (
                    self.pub_costs,
                    ROLLOUT_COSTS,
                    Float64MultiArray(data=[float(c) for c in ep.costs]),
                ),
            ):
                data = serialize_message(msg)
                pub.publish(data)
                if ep.bag is not None:
                    ep.bag.write(self.resolve_topic_name(topic), data, t_end)
            publish_bag = None
            if ep.bag is not None:
                ep.bag.update_metadata(
                    {
                        "noiseless_cost": cost,
                        "task_achieved": ok,
                        "rollouts_used": ep.snapshot["rollouts_used"],
                        "rollout_costs": ep.costs,
                    }
                )
                publish_bag = ep.bag.finish()  # the summary now; fsync and rename in the commit
            self.next_finalize += 1
            # the disk work off the event loop, in EpochCommit's order
            self.files.submit(self.commit, ep.index, publish_bag, *self._epoch_record(ep))
            # logged once the epoch's files are on disk: a run stopped after this line resumes after it
            self.files.submit(
                self.get_logger().info,
                f"epoch {ep.index:4d}: {ep.snapshot['rollouts_used']:5d} "
                f"rollouts, noiseless cost {cost:.4g}{' (task achieved)' if ok else ''}",
            )

    def _epoch_record(self, ep: Epoch) -> tuple[str, str]:
        """The epoch's history line and the checkpoint that covers it, encoded (EpochCommit writes them)."""
        s, ev = self.session, self.session.evaluations
        line = json.dumps(
            {
                "epoch": ep.index,
                "eval_rollouts": ev.eval_rollouts[-1],
                "noiseless_cost": ev.noiseless_cost[-1].tolist(),
                "success": ev.success[-1].tolist(),
                "errors": ev.errors[-1].tolist(),
                "mean": s.mean_history[-1].tolist(),
            }
        )
        return line + "\n", json.dumps(
            {
                "epoch": ep.index,
                "next_rollout_id": self.next_rollout_id,
                "t_floor": self.t_floor,
                "learner": encode_state(ep.snapshot),
                "history_lines": len(s.mean_history),
                "stats": dict(self.stats),
                "settings": self.settings,
            }
        )

    def _refuse_old_run(self) -> None:
        """A fresh run does not write into another run's folder: its bags and checkpoint stay."""
        bags, ck = finished_bags(self.out), (self.out / CHECKPOINT).exists()
        if bags or ck:
            what = ", ".join(
                ([CHECKPOINT] if ck else []) + ([f"{len(bags)} finished bag(s)"] if bags else [])
            )
            raise StartupError(
                f"{self.out} holds a run ({what}); resume:=true continues it, or choose another "
                "out_dir"
            )

    def _recover(self, covered: int) -> None:
        """Before a resume: clear an interrupted commit's leftovers (see run_files.recover_run_folder)."""
        past, removed = recover_run_folder(self.out, covered)
        self.replace_bags = set(past)
        for p in removed:
            self.get_logger().info(
                f"removed {p.relative_to(self.out)}, left by the interrupted run"
            )
        if past:
            self.get_logger().info(
                f"the checkpoint covers epochs up to {covered}; epoch(s) {sorted(past)} run again "
                "and their finished bags are replaced"
            )

    def _load_checkpoint(self) -> None:
        path = self.out / CHECKPOINT
        if not path.exists():
            self.get_logger().info(f"no checkpoint in {self.out}; starting afresh")
            return
        try:
            ck = json.loads(path.read_text())
        except (OSError, ValueError) as exc:
            raise StartupError(f"cannot read checkpoint {path}: {exc}") from None
        if ck.get("settings") != json.loads(json.dumps(self.settings)):
            raise StartupError(
                f"checkpoint {path} was written with other settings; refusing to resume"
            )
        s = self.session
        try:
            s.learner.load_state_dict(decode_state(ck["learner"]))
        except (KeyError, TypeError, ValueError) as exc:  # binascii.Error is a ValueError
            raise StartupError(
                f"checkpoint {path} holds no usable learner state: {exc!r}"
            ) from None
        keys = ("eval_rollouts", "noiseless_cost", "success", "errors")
        if "mean_history" in ck:  # written before session 5: the history inside the checkpoint
            ev, means = ck["evaluations"], ck["mean_history"]
            lines = [
                {"epoch": e, **{k: ev[k][e] for k in keys}, "mean": means[e]}
                for e in range(len(means))
            ]
        else:
            try:
                lines = read_json_lines(self.out / HISTORY, int(ck["history_lines"]))
            except (OSError, ValueError, KeyError) as exc:
                raise StartupError(
                    f"cannot read the run's history for checkpoint {path}: {exc}"
                ) from None
            if [ln["epoch"] for ln in lines] != list(range(len(lines))):
                raise StartupError(
                    f"{self.out / HISTORY} does not hold epochs 0 .. {len(lines) - 1} in order"
                )
            ev, means = {k: [ln[k] for ln in lines] for k in keys}, [ln["mean"] for ln in lines]
        # exactly the checkpoint's epochs: a line past it (that epoch runs again) goes, an old
        # checkpoint's history comes out of it
        atomic_write_text(self.out / HISTORY, "".join(json.dumps(ln) + "\n" for ln in lines))
        s.evaluations.eval_rollouts = list(ev["eval_rollouts"])
        s.evaluations.noiseless_cost = [np.array(c) for c in ev["noiseless_cost"]]
        s.evaluations.success = [np.array(c, bool) for c in ev["success"]]
        s.evaluations.errors = [np.array(c) for c in ev["errors"]]
        s.mean_history = [np.array(m) for m in means]
        self.next_epoch = self.next_finalize = ck["epoch"] + 1
        # Ids issued after the checkpoint may still be held by a worker that outlived the learner,
        # which obeys only higher ones (rollout_guard.StartGate): skip past them.
        self.next_rollout_id, self.t_floor = ck["next_rollout_id"] + RESUME_ID_GAP, ck["t_floor"]
        self.stats = ck.get("stats", self.stats)
        self.get_logger().info(
            f"resumed after epoch {ck['epoch']} ({s.learner.rollouts_used} rollouts)"
        )

    def _finish(self) -> None:
        from ..environment import environment

        s = self.session
        wall = time.monotonic() - self._t_begin  # before the in-process work below
        self.files.wait()  # the last epoch's bag, history line and checkpoint are on disk before the results
        results = {
            "task": self.settings["task"]["name"],
            "settings": self.settings,
            "algorithms": {self.algorithm: s.result()},
            "graph": {
                "workers": [w.ns or "/" for w in self.workers],
                "record": self.record,
                "wall_s": wall,
                "executor": self.executor_kind(),
                **self.stats,
                # system-wide CLOCK_MONOTONIC: another process can find the window in its samples
                "monotonic_window_s": [self._t_begin, self._t_begin + wall],
            },
            "environment": environment(),
        }
        atomic_write_json(self.out / RESULTS, results)
        if self.write_figures:
            from ..plotting import write_figures

            write_figures(results, {self.algorithm: s}, self.out)
        r = results["algorithms"][self.algorithm]
        self.get_logger().info(
            f"done: {s.learner.rollouts_used} rollouts, final noiseless cost "
            f"{r['final_noiseless_cost'][0]:.4g}, rollouts to task {r['rollouts_to_task'][0]}; "
            f"wrote {self.out / RESULTS}"
        )
        self.exit_code = 0

    def close_files(self) -> None:
        """Wait for the epoch commits still on their way (an interrupted run keeps every epoch it finished)."""
        files = getattr(self, "files", None)
        if files is not None:
            files.close()

    def destroy_node(self):
        for w in getattr(self, "workers", ()):
            w.destroy()  # the polled subscriptions are not in the node's list
        self.close_files()
        return super().destroy_node()


def main(args=None) -> int:
    return run_node(LearnerNode, args if args is not None else sys.argv)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
