"""One learning run through the ROS 2 graph (``run_graph``), measured from inside and outside."""

from __future__ import annotations

import json
import time
from pathlib import Path

from ..bags import read_raw
from .processes import CpuMonitor, localhost_discovery


def bag_stats(bags_dir: Path, steps: int) -> dict:
    """Bytes of the run's bags (on disk, and their messages' CDR payloads) per recorded step."""
    files = sorted(Path(bags_dir).glob("*.mcap"))
    disk = sum(f.stat().st_size for f in files)
    payload = messages = 0
    for f in files:
        for _topic, _type, _t, data in read_raw(f):
            payload += len(data)
            messages += 1
    s = max(steps, 1)
    return {
        "bag_bytes_per_step": disk / s,
        "bag_payload_bytes_per_step": payload / s,
        "bag_messages_per_step": messages / s,
        "bag_files": len(files),
        "bag_bytes": disk,
    }


def measure_graph(
    rollouts: int,
    workers: int,
    domain_id: int,
    out: Path,
    task: str = "via-points",
    algorithm: str = "cpi2",
    seed: int = 0,
    pin: bool = True,
    record=None,
    step_reliability: str | None = None,
    composed: bool = False,
    kind: str | None = None,
) -> dict:
    """Run ``run_graph`` once (quiet, no figures) in ``out``; read its results.json, time it.

    ``kind`` is the workers' kind (:data:`~cpi2_ros.ros.launcher.WORKER_KINDS`; ``composed`` is
    ``kind="composed"``); the CPU time is read per role: ``simulator`` and ``controller``, or
    ``worker`` (one process per worker), and ``learner``.
    """
    from ..ros.launcher import run_graph, worker_kind

    kind = worker_kind(kind, composed)
    with localhost_discovery(), CpuMonitor(0.1) as mon:
        t0 = time.monotonic()
        code = run_graph(
            task,
            algorithm,
            rollouts,
            seed,
            out,
            workers=workers,
            domain_id=domain_id,
            learner_params=["write_figures:=false"],
            quiet=True,
            pin=pin,
            record=record,
            step_reliability=step_reliability,
            kind=kind,
        )
        t_ext = time.monotonic() - t0
    if code != 0:
        log = out / "logs" / "learner.log"
        tail = log.read_text(errors="replace")[-1500:] if log.exists() else ""
        raise RuntimeError(f"graph run ({workers} worker(s)) failed with status {code}: {tail}")
    res = {"workers": workers, "composed": kind == "composed", "worker_kind": kind, "pinned": pin}
    res.update(_run_figures(out, mon, _roles(kind), rollouts, t_ext))
    return res


def _roles(kind: str) -> dict[str, str]:
    """Return the module each role's processes run, which their CPU time is read by."""
    from ..ros.launcher import WORKER_MODULES

    modules = WORKER_MODULES[kind]
    roles = (
        {"simulator": modules[0], "controller": modules[1]}
        if kind == "separate"
        else {"worker": modules[0]}
    )
    roles["learner"] = "cpi2_ros.ros.learner_node"
    return roles


def _run_figures(out: Path, mon: CpuMonitor, roles: dict, rollouts: int, t_ext: float) -> dict:
    """Speed, CPU time per role and bag size of a finished run, from its results.json.

    ``t_ext`` is the run's wall time seen from outside (start-up and shut-down included).
    """
    from ..graph.run_files import RESULTS

    g = json.loads((out / RESULTS).read_text())["graph"]
    steps, wall, n = int(g["steps"]), float(g["wall_s"]), int(g["rollouts"])
    # the learner's clock runs from discovery to its last result; it reports that window
    w0, t_end = (float(x) for x in g["monotonic_window_s"])
    cpu = mon.cpu_in_window(roles, w0, t_end)
    res = {
        "record": g.get("record"),
        "rollouts_budget": rollouts,
        "rollouts": n,
        "steps": steps,
        "reruns": g.get("reruns", 0),
        "wall_s": wall,
        "external_wall_s": t_ext,
        "startup_and_shutdown_s": t_ext - wall,
        "steps_per_s": steps / wall,
        "s_per_rollout": wall / n,
        "rollouts_per_s": n / wall,
        "external_steps_per_s": steps / t_ext,
        "cpu_us_per_step": {k: 1e6 * v / max(steps, 1) for k, v in cpu.items()},
        "cpu_us_per_rollout": {k: 1e6 * v / max(n, 1) for k, v in cpu.items()},
        "cpu_cores_busy": sum(cpu.values()) / wall,
    }
    busy = mon.machine_busy(w0, t_end)
    if busy is not None:  # a shared machine: what the other processes took meanwhile
        res["machine_cores_busy"] = busy
        res["other_cores_busy"] = max(busy - res["cpu_cores_busy"], 0.0)
    res.update(bag_stats(out / "bags", steps))
    return res
