"""The bare rclpy ping-pong the graph is measured against, one pair or several at once.

Each end is a process of its own (``python -m cpi2_ros.bench --pingpong-peer ROLE``, the nodes
of :mod:`cpi2_ros.bench.peers`); this module starts them, times them from outside and reaps
them.
"""

from __future__ import annotations

import json
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass

from .processes import CpuMonitor, pinned, reap, ros_env

#: Seconds from starting the ping-pong pairs to their drivers' first states: their start-up and
#: discovery take about 1 s here.
PAIRS_START_S = 3.0


def _peer_command(
    messages: bool, reliable: bool, reliable_subscriptions: bool, start_at: float | None
) -> list[str]:
    return [
        sys.executable,
        "-m",
        "cpi2_ros.bench",
        *(["--messages"] if messages else []),
        *(["--reliable"] if reliable else []),
        *(["--reliable-subscriptions"] if reliable_subscriptions else []),
        *([] if start_at is None else ["--start-at", repr(start_at)]),
        "--pingpong-peer",
    ]


@dataclass
class _PeerRun:
    drive: subprocess.Popen
    procs: list  # the driver, the echo and the recorder, those that ran
    out: str  # the driver's stdout and stderr
    err: str
    echo_log: str
    wall_s: float  # from starting the driver to reaping every peer
    monitor: CpuMonitor


def _run_peers(
    cmd, env, place, roundtrips, warmup, timeout, recorder, composed, rec_place=None
) -> _PeerRun:
    """Start the peers, wait for the driver, reap them all.

    ``place`` and ``rec_place``: the ``Popen`` keywords that pin the peers and the recorder.
    """
    with tempfile.TemporaryFile() as echo_err, CpuMonitor(0.05) as mon:
        echo = (
            None
            if composed
            else subprocess.Popen(
                [*cmd, "echo"], env=env, stdout=subprocess.DEVNULL, stderr=echo_err, **place
            )
        )
        rec = (
            subprocess.Popen(
                [*cmd, "record"],
                env=env,
                stdout=subprocess.DEVNULL,
                stderr=subprocess.DEVNULL,
                **(rec_place or {}),
            )
            if recorder
            else None
        )
        drive = subprocess.Popen(
            [
                *cmd,
                "both" if composed else "drive",
                "--roundtrips",
                str(roundtrips),
                "--warmup",
                str(warmup),
            ],
            env=env,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            **place,
        )
        t0 = time.monotonic()
        try:
            out, err = drive.communicate(timeout=timeout)
        except subprocess.TimeoutExpired:
            out, err = "", "timed out"
        finally:
            reap([p for p in (drive, echo, rec) if p is not None])
        t_ext = time.monotonic() - t0
        echo_err.seek(0)
        echo_log = echo_err.read().decode(errors="replace")
    return _PeerRun(
        drive, [p for p in (drive, echo, rec) if p is not None], out, err, echo_log, t_ext, mon
    )


def _cpu_figures(mon: CpuMonitor, res: dict, composed: bool, recorder: bool, n: int) -> dict:
    """Return the peers' CPU time per round trip in the timed window, and the machine's rest."""
    win = (res["t_timed_start"], res["t_timed_end"])
    roles = (
        {"both": "pingpong-peer both"}
        if composed
        else {"drive": "pingpong-peer drive", "echo": "pingpong-peer echo"}
    )
    if recorder:
        roles["record"] = "pingpong-peer record"
    cpu = mon.cpu_in_window(roles, *win)
    out = {"cpu_us_per_roundtrip": {k: 1e6 * v / n for k, v in cpu.items()}}
    busy = mon.machine_busy(*win)
    if busy is not None:
        out["other_cores_busy"] = max(busy - sum(cpu.values()) / max(win[1] - win[0], 1e-9), 0.0)
    return out


def measure_pingpong(
    roundtrips: int = 20000,
    warmup: int = 1000,
    domain_id: int = 60,
    executor: str | None = None,
    timeout: float = 120.0,
    recorder: bool = False,
    pin: bool = True,
    messages: bool = False,
    reliable: bool = False,
    reliable_subscriptions: bool = False,
    composed: bool = False,
    cpus: frozenset | None = None,
    start_at: float | None = None,
) -> dict:
    """Run a bare two-process rclpy ping-pong.

    The state goes as a Float64MultiArray of 7 doubles one way, an AccelStamped
    back (STEP_QOS; the graph's executor, spin loop, raw subscriptions and codecs: each message
    goes out as the bytes ``FixedLayout.pack`` builds, as the graph's do).  With ``messages``, the
    peers publish preallocated rclpy messages instead (rclpy converts and serializes them: the
    usual way).  Both ends are reaped before returning.  With ``recorder``, a third
    process takes both topics the way the learner records (raw subscriptions, spun), which
    prices the graph's second reader of every state and command.  With ``pin`` (default) the
    two peers share one CPU, as ``cpi2 run`` places a worker's simulator and controller
    (:func:`~cpi2_ros.ros.launcher.pair_cpus`); the recorder goes where the learner would
    (:func:`~cpi2_ros.ros.launcher.learner_cpus`: the CPUs the peers leave, if any).

    With ``composed``, both peers are nodes of one process on one executor, as in the composed
    worker (:mod:`cpi2_ros.ros.worker`).  ``cpus`` pins the peers there instead of the first
    worker's CPU, and ``start_at`` (a ``time.monotonic()``) holds the driver's first state back
    until then (see :func:`measure_pingpong_pairs`).

    Returns ``roundtrips_per_s`` and the latency quantiles, the executor, and the peers' ``pids``.
    """
    from ..ros.launcher import learner_cpus, pair_cpus

    env = ros_env(domain_id, **({} if executor is None else {"CPI2_EXECUTOR": executor}))
    reliable = (
        reliable or recorder
    )  # as the graph: recorded per-step topics are published reliably
    cmd = _peer_command(messages, reliable, reliable_subscriptions, start_at)
    if cpus is None:
        cpus = pair_cpus(1)[0] if pin else None
    rec_cpus = learner_cpus([cpus])
    rec_place = pinned(rec_cpus)
    run = _run_peers(
        cmd, env, pinned(cpus), roundtrips, warmup, timeout, recorder, composed, rec_place
    )
    lines = [ln for ln in run.out.splitlines() if ln.startswith("{")]
    if run.drive.returncode != 0 or not lines:
        echo = run.echo_log.strip()
        raise RuntimeError(
            f"ping-pong failed (driver status {run.drive.returncode}): {run.err.strip()[-800:]}"
            f"{' | echo: ' + echo[-400:] if echo else ''}"
        )
    res = json.loads(lines[-1])
    res.update(_cpu_figures(run.monitor, res, composed, recorder, roundtrips))
    res.update(
        external_wall_s=run.wall_s,
        pinned_cpus=sorted(cpus) if cpus else None,
        recorder_cpus=sorted(rec_cpus) if recorder and rec_cpus else None,
        pids=[p.pid for p in run.procs],
        composed=composed,
        publish="messages" if messages else "bytes",
        step_reliability="reliable" if reliable else "best_effort",
        subscription_reliability="reliable" if reliable_subscriptions else "best_effort",
        returncodes=[p.returncode for p in run.procs],
    )
    return res


def measure_pingpong_pairs(
    pairs: int = 2,
    roundtrips: int = 20000,
    warmup: int = 1000,
    domain_id: int = 71,
    timeout: float = 120.0,
) -> dict:
    """``pairs`` ping-pongs at once, each pinned as ``cpi2 run --workers pairs`` pins its workers.

    What the machine itself gives two lockstep pairs side by side, with no learner and no
    hand-overs: the ceiling that ``workers_speedup_2`` is to be read against.  Each pair has its
    own ``ROS_DOMAIN_ID`` (``domain_id + i``).  The drivers begin together, ``PAIRS_START_S``
    after the call (a pair that is not discovered by then begins when it is): started by
    discovery alone, pairs of short runs often ran one after the other.  Returns the pairs'
    ``roundtrips_per_s`` and their sum, and ``overlap``, the share of the shortest timed window
    during which all of them ran.
    """
    from concurrent.futures import ThreadPoolExecutor

    from ..ros.launcher import pair_cpus

    cpus = pair_cpus(pairs)
    start_at = time.monotonic() + PAIRS_START_S
    with ThreadPoolExecutor(pairs) as pool:
        runs = list(
            pool.map(
                lambda i: measure_pingpong(
                    roundtrips,
                    warmup,
                    domain_id=domain_id + i,
                    timeout=timeout,
                    pin=cpus[i] is not None,
                    cpus=cpus[i],
                    start_at=start_at,
                ),
                range(pairs),
            )
        )
    windows = [(r["t_timed_start"], r["t_timed_end"]) for r in runs]
    common = min(w[1] for w in windows) - max(w[0] for w in windows)
    shortest = min(w[1] - w[0] for w in windows)
    return {
        "pairs": pairs,
        "roundtrips_per_s": [r["roundtrips_per_s"] for r in runs],
        "roundtrips_per_s_sum": float(sum(r["roundtrips_per_s"] for r in runs)),
        "overlap": max(common, 0.0) / max(shortest, 1e-9),
        "pinned_cpus": [r["pinned_cpus"] for r in runs],
        "pids": [pid for r in runs for pid in r["pids"]],
        "returncodes": [c for r in runs for c in r["returncodes"]],
    }
