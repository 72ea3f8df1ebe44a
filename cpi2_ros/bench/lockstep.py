"""The lockstep loop alone: long rollouts through the real simulator and controller nodes."""

from __future__ import annotations

import json
import subprocess
import sys
import time

import numpy as np

from .processes import pinned, reap, ros_env


def measure_lockstep(
    steps: int = 20000, repeats: int = 3, domain_id: int = 70, timeout: float = 120.0
) -> dict:
    """Measure the lockstep loop alone.

    ``repeats`` rollouts of ``steps`` steps each through the real simulator and controller nodes
    (pinned like a ``cpi2 run`` worker), driven by a bare process that sends one policy and one
    start and waits for the report.  Without rollout boundaries and learning, this is the graph's
    per-step cost, to set against the ping-pong.

    Returns ``steps_per_s`` (the median over the repeats) and the repeats' values.
    """
    from ..core.settings import load_settings
    from ..ros.launcher import pair_cpus, worker_commands

    env = ros_env(domain_id)
    cpus = pair_cpus(1)[0]
    peers = [
        subprocess.Popen(
            argv, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, **pinned(cpus)
        )
        for _, argv in worker_commands(load_settings("via-points"), "", False)
    ]
    try:
        drive = subprocess.run(
            [
                sys.executable,
                "-m",
                "cpi2_ros.bench",
                "--lockstep-driver",
                "--steps",
                str(steps),
                "--repeats",
                str(repeats),
            ],
            env=env,
            capture_output=True,
            text=True,
            timeout=timeout,
        )
    except subprocess.TimeoutExpired:
        drive = None
    finally:
        reap(peers)
    lines = [ln for ln in (drive.stdout if drive else "").splitlines() if ln.startswith("{")]
    if drive is None or drive.returncode != 0 or not lines:
        raise RuntimeError(
            "lockstep measurement failed: "
            f"{(drive.stderr if drive else 'timed out').strip()[-800:]}"
        )
    res = json.loads(lines[-1])
    res["pinned_cpus"] = sorted(cpus) if cpus else None
    res["pids"] = [p.pid for p in peers]
    return res


def _discover(node, publishers, timeout: float) -> bool:
    """Spin ``node`` until every publisher has a subscriber; False after ``timeout`` seconds."""
    import rclpy

    t0 = time.monotonic()
    while not all(p.get_subscription_count() for p in publishers):
        if time.monotonic() - t0 > timeout:
            return False
        rclpy.spin_once(node, timeout_sec=0.05)
    return True


class _Failed(Exception):
    """The driver gives up with exit status ``code`` (the message went to stderr)."""

    def __init__(self, code: int, message: str):
        super().__init__(message)
        self.code = code


def _one_rollout(node, pub_policy, pub_start, done: list, session, rid: int, steps: int) -> float:
    """Send rollout ``rid``'s policy and start, wait for its report.

    Return its steps/s (raises :class:`_Failed`).
    """
    import rclpy
    from std_msgs.msg import UInt64MultiArray

    from msg_helpers import pack_record, parse_done

    from ..core.policies import policy_fields
    from ..graph.rollout_guard import policy_check, start_record

    fields = policy_fields(session.policy, session.learner.mean[0], rid)
    fields["token"] = np.array([0.0])
    fields["check"] = np.array([policy_check(0, fields, session.policy.kind)])
    pub_policy.publish(pack_record(session.policy.kind, fields))
    t_pol = time.monotonic()
    while (
        time.monotonic() - t_pol < 0.3
    ):  # let the controller take the policy before the clock starts
        rclpy.spin_once(node, timeout_sec=0.01)
    t = time.perf_counter()
    pub_start.publish(UInt64MultiArray(data=start_record(0, rid, steps, 0, 0)))
    while len(done) < rid:
        rclpy.spin_once(node, timeout_sec=0.1)
        if time.perf_counter() - t > 60:
            raise _Failed(4, f"rollout {rid} did not finish")
    _, status, _, rows = parse_done(done[-1][1])
    if status != 0 or len(rows) != steps:
        raise _Failed(5, f"rollout {rid} ended with status {status} after {len(rows)} steps")
    return steps / (done[-1][0] - t)


def lockstep_driver(steps: int, repeats: int, discovery_timeout: float = 30.0) -> int:
    """Run the driving process of :func:`measure_lockstep`: print one JSON line.

    Return its exit status.
    """
    import rclpy
    from std_msgs.msg import Float64MultiArray, UInt64MultiArray

    from ..core.experiment import Session
    from ..core.settings import load_settings
    from ..graph.protocol import POLICY, ROLLOUT_DONE, ROLLOUT_START
    from ..ros.qos import EVENT_QOS, LATCHED_QOS

    settings = load_settings("via-points", overrides={"plant": {"duration": steps * 0.002}})
    session = Session(settings, "cpi2", [0])
    rclpy.init()
    node = rclpy.create_node("bench_lockstep_drive")
    pub_policy = node.create_publisher(Float64MultiArray, POLICY, LATCHED_QOS)
    pub_start = node.create_publisher(UInt64MultiArray, ROLLOUT_START, EVENT_QOS)
    done: list = []
    node.create_subscription(
        Float64MultiArray, ROLLOUT_DONE, lambda m: done.append((time.perf_counter(), m)), EVENT_QOS
    )
    if not _discover(node, (pub_policy, pub_start), discovery_timeout):
        print("no simulator and controller discovered", file=sys.stderr)
        return 3
    try:
        rates = [
            _one_rollout(node, pub_policy, pub_start, done, session, rid, steps)
            for rid in range(1, repeats + 1)
        ]
    except _Failed as exc:
        print(exc, file=sys.stderr)
        return exc.code
    print(
        json.dumps(
            {
                "steps": steps,
                "repeats": repeats,
                "steps_per_s": float(np.median(rates)),
                "steps_per_s_by_repeat": rates,
            }
        ),
        flush=True,
    )
    node.destroy_node()
    rclpy.shutdown()
    return 0
