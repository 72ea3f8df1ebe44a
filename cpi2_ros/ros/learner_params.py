"""The learner node's parameters: declared with descriptors and ranges, then checked."""

from __future__ import annotations

import os
from types import SimpleNamespace

from rclpy.node import Node

from ..core.settings import ALGORITHMS, TASKS, SettingsError, load_settings
from ..graph.run_files import CRASH_AFTER_ENV, DEFAULT_RECORD, RECORDABLE, parse_crash_after
from .params import StartupError, declare

_STALL = (
    "upper bound of the stall timeout [s]: a rollout without its report for "
    "min(rollout_timeout, max(0.5 s, 20 x the median duration of this run's last 51 rollouts)) "
    "is re-run, each re-run of it with twice that allowance (this bound alone until 3 rollouts "
    "are measured)"
)
_RECORD = (
    f"what to record, from {list(RECORDABLE)}: 'rollout' (policy, start and the rollout/done "
    "trajectory) is always recorded; the others are per-step topics, subscribed to, checked "
    "against the trajectory and written to the bags. Without stiffness and desired, K_t and x_d "
    "are the policy's"
)
_TRUST = (
    "record only messages whose publisher is the simulator or controller of a worker namespace "
    "(the learner then spins a SingleThreadedExecutor, for the message info of rollout/done)"
)
# name, default, description, range (low, high) or None, read-only
PARAMETERS = (
    ("task", "via-points", f"one of {', '.join(TASKS)}", None, True),
    ("algorithm", "cpi2", f"one of {', '.join(ALGORITHMS)}", None, True),
    ("seed", 0, "seed of the learner's RNG", (0, 2**31 - 1), True),
    ("rollouts", 60, "rollout budget (exploration rollouts)", (1, 10**7), True),
    ("out_dir", "cpi2_run", "output folder: results.json, bags/, checkpoint", None, True),
    ("settings_file", "", "YAML with nested settings (the CLI's --config)", None, True),
    ("workers", [""], "namespaces of the simulator+controller pairs ('' is the root)", None, True),
    ("rollout_timeout", 10.0, _STALL, (0.1, 3600.0), True),
    ("discovery_timeout", 60.0, "give up waiting for workers after [s]", (0.1, 3600.0), False),
    (
        "done_grace",
        5.0,
        "wait this long for messages trailing rollout/done [s]",
        (0.0, 60.0),
        False,
    ),
    ("record_bags", True, "write one MCAP bag per epoch", None, True),
    ("record", list(DEFAULT_RECORD), _RECORD, None, True),
    ("write_figures", True, "write the figures at the end", None, True),
    ("trust_peers", False, _TRUST, None, True),
    (
        "run_token",
        0,
        "token sent with every policy and start event; the workers of this run accept only those",
        (0, 2**48),
        True,
    ),
    ("resume", False, "continue from out_dir/checkpoint.json", None, True),
    (
        "clock_topic",
        "",
        "sim-time topic to record ('': /clock, or ns/clock per worker when there are several)",
        None,
        True,
    ),
)


def declare_learner(node: Node) -> SimpleNamespace:
    """Declare every learner parameter on ``node``; return their values, checked.

    ``record`` comes back with "rollout" first.  Raises StartupError on a bad value.
    """
    p = SimpleNamespace()
    for name, default, text, rng, ro in PARAMETERS:
        low, high = rng if rng else (None, None)
        setattr(p, name, declare(node, name, default, text, low=low, high=high, read_only=ro))
    if p.algorithm not in ALGORITHMS:
        raise StartupError(
            f"parameter 'algorithm' must be one of {', '.join(ALGORITHMS)}, got {p.algorithm!r}"
        )
    if p.task not in TASKS:
        raise StartupError(f"parameter 'task' must be one of {', '.join(TASKS)}, got {p.task!r}")
    if not set(p.record) <= set(RECORDABLE) or len(set(p.record)) != len(p.record):
        raise StartupError(
            f"parameter 'record' must list distinct names of {list(RECORDABLE)}, "
            f"got {list(p.record)}"
        )
    p.record = ["rollout", *(k for k in p.record if k != "rollout")]
    if not p.workers or len(set(p.workers)) != len(p.workers):
        raise StartupError(
            f"parameter 'workers' must list distinct namespaces, got {list(p.workers)}"
        )
    return p


def learner_settings(p: SimpleNamespace) -> tuple[dict, tuple | None]:
    """Return the run's validated settings and the commit test hook; StartupError if bad."""
    experiment = {"seeds": 1, "seed_offset": p.seed, "rollouts": p.rollouts}
    try:
        settings = load_settings(
            p.task,
            p.settings_file or None,
            {"experiment": {**experiment, "algorithms": [p.algorithm]}},
        )
        return settings, parse_crash_after(os.environ.get(CRASH_AFTER_ENV))
    except (SettingsError, ValueError) as exc:
        raise StartupError(str(exc)) from None
