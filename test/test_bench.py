"""``cpi2 bench``: the figures exist and are sane (no speed thresholds: machines are noisy)."""

import math

import pytest

from cpi2_ros.bench import measure_pingpong, measure_pingpong_pairs, run_bench

pytestmark = pytest.mark.slow  # the bench runs whole workloads

INPROCESS_KEYS = (
    "numba_compile_s",
    "numba_cache_load_s",
    "inprocess_rollouts_per_s",
    "inprocess_kernel_rollouts_per_s",
    "inprocess_rollouts_per_s_d3",
    "inprocess_rollouts_per_s_d6",
    "inprocess_rollouts_per_s_batch_10",
    "inprocess_rollouts_per_s_fresh_arrays",
    "inprocess_rollouts_per_s_numpy",
    "reproduce_via_points_wall_s",
)


def _positive(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) and v > 0


def test_run_bench_inprocess_quick():
    r = run_bench(inprocess_only=True, quick=True)
    for key in INPROCESS_KEYS:
        assert _positive(r[key]), (key, r.get(key))
    assert r["quick"] is True
    assert "graph_steps_per_s" not in r and "reproduce_via_points_wall_s_numpy" not in r
    assert r["executor"] in ("EventsExecutor", "SingleThreadedExecutor")
    m = r["machine"]
    assert m["cores"] >= 1 and m["python"] and m["numpy"]
    assert r["workload"]["reproduce"]["rollouts"] > 0


@pytest.mark.graph
@pytest.mark.parametrize(
    "recorder,messages,reliable",
    [(False, False, False), (True, False, False), (False, True, False), (False, False, True)],
)
def test_pingpong_measures_and_reaps_its_peers(recorder, messages, reliable):
    psutil = pytest.importorskip("psutil")
    r = measure_pingpong(
        roundtrips=500,
        warmup=50,
        domain_id=68,
        timeout=60.0,
        recorder=recorder,
        messages=messages,
        reliable=reliable,
        reliable_subscriptions=reliable,
    )
    assert r["publish"] == ("messages" if messages else "bytes")
    # publishers reliable as the graph's when recorded; subscriptions best effort unless asked
    assert r["step_reliability"] == ("reliable" if recorder or reliable else "best_effort")
    assert r["subscription_reliability"] == ("reliable" if reliable else "best_effort")
    assert len(r["pids"]) == (3 if recorder else 2)
    if recorder:
        assert set(r["cpu_us_per_roundtrip"]) == {"drive", "echo", "record"}
        # where the learner would be: off the peers' CPU when there is one to spare
        from cpi2_ros.ros.launcher import learner_cpus

        spare = learner_cpus([frozenset(r["pinned_cpus"])])
        assert r["recorder_cpus"] == (sorted(spare) if spare else None)
    assert _positive(r["roundtrips_per_s"])
    assert r["roundtrips"] == 500
    assert _positive(r["rtt_us_p50"]) and r["rtt_us_p50"] <= r["rtt_us_p99"]
    assert r["executor"] in ("EventsExecutor", "SingleThreadedExecutor")
    assert r["returncodes"][0] == 0  # the driver finished by itself
    for pid in r["pids"]:
        assert not psutil.pid_exists(pid), pid  # waited for, not a zombie


@pytest.mark.graph
def test_lockstep_measures_the_real_nodes_and_reaps_them():
    psutil = pytest.importorskip("psutil")
    from cpi2_ros.bench import measure_lockstep

    r = measure_lockstep(steps=2000, repeats=2, domain_id=69, timeout=90.0)
    assert r["steps"] == 2000 and len(r["steps_per_s_by_repeat"]) == 2
    assert all(_positive(v) for v in r["steps_per_s_by_repeat"]) and _positive(r["steps_per_s"])
    assert len(r["pids"]) == 2  # the simulator and the controller
    for pid in r["pids"]:
        assert not psutil.pid_exists(pid), pid


@pytest.mark.graph
def test_two_pingpongs_at_once_run_side_by_side_on_the_worker_cpus():
    psutil = pytest.importorskip("psutil")
    import os

    from cpi2_ros.ros.launcher import pair_cpus

    r = measure_pingpong_pairs(2, roundtrips=2000, warmup=100, domain_id=66, timeout=90.0)
    assert len(r["roundtrips_per_s"]) == 2 and all(_positive(v) for v in r["roundtrips_per_s"])
    assert r["roundtrips_per_s_sum"] == pytest.approx(sum(r["roundtrips_per_s"]))
    assert 0.0 < r["overlap"] <= 1.0  # the two timed windows overlapped
    expect = [sorted(c) if c else None for c in pair_cpus(2)]
    assert r["pinned_cpus"] == expect
    if len(os.sched_getaffinity(0)) >= 2:
        assert r["pinned_cpus"][0] != r["pinned_cpus"][1]  # one pair per CPU, as two workers
    assert len(r["pids"]) == 4 and r["returncodes"][0] == 0 and r["returncodes"][2] == 0
    for pid in r["pids"]:
        assert not psutil.pid_exists(pid), pid


@pytest.mark.graph
def test_the_learner_measured_alone_against_engine_workers():
    r = run_bench(only="learner", quick=True, domain_base=140)
    for key in (
        "learner_cpu_per_report_us",
        "learner_max_reports_per_s",
        "graph_engine_rollouts_per_s",
        "learner_cores_busy",
        "engine_worker_cpu_per_report_us",
        "learner_cpu_per_report_us_steps",
        "learner_max_reports_per_s_steps",
    ):
        assert _positive(r[key]), (key, r.get(key))
    assert r["learner_max_reports_per_s"] == pytest.approx(1e6 / r["learner_cpu_per_report_us"])
    for suffix, record in (("", ["rollout"]), ("_steps", ["rollout", "steps"])):
        (g,) = r["graph"][f"engine_2_workers{suffix}"]
        assert g["worker_kind"] == "engine" and g["workers"] == 2 and g["record"] == record
        assert g["rollouts"] == 100 + 19  # every report, evaluations included
    # only that section ran
    assert "inprocess_rollouts_per_s" not in r and "graph_steps_per_s" not in r
    assert r["workload"]["only"] == "learner"


def test_quiet_rounds_are_the_rounds_the_rest_of_the_machine_left_alone():
    from types import SimpleNamespace

    from cpi2_ros.bench.report import QUIET_CORES, load_figures

    def graph(k, rate, others):
        return {
            "round": k,
            "steps_per_s": 250 * rate,
            "rollouts_per_s": rate,
            "other_cores_busy": others,
        }

    busy = QUIET_CORES + 0.5
    rs = SimpleNamespace(
        graphs={
            1: [graph(0, 50, 0.1), graph(1, 40, busy), graph(2, 60, 0.0)],
            2: [graph(0, 90, 0.2), graph(1, 50, 0.1), graph(2, 96, 0.05)],
        },
        near=lambda k, what: 12500.0,
    )
    out = {}
    load_figures(out, rs)
    assert out["quiet_rounds"] == [0, 2]  # round 1's 1-worker run had company
    assert out["other_cores_busy_by_round"]["round_1"] == [busy, 0.1]
    assert out["workers_speedup_2_quiet"] == pytest.approx((90 / 50 + 96 / 60) / 2)
    assert out["graph_vs_pingpong_quiet"] == pytest.approx((50 * 250 + 60 * 250) / 2 / 12500)
    rs.graphs[1][0]["other_cores_busy"] = rs.graphs[1][2]["other_cores_busy"] = busy
    out = {}
    load_figures(out, rs)
    assert out["quiet_rounds"] == [] and "workers_speedup_2_quiet" not in out


def test_rounds_must_be_positive(capsys):
    from cpi2_ros.cli import main

    with pytest.raises(ValueError, match="rounds"):
        run_bench(inprocess_only=True, quick=True, rounds=0)
    assert main(["bench", "--rounds", "0"]) == 2
    assert "--rounds: expected a positive integer" in capsys.readouterr().err
    with pytest.raises(ValueError, match="only"):
        run_bench(only="graph")


def test_record_names_what_the_rounds_graph_runs_record(monkeypatch, tmp_path):
    from cpi2_ros.bench import rounds as rounds_mod
    from cpi2_ros.bench.report import graph_record

    assert graph_record(None) is None  # cpi2 run's default
    assert graph_record(["rollout", "state", "rollout"]) == ("rollout", "state")
    for bad in (["rollout", "bogus"], []):
        with pytest.raises(ValueError, match="record"):
            graph_record(bad)
    seen = []

    def graph(rollouts, workers, domain_id, out, record=None):
        seen.append(record)
        times = {"wall_s": 1.0, "startup_and_shutdown_s": 1.0, "s_per_rollout": 1.0}
        return {"record": list(record), "steps_per_s": 1.0, **times}

    monkeypatch.setattr(rounds_mod, "measure_graph", graph)
    pingpong = {"roundtrips_per_s": 2.0, "executor": "x", "publish": "bytes"}
    monkeypatch.setattr(rounds_mod, "measure_pingpong", lambda *a, **k: pingpong)
    rs = rounds_mod.Rounds(rounds_mod.Workload(True, 1, record=("rollout",)), pytest.fail)
    rs.pingpongs, rs.around = [[pingpong]], {0: {}}
    rs.graph(0, 1, tmp_path / "g")
    assert seen == [("rollout",)] and rs.graphs[1][0]["record"] == ["rollout"]


def test_cli_bench_record_reaches_run_bench(monkeypatch, capsys):
    import cpi2_ros.bench as bench
    from cpi2_ros.cli import main

    got = {}
    monkeypatch.setattr(bench, "run_bench", lambda **kw: got.update(kw) or {"ok": True})
    assert main(["bench", "--rounds", "2", "--record", "rollout", "command"]) == 0
    assert got["record"] == ["rollout", "command"] and got["rounds"] == 2
    assert main(["bench"]) == 0 and got["record"] is None
    capsys.readouterr()
    assert main(["bench", "--record", "bogus"]) == 2
    assert "--record" in capsys.readouterr().err


def test_the_learner_keeps_off_the_worker_pairs_cpus(monkeypatch):
    from cpi2_ros.ros import launcher

    monkeypatch.setattr(launcher.os, "sched_getaffinity", lambda pid: {0, 1, 2})
    assert launcher.pair_cpus(1) == [frozenset({0})]
    assert launcher.learner_cpus(launcher.pair_cpus(1)) == frozenset({1, 2})
    assert launcher.learner_cpus(launcher.pair_cpus(2)) == frozenset({2})
    assert launcher.learner_cpus(launcher.pair_cpus(3)) is None  # no CPU to spare: anywhere
    assert launcher.learner_cpus(launcher.pair_cpus(4)) is None
    assert launcher.learner_cpus([None, None]) is None  # --no-pin
    learner = launcher._learner_child({"seed": 0}, (), None, frozenset({1, 2}))
    assert learner.cpus == frozenset({1, 2}) and "cpi2_ros.ros.learner_node" in learner.argv
    assert launcher._learner_child({"seed": 0}, (), None).cpus is None
