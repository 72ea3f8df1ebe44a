"""``run_bench``: every measurement back to back, and the figures derived from them."""

from __future__ import annotations

import tempfile
import time
from pathlib import Path
from typing import Sequence

import numpy as np

from ..graph.run_files import DEFAULT_RECORD, RECORDABLE
from .graph import measure_graph
from .inprocess import (
    DIMENSIONS,
    measure_inprocess_rollouts,
    measure_numba_compile,
    measure_reproduce,
)
from .machine import configured_executor, graph_executors, loadavg, machine_info
from .pingpong import measure_pingpong
from .processes import log
from .rounds import Rounds, Workload

PINGPONG_KEYS = (
    "roundtrips",
    "rtt_us_mean",
    "rtt_us_p50",
    "rtt_us_p90",
    "rtt_us_p99",
    "resends",
    "cpu_us_per_roundtrip",
    "driver_cpu_us_per_roundtrip",
    "external_wall_s",
    "other_cores_busy",
)


#: The sections ``only`` can select (``cpi2 bench --only``).
SECTIONS = ("inprocess", "learner")


def run_bench(
    inprocess_only: bool = False,
    quick: bool = False,
    domain_base: int = 60,
    rounds: int | None = None,
    only: str | None = None,
    record: Sequence[str] | None = None,
) -> dict:
    """Measure everything once, back to back; see :mod:`cpi2_ros.bench` for the keys.

    ``rounds``: how many rounds of the ROS 2 comparisons (default 10, 1 if ``quick``); each round
    takes about 40 s here, and more rounds narrow the medians on a machine that drifts.
    ``only``: one section of :data:`SECTIONS` (``inprocess`` is ``inprocess_only``; ``learner``
    the learner measured alone, :func:`learner_figures`).  ``record``: what the rounds', the
    composed and the unpinned graph runs record (``cpi2 run --record``; default its default, the
    reports and every step); the learner section and the ``--record state command`` run keep
    their own.
    """
    if rounds is not None and rounds < 1:
        raise ValueError(f"rounds must be at least 1, got {rounds}")
    if only is not None and only not in SECTIONS:
        raise ValueError(f"only must be one of {', '.join(SECTIONS)}, got {only!r}")
    record = graph_record(record)
    only = "inprocess" if inprocess_only else only
    t_all = time.perf_counter()
    out: dict = {
        "quick": bool(quick),
        "executor": configured_executor(),
        "machine": machine_info(),
    }
    work: dict = {"only": only}
    load = Workload(quick, rounds or (1 if quick else 10), domain_base, record)
    if only in (None, "inprocess"):
        inprocess_figures(out, work, quick)
    if only is None:
        work["ros_rounds"] = load.rounds
        work["graph_record"] = list(record or DEFAULT_RECORD)
        log(f"the graph runs record {' '.join(work['graph_record'])}")
        ros_figures(out, load)
    if only in (None, "learner"):
        learner_figures(out, work, load)
    out["workload"] = work
    out["machine"]["loadavg_at_end"] = loadavg()
    out["bench_wall_s"] = time.perf_counter() - t_all
    log(f"done in {out['bench_wall_s']:.1f} s")
    return out


def graph_record(record: Sequence[str] | None) -> tuple[str, ...] | None:
    """Return what the graph runs record (``cpi2 run --record``), once each; None: the default.

    Raises ``ValueError`` for a topic ``cpi2 run`` cannot record.
    """
    if record is None:
        return None
    bad = [t for t in record if t not in RECORDABLE]
    if bad or not record:
        raise ValueError(
            f"record must list topics of {', '.join(RECORDABLE)}, got {list(record)!r}"
        )
    return tuple(dict.fromkeys(record))


def _error(out: dict, exc: Exception | str) -> None:
    """Keep why a measurement is missing, and go on."""
    out.setdefault("errors", []).append(str(exc))


def _graph_once(rollouts: int, workers: int, domain_id: int, name: str, **kwargs) -> dict:
    """:func:`~cpi2_ros.bench.graph.measure_graph` in a run folder that is removed afterwards."""
    with tempfile.TemporaryDirectory(prefix="cpi2_bench_") as tmp:
        return measure_graph(rollouts, workers, domain_id, Path(tmp) / name, **kwargs)


def learner_figures(out: dict, work: dict, load: Workload) -> None:
    """Measure the learner alone: its CPU time per report, against engine workers.

    Engine workers (:mod:`cpi2_ros.ros.engine_worker_node`) answer a rollout in well under a
    millisecond, so the learner always has a report to handle: the run goes as fast as the
    learner does.  ``learner_cpu_per_report_us`` is the learner process's CPU time (every
    thread: rclpy, DDS, the epoch commits) over its learning window, per ``rollout/done``
    report it took (evaluations included), with bags of the reports only (``--record
    rollout``); ``learner_max_reports_per_s`` = 1e6 / that, the rate one learner core would
    allow.  The ``*_steps`` figures repeat the run with the default bags, which also hold every
    step rebuilt from the reports.  ``graph_engine_rollouts_per_s`` is what the report-only run
    reached on this machine, and ``learner_cores_busy`` the learner's share of a core meanwhile.
    """
    rollouts = 100 if load.quick else 2005
    for suffix, record, domain in (("", ["rollout"], 13), ("_steps", None, 14)):
        log(
            f"the learner alone: {rollouts} rollouts with 2 engine workers, record "
            f"{record or 'default'} (domain {load.domain_base + domain})"
        )
        try:
            g = _graph_once(
                rollouts, 2, load.domain_base + domain, "learner", kind="engine", record=record
            )
        except RuntimeError as exc:
            _error(out, exc)
            return
        cpu_us = g["cpu_us_per_rollout"]["learner"]
        out[f"learner_cpu_per_report_us{suffix}"] = cpu_us
        out[f"learner_max_reports_per_s{suffix}"] = 1e6 / cpu_us
        out.setdefault("graph", {})[f"engine_2_workers{suffix}"] = [g]
        log(
            f"learner: {cpu_us:.0f} us CPU per report, at most {1e6 / cpu_us:.0f} reports/s; "
            f"the run reached {g['rollouts_per_s']:.0f} rollouts/s"
        )
        if not suffix:
            out["graph_engine_rollouts_per_s"] = g["rollouts_per_s"]
            out["learner_cores_busy"] = cpu_us * g["rollouts_per_s"] / 1e6
            out["engine_worker_cpu_per_report_us"] = g["cpu_us_per_rollout"]["worker"]
    work["learner"] = {"rollouts_budget": rollouts, "workers": 2, "worker_kind": "engine"}


def inprocess_figures(out: dict, work: dict, quick: bool) -> None:
    """Measure the numba compile and the whole and kernel-only rollouts/s in D = 2, 3, 6.

    Then the whole via-point ``reproduce``.
    """
    log("numba: compile from an empty cache, load from it, warm up")
    nc = measure_numba_compile()
    out["numba_compile_s"] = None if nc is None else nc["compile_s"]
    if nc is not None:
        out["numba_cache_load_s"] = nc["cache_load_s"]
        work["numba_warm_up_s"] = nc["warm_up_s"]
    log(f"numba {nc}")
    work["inprocess"] = {}
    for D in DIMENSIONS:
        ip = measure_inprocess_rollouts(D, repeats=3 if quick else 10)
        suffix = "" if D == 2 else f"_d{D}"
        out[f"inprocess_rollouts_per_s{suffix}"] = ip["rollouts_per_s"]
        out[f"inprocess_kernel_rollouts_per_s{suffix}"] = ip["kernel_rollouts_per_s"]
        if D == 2:
            out["inprocess_rollouts_per_s_fresh_arrays"] = ip["fresh_rollouts_per_s"]
        work["inprocess"][f"d{D}"] = {
            k: ip[k]
            for k in (
                "batch",
                "repeats",
                "call_s_median",
                "call_s_min",
                "kernel_call_s_median",
                "numpy_schedules_s",
            )
        }
        log(
            f"in-process D = {D}: {ip['rollouts_per_s']:.0f} whole rollouts/s, "
            f"{ip['kernel_rollouts_per_s']:.0f} "
            "kernel-only"
        )
    small = measure_inprocess_rollouts(2, seeds=10, per_seed=1, repeats=50 if not quick else 10)
    out["inprocess_rollouts_per_s_batch_10"] = small[
        "rollouts_per_s"
    ]  # one PoWER update of 10 seeds
    ipn = measure_inprocess_rollouts(2, repeats=1 if quick else 3, engine="numpy")
    out["inprocess_rollouts_per_s_numpy"] = ipn["rollouts_per_s"]
    log(
        f"in-process: {small['rollouts_per_s']:.0f} whole rollouts/s in batches of 10; "
        f"{ipn['rollouts_per_s']:.0f} with the numpy engine"
    )
    r = measure_reproduce("auto", quick)
    out["reproduce_via_points_wall_s"] = r["wall_s"]
    work["reproduce"] = {k: r[k] for k in ("algorithms", "seeds", "rollouts")}
    log(
        f"reproduce via-points {r['wall_s']:.2f} s ({r['seeds']} seeds x {r['rollouts']} rollouts)"
    )
    if not quick:
        rn = measure_reproduce("numpy")
        out["reproduce_via_points_wall_s_numpy"] = rn["wall_s"]
        log(f"reproduce via-points, numpy engine {rn['wall_s']:.2f} s")


def ros_figures(out: dict, load: Workload) -> None:
    """Measure the rounds and what is derived from them, then the single comparisons."""
    rs = Rounds(load, lambda msg: _error(out, msg))
    rs.run()
    pingpong_figures(out, rs)
    graph_figures(out, rs)
    load_figures(out, rs)
    pairs_figures(out, rs)
    out["graph"] = {f"workers_{w}": gs for w, gs in rs.graphs.items()}
    lockstep_figures(out, rs)
    composed_figures(out, load)
    recorded_figures(out, load)
    reliable_figures(out, load)
    if not load.quick:
        single_and_unpinned_figures(out, load)


def pingpong_figures(out: dict, rs: Rounds) -> None:
    """Report the ping-pong around each round's 1-worker graph.

    Also the first ping-pong's details.
    """
    pp = rs.pingpongs[0][0]
    pp_round = [rs.near(k, "workers_1") for k in range(rs.load.rounds)]
    out["rclpy_pingpong_roundtrips_per_s"] = float(np.median(pp_round))
    out["executor"] = pp["executor"]
    out["graph_executors"] = graph_executors()
    out["machine"]["rmw"] = pp["rmw"]
    out["pingpong"] = {k: pp[k] for k in PINGPONG_KEYS if k in pp}
    out["pingpong"]["roundtrips_per_s_by_round"] = pp_round  # around each round's 1-worker graph
    out["pingpong"]["roundtrips_per_s_all"] = [
        [p["roundtrips_per_s"] for p in r] for r in rs.pingpongs
    ]


def graph_figures(out: dict, rs: Rounds) -> None:
    """Report the 1- and 2-worker graphs.

    Their steps/s, against their ping-pongs, and the 2-worker speed-up.
    """
    g1 = {g["round"]: g for g in rs.graphs[1]}
    g2 = {g["round"]: g for g in rs.graphs[2]}
    if not g1:
        return
    mid = sorted(g1.values(), key=lambda g: g["steps_per_s"])[len(g1) // 2]
    out["graph_steps_per_s"] = mid["steps_per_s"]
    out["graph_s_per_rollout"] = mid[
        "s_per_rollout"
    ]  # evaluation rollouts included, as in results.json
    ratios = [g["steps_per_s"] / rs.near(k, "workers_1") for k, g in g1.items()]
    out["graph_vs_pingpong"] = float(np.median(ratios))
    out["graph_vs_pingpong_by_round"] = ratios
    if (
        rs.pingpongs_messages
    ):  # against the ping-pong that publishes rclpy messages, the same round
        pm = [p["roundtrips_per_s"] for p in rs.pingpongs_messages]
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
        r2 = [g["steps_per_s"] / rs.near(k, "workers_2") for k, g in g2.items()]
        out["graph_2_workers_vs_pingpong"] = float(np.median(r2))


#: Cores other processes may keep busy during both graph runs of a round for it to count as quiet.
QUIET_CORES = 0.25


def load_figures(out: dict, rs: Rounds) -> None:
    """Report what the rest of the machine took during each round's graph runs; the quiet rounds.

    On a shared machine other processes take CPU time from a round's runs, and not from its
    ping-pongs alike: the 2-worker graph needs the second CPU, which the ping-pong leaves idle, and
    the 1-worker graph shares it with its learner.  ``other_cores_busy_by_round`` gives, per round,
    the cores that processes other than the bench's kept busy during the 1- and the 2-worker run
    (the CPU monitor's machine total less the graph's own processes); the rounds in which both
    stayed at or below ``QUIET_CORES`` are ``quiet_rounds``, and ``graph_vs_pingpong_quiet`` and
    ``workers_speedup_2_quiet`` are the same per-round ratios' medians over those rounds alone.
    """
    g1 = {g["round"]: g for g in rs.graphs[1]}
    g2 = {g["round"]: g for g in rs.graphs[2]}
    rounds = sorted(set(g1) & set(g2))
    others = {
        k: [g[k].get("other_cores_busy") for g in (g1, g2)]
        for k in rounds
        if all(g[k].get("other_cores_busy") is not None for g in (g1, g2))
    }
    if not others:
        return
    out["other_cores_busy_by_round"] = {f"round_{k}": v for k, v in others.items()}
    quiet = [k for k, v in others.items() if max(v) <= QUIET_CORES]
    out["quiet_rounds"] = quiet
    if quiet:
        out["graph_vs_pingpong_quiet"] = float(
            np.median([g1[k]["steps_per_s"] / rs.near(k, "workers_1") for k in quiet])
        )
        out["workers_speedup_2_quiet"] = float(
            np.median([g2[k]["rollouts_per_s"] / g1[k]["rollouts_per_s"] for k in quiet])
        )


def pairs_figures(out: dict, rs: Rounds) -> None:
    """Report what the machine gives two lockstep pairs side by side.

    This is the ceiling of ``workers_speedup_2``.
    """
    if not rs.pairs:
        return
    scaling = {
        p["round"]: p["roundtrips_per_s_sum"] / rs.near(p["round"], "pairs") for p in rs.pairs
    }
    out["rclpy_pingpong_2_pairs_roundtrips_per_s"] = float(
        np.median([p["roundtrips_per_s_sum"] for p in rs.pairs])
    )
    out["pingpong_2_pairs_scaling"] = float(np.median(list(scaling.values())))
    out["pingpong_2_pairs_scaling_by_round"] = list(scaling.values())
    out["pingpong_2_pairs"] = rs.pairs
    g1 = {g["round"]: g for g in rs.graphs[1]}
    g2 = {g["round"]: g for g in rs.graphs[2]}
    rel = [
        g2[k]["rollouts_per_s"] / g1[k]["rollouts_per_s"] / scaling[k]
        for k in g1
        if k in g2 and k in scaling
    ]
    if rel:
        out["workers_speedup_2_vs_pingpong_2_pairs"] = float(np.median(rel))


def lockstep_figures(out: dict, rs: Rounds) -> None:
    """Report the lockstep loop alone, against the ping-pongs around it."""
    if not rs.locksteps:
        return
    out["lockstep_steps_per_s"] = float(np.median([lk["steps_per_s"] for lk in rs.locksteps]))
    lr = [lk["steps_per_s"] / rs.near(lk["round"], "lockstep") for lk in rs.locksteps]
    out["lockstep_vs_pingpong"] = float(np.median(lr))
    out["lockstep_vs_pingpong_by_round"] = lr
    out["lockstep"] = rs.locksteps


def composed_figures(out: dict, load: Workload) -> None:
    """Measure ``cpi2 run --compose`` against a composed ping-pong.

    The composed run has each worker's two nodes in one process.
    """
    log(
        "composed: each worker's two nodes in one process (cpi2 run --compose), and a ping-pong "
        "in one process"
    )
    try:
        pc = measure_pingpong(
            load.roundtrips, load.warmup, domain_id=load.domain_base + 8, composed=True
        )
        out["rclpy_pingpong_composed_roundtrips_per_s"] = pc["roundtrips_per_s"]
        # 4 times the rollouts: at 3 times the speed, a window as long as the others'
        gc = {
            w: _graph_once(
                4 * load.rollouts,
                w,
                load.domain_base + w,
                f"c{w}",
                composed=True,
                record=load.record,
            )
            for w in (1, 2)
        }
        out["graph"]["workers_1_composed"], out["graph"]["workers_2_composed"] = [gc[1]], [gc[2]]
        out["graph_composed_steps_per_s"] = gc[1]["steps_per_s"]
        out["graph_composed_2_workers_steps_per_s"] = gc[2]["steps_per_s"]
        out["graph_composed_vs_pingpong_composed"] = gc[1]["steps_per_s"] / pc["roundtrips_per_s"]
        if "graph_steps_per_s" in out:
            out["graph_composed_vs_graph"] = gc[1]["steps_per_s"] / out["graph_steps_per_s"]
        log(
            f"composed: ping-pong {pc['roundtrips_per_s']:.0f} round trips/s, graph "
            f"{gc[1]['steps_per_s']:.0f} "
            f"steps/s (1 worker), {gc[2]['steps_per_s']:.0f} (2 workers)"
        )
    except RuntimeError as exc:
        _error(out, exc)


def recorded_figures(out: dict, load: Workload) -> None:
    """Measure the 1-worker graph with the learner recording the per-step topics.

    The recorded per-step topics are the state and the command.
    """
    log("graph run with the per-step topics recorded (--record state command), for comparison")
    try:
        gs = _graph_once(
            load.rollouts, 1, load.domain_base + 9, "steps", record=["state", "command"]
        )
        out["graph"]["workers_1_per_step_topics"] = [gs]
        out["graph_steps_per_s_per_step_topics"] = gs["steps_per_s"]
        out["bag_bytes_per_step_per_step_topics"] = gs["bag_bytes_per_step"]
        log(
            f"graph with per-step topics recorded: {gs['steps_per_s']:.0f} steps/s, "
            f"{gs['bag_bytes_per_step']:.0f} bag bytes/step"
        )
    except RuntimeError as exc:
        _error(out, exc)


def reliable_figures(out: dict, load: Workload) -> None:
    """Measure the ping-pong with reliable QoS both ways.

    Then the one with a third process recording.
    """
    log("ping-pong with reliable publishers and subscriptions, for comparison")
    prl = measure_pingpong(
        load.roundtrips,
        load.warmup,
        domain_id=load.domain_base + 3,
        reliable=True,
        reliable_subscriptions=True,
    )
    out["rclpy_pingpong_reliable_roundtrips_per_s"] = prl["roundtrips_per_s"]
    out["pingpong_reliable"] = {
        k: prl[k] for k in ("cpu_us_per_roundtrip", "rtt_us_p50") if k in prl
    }
    log(f"reliable ping-pong {prl['roundtrips_per_s']:.0f} round trips/s")
    log("rclpy ping-pong with a third process recording both topics, for comparison")
    pr = measure_pingpong(
        load.roundtrips, load.warmup, domain_id=load.domain_base + 5, recorder=True
    )
    out["rclpy_pingpong_recorded_roundtrips_per_s"] = pr["roundtrips_per_s"]
    if "graph_steps_per_s_per_step_topics" in out:
        out["graph_vs_recorded_pingpong"] = (
            out["graph_steps_per_s_per_step_topics"] / pr["roundtrips_per_s"]
        )
    log(f"ping-pong {pr['roundtrips_per_s']:.0f} round trips/s with a recorder")


def single_and_unpinned_figures(out: dict, load: Workload) -> None:
    """Measure the ping-pong on the SingleThreadedExecutor.

    Then the ping-pong and the graph with no CPU affinity.
    """
    base = load.domain_base
    log("rclpy ping-pong with CPI2_EXECUTOR=single, for comparison")
    ps = measure_pingpong(load.roundtrips // 2, load.warmup, domain_id=base + 4, executor="single")
    out["rclpy_pingpong_roundtrips_per_s_single"] = ps["roundtrips_per_s"]
    log(f"ping-pong {ps['roundtrips_per_s']:.0f} round trips/s with the SingleThreadedExecutor")
    log("unpinned: the ping-pong and the 1-worker graph with no CPU affinity, for comparison")
    pu = measure_pingpong(load.roundtrips, load.warmup, domain_id=base + 6, pin=False)
    out["rclpy_pingpong_roundtrips_per_s_unpinned"] = pu["roundtrips_per_s"]
    try:
        gu = _graph_once(load.rollouts, 1, base + 7, "unpinned", pin=False, record=load.record)
        out["graph"]["workers_1_unpinned"] = [gu]
        out["graph_steps_per_s_unpinned"] = gu["steps_per_s"]
        out["graph_vs_pingpong_unpinned"] = gu["steps_per_s"] / pu["roundtrips_per_s"]
        log(
            f"unpinned: ping-pong {pu['roundtrips_per_s']:.0f} round trips/s, graph "
            f"{gu['steps_per_s']:.0f} steps/s"
        )
    except RuntimeError as exc:
        _error(out, exc)
