"""``cpi2 run``: start the graph as OS processes, supervise it, and shut it down cleanly.

Each worker is a simulator and an impedance controller (in ``/worker_i`` when there are
several): two processes, both in one (``composed``), or an engine worker that computes each
rollout whole (``engine``, :mod:`cpi2_ros.ros.engine_worker_node`); the learner drives them.
A crashed worker process is restarted; the learner re-runs the rollout it was on, so the
results do not change.  Discovery stays on localhost and every run gets its own
``ROS_DOMAIN_ID`` unless the environment sets them.  Over 500 lines: the node parameters of
each worker kind, CPU pinning, supervision with restarts and the shutdown sequence of one run.
"""

from __future__ import annotations

import json
import os
import secrets
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

from ..core.settings import load_settings, n_dof
from ..graph.run_files import (
    DEFAULT_RECORD,
    PER_STEP,
    RESULTS,
    RUN_INFO,
    STEP_RELIABILITY_CHOICES,
    atomic_write_json,
)


@dataclass
class Child:
    """One supervised process."""

    name: str
    argv: list[str]
    log: Path | None
    restart: bool
    cpus: frozenset | None = (
        None  # CPU affinity, set in the child before exec (all its threads inherit it)
    )
    proc: subprocess.Popen | None = None
    restarts: int = 0
    _fh: object = field(default=None, repr=False)

    def start(self, env: dict) -> None:
        if self.log is not None:
            self._fh = open(self.log, "ab")  # noqa: SIM115 - closed in close()
        out = self._fh if self.log is not None else None
        cpus = self.cpus
        pin = (lambda: os.sched_setaffinity(0, cpus)) if cpus else None
        self.proc = subprocess.Popen(
            self.argv,
            env=env,
            stdout=out,
            stderr=subprocess.STDOUT if out else None,
            preexec_fn=pin,
        )

    def close(self) -> None:
        if self._fh is not None:
            self._fh.close()
            self._fh = None


def pick_domain_id() -> int:
    """Return a domain id for this run.

    ``ROS_DOMAIN_ID`` if set, else one derived from the pid (10..99).
    """
    if os.environ.get("ROS_DOMAIN_ID"):
        return int(os.environ["ROS_DOMAIN_ID"])
    return 10 + os.getpid() % 90


def graph_env(domain_id: int | None = None) -> dict:
    """Return the graph processes' environment: own domain, localhost discovery by default."""
    env = dict(os.environ)
    env["ROS_DOMAIN_ID"] = str(pick_domain_id() if domain_id is None else domain_id)
    env.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    env.setdefault("PYTHONUNBUFFERED", "1")
    return env


def _ros_list(values: Sequence) -> str:
    return (
        "["
        + ",".join(json.dumps(v) if isinstance(v, str) else repr(float(v)) for v in values)
        + "]"
    )


def _ros_value(value) -> str:
    """Return a parameter value as ``-p name:=VALUE`` spells it (the ROS CLI reads it as YAML)."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (list, tuple)):
        return _ros_list(value)
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        return repr(value)
    return str(value)


def ros_args(params: dict) -> list[str]:
    """``-p name:=value`` arguments for a parameter dict."""
    return [a for name, value in params.items() for a in ("-p", f"{name}:={_ros_value(value)}")]


def pair_cpus(workers: int) -> list[frozenset | None]:
    """Return the CPU each worker's simulator + controller pair is pinned to (None: unpinned).

    Round robin over the usable CPUs.  A lockstep pair is never busy on both ends at once, and on
    one core each hand-over skips a cross-core wake-up (docs/benchmarks.md).  The learner goes
    where :func:`learner_cpus` says.  With one usable CPU nothing is pinned.
    """
    try:
        cores = sorted(os.sched_getaffinity(0))
    except (AttributeError, OSError):  # pragma: no cover - not Linux
        return [None] * workers
    if len(cores) < 2:
        return [None] * workers
    return [frozenset({cores[i % len(cores)]}) for i in range(workers)]


def learner_cpus(placement: Sequence[frozenset | None]) -> frozenset | None:
    """Return the CPUs the learner is pinned to: the usable ones no worker pair is on, or None.

    With a CPU to spare (fewer workers than CPUs) the learner keeps off the pairs' CPUs: left
    free, on a busy machine it is moved onto a pair's CPU (two thirds of its CPU time there in
    docs/benchmarks.md), where each burst of its work (a report checked, an epoch's bag)
    holds up that worker's lockstep loop.  With every usable CPU taken by a pair, or no pair
    pinned, it stays unpinned (None).
    """
    taken = set().union(*(c for c in placement if c))
    if not taken:
        return None
    try:
        spare = set(os.sched_getaffinity(0)) - taken
    except (AttributeError, OSError):  # pragma: no cover - not Linux
        return None
    return frozenset(spare) if spare else None


#: How a worker runs: a simulator and a controller process, both nodes in one process, or the
#: engine worker (the same protocol, each rollout computed whole by the core's engine).
WORKER_KINDS = ("separate", "composed", "engine")
#: The module each kind's processes run (what the bench reads their CPU time by).
WORKER_MODULES = {
    "separate": ("cpi2_ros.ros.simulator_node", "cpi2_ros.ros.impedance_controller_node"),
    "composed": ("cpi2_ros.ros.worker",),
    "engine": ("cpi2_ros.ros.engine_worker_node",),
}


def worker_kind(kind: str | None = None, composed: bool = False) -> str:
    """Return the worker kind ``kind`` (default: ``composed`` or ``separate``), checked."""
    kind = kind or ("composed" if composed else "separate")
    if kind not in WORKER_KINDS:
        raise ValueError(f"worker kind must be one of {', '.join(WORKER_KINDS)}, got {kind!r}")
    return kind


def check_worker_record(kind: str, recorded: Sequence[str]) -> None:
    """Refuse recording per-step topics from engine workers (they publish none)."""
    steps = [k for k in recorded if k in PER_STEP]
    if kind == "engine" and steps:
        raise ValueError(
            f"engine workers publish no per-step topics; recording {', '.join(steps)} needs "
            "separate or composed workers"
        )


def worker_namespaces(n: int) -> list[str]:
    return [""] if n == 1 else [f"/worker_{i}" for i in range(n)]


def step_offer(recorded: Sequence[str], step_reliability: str | None = None) -> str:
    """Return the workers' per-step QoS offer.

    ``step_reliability``, else reliable when a per-step topic the learner must see every step of is
    recorded (the lockstep loop resends what best effort loses).
    """
    if step_reliability is None:
        step_reliability = (
            "reliable" if set(recorded) & (set(PER_STEP) - {"clock"}) else "best_effort"
        )
    if step_reliability not in STEP_RELIABILITY_CHOICES:
        raise ValueError(
            f"step_reliability must be one of {', '.join(STEP_RELIABILITY_CHOICES)}, "
            f"got {step_reliability!r}"
        )
    return step_reliability


def worker_parameters(
    settings: dict, several: bool, step_reliability: str = "best_effort"
) -> tuple[dict, dict]:
    """Return the parameters of a worker's simulator and controller, the plant from ``settings``.

    ``several``: one of several workers, each publishing its own ``clock`` in its namespace.
    """
    p, D = settings["plant"], n_dof(settings)  # the one source of D: the demonstration's start
    sim = {
        "n_dof": D,
        "mass": float(p["mass"]),
        "damping": float(p["damping"]),
        "dt": float(p["dt"]),
        "x0": [float(v) for v in p["x0"]],
        "v0": [float(v) for v in p["v0"]],
    }
    if several:
        sim["clock_topic"] = "clock"
    for key, value in p["field"].items():  # the force field, as the simulator's field_* parameters
        sim[f"field_{key}"] = (
            [float(v) for v in value] if isinstance(value, list) else float(value)
        )
    sim["step_reliability"] = step_reliability
    ctl = {
        "n_dof": D,
        "max_stiffness": float(settings["policy"]["max_stiffness"]),
        "step_reliability": step_reliability,
    }
    return sim, ctl


def learner_parameters(
    task: str,
    algorithm: str,
    seed: int,
    rollouts: int,
    out: Path | str,
    settings_file: str,
    namespaces: Sequence[str],
    token: int,
    record: Sequence[str],
    resume: bool = False,
) -> dict:
    """Return the learner's parameters for a run.

    ``namespaces`` are its workers' (:func:`worker_namespaces`).
    """
    return {
        "task": task,
        "algorithm": algorithm,
        "seed": int(seed),
        "rollouts": int(rollouts),
        "out_dir": str(out),
        "settings_file": str(settings_file),
        "workers": list(namespaces),
        "resume": bool(resume),
        "run_token": int(token),
        "record": list(record),
    }


def new_run_token() -> int:
    """Return a token for one run's policies and starts: its workers obey only its learner."""
    return secrets.randbits(47) + 1


def worker_commands(
    settings: dict,
    ns: str,
    several: bool,
    step_reliability: str = "best_effort",
    composed: bool = False,
    kind: str | None = None,
) -> list[tuple[str, list[str]]]:
    """Argv of a worker's simulator and controller, with the plant taken from ``settings``.

    ``kind`` (:data:`WORKER_KINDS`; ``composed`` is ``kind="composed"``): ``composed`` is one
    process holding both nodes (:mod:`cpi2_ros.ros.worker`), ``engine`` the engine worker.
    """
    kind = worker_kind(kind, composed)
    sim, ctl = worker_parameters(settings, several, step_reliability)
    remap = ["-r", f"__ns:={ns}"] if ns else []
    tag = ns.strip("/").replace("/", "_") or "worker"
    if kind != "separate":  # one process; the parameters apply to the node that declares them
        return [
            (
                f"{tag}_{kind}",
                [
                    sys.executable,
                    "-m",
                    WORKER_MODULES[kind][0],
                    "--ros-args",
                    *remap,
                    *ros_args({**sim, **ctl}),
                ],
            )
        ]
    return [
        (
            f"{tag}_simulator",
            [
                sys.executable,
                "-m",
                "cpi2_ros.ros.simulator_node",
                "--ros-args",
                *remap,
                *ros_args(sim),
            ],
        ),
        (
            f"{tag}_controller",
            [
                sys.executable,
                "-m",
                "cpi2_ros.ros.impedance_controller_node",
                "--ros-args",
                *remap,
                *ros_args(ctl),
            ],
        ),
    ]


def run_graph(
    task: str,
    algorithm: str,
    rollouts: int,
    seed: int,
    out: Path,
    workers: int = 1,
    config: str | None = None,
    resume: bool = False,
    domain_id: int | None = None,
    learner_params: Sequence[str] = (),
    quiet: bool = False,
    record: Sequence[str] | None = None,
    pin: bool = True,
    step_reliability: str | None = None,
    composed: bool = False,
    kind: str | None = None,
) -> int:
    """Run one learning session through the ROS 2 graph; return the learner's exit status.

    ``out`` receives ``results.json``, ``bags/``, ``checkpoint.json``, ``run.json`` and
    ``logs/`` (the worker processes' output).  ``record`` lists what the learner records (its
    ``record`` parameter; default only the rollouts).  ``pin`` pins each worker's simulator and
    controller to one CPU (:func:`pair_cpus`).  ``step_reliability`` is the workers' per-step
    QoS offer; by default reliable when a per-step topic is recorded, else best effort.
    ``kind`` is how each worker runs (:data:`WORKER_KINDS`, default separate); ``composed`` is
    ``kind="composed"``.
    """
    recorded = list(record or DEFAULT_RECORD)
    kind = worker_kind(kind, composed)
    check_worker_record(kind, recorded)
    step_reliability = step_offer(recorded, step_reliability)
    out = Path(out).resolve()
    settings = _run_settings(task, algorithm, rollouts, seed, config)
    (out / "logs").mkdir(parents=True, exist_ok=True)
    run_info = {
        "task": task,
        "algorithm": algorithm,
        "rollouts": rollouts,
        "seed": seed,
        "workers": workers,
        "config": str(Path(config).resolve()) if config else None,
        "record": recorded,
        "step_reliability": step_reliability,
        "composed": kind == "composed",
        "worker_kind": kind,
    }
    settings_file = out / "settings.yaml"
    if not resume or not settings_file.exists():
        _write_run_files(out, settings, run_info)
    env = graph_env(domain_id)
    namespaces = worker_namespaces(workers)
    token = new_run_token()
    placement = pair_cpus(workers) if pin else [None] * workers
    children = _worker_children(
        settings, namespaces, placement, step_reliability, kind, token, out
    )
    params = learner_parameters(
        task, algorithm, seed, rollouts, out, settings_file, namespaces, token, recorded, resume
    )
    log = out / "logs" / "learner.log" if quiet else None
    learner = _learner_child(params, learner_params, log, learner_cpus(placement))
    if not quiet:
        _announce(run_info, namespaces, placement, env, out)
    t0 = time.monotonic()
    code = _supervise(learner, children, env)
    if code == 0 and not quiet:
        _summary(out, time.monotonic() - t0, sum(c.restarts for c in children))
    return code


def _announce(
    run_info: dict, namespaces: Sequence[str], placement: Sequence, env: dict, out: Path
) -> None:
    """Print where the run's processes go: the pinned pairs, the domain and discovery, ``out``."""
    pinned = (
        ", ".join(f"{ns or '/'} on CPU {min(c)}" for ns, c in zip(namespaces, placement) if c)
        or "none"
    )
    spare = learner_cpus(placement)
    where = ", ".join(map(str, sorted(spare))) if spare else "any"
    print(f"cpi2 run: pinned worker pairs: {pinned}; learner on CPU {where}", flush=True)
    r = run_info
    print(
        f"cpi2 run: {r['algorithm']} on {r['task']}, seed {r['seed']}, {r['rollouts']} rollouts, "
        f"{r['workers']} {r['worker_kind']} worker(s); "
        f"ROS_DOMAIN_ID={env['ROS_DOMAIN_ID']} discovery "
        f"{env['ROS_AUTOMATIC_DISCOVERY_RANGE']}; out {out}",
        flush=True,
    )


def _run_settings(task: str, algorithm: str, rollouts: int, seed: int, config: str | None):
    """Return the run's settings: the task's, the config's, and one seed of one algorithm."""
    return load_settings(
        task,
        config,
        {
            "experiment": {
                "seeds": 1,
                "seed_offset": seed,
                "rollouts": rollouts,
                "algorithms": [algorithm],
            }
        },
    )


def _write_run_files(out: Path, settings: dict, run_info: dict) -> None:
    """Write ``settings.yaml`` and ``run.json`` (a resume keeps the first run's)."""
    import yaml

    # The learner reads the very settings this process resolved (the experiment keys are its
    # parameters).
    written = {k: v for k, v in settings.items() if k != "experiment"}
    written["task"] = {k: v for k, v in settings["task"].items() if k != "name"}
    (out / "settings.yaml").write_text(yaml.safe_dump(written, sort_keys=False))
    atomic_write_json(out / RUN_INFO, run_info)


def _worker_children(
    settings: dict,
    namespaces: Sequence[str],
    placement: Sequence[frozenset | None],
    step_reliability: str,
    kind: str,
    token: int,
    out: Path,
) -> list[Child]:
    """Return the run's worker processes, restartable, each pinned where ``placement`` says."""
    children = []
    for ns, cpus in zip(namespaces, placement):
        several = len(namespaces) > 1
        for name, argv in worker_commands(settings, ns, several, step_reliability, kind=kind):
            children.append(
                Child(
                    name,
                    argv + ["-p", f"run_token:={token}"],
                    out / "logs" / f"{name}.log",
                    restart=True,
                    cpus=cpus,
                )
            )
    return children


def _learner_child(
    params: dict, extra: Sequence[str], log: Path | None, cpus: frozenset | None = None
) -> Child:
    """Return the learner's process: ``params``, then the caller's ``name:=value`` overrides.

    ``cpus``: where it is pinned (None: anywhere).
    """
    argv = [
        sys.executable,
        "-m",
        "cpi2_ros.ros.learner_node",
        "--ros-args",
        *ros_args(params),
        *[a for p in extra for a in ("-p", p)],
    ]
    return Child("learner", argv, log, restart=False, cpus=cpus)


def _supervise(learner: Child, children: Sequence[Child], env: dict) -> int:
    """Start the processes, restart crashed workers until the learner ends; return its status.

    SIGINT and SIGTERM stop the run (status 130, resumable); a worker that exits with status 2
    refused its parameters, which a restart cannot mend (status 2).  Every process is stopped
    on the way out, whatever happens.
    """
    stopping = False

    def on_signal(signum, frame):
        nonlocal stopping
        stopping = True

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    code = 1
    try:
        for c in children:
            c.start(env)
        learner.start(env)
        while not stopping:
            rc = learner.proc.poll()
            if rc is not None:
                code = rc
                break
            if _refused(children):
                code = 2
                break
            _restart_crashed(children, env)
            time.sleep(0.1)
        if stopping:
            code = 130
            print(
                "cpi2 run: interrupted; stopping the graph (resume with --resume)",
                file=sys.stderr,
                flush=True,
            )
    finally:
        for s, h in old.items():
            signal.signal(s, h)
        stop_all([learner, *children])
    return code


def _refused(children: Sequence[Child]) -> bool:
    """Whether a worker refused to start (status 2: a bad parameter), said on stderr."""
    refused = next((c for c in children if c.proc.poll() == 2), None)
    if refused is None:
        return False
    print(
        f"cpi2 run: {refused.name} refused to start (status 2; see {refused.log}); stopping",
        file=sys.stderr,
        flush=True,
    )
    return True


def _restart_crashed(children: Sequence[Child], env: dict) -> None:
    """Start again every worker that has exited; the learner re-runs the rollout it was on."""
    for c in children:
        if c.proc.poll() is not None:
            c.restarts += 1
            print(
                f"cpi2 run: {c.name} exited with status {c.proc.returncode}; restarting "
                f"it (restart {c.restarts})",
                file=sys.stderr,
                flush=True,
            )
            c.close()
            c.start(env)


def stop_all(children: Sequence[Child], timeout: float = 5.0) -> None:
    """SIGINT, then SIGTERM, then SIGKILL; never leave an orphan."""
    live = [c for c in children if c.proc is not None and c.proc.poll() is None]
    for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGKILL):
        for c in live:
            try:
                c.proc.send_signal(sig)
            except ProcessLookupError:
                pass
        end = time.monotonic() + timeout
        while live and time.monotonic() < end:
            live = [c for c in live if c.proc.poll() is None]
            time.sleep(0.05)
        if not live:
            break
    for c in children:
        if c.proc is not None:
            c.proc.wait()
        c.close()


def _summary(out: Path, wall: float, restarts: int) -> None:
    try:
        res = json.loads((out / RESULTS).read_text())
    except (OSError, ValueError):
        return
    for name, r in res["algorithms"].items():
        g = res.get("graph", {})
        steps = g.get("steps_this_process", g.get("steps", 0))  # over wall_s, this process
        print(
            f"cpi2 run: {name} finished {r['eval_rollouts'][-1]} rollouts ({g.get('rollouts', 0)} "
            f"through the graph incl. evaluations, {g.get('reruns', 0)} re-run, {restarts} "
            f"process restarts) in {wall:.1f} s "
            f"({steps / max(g.get('wall_s', wall), 1e-9):.0f} steps/s); final noiseless cost "
            f"{r['final_noiseless_cost'][0]:.4g}; rollouts to task {r['rollouts_to_task'][0]}"
        )
    print(
        f"cpi2 run: wrote {out / RESULTS} and {len(list((out / 'bags').glob('*.mcap')))} bags in "
        f"{out / 'bags'}"
    )
