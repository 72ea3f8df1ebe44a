"""Crashes, interruption and resume, parallel workers, and bad command-line input.

Over 500 lines: each fault a running graph must survive has its own test, all sharing the
in-process references and the process helpers above them.
"""

from __future__ import annotations

import json
import signal
import subprocess
import time
from pathlib import Path

import numpy as np
import psutil
import pytest

from graph_util import (
    BIN,
    STALL_S,
    communicate,
    cpi2,
    cpi2_run,
    fresh_domain_id,
    inprocess_result,
    reap,
    run_args,
)

pytestmark = pytest.mark.graph  # every test here starts ROS 2 nodes
N = 250


def results(out: Path) -> dict:
    return json.loads((out / "results.json").read_text())["algorithms"]["cpi2"]


def assert_same(out: Path, ref: dict) -> None:
    r = results(out)
    assert r["eval_rollouts"] == ref["eval_rollouts"]
    np.testing.assert_allclose(r["noiseless_cost"], ref["noiseless_cost"], rtol=1e-9, atol=0)


def run_to_end(*args: str, domain: int) -> str:
    """Run ``cpi2 run ARGS`` in ``domain`` to completion; return its output, asserting success."""
    code, stdout = cpi2_run(*args, domain_id=domain)
    assert code == 0, stdout
    return stdout


def _worker_process(exe: str, ns: str, params: list[str], env: dict) -> subprocess.Popen:
    """Start a hand-started worker node ``exe`` in namespace ``ns``, its output discarded."""
    argv = [str(BIN / exe), "--ros-args", "-r", f"__ns:={ns}", *params]
    return subprocess.Popen(argv, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)


def learner_argv(out: Path, *params: str) -> list[str]:
    """Return a ``learner_node`` command line: 15 rollouts of seed 3 into ``out``, no figures.

    ``params`` (``name:=value``) add to those.
    """
    given = ["rollouts:=15", "seed:=3", f"out_dir:={out}", "write_figures:=false", *params]
    return [str(BIN / "learner_node"), "--ros-args", *[a for p in given for a in ("-p", p)]]


def learner_to_exit(
    argv: list[str], env: dict, workers: list[subprocess.Popen]
) -> tuple[int, str]:
    """Run a learner (``argv``) against already started ``workers`` until it exits.

    Reap all of them.
    """
    learner = subprocess.Popen(
        argv, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True
    )
    try:
        stdout = communicate(learner)
    finally:
        reap(learner, *workers)
    return learner.returncode, stdout


def child(proc: subprocess.Popen, module: str) -> psutil.Process:
    """Return the live child process of ``cpi2 run`` that runs ``module``."""
    end = time.monotonic() + 30
    while time.monotonic() < end:
        for c in psutil.Process(proc.pid).children(recursive=True):
            try:
                if any(module in part for part in c.cmdline()):
                    return c
            except psutil.NoSuchProcess:
                continue
        time.sleep(0.1)
    raise AssertionError(f"no {module} process")


def wait_for_line(proc: subprocess.Popen, needle: str) -> list[str]:
    """Read ``proc``'s output up to a line holding ``needle``; a silence of STALL_S fails."""
    import select

    lines, last = [], time.monotonic()
    while time.monotonic() - last < STALL_S:
        if not select.select([proc.stdout], [], [], 0.5)[0]:
            continue
        line = proc.stdout.readline()
        if not line:
            break
        lines.append(line)
        last = time.monotonic()
        if needle in line:
            return lines
    raise AssertionError(f"{needle!r} never printed:\n{''.join(lines)}")


def no_orphans(proc: subprocess.Popen, kids: list[psutil.Process]) -> None:
    for k in kids:
        assert not k.is_running() or k.status() == psutil.STATUS_ZOMBIE, (
            f"orphan {k.pid} {k.cmdline()}"
        )


@pytest.mark.slow
@pytest.mark.parametrize("victim", ["simulator_node", "impedance_controller_node", "worker"])
def test_worker_crash_mid_epoch_changes_nothing(victim, tmp_path):
    """Kill -9 of the simulator, the controller or a composed worker (``--compose``) mid-epoch.

    Restarted, rollout re-run, same results.
    """
    out, domain = tmp_path / "run", fresh_domain_id()
    # at about 0.03 s a rollout (0.01 s composed), the run outlasts the wait below by far
    rollouts = 300 if victim == "worker" else 40
    proc = cpi2(
        "run",
        "--rollouts",
        str(rollouts),
        "--seed",
        "3",
        "--out",
        str(out),
        "--domain-id",
        str(domain),
        "--rollout-timeout",
        "2",
        *(["--compose"] if victim == "worker" else []),
        domain_id=domain,
    )
    try:
        wait_for_line(proc, "epoch    0")
        time.sleep(0.3)  # inside epoch 1 or 2
        child(proc, f"cpi2_ros.ros.{victim}").kill()
        stdout = communicate(proc)
    finally:
        reap(proc)
    assert proc.returncode == 0, stdout
    assert "restarting it" in stdout
    g = json.loads((out / "results.json").read_text())["graph"]
    assert g["reruns"] >= 1
    assert_same(out, inprocess_result(rollouts, 3))


@pytest.mark.slow
@pytest.mark.parametrize("how", ["kill-learner", "sigint", "old-checkpoint"])
def test_interrupt_and_resume_equals_uninterrupted(how, tmp_path):
    """Kill the learner (or Ctrl-C the run) after two epochs, then --resume.

    The same results and bags. ``old-checkpoint``: the checkpoint is rewritten in the older
    format that holds the history itself (no history.jsonl), which must resume the same.
    """
    from rosbags.rosbag2 import Reader

    out, domain = tmp_path / "run", fresh_domain_id()
    proc = cpi2(*run_args(40, 5, out, domain), domain_id=domain)
    try:
        wait_for_line(proc, "epoch    1")
        kids = psutil.Process(proc.pid).children(recursive=True)
        if how in ("kill-learner", "old-checkpoint"):
            child(proc, "cpi2_ros.ros.learner_node").kill()
        else:
            proc.send_signal(signal.SIGINT)
        stdout = communicate(proc)
    finally:
        reap(proc)
    assert proc.returncode != 0
    time.sleep(0.5)
    no_orphans(proc, kids)
    assert not (out / "results.json").exists()
    done_before = sorted(p.name for p in (out / "bags").glob("*.mcap"))
    assert {"epoch_0000.mcap", "epoch_0001.mcap"} <= set(done_before)
    # the checkpoint covers the epochs in history.jsonl; an epoch appended after it is dropped on
    # resume
    ck = json.loads((out / "checkpoint.json").read_text())
    # the bags it covers stay as they are; one finished after it is written again
    # (test_crash_points)
    stamps = {
        p: p.stat().st_mtime_ns
        for p in (out / "bags").glob("*.mcap")
        if int(p.stem[6:]) <= ck["epoch"]
    }
    assert "mean_history" not in ck and ck["history_lines"] == ck["epoch"] + 1
    if how == "old-checkpoint":
        lines = [json.loads(ln) for ln in (out / "history.jsonl").read_text().splitlines()][
            : ck.pop("history_lines")
        ]
        ck["evaluations"] = {
            k: [ln[k] for ln in lines]
            for k in ("eval_rollouts", "noiseless_cost", "success", "errors")
        }
        ck["mean_history"] = [ln["mean"] for ln in lines]
        (out / "checkpoint.json").write_text(json.dumps(ck, indent=1))
        (out / "history.jsonl").unlink()
    else:
        with open(out / "history.jsonl", "a") as fh:
            fh.write('{"epoch": 99, "cut short')
    stdout = run_to_end("--resume", str(out), domain=domain)
    assert "resumed after epoch" in stdout
    assert_same(out, inprocess_result(40, 5))
    history = [json.loads(ln) for ln in (out / "history.jsonl").read_text().splitlines()]
    assert [h["epoch"] for h in history] == list(
        range(7)
    )  # an old checkpoint's history is carried over
    res = json.loads((out / "results.json").read_text())["algorithms"]["cpi2"]
    assert [h["noiseless_cost"][0] for h in history] == res["noiseless_cost"][0]
    bags = sorted((out / "bags").glob("*.mcap"))
    assert [b.name for b in bags] == [f"epoch_{e:04d}.mcap" for e in range(7)]
    assert not list((out / "bags").glob("*.partial"))
    for p, t in stamps.items():
        assert p.stat().st_mtime_ns == t, f"finished bag {p.name} was rewritten"
    for e, bag in enumerate(bags):
        with Reader(bag) as reader:
            counts = {c.topic: c.msgcount for c in reader.connections}
        assert counts["/rollout/done"] == (10 if e == 0 else 5) + 1


@pytest.mark.parametrize("composed", [False, True])
def test_two_workers_give_identical_results(composed, tmp_path):
    """--workers 2 runs rollouts on /worker_0 and /worker_1 and gives the --workers 1 numbers.

    So does --compose (each worker's two nodes in one process).
    """
    out = tmp_path / "run"
    run_to_end(
        "--rollouts",
        "20",
        "--seed",
        "3",
        "--workers",
        "2",
        "--out",
        str(out),
        *(["--compose"] if composed else []),
        domain=fresh_domain_id(),
    )
    assert_same(out, inprocess_result(20, 3))
    assert json.loads((out / "run.json").read_text())["composed"] is composed
    logs = sorted(p.name for p in (out / "logs").glob("worker_*.log"))
    assert logs == (
        ["worker_0_composed.log", "worker_1_composed.log"]
        if composed
        else [f"worker_{i}_{n}.log" for i in (0, 1) for n in ("controller", "simulator")]
    )
    from cpi2_ros.bags import bag_summary

    counts = bag_summary(out / "bags" / "epoch_0000.mcap")["counts"]
    assert counts["/worker_0/rollout/done"] > 0 and counts["/worker_1/rollout/done"] > 0
    assert counts["/worker_0/rollout/done"] + counts["/worker_1/rollout/done"] == 11


@pytest.mark.parametrize(
    "argv,needle",
    [
        (["reproduce", "--seeds", "-1"], "--seeds"),
        (["reproduce", "--algorithms", "cpi2,sgd"], "sgd"),
        (["reproduce", "--task", "juggling"], "juggling"),
        (["reproduce", "--rollouts", "ten"], "--rollouts"),
        (["reproduce", "--config", "/nonexistent/cfg.yaml"], "cfg.yaml"),
        (["run", "--workers", "0"], "--workers"),
        (["run", "--resume", "/nonexistent/run"], "--resume"),
        (["run", "--config", "/nonexistent/cfg.yaml"], "cfg.yaml"),
        (["run", "--step-reliability", "sometimes"], "--step-reliability"),
        (["inspect", "/nonexistent/epoch_0000.mcap"], "epoch_0000.mcap"),
        (["replay", "/nonexistent/epoch_0000.mcap"], "epoch_0000.mcap"),
        (["frobnicate"], "frobnicate"),
    ],
)
def test_bad_flags_give_one_clear_line(argv, needle):
    """Bad flags and paths: one line naming the problem on stderr, status 2, no traceback."""
    p = subprocess.run([str(BIN / "cpi2"), *argv], capture_output=True, text=True, timeout=60)
    assert p.returncode == 2
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and needle in lines[0], p.stderr
    assert "Traceback" not in p.stderr


@pytest.mark.parametrize(
    "text,needle",
    [
        ("task:\n  via_pointz: [[0.1, 0.2]]\n", "task.via_pointz"),
        ("policy:\n  n_basis: .nan\n", "policy.n_basis"),
        ("exploration:\n  mu: .nan\n", "exploration.mu"),
        ("task:\n  via_times: [0.2, 0.7]\n", "task.via_times"),
        ("learner: [1, 2]\n", "learner"),
        ("task: {via_points: [[0.4, 0.2]\n", "YAML"),
    ],
)
def test_bad_yaml_gives_one_clear_line(text, needle, tmp_path):
    """A bad config names the key (or the YAML error) in one line, status 2, no traceback."""
    cfg = tmp_path / "bad.yaml"
    cfg.write_text(text)
    p = subprocess.run(
        [
            str(BIN / "cpi2"),
            "reproduce",
            "--config",
            str(cfg),
            "--seeds",
            "1",
            "--rollouts",
            "10",
            "--out",
            str(tmp_path / "o"),
        ],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert p.returncode == 2, p.stdout + p.stderr
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and needle in lines[0], p.stderr
    assert "Traceback" not in p.stderr


def test_verify_senders_gives_identical_results(tmp_path):
    """--verify-senders (publisher GID check, SingleThreadedExecutor learner) changes no number."""
    out = tmp_path / "run"
    run_to_end(
        "--rollouts",
        "15",
        "--seed",
        "3",
        "--verify-senders",
        "--out",
        str(out),
        domain=fresh_domain_id(),
    )
    assert (
        json.loads((out / "results.json").read_text())["settings"]["task"]["name"] == "via-points"
    )
    assert_same(out, inprocess_result(15, 3))


SKEWED_CONTROLLER = '''
import dataclasses
import sys
from cpi2_ros.graph.controller import ControllerMachine
from cpi2_ros.ros.spin import run_node
from cpi2_ros.ros.impedance_controller_node import ImpedanceControllerNode

class SkewedMachine(ControllerMachine):
    """Applies 1 % more stiffness than the policy it was sent: well-formed, in range, wrong."""
    def _schedule(self, kind, checked):
        s = super()._schedule(kind, checked)  # a row per step, K_t (D * D numbers) first
        k = self.D * self.D
        rows = [[v * 1.01 if i < k else v for i, v in enumerate(r)] for r in s.rows]
        return dataclasses.replace(s, rows=rows)

class Skewed(ImpedanceControllerNode):
    machine_class = SkewedMachine

sys.exit(run_node(Skewed, sys.argv))
'''


@pytest.mark.parametrize(
    "fault,category,reason",
    [
        ("controller", "command_mismatch", "the commands deviate from the impedance law"),
        ("simulator", "plant_mismatch", "the states deviate from the plant of the settings"),
    ],
)
def test_a_worker_off_the_policy_or_the_plant_is_caught(tmp_path, fault, category, reason):
    """Check that the learner catches a worker off the policy or the plant.

    The learner checks every reported command against the policy it sent, and every reported
    state against the settings' plant: a controller with other gains (1 % stiffer), or a
    simulator starting elsewhere (1 cm off; the computed-torque plant cancels mass and damping),
    gets every rollout refused and re-run.
    """
    import sys
    import threading

    from graph_util import ros_env

    env = ros_env(fresh_domain_id())
    sim = subprocess.Popen(
        [
            str(BIN / "simulator_node"),
            *(["--ros-args", "-p", "x0:=[0.01,0.0]"] if fault == "simulator" else []),
        ],
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    ctl = subprocess.Popen(
        [sys.executable, "-c", SKEWED_CONTROLLER]
        if fault == "controller"
        else [str(BIN / "impedance_controller_node")],
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    learner = subprocess.Popen(
        [
            str(BIN / "learner_node"),
            "--ros-args",
            "-p",
            "rollouts:=10",
            "-p",
            f"out_dir:={tmp_path / 'run'}",
            "-p",
            "write_figures:=false",
        ],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    lines: list[str] = []
    seen = threading.Event()

    def read():
        for line in learner.stdout:
            lines.append(line.rstrip("\n"))
            if category in line:
                seen.set()

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    try:
        seen.wait(60)
        time.sleep(1.0)  # a few more attempts
    finally:
        reap(learner, ctl, sim)
    reader.join(5)
    text = "\n".join(lines)
    assert seen.is_set(), text
    assert reason in text and "re-running it" in text, text
    assert "epoch    0" not in text and not (tmp_path / "run" / "results.json").exists()
    assert not list(
        (tmp_path / "run" / "bags").glob("*.mcap")
    )  # nothing refused was kept as finished


def test_hand_started_workers_in_other_namespaces(tmp_path):
    """Run the rollouts on workers started by hand in other namespaces.

    Workers started by hand, as on another host (README), in /worker_3 (two nodes) and /worker_7
    (the composed ``worker``), each with its own clock topic: a learner listing them runs its
    rollouts there, with the usual numbers.
    """
    from graph_util import ros_env

    from cpi2_ros.bags import bag_summary

    env = ros_env(fresh_domain_id())
    procs = []
    for ns, executables in (
        ("/worker_3", ("simulator_node", "impedance_controller_node")),
        ("/worker_7", ("worker",)),
    ):
        for exe in executables:
            extra = [] if exe == "impedance_controller_node" else ["-p", "clock_topic:=clock"]
            procs.append(_worker_process(exe, ns, extra, env))
    out = tmp_path / "run"
    code, stdout = learner_to_exit(
        learner_argv(out, "workers:=['/worker_3','/worker_7']"),
        env,
        procs,
    )
    assert code == 0, stdout
    assert_same(out, inprocess_result(15, 3))
    counts = bag_summary(out / "bags" / "epoch_0001.mcap")["counts"]
    assert counts["/worker_3/rollout/done"] > 0 and counts["/worker_7/rollout/done"] > 0
    assert counts["/worker_3/rollout/done"] + counts["/worker_7/rollout/done"] == 6


def _offers(domain: int, topics: list[str], timeout: float = STALL_S) -> dict[str, set[str]]:
    """Return the reliability each topic's publishers offer, from the ROS graph."""
    import rclpy
    from rclpy.context import Context

    ctx = Context()
    rclpy.init(context=ctx, domain_id=domain)
    node = rclpy.create_node("qos_probe", context=ctx)
    try:
        end, found = time.monotonic() + timeout, {}
        while time.monotonic() < end:
            found = {
                t: {
                    i.qos_profile.reliability.name.lower()
                    for i in node.get_publishers_info_by_topic(t)
                }
                for t in topics
            }
            if all(found.values()):
                break
            time.sleep(0.2)
        return found
    finally:
        node.destroy_node()
        rclpy.shutdown(context=ctx)


def test_per_step_topics_are_offered_best_effort_unless_asked(tmp_path):
    """By default the lockstep topics go best effort (the loop resends).

    -p step_reliability:=reliable makes every per-step publisher of the node reliable, and the
    subscriptions take either.
    """
    from graph_util import ros_env

    domain = fresh_domain_id()
    env = ros_env(domain)
    procs = []
    for ns, extra in (("/a", []), ("/b", ["-p", "step_reliability:=reliable"])):
        for exe in ("simulator_node", "impedance_controller_node"):
            procs.append(_worker_process(exe, ns, extra, env))
    try:
        topics = [
            f"/{ns}/{t}" for ns in "ab" for t in ("state", "command", "stiffness", "desired")
        ]
        offers = _offers(domain, topics)
    finally:
        reap(*procs)
    assert offers == {t: {"best_effort" if t.startswith("/a/") else "reliable"} for t in topics}


def test_recording_learner_refuses_best_effort_workers(tmp_path):
    """A learner that records /state cannot match a best-effort offer.

    It says what to set, and waits (here until its discovery timeout) rather than re-running
    rollouts that can never be recorded.
    """
    from graph_util import ros_env

    env = ros_env(fresh_domain_id())
    procs = [
        subprocess.Popen(
            [str(BIN / exe), "--ros-args"],
            env=env,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        for exe in ("simulator_node", "impedance_controller_node")
    ]
    code, stdout = learner_to_exit(
        [
            str(BIN / "learner_node"),
            "--ros-args",
            "-p",
            "rollouts:=5",
            "-p",
            "record:=['rollout','state']",
            "-p",
            f"out_dir:={tmp_path / 'run'}",
            "-p",
            "discovery_timeout:=8.0",
            "-p",
            "write_figures:=false",
        ],
        env,
        procs,
    )
    assert code == 3, stdout
    errors = [ln for ln in stdout.splitlines() if "published best effort" in ln]
    assert (
        len(errors) == 1 and "step_reliability:=reliable" in errors[0] and "/state" in errors[0]
    ), stdout
    assert "/command" not in errors[0]  # only what it records
    assert not list((tmp_path / "run" / "bags").glob("*.mcap"))


@pytest.mark.parametrize("pin", [True, False])
def test_worker_pairs_are_pinned_to_one_cpu(pin, tmp_path):
    """cpi2 run pins /worker_i's simulator and controller to CPU i (round robin).

    The learner, and everything under --no-pin, keeps every CPU.
    """
    import os

    cores = sorted(os.sched_getaffinity(0))
    domain = fresh_domain_id()
    proc = cpi2(
        "run",
        "--rollouts",
        "200",
        "--workers",
        "2",
        "--out",
        str(tmp_path / "run"),
        "--domain-id",
        str(domain),
        *([] if pin else ["--no-pin"]),
        domain_id=domain,
    )
    try:
        wait_for_line(proc, "epoch    0:")
        kids = {
            " ".join(c.cmdline()): c for c in psutil.Process(proc.pid).children(recursive=True)
        }
        aff = {}
        for cmd, c in kids.items():
            for ns in ("worker_0", "worker_1"):
                for node in ("simulator_node", "impedance_controller_node"):
                    if node in cmd and f"__ns:=/{ns}" in cmd:
                        aff[(ns, node)] = c.cpu_affinity()
            if "learner_node" in cmd:
                aff["learner"] = c.cpu_affinity()
    finally:
        reap(proc)
    assert len(aff) == 5, aff
    assert aff.pop("learner") == cores
    if pin and len(cores) > 1:
        assert aff == {
            (ns, node): [cores[i % len(cores)]]
            for i, ns in enumerate(("worker_0", "worker_1"))
            for node in ("simulator_node", "impedance_controller_node")
        }
    else:
        assert all(v == cores for v in aff.values()), aff


def test_recording_under_the_single_threaded_executor_gives_the_same_results(tmp_path):
    """Record under the SingleThreadedExecutor: the same numbers and bags.

    The learner's recording subscriptions are spun by whichever executor runs it.
    """
    from graph_util import ros_env

    from cpi2_ros.bags import bag_summary

    env = ros_env(fresh_domain_id())
    workers = [
        subprocess.Popen(
            [str(BIN / exe), "--ros-args", "-p", "step_reliability:=reliable"],
            env=env,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        for exe in ("simulator_node", "impedance_controller_node")
    ]
    out = tmp_path / "run"
    code, stdout = learner_to_exit(
        learner_argv(out, "record:=['state','command']"),
        {**env, "CPI2_EXECUTOR": "single"},
        workers,
    )
    assert code == 0, stdout
    assert_same(out, inprocess_result(15, 3))
    counts = bag_summary(out / "bags" / "epoch_0001.mcap")["counts"]
    assert counts["/state"] == counts["/command"] == 6 * N


STUCK_AT_EXIT = '''
import sys, time
import rclpy.node
from cpi2_ros.ros.spin import run_nodes

class Done(rclpy.node.Node):
    """Done at once, with status 3; then its destruction hangs, as in the Fast DDS deadlock."""
    def __init__(self):
        super().__init__("stuck_at_exit")
        self.exit_code = 3

rclpy.node.Node.destroy_node = lambda self: time.sleep(120)
sys.exit(run_nodes((Done,), [sys.argv[0]], shutdown_timeout_s=float(sys.argv[1])))
'''


def test_a_node_whose_ros_shutdown_hangs_still_ends_with_its_status():
    """A node process never hangs at exit (``cpi2 run`` waits for its learner).

    Past the timeout it warns and ends with the status it would have had.
    """
    import sys

    from graph_util import ros_env

    t0 = time.monotonic()
    p = subprocess.run(
        [sys.executable, "-c", STUCK_AT_EXIT, "1.0"],
        env=ros_env(fresh_domain_id()),
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert p.returncode == 3, p.stderr[-2000:]
    assert "did not finish within 1 s" in p.stderr and "stuck_at_exit had stopped" in p.stderr, (
        p.stderr
    )
    assert time.monotonic() - t0 < 40  # not the 120 s of the hung destroy_node
