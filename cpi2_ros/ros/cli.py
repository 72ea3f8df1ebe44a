"""The ROS 2 subcommands of ``cpi2``: run, replay, inspect.  rclpy is imported only when used."""

from __future__ import annotations

import json
from pathlib import Path

from ..core.settings import ALGORITHMS, TASKS
from .run_files import DEFAULT_RECORD, RECORDABLE, STEP_RELIABILITY_CHOICES


def add_commands(sub, positive_int, non_negative_int, positive_float) -> None:
    r = sub.add_parser("run", help="learn through the ROS 2 graph (simulator, controller, learner processes)")
    r.add_argument("--task", choices=TASKS, default="via-points")
    r.add_argument("--algorithm", choices=ALGORITHMS, default="cpi2")
    r.add_argument("--rollouts", type=positive_int, default=60)
    r.add_argument("--seed", type=non_negative_int, default=0)
    r.add_argument("--out", default=None, help="run folder (default runs/<task>-<algorithm>-seed<S>)")
    r.add_argument("--workers", type=positive_int, default=1, help="simulator+controller pairs in /worker_i")
    r.add_argument("--config", default=None, help="YAML with the nested settings it changes")
    r.add_argument("--resume", metavar="DIR", default=None, help="continue the interrupted run in DIR")
    r.add_argument("--domain-id", dest="domain_id", type=non_negative_int, default=None,
                   help="ROS_DOMAIN_ID (default: $ROS_DOMAIN_ID, else one picked for this run)")
    r.add_argument("--rollout-timeout", dest="rollout_timeout", type=positive_float, default=None,
                   help="upper bound of the stall timeout [s] (default 10): a rollout without its report for "
                        "20x the median rollout of the run (at least 0.5 s, at most this) is re-run")
    r.add_argument("--verify-senders", dest="verify_senders", action="store_true",
                   help="learner records only messages published by its own workers (a GID check of every message)")
    r.add_argument("--record", nargs="+", choices=RECORDABLE, default=None, metavar="TOPIC",
                   help=f"what the learner records in the bags, of {', '.join(RECORDABLE)}: 'rollout' (each "
                        "rollout's policy, start and rollout/done trajectory) always; the others are per-step "
                        f"topics (default: {' '.join(DEFAULT_RECORD)})")
    r.add_argument("--step-reliability", dest="step_reliability", choices=STEP_RELIABILITY_CHOICES, default=None,
                   help="QoS offer of the workers' per-step topics (default: reliable when a per-step topic is "
                        "recorded, else best effort; the lockstep loop resends what is lost)")
    r.add_argument("--compose", action="store_true",
                   help="run each worker's simulator and controller in one process (about 3x the steps/s; "
                        "see the worker executable)")
    r.add_argument("--no-pin", dest="pin", action="store_false",
                   help="do not pin each worker's simulator and controller to one CPU")
    r.add_argument("--quiet", action="store_true", help="learner output to DIR/logs/learner.log")
    r.set_defaults(func=cmd_run)

    p = sub.add_parser("replay", help="publish a bag's messages at their recorded times, driving /clock")
    p.add_argument("bag")
    p.add_argument("--rate", type=float, default=1.0, help="time scale (2 = twice as fast; 0 = as fast as possible)")
    p.add_argument("--no-steps", dest="steps", action="store_false",
                   help="publish only the bag's messages: no states and commands from the rollout/done reports")
    p.set_defaults(func=cmd_replay)

    i = sub.add_parser("inspect", help="topics, counts, policy of a bag; re-evaluate its policy in-process")
    i.add_argument("bag")
    i.add_argument("--json", action="store_true", help="print the report as JSON")
    i.set_defaults(func=cmd_inspect)


def _existing_bag(path: str) -> Path:
    from ..cli import CliError

    p = Path(path).expanduser()
    if not p.is_file():
        raise CliError(f"no bag file at {path!r}")
    return p


def cmd_run(args) -> int:
    from ..cli import CliError
    from .launcher import run_graph
    from .run_files import RUN_INFO

    learner_params = [] if args.rollout_timeout is None else [f"rollout_timeout:={args.rollout_timeout!r}"]
    if args.verify_senders:
        learner_params.append("trust_peers:=true")
    if args.resume is not None:
        out = Path(args.resume).expanduser().resolve()
        try:
            info = json.loads((out / RUN_INFO).read_text())
        except (OSError, ValueError):
            raise CliError(f"--resume {args.resume!r}: no readable {RUN_INFO} (not a cpi2 run folder?)") from None
        return run_graph(info["task"], info["algorithm"], info["rollouts"], info["seed"], out, info["workers"],
                         info.get("config"), resume=True, domain_id=args.domain_id, quiet=args.quiet,
                         learner_params=learner_params, record=info.get("record"), pin=args.pin,
                         step_reliability=args.step_reliability or info.get("step_reliability"),
                         composed=args.compose or bool(info.get("composed")))
    if args.config is not None and not Path(args.config).is_file():
        raise CliError(f"--config {args.config!r}: no such file")
    out = Path(args.out or f"runs/{args.task}-{args.algorithm}-seed{args.seed}").expanduser().resolve()
    if (out / "bags").is_dir() and any((out / "bags").glob("*.mcap")):
        raise CliError(f"--out {str(out)!r} already holds bags; use --resume {str(out)!r} or another --out")
    return run_graph(args.task, args.algorithm, args.rollouts, args.seed, out, args.workers, args.config,
                     domain_id=args.domain_id, quiet=args.quiet, learner_params=learner_params,
                     record=None if args.record is None else list(dict.fromkeys(args.record)), pin=args.pin,
                     step_reliability=args.step_reliability, composed=args.compose)


def cmd_replay(args) -> int:
    from .replay import replay_bag

    return replay_bag(_existing_bag(args.bag), rate=args.rate, steps=args.steps, exit_watchdog_s=10.0)


def cmd_inspect(args) -> int:
    from .inspect_bag import format_report, inspect_bag

    report = inspect_bag(_existing_bag(args.bag))
    print(json.dumps(report, indent=1, default=str) if args.json else format_report(report))
    # Non-zero when the recorded policy does not reproduce the recorded cost, or the bag is damaged.
    return 0 if report.get("complete") and (report.get("reevaluation") or {}).get("agrees", False) else 1
