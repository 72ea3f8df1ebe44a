"""The graph with engine workers (``cpi2 run --worker-kind engine``): the in-process numbers."""

from __future__ import annotations

import json
import time

import numpy as np
import pytest

from graph_util import Output, communicate, cpi2, fresh_domain_id, reap

pytestmark = pytest.mark.graph  # every test here starts ROS 2 nodes
ROLLOUTS, SEED = 100, 0


def run_cpi2(options: str, out) -> tuple[int, str]:
    """``cpi2 run OPTIONS --out OUT`` in a domain of its own: its status and output."""
    domain = fresh_domain_id()
    argv = ["run", *options.split(), "--out", str(out), "--domain-id", str(domain)]
    proc = cpi2(*argv, domain_id=domain)
    try:
        stdout = communicate(proc)
    finally:
        reap(proc)
    return proc.returncode, stdout


@pytest.fixture(scope="module")
def reference():
    """Run the same settings in-process (what ``cpi2 reproduce`` computes for one seed)."""
    from cpi2_ros.core.experiment import Session
    from cpi2_ros.core.settings import load_settings

    experiment = dict(seeds=1, seed_offset=SEED, rollouts=ROLLOUTS, algorithms=["cpi2"])
    s = load_settings("via-points", overrides={"experiment": experiment})
    return s, Session(s, "cpi2", [SEED]).run_all().result()


@pytest.mark.parametrize("workers", [1, 2])
def test_engine_workers_give_the_inprocess_results(tmp_path, reference, workers):
    settings, ref = reference
    out = tmp_path / "run"
    code, stdout = run_cpi2(
        f"--worker-kind engine --workers {workers} --rollouts {ROLLOUTS} --seed {SEED}",
        out,
    )
    assert code == 0, stdout
    assert f"{workers} engine worker(s)" in stdout
    res = json.loads((out / "results.json").read_text())
    r = res["algorithms"]["cpi2"]
    assert r["eval_rollouts"] == ref["eval_rollouts"]
    np.testing.assert_allclose(r["noiseless_cost"], ref["noiseless_cost"], rtol=1e-9, atol=0)
    for got, want in zip(r["final_mean"], ref["final_mean"], strict=True):  # the learned policy
        assert got.keys() == want.keys()
        for k in want:
            np.testing.assert_allclose(got[k], want[k], rtol=1e-9, atol=0)
    assert res["settings"] == json.loads(json.dumps(settings))
    g = res["graph"]
    # every rollout's report passed the learner's checks: no re-run, and its bags hold them all
    assert g["reruns"] == 0 and g["rollouts"] == ROLLOUTS + len(ref["eval_rollouts"])
    assert len(list((out / "bags").glob("*.mcap"))) == len(ref["eval_rollouts"])
    info = json.loads((out / "run.json").read_text())
    assert info["worker_kind"] == "engine" and info["workers"] == workers
    logs = sorted(p.name for p in (out / "logs").iterdir())
    names = ["worker_engine"] if workers == 1 else [f"worker_{i}_engine" for i in range(workers)]
    assert logs == sorted([f"{n}.log" for n in names])


def test_engine_workers_refuse_per_step_recording(tmp_path):
    code, stdout = run_cpi2("--worker-kind engine --record state", tmp_path / "run")
    assert code == 2 and "engine workers publish no per-step topics" in stdout
    assert not (tmp_path / "run").exists()


@pytest.mark.slow
def test_a_killed_engine_worker_is_restarted_and_changes_nothing(tmp_path):
    """Kill -9 of an engine worker mid-run: restarted, its rollouts re-run, the same results."""
    psutil = pytest.importorskip("psutil")
    from cpi2_ros.core.experiment import Session
    from cpi2_ros.core.settings import load_settings

    rollouts, domain, out = 2005, fresh_domain_id(), tmp_path / "run"
    argv = f"run --worker-kind engine --rollouts {rollouts} --seed 3 --out {out}"
    proc = cpi2(*argv.split(), "--domain-id", str(domain), domain_id=domain)
    try:
        output = Output(proc)
        end = time.monotonic() + 120
        while not any("epoch   20:" in line for line in output.lines):
            assert proc.poll() is None and time.monotonic() < end, "".join(output.lines)
            time.sleep(0.02)
        (worker,) = [
            p
            for p in psutil.Process(proc.pid).children(recursive=True)
            if "cpi2_ros.ros.engine_worker_node" in " ".join(p.cmdline())
        ]
        worker.kill()
        stdout = output.wait()
    finally:
        reap(proc)
    assert proc.returncode == 0, stdout
    assert "worker_engine exited with status -9; restarting it" in stdout
    res = json.loads((out / "results.json").read_text())
    assert res["graph"]["reruns"] >= 1
    experiment = dict(seeds=1, seed_offset=3, rollouts=rollouts, algorithms=["cpi2"])
    s = load_settings("via-points", overrides={"experiment": experiment})
    ref = Session(s, "cpi2", [3]).run_all().result()
    got = res["algorithms"]["cpi2"]
    assert got["eval_rollouts"] == ref["eval_rollouts"]
    np.testing.assert_allclose(got["noiseless_cost"], ref["noiseless_cost"], rtol=1e-9, atol=0)
