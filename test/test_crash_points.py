"""A kill -9 at every step of the epoch commit resumes to the uninterrupted run.

The learner's commit of an epoch is a fixed sequence (``run_files.COMMIT_STEPS``: the bag's
summary written, the bag renamed, the history line appended, the checkpoint replaced).  The
fault-injection hook ``CPI2_CRASH_AFTER=STEP@EPOCH`` makes the learner SIGKILL itself right
after one step, so every on-disk state the sequence passes through is produced, not hoped
for; the states a kill *inside* a step leaves (the rename's link made but its ``.partial`` not
yet unlinked, a history line cut short, a checkpoint's temporary file) are built from those.
Each is resumed with ``cpi2 run --resume`` and must give the in-process results (relative
1e-9), and bags that ``rosbags`` reads, holding each epoch's rollouts exactly once: the same
policies, costs and noiseless cost as an uninterrupted graph run's bags.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

from graph_util import BIN, communicate, fresh_domain_id, inprocess_result, reap, ros_env, run_args
from test_robustness import assert_same, run_to_end

pytestmark = pytest.mark.slow  # every test here starts a learner process or kills one

N_STEPS = 250  # the via-points task: 0.5 s at dt 0.002

ROLLOUTS, SEED = 25, 4  # epochs 0 .. 3: 10 + 5 + 5 + 5 rollouts, each with its evaluation
EPOCHS = 4
PER_BAG = [11, 6, 6, 6]


def _run(out: Path, crash_after: str | None) -> tuple[int, str]:
    """``cpi2 run`` to its end (or its learner's kill); its status and output."""
    domain = fresh_domain_id()
    env = ros_env(domain, **({"CPI2_CRASH_AFTER": crash_after} if crash_after else {}))
    proc = subprocess.Popen(
        [str(BIN / "cpi2"), *run_args(ROLLOUTS, SEED, out, domain)],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    try:
        stdout = communicate(proc)
    finally:
        reap(proc)
    return proc.returncode, stdout


def read_bag(path: Path) -> dict:
    """Every message of a bag, deserialized by rosbags from the bag's own schemas."""
    from rosbags.highlevel import AnyReader

    msgs: dict[str, list] = {}
    with AnyReader([path]) as reader:
        for conn, _t, raw in reader.messages():
            msgs.setdefault(conn.topic, []).append(reader.deserialize(raw, conn.msgtype))
    return msgs


def bag_content(path: Path) -> dict:
    """Return what must not depend on an interruption.

    Each rollout's parameters (ids and token aside), the rollout costs and the noiseless cost; and
    the rollout ids, to find duplicates.
    """
    from msg_helpers import unpack_record

    from cpi2_ros.bags import bag_summary

    msgs = read_bag(path)
    thetas = []
    for m in msgs["/policy"]:
        kind, f = unpack_record(m)
        thetas.append(
            (
                kind,
                tuple(
                    np.asarray(f[k]).tobytes()
                    for k in sorted(f)
                    if k not in ("rollout_id", "token", "check")
                ),
            )
        )
    done = [np.asarray(m.data) for m in msgs["/rollout/done"]]
    meta = bag_summary(path)["metadata"]
    return {
        "thetas": sorted(thetas),
        "statuses": [int(d[1]) for d in done],
        "ids": [int(d[0]) for d in done],
        "costs": [list(m.data) for m in msgs["/learning/costs"]],
        "noiseless_cost": [m.data for m in msgs["/learning/noiseless_cost"]],
        "metadata": {
            k: meta["cpi2_epoch"][k] for k in ("epoch", "noiseless_cost", "rollout_costs")
        },
    }


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory) -> list[dict]:
    out = tmp_path_factory.mktemp("crash") / "whole"
    code, stdout = _run(out, None)
    assert code == 0, stdout
    return [bag_content(out / "bags" / f"epoch_{e:04d}.mcap") for e in range(EPOCHS)]


_crashed: dict[str, Path] = {}


@pytest.fixture(scope="module")
def crashed(tmp_path_factory):
    """``crashed("bag@2")``.

    The folder a run killed right after that commit step leaves (one run per step).
    """

    def get(point: str) -> Path:
        if point not in _crashed:
            out = tmp_path_factory.mktemp("crash") / point.replace("@", "_")
            code, stdout = _run(out, point)
            assert code != 0, f"the run was not killed at {point}:\n{stdout[-3000:]}"
            assert not (out / "results.json").exists()
            _crashed[point] = out
        return _crashed[point]

    return get


def _state(out: Path) -> dict:
    bags = sorted(p.name for p in (out / "bags").glob("epoch_*.mcap"))
    ck = out / "checkpoint.json"
    lines = (
        (out / "history.jsonl").read_text().splitlines()
        if (out / "history.jsonl").exists()
        else []
    )
    return {
        "bags": bags,
        "checkpoint": json.loads(ck.read_text())["epoch"] if ck.exists() else None,
        "history": len(lines),
        "partial": sorted(p.name for p in (out / "bags").glob("*.partial")),
    }


def expected_state(step: str, e: int) -> dict:
    """Return what the commit order leaves on disk right after ``step`` of epoch ``e``."""
    done = e + 1 if step != "finished" else e
    return {
        "bags": [f"epoch_{k:04d}.mcap" for k in range(done)],
        "checkpoint": (e if step == "checkpoint" else e - 1)
        if (step == "checkpoint" or e > 0)
        else None,
        "history": e + 1 if step in ("history", "checkpoint") else e,
    }


def _link_partial(out: Path, e: int) -> None:
    """Killed inside the rename: the final name is linked, the ``.partial`` not yet unlinked."""
    bag = out / "bags" / f"epoch_{e:04d}.mcap"
    os.link(bag, bag.with_name(bag.name + ".partial"))


def _torn_history(out: Path, e: int) -> None:
    """Killed while appending epoch e's history line."""
    with open(out / "history.jsonl", "a") as fh:
        fh.write('{"epoch": %d, "eval_rollouts": 2' % e)


def _torn_checkpoint_temp(out: Path, e: int) -> None:
    """Killed while writing the checkpoint's temporary file (before its rename)."""
    (out / ".checkpoint.json.k7x_2q").write_text('{"epoch": %d, "next_rollout_id"' % e)


# (commit step, epoch, what a kill inside the next step adds)
POINTS = [
    ("finished", 2, None),
    ("bag", 0, None),  # no checkpoint yet, a finished bag
    ("bag", 2, None),
    ("bag", 2, _link_partial),
    ("bag", 2, _torn_history),
    ("history", 2, None),
    ("history", 2, _torn_checkpoint_temp),
    ("checkpoint", 2, None),
    ("checkpoint", EPOCHS - 1, None),  # every epoch committed, results.json not yet written
]


@pytest.mark.parametrize(
    "step,epoch,inside",
    POINTS,
    ids=[f"{s}@{e}" + (f"+{f.__name__.strip('_')}" if f else "") for s, e, f in POINTS],
)
def test_resume_after_a_kill_at_each_commit_step(
    step, epoch, inside, crashed, uninterrupted, tmp_path
):
    from cpi2_ros.graph.run_files import COMMIT_STEPS

    assert step in COMMIT_STEPS
    src = crashed(f"{step}@{epoch}")
    state = _state(src)
    # the hook stopped the commit exactly there (the next epoch's bag may be open as .partial)
    assert {k: state[k] for k in ("bags", "checkpoint", "history")} == expected_state(
        step, epoch
    ), state
    if step == "finished":
        assert f"epoch_{epoch:04d}.mcap.partial" in state["partial"]
    out = tmp_path / "run"
    shutil.copytree(src, out, symlinks=True)
    if inside is not None:
        inside(out, epoch)
    covered = {
        p.name: p.stat().st_mtime_ns
        for p in (out / "bags").glob("epoch_*.mcap")
        if int(p.stem.split("_")[1])
        <= (state["checkpoint"] if state["checkpoint"] is not None else -1)
    }

    stdout = run_to_end("--resume", str(out), domain=fresh_domain_id())
    assert "Traceback" not in stdout, stdout
    assert_same(out, inprocess_result(ROLLOUTS, SEED))
    # steps/s of the resumed process: its own steps over its own wall time
    g = json.loads((out / "results.json").read_text())["graph"]
    mine = g["steps_this_process"]
    assert mine % N_STEPS == 0 and 0 <= mine <= g["steps"], g
    if state["checkpoint"] is not None:
        assert mine < g["steps"], g
    rate = re.search(r"\((\d+) steps/s\)", stdout)
    assert rate and abs(int(rate.group(1)) - mine / g["wall_s"]) <= 1, (rate, g)
    history = [json.loads(ln) for ln in (out / "history.jsonl").read_text().splitlines()]
    assert [h["epoch"] for h in history] == list(range(EPOCHS))
    assert not list((out / "bags").glob("*.partial")) and not list(out.glob(".*.json*"))
    bags = sorted((out / "bags").glob("*.mcap"))
    assert [b.name for b in bags] == [f"epoch_{e:04d}.mcap" for e in range(EPOCHS)]
    for name, t in covered.items():  # what the checkpoint covers is never written again
        assert (out / "bags" / name).stat().st_mtime_ns == t, name
    ids = []
    for e, bag in enumerate(bags):
        got = bag_content(bag)  # rosbags reads every message of every bag
        assert got["statuses"] == [0] * PER_BAG[e] and len(got["thetas"]) == PER_BAG[e]
        ids += got["ids"]
        ref = uninterrupted[e]
        assert got["thetas"] == ref["thetas"], (
            f"epoch {e}: other rollouts than the uninterrupted run's"
        )
        assert got["costs"] == ref["costs"] and got["noiseless_cost"] == ref["noiseless_cost"], e
        assert got["metadata"] == ref["metadata"], e
    assert len(ids) == len(set(ids)) == sum(PER_BAG), "a rollout recorded twice"


def test_fresh_run_refuses_a_folder_holding_a_run(crashed, tmp_path):
    """Check a learner started without resume in another run's folder.

    It stops with one clear line and leaves the files as they were.
    """
    out = tmp_path / "run"
    shutil.copytree(crashed("bag@2"), out, symlinks=True)
    before = {p: p.stat().st_mtime_ns for p in out.rglob("*") if p.is_file()}
    p = subprocess.run(
        [str(BIN / "learner_node"), "--ros-args", "-p", f"out_dir:={out}", "-p", "rollouts:=25"],
        env=ros_env(fresh_domain_id()),
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert p.returncode == 2, p.stdout + p.stderr
    assert (
        "holds a run" in p.stderr and "resume:=true" in p.stderr and "Traceback" not in p.stderr
    ), p.stderr
    assert {q: q.stat().st_mtime_ns for q in out.rglob("*") if q.is_file()} == before


def test_a_bad_crash_hook_is_a_clear_error(tmp_path):
    p = subprocess.run(
        [str(BIN / "learner_node"), "--ros-args", "-p", f"out_dir:={tmp_path / 'run'}"],
        env=ros_env(fresh_domain_id(), CPI2_CRASH_AFTER="rename@x"),
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert p.returncode == 2 and "CPI2_CRASH_AFTER must be STEP@EPOCH" in p.stderr, p.stderr
