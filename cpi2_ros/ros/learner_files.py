"""The learner node's run folder and publications: resume, bag topics and records, results."""

from __future__ import annotations

import os
import time

import numpy as np
from rclpy.logging import LoggingSeverity
from std_msgs.msg import Float64, Float64MultiArray

from msg_helpers import MessageError
from msg_helpers.codec import RecordEncoder, float64_array_cdr, float64_cdr

from ..core.policies import policy_fields, structure_fields
from ..graph import protocol as P
from ..graph.recorder import RunFolderError, restore_history, rollout_block, rollout_records
from ..graph.rollout_guard import PolicyRecords, start_record
from ..graph.run_files import RESULTS, atomic_write_json
from ..graph.verifier import ReportVerifier
from .params import StartupError
from .qos import CLOCK_QOS, EVENT_QOS, LATCHED_QOS, POLICY_QOS, RELIABLE_STEP_QOS
from .step_records import STEP_KEYS, message_rows, step_rows

RESUME_ID_GAP = 1_000_000  # more than the rollouts an epoch can issue before its checkpoint

# per worker: key, type, the QoS its publisher offers (a replay offers the same); a recorded
# per-step topic is published reliably (see Worker.explain_unmatched)
WORKER_TOPICS = (
    ("state", "std_msgs/msg/Float64MultiArray", RELIABLE_STEP_QOS),
    ("command", "geometry_msgs/msg/AccelStamped", RELIABLE_STEP_QOS),
    ("stiffness", "std_msgs/msg/Float64MultiArray", RELIABLE_STEP_QOS),
    ("desired", "geometry_msgs/msg/PointStamped", RELIABLE_STEP_QOS),
    ("policy", "std_msgs/msg/Float64MultiArray", POLICY_QOS),
    ("start", "std_msgs/msg/UInt64MultiArray", EVENT_QOS),
    ("done", "std_msgs/msg/Float64MultiArray", EVENT_QOS),
)
LEARNER_PUBLISHERS = (  # topic, type, QoS
    (P.NOISELESS_COST, Float64, P.NOISELESS_COST, LATCHED_QOS),
    (P.LEARNED_POLICY, Float64MultiArray, P.LEARNED_POLICY, LATCHED_QOS),
    (P.ROLLOUT_COSTS, Float64MultiArray, P.ROLLOUT_COSTS, EVENT_QOS),
)
LEARNER_TOPICS = (
    (P.NOISELESS_COST, "std_msgs/msg/Float64", LATCHED_QOS),
    (P.LEARNED_POLICY, "std_msgs/msg/Float64MultiArray", LATCHED_QOS),
    (P.ROLLOUT_COSTS, "std_msgs/msg/Float64MultiArray", EVENT_QOS),
)


def start_run(node, resume: bool) -> None:
    """Resume from the checkpoint, or refuse another run's folder (StartupError)."""
    node.steps_at_start = 0  # the run's steps before this process (a resume's checkpoint)
    try:
        loaded = node.rec.load_checkpoint(node.settings) if resume else None
        if resume:
            past, removed = node.rec.recover(loaded[0]["epoch"] if loaded else -1)
        else:
            node.rec.refuse_old_run()
    except RunFolderError as exc:
        raise StartupError(str(exc)) from None
    if resume:
        log = node.get_logger().info
        for path in removed:
            log(f"removed {path.relative_to(node.out)}, left by the interrupted run")
        if past:
            log(
                f"the checkpoint covers epochs up to {loaded[0]['epoch'] if loaded else -1}; "
                f"epoch(s) {sorted(past)} run again and their finished bags are replaced"
            )
    if loaded is None:
        if resume:
            node.get_logger().info(f"no checkpoint in {node.out}; starting afresh")
        node.rec.forget_history()
        return
    ck, lines = loaded
    try:
        node.session.learner.load_state_dict(ck["learner"])
    except (KeyError, TypeError, ValueError) as exc:
        raise StartupError(
            f"checkpoint in {node.out} holds no usable learner state: {exc!r}"
        ) from None
    restore_history(node.session, lines)
    node.book.next_epoch = node.book.next_finalize = ck["epoch"] + 1
    # Ids issued after the checkpoint may still be held by a worker that outlived the
    # learner, which obeys only higher ones (rollout_guard.StartGate): skip past them.
    node.sched.next_rollout_id = ck["next_rollout_id"] + RESUME_ID_GAP
    node.sched.t_floor = ck["t_floor"]
    node.stats = ck.get("stats", node.stats)
    node.steps_at_start = node.stats.get("steps", 0)
    node.sched.reruns = node.stats.get("reruns", 0)
    node.get_logger().info(
        f"resumed after epoch {ck['epoch']} ({node.session.learner.rollouts_used} rollouts)"
    )


def make_verifier(node) -> ReportVerifier:
    """Return the node's report checker, its kernels loaded (a first report does not wait)."""
    s = node.session
    verifier = ReportVerifier(
        s.policy, s.plant, s.x0, s.v0, node.n_steps, node.dt_ns, node.bounds.max_acceleration
    )
    verifier.warm_up()
    return verifier


def prepare_records(node, jobs) -> None:
    """Give the jobs without one their policy record but its rollout id (``job.record``).

    One batch: an epoch's rollouts (and its evaluation) are known before the first is handed
    out, and a re-run keeps its job's record.
    """
    jobs = [job for job in jobs if job.record is None]
    if not jobs:
        return
    if getattr(node, "_records", None) is None:
        policy = node.session.policy
        node._records = PolicyRecords(policy, node.p.run_token, structure_fields(policy))
    records = node._records
    for job, record in zip(jobs, records.prepare(np.array([j.theta for j in jobs]))):
        job.record = record
    # the bytes before a record's numbers: made again only for a new layout, which comes with
    # a new ``records.fields``
    if getattr(node, "_prefix_fields", None) is not records.fields:
        node._policy_prefix = node._policy_enc.prefix(records.kind, records.fields)
        node._prefix_fields = records.fields


def rollout_messages(node, send) -> tuple[bytes, bytes]:
    """Serialize the policy record and start event of a scheduler ``Send``, with their checks."""
    job = send.job
    if job.record is None:
        prepare_records(node, [job])
    numbers = node._records.finish(job.record, send.rollout_id)
    start = start_record(
        node.p.run_token, send.rollout_id, node.n_steps, send.t_floor, int(send.queued)
    )
    return node._policy_prefix + numbers, node._start_enc.pack(*start)


def rebuilt_steps(node, w) -> tuple[str, ...]:
    """Return the per-step topics of ``w`` rebuilt from its reports (``record`` has 'steps')."""
    if "steps" not in node.record:
        return ()
    return tuple(k for k in STEP_KEYS if k not in w.recorded)


def bag_topics(node) -> tuple:
    """Every topic of an epoch's bag: (name, type, QoS), in the order they are added.

    Built once: the workers' topics and ``record`` stay those of the node's start, and the
    recorder takes the same tuple again without comparing it (EpochRecorder.open).
    """
    topics = getattr(node, "_bag_topics", None)
    if topics is None:
        topics = node._bag_topics = tuple(_bag_topics(node))
    return topics


def _bag_topics(node) -> list:
    out = []
    for w in node.workers:
        steps = (*w.recorded, *rebuilt_steps(node, w))
        out += [
            (w.topics[k], typ, qos)
            for k, typ, qos in WORKER_TOPICS
            if k in steps or k in ("policy", "start", "done")
        ]
        if "clock" in node.record:
            out.append((w.clock_topic, "rosgraph_msgs/msg/Clock", CLOCK_QOS))
    return out + [(node.resolve_topic_name(t), typ, qos) for t, typ, qos in LEARNER_TOPICS]


def rollout_bag_records(node, w, job, traj, records: dict):
    """Return a checked rollout's bag records: policy, start, steps, clocks, report.

    The steps are the recorded per-step messages and, with 'steps' in ``record``, the others
    rebuilt from the checked trajectory ``traj``.  With per-step messages of one size a topic,
    the records come as one block (:func:`~cpi2_ros.graph.recorder.rollout_block`), which
    holds ``traj``'s arrays, not copies, until the epoch's bag is written: nothing changes
    them after the check.
    """
    t, dt = records["t"], node.dt_ns
    topics, (policy, start) = w.topics, job.data["sent"]
    if len(records) == 1 and "clock" not in node.record and not rebuilt_steps(node, w):
        # the report alone: rollout_records' three records, made directly
        t0 = t[0]
        return [
            (topics["policy"], policy, t0),
            (topics["start"], start, t0),
            (topics["done"], job.data["done"], t[-1] + dt),
        ]
    clocks = node.steps.clocks(w, {*t, t[-1] + dt}, t[-1] + dt) if "clock" in node.record else []
    rebuilt, stamps = rebuilt_steps(node, w), t
    if rebuilt:
        stamps = np.fromiter(t, np.int64, len(t))  # from a list: a third faster than asarray
        made = step_rows(
            job.rollout_id,
            job.data["report"][1][:, 0],
            stamps,
            traj.x[0],
            traj.v[0],
            traj.a[0],
            traj.K[0],
            traj.x_ref[0],
            keys=rebuilt,
            lazy=True,
        )
        records = {**records, **made}
    head = [(topics["policy"], policy), (topics["start"], start)]
    steps = [(w.topics[k], records[k]) for k, _, _ in WORKER_TOPICS if k in records]
    tail = (w.topics["done"], job.data["done"])
    rows = [message_rows(m, len(t)) for _, m in steps]
    if steps and all(r is not None for r in rows):
        steps = [(topic, r) for (topic, _), r in zip(steps, rows)]
        return rollout_block(head, stamps, steps, clocks, w.clock_topic, tail, dt)
    steps = [
        (topic, [r.tobytes() for r in np.asarray(m)] if hasattr(m, "shape") else m)
        for topic, m in steps
    ]
    return rollout_records(head, t, steps, clocks, w.clock_topic, tail, dt)


def finalize_epoch(node, ep) -> None:
    """Publish the epoch's results and hand its files to the recorder."""
    cost, ok, mean = node.book.result(ep)
    t_end = int(max(node.sched.t_floor, 1))
    policy = node.session.policy
    if getattr(node, "_learned_enc", None) is None:  # its own: the layout differs a rollout's
        node._learned_enc, node._learned_structure = RecordEncoder(), structure_fields(policy)
        node._learner_topics = {t: node.resolve_topic_name(t) for t, *_ in LEARNER_PUBLISHERS}
    fields = policy_fields(policy, mean[0], 0, node._learned_structure)
    learned = node._learned_enc.encode(policy.kind, fields)
    out = []
    for topic, data in (  # serialized once: the same bytes are published and recorded
        (P.NOISELESS_COST, float64_cdr(cost)),
        (P.LEARNED_POLICY, learned),
        (P.ROLLOUT_COSTS, float64_array_cdr(ep.costs)),
    ):
        node.pubs[topic].publish(data)
        out.append((node._learner_topics[topic], data, t_end))
    extra = {
        "next_rollout_id": node.sched.next_rollout_id,
        "t_floor": node.sched.t_floor,
        "stats": {**node.stats, "reruns": node.sched.reruns},
        "settings": node.settings,
    }
    line, checkpoint = node.book.files(ep, extra)
    used = ep.snapshot["rollouts_used"]
    meta = {"noiseless_cost": cost, "task_achieved": ok, "rollouts_used": used}
    text = (
        f"epoch {ep.index:4d}: {used:5d} rollouts, noiseless cost {cost:.4g}"
        f"{' (task achieved)' if ok else ''}"
    )
    if getattr(node, "_epoch_log", None) is None:
        node._epoch_log = epoch_logger(node.get_logger())
    # logged once the epoch's files are on disk: a run stopped after it resumes after it
    node.rec.finish(
        ep.index,
        out,
        {**meta, "rollout_costs": ep.costs},
        line,
        checkpoint,
        lambda: node._epoch_log(text),
    )


def epoch_logger(logger):
    """Return ``log(text)``: ``logger.info(text)`` with its caller given, not looked up.

    rclpy's ``info`` finds its caller's file and line with ``inspect.getframeinfo`` on every
    call, which reads the source file (about 0.4 ms a line, once an epoch); the epoch line
    comes from :func:`finalize_epoch` alone, so its caller is given once.  The line goes
    through the same rcutils call, to the console, ``/rosout`` and the log file, and only
    while the logger is enabled for INFO (its level may change during the run).
    """
    try:
        from rclpy.impl.implementation_singleton import rclpy_implementation as rcl

        enabled, emit = rcl.rclpy_logging_logger_is_enabled_for, rcl.rclpy_logging_rcutils_log
    except (ImportError, AttributeError):  # an rclpy without these bindings: its own call
        return logger.info
    name, info = logger.name, LoggingSeverity.INFO
    where = ("finalize_epoch", os.path.abspath(__file__), finalize_epoch.__code__.co_firstlineno)

    def log(text: str) -> None:
        if enabled(name, info):
            emit(info, name, text, *where)

    return log


def finish_run(node) -> None:
    """Write results.json (and the figures) once the last epoch's files are on disk."""
    from ..environment import environment

    s, alg = node.session, node.algorithm
    node.rec.wait()
    wall = time.monotonic() - node._t_begin  # with the last files on disk, before what follows
    results = {
        "task": node.settings["task"]["name"],
        "settings": node.settings,
        "algorithms": {alg: s.result()},
        "graph": {
            "workers": [w.ns or "/" for w in node.workers],
            "record": node.record,
            "wall_s": wall,
            "executor": node.executor_kind(),
            **node.stats,
            # the steps of this process, in wall_s (stats count the whole run, resumes included)
            "steps_this_process": node.stats["steps"] - node.steps_at_start,
            "reruns": node.sched.reruns,
            # system-wide CLOCK_MONOTONIC: another process can find the window in its samples
            "monotonic_window_s": [node._t_begin, node._t_begin + wall],
        },
        "environment": environment(),
    }
    atomic_write_json(node.out / RESULTS, results)
    if node.p.write_figures:
        from ..plotting import write_figures

        write_figures(results, {alg: s}, node.out)
    r = results["algorithms"][alg]
    node.get_logger().info(
        f"done: {s.learner.rollouts_used} rollouts, final noiseless cost "
        f"{r['final_noiseless_cost'][0]:.4g}, rollouts to task {r['rollouts_to_task'][0]}; "
        f"wrote {node.out / RESULTS}"
    )
    node.exit_code = 0


def workers_discovered(node, now: float) -> bool:
    """Tell whether every worker is ready (then the run starts); give up after the timeout."""
    if all(w.ready() for w in node.workers):
        node._started = True
        node.get_logger().info(f"workers discovered after {now - node._t_begin:.1f} s")
        node._t_begin = now
        return True
    if now - node._t_begin > node.p.discovery_timeout:
        node.get_logger().error(
            f"no complete worker after {node.p.discovery_timeout} s; check the namespaces "
            f"{[w.ns or '/' for w in node.workers]} and ROS_DOMAIN_ID"
        )
        node.exit_code = 3
    return False


def log_ended(node, rollout_id: int, status: int) -> None:
    """Warn that a rollout reported another status than ``DONE_OK`` (it runs again)."""
    node.get_logger().warning(
        f"rollout {rollout_id} ended: {P.DONE_STATUS.get(status, status)}; re-running it"
    )


def log_stall(node, st) -> None:
    """Warn that a silent rollout (a scheduler ``Stall``) runs again."""
    median = "unmeasured" if st.median is None else f"{st.median:.3g} s"
    node.get_logger().warning(
        f"rollout {st.job.rollout_id} on {node.workers[st.worker].ns or '/'} silent for "
        f"{st.limit:.3g} s (median rollout {median}, attempt {st.job.attempts}); re-running it"
    )


def decode_report(node, w, job, data: bytes):
    """Return ``(rollout_id, status, final, rows)`` of ``job``'s report, else None (counted)."""
    try:
        rid, status, final, rows = node._done_decoder.decode(data)
    except MessageError as exc:
        node.diag.reject("done_layout", str(exc))
        return None
    if job is None or rid != job.rollout_id:
        node.diag.reject(
            "done_unexpected",
            f"rollout/done for rollout {rid} on {w.ns or '/'} matches no running rollout",
        )
        return None
    if "report" in job.data:
        node.diag.reject("done_duplicate", f"second rollout/done for rollout {job.rollout_id}")
        return None
    return rid, status, final, rows
