"""The ``cpi2`` command: reproduce, study, run, replay, inspect, export, bench.

Errors in flags, config files or paths print one ``cpi2: error: ...`` line and exit 2.
Over 500 lines: the argument parser of seven subcommands, each with its help texts; the work
itself is imported lazily from the modules that do it.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any, Callable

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
        raise argparse.ArgumentTypeError(
            f"unknown algorithm(s) {', '.join(bad) or text!r}; choose from {', '.join(ALGORITHMS)}"
        )
    return names


def _number(cast: Callable, ok: Callable, expected: str) -> Callable[[str], Any]:
    """Return an argparse type: ``cast(text)`` if ``ok`` holds for it, else one clear error."""

    def parse(text: str):
        try:
            v = cast(text)
        except ValueError:
            v = None
        if v is None or not ok(v):
            raise argparse.ArgumentTypeError(f"expected {expected}, got {text!r}")
        return v

    return parse


_positive_int = _number(int, lambda v: v >= 1, "a positive integer")
_non_negative_int = _number(int, lambda v: v >= 0, "an integer >= 0")
_positive_float = _number(float, lambda v: v > 0 and v != float("inf"), "a positive number")


def _with_progress(total: int, desc: str, quiet: bool, work: Callable) -> tuple[Any, float]:
    """Return ``work(update)`` and its wall time [s], with a progress bar of rollouts on stderr.

    ``work`` calls ``update(n)`` after every ``n`` rollouts.
    """
    from tqdm import tqdm

    t0 = time.perf_counter()
    with tqdm(total=total, unit="rollout", desc=desc, file=sys.stderr, disable=quiet) as bar:
        out = work(bar.update)
    return out, time.perf_counter() - t0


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


def cmd_reproduce(args) -> int:
    from .core.experiment import reproduce, summarise
    from .environment import environment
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
    (results, sessions), wall = _with_progress(
        total, f"{args.task} x {e['seeds']} seeds", args.quiet, lambda up: reproduce(settings, up)
    )
    results["summary"] = summarise(results)
    results["environment"] = environment() | {"wall_s": wall}
    (out / "results.json").write_text(json.dumps(results, indent=1))
    figures = write_figures(results, sessions, out)
    print(f"{args.task}: {e['seeds']} seeds x {e['rollouts']} rollouts in {wall:.1f} s")
    print(
        f"{'algorithm':10s} {'rollouts to task (median [q25-q75])':38s} reached  final cost "
        "(median)"
    )
    for row in results["summary"]:
        print(
            f"{row['algorithm']:10s} {row['rollouts_to_task_median']:7.1f} "
            f"[{row['rollouts_to_task_q25']:.0f}-"
            f"{row['rollouts_to_task_q75']:.0f}]{'':22s} {row['reached']:2d}/{row['seeds']:<2d}   "
            f"{row['final_cost_median']:.4g}"
        )
    print(f"wrote {out / 'results.json'}, " + ", ".join(str(p) for p in figures))
    return 0


def cmd_study(args) -> int:
    from .study import load_study, markdown_table, run_study, write_study

    study = load_study(args.study)
    out = _out_dir(args.out)
    total = sum(c["settings"]["experiment"]["rollouts"] for c in study["cells"])
    command = f"cpi2 study {args.study} --out {args.out}"
    desc = f"{study['name']}: {len(study['cells'])} cells x {study['seeds']} seeds"
    (rows, sessions), wall = _with_progress(
        total, desc, args.quiet, lambda up: run_study(study, up)
    )
    paths = write_study(study, rows, sessions, out, command, wall)
    print(markdown_table(study, rows, command))
    print(
        f"{study['name']}: {len(rows)} cells x {study['seeds']} seeds x {study['rollouts']} "
        f"rollouts in {wall:.1f} s"
    )
    print("wrote " + ", ".join(str(p) for p in paths))
    return 0


def cmd_bench(args) -> int:
    from .bench import run_bench

    print(
        json.dumps(
            run_bench(
                inprocess_only=args.inprocess,
                quick=args.quick,
                rounds=args.rounds,
                only=args.only,
                record=args.record,
            ),
            indent=1,
        )
    )
    return 0


def _add_ros_commands(sub) -> None:
    """``run``, ``replay`` and ``inspect``.

    Their parsers import nothing of rclpy, their commands do.
    """
    _add_run_command(sub)
    _add_replay_command(sub)
    i = sub.add_parser(
        "inspect", help="topics, counts, policy of a bag; re-evaluate its policy in-process"
    )
    i.add_argument("bag")
    i.add_argument("--json", action="store_true", help="print the report as JSON")
    i.set_defaults(func=cmd_inspect)


def _add_run_command(sub) -> None:
    """``run``: the session's flags, then how the graph runs (:func:`_add_graph_flags`)."""
    r = sub.add_parser(
        "run", help="learn through the ROS 2 graph (simulator, controller, learner processes)"
    )
    r.add_argument("--task", choices=TASKS, default="via-points")
    r.add_argument("--algorithm", choices=ALGORITHMS, default="cpi2")
    r.add_argument("--rollouts", type=_positive_int, default=60)
    r.add_argument("--seed", type=_non_negative_int, default=0)
    r.add_argument(
        "--out", default=None, help="run folder (default runs/<task>-<algorithm>-seed<S>)"
    )
    r.add_argument(
        "--workers", type=_positive_int, default=1, help="simulator+controller pairs in /worker_i"
    )
    r.add_argument("--config", default=None, help="YAML with the nested settings it changes")
    r.add_argument(
        "--resume", metavar="DIR", default=None, help="continue the interrupted run in DIR"
    )
    r.add_argument(
        "--domain-id",
        dest="domain_id",
        type=_non_negative_int,
        default=None,
        help="ROS_DOMAIN_ID (default: $ROS_DOMAIN_ID, else one picked for this run)",
    )
    r.add_argument(
        "--rollout-timeout",
        dest="rollout_timeout",
        type=_positive_float,
        default=None,
        help="upper bound of the stall timeout [s] (default 10): a rollout without its report for "
        "20x the median rollout of the run (at least 0.5 s, at most this) is re-run",
    )
    r.add_argument(
        "--verify-senders",
        dest="verify_senders",
        action="store_true",
        help="learner records only messages published by its own workers (a GID check of every "
        "message)",
    )
    _add_graph_flags(r)
    r.add_argument("--quiet", action="store_true", help="learner output to DIR/logs/learner.log")
    r.set_defaults(func=cmd_run)


def _add_record_flag(p, what: str) -> None:
    """Add ``--record TOPIC [TOPIC ...]``: ``what`` records, of the topics a run can record."""
    from .graph.run_files import DEFAULT_RECORD, RECORDABLE

    p.add_argument(
        "--record",
        nargs="+",
        choices=RECORDABLE,
        default=None,
        metavar="TOPIC",
        help=f"{what}, of {', '.join(RECORDABLE)}: 'rollout' (each "
        "rollout's policy, start and rollout/done trajectory) always; 'steps' each step's state, "
        "command, stiffness and desired rebuilt from the checked trajectory; the others are "
        f"per-step topics, subscribed to (default: {' '.join(DEFAULT_RECORD)})",
    )


def _add_graph_flags(r) -> None:
    """Add what ``run`` records, and how its workers run and offer their per-step topics."""
    from .graph.run_files import STEP_RELIABILITY_CHOICES
    from .ros.launcher import WORKER_KINDS  # imports nothing of rclpy

    _add_record_flag(r, "what the learner records in the bags")
    r.add_argument(
        "--step-reliability",
        dest="step_reliability",
        choices=STEP_RELIABILITY_CHOICES,
        default=None,
        help="QoS offer of the workers' per-step topics (default: reliable when a per-step topic "
        "is recorded, else best effort; the lockstep loop resends what is lost)",
    )
    r.add_argument(
        "--worker-kind",
        dest="worker_kind",
        choices=WORKER_KINDS,
        default=None,
        help="how each worker runs: its simulator and controller as two processes (separate, the "
        "default), in one process (composed: states and commands handed over inside it, over ten "
        "times the steps/s; the worker executable), or "
        "each rollout computed whole by the core's engine behind the same protocol (engine: the "
        "engine_worker executable; no per-step topics)",
    )
    r.add_argument(
        "--compose",
        action="store_true",
        help="--worker-kind composed",
    )
    r.add_argument(
        "--no-pin",
        dest="pin",
        action="store_false",
        help="do not pin each worker's simulator and controller to one CPU",
    )


def _add_replay_command(sub) -> None:
    p = sub.add_parser(
        "replay", help="publish a bag's messages at their recorded times, driving /clock"
    )
    p.add_argument("bag")
    p.add_argument(
        "--rate",
        type=float,
        default=1.0,
        help="time scale (2 = twice as fast; 0 = as fast as possible)",
    )
    p.add_argument(
        "--no-steps",
        dest="steps",
        action="store_false",
        help="publish only the bag's messages: no states and commands from the rollout/done "
        "reports",
    )
    p.set_defaults(func=cmd_replay)


def _add_export_command(sub) -> None:
    e = sub.add_parser(
        "export", help="write a learned policy as parameters and a time series for a controller"
    )
    e.add_argument(
        "source",
        metavar="RUN_OR_BAG",
        help="a run folder (its final epoch, or --epoch) or an epoch bag",
    )
    e.add_argument(
        "--format",
        choices=("yaml", "csv", "npz"),
        default=None,
        help="file format (default: from the --out suffix); csv holds the time series, yaml and "
        "npz the parameters too",
    )
    e.add_argument(
        "--rate",
        type=_positive_float,
        default=None,
        metavar="HZ",
        help="samples per second of the time series (default the graph's, 1/dt)",
    )
    e.add_argument(
        "--epoch",
        type=_non_negative_int,
        default=None,
        help="the epoch whose mean to export (default the last; a bag holds one)",
    )
    e.add_argument(
        "--interpolation",
        choices=("linear", "hold"),
        default="linear",
        help="between the policy's steps: linear, or hold each step's value (what the simulated "
        "controller does)",
    )
    e.add_argument("--out", required=True, metavar="FILE", help="file to write")
    e.set_defaults(func=cmd_export)


def cmd_export(args) -> int:
    from .export import FORMATS, ExportError, export_skill, load_skill

    fmt = args.format or Path(args.out).suffix.lstrip(".").lower()
    if fmt not in FORMATS:
        raise CliError(
            f"--out {args.out!r}: give --format ({', '.join(FORMATS)}) or a file ending in one"
        )
    try:
        skill = load_skill(args.source, args.epoch)
        path = export_skill(skill, fmt, args.out, args.rate, args.interpolation)
    except ExportError as exc:
        raise CliError(str(exc)) from None
    except OSError as exc:
        raise CliError(f"cannot write --out {args.out!r}: {exc.strerror or exc}") from None
    src = skill.source
    print(
        f"cpi2 export: epoch {src['epoch']} of {src.get('algorithm')} on {src.get('task')} "
        f"({skill.kind}, noiseless cost {src.get('noiseless_cost')}) -> {path}"
    )
    return 0


def _existing_bag(path: str) -> Path:
    p = Path(path).expanduser()
    if not p.is_file():
        raise CliError(f"no bag file at {path!r}")
    return p


def _worker_kind(args, info: dict | None = None) -> str | None:
    """``--worker-kind``, ``--compose`` (its alias) or, on a resume, what run.json says."""
    if args.compose and args.worker_kind not in (None, "composed"):
        raise CliError(f"--compose contradicts --worker-kind {args.worker_kind}")
    kind = args.worker_kind or ("composed" if args.compose else None)
    if kind is None and info is not None:
        kind = info.get("worker_kind") or ("composed" if info.get("composed") else None)
    return kind


def _check_graph_dimension(task: str, config: str | None) -> None:
    """Refuse settings whose D the graph's messages cannot carry (the core takes any D)."""
    from msg_helpers.layouts import SUPPORTED_DOF

    from .core.settings import load_settings, n_dof

    try:
        D = n_dof(load_settings(task, config))
    except (ValueError, KeyError, TypeError) as exc:
        raise CliError(f"--config {config!r}: {exc}") from None
    if D not in SUPPORTED_DOF:
        raise CliError(
            f"cpi2 run: the graph's messages carry D = {', '.join(map(str, SUPPORTED_DOF))} "
            f"degrees of freedom, the settings give D = {D} (cpi2 reproduce runs any D in-process)"
        )


def cmd_run(args) -> int:
    from .ros.launcher import check_worker_record, run_graph, worker_kind
    from .graph.run_files import DEFAULT_RECORD, RUN_INFO

    learner_params = (
        [] if args.rollout_timeout is None else [f"rollout_timeout:={args.rollout_timeout!r}"]
    )
    if args.verify_senders:
        learner_params.append("trust_peers:=true")
    if args.resume is not None:
        out = Path(args.resume).expanduser().resolve()
        try:
            info = json.loads((out / RUN_INFO).read_text())
        except (OSError, ValueError):
            raise CliError(
                f"--resume {args.resume!r}: no readable {RUN_INFO} (not a cpi2 run folder?)"
            ) from None
        return run_graph(
            info["task"],
            info["algorithm"],
            info["rollouts"],
            info["seed"],
            out,
            info["workers"],
            info.get("config"),
            resume=True,
            domain_id=args.domain_id,
            quiet=args.quiet,
            learner_params=learner_params,
            record=info.get("record"),
            pin=args.pin,
            step_reliability=args.step_reliability or info.get("step_reliability"),
            kind=_worker_kind(args, info),
        )
    kind = _worker_kind(args)
    try:
        check_worker_record(worker_kind(kind), args.record or DEFAULT_RECORD)
    except ValueError as exc:
        raise CliError(f"--record: {exc}") from None
    if args.config is not None and not Path(args.config).is_file():
        raise CliError(f"--config {args.config!r}: no such file")
    _check_graph_dimension(args.task, args.config)
    out = (
        Path(args.out or f"runs/{args.task}-{args.algorithm}-seed{args.seed}")
        .expanduser()
        .resolve()
    )
    if (out / "bags").is_dir() and any((out / "bags").glob("*.mcap")):
        raise CliError(
            f"--out {str(out)!r} already holds bags; use --resume {str(out)!r} or another --out"
        )
    return run_graph(
        args.task,
        args.algorithm,
        args.rollouts,
        args.seed,
        out,
        args.workers,
        args.config,
        domain_id=args.domain_id,
        quiet=args.quiet,
        learner_params=learner_params,
        record=None if args.record is None else list(dict.fromkeys(args.record)),
        pin=args.pin,
        step_reliability=args.step_reliability,
        kind=kind,
    )


def cmd_replay(args) -> int:
    from .ros.replay import replay_bag

    return replay_bag(
        _existing_bag(args.bag), rate=args.rate, steps=args.steps, exit_watchdog_s=10.0
    )


def cmd_inspect(args) -> int:
    from .ros.inspect_bag import inspect_bag
    from .ros.inspect_format import format_report

    report = inspect_bag(_existing_bag(args.bag))
    print(json.dumps(report, indent=1, default=str) if args.json else format_report(report))
    # Non-zero when the recorded policy does not reproduce the recorded cost, or the bag is
    # damaged.
    return (
        0
        if report.get("complete") and (report.get("reevaluation") or {}).get("agrees", False)
        else 1
    )


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(
        prog="cpi2",
        description="C-PI², PI² and PoWER for variable-impedance skills, in-process or on a ROS 2 "
        "graph.",
    )
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)

    r = sub.add_parser("reproduce", help="reproduce the paper's figures in-process (many seeds)")
    r.add_argument("--task", choices=TASKS, default="via-points")
    r.add_argument(
        "--algorithms",
        type=_algorithms,
        default=None,
        help="comma list of cpi2,pi2,power (default: the task's)",
    )
    r.add_argument(
        "--seeds", type=_positive_int, default=None, help="number of seeds (default 10)"
    )
    r.add_argument(
        "--seed-offset",
        dest="seed_offset",
        type=_non_negative_int,
        default=None,
        help="first seed (default 0)",
    )
    r.add_argument(
        "--rollouts", type=_positive_int, default=None, help="rollouts per seed (default 2005)"
    )
    r.add_argument(
        "--tolerance",
        type=_positive_float,
        default=None,
        help="via-point success radius [m] (default 0.01)",
    )
    r.add_argument(
        "--gain-tolerance",
        dest="gain_tolerance",
        type=_positive_float,
        default=None,
        help="via-gain success bound on ||K_t - K_i||_F [N/m] (default 5)",
    )
    r.add_argument("--engine", choices=("auto", "numba", "numpy"), default=None)
    r.add_argument("--config", default=None, help="YAML file with the nested settings it changes")
    r.add_argument("--out", default="results", help="output folder (default ./results)")
    r.add_argument("--quiet", action="store_true", help="no progress bar")
    r.set_defaults(func=cmd_reproduce)

    st = sub.add_parser(
        "study",
        help="run a grid of presets/settings x algorithms x stiffness structures x seeds "
        "in-process; write study.json, study.md and figures",
    )
    st.add_argument("study", help="study YAML (see studies/)")
    st.add_argument("--out", required=True, help="output folder")
    st.add_argument("--quiet", action="store_true", help="no progress bar")
    st.set_defaults(func=cmd_study)

    b = sub.add_parser("bench", help="print benchmark figures as JSON")
    b.add_argument("--inprocess", action="store_true", help="only the in-process figures")
    b.add_argument("--quick", action="store_true", help="smaller workloads (for a smoke test)")
    b.add_argument(
        "--only",
        choices=("inprocess", "learner"),
        default=None,
        help="one section: the in-process figures (= --inprocess), or the learner alone (its CPU "
        "time per report against engine workers, which cannot be the bottleneck)",
    )
    b.add_argument(
        "--rounds",
        type=_positive_int,
        default=None,
        help="rounds of the ROS 2 comparisons (default 10, 1 with --quick; about 40 s each)",
    )
    _add_record_flag(b, "what the rounds', composed and unpinned graph runs record")
    b.set_defaults(func=cmd_bench)

    _add_ros_commands(sub)
    _add_export_command(sub)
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
