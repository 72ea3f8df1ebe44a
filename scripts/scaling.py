#!/usr/bin/env python3
"""Rollouts per second of the graph for 1, 2, 4, 8 workers of each kind, on this machine.

Each point is the median of `--repeats` C-PI² runs, in rounds (every point once, then again;
`run_graph`, as `cpi2 run --worker-kind KIND --workers W`; default 300 rollouts, seed 0, no
figures), its rate the rollouts through the graph (evaluations included)
over the learner's learning wall time (discovery to the last result, what results.json reports
as `graph.wall_s`).  The learner's ceiling is 1e6 / its CPU time per report, read from the
engine-worker runs (the learner process's CPU time over that window, per report: what
`cpi2 bench --only learner` measures).  Writes JSON, a markdown table and a figure.

    scripts/scaling.py --out runs/scaling --figure docs/img/scaling.png --repeats 3
    scripts/scaling.py --long   # also 2005-rollout runs: 1, 2 engine, 2 composed, 2 separate
    scripts/scaling.py --repeats 0 --previous a/scaling.json b/scaling.json   # tables anew
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
from pathlib import Path

KINDS = ("separate", "composed", "engine")
LONG_RUNS = (("engine", 1), ("engine", 2), ("composed", 2), ("separate", 2))
STYLE = {"separate": "tab:blue", "composed": "tab:green", "engine": "tab:red"}


def one_run(kind: str, workers: int, rollouts: int, seed: int, domain: int, out: Path) -> dict:
    """One graph run in the new folder ``out``; its rate, wall times and CPU times per report."""
    from cpi2_ros.bench.graph import measure_graph

    g = measure_graph(rollouts, workers, domain, out, seed=seed, kind=kind)
    row = {
        k: g[k]
        for k in (
            "worker_kind",
            "workers",
            "rollouts_budget",
            "rollouts",
            "reruns",
            "wall_s",
            "external_wall_s",
            "rollouts_per_s",
            "steps_per_s",
            "cpu_us_per_rollout",
            "cpu_cores_busy",
        )
    }
    row["other_cores_busy"] = g.get("other_cores_busy")
    print(
        f"scaling: {workers} {kind} worker(s), {rollouts} rollouts: {g['rollouts_per_s']:.1f} "
        f"rollouts/s ({g['wall_s']:.1f} s learning, {g['external_wall_s']:.1f} s in all; "
        f"learner {g['cpu_us_per_rollout']['learner']:.0f} us CPU per report)",
        file=sys.stderr,
        flush=True,
    )
    return row


def medians(runs: list[dict]) -> list[dict]:
    """One row per (kind, workers, budget): the median rate and wall time, and every run's."""
    import numpy as np

    groups: dict = {}
    for r in runs:
        groups.setdefault((r["worker_kind"], r["workers"], r["rollouts_budget"]), []).append(r)
    out = []
    for group in groups.values():
        ranked = sorted(group, key=lambda r: r["rollouts_per_s"])
        row = dict(ranked[len(ranked) // 2])  # its CPU times stand for the group's
        row["rollouts_per_s_all"] = [r["rollouts_per_s"] for r in group]
        row["wall_s_all"] = [r["wall_s"] for r in group]
        row["rollouts_per_s"] = float(np.median(row["rollouts_per_s_all"]))
        row["wall_s"] = float(np.median(row["wall_s_all"]))
        out.append(row)
    return out


def ceiling(rows: list[dict]) -> float | None:
    """Return the learner's ceiling [reports/s]: 1e6 / its median CPU per report (engine runs)."""
    import numpy as np

    cpu = [r["cpu_us_per_rollout"]["learner"] for r in rows if r["worker_kind"] == "engine"]
    return 1e6 / float(np.median(cpu)) if cpu else None


def markdown(rows: list[dict], workers: list[int], kinds: list[str], cap: float | None) -> str:
    """Tabulate rollouts/s (learning wall time) per worker count and kind."""
    by = {(r["worker_kind"], r["workers"]): r for r in rows}
    lines = [
        "| workers | " + " | ".join(f"{k} rollouts/s (wall s)" for k in kinds) + " |",
        "|---:|" + "---:|" * len(kinds),
    ]
    for w in workers:
        cells = [_cell(by[k, w]) if (k, w) in by else "–" for k in kinds]
        lines.append(f"| {w} | " + " | ".join(cells) + " |")
    if cap is not None:
        lines.append("")
        lines.append(
            f"Learner ceiling (1e6 / its CPU time per report, engine runs): {cap:.0f} reports/s."
        )
    return "\n".join(lines) + "\n"


def _cell(r: dict) -> str:
    rates = r.get("rollouts_per_s_all", [r["rollouts_per_s"]])
    spread = f" [{min(rates):.0f}–{max(rates):.0f}]" if len(rates) > 1 else ""
    return f"{r['rollouts_per_s']:.0f}{spread} ({r['wall_s']:.1f})"


def figure(rows: list[dict], kinds: list[str], cap: float | None, path: Path) -> Path:
    """Rollouts/s over the number of workers, one line per kind, and the learner's ceiling."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    for k in kinds:
        mine = sorted((r for r in rows if r["worker_kind"] == k), key=lambda r: r["workers"])
        if mine:
            w = [r["workers"] for r in mine]
            ax.plot(w, [r["rollouts_per_s"] for r in mine], marker="o", color=STYLE[k], label=k)
            for r in mine:  # every run's rate: the spread a shared machine gives
                rates = r.get("rollouts_per_s_all", [])
                ax.plot([r["workers"]] * len(rates), rates, "_", color=STYLE[k], markersize=9)
    if cap is not None:
        ax.axhline(cap, color="0.4", linestyle="--", linewidth=1, label="learner ceiling")
    ax.set_xscale("log", base=2)
    ax.set_xticks(sorted({r["workers"] for r in rows}))
    ax.get_xaxis().set_major_formatter(matplotlib.ticker.ScalarFormatter())
    ax.set_xlabel("workers")
    ax.set_ylabel("rollouts/s (learning wall time; median, each run)")
    ax.set_yscale("log")
    ax.set_title(f"C-PI² through the graph, {os.cpu_count()} cores")
    ax.grid(True, alpha=0.3)
    ax.legend()
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def main(argv=None) -> int:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--workers", type=int, nargs="+", default=[1, 2, 4, 8])
    p.add_argument("--kinds", nargs="+", choices=KINDS, default=list(KINDS))
    p.add_argument("--rollouts", type=int, default=300)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--repeats", type=int, default=1, help="runs per point (the median is kept)")
    p.add_argument("--long", action="store_true", help="also the 2005-rollout runs")
    p.add_argument(
        "--previous",
        type=Path,
        nargs="*",
        default=[],
        help="scaling.json of earlier passes whose runs count too (more repeats)",
    )
    p.add_argument("--domain-base", dest="domain_base", type=int, default=80)
    p.add_argument("--out", type=Path, default=Path("runs/scaling"), help="scaling.json, .md")
    p.add_argument("--figure", type=Path, default=None, help="default OUT/scaling.png")
    args = p.parse_args(argv)
    from cpi2_ros.bench.machine import machine_info

    args.out.mkdir(parents=True, exist_ok=True)
    plan = []
    for _ in range(args.repeats):  # rounds, the kinds side by side: a drift favours none
        plan += [(k, w, args.rollouts) for w in args.workers for k in args.kinds]
        plan += [(k, w, 2005) for k, w in LONG_RUNS] if args.long else []
    rows, long_rows, errors = [], [], []
    with tempfile.TemporaryDirectory(prefix="cpi2_scaling_") as tmp:
        for n, (k, w, budget) in enumerate(plan):
            domain = args.domain_base + KINDS.index(k)
            try:
                r = one_run(k, w, budget, args.seed, domain, Path(tmp) / f"run{n}")
            except RuntimeError as exc:  # kept, and the rest goes on
                errors.append(f"{w} {k}, {budget} rollouts: {exc}")
                print(f"scaling: {errors[-1]}", file=sys.stderr, flush=True)
                continue
            (long_rows if budget == 2005 else rows).append(r)
            partial = {"runs": rows + long_rows, "errors": errors}  # a stopped pass keeps these
            (args.out / "scaling.partial.json").write_text(json.dumps(partial, indent=1))
    for prev in args.previous:
        data = json.loads(prev.read_text())
        old = data.get("runs") or data["rows"] + data["long"]
        rows += [r for r in old if r["rollouts_budget"] != 2005]
        long_rows += [r for r in old if r["rollouts_budget"] == 2005]
    runs = rows + long_rows
    rows, long_rows = medians(rows), medians(long_rows)
    cap = ceiling(runs)
    table = markdown(rows, args.workers, args.kinds, cap)
    others = [r["other_cores_busy"] for r in runs if r.get("other_cores_busy") is not None]
    if others:  # a shared machine: what everybody else took meanwhile
        table += (
            f"\nOther processes kept {min(others):.2f} to {max(others):.2f} cores busy during "
            f"the runs (median {sorted(others)[len(others) // 2]:.2f}).\n"
        )
    result = {
        "machine": machine_info(),
        "rows": rows,
        "long": long_rows,
        "ceiling": cap,
        "runs": runs,
        "errors": errors,
    }
    (args.out / "scaling.json").write_text(json.dumps(result, indent=1))
    (args.out / "scaling.md").write_text(table)
    fig = figure(rows, args.kinds, cap, args.figure or args.out / "scaling.png")
    print(table)
    for r in long_rows:
        print(
            f"2005 rollouts, {r['workers']} {r['worker_kind']}: {r['wall_s']:.1f} s learning "
            f"(runs {', '.join(f'{w:.1f}' for w in r['wall_s_all'])}), "
            f"{r['external_wall_s']:.1f} s in all, {r['rollouts_per_s']:.0f} rollouts/s"
        )
    print(f"wrote {args.out / 'scaling.json'}, {args.out / 'scaling.md'}, {fig}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
