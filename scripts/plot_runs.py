#!/usr/bin/env python3
"""Merge the results.json of several run folders into one results.json and Fig. 1.

The runs (e.g. `cpi2 run` with different seeds) can then be compared like `cpi2 reproduce`
output.

    scripts/plot_runs.py runs/seed0 runs/seed1 runs/seed2 --out runs/merged
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def merge(folders: list[Path]) -> dict:
    merged: dict = {}
    for folder in folders:
        res = json.loads((folder / "results.json").read_text())
        if not merged:
            merged = {
                "task": res["task"],
                "settings": res["settings"],
                "algorithms": {},
                "sources": [],
            }
        elif res["task"] != merged["task"]:
            raise SystemExit(f"plot_runs: {folder} is a {res['task']} run, not {merged['task']}")
        merged["sources"].append(str(folder))
        for name, r in res["algorithms"].items():
            m = merged["algorithms"].setdefault(
                name,
                {
                    "eval_rollouts": r["eval_rollouts"],
                    "noiseless_cost": [],
                    "rollouts_to_task": [],
                    "final_noiseless_cost": [],
                },
            )
            if r["eval_rollouts"] != m["eval_rollouts"]:
                raise SystemExit(f"plot_runs: {folder} has other evaluation points for {name}")
            for key in ("noiseless_cost", "rollouts_to_task", "final_noiseless_cost"):
                m[key].extend(r[key])
    return merged


def main(argv=None) -> int:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("folders", nargs="+", type=Path)
    p.add_argument("--out", type=Path, required=True)
    args = p.parse_args(argv)
    from cpi2_ros.core.experiment import summarise
    from cpi2_ros.plotting import fig_cost

    merged = merge(args.folders)
    merged["summary"] = summarise(merged)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "results.json").write_text(json.dumps(merged, indent=1))
    fig = fig_cost(merged, args.out / "fig1_cost.png")
    for row in merged["summary"]:
        print(
            f"{row['algorithm']}: rollouts to task median {row['rollouts_to_task_median']} over "
            f"{row['seeds']} runs"
        )
    print(f"wrote {args.out / 'results.json'} and {fig}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
