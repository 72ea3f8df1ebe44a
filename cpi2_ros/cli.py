"""The ``cpi2`` command: reproduce, study, run, replay, inspect, bench.

Errors in flags, config files or paths print one ``cpi2: error: ...`` line and exit 2.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from .core.settings import ALGORITHMS, TASKS, SettingsError, load_settings


class CliError(Exception):
    """A user error: printed as one line, exit status 2."""


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, no usage dump
        raise CliError(f"{self.prog}: {message}")


def _algorithms(text: str) -> list[str]:
    names = [a.strip() for a in text.split(",") if a.strip()]
    bad = [a for a in names if a not in ALGORITHMS]
    if bad or not names:
        raise argparse.ArgumentTypeError(f"unknown algorithm(s) {', '.join(bad) or text!r}; choose from {', '.join(ALGORITHMS)}")
    return names


def _positive_int(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}")
    return v


def _non_negative_int(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer >= 0, got {text!r}") from None
    if v < 0:
        raise argparse.ArgumentTypeError(f"expected an integer >= 0, got {text!r}")
    return v


def _positive_float(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}") from None
    if not v > 0 or v == float("inf"):
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}")
    return v


def _task_overrides(args) -> dict:
    ov: dict = {"task": {}, "experiment": {}}
    if getattr(args, "tolerance", None) is not None:
        ov["task"]["tolerance"] = args.tolerance
    if getattr(args, "gain_tolerance", None) is not None:
        ov["task"]["gain_tolerance"] = args.gain_tolerance
    return ov


def _out_dir(path: str) -> Path:
    out = Path(path).expanduser().resolve()
    if out.exists() and not out.is_dir():
        raise CliError(f"--out {path!r} exists and is not a directory")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise CliError(f"cannot create --out {path!r}: {exc.strerror or exc}") from None
    return out


def environment() -> dict:
    """Versions that shaped a run, for ``results.json``."""
    import platform

    import numpy as np

    from .core.engine import numba_available

    env = {"python": platform.python_version(), "numpy": np.__version__, "machine": platform.machine()}
    if numba_available():
        import numba

        env["numba"] = numba.__version__
    return env


def cmd_reproduce(args) -> int:
    from tqdm import tqdm

    from .core.experiment import reproduce, summarise
    from .plotting import write_figures

    ov = _task_overrides(args)
    ex = ov["experiment"]
    if args.algorithms is not None:
        ex["algorithms"] = args.algorithms
    for key in ("seeds", "rollouts", "seed_offset", "engine"):
        if getattr(args, key) is not None:
            ex[key] = getattr(args, key)
    settings = load_settings(args.task, args.config, ov)
    out = _out_dir(args.out)
    e = settings["experiment"]
    total = len(e["algorithms"]) * e["rollouts"]
    t0 = time.perf_counter()
    with tqdm(total=total, unit="rollout", desc=f"{args.task} x {e['seeds']} seeds", file=sys.stderr,
              disable=args.quiet) as bar:
        results, sessions = reproduce(settings, bar.update)
    wall = time.perf_counter() - t0
    results["summary"] = summarise(results)
    results["environment"] = environment() | {"wall_s": wall}
    (out / "results.json").write_text(json.dumps(results, indent=1))
    figures = write_figures(results, sessions, out)
    print(f"{args.task}: {e['seeds']} seeds x {e['rollouts']} rollouts in {wall:.1f} s")
    print(f"{'algorithm':10s} {'rollouts to task (median [q25-q75])':38s} reached  final cost (median)")
    for row in results["summary"]:
        print(f"{row['algorithm']:10s} {row['rollouts_to_task_median']:7.1f} [{row['rollouts_to_task_q25']:.0f}-"
              f"{row['rollouts_to_task_q75']:.0f}]{'':22s} {row['reached']:2d}/{row['seeds']:<2d}   "
              f"{row['final_cost_median']:.4g}")
    print(f"wrote {out / 'results.json'}, " + ", ".join(str(p) for p in figures))
    return 0


def cmd_study(args) -> int:
    from .study import main

    return main(args)


def cmd_bench(args) -> int:
    from .bench import run_bench

    print(json.dumps(run_bench(inprocess_only=args.inprocess, quick=args.quick, rounds=args.rounds), indent=1))
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="cpi2", description="C-PI², PI² and PoWER for variable-impedance skills, in-process or on a ROS 2 graph.")
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)

    r = sub.add_parser("reproduce", help="reproduce the paper's figures in-process (many seeds)")
    r.add_argument("--task", choices=TASKS, default="via-points")
    r.add_argument("--algorithms", type=_algorithms, default=None, help="comma list of cpi2,pi2,power (default: the task's)")
    r.add_argument("--seeds", type=_positive_int, default=None, help="number of seeds (default 10)")
    r.add_argument("--seed-offset", dest="seed_offset", type=_non_negative_int, default=None, help="first seed (default 0)")
    r.add_argument("--rollouts", type=_positive_int, default=None, help="rollouts per seed (default 2005)")
    r.add_argument("--tolerance", type=_positive_float, default=None, help="via-point success radius [m] (default 0.01)")
    r.add_argument("--gain-tolerance", dest="gain_tolerance", type=_positive_float, default=None,
                   help="via-gain success bound on ||K_t - K_i||_F [N/m] (default 5)")
    r.add_argument("--engine", choices=("auto", "numba", "numpy"), default=None)
    r.add_argument("--config", default=None, help="YAML file with the nested settings it changes")
    r.add_argument("--out", default="results", help="output folder (default ./results)")
    r.add_argument("--quiet", action="store_true", help="no progress bar")
    r.set_defaults(func=cmd_reproduce)

    st = sub.add_parser("study", help="run a grid of presets/settings x algorithms x stiffness structures x seeds "
                        "in-process; write study.json, study.md and figures")
    st.add_argument("study", help="study YAML (see studies/)")
    st.add_argument("--out", required=True, help="output folder")
    st.add_argument("--quiet", action="store_true", help="no progress bar")
    st.set_defaults(func=cmd_study)

    b = sub.add_parser("bench", help="print benchmark figures as JSON")
    b.add_argument("--inprocess", action="store_true", help="only the in-process figures")
    b.add_argument("--quick", action="store_true", help="smaller workloads (for a smoke test)")
    b.add_argument("--rounds", type=_positive_int, default=None,
                   help="rounds of the ROS 2 comparisons (default 10, 1 with --quick; about 40 s each)")
    b.set_defaults(func=cmd_bench)

    from .ros import cli as ros_cli  # imports no ROS module until a command runs

    ros_cli.add_commands(sub, _positive_int, _non_negative_int, _positive_float)
    return p


def main(argv=None) -> int:
    try:
        args = build_parser().parse_args(argv)
        return args.func(args)
    except (CliError, SettingsError) as exc:
        msg = str(exc)
        print(msg if msg.startswith("cpi2") else f"cpi2: error: {msg}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("cpi2: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
