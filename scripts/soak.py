#!/usr/bin/env python3
"""Soak test of the ROS 2 graph.

One long ``cpi2 run``, node memory over time, and the bags checked.

    python scripts/soak.py [--rollouts 2005] [--seed 3] [--out DIR] [--domain-id N] [--interval 1]

It starts ``cpi2 run`` in its own ``ROS_DOMAIN_ID`` (localhost discovery), samples every
``interval`` seconds the RSS (and the kernel's peak RSS, ``VmHWM``) of each node process (the
launcher's children, recognised by the module in their command line), and writes
``DIR/soak_rss.csv`` (one row per node per sample) and ``DIR/soak_summary.json``.  At the end it
reports per node the RSS right after the first epoch, the largest RSS, and the growth relative
to after-the-first-epoch, and checks every epoch bag:

* the ``/rollout/done`` and ``/policy`` counts == the rollouts of that epoch + its evaluation,
  where the epoch's rollouts come from its ``cpi2_epoch`` metadata (``rollout_costs``);
* every ``/rollout/done`` report has status ok and exactly n_steps rows one ``dt`` apart, and
  no rollout id comes twice; per-step topics, if recorded, hold rollouts x n_steps messages;
* the rollouts of all bags add up to ``results.json`` ``graph.rollouts``.

It prints the summary JSON and exits 0 when the run succeeded and every check passed, 1 otherwise.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import psutil

NODES = {
    "simulator": "cpi2_ros.ros.simulator_node",
    "controller": "cpi2_ros.ros.impedance_controller_node",
    "learner": "cpi2_ros.ros.learner_node",
}
EPOCH_RE = re.compile(r"\]: epoch\s+(\d+):\s+(\d+) rollouts")


def _cpi2_argv() -> list[str]:
    exe = Path(sys.executable).parent / "cpi2"
    return [str(exe)] if exe.exists() else [sys.executable, "-m", "cpi2_ros.cli"]


def _node_of(proc: psutil.Process) -> str | None:
    try:
        cmd = proc.cmdline()
    except (psutil.NoSuchProcess, psutil.AccessDenied, psutil.ZombieProcess):
        return None
    for name, module in NODES.items():
        if module in cmd:
            return name
    return None


def _hwm_bytes(pid: int) -> int | None:
    try:
        with open(f"/proc/{pid}/status") as fh:
            for line in fh:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return None


class Sampler(threading.Thread):
    """Samples the node processes below ``root`` every ``interval`` s until stopped."""

    def __init__(self, root: psutil.Process, interval: float, t0: float):
        super().__init__(daemon=True)
        self.root, self.interval, self.t0 = root, interval, t0
        self.rows: list[dict] = []
        self.pids: dict[str, set[int]] = {n: set() for n in NODES}
        self.stop = threading.Event()

    def sample(self) -> None:
        t = time.monotonic() - self.t0
        try:
            children = self.root.children(recursive=True)
        except psutil.NoSuchProcess:
            return
        for p in children:
            name = _node_of(p)
            if name is None:
                continue
            try:
                with p.oneshot():
                    mem = p.memory_info()
                    row = {
                        "t_s": round(t, 2),
                        "node": name,
                        "pid": p.pid,
                        "rss_mb": mem.rss / 2**20,
                        "hwm_mb": (_hwm_bytes(p.pid) or mem.rss) / 2**20,
                        "threads": p.num_threads(),
                        "fds": p.num_fds(),
                        "cpu_s": sum(p.cpu_times()[:2]),
                    }
            except (psutil.NoSuchProcess, psutil.AccessDenied, psutil.ZombieProcess):
                continue
            self.pids[name].add(p.pid)
            self.rows.append(row)

    def run(self) -> None:
        while not self.stop.is_set():
            self.sample()
            self.stop.wait(self.interval)


def check_bags(out: Path, n_steps: int) -> dict:
    """Count and duplicates of every epoch bag (see the module docstring)."""
    import numpy as np
    from rclpy.serialization import deserialize_message
    from std_msgs.msg import Float64MultiArray

    from msg_helpers import MessageError, parse_done

    from cpi2_ros.bags import bag_summary, read_raw

    bags = sorted((out / "bags").glob("epoch_*.mcap"))
    per_epoch, problems = [], []
    total_rollouts = 0
    for bag in bags:
        s = bag_summary(bag)
        counts = s["counts"]
        meta = s["metadata"].get("cpi2_epoch", {})
        try:
            costs = json.loads(meta.get("rollout_costs", "null"))
        except ValueError:
            costs = None
        n_explore = len(costs) if isinstance(costs, list) else None
        rollouts = (n_explore + 1) if n_explore is not None else None
        rids, dups, bad = set(), 0, []
        for topic, _, _, data in read_raw(bag):
            if not topic.endswith("rollout/done"):
                continue
            try:
                rid, status, _final, rows = parse_done(
                    deserialize_message(bytes(data), Float64MultiArray)
                )
            except MessageError as exc:
                bad.append(str(exc))
                continue
            dups += rid in rids
            rids.add(rid)
            steps = np.rint(rows[:, 0] * 1e9).astype(np.int64)
            if status != 0 or len(rows) != n_steps or len(set(np.diff(steps).tolist())) > 1:
                bad.append(f"rollout {rid}: status {status}, {len(rows)} rows")
        per_step = {
            t: n
            for t, n in counts.items()
            if t.rsplit("/", 1)[-1] in ("state", "command", "stiffness", "desired")
        }
        ok = (
            s["complete"]
            and rollouts is not None
            and counts.get("/rollout/done") == rollouts
            and counts.get("/policy") == rollouts
            and len(rids) == rollouts
            and dups == 0
            and not bad
            and all(n == rollouts * n_steps for n in per_step.values())
        )
        entry = {
            "bag": bag.name,
            "complete": s["complete"],
            "rollouts": rollouts,
            "done": counts.get("/rollout/done"),
            "policy": counts.get("/policy"),
            "rollout_ids": len(rids),
            "duplicates": dups,
            "bad_reports": bad[:5],
            "per_step_topics": per_step,
            "ok": ok,
        }
        per_epoch.append(entry)
        if not ok:
            problems.append(entry)
        total_rollouts += len(rids)
    return {
        "bags": len(bags),
        "partial_bags": len(list((out / "bags").glob("*.partial"))),
        "rollouts_in_bags": total_rollouts,
        "all_epochs_ok": bool(bags) and not problems,
        "problems": problems[:20],
        "first_epochs": per_epoch[:3],
        "last_epoch": per_epoch[-1] if per_epoch else None,
    }


def node_report(
    rows: list[dict], t_first_epoch: float | None, t_last_epoch: float | None = None
) -> dict:
    """Per node: RSS after the first epoch, its maximum, growth.

    Also at the last epoch (before the learner's final figures, which import matplotlib and add
    some 100 MB at the very end).
    """
    out = {}
    for name in NODES:
        mine = [r for r in rows if r["node"] == name]
        if not mine:
            out[name] = None
            continue
        after = [r for r in mine if t_first_epoch is not None and r["t_s"] >= t_first_epoch]
        base = after[0] if after else mine[0]
        peak = max(
            max(r["rss_mb"] for r in mine),
            max(r["hwm_mb"] for r in mine if r["pid"] == mine[-1]["pid"]),
        )
        last = mine[-1]
        learning = [r for r in mine if t_last_epoch is None or r["t_s"] <= t_last_epoch]
        at_last_epoch = learning[-1] if learning else last
        out[name] = {
            "pids": sorted({r["pid"] for r in mine}),
            "samples": len(mine),
            "rss_after_first_epoch_mb": round(base["rss_mb"], 2),
            "t_after_first_epoch_s": base["t_s"],
            "rss_max_mb": round(max(r["rss_mb"] for r in mine), 2),
            "peak_hwm_mb": round(peak, 2),
            "rss_last_mb": round(last["rss_mb"], 2),
            "t_last_s": last["t_s"],
            "growth_max_pct": round(
                100 * (max(r["rss_mb"] for r in mine) / base["rss_mb"] - 1), 2
            ),
            "growth_last_pct": round(100 * (last["rss_mb"] / base["rss_mb"] - 1), 2),
            "rss_at_last_epoch_mb": round(at_last_epoch["rss_mb"], 2),
            "rss_max_while_learning_mb": round(max(r["rss_mb"] for r in learning or mine), 2),
            "growth_while_learning_pct": round(
                100 * (max(r["rss_mb"] for r in learning or mine) / base["rss_mb"] - 1), 2
            ),
            "threads_first_last": [base["threads"], last["threads"]],
            "fds_first_last": [base["fds"], last["fds"]],
            "cpu_s": round(last["cpu_s"], 1),
        }
    return out


def soak(
    rollouts: int = 2005,
    seed: int = 3,
    out: Path | None = None,
    domain_id: int | None = None,
    interval: float = 1.0,
    task: str = "via-points",
    algorithm: str = "cpi2",
) -> dict:
    out = Path(out or f"/tmp/cpi2_soak_{os.getpid()}").resolve()
    domain_id = domain_id if domain_id is not None else 20 + os.getpid() % 80
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain_id), PYTHONUNBUFFERED="1")
    env.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    argv = [
        *_cpi2_argv(),
        "run",
        "--task",
        task,
        "--algorithm",
        algorithm,
        "--rollouts",
        str(rollouts),
        "--seed",
        str(seed),
        "--out",
        str(out),
        "--domain-id",
        str(domain_id),
    ]
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.monotonic()
    proc = subprocess.Popen(
        argv, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True
    )
    sampler = Sampler(psutil.Process(proc.pid), interval, t0)
    sampler.start()
    try:
        epochs, restarts = _follow_launcher(proc, sampler, out / "soak_launcher.log", t0)
        rc = proc.wait()
    finally:
        _stop_launcher(proc)
        sampler.stop.set()
        sampler.join(5)
    wall = time.monotonic() - t0
    _write_rss_csv(out / "soak_rss.csv", sampler.rows)
    summary = _summary(out, argv, rc, wall, epochs, restarts, sampler.rows, algorithm)
    (out / "soak_summary.json").write_text(json.dumps(summary, indent=1) + "\n")
    return summary


def _follow_launcher(proc: subprocess.Popen, sampler: Sampler, log_path: Path, t0: float):
    """Copy the launcher's output to ``log_path`` until it ends; return its epochs and restarts.

    Epochs are ``(t_s, epoch, rollouts_used)``; the sampler takes its reference sample right
    after the first one.
    """
    epochs: list[tuple[float, int, int]] = []
    restarts = []
    with open(log_path, "w") as log:
        for line in proc.stdout:
            log.write(line)
            m = EPOCH_RE.search(line)
            if m:
                epochs.append((time.monotonic() - t0, int(m.group(1)), int(m.group(2))))
                if len(epochs) == 1:
                    sampler.sample()  # the reference point: right after the first epoch
            if "restarting it" in line:
                restarts.append(line.strip())
    return epochs, restarts


def _stop_launcher(proc: subprocess.Popen) -> None:
    """SIGINT a launcher still running (it stops its graph), killing it after 30 s."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(30)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def _write_rss_csv(path: Path, rows: list[dict]) -> None:
    with open(path, "w", newline="") as fh:
        w = csv.DictWriter(
            fh, fieldnames=["t_s", "node", "pid", "rss_mb", "hwm_mb", "threads", "fds", "cpu_s"]
        )
        w.writeheader()
        for r in rows:
            w.writerow({k: (round(v, 3) if isinstance(v, float) else v) for k, v in r.items()})


def _summary(
    out: Path,
    argv: list[str],
    rc: int,
    wall: float,
    epochs: list,
    restarts: list,
    rows: list[dict],
    algorithm: str,
) -> dict:
    """Return the soak's verdict: the run's figures, each node's memory, the bags checked."""
    try:
        res = json.loads((out / "results.json").read_text())
    except (OSError, ValueError):
        res = {}
    g = res.get("graph", {})
    if "settings" in res:
        from cpi2_ros.core.settings import n_steps as settings_n_steps

        n_steps = settings_n_steps(res["settings"])
    else:
        n_steps = 250
    bags = (
        check_bags(out, n_steps)
        if (out / "bags").is_dir()
        else {"bags": 0, "all_epochs_ok": False}
    )
    summary = {
        "argv": argv,
        "out": str(out),
        "exit_code": rc,
        "wall_s": round(wall, 1),
        "epochs": len(epochs),
        "t_first_epoch_s": round(epochs[0][0], 2) if epochs else None,
        "graph": {k: g.get(k) for k in ("rollouts", "reruns", "steps", "wall_s")},
        "steps_per_s_graph": round(g["steps"] / g["wall_s"], 1) if g.get("wall_s") else None,
        "steps_per_s_wall": round(g.get("steps", 0) / wall, 1),
        "process_restarts": restarts,
        "final_noiseless_cost": (
            res.get("algorithms", {}).get(algorithm, {}).get("final_noiseless_cost") or [None]
        )[0],
        "t_last_epoch_s": round(epochs[-1][0], 2) if epochs else None,
        "nodes": node_report(
            rows, epochs[0][0] if epochs else None, epochs[-1][0] if epochs else None
        ),
        "bags": bags,
        "rollouts_match_results": bags.get("rollouts_in_bags") == g.get("rollouts"),
    }
    summary["ok"] = bool(
        rc == 0 and bags.get("all_epochs_ok") and summary["rollouts_match_results"]
    )
    return summary


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rollouts", type=int, default=2005)
    ap.add_argument("--seed", type=int, default=3)
    ap.add_argument("--task", default="via-points")
    ap.add_argument("--algorithm", default="cpi2")
    ap.add_argument(
        "--out", type=Path, default=None, help="run folder (default /tmp/cpi2_soak_<pid>)"
    )
    ap.add_argument(
        "--domain-id", type=int, default=None, help="ROS_DOMAIN_ID (default 20 + pid %% 80)"
    )
    ap.add_argument("--interval", type=float, default=1.0, help="seconds between RSS samples")
    ap.add_argument(
        "--report",
        type=Path,
        default=None,
        metavar="DIR",
        help="recompute the node figures of a finished soak in DIR (soak_rss.csv, "
        "soak_summary.json)",
    )
    a = ap.parse_args(argv)
    if a.report is not None:
        summary = json.loads((a.report / "soak_summary.json").read_text())
        with open(a.report / "soak_rss.csv") as fh:
            rows = [
                {
                    k: (
                        v
                        if k == "node"
                        else int(v)
                        if k in ("pid", "threads", "fds")
                        else float(v)
                    )
                    for k, v in r.items()
                }
                for r in csv.DictReader(fh)
            ]
        summary["nodes"] = node_report(
            rows, summary["t_first_epoch_s"], summary.get("t_last_epoch_s")
        )
        (a.report / "soak_summary.json").write_text(json.dumps(summary, indent=1) + "\n")
        print(json.dumps(summary, indent=1), flush=True)
        return 0 if summary["ok"] else 1
    s = soak(a.rollouts, a.seed, a.out, a.domain_id, a.interval, a.task, a.algorithm)
    print(json.dumps(s, indent=1), flush=True)
    return 0 if s["ok"] else 1


if __name__ == "__main__":
    sys.exit(main())
