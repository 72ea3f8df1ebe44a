#!/usr/bin/env python3
"""Wall time of a 100-rollout ``cpi2 run`` undisturbed and under a flood of mutated copies.

    python scripts/flood_bench.py [--rounds 3] [--rollouts 100] [--seconds 20] [--rate 160]

Each round runs the same learning run twice, in two fresh ROS domains: once alone, once while
``test/fuzz_graph.py --flood`` republishes the graph's own messages with one field mutated
(started first, so that it covers the whole run).  It prints, per run, the learner's wall time
(from workers discovered to the end, ``results.json``'s ``graph.wall_s``), the re-runs, and the
``cpi2 run`` process's wall time, then the flooded/undisturbed ratios of the medians, as JSON.
Both runs of a round must give the in-process results, else it says which did not.  It
measures; it asserts nothing about speed.  Run it in a network namespace of its own if other
ROS 2 graphs share the machine.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from cpi2_ros.bench.processes import ros_env

ROOT = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent


def reference(rollouts: int, seed: int) -> list[float]:
    from cpi2_ros.core.experiment import one_seed

    return one_seed("via-points", "cpi2", rollouts, seed)["noiseless_cost"][0]


def one_run(
    out: Path, domain: int, rollouts: int, seed: int, flood: tuple[float, float] | None
) -> dict:
    fl = None
    if flood is not None:
        fl = subprocess.Popen(
            [
                sys.executable,
                str(ROOT / "test" / "fuzz_graph.py"),
                "--domain-id",
                str(domain),
                "--flood",
                str(flood[0]),
                "--rate",
                str(flood[1]),
                "--out",
                str(out) + ".flood.json",
            ],
            env=ros_env(domain),
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            text=True,
        )
    t0 = time.monotonic()
    p = subprocess.run(
        [
            str(BIN / "cpi2"),
            "run",
            *("--rollouts", str(rollouts), "--seed", str(seed)),
            *("--out", str(out), "--domain-id", str(domain), "--quiet"),
        ],
        env=ros_env(domain),
        capture_output=True,
        text=True,
    )
    wall = time.monotonic() - t0
    res: dict = {"status": p.returncode, "process_wall_s": round(wall, 2)}
    if fl is not None:
        _, err = fl.communicate(timeout=flood[0] + 120)
        res["flood_status"] = fl.returncode
        try:
            summary = json.loads(Path(str(out) + ".flood.json").read_text())
            res["flood_sent"], res["flood_rate"] = summary["sent"], summary["rate_sent"]
        except (OSError, ValueError):
            res["flood_error"] = err[-500:]
    try:
        r = json.loads((out / "results.json").read_text())
    except (OSError, ValueError):
        res["error"] = p.stdout[-1000:]
        return res
    g = r["graph"]
    res.update(
        learner_wall_s=round(g["wall_s"], 2),
        reruns=g["reruns"],
        rollouts_run=g["rollouts"],
        noiseless_cost=r["algorithms"]["cpi2"]["noiseless_cost"][0],
    )
    return res


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--rollouts", type=int, default=100)
    ap.add_argument("--seed", type=int, default=3)
    ap.add_argument("--seconds", type=float, default=20.0, help="how long the flood lasts")
    ap.add_argument("--rate", type=float, default=160.0, help="mutated copies per second")
    ap.add_argument(
        "--domain-id", type=int, default=150, help="first of the domains used (two per round)"
    )
    ap.add_argument(
        "--keep", type=Path, default=None, help="keep the run folders (and their logs) here"
    )
    a = ap.parse_args(argv)
    import numpy as np

    ref = reference(a.rollouts, a.seed)
    runs: dict[str, list[dict]] = {"undisturbed": [], "flooded": []}
    with tempfile.TemporaryDirectory(prefix="cpi2_flood_") as tmp:
        if a.keep is not None:
            a.keep.mkdir(parents=True, exist_ok=True)
            tmp = str(a.keep)
        for i in range(a.rounds):
            for kind in ("undisturbed", "flooded"):
                domain = a.domain_id + 2 * i + (kind == "flooded")
                r = one_run(
                    Path(tmp) / f"{kind}_{i}",
                    domain,
                    a.rollouts,
                    a.seed,
                    (a.seconds, a.rate) if kind == "flooded" else None,
                )
                cost = r.pop("noiseless_cost", None)
                r["same_results"] = cost is not None and bool(
                    np.allclose(cost, ref, rtol=1e-9, atol=0)
                )
                runs[kind].append(r)
                print(json.dumps({"round": i, "run": kind, **r}), flush=True)
    med = {
        k: {
            m: statistics.median(r[m] for r in v if m in r)
            for m in ("learner_wall_s", "process_wall_s")
            if any(m in r for r in v)
        }
        for k, v in runs.items()
    }
    ratio = {
        m: round(med["flooded"][m] / med["undisturbed"][m], 2)
        for m in med["undisturbed"]
        if m in med["flooded"]
    }
    print(
        json.dumps(
            {
                "rollouts": a.rollouts,
                "flood_seconds": a.seconds,
                "flood_rate": a.rate,
                "medians": med,
                "flooded_over_undisturbed": ratio,
                "all_same_results": all(r["same_results"] for v in runs.values() for r in v),
            },
            indent=1,
        )
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
