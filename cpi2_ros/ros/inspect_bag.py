"""``cpi2 inspect BAG``: what an epoch bag holds, and whether its numbers can be reproduced.

:func:`inspect_bag` reads a bag written by the learner node (a finished ``.mcap`` or an interrupted
``.mcap.partial``) and returns a plain dict; :func:`~cpi2_ros.ros.inspect_format.format_report`
renders it as text.  Besides the topics, counts, time range and epoch metadata, the report checks
the bag against the core, in-process:

* **noiseless cost** - the learned policy recorded on ``learning/policy`` is decoded
  (:func:`msg_helpers.unpack_record`), validated
  (:func:`~cpi2_ros.core.validation.validate_policy`), rebuilt from its own structure
  (:func:`~cpi2_ros.core.policies.build_policy`) and rolled out with
  :func:`cpi2_ros.core.engine.rollout` on the plant of the run's settings; its ``task.total_cost``
  must equal the cost recorded on ``learning/noiseless_cost`` to a relative 1e-9;
* **rollout costs** - every recorded rollout is rebuilt from its ``state`` / ``command``
  messages, and its ``stiffness`` / ``desired`` ones if recorded (else :math:`K_t` and
  :math:`x_{t,d}` of its own ``policy`` message), into a
  :class:`~cpi2_ros.core.engine.Trajectory` (:mod:`cpi2_ros.ros.bag_rollouts`) and scored
  again; the exploration rollouts' costs are compared with ``learning/costs`` and the
  ``rollout_costs`` metadata, and the evaluation rollout's cost with the noiseless cost.

Bags carry only the task, algorithm and seed, not the settings.  The settings are taken from
the run folder (``bags/../results.json``, else ``bags/../run.json``, key ``settings``, else
``bags/../settings.yaml``) when it is there, else the task's defaults
(:func:`cpi2_ros.core.settings.load_settings`).

Nothing here raises for a truncated, corrupt or foreign bag: whatever cannot be checked is
listed under ``problems``.

Over 500 lines: the reading, the checks of every record and the re-evaluation of one report.
"""

from __future__ import annotations

import copy
import json
import math
import os
from pathlib import Path
from typing import Any, Mapping

import numpy as np
import yaml

from ..bags import BAG_METADATA_NAME, PARTIAL_SUFFIX, START_METADATA_NAME, bag_summary
from ..graph.protocol import NS
from .bag_rollouts import (
    Rollout,
    policy_from_record,
    read_rollouts,
    same_theta,
    topic_role,
    trajectory,
)

__all__ = ['AGREE_RTOL', 'inspect_bag', 'rel_diff', 'run_settings']

#: Relative difference up to which two costs "agree".
AGREE_RTOL = 1e-9


# ------------------------------------------------------------------ helpers


def rel_diff(a: float, b: float) -> float:
    """Return ``|a - b| / max(|a|, |b|)`` (0 for two zeros, inf if either is not finite)."""
    a, b = float(a), float(b)
    if not (math.isfinite(a) and math.isfinite(b)):
        return 0.0 if a == b else math.inf
    scale = max(abs(a), abs(b))
    return 0.0 if scale == 0 else abs(a - b) / scale


def _parse_qos(text: str) -> dict[str, Any] | None:
    """Return the first offered profile of an ``offered_qos_profiles`` string, summarised."""
    try:
        profiles = yaml.safe_load(text) if text else None
    except yaml.YAMLError:
        return None
    if not isinstance(profiles, list) or not profiles or not isinstance(profiles[0], dict):
        return None
    p = profiles[0]
    return {
        'history': p.get('history'),
        'depth': p.get('depth'),
        'reliability': p.get('reliability'),
        'durability': p.get('durability'),
        'publishers': len(profiles),
    }


def _json_value(text: str):
    try:
        return json.loads(text)
    except (TypeError, ValueError):
        return text


def _float_or_none(v) -> float | None:
    try:
        v = float(v)
    except (TypeError, ValueError):
        return None
    return v


# ------------------------------------------------------------------ settings


def run_settings(run_dir: Path, task: str | None) -> tuple[dict | None, str, list[str]]:
    """Return the settings of the run in ``run_dir`` (a bag's ``bags/..``).

    ``(settings or None, source, problems)``.

    From ``results.json`` or ``run.json`` (key ``settings``), else ``settings.yaml`` (what
    ``cpi2 run`` resolved), else the defaults of ``task``.
    """
    from ..core.settings import SettingsError, load_settings

    problems: list[str] = []
    run_dir = Path(run_dir)
    for name in ('results.json', 'run.json'):
        f = run_dir / name
        if not f.is_file():
            continue
        try:
            data = json.loads(f.read_text())
        except (OSError, ValueError) as exc:
            problems.append(f'cannot read {f}: {exc}')
            continue
        settings = data.get('settings') if isinstance(data, Mapping) else None
        if not isinstance(settings, Mapping):
            continue
        stask = (
            (settings.get('task') or {}).get('name')
            if isinstance(settings.get('task'), Mapping)
            else None
        )
        if task is not None and stask is not None and stask != task:
            problems.append(
                f'{f} is for task {stask!r}, the bag for {task!r}: not using its settings'
            )
            continue
        task_name = task or stask
        cfg = copy.deepcopy(dict(settings))
        if isinstance(cfg.get('task'), Mapping):
            cfg['task'] = {k: v for k, v in cfg['task'].items() if k != 'name'}
        try:
            return load_settings(task_name, cfg), str(f), problems
        except (SettingsError, TypeError, ValueError, KeyError) as exc:
            problems.append(f'settings in {f} are not valid ({exc}): not using them')
    written = run_dir / 'settings.yaml'
    if task is not None and written.is_file():
        try:
            return load_settings(task, written), str(written), problems
        except SettingsError as exc:
            problems.append(f'{exc}: not using them')
    if task is None:
        problems.append('no task in the bag metadata and no run settings: cannot re-evaluate')
        return None, 'none', problems
    try:
        return load_settings(task), f'defaults for task {task!r}', problems
    except SettingsError as exc:
        problems.append(f'no default settings: {exc}')
        return None, 'none', problems


# ------------------------------------------------------------------ checks


def _match_costs(recomputed: list[float], recorded: list[float]) -> dict:
    """Compare exploration costs in rollout-id order, else as a multiset (workers may reorder)."""
    res: dict[str, Any] = {'recorded': recorded, 'recomputed': recomputed, 'order': 'rollout id'}
    if not recorded:
        res.update(matched=0, all_match=False, pairs=[])
        return res
    pairs: list = []
    in_order = len(recomputed) == len(recorded) and all(
        rel_diff(a, b) <= AGREE_RTOL for a, b in zip(recomputed, recorded)
    )
    if in_order:
        pairs = [[i, i, rel_diff(a, b)] for i, (a, b) in enumerate(zip(recomputed, recorded))]
    else:
        res['order'] = 'best match'
        free = list(range(len(recorded)))
        for i, c in enumerate(recomputed):
            if not free:
                pairs.append([i, None, None])
                continue
            j = min(free, key=lambda k: rel_diff(c, recorded[k]))
            d = rel_diff(c, recorded[j])
            if d <= AGREE_RTOL:
                free.remove(j)
                pairs.append([i, j, d])
            else:
                pairs.append([i, None, d])
    matched = sum(1 for p in pairs if p[1] is not None)
    res.update(
        matched=matched,
        pairs=pairs,
        all_match=matched == len(recorded) == len(recomputed),
        max_rel_diff=max((p[2] for p in pairs if p[1] is not None), default=None),
    )
    return res


# ------------------------------------------------------------------ public


def inspect_bag(path, engine: str = 'numpy') -> dict[str, Any]:
    """Inspect an epoch bag and re-check its costs with the core; never raises for a bad bag.

    Parameters
    ----------
    path : str or os.PathLike
        A ``.mcap`` or ``.mcap.partial`` file.
    engine : {"numpy", "numba", "auto"}, optional
        Engine of the in-process re-evaluation (``"numpy"``, the default, calls the very
        functions the nodes call and needs no compilation).

    Returns
    -------
    dict
        ``path``, ``size_bytes``, ``complete`` (bool), ``status`` (``"COMPLETE"`` or
        ``"INCOMPLETE"``), ``reason``, ``errors`` (reader errors);
        ``topics`` (list of ``{name, type, count, qos}``), ``message_count``,
        ``start_time_ns``, ``end_time_ns``, ``duration_s``;
        ``epoch`` (``epoch, algorithm, task, seed, rollouts_used, noiseless_cost, task_achieved,
        rollout_costs``, None where missing);
        ``settings_source``;
        ``policy`` (``kind, structure, dim, params`` of the learned policy, or None) and
        ``policy_error``;
        ``recorded_noiseless_cost`` (from ``learning/noiseless_cost``, else the metadata);
        ``reevaluation`` (``cost, recorded, rel_diff, agrees, verdict``, or None);
        ``rollouts`` (per recorded rollout: ``rollout_id, namespace, role ("exploration",
        "evaluation" or "unknown"), steps, cost, error``);
        ``rollout_costs`` (``recorded, recomputed, matched, all_match, pairs``, ...);
        ``evaluation_rollout`` (the recorded evaluation rollout's recomputed cost against the
        noiseless cost, or None);
        ``counts_check`` (messages per rollout topic against rollouts x steps);
        ``problems`` (list of str: everything that could not be checked or did not agree).
    """
    p = Path(os.fspath(path))
    report: dict[str, Any] = {
        'path': str(p),
        'problems': [],
        'complete': False,
        'status': 'INCOMPLETE',
        'topics': [],
        'rollouts': [],
        'reevaluation': None,
    }
    try:
        _inspect(p, engine, report)
    except Exception as exc:  # noqa: BLE001 - a bug or a very odd bag: report what we have
        report['problems'].append(f'inspection stopped early: {type(exc).__name__}: {exc}')
    return report


class _Inspection:
    """What the checks of one bag share: the report being filled, and what earlier checks found."""

    def __init__(self, p: Path, engine: str, report: dict[str, Any]):
        self.p, self.engine, self.report = p, engine, report
        self.problems: list[str] = report['problems']
        self.epoch: dict[str, Any] = {}
        self.settings = self.core_task = self.plant = self.n_steps = None
        self.data: dict[str, Any] = {}
        self.recorded: float | None = None  # the recorded noiseless cost
        self.learned = None  # the learned policy record


def _inspect(p: Path, engine: str, report: dict[str, Any]) -> None:
    ins = _Inspection(p, engine, report)
    summary = _summarize(ins)
    _read_epoch(ins, summary)
    _load_task(ins)
    ins.data = read_rollouts(p, summary.get('types', {}), ins.problems)
    if ins.data['decode_errors']:
        report['decode_errors'] = ins.data['decode_errors']
    _reevaluate(ins)
    explo_costs, eval_row = _score_rollouts(ins)
    _check_rollout_costs(ins, explo_costs)
    _check_evaluation_rollout(ins, eval_row)
    _check_counts(ins)
    if not report['complete']:
        ins.problems.insert(0, f"bag is INCOMPLETE: {report['reason']}")


def _summarize(ins: _Inspection) -> dict[str, Any]:
    """Put the bag's summary into the report: status, times, topics; return the summary."""
    p, report = ins.p, ins.report
    try:
        summary = bag_summary(p)
    except Exception as exc:  # noqa: BLE001 - bag_summary should not raise; never crash anyway
        summary = {
            'size_bytes': None,
            'complete': False,
            'reason': f'cannot read: {exc}',
            'errors': [str(exc)],
            'types': {},
            'counts': {},
            'qos': {},
            'metadata': {},
            'message_count': 0,
            'start_time_ns': None,
            'end_time_ns': None,
            'profile': None,
        }
    if not p.exists():
        ins.problems.append('file does not exist')
        summary['complete'], summary['reason'] = False, 'file does not exist'
    report.update(
        size_bytes=summary.get('size_bytes'),
        profile=summary.get('profile'),
        complete=bool(summary['complete']),
        status='COMPLETE' if summary['complete'] else 'INCOMPLETE',
        reason=summary.get('reason'),
        errors=list(summary.get('errors', [])),
        partial=p.name.endswith(PARTIAL_SUFFIX),
        message_count=summary.get('message_count', 0),
        start_time_ns=summary.get('start_time_ns'),
        end_time_ns=summary.get('end_time_ns'),
    )
    s, e = report['start_time_ns'], report['end_time_ns']
    report['duration_s'] = (e - s) / NS if s is not None and e is not None else None
    report['topics'] = [
        {
            'name': t,
            'type': summary['types'][t],
            'count': summary['counts'].get(t, 0),
            'qos': _parse_qos(summary.get('qos', {}).get(t, '')),
        }
        for t in summary['types']
    ]
    if summary.get('profile') not in (None, 'ros2'):
        ins.problems.append(f"MCAP profile is {summary.get('profile')!r}, not 'ros2'")
    return summary


def _read_epoch(ins: _Inspection, summary: Mapping[str, Any]) -> None:
    """Put the epoch metadata record into the report."""
    records = summary.get('metadata', {})
    final = records.get(BAG_METADATA_NAME, {})
    meta = {**records.get(START_METADATA_NAME, {}), **final}  # a bag cut short has only the first
    epoch: dict[str, Any] = {}
    for key in (
        'epoch',
        'algorithm',
        'task',
        'seed',
        'rollouts_used',
        'noiseless_cost',
        'task_achieved',
        'rollout_costs',
    ):
        epoch[key] = _json_value(meta[key]) if key in meta else None
    for key in ('algorithm', 'task'):
        if epoch[key] is not None:
            epoch[key] = str(epoch[key])
    ins.report['epoch'] = ins.epoch = epoch
    if not meta:
        ins.problems.append(
            f'no {BAG_METADATA_NAME!r} metadata record: not an epoch bag of the learner?'
        )
    elif epoch['noiseless_cost'] is None:
        ins.problems.append(
            'epoch metadata lacks the final keys (noiseless_cost, rollout_costs): the epoch '
            'was not finished'
        )


def _load_task(ins: _Inspection) -> None:
    """Load the run's settings, and the task and plant built from them."""
    task = ins.epoch['task'] if isinstance(ins.epoch['task'], str) else None
    ins.settings, source, sproblems = run_settings(ins.p.resolve().parent.parent, task)
    ins.problems.extend(sproblems)
    ins.report['settings_source'] = source
    if ins.settings is None:
        return
    try:
        from ..core.engine import plant_from_settings
        from ..core.settings import n_steps as _n_steps
        from ..core.tasks import make_task

        ins.core_task, ins.plant, ins.n_steps = (
            make_task(ins.settings),
            plant_from_settings(ins.settings),
            _n_steps(ins.settings),
        )
    except Exception as exc:  # noqa: BLE001
        ins.problems.append(
            f'cannot build the task/plant from the settings: {type(exc).__name__}: {exc}'
        )


def _recorded_noiseless_cost(ins: _Inspection) -> float | None:
    """Return the noiseless cost on ``learning/noiseless_cost``, else the metadata's.

    Each is compared with the other.
    """
    recorded, meta = ins.data['noiseless_cost'], ins.epoch['noiseless_cost']
    if recorded is None:
        recorded = _float_or_none(meta)
        if recorded is not None:
            ins.problems.append(
                'no learning/noiseless_cost message; using the metadata noiseless_cost'
            )
    elif meta is not None and _float_or_none(meta) != recorded:
        ins.problems.append(
            f"learning/noiseless_cost {recorded!r} differs from the metadata "
            f"noiseless_cost {meta!r}"
        )
    return recorded


def _reevaluate(ins: _Inspection) -> None:
    """Validate the learned policy and roll it out in-process.

    Compare its cost with the recorded one.
    """
    report, problems = ins.report, ins.problems
    report['policy'] = report['policy_error'] = report['reevaluation'] = None
    ins.recorded = report['recorded_noiseless_cost'] = _recorded_noiseless_cost(ins)
    ins.learned = learned = ins.data['learned_policy']
    if learned is None:
        problems.append('no learning/policy message: cannot re-evaluate the learned policy')
        return
    try:
        policy, theta, checked = policy_from_record(learned)
        report['policy'] = {
            'kind': learned[0],
            'structure': checked['structure'],
            'dim': int(theta.size),
            'params': {k: np.asarray(v).tolist() for k, v in checked['params'].items()},
        }
    except Exception as exc:  # noqa: BLE001 - ValidationError, MessageError, anything odd
        report['policy_error'] = f'{type(exc).__name__}: {exc}'
        problems.append(f'learned policy rejected: {report["policy_error"]}')
        return
    if ins.plant is None or ins.core_task is None:
        return
    if ins.n_steps is not None and policy.structure['n_steps'] != ins.n_steps:
        problems.append(
            f"policy has {policy.structure['n_steps']} steps, the settings {ins.n_steps}"
        )
    if abs(policy.structure['dt'] - ins.plant.dt) > 1e-15:
        problems.append(
            f"policy dt {policy.structure['dt']} differs from the plant's {ins.plant.dt}"
        )
    try:
        report['reevaluation'] = _rollout_verdict(ins, policy, theta)
    except Exception as exc:  # noqa: BLE001
        problems.append(f're-evaluation failed: {type(exc).__name__}: {exc}')


def _rollout_verdict(ins: _Inspection, policy, theta: np.ndarray) -> dict[str, Any]:
    """Roll the learned policy out with the core and judge its cost against the recorded one."""
    from ..core.engine import rollout

    x0, v0 = ins.settings['plant']['x0'], ins.settings['plant']['v0']
    traj = rollout(policy.schedules(theta[None]), policy.kappa, ins.plant, x0, v0, ins.engine)
    cost = float(ins.core_task.total_cost(traj)[0])
    recorded = ins.recorded
    ev: dict[str, Any] = {
        'cost': cost,
        'recorded': recorded,
        'rel_diff': None,
        'agrees': None,
        'success': bool(ins.core_task.success(traj)[0]),
        'engine': ins.engine,
    }
    if recorded is not None:
        ev['rel_diff'] = rel_diff(cost, recorded)
        ev['agrees'] = ev['rel_diff'] <= AGREE_RTOL
        ev['verdict'] = (
            'AGREES' if ev['agrees'] else 'DISAGREES'
        ) + f" (relative difference {ev['rel_diff']:.3g}, tolerance {AGREE_RTOL:g})"
        if not ev['agrees']:
            ins.problems.append(
                f"re-evaluated noiseless cost {cost!r} disagrees with the recorded "
                f"{recorded!r} (relative difference {ev['rel_diff']:.3g})"
            )
    else:
        ev['verdict'] = 'no recorded noiseless cost to compare with'
    achieved = ins.epoch['task_achieved']
    if isinstance(achieved, bool) and achieved != ev['success']:
        ins.problems.append(
            f"re-evaluation says task achieved = {ev['success']}, the metadata {achieved}"
        )
    return ev


def _score_row(ins: _Inspection, r: Rollout) -> dict[str, Any]:
    """One recorded rollout's row: its role (exploration or evaluation) and its cost, rebuilt."""
    role = 'unknown'
    if r.policy is not None and ins.learned is not None:
        role = 'evaluation' if same_theta(r.policy, ins.learned) else 'exploration'
    elif r.policy is not None and ins.learned is None:
        role = 'exploration?'
    steps = r.report.shape[0] if r.report is not None else len(r.states)
    row: dict[str, Any] = {
        'rollout_id': r.rollout_id,
        'namespace': r.ns or '/',
        'role': role,
        'steps': steps,
        'done': r.done is not None,
        'cost': None,
        'error': None,
    }
    if r.done is not None and len(r.done) > 1 and r.done[1] != 0:
        row['error'] = f'rollout/done status {r.done[1]}'
    elif ins.plant is None or ins.core_task is None:
        row['error'] = 'no settings to score it'
    else:
        try:
            row['cost'] = float(ins.core_task.total_cost(trajectory(r, ins.plant, ins.n_steps))[0])
        except Exception as exc:  # noqa: BLE001
            row['error'] = (
                str(exc) if isinstance(exc, ValueError) else f'{type(exc).__name__}: {exc}'
            )
        if row['error'] is None and r.done is None:
            row['error'] = 'no rollout/done (but all steps are there)'
    return row


def _score_rollouts(ins: _Inspection) -> tuple[list[float], dict | None]:
    """Score every recorded rollout again.

    Return the exploration costs and the evaluation row.
    """
    rows = []
    explo_costs: list[float] = []
    eval_row = None
    for rid in sorted(ins.data['rollouts']):
        row = _score_row(ins, ins.data['rollouts'][rid])
        rows.append(row)
        if row['cost'] is not None:
            if row['role'] == 'evaluation':
                eval_row = row
            elif row['role'].startswith('exploration'):
                explo_costs.append(row['cost'])
    ins.report['rollouts'] = rows
    incomplete_rollouts = [r['rollout_id'] for r in rows if r['cost'] is None]
    if incomplete_rollouts:
        ins.problems.append(
            f'{len(incomplete_rollouts)} rollout(s) could not be rebuilt: {incomplete_rollouts}'
        )
    return explo_costs, eval_row


def _check_rollout_costs(ins: _Inspection, explo_costs: list[float]) -> None:
    """Check the exploration rollouts' costs against ``learning/costs`` (else the metadata's)."""
    problems = ins.problems
    recorded_costs = ins.data['costs']
    meta_costs = (
        ins.epoch['rollout_costs'] if isinstance(ins.epoch['rollout_costs'], list) else None
    )
    if recorded_costs is None and meta_costs is not None:
        recorded_costs = [float(c) for c in meta_costs]
        problems.append('no learning/costs message; using the metadata rollout_costs')
    elif (
        recorded_costs is not None
        and meta_costs is not None
        and (
            len(meta_costs) != len(recorded_costs)
            or any(rel_diff(a, b) > 0 for a, b in zip(meta_costs, recorded_costs))
        )
    ):
        problems.append('learning/costs differs from the metadata rollout_costs')
    if recorded_costs is None:
        problems.append('no recorded rollout costs (learning/costs or metadata) to compare with')
        ins.report['rollout_costs'] = {
            'recorded': None,
            'recomputed': explo_costs,
            'matched': 0,
            'all_match': None,
        }
        return
    rc = ins.report['rollout_costs'] = _match_costs(explo_costs, recorded_costs)
    if not rc['all_match']:
        problems.append(
            f"{rc['matched']} of {len(recorded_costs)} recorded rollout costs reproduced "
            f"({len(explo_costs)} exploration rollouts rebuilt)"
        )


def _check_evaluation_rollout(ins: _Inspection, eval_row: dict | None) -> None:
    """Check the recorded evaluation rollout's cost against the noiseless cost.

    The cost is rebuilt from the rollout's messages.
    """
    recorded = ins.recorded
    if eval_row is None or recorded is None:
        ins.report['evaluation_rollout'] = None
        return
    d = rel_diff(eval_row['cost'], recorded)
    ins.report['evaluation_rollout'] = {
        'rollout_id': eval_row['rollout_id'],
        'cost': eval_row['cost'],
        'recorded': recorded,
        'rel_diff': d,
        'agrees': d <= AGREE_RTOL,
    }
    if d > AGREE_RTOL:
        ins.problems.append(
            f"evaluation rollout {eval_row['rollout_id']} scores {eval_row['cost']!r}, the "
            f"recorded noiseless cost is {recorded!r}"
        )


def _check_counts(ins: _Inspection) -> None:
    """Messages per rollout topic against the recorded rollouts x steps."""
    report, rollouts, n_steps = ins.report, ins.data['rollouts'], ins.n_steps
    per_ns: dict[str, int] = {}
    for r in rollouts.values():
        per_ns[r.ns] = per_ns.get(r.ns, 0) + 1
    per = n_steps or 0
    check = {}
    for t in report['topics']:
        role, ns, _ = topic_role(t['name'])
        n = per_ns.get(ns, 0)
        if role in ('state', 'command', 'stiffness', 'desired'):
            check[t['name']] = {
                'count': t['count'],
                'expected': n * per,
                'ok': t['count'] == n * per,
            }
        elif role in ('policy', 'start', 'done'):
            check[t['name']] = {'count': t['count'], 'expected': n, 'ok': t['count'] == n}
    report['counts_check'] = {
        'rollouts': len(rollouts),
        'rollouts_per_namespace': {k or '/': v for k, v in per_ns.items()},
        'steps_per_rollout': n_steps,
        'topics': check,
    }
    if rollouts and n_steps and report['complete']:
        bad = [k for k, v in check.items() if not v['ok']]
        if bad:
            ins.problems.append(
                f'message counts do not match the recorded rollouts x {n_steps} steps on {bad}'
            )
