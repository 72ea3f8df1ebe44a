"""What the learner node writes: the bags' topics, a rollout's bag records, the run's results."""

from __future__ import annotations

import time

from ..graph import protocol as P
from ..graph.recorder import rollout_records
from ..graph.run_files import RESULTS, atomic_write_json
from .qos import CLOCK_QOS, EVENT_QOS, LATCHED_QOS, POLICY_QOS, RELIABLE_STEP_QOS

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
LEARNER_TOPICS = (
    (P.NOISELESS_COST, "std_msgs/msg/Float64", LATCHED_QOS),
    (P.LEARNED_POLICY, "std_msgs/msg/Float64MultiArray", LATCHED_QOS),
    (P.ROLLOUT_COSTS, "std_msgs/msg/Float64MultiArray", EVENT_QOS),
)


def bag_topics(node) -> list:
    """Every topic of an epoch's bag: (name, type, QoS), in the order they are added."""
    out = []
    for w in node.workers:
        out += [
            (w.topics[k], typ, qos)
            for k, typ, qos in WORKER_TOPICS
            if k in w.recorded or k in ("policy", "start", "done")
        ]
        if "clock" in node.record:
            out.append((w.clock_topic, "rosgraph_msgs/msg/Clock", CLOCK_QOS))
    return out + [(node.resolve_topic_name(t), typ, qos) for t, typ, qos in LEARNER_TOPICS]


def rollout_bag_records(node, w, job, records: dict) -> list:
    """Return a checked rollout's bag records: policy, start, recorded steps, clocks, report."""
    t, dt = records["t"], node.dt_ns
    clocks = node.steps.clocks(w, {*t, t[-1] + dt}, t[-1] + dt) if "clock" in node.record else []
    return rollout_records(
        [(w.topics["policy"], job.data["sent"][0]), (w.topics["start"], job.data["sent"][1])],
        t,
        [(w.topics[k], records[k]) for k in w.recorded],
        clocks,
        w.clock_topic,
        (w.topics["done"], job.data["done"]),
        dt,
    )


def finish_run(node) -> None:
    """Write results.json (and the figures) once the last epoch's files are on disk."""
    from ..environment import environment

    s, alg = node.session, node.algorithm
    wall = time.monotonic() - node._t_begin  # before the in-process work below
    node.rec.wait()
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
