"""``cpi2 study STUDY.yaml --out DIR``: a grid of learning sessions in-process, summarised.

A study file names the grid::

    name: coupling                  # optional (default: the file's stem)
    description: what it shows      # optional
    task: coupling                  # the default task of every variant
    seeds: 10                       # per cell, batched in one session
    seed_offset: 0
    rollouts: 2005
    settings: {}                    # nested settings for every cell
    algorithms: [cpi2, power]       # or a mapping algorithm -> stiffness structures
    structures: [full, diagonal]    # of the algorithms given as a list (default: [full])
    thresholds: [0.01, 0.005]       # optional: rollouts to task at each of these error bounds too
    off_diagonal: true              # optional: a column with the learned K_t's largest term
    variants:                       # the rows (default: one variant, the task's defaults)
      - name: defaults
        preset: defaults            # config/presets/<name>.yaml, or a YAML path (study-relative)
        task: via-points            # optional: another task for this variant
        settings: {...}             # nested settings on top of the preset
        algorithms: ...             # optional: this variant's own algorithms (list or mapping)
        seed_offset: 10             # optional: this variant's first seed

Every cell (variant x algorithm x structure) runs ``seeds`` seeds of one algorithm; its settings
are the task's defaults, then the study's ``settings``, the variant's preset, the variant's
``settings`` and ``policy.stiffness_structure``, all checked by the settings schema.  An unknown
key anywhere is an error that names it.  Writes ``study.json``, ``study.md`` and ``study.png``
(and ``ellipses.png`` for the coupling task).  Over 500 lines: the study file's schema, the
grid runner and the table and figure writers of one report.
"""

from __future__ import annotations

import copy
import json
import time
from pathlib import Path
from typing import Any, Callable, Mapping

import numpy as np

from .core.experiment import Session
from .core.policies import STIFFNESS_STRUCTURES
from .environment import environment
from .core.settings import ALGORITHMS, TASKS, SettingsError, load_settings, read_yaml_mapping

PRESETS = Path(__file__).resolve().parents[1] / "config" / "presets"
STUDY_KEYS = {
    "name",
    "description",
    "task",
    "seeds",
    "seed_offset",
    "rollouts",
    "settings",
    "algorithms",
    "structures",
    "thresholds",
    "variants",
    "off_diagonal",
}
VARIANT_KEYS = {"name", "preset", "task", "settings", "algorithms", "structures", "seed_offset"}


class StudyError(SettingsError):
    """A study file that cannot be run; the message names the key."""


def _merge(base: dict, update: Mapping) -> dict:
    """Nested update of plain mappings (the schema checks the keys afterwards)."""
    for key, value in update.items():
        if isinstance(value, Mapping) and isinstance(base.get(key), dict):
            _merge(base[key], value)
        else:
            base[key] = copy.deepcopy(value)
    return base


def _mapping(name: str, value: Any) -> dict:
    if value is None:
        return {}
    if not isinstance(value, Mapping):
        raise StudyError(f"study key '{name}' must be a mapping, got {value!r}")
    return dict(value)


def _positive_int(name: str, value: Any, allow_zero: bool = False) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < (0 if allow_zero else 1):
        raise StudyError(
            f"study key '{name}' must be an integer >= {0 if allow_zero else 1}, got {value!r}"
        )
    return value


def _algorithms(name: str, algorithms: Any, structures: Any) -> list[tuple[str, str]]:
    """(algorithm, structure) pairs from a list plus ``structures``, or from a mapping."""
    if isinstance(algorithms, Mapping):
        pairs = []
        for algo, structs in algorithms.items():
            structs = [structs] if isinstance(structs, str) else structs
            if not isinstance(structs, list) or not structs:
                raise StudyError(
                    f"study key '{name}.{algo}' must list stiffness structures, got {structs!r}"
                )
            pairs += [(algo, s) for s in structs]
    elif isinstance(algorithms, list) and algorithms:
        structs = ["full"] if structures is None else structures
        if not isinstance(structs, list) or not structs:
            raise StudyError(f"study key 'structures' must be a non-empty list, got {structs!r}")
        pairs = [(a, s) for a in algorithms for s in structs]
    else:
        raise StudyError(
            f"study key '{name}' must be a non-empty list or a mapping, got {algorithms!r}"
        )
    for algo, struct in pairs:
        if algo not in ALGORITHMS:
            raise StudyError(
                f"study key '{name}': unknown algorithm {algo!r}; choose from "
                f"{', '.join(ALGORITHMS)}"
            )
        if struct not in STIFFNESS_STRUCTURES:
            raise StudyError(
                f"study key '{name}': unknown stiffness structure {struct!r}; choose from "
                f"{', '.join(STIFFNESS_STRUCTURES)}"
            )
    if len(set(pairs)) != len(pairs):
        raise StudyError(f"study key '{name}' repeats an algorithm and structure")
    return pairs


def preset_path(name: str, base: Path | None = None) -> Path:
    """``config/presets/<name>.yaml``, or ``name`` as a path (relative to ``base``)."""
    p = Path(name)
    if p.suffix in (".yaml", ".yml"):
        return p if p.is_absolute() or base is None else base / p
    return PRESETS / f"{name}.yaml"


def load_study(spec: str | Path | Mapping) -> dict:
    """Parse and check a study; return ``{"name", "description", "cells", ...}``.

    Every cell carries its fully resolved, validated ``settings``.
    """
    base = None
    if not isinstance(spec, Mapping):
        path = Path(spec)
        base = path.resolve().parent
        data = read_yaml_mapping(path, "study file")
        default_name = path.stem
    else:
        data, default_name = dict(spec), "study"
    study = _study_keys(data)
    variants = data.get("variants") or [{"name": "defaults"}]
    if not isinstance(variants, list):
        raise StudyError(f"study key 'variants' must be a list, got {variants!r}")
    cells, names = [], set()
    for i, v in enumerate(variants):
        cells += _variant_cells(i, v, data, study, base, names)
    return {
        "name": str(data.get("name", default_name)),
        "description": str(data.get("description", "")).strip(),
        **{
            k: study[k] for k in ("seeds", "seed_offset", "rollouts", "thresholds", "off_diagonal")
        },
        "cells": cells,
    }


def _study_keys(data: Mapping) -> dict:
    """Check the study-wide keys; return them with their defaults (``settings`` as ``common``)."""
    unknown = sorted(set(data) - STUDY_KEYS)
    if unknown:
        raise StudyError(
            f"unknown study key '{unknown[0]}' (known: {', '.join(sorted(STUDY_KEYS))})"
        )
    task = data.get("task", "via-points")
    if task not in TASKS:
        raise StudyError(
            f"study key 'task': unknown task {task!r}; choose one of {', '.join(TASKS)}"
        )
    seeds = _positive_int("seeds", data.get("seeds", 10))
    offset = _positive_int("seed_offset", data.get("seed_offset", 0), allow_zero=True)
    rollouts = _positive_int("rollouts", data.get("rollouts", 2005))
    common = _mapping("settings", data.get("settings"))
    thresholds = data.get("thresholds", [])
    if not isinstance(thresholds, list) or any(
        isinstance(t, bool) or not isinstance(t, (int, float)) or t <= 0 for t in thresholds
    ):
        raise StudyError(f"study key 'thresholds' must list positive numbers, got {thresholds!r}")
    off_diagonal = data.get("off_diagonal", False)
    if not isinstance(off_diagonal, bool):
        raise StudyError(f"study key 'off_diagonal' must be true or false, got {off_diagonal!r}")
    return {
        "task": task,
        "seeds": seeds,
        "seed_offset": offset,
        "rollouts": rollouts,
        "common": common,
        "thresholds": [float(t) for t in thresholds],
        "off_diagonal": off_diagonal,
    }


def _variant_cells(
    i: int, v: Any, data: Mapping, study: dict, base: Path | None, names: set
) -> list[dict]:
    """Check variant ``i`` (a name not yet in ``names``); return its cells, settings resolved."""
    where = f"variants[{i}]"
    if not isinstance(v, Mapping):
        raise StudyError(f"study key '{where}' must be a mapping, got {v!r}")
    unknown = sorted(set(v) - VARIANT_KEYS)
    if unknown:
        raise StudyError(
            f"unknown study key '{where}.{unknown[0]}' (known: {', '.join(sorted(VARIANT_KEYS))})"
        )
    vname = str(v.get("name", v.get("preset", f"variant {i}")))
    if vname in names:
        raise StudyError(f"study key '{where}.name': variant {vname!r} appears twice")
    names.add(vname)
    vtask = v.get("task", study["task"])
    if vtask not in TASKS:
        raise StudyError(
            f"study key '{where}.task': unknown task {vtask!r}; choose one of {', '.join(TASKS)}"
        )
    overrides = _variant_overrides(where, v, study["common"], base)
    if "algorithms" in v or "structures" in v:
        pairs = _algorithms(
            f"{where}.algorithms",
            v.get("algorithms", data.get("algorithms", ["cpi2"])),
            v.get("structures", data.get("structures")),
        )
    else:
        pairs = _algorithms("algorithms", data.get("algorithms", ["cpi2"]), data.get("structures"))
    voffset = _positive_int(
        f"{where}.seed_offset", v.get("seed_offset", study["seed_offset"]), allow_zero=True
    )
    experiment = {"seeds": study["seeds"], "seed_offset": voffset, "rollouts": study["rollouts"]}
    cells = []
    for algo, struct in pairs:
        ov = _merge(
            copy.deepcopy(overrides),
            {
                "policy": {"stiffness_structure": struct},
                "experiment": {**experiment, "algorithms": [algo]},
            },
        )
        try:
            settings = load_settings(vtask, None, ov)
        except SettingsError as exc:
            raise StudyError(f"{where} ({vname}): {exc}") from None
        cells.append(
            {
                "variant": vname,
                "task": vtask,
                "algorithm": algo,
                "structure": struct,
                "settings": settings,
                "off_diagonal": study["off_diagonal"],
            }
        )
    return cells


def _variant_overrides(where: str, v: Mapping, common: dict, base: Path | None) -> dict:
    """Return a variant's settings: the study's, then its preset's, then its own."""
    overrides = copy.deepcopy(common)
    if "preset" in v:
        _merge(
            overrides,
            read_yaml_mapping(preset_path(str(v["preset"]), base), f"preset of {where}"),
        )
    _merge(overrides, _mapping(f"{where}.settings", v.get("settings")))
    if "experiment" in overrides:
        raise StudyError(
            f"study key '{where}': seeds, rollouts and algorithms are set by the study, "
            "not by 'experiment' settings"
        )
    return overrides


def _quartiles(values: list) -> dict:
    """Median and quartiles; a never-reached seed (None) counts as infinitely many rollouts."""
    a = np.array([np.inf if v is None else v for v in values], float)
    method = "linear" if np.all(np.isfinite(a)) else "nearest"
    q = np.percentile(a, [25, 50, 75], method=method)
    return {"q25": float(q[0]), "median": float(q[1]), "q75": float(q[2])}


def rollouts_to_bound(
    eval_rollouts: list[int], errors: np.ndarray, bound: float
) -> list[int | None]:
    """Per seed: the first evaluation from which every later one has all errors within ``bound``.

    ``errors`` is (E, S, V), as recorded after every update (the same rule as
    ``rollouts_to_task``).
    """
    ok = np.all(errors <= bound, axis=-1)  # (E, S)
    out: list[int | None] = []
    for s in range(ok.shape[1]):
        fails = np.flatnonzero(~ok[:, s])
        first = 0 if fails.size == 0 else fails[-1] + 1
        out.append(eval_rollouts[first] if first < ok.shape[0] else None)
    return out


def run_cell(
    cell: Mapping, thresholds: list[float], progress: Callable[[int], None] | None = None
) -> tuple[dict, Session]:
    """One cell: a session over the study's seeds; returns its summary and the session."""
    s = cell["settings"]
    ex = s["experiment"]
    seeds = list(range(ex["seed_offset"], ex["seed_offset"] + ex["seeds"]))
    t0 = time.perf_counter()
    sess = Session(s, cell["algorithm"], seeds).run_all(progress)
    wall = time.perf_counter() - t0
    r = sess.result()
    cost = np.asarray(r["noiseless_cost"])  # (S, E)
    errors = np.asarray(sess.evaluations.errors)  # (E, S, V)
    out = {k: cell[k] for k in ("variant", "task", "algorithm", "structure")}
    out.update(
        {
            "rollouts_to_task": r["rollouts_to_task"],
            "rollouts_to_task_stats": _quartiles(r["rollouts_to_task"]),
            "reached": int(sum(v is not None for v in r["rollouts_to_task"])),
            "seeds": len(seeds),
            "final_noiseless_cost": r["final_noiseless_cost"],
            "final_cost_stats": _quartiles(r["final_noiseless_cost"]),
            "final_errors": r["final_errors"],
            "final_goal_error": r["final_goal_error"],
            "goal_error_stats": _quartiles(r["final_goal_error"]),
            "settled_goal_error": r["settled_goal_error"],
            "settled_goal_error_stats": _quartiles(r["settled_goal_error"]),
            "initial_errors": r["initial_errors"],
            "initial_goal_error": r["initial_goal_error"],
            "initial_noiseless_cost": r["initial_noiseless_cost"],
            "thresholds": {
                f"{b:g}": _quartiles(rollouts_to_bound(r["eval_rollouts"], errors, b))
                | {
                    "reached": int(
                        sum(
                            v is not None for v in rollouts_to_bound(r["eval_rollouts"], errors, b)
                        )
                    )
                }
                for b in thresholds
            },
            "eval_rollouts": r["eval_rollouts"],
            "cost_q25": np.percentile(cost, 25, axis=0).tolist(),
            "cost_median": np.median(cost, axis=0).tolist(),
            "cost_q75": np.percentile(cost, 75, axis=0).tolist(),
            "final_mean": r["final_mean"],
            "wall_s": wall,
            "settings": cell["settings"],
        }
    )
    if cell["task"] == "coupling":
        out["stiffness_in_field"] = stiffness_in_field(sess)
    if cell.get("off_diagonal") and sess.policy.n_dof > 1:
        out["off_diagonal"] = off_diagonal(sess)
    return out, sess


def stiffness_in_field(sess: Session) -> dict:
    """Return the learned K_t while the field acts on the final noiseless rollout.

    Medians over the seeds of the time averages of :math:`n^T K n` (across; for D > 2 :math:`n` is
    the direction of the push across, or without one the mean over the directions across),
    :math:`e^T K e` (along) and :math:`K_{12}` [N/m].
    """
    tr = sess.run(sess.learner.mean)
    field = sess.plant.field
    if field is None:
        return {}
    e, on, off = field.axis, *field.stretch
    s = (tr.x[:, :-1] - np.asarray(field.start, float)) @ e  # the state each command answered
    inside = (s >= on) & (s < off)
    terms = [("along", np.einsum("i,snij,j->sn", e, tr.K, e))]
    if field.n_dof > 1:
        p = field.push_across
        ns = [p / np.linalg.norm(p)] if field.n_dof > 2 and np.any(p) else field.across
        across = sum(np.einsum("i,snij,j->sn", n, tr.K, n) for n in ns) / len(ns)
        terms = [("across", across), *terms, ("k12", tr.K[..., 0, 1])]
    out = {}
    for key, K in terms:
        per_seed = [
            float(K[b][inside[b]].mean()) if inside[b].any() else float("nan")
            for b in range(K.shape[0])
        ]
        out[key] = _quartiles(per_seed)
    return out


def off_diagonal(sess: Session) -> dict:
    r"""Return the learned coupling.

    Per seed :math:`\max_t \max_{i<j} |K_{t,ij}|` of the final noiseless policy [N/m], medians and
    quartiles over the seeds.
    """
    K = sess.policy.schedules(sess.learner.mean).K
    rows, cols = np.triu_indices(K.shape[-1], 1)
    return _quartiles(np.abs(K[..., rows, cols]).max(axis=(1, 2)).tolist())


def run_study(
    study: Mapping, progress: Callable[[int], None] | None = None
) -> tuple[list[dict], list[Session]]:
    """Every cell in order; returns their summaries and sessions."""
    rows, sessions = [], []
    for cell in study["cells"]:
        row, sess = run_cell(cell, study["thresholds"], progress)
        rows.append(row)
        sessions.append(sess)
    return rows, sessions


LABELS = {"cpi2": "C-PI²", "pi2": "PI²", "power": "PoWER"}


def _fmt(stats: Mapping, digits: str = ".0f") -> str:
    def one(v):
        if not np.isfinite(v):
            return "never"
        return f"{v:.1f}" if digits == ".0f" and v % 1 == 0.5 else format(v, digits)

    return f"{one(stats['median'])} [{one(stats['q25'])}–{one(stats['q75'])}]"


def _structure_label(row: Mapping) -> str:
    if row["algorithm"] == "pi2":
        return "fixed gains" if row["structure"] == "fixed" else "diagonal (per-DoF gains)"
    return row["structure"]


def markdown_table(study: Mapping, rows: list[dict], command: str) -> str:
    """Return the study's table: one row per cell, medians [quartiles] over the seeds."""
    goal = any(r["task"] in ("via-points", "via-points-boolean", "coupling") for r in rows)
    head = ["variant", "algorithm", "stiffness", "rollouts to task", "reached", "final cost"]
    head += [f"to ≤ {b:g}" for b in study["thresholds"]]
    field = any(r.get("stiffness_in_field") for r in rows)
    head += ["initial errors"] + (["in the field: K across / along / K12 [N/m]"] if field else [])
    head += ["learned max |K_ij|, i ≠ j [N/m]"] if study.get("off_diagonal") else []
    head += ["goal error at T [mm]", "at rest [mm]"] if goal else []
    lines = [
        f"<!-- produced by: {command} -->",
        "| " + " | ".join(head) + " |",
        "|" + "---|" * len(head),
    ]
    for r in rows:
        unit = 1000.0 if r["task"] != "via-gains" else 1.0
        init = " / ".join(
            f"{e * unit:.0f}" if unit > 1 else f"{e:.1f}" for e in r["initial_errors"]
        )
        cells = [
            r["variant"],
            LABELS[r["algorithm"]],
            _structure_label(r),
            _fmt(r["rollouts_to_task_stats"]),
            f"{r['reached']}/{r['seeds']}",
            _fmt(r["final_cost_stats"], ".3g"),
        ]
        cells += [
            f"{_fmt(r['thresholds'][f'{b:g}'])} ({r['thresholds'][f'{b:g}']['reached']})"
            for b in study["thresholds"]
        ]
        cells.append(init + (" mm" if unit > 1 else " N/m"))
        if field:
            k = r.get("stiffness_in_field") or {}
            cells.append(
                " / ".join(_fmt(k[key]) for key in ("across", "along", "k12"))
                if "k12" in k
                else "–"
            )
        if study.get("off_diagonal"):
            cells.append(_fmt(r["off_diagonal"]) if "off_diagonal" in r else "–")
        if goal:
            g = {k: r["goal_error_stats"][k] * 1000 for k in ("median", "q25", "q75")}
            h = {k: r["settled_goal_error_stats"][k] * 1000 for k in ("median", "q25", "q75")}
            cells += [_fmt(g), _fmt(h)]
        lines.append("| " + " | ".join(cells) + " |")
    offsets = sorted({r["settings"]["experiment"]["seed_offset"] for r in rows})
    first = ", ".join(str(o) for o in offsets)
    seeds = f"{study['seeds']} seeds (from {first}) × {study['rollouts']} rollouts per cell"
    return "\n".join(
        [
            f"## {study['name']}",
            "",
            study["description"],
            "",
            seeds + "; medians [quartiles] over "
            "the seeds. Rollouts to task: the first evaluation from which every later noiseless "
            "evaluation succeeds (never: not within the budget, counted as infinite).",
            "",
            *lines,
            "",
        ]
    )


def write_study(
    study: Mapping, rows: list[dict], sessions: list[Session], out: Path, command: str, wall: float
) -> list[Path]:
    """Write ``study.json``, ``study.md``, ``study.png`` (and ``ellipses.png``) in ``out``.

    ``ellipses.png`` is drawn for coupling cells.
    """
    from .plotting import fig_study_costs, fig_study_ellipses

    out.mkdir(parents=True, exist_ok=True)

    doc = {
        "name": study["name"],
        "description": study["description"],
        "command": command,
        "seeds": study["seeds"],
        "seed_offset": study["seed_offset"],
        "rollouts": study["rollouts"],
        "thresholds": study["thresholds"],
        "wall_s": wall,
        "environment": environment(),
        "cells": rows,
    }
    paths = [out / "study.json", out / "study.md"]
    paths[0].write_text(json.dumps(doc, indent=1))
    paths[1].write_text(markdown_table(study, rows, command))
    paths.append(fig_study_costs(study, rows, out / "study.png"))
    coupling = [
        (r, s)
        for r, s in zip(rows, sessions)
        if r["task"] == "coupling" and r["algorithm"] != "pi2"
    ]
    if coupling:
        paths.append(fig_study_ellipses(coupling, out / "ellipses.png"))
    return paths
