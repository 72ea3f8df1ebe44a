"""``cpi2 bench``: every throughput figure of the project, measured back to back in one run.

:func:`run_bench` returns one dict (the CLI prints it as JSON; progress goes to stderr):

* in-process: ``numba_compile_s`` (the warm-up compile, excluded from the rest),
  ``inprocess_rollouts_per_s`` (one :func:`~cpi2_ros.core.engine.rollout` call on 10 seeds x 60
  C-DMP rollouts, repeated), ``reproduce_via_points_wall_s`` (the whole
  :func:`~cpi2_ros.core.experiment.reproduce` of the via-point task, nothing excluded) and,
  unless ``quick``, ``reproduce_via_points_wall_s_numpy`` (the same with the numpy engine);
* ROS 2 (unless ``inprocess_only``), in 10 rounds (1 if ``quick``; ``rounds`` sets it) of: a ping-pong, the 1- or
  2-worker graph run, a ping-pong, the other graph run, a ping-pong, the lockstep loop, a
  ping-pong, two ping-pongs at once, a ping-pong (the graphs in alternating order); each figure is the median over the rounds, and
  each ratio is taken against the mean of the two ping-pongs right around what it compares (a
  shared machine drifts from second to second):
  ``rclpy_pingpong_roundtrips_per_s`` (a bare two-process rclpy ping-pong with the lockstep's
  message types, QoS, executor, spin loop, raw subscriptions and codecs: serialized bytes out),
  ``rclpy_pingpong_messages_roundtrips_per_s`` and ``graph_vs_pingpong_messages`` (the same
  ping-pong publishing rclpy messages, measured last in each round),
  ``graph_steps_per_s`` and ``graph_s_per_rollout`` (the three-node graph through
  :func:`~cpi2_ros.ros.launcher.run_graph`, 150 rollouts), ``graph_vs_pingpong``,
  ``bag_bytes_per_step``, ``bag_payload_bytes_per_step``, ``workers_speedup_2``,
  ``graph_2_workers_vs_pingpong`` (the 2-worker graph's steps/s against its ping-pongs), the CPU time
  each process spends per step, ``lockstep_steps_per_s`` and ``lockstep_vs_pingpong`` (the
  loop alone: 20,000-step rollouts through the same simulator and controller nodes, driven by a
  bare process, :func:`measure_lockstep`), ``pingpong_2_pairs_scaling`` (two ping-pongs at once,
  pinned as two workers are, against one: :func:`measure_pingpong_pairs`) and
  ``workers_speedup_2_vs_pingpong_2_pairs`` (``workers_speedup_2`` against that, per round),
  and the per-round values (``*_by_round``);
  ``*_per_step_topics`` figures repeat the 1-worker graph with the learner also recording
  the per-step ``state`` and ``command`` topics (``cpi2 run --record state command``),
  against ``rclpy_pingpong_recorded_roundtrips_per_s`` (the ping-pong with a third process
  recording both topics as that learner does) in ``graph_vs_recorded_pingpong``;
  ``rclpy_pingpong_reliable_roundtrips_per_s`` is the ping-pong with reliable publishers and
  subscriptions (the graph's per-step QoS until session 6; since then best effort).  The
  ping-pong peers share one CPU, as ``cpi2 run`` pins a worker's simulator and controller;
  unless ``quick``, ``*_unpinned`` figures repeat the ping-pong and the 1-worker graph without
  any CPU affinity; ``graph_composed_steps_per_s``, ``graph_composed_2_workers_steps_per_s``,
  ``graph_composed_vs_graph`` and ``graph_composed_vs_pingpong_composed`` measure
  ``cpi2 run --compose`` (each worker's two nodes in one process) once, against a ping-pong
  whose two nodes share one process (``rclpy_pingpong_composed_roundtrips_per_s``);
* ``executor``, ``machine`` and ``workload`` (what was run, so that quick and full runs are
  never confused).

Every ROS process gets its own ``ROS_DOMAIN_ID`` (``domain_base`` + 0..12, default 60..72) with
localhost discovery, and is reaped before the function returns.

``python -m cpi2_ros.bench --pingpong-peer echo|drive`` is one end of the ping-pong.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import signal
import subprocess
import sys
import tempfile
import threading
import time
from contextlib import contextmanager
from pathlib import Path

import numpy as np

PING, PONG = "bench/state", "bench/command"


def _log(msg: str) -> None:
    print(f"cpi2 bench: {msg}", file=sys.stderr, flush=True)


# ---------------------------------------------------------------------------------- machine


def _version(*dists: str) -> str | None:
    from importlib import metadata

    for d in dists:
        try:
            return metadata.version(d)
        except metadata.PackageNotFoundError:
            continue
    return None


def _cpu_model() -> str | None:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or None


def machine_info() -> dict:
    """Cores, CPU, Python, rclpy, numpy and numba versions, the RMW and the load."""
    import numpy

    try:
        import psutil

        physical = psutil.cpu_count(logical=False)
    except ImportError:  # pragma: no cover - psutil is a test dependency
        physical = None
    info = {"cores": os.cpu_count(), "physical_cores": physical, "cpu": _cpu_model(),
            "platform": platform.platform(), "python": platform.python_version(),
            "rclpy": _version("ros-rclpy", "rclpy"), "numpy": numpy.__version__, "numba": _version("numba"),
            "rmw_implementation": os.environ.get("RMW_IMPLEMENTATION", "rmw_fastrtps_cpp (default)"),
            "loadavg_at_start": list(os.getloadavg()) if hasattr(os, "getloadavg") else None, "git": _git_state()}
    return info


def configured_executor() -> str:
    """The executor the graph's nodes will build (see :func:`cpi2_ros.ros.common.make_executor`)."""
    if os.environ.get("CPI2_EXECUTOR", "events") != "single":
        try:
            from rclpy.experimental import EventsExecutor  # noqa: F401

            return "EventsExecutor"
        except ImportError:  # pragma: no cover
            pass
    return "SingleThreadedExecutor"


def graph_executors() -> dict:
    """The executor each graph node builds: ``CPI2_EXECUTOR`` and the node class's ``executor_kind``."""
    import importlib

    env = configured_executor()
    out = {}
    for role, module, cls in (("simulator", "simulator_node", "SimulatorNode"),
                              ("controller", "impedance_controller_node", "ImpedanceControllerNode"),
                              ("learner", "learner_node", "LearnerNode")):
        try:
            kind = getattr(getattr(importlib.import_module(f"cpi2_ros.ros.{module}"), cls), "executor_kind", "events")
        except Exception as exc:  # noqa: BLE001 - report, do not fail the bench
            out[role] = f"unknown ({type(exc).__name__})"
            continue
        if callable(kind):  # decided per instance, from its parameters: say so rather than guess
            out[role] = f"per instance ({cls}.executor_kind); {env} unless it returns 'single'"
        else:
            out[role] = "SingleThreadedExecutor" if kind == "single" else env
    return out


def _git_state() -> str | None:
    try:
        r = subprocess.run(["git", "describe", "--always", "--dirty"], cwd=Path(__file__).resolve().parent,
                           capture_output=True, text=True, timeout=5)
        return r.stdout.strip() or None
    except (OSError, subprocess.SubprocessError):
        return None


# ---------------------------------------------------------------------------------- in-process


def measure_numba_compile() -> float | None:
    """Seconds of the engine's first (compiling) call; None without numba."""
    from .core.engine import numba_available, rollout
    from .core.dynamics import PointMass
    from .core.policies import Schedules

    if not numba_available():
        return None
    z = np.zeros((1, 2, 2))
    sch = Schedules(x_ref=z, v_ref=z.copy(), K=np.zeros((1, 2, 2, 2)))
    t0 = time.perf_counter()
    rollout(sch, 1.0, PointMass(1.0, 1.0, 0.002), [0.0, 0.0], [0.0, 0.0], "numba")
    return time.perf_counter() - t0


def measure_inprocess_rollouts(seeds: int = 10, per_seed: int = 60, repeats: int = 10,
                               engine: str = "auto") -> dict:
    """Rollouts/s of one batched engine call (seeds x per_seed C-DMP rollouts), median of ``repeats``."""
    from .core.engine import rollout
    from .core.experiment import Session
    from .core.settings import load_settings

    s = Session(load_settings("via-points"), "cpi2", list(range(seeds)))
    rng = np.random.default_rng(0)
    thetas = s.theta0[None] + rng.standard_normal((seeds * per_seed, s.theta0.size)) * np.abs(s.theta0).mean() * 0.1
    t0 = time.perf_counter()
    sch = s.policy.schedules(thetas)
    sched_s = time.perf_counter() - t0
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        rollout(sch, s.policy.kappa, s.plant, s.x0, s.v0, engine)
        times.append(time.perf_counter() - t0)
    b = thetas.shape[0]
    med = float(np.median(times))
    return {"rollouts_per_s": b / med, "batch": b, "repeats": repeats, "call_s_median": med,
            "call_s_min": float(min(times)), "schedules_s": sched_s}


def measure_reproduce(engine: str = "auto", quick: bool = False) -> dict:
    """Wall time of the full ``reproduce(load_settings("via-points"))`` (smaller when quick)."""
    from .core.experiment import reproduce
    from .core.settings import load_settings

    ov = {"experiment": {"engine": engine}}
    if quick:
        ov["experiment"].update(seeds=2, rollouts=200)
    settings = load_settings("via-points", overrides=ov)
    ex = settings["experiment"]
    t0 = time.perf_counter()
    reproduce(settings)
    wall = time.perf_counter() - t0
    return {"wall_s": wall, "algorithms": list(ex["algorithms"]), "seeds": ex["seeds"], "rollouts": ex["rollouts"],
            "engine": engine}


# ---------------------------------------------------------------------------------- processes


@contextmanager
def _localhost_discovery():
    """run_graph copies os.environ: force localhost discovery for the processes it starts."""
    old = os.environ.get("ROS_AUTOMATIC_DISCOVERY_RANGE")
    os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    try:
        yield
    finally:
        if old is None:
            os.environ.pop("ROS_AUTOMATIC_DISCOVERY_RANGE", None)
        else:
            os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = old


def _env(domain_id: int, **extra) -> dict:
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain_id), ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST",
               PYTHONUNBUFFERED="1")
    env.update({k: str(v) for k, v in extra.items()})
    return env


def reap(procs, timeout: float = 5.0) -> None:
    """SIGINT, then SIGTERM, then SIGKILL; wait for every process."""
    live = [p for p in procs if p.poll() is None]
    for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGKILL):
        for p in live:
            try:
                p.send_signal(sig)
            except ProcessLookupError:
                pass
        end = time.monotonic() + timeout
        while live and time.monotonic() < end:
            live = [p for p in live if p.poll() is None]
            time.sleep(0.02)
        if not live:
            break
    for p in procs:
        p.wait()


class CpuMonitor:
    """Samples the CPU time of this process's descendants, so that a role's steady-state CPU
    can be read over a time window (process start-up excluded)."""

    def __init__(self, period: float = 0.1):
        self.period = period
        self.samples: dict[int, tuple[str, list[tuple[float, float]]]] = {}
        self.system: list[tuple[float, float]] = []  # busy CPU seconds of the whole machine
        self._stop = threading.Event()
        self._thread = None

    def __enter__(self):
        try:
            import psutil
        except ImportError:  # pragma: no cover
            return self
        me = psutil.Process()

        def loop():
            while not self._stop.is_set():
                now = time.monotonic()
                st = psutil.cpu_times()
                self.system.append((now, st.user + st.nice + st.system + getattr(st, "irq", 0.0)
                                    + getattr(st, "softirq", 0.0) + getattr(st, "steal", 0.0)))
                for c in me.children(recursive=True):
                    try:
                        ct = c.cpu_times()
                        # re-read: right after fork, before exec, a child still shows our command line
                        cmd = " ".join(c.cmdline())
                        series = self.samples[c.pid][1] if c.pid in self.samples else []
                        self.samples[c.pid] = (cmd, series)
                        series.append((now, ct.user + ct.system))
                    except Exception:  # noqa: BLE001 - the process may be gone or a zombie
                        continue
                self._stop.wait(self.period)

        self._thread = threading.Thread(target=loop, daemon=True)
        self._thread.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        if self._thread is not None:
            self._thread.join()

    def cpu_in_window(self, roles: dict[str, str], t0: float, t1: float) -> dict[str, float]:
        """CPU seconds per role (a substring of the command line) between monotonic t0 and t1."""
        out = {r: 0.0 for r in roles}
        for cmd, series in self.samples.values():
            role = next((r for r, key in roles.items() if key in cmd), None)
            if role is None or not series:
                continue
            out[role] += _interp(series, t1) - _interp(series, t0)
        return out

    def machine_busy(self, t0: float, t1: float) -> float | None:
        """Cores the whole machine kept busy between t0 and t1 (ours and everybody else's)."""
        if len(self.system) < 2 or t1 <= t0:
            return None
        return (_interp(self.system, t1) - _interp(self.system, t0)) / (t1 - t0)


def _interp(series, t):
    """CPU time at t, held flat outside the sampled range."""
    if t <= series[0][0]:
        return series[0][1]
    for (ta, ca), (tb, cb) in zip(series, series[1:]):
        if ta <= t <= tb:
            return ca + (cb - ca) * (t - ta) / max(tb - ta, 1e-9)
    return series[-1][1]


# ---------------------------------------------------------------------------------- lockstep


def measure_lockstep(steps: int = 20000, repeats: int = 3, domain_id: int = 70, timeout: float = 120.0) -> dict:
    """The lockstep loop alone: ``repeats`` rollouts of ``steps`` steps each through the real
    simulator and controller nodes (pinned like a ``cpi2 run`` worker), driven by a bare
    process that sends one policy and one start and waits for the report.  Without rollout
    boundaries and learning, this is the graph's per-step cost, to set against the ping-pong.

    Returns ``steps_per_s`` (the median over the repeats) and the repeats' values.
    """
    from .core.settings import load_settings
    from .ros.launcher import pair_cpus, worker_commands

    env = _env(domain_id)
    cpus = pair_cpus(1)[0]
    place = {"preexec_fn": (lambda: os.sched_setaffinity(0, cpus))} if cpus else {}
    peers = [subprocess.Popen(argv, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, **place)
             for _, argv in worker_commands(load_settings("via-points"), "", False)]
    try:
        drive = subprocess.run([sys.executable, "-m", "cpi2_ros.bench", "--lockstep-driver", "--steps", str(steps),
                                "--repeats", str(repeats)], env=env, capture_output=True, text=True, timeout=timeout)
    except subprocess.TimeoutExpired:
        drive = None
    finally:
        reap(peers)
    lines = [ln for ln in (drive.stdout if drive else "").splitlines() if ln.startswith("{")]
    if drive is None or drive.returncode != 0 or not lines:
        raise RuntimeError(f"lockstep measurement failed: {(drive.stderr if drive else 'timed out').strip()[-800:]}")
    res = json.loads(lines[-1])
    res["pinned_cpus"] = sorted(cpus) if cpus else None
    res["pids"] = [p.pid for p in peers]
    return res


def _lockstep_driver(steps: int, repeats: int, discovery_timeout: float = 30.0) -> int:
    import rclpy
    from std_msgs.msg import Float64MultiArray, UInt64MultiArray

    from msg_helpers import pack_record, parse_done

    from .core.experiment import Session
    from .core.policies import policy_fields
    from .core.settings import load_settings
    from .ros.common import EVENT_QOS, LATCHED_QOS, ROLLOUT_DONE, ROLLOUT_START, POLICY
    from .ros.rollout_guard import policy_check, start_record

    settings = load_settings("via-points", overrides={"plant": {"duration": steps * 0.002}})
    session = Session(settings, "cpi2", [0])
    rclpy.init()
    node = rclpy.create_node("bench_lockstep_drive")
    pub_policy = node.create_publisher(Float64MultiArray, POLICY, LATCHED_QOS)
    pub_start = node.create_publisher(UInt64MultiArray, ROLLOUT_START, EVENT_QOS)
    done: list = []
    node.create_subscription(Float64MultiArray, ROLLOUT_DONE, lambda m: done.append((time.perf_counter(), m)),
                             EVENT_QOS)
    t0 = time.monotonic()
    while not (pub_policy.get_subscription_count() and pub_start.get_subscription_count()):
        if time.monotonic() - t0 > discovery_timeout:
            print("no simulator and controller discovered", file=sys.stderr)
            return 3
        rclpy.spin_once(node, timeout_sec=0.05)
    rates = []
    for rid in range(1, repeats + 1):
        fields = policy_fields(session.policy, session.learner.mean[0], rid)
        fields["token"] = np.array([0.0])
        fields["check"] = np.array([policy_check(0, fields, session.policy.kind)])
        pub_policy.publish(pack_record(session.policy.kind, fields))
        t_pol = time.monotonic()
        while time.monotonic() - t_pol < 0.3:  # let the controller take the policy before the clock starts
            rclpy.spin_once(node, timeout_sec=0.01)
        t = time.perf_counter()
        pub_start.publish(UInt64MultiArray(data=start_record(0, rid, steps, 0, 0)))
        while len(done) < rid:
            rclpy.spin_once(node, timeout_sec=0.1)
            if time.perf_counter() - t > 60:
                print(f"rollout {rid} did not finish", file=sys.stderr)
                return 4
        _, status, _, rows = parse_done(done[-1][1])
        if status != 0 or len(rows) != steps:
            print(f"rollout {rid} ended with status {status} after {len(rows)} steps", file=sys.stderr)
            return 5
        rates.append(steps / (done[-1][0] - t))
    print(json.dumps({"steps": steps, "repeats": repeats, "steps_per_s": float(np.median(rates)),
                      "steps_per_s_by_repeat": rates}), flush=True)
    node.destroy_node()
    rclpy.shutdown()
    return 0


# ---------------------------------------------------------------------------------- ping-pong


def measure_pingpong(roundtrips: int = 20000, warmup: int = 1000, domain_id: int = 60, executor: str | None = None,
                     timeout: float = 120.0, recorder: bool = False, pin: bool = True, messages: bool = False,
                     reliable: bool = False, reliable_subscriptions: bool = False, composed: bool = False,
                     cpus: frozenset | None = None, barrier: tuple[str, int] | None = None) -> dict:
    """A bare two-process rclpy ping-pong (state Float64MultiArray of 7 doubles one way, AccelStamped
    back; STEP_QOS; the graph's executor, spin loop, raw subscriptions and codecs: each message
    goes out as the bytes ``FixedLayout.pack`` builds, as the graph's do).  With ``messages``, the
    peers publish preallocated rclpy messages instead (rclpy converts and serializes them: the
    usual way, and the graph's until session 5).  Both ends are reaped before returning.  With ``recorder``, a third
    process takes both topics the way the learner records (polled raw subscriptions), which
    prices the graph's second reader of every state and command.  With ``pin`` (default) the
    two peers share one CPU, as ``cpi2 run`` places a worker's simulator and controller
    (:func:`~cpi2_ros.ros.launcher.pair_cpus`); the recorder, like the learner, is not pinned.

    With ``composed``, both peers are nodes of one process on one executor, as in the composed
    worker (:mod:`cpi2_ros.ros.worker`).  ``barrier`` ``(folder, n)``: the driver goes on warming up
    until ``n`` drivers have put a file in ``folder``, so that ``n`` ping-pongs time the same
    window however long each took to start.  ``cpus`` pins the peers there instead of the first
    worker's CPU (see :func:`measure_pingpong_pairs`).

    Returns ``roundtrips_per_s`` and the latency quantiles, the executor, and the peers' ``pids``.
    """
    extra = {} if executor is None else {"CPI2_EXECUTOR": executor}
    env = _env(domain_id, **extra)
    reliable = reliable or recorder  # as the graph: recorded per-step topics are published reliably
    cmd = [sys.executable, "-m", "cpi2_ros.bench", *(["--messages"] if messages else []),
           *(["--reliable"] if reliable else []), *(["--reliable-subscriptions"] if reliable_subscriptions else []),
           "--pingpong-peer"]
    from .ros.launcher import pair_cpus

    if cpus is None:
        cpus = pair_cpus(1)[0] if pin else None
    place = {"preexec_fn": (lambda: os.sched_setaffinity(0, cpus))} if cpus else {}
    with tempfile.TemporaryFile() as echo_err, CpuMonitor(0.05) as mon:
        echo = None if composed else \
            subprocess.Popen([*cmd, "echo"], env=env, stdout=subprocess.DEVNULL, stderr=echo_err, **place)
        rec = subprocess.Popen([*cmd, "record"], env=env, stdout=subprocess.DEVNULL,
                               stderr=subprocess.DEVNULL) if recorder else None
        drive = subprocess.Popen([*cmd, "both" if composed else "drive", "--roundtrips", str(roundtrips),
                                  "--warmup", str(warmup),
                                  *(["--barrier", f"{barrier[0]}:{barrier[1]}"] if barrier else [])], env=env,
                                 stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, **place)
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
    lines = [ln for ln in out.splitlines() if ln.startswith("{")]
    if drive.returncode != 0 or not lines:
        raise RuntimeError(f"ping-pong failed (driver status {drive.returncode}): {err.strip()[-800:]}"
                           f"{' | echo: ' + echo_log.strip()[-400:] if echo_log.strip() else ''}")
    res = json.loads(lines[-1])
    win = (res["t_timed_start"], res["t_timed_end"])
    roles = {"both": "pingpong-peer both"} if composed else {"drive": "pingpong-peer drive", "echo": "pingpong-peer echo"}
    if recorder:
        roles["record"] = "pingpong-peer record"
    cpu = mon.cpu_in_window(roles, *win)
    res["cpu_us_per_roundtrip"] = {k: 1e6 * v / roundtrips for k, v in cpu.items()}
    busy = mon.machine_busy(*win)
    if busy is not None:
        res["other_cores_busy"] = max(busy - sum(cpu.values()) / max(win[1] - win[0], 1e-9), 0.0)
    res["external_wall_s"] = t_ext
    res["pinned_cpus"] = sorted(cpus) if cpus else None
    res["pids"] = [p.pid for p in (drive, echo, rec) if p is not None]
    res["composed"] = composed
    res["publish"] = "messages" if messages else "bytes"
    res["step_reliability"] = "reliable" if reliable else "best_effort"
    res["subscription_reliability"] = "reliable" if reliable_subscriptions else "best_effort"
    res["returncodes"] = [p.returncode for p in (drive, echo, rec) if p is not None]
    return res


def measure_pingpong_pairs(pairs: int = 2, roundtrips: int = 20000, warmup: int = 1000, domain_id: int = 71,
                           timeout: float = 120.0) -> dict:
    """``pairs`` ping-pongs at once, each pinned as ``cpi2 run --workers pairs`` pins its workers.

    What the machine itself gives two lockstep pairs side by side, with no learner and no
    hand-overs: the ceiling that ``workers_speedup_2`` is to be read against.  Each pair has its
    own ``ROS_DOMAIN_ID`` (``domain_id + i``).  Returns the pairs' ``roundtrips_per_s`` and their
    sum, and ``overlap``, the share of the shortest timed window during which all of them ran.
    """
    from concurrent.futures import ThreadPoolExecutor

    from .ros.launcher import pair_cpus

    cpus = pair_cpus(pairs)
    # a start barrier: on a busy machine one pair can take seconds longer to discover its peer
    with tempfile.TemporaryDirectory(prefix="cpi2_pairs_") as ready, ThreadPoolExecutor(pairs) as pool:
        runs = list(pool.map(lambda i: measure_pingpong(roundtrips, warmup, domain_id=domain_id + i, timeout=timeout,
                                                        pin=cpus[i] is not None, cpus=cpus[i],
                                                        barrier=(ready, pairs)), range(pairs)))
    windows = [(r["t_timed_start"], r["t_timed_end"]) for r in runs]
    common = min(w[1] for w in windows) - max(w[0] for w in windows)
    shortest = min(w[1] - w[0] for w in windows)
    return {"pairs": pairs, "roundtrips_per_s": [r["roundtrips_per_s"] for r in runs],
            "roundtrips_per_s_sum": float(sum(r["roundtrips_per_s"] for r in runs)),
            "overlap": max(common, 0.0) / max(shortest, 1e-9),
            "pinned_cpus": [r["pinned_cpus"] for r in runs], "pids": [pid for r in runs for pid in r["pids"]],
            "returncodes": [c for r in runs for c in r["returncodes"]]}


def _pingpong_peer(role: str, roundtrips: int, warmup: int, discovery_timeout: float = 30.0,
                   messages: bool = False, reliable: bool = False, reliable_subscriptions: bool = False,
                   barrier: str | None = None) -> int:
    from geometry_msgs.msg import AccelStamped
    from rclpy.node import Node
    from std_msgs.msg import Float64MultiArray

    from msg_helpers import fill_command, fill_state, make_command_msg, make_state_msg
    from msg_helpers.raw import command_decoder, state_decoder

    from .ros.common import RELIABLE_STEP_QOS, STEP_QOS, executor_name, run_node, run_nodes

    offer = RELIABLE_STEP_QOS if reliable else STEP_QOS  # publishers
    take = RELIABLE_STEP_QOS if reliable_subscriptions else STEP_QOS  # the graph's subscriptions: best effort

    NS = 1_000_000_000

    class Echo(Node):
        """Answers each state with a command stamped with the state's time (no control law)."""

        def __init__(self):
            super().__init__("bench_pingpong_echo")
            self.decoder, self.encoder = state_decoder(), command_decoder()
            self.msg = make_command_msg() if messages else None
            self.pub = self.create_publisher(AccelStamped, PONG, offer)
            self.create_subscription(Float64MultiArray, PING, self.on_state, take, raw=True)

        def on_state(self, data: bytes) -> None:
            row = self.decoder.unpack(data)
            if messages:
                self.pub.publish(fill_command(self.msg, int(row[2]) * NS, (0.0, 0.0)))
            else:
                self.pub.publish(self.encoder.pack(int(row[2]) * NS, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0))

    class Drive(Node):
        """Sends state k, waits for the command stamped k seconds, sends k + 1; times the last ``roundtrips``."""

        def __init__(self):
            super().__init__("bench_pingpong_drive")
            self.decoder, self.encoder = command_decoder(), state_decoder()
            self.msg = make_state_msg() if messages else None
            self.pub = self.create_publisher(Float64MultiArray, PING, offer)
            self.sub = self.create_subscription(AccelStamped, PONG, self.on_command, take, raw=True)
            self.seq, self.warm_end, self.total = 0, warmup, warmup + roundtrips
            self.barrier = None if barrier is None else (barrier.rsplit(":", 1)[0], int(barrier.rsplit(":", 1)[1]))
            self.started, self.sent_at, self.resends = False, 0.0, 0
            self.t_begin = time.monotonic()
            self.lat = np.empty(roundtrips)
            self.exit_code = None
            self.create_timer(0.05, self.tick)

        def barrier_passed(self) -> bool:
            folder, n = self.barrier
            mark = os.path.join(folder, str(os.getpid()))
            if not os.path.exists(mark):
                open(mark, "w").close()
            return len(os.listdir(folder)) >= n

        def send(self) -> None:
            self.sent_at = time.perf_counter()
            if messages:
                self.pub.publish(fill_state(self.msg, 0, self.seq, float(self.seq), (0.0, 0.0), (0.0, 0.0)))
            else:
                self.pub.publish(self.encoder.pack(0.0, self.seq, float(self.seq), 0.0, 0.0, 0.0, 0.0))

        def tick(self) -> None:
            now = time.monotonic()
            if not self.started:
                if self.pub.get_subscription_count() > 0 and self.sub.get_publisher_count() > 0:
                    self.started = True
                    self.send()
                elif now - self.t_begin > discovery_timeout:
                    print(f"no ping-pong peer after {discovery_timeout} s", file=sys.stderr)
                    self.exit_code = 3
            elif self.seq < warmup and time.perf_counter() - self.sent_at > 0.5:
                # the echo may not have matched our subscription yet when we saw its publisher
                self.resends += 1
                self.send()

        def on_command(self, data: bytes) -> None:
            if self.decoder.unpack(data)[0] != self.seq * NS or self.exit_code is not None:
                return  # an answer to a resent state
            now = time.perf_counter()
            k = self.seq - self.warm_end
            if k >= 0:
                self.lat[k] = now - self.sent_at
            self.seq += 1
            if self.seq == self.warm_end:
                if self.barrier is not None and not self.barrier_passed():
                    self.warm_end, self.total = self.warm_end + 1, self.total + 1  # one more warm-up round trip
                else:
                    self.t0, self.m0, self.c0 = now, time.monotonic(), time.process_time()
            if self.seq == self.total:
                wall = now - self.t0
                q = np.quantile(self.lat, [0.5, 0.9, 0.99]) * 1e6
                import rclpy.utilities

                print(json.dumps({"roundtrips": roundtrips, "warmup": warmup, "wall_s": wall,
                                  "roundtrips_per_s": roundtrips / wall, "rtt_us_mean": 1e6 * wall / roundtrips,
                                  "rtt_us_p50": q[0], "rtt_us_p90": q[1], "rtt_us_p99": q[2],
                                  "resends": self.resends, "executor": executor_name(),
                                  "rmw": rclpy.utilities.get_rmw_implementation_identifier(),
                                  "driver_cpu_us_per_roundtrip": 1e6 * (time.process_time() - self.c0) / roundtrips,
                                  "t_timed_start": self.m0, "t_timed_end": time.monotonic()}), flush=True)
                self.exit_code = 0
                return
            self.send()

    class Record(Node):
        """Takes both topics like the learner records them: hidden, polled raw subscriptions."""

        def __init__(self):
            super().__init__("bench_pingpong_record")
            from .ros.learner_node import RECORD_QOS

            self.subs = [self.create_subscription(t, topic, lambda m: None, RECORD_QOS, raw=True)
                         for t, topic in ((Float64MultiArray, PING), (AccelStamped, PONG))]
            for sub in self.subs:
                self._subscriptions.remove(sub)
            self.taken = []
            self.create_timer(0.05, self.drain)

        def drain(self) -> None:
            for sub in self.subs:
                with sub.handle:
                    while (got := sub.handle.take_message(sub.msg_type, True)) is not None:
                        self.taken.append(got[0])
            if len(self.taken) > 100000:
                self.taken.clear()

    if role == "both":
        return run_nodes((Echo, Drive), [sys.argv[0]])
    return run_node({"echo": Echo, "drive": Drive, "record": Record}[role], [sys.argv[0]])


# ---------------------------------------------------------------------------------- graph


def bag_stats(bags_dir: Path, steps: int) -> dict:
    """Bytes of the run's bags (on disk, and their messages' CDR payloads) per recorded step."""
    from .ros.bags import read_raw

    files = sorted(Path(bags_dir).glob("*.mcap"))
    disk = sum(f.stat().st_size for f in files)
    payload = messages = 0
    for f in files:
        for _topic, _type, _t, data in read_raw(f):
            payload += len(data)
            messages += 1
    s = max(steps, 1)
    return {"bag_bytes_per_step": disk / s, "bag_payload_bytes_per_step": payload / s,
            "bag_messages_per_step": messages / s, "bag_files": len(files), "bag_bytes": disk}


def measure_graph(rollouts: int, workers: int, domain_id: int, out: Path, task: str = "via-points",
                  algorithm: str = "cpi2", seed: int = 0, pin: bool = True, record=None,
                  step_reliability: str | None = None, composed: bool = False) -> dict:
    """One ``run_graph`` (quiet, no figures) in ``out``; figures from its results.json and the outside."""
    from .ros.launcher import run_graph
    from .ros.run_files import RESULTS

    roles = {"worker": "cpi2_ros.ros.worker"} if composed else \
        {"simulator": "simulator_node", "controller": "impedance_controller_node"}
    roles["learner"] = "learner_node"
    with _localhost_discovery(), CpuMonitor(0.1) as mon:
        t0 = time.monotonic()
        code = run_graph(task, algorithm, rollouts, seed, out, workers=workers, domain_id=domain_id,
                         learner_params=["write_figures:=false"], quiet=True, pin=pin, record=record,
                         step_reliability=step_reliability, composed=composed)
        t_ext = time.monotonic() - t0
    if code != 0:
        log = out / "logs" / "learner.log"
        tail = log.read_text(errors="replace")[-1500:] if log.exists() else ""
        raise RuntimeError(f"graph run ({workers} worker(s)) failed with status {code}: {tail}")
    g = json.loads((out / RESULTS).read_text())["graph"]
    steps, wall, n = int(g["steps"]), float(g["wall_s"]), int(g["rollouts"])
    # the learner's clock runs from discovery to its last result; it reports that window
    if "monotonic_window_s" in g:
        w0, t_end = (float(x) for x in g["monotonic_window_s"])
    else:  # an older learner: the window that ends with its last CPU sample (its end-of-run work too)
        learner = [s for cmd, s in mon.samples.values() if "learner_node" in cmd]
        t_end = learner[0][-1][0] if learner and learner[0] else t0 + t_ext
        w0 = t_end - wall
    cpu = mon.cpu_in_window(roles, w0, t_end)
    res = {"workers": workers, "composed": composed, "pinned": pin, "record": g.get("record"),
           "rollouts_budget": rollouts, "rollouts": n,
           "steps": steps, "reruns": g.get("reruns", 0),
           "wall_s": wall, "external_wall_s": t_ext, "startup_and_shutdown_s": t_ext - wall,
           "steps_per_s": steps / wall, "s_per_rollout": wall / n, "rollouts_per_s": n / wall,
           "external_steps_per_s": steps / t_ext,
           "cpu_us_per_step": {k: 1e6 * v / max(steps, 1) for k, v in cpu.items()},
           "cpu_cores_busy": sum(cpu.values()) / wall}
    busy = mon.machine_busy(w0, t_end)
    if busy is not None:  # a shared machine: what the other processes took meanwhile
        res["machine_cores_busy"] = busy
        res["other_cores_busy"] = max(busy - res["cpu_cores_busy"], 0.0)
    res.update(bag_stats(out / "bags", steps))
    return res


# ---------------------------------------------------------------------------------- the bench


def run_bench(inprocess_only: bool = False, quick: bool = False, domain_base: int = 60, rounds: int | None = None) -> dict:
    """Measure everything once, back to back; see the module docstring for the keys.

    ``rounds``: how many rounds of the ROS 2 comparisons (default 10, 1 if ``quick``); each round
    takes about 40 s here, and more rounds narrow the medians on a machine that drifts (6 until
    session 9: single benches of the same code then spread by ±0.1 in ``graph_vs_pingpong``).
    """
    if rounds is not None and rounds < 1:
        raise ValueError(f"rounds must be at least 1, got {rounds}")
    t_all = time.perf_counter()
    out: dict = {"quick": bool(quick), "executor": configured_executor(), "machine": machine_info()}
    work: dict = {}

    _log("numba warm-up compile")
    out["numba_compile_s"] = measure_numba_compile()
    _log(f"numba compile {out['numba_compile_s']}")

    ip = measure_inprocess_rollouts(repeats=3 if quick else 10)
    out["inprocess_rollouts_per_s"] = ip["rollouts_per_s"]
    ipn = measure_inprocess_rollouts(repeats=1 if quick else 3, engine="numpy")
    out["inprocess_rollouts_per_s_numpy"] = ipn["rollouts_per_s"]
    work["inprocess"] = {k: ip[k] for k in ("batch", "repeats", "call_s_median", "call_s_min", "schedules_s")}
    _log(f"in-process {ip['rollouts_per_s']:.0f} rollouts/s (numba), {ipn['rollouts_per_s']:.0f} (numpy)")

    r = measure_reproduce("auto", quick)
    out["reproduce_via_points_wall_s"] = r["wall_s"]
    work["reproduce"] = {k: r[k] for k in ("algorithms", "seeds", "rollouts")}
    _log(f"reproduce via-points {r['wall_s']:.2f} s ({r['seeds']} seeds x {r['rollouts']} rollouts)")
    if not quick:
        rn = measure_reproduce("numpy")
        out["reproduce_via_points_wall_s_numpy"] = rn["wall_s"]
        _log(f"reproduce via-points, numpy engine {rn['wall_s']:.2f} s")

    if not inprocess_only:
        n_pp, w_pp = (500, 100) if quick else (20000, 1000)
        rollouts = 10 if quick else 150
        rounds = rounds or (1 if quick else 10)
        work["ros_rounds"] = rounds
        # The machine is shared and drifts from second to second (one ping-pong against the next
        # varies by up to 30 % here): every ratio is taken within a round, against the ping-pongs
        # measured right before and right after what it compares, and the figures are medians over
        # the rounds.  A round: ping-pong, graph A, ping-pong, graph B, ping-pong, the lockstep
        # loop, ping-pong, two ping-pongs at once, ping-pong, where (A, B) is (1, 2) or (2, 1)
        # workers in turn, so that a drift favours neither; then the ping-pong that publishes
        # rclpy messages.
        pp_rounds: list[list[dict]] = []  # each round's 4 ping-pongs, in order
        pps_msg, graphs, locks, pairs = [], {1: [], 2: []}, [], []
        around: dict[int, dict[str, tuple[int, int]]] = {}  # round -> what -> its ping-pongs (indices)

        def pingpong(k: int, when: str, messages: bool = False) -> dict:
            what = "publishing rclpy messages " if messages else ""
            _log(f"round {k + 1}/{rounds}: rclpy ping-pong {what}{when}, {n_pp} round trips (domain {domain_base})")
            pp = measure_pingpong(n_pp, w_pp, domain_id=domain_base, messages=messages)
            _log(f"ping-pong {pp['roundtrips_per_s']:.0f} round trips/s ({pp['executor']}, {pp['publish']})")
            return pp

        def between_pingpongs(k: int, what: str, into: list, after: str, measure, done) -> None:
            """``measure()`` in round ``k``, kept in ``into`` (or its error in ``errors``), then a ping-pong."""
            try:
                m = measure()
                m["round"] = k
                into.append(m)
                _log(done(m))
            except RuntimeError as exc:  # report what was measured, and why the rest is missing
                out.setdefault("errors", []).append(str(exc))
            around[k][what] = (len(pp_rounds[k]) - 1, len(pp_rounds[k]))
            pp_rounds[k].append(pingpong(k, after))

        with tempfile.TemporaryDirectory(prefix="cpi2_bench_") as tmp:
            for k in range(rounds):
                pp_rounds.append([pingpong(k, "first")])
                around[k] = {}
                for workers in ((1, 2) if k % 2 == 0 else (2, 1)):
                    _log(f"round {k + 1}/{rounds}: graph run, {workers} worker(s), {rollouts} rollouts "
                         f"(domain {domain_base + workers})")
                    try:
                        g = measure_graph(rollouts, workers, domain_base + workers, Path(tmp) / f"r{k}w{workers}")
                    except RuntimeError as exc:  # report what was measured, and why the rest is missing
                        out.setdefault("errors", []).append(str(exc))
                        _log(f"graph {workers} worker(s) failed: {exc}")
                        g = None
                    if g is not None:
                        g["round"] = k
                        graphs[workers].append(g)
                        _log(f"graph {workers} worker(s): {g['steps_per_s']:.0f} steps/s, {g['s_per_rollout']:.3f} "
                             f"s/rollout, {g['wall_s']:.1f} s learning + {g['startup_and_shutdown_s']:.1f} s start/stop")
                    around[k][f"workers_{workers}"] = (len(pp_rounds[k]) - 1, len(pp_rounds[k]))
                    pp_rounds[k].append(pingpong(k, f"after the {workers}-worker graph"))
                between_pingpongs(k, "lockstep", locks, "after the lockstep loop",
                                  lambda: measure_lockstep(2000 if quick else 20000, 1 if quick else 3, domain_base + 10),
                                  lambda m: f"lockstep loop alone: {m['steps_per_s']:.0f} steps/s")
                _log(f"round {k + 1}/{rounds}: two ping-pongs at once, one per worker CPU (domains {domain_base + 11}, "
                     f"{domain_base + 12})")
                between_pingpongs(k, "pairs", pairs, "after the two ping-pongs",
                                  lambda: measure_pingpong_pairs(2, n_pp, w_pp, domain_base + 11),
                                  lambda m: f"two ping-pongs at once: {m['roundtrips_per_s_sum']:.0f} round trips/s in all")
                pps_msg.append(pingpong(k, "last", messages=True))

        def pp_near(k: int, what: str) -> float:
            """The ping-pong rate at the time of ``what`` in round ``k``: the mean of the two around it."""
            i, j = around[k][what]
            return float(np.mean([pp_rounds[k][i]["roundtrips_per_s"], pp_rounds[k][j]["roundtrips_per_s"]]))

        pp = pp_rounds[0][0]
        pp_round = [pp_near(k, "workers_1") for k in range(rounds)]
        out["rclpy_pingpong_roundtrips_per_s"] = float(np.median(pp_round))
        out["executor"] = pp["executor"]
        out["graph_executors"] = graph_executors()
        out["machine"]["rmw"] = pp["rmw"]
        out["pingpong"] = {k: pp[k] for k in ("roundtrips", "rtt_us_mean", "rtt_us_p50", "rtt_us_p90", "rtt_us_p99",
                                              "resends", "cpu_us_per_roundtrip", "driver_cpu_us_per_roundtrip",
                                              "external_wall_s", "other_cores_busy") if k in pp}
        out["pingpong"]["roundtrips_per_s_by_round"] = pp_round  # around each round's 1-worker graph
        out["pingpong"]["roundtrips_per_s_all"] = [[p["roundtrips_per_s"] for p in r] for r in pp_rounds]
        g1 = {g["round"]: g for g in graphs[1]}
        g2 = {g["round"]: g for g in graphs[2]}
        if g1:
            mid = sorted(g1.values(), key=lambda g: g["steps_per_s"])[len(g1) // 2]
            out["graph_steps_per_s"] = mid["steps_per_s"]
            out["graph_s_per_rollout"] = mid["s_per_rollout"]  # evaluation rollouts included, as in results.json
            ratios = [g["steps_per_s"] / pp_near(k, "workers_1") for k, g in g1.items()]
            out["graph_vs_pingpong"] = float(np.median(ratios))
            out["graph_vs_pingpong_by_round"] = ratios
            if pps_msg:  # against the ping-pong that publishes rclpy messages, the same round
                pm = [p["roundtrips_per_s"] for p in pps_msg]
                out["rclpy_pingpong_messages_roundtrips_per_s"] = float(np.median(pm))
                rm = [g["steps_per_s"] / pm[k] for k, g in g1.items() if k < len(pm)]
                out["graph_vs_pingpong_messages"] = float(np.median(rm))
                out["graph_vs_pingpong_messages_by_round"] = rm
            out["bag_bytes_per_step"] = mid["bag_bytes_per_step"]
            out["bag_payload_bytes_per_step"] = mid["bag_payload_bytes_per_step"]
            speedups = [g2[k]["rollouts_per_s"] / g1[k]["rollouts_per_s"] for k in g1 if k in g2]
            if speedups:
                out["workers_speedup_2"] = float(np.median(speedups))
                out["workers_speedup_2_by_round"] = speedups
            if g2:  # the 2-worker graph against its own ping-pongs: how far the second CPU carries it
                r2 = [g["steps_per_s"] / pp_near(k, "workers_2") for k, g in g2.items()]
                out["graph_2_workers_vs_pingpong"] = float(np.median(r2))
        if pairs:  # what the machine gives two lockstep pairs side by side: the ceiling of workers_speedup_2
            scaling = {p["round"]: p["roundtrips_per_s_sum"] / pp_near(p["round"], "pairs") for p in pairs}
            out["rclpy_pingpong_2_pairs_roundtrips_per_s"] = float(np.median([p["roundtrips_per_s_sum"] for p in pairs]))
            out["pingpong_2_pairs_scaling"] = float(np.median(list(scaling.values())))
            out["pingpong_2_pairs_scaling_by_round"] = list(scaling.values())
            out["pingpong_2_pairs"] = pairs
            if g1 and g2:
                rel = [g2[k]["rollouts_per_s"] / g1[k]["rollouts_per_s"] / scaling[k] for k in g1
                       if k in g2 and k in scaling]
                if rel:
                    out["workers_speedup_2_vs_pingpong_2_pairs"] = float(np.median(rel))
        out["graph"] = {f"workers_{w}": gs for w, gs in graphs.items()}
        if locks:
            out["lockstep_steps_per_s"] = float(np.median([lk["steps_per_s"] for lk in locks]))
            lr = [lk["steps_per_s"] / pp_near(lk["round"], "lockstep") for lk in locks]
            out["lockstep_vs_pingpong"] = float(np.median(lr))
            out["lockstep_vs_pingpong_by_round"] = lr
            out["lockstep"] = locks
        _log("composed: each worker's two nodes in one process (cpi2 run --compose), and a ping-pong in one process")
        try:
            pc = measure_pingpong(n_pp, w_pp, domain_id=domain_base + 8, composed=True)
            out["rclpy_pingpong_composed_roundtrips_per_s"] = pc["roundtrips_per_s"]
            gc = {}
            with tempfile.TemporaryDirectory(prefix="cpi2_bench_") as tmp:
                for workers in (1, 2):  # 4 times the rollouts: at 3 times the speed, a window as long as the others'
                    gc[workers] = measure_graph(4 * rollouts, workers, domain_base + workers,
                                                Path(tmp) / f"c{workers}", composed=True)
            out["graph"]["workers_1_composed"], out["graph"]["workers_2_composed"] = [gc[1]], [gc[2]]
            out["graph_composed_steps_per_s"] = gc[1]["steps_per_s"]
            out["graph_composed_2_workers_steps_per_s"] = gc[2]["steps_per_s"]
            out["graph_composed_vs_pingpong_composed"] = gc[1]["steps_per_s"] / pc["roundtrips_per_s"]
            if "graph_steps_per_s" in out:
                out["graph_composed_vs_graph"] = gc[1]["steps_per_s"] / out["graph_steps_per_s"]
            _log(f"composed: ping-pong {pc['roundtrips_per_s']:.0f} round trips/s, graph {gc[1]['steps_per_s']:.0f} "
                 f"steps/s (1 worker), {gc[2]['steps_per_s']:.0f} (2 workers)")
        except RuntimeError as exc:
            out.setdefault("errors", []).append(str(exc))
        _log("graph run with the per-step topics recorded (--record state command), for comparison")
        try:
            with tempfile.TemporaryDirectory(prefix="cpi2_bench_") as tmp:
                gs = measure_graph(rollouts, 1, domain_base + 9, Path(tmp) / "steps", record=["state", "command"])
            out["graph"]["workers_1_per_step_topics"] = [gs]
            out["graph_steps_per_s_per_step_topics"] = gs["steps_per_s"]
            out["bag_bytes_per_step_per_step_topics"] = gs["bag_bytes_per_step"]
            _log(f"graph with per-step topics recorded: {gs['steps_per_s']:.0f} steps/s, "
                 f"{gs['bag_bytes_per_step']:.0f} bag bytes/step")
        except RuntimeError as exc:
            out.setdefault("errors", []).append(str(exc))
        _log("ping-pong with reliable publishers and subscriptions (the graph's QoS until session 5), for comparison")
        prl = measure_pingpong(n_pp, w_pp, domain_id=domain_base + 3, reliable=True, reliable_subscriptions=True)
        out["rclpy_pingpong_reliable_roundtrips_per_s"] = prl["roundtrips_per_s"]
        out["pingpong_reliable"] = {k: prl[k] for k in ("cpu_us_per_roundtrip", "rtt_us_p50") if k in prl}
        _log(f"reliable ping-pong {prl['roundtrips_per_s']:.0f} round trips/s")
        _log("rclpy ping-pong with a third process recording both topics, for comparison")
        pr = measure_pingpong(n_pp, w_pp, domain_id=domain_base + 5, recorder=True)
        out["rclpy_pingpong_recorded_roundtrips_per_s"] = pr["roundtrips_per_s"]
        if "graph_steps_per_s_per_step_topics" in out:
            out["graph_vs_recorded_pingpong"] = out["graph_steps_per_s_per_step_topics"] / pr["roundtrips_per_s"]
        _log(f"ping-pong {pr['roundtrips_per_s']:.0f} round trips/s with a recorder")
        if not quick:
            _log("rclpy ping-pong with CPI2_EXECUTOR=single, for comparison")
            ps = measure_pingpong(n_pp // 2, w_pp, domain_id=domain_base + 4, executor="single")
            out["rclpy_pingpong_roundtrips_per_s_single"] = ps["roundtrips_per_s"]
            _log(f"ping-pong {ps['roundtrips_per_s']:.0f} round trips/s with the SingleThreadedExecutor")
            _log("unpinned: the ping-pong and the 1-worker graph with no CPU affinity, for comparison")
            pu = measure_pingpong(n_pp, w_pp, domain_id=domain_base + 6, pin=False)
            out["rclpy_pingpong_roundtrips_per_s_unpinned"] = pu["roundtrips_per_s"]
            try:
                with tempfile.TemporaryDirectory(prefix="cpi2_bench_") as tmp:
                    gu = measure_graph(rollouts, 1, domain_base + 7, Path(tmp) / "unpinned", pin=False)
                out["graph"]["workers_1_unpinned"] = [gu]
                out["graph_steps_per_s_unpinned"] = gu["steps_per_s"]
                out["graph_vs_pingpong_unpinned"] = gu["steps_per_s"] / pu["roundtrips_per_s"]
                _log(f"unpinned: ping-pong {pu['roundtrips_per_s']:.0f} round trips/s, graph "
                     f"{gu['steps_per_s']:.0f} steps/s")
            except RuntimeError as exc:
                out.setdefault("errors", []).append(str(exc))

    out["workload"] = work
    out["machine"]["loadavg_at_end"] = list(os.getloadavg()) if hasattr(os, "getloadavg") else None
    out["bench_wall_s"] = time.perf_counter() - t_all
    _log(f"done in {out['bench_wall_s']:.1f} s")
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m cpi2_ros.bench")
    p.add_argument("--pingpong-peer", choices=("echo", "drive", "record", "both"), default=None,
                   help="run one end of the rclpy ping-pong (the bench starts both), or both ends in one process")
    p.add_argument("--messages", action="store_true", help="ping-pong peer: publish rclpy messages, not bytes")
    p.add_argument("--reliable", action="store_true", help="ping-pong peer: publish with reliable QoS")
    p.add_argument("--reliable-subscriptions", dest="reliable_subscriptions", action="store_true",
                   help="ping-pong peer: subscribe with reliable QoS (the graph's QoS until session 5)")
    p.add_argument("--lockstep-driver", action="store_true", help="run the lockstep measurement's driver")
    p.add_argument("--steps", type=int, default=20000)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--roundtrips", type=int, default=20000)
    p.add_argument("--warmup", type=int, default=1000)
    p.add_argument("--barrier", default=None, help="ping-pong driver: FOLDER:N, start timing once N drivers are warm")
    p.add_argument("--inprocess", action="store_true")
    p.add_argument("--quick", action="store_true")
    p.add_argument("--rounds", type=int, default=None)
    a = p.parse_args(argv)
    if a.pingpong_peer:
        return _pingpong_peer(a.pingpong_peer, a.roundtrips, a.warmup, messages=a.messages, reliable=a.reliable,
                              reliable_subscriptions=a.reliable_subscriptions, barrier=a.barrier)
    if a.lockstep_driver:
        return _lockstep_driver(a.steps, a.repeats)
    print(json.dumps(run_bench(a.inprocess, a.quick, rounds=a.rounds), indent=1))
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
