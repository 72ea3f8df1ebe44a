"""``cpi2 inspect BAG``: what an epoch bag holds, and whether its numbers can be reproduced.

:func:`inspect_bag` reads a bag written by the learner node (a finished ``.mcap`` or an
interrupted ``.mcap.partial``) and returns a plain dict; :func:`format_report` renders it as
text.  Besides the topics, counts, time range and epoch metadata, the report checks the bag
against the core, in-process:

* **noiseless cost** - the learned policy recorded on ``learning/policy`` is decoded
  (:func:`msg_helpers.unpack_record`), validated (:func:`~cpi2_ros.core.validation.validate_policy`),
  rebuilt from its own structure (:func:`~cpi2_ros.core.policies.build_policy`) and rolled out
  with :func:`cpi2_ros.core.engine.rollout` on the plant of the run's settings; its
  ``task.total_cost`` must equal the cost recorded on ``learning/noiseless_cost`` to a relative
  1e-9;
* **rollout costs** - every recorded rollout is rebuilt from its ``state`` / ``command``
  messages, and its ``stiffness`` / ``desired`` ones if recorded (else :math:`K_t` and
  :math:`x_{t,d}` of its own ``policy`` message), into a
  :class:`~cpi2_ros.core.engine.Trajectory` and scored again; the exploration rollouts' costs are compared with ``learning/costs`` and the
  ``rollout_costs`` metadata, and the evaluation rollout's cost with the noiseless cost.

Bags carry only the task, algorithm and seed, not the settings.  The settings are taken from
the run folder (``bags/../results.json``, else ``bags/../run.json``, key ``settings``) when it
is there, else the task's defaults (:func:`cpi2_ros.core.settings.load_settings`).

Nothing here raises for a truncated, corrupt or foreign bag: whatever cannot be checked is
listed under ``problems``.
"""

from __future__ import annotations

import copy
import importlib
import json
import math
import os
from pathlib import Path
from typing import Any, Mapping

import numpy as np
import yaml

from .bags import BAG_METADATA_NAME, PARTIAL_SUFFIX, bag_summary, read_raw

__all__ = ['AGREE_RTOL', 'format_report', 'inspect_bag']

#: Relative difference up to which two costs "agree" (DESIGN.md §1).
AGREE_RTOL = 1e-9
NS = 1_000_000_000
# Policy-record fields for the transport, not the policy: the learner's run token and the
# record's check value (the controller drops them before validating, so do we).
_TRANSPORT_FIELDS = ('token', 'check')

# Topic roles by the last components of the name (a worker namespace may precede them).
_WORKER_ROLES = {
    'state': ('state', 'std_msgs/msg/Float64MultiArray'),
    'command': ('command', 'geometry_msgs/msg/AccelStamped'),
    'stiffness': ('stiffness', 'std_msgs/msg/Float64MultiArray'),
    'desired': ('desired', 'geometry_msgs/msg/PointStamped'),
    'policy': ('policy', 'std_msgs/msg/Float64MultiArray'),
    'rollout/start': ('start', 'std_msgs/msg/UInt64MultiArray'),
    'rollout/done': ('done', 'std_msgs/msg/Float64MultiArray'),
}
_LEARNING_ROLES = {
    'learning/noiseless_cost': ('noiseless_cost', 'std_msgs/msg/Float64'),
    'learning/policy': ('learned_policy', 'std_msgs/msg/Float64MultiArray'),
    'learning/costs': ('costs', 'std_msgs/msg/Float64MultiArray'),
}


# ------------------------------------------------------------------ helpers


def rel_diff(a: float, b: float) -> float:
    """``|a - b| / max(|a|, |b|)`` (0 for two zeros, inf if either is not finite)."""
    a, b = float(a), float(b)
    if not (math.isfinite(a) and math.isfinite(b)):
        return 0.0 if a == b else math.inf
    scale = max(abs(a), abs(b))
    return 0.0 if scale == 0 else abs(a - b) / scale


def _role(topic: str) -> tuple[str | None, str, str | None]:
    """``(role, namespace, expected type)`` of a topic name, or ``(None, '', None)``."""
    name = topic.rstrip('/')
    for suffix, (role, typ) in _LEARNING_ROLES.items():
        if name == '/' + suffix or name.endswith('/' + suffix):
            return role, name[: -len(suffix) - 1], typ
    for suffix, (role, typ) in _WORKER_ROLES.items():
        if name == '/' + suffix or name.endswith('/' + suffix):
            return role, name[: -len(suffix) - 1], typ
    return None, '', None


def _msg_class(type_name: str):
    pkg, namespace, name = type_name.split('/')
    return getattr(importlib.import_module(f'{pkg}.{namespace}'), name)


def _parse_qos(text: str) -> dict[str, Any] | None:
    """The first offered profile of an ``offered_qos_profiles`` string, summarised."""
    try:
        profiles = yaml.safe_load(text) if text else None
    except yaml.YAMLError:
        return None
    if not isinstance(profiles, list) or not profiles or not isinstance(profiles[0], dict):
        return None
    p = profiles[0]
    return {'history': p.get('history'), 'depth': p.get('depth'), 'reliability': p.get('reliability'),
            'durability': p.get('durability'), 'publishers': len(profiles)}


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


def _run_settings(path: Path, task: str | None) -> tuple[dict | None, str, list[str]]:
    """Settings for the bag's run: ``(settings or None, source, problems)``."""
    from ..core.settings import SettingsError, load_settings

    problems: list[str] = []
    run_dir = path.resolve().parent.parent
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
        stask = (settings.get('task') or {}).get('name') if isinstance(settings.get('task'), Mapping) else None
        if task is not None and stask is not None and stask != task:
            problems.append(f'{f} is for task {stask!r}, the bag for {task!r}: not using its settings')
            continue
        task_name = task or stask
        cfg = copy.deepcopy(dict(settings))
        if isinstance(cfg.get('task'), Mapping):
            cfg['task'] = {k: v for k, v in cfg['task'].items() if k != 'name'}
        try:
            return load_settings(task_name, cfg), str(f), problems
        except (SettingsError, TypeError, ValueError, KeyError) as exc:
            problems.append(f'settings in {f} are not valid ({exc}): not using them')
    if task is None:
        problems.append('no task in the bag metadata and no run settings: cannot re-evaluate')
        return None, 'none', problems
    try:
        return load_settings(task), f'defaults for task {task!r}', problems
    except SettingsError as exc:
        problems.append(f'no default settings: {exc}')
        return None, 'none', problems


# ------------------------------------------------------------------ reading


class _Rollout:
    __slots__ = ('rollout_id', 'ns', 'policy', 'start', 'done', 'report', 'states', 'commands', 'stiffness',
                 'desired', 'problems')

    def __init__(self, rollout_id: int, ns: str):
        self.rollout_id, self.ns = rollout_id, ns
        self.policy = None  # (kind, fields) of its policy message
        self.start = None  # [rollout_id, n_steps, t_floor]
        self.done = None  # the rollout/done head [rollout_id, status, steps, x, y, vx, vy]
        self.report = None  # its trajectory rows (steps, 7): t, x, y, vx, vy, ax, ay
        self.states: list[list[float]] = []
        self.commands: list[tuple[int, np.ndarray]] = []
        self.stiffness: list[np.ndarray] = []
        self.desired: list[tuple[int, np.ndarray]] = []
        self.problems: list[str] = []


def _read(path: Path, types: Mapping[str, str], problems: list[str]) -> dict:
    """Decode the topics the checks need; group the per-step messages by rollout."""
    import msg_helpers as mh
    from rclpy.serialization import deserialize_message

    out: dict[str, Any] = {'rollouts': {}, 'order': [], 'noiseless_cost': None, 'learned_policy': None,
                           'costs': None, 'decode_errors': 0}
    roles: dict[str, tuple[str, str, Any]] = {}
    for topic, typ in types.items():
        role, ns, want = _role(topic)
        if role is None:
            continue
        if typ != want:
            problems.append(f'topic {topic} has type {typ}, expected {want}: ignored')
            continue
        try:
            roles[topic] = (role, ns, _msg_class(typ))
        except (ImportError, AttributeError, ValueError) as exc:
            problems.append(f'cannot import message type {typ} for {topic}: {exc}')
    rollouts: dict[int, _Rollout] = out['rollouts']
    current: dict[str, _Rollout] = {}  # per namespace: the rollout whose steps are being read
    pending_policy: dict[str, tuple] = {}
    first_errors: dict[str, str] = {}

    def get(rid: int, ns: str) -> _Rollout:
        r = rollouts.get(rid)
        if r is None:
            r = rollouts[rid] = _Rollout(rid, ns)
            out['order'].append(rid)
        return r

    try:
        for topic, _typ, _t, data in read_raw(path):
            info = roles.get(topic)
            if info is None:
                continue
            role, ns, cls = info
            try:
                msg = deserialize_message(bytes(data), cls)
                if role == 'state':
                    rid, step, t, x, v = mh.parse_state(msg)
                    r = get(rid, ns)
                    current[ns] = r
                    if r.policy is None and ns in pending_policy and pending_policy[ns][0] == rid:
                        r.policy = pending_policy.pop(ns)[1]
                    r.states.append([rid, step, t, *x.tolist(), *v.tolist()])
                elif role in ('command', 'stiffness', 'desired'):
                    r = current.get(ns)
                    if r is None:
                        raise mh.MessageError(f'{role} message before any state on {ns or "/"}')
                    if role == 'command':
                        r.commands.append(mh.parse_command(msg))
                    elif role == 'desired':
                        r.desired.append(mh.parse_point(msg))
                    else:
                        r.stiffness.append(mh.parse_stiffness(msg))
                elif role == 'policy':
                    kind, fields = mh.unpack_record(msg)
                    rid_f = fields.get('rollout_id')
                    if rid_f is None or rid_f.size != 1:
                        raise mh.MessageError('policy record without a rollout_id')
                    rid = int(rid_f[0])
                    if rid in rollouts:
                        rollouts[rid].policy = (kind, fields)
                    else:
                        pending_policy[ns] = (rid, (kind, fields))
                elif role == 'start':
                    d = [int(v) for v in msg.data]
                    if len(d) < 1:
                        raise mh.MessageError('empty rollout/start')
                    r = get(d[0], ns)
                    r.start = d
                    current[ns] = r
                    if ns in pending_policy and pending_policy[ns][0] == d[0]:
                        r.policy = pending_policy.pop(ns)[1]
                elif role == 'done':
                    rid, status, final, report = mh.parse_done(msg)
                    r = get(rid, ns)
                    r.done, r.report = [rid, status, report.shape[0], *final.tolist()], report
                elif role == 'noiseless_cost':
                    out['noiseless_cost'] = float(msg.data)
                elif role == 'learned_policy':
                    out['learned_policy'] = mh.unpack_record(msg)
                elif role == 'costs':
                    out['costs'] = [float(c) for c in msg.data]
            except Exception as exc:  # noqa: BLE001 - a foreign or garbled message is reported, not fatal
                out['decode_errors'] += 1
                first_errors.setdefault(role, f'{type(exc).__name__}: {exc}')
    except Exception as exc:  # noqa: BLE001 - read_raw already stops quietly; belt and braces
        problems.append(f'reading stopped: {type(exc).__name__}: {exc}')
    for role, err in first_errors.items():
        problems.append(f'undecodable {role} message(s), first: {err}')
    for ns, (rid, _) in pending_policy.items():
        if rid not in rollouts:
            problems.append(f'policy for rollout {rid} on {ns or "/"} without any of its steps')
    return out


# ------------------------------------------------------------------ checks


def _policy_from_record(record) -> tuple[Any, np.ndarray, dict]:
    """Validate a ``(kind, fields)`` policy record; return ``(policy, theta, validated)``."""
    from ..core.policies import build_policy
    from ..core.validation import validate_policy

    kind, fields = record
    fields = {k: v for k, v in fields.items() if k not in _TRANSPORT_FIELDS}
    checked = validate_policy(kind, fields)
    policy = build_policy(kind, checked['structure'])
    theta = policy.join(checked['params'])
    return policy, theta, checked


def _trajectory(r: _Rollout, plant, n_steps: int | None):
    """Rebuild a recorded rollout's Trajectory; raise ValueError saying what is missing.

    The states and commands come from the rollout/done report, which recorded per-step
    messages must agree with; a bag without reports (or a damaged one) falls back to the
    per-step messages.
    """
    from ..core.engine import Trajectory

    want = n_steps or (r.start[1] if r.start and len(r.start) > 1 else None) or len(r.states)
    # K_t and x_d as recorded, or (the default recording) those of the rollout's own policy
    sch = None
    if not (r.stiffness and r.desired):
        if r.policy is None:
            raise ValueError('no stiffness/desired messages and no policy message to take K_t and x_d from')
        pol, theta, _ = _policy_from_record(r.policy)
        sch = pol.schedules(theta[None])
    if (r.stiffness and len(r.stiffness) != want) or (r.desired and len(r.desired) != want):
        raise ValueError(f'{len(r.stiffness)} stiffness, {len(r.desired)} desired messages for {want} steps')
    if r.report is not None:
        if r.report.shape[0] != want:
            raise ValueError(f'rollout/done reports {r.report.shape[0]} of {want} steps')
        S = np.column_stack([np.full(want, float(r.rollout_id)), np.arange(want, dtype=float), r.report[:, :5]])
        a = r.report[:, 5:7]
        if r.states and (len(r.states) != want or not np.array_equal(np.array(r.states, float), S)):
            raise ValueError('the recorded states differ from the rollout/done report')
        if r.commands and (len(r.commands) != want or not np.array_equal(np.array([c[1] for c in r.commands]), a)):
            raise ValueError('the recorded commands differ from the rollout/done report')
        x_last, v_last = np.array(r.done[3:5], float), np.array(r.done[5:7], float)
    else:
        S = np.array(r.states, float).reshape(-1, 7)
        if S[:, 1].tolist() != list(range(len(S))):
            raise ValueError(f'state steps are not 0..{len(S) - 1} in order')
        if len(S) != want:
            raise ValueError(f'{len(S)} of {want} states recorded')
        if len(r.commands) != want:
            raise ValueError(f'{len(r.commands)} commands for {want} steps')
        a = np.array([c[1] for c in r.commands], float)
        # Without a report there is no final state: it is one plant step from the last one,
        # the same step the simulator takes (only a via time at T would need it).
        x_last, v_last = plant.step(S[-1, 3:5], S[-1, 5:7], a[-1])
    stamps = [int(round(t * NS)) for t in S[:, 2].tolist()]
    for what, seq in (('command', r.commands), ('desired', r.desired)):
        bad = sum(1 for (st, _), t in zip(seq, stamps) if st != t)
        if bad:
            raise ValueError(f'{bad} {what} stamps differ from their states\' times')
    K = np.array(r.stiffness, float).reshape(want, 2, 2) if r.stiffness else sch.K[0]
    x_ref = np.array([d[1] for d in r.desired], float) if r.desired else sch.x_ref[0]
    x = np.concatenate([S[:, 3:5], x_last[None]])[None]
    v = np.concatenate([S[:, 5:7], v_last[None]])[None]
    if not (np.all(np.isfinite(x)) and np.all(np.isfinite(a)) and np.all(np.isfinite(K))):
        raise ValueError('non-finite values in the recorded rollout')
    return Trajectory(x=x, v=v, a=a[None], K=K[None], x_ref=x_ref[None])


def _same_theta(rec_a, rec_b) -> bool:
    """Whether two policy records carry the same parameters (ids and tokens aside)."""
    from ..core.validation import PARAM_SHAPES, STRUCTURE_KEYS

    (ka, fa), (kb, fb) = rec_a, rec_b
    if ka != kb or ka not in PARAM_SHAPES:
        return False
    keys = (*STRUCTURE_KEYS[ka], *PARAM_SHAPES[ka])
    return all(k in fa and k in fb and fa[k].shape == fb[k].shape and np.array_equal(fa[k], fb[k]) for k in keys)


def _match_costs(recomputed: list[float], recorded: list[float]) -> dict:
    """Compare exploration costs in rollout-id order, else as a multiset (workers may reorder)."""
    res: dict[str, Any] = {'recorded': recorded, 'recomputed': recomputed, 'order': 'rollout id'}
    if not recorded:
        res.update(matched=0, all_match=False, pairs=[])
        return res
    pairs: list = []
    in_order = len(recomputed) == len(recorded) and all(
        rel_diff(a, b) <= AGREE_RTOL for a, b in zip(recomputed, recorded))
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
    res.update(matched=matched, pairs=pairs,
               all_match=matched == len(recorded) == len(recomputed),
               max_rel_diff=max((p[2] for p in pairs if p[1] is not None), default=None))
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
    report: dict[str, Any] = {'path': str(p), 'problems': [], 'complete': False, 'status': 'INCOMPLETE',
                              'topics': [], 'rollouts': [], 'reevaluation': None}
    try:
        _inspect(p, engine, report)
    except Exception as exc:  # noqa: BLE001 - a bug or a very odd bag: report what we have
        report['problems'].append(f'inspection stopped early: {type(exc).__name__}: {exc}')
    return report


def _inspect(p: Path, engine: str, report: dict[str, Any]) -> None:
    problems: list[str] = report['problems']
    try:
        summary = bag_summary(p)
    except Exception as exc:  # noqa: BLE001 - bag_summary should not raise; never crash anyway
        summary = {'size_bytes': None, 'complete': False, 'reason': f'cannot read: {exc}', 'errors': [str(exc)],
                   'types': {}, 'counts': {}, 'qos': {}, 'metadata': {}, 'message_count': 0,
                   'start_time_ns': None, 'end_time_ns': None, 'profile': None}
    if not p.exists():
        problems.append('file does not exist')
        summary['complete'], summary['reason'] = False, 'file does not exist'
    report.update(
        size_bytes=summary.get('size_bytes'), profile=summary.get('profile'), complete=bool(summary['complete']),
        status='COMPLETE' if summary['complete'] else 'INCOMPLETE', reason=summary.get('reason'),
        errors=list(summary.get('errors', [])), partial=p.name.endswith(PARTIAL_SUFFIX),
        message_count=summary.get('message_count', 0), start_time_ns=summary.get('start_time_ns'),
        end_time_ns=summary.get('end_time_ns'))
    s, e = report['start_time_ns'], report['end_time_ns']
    report['duration_s'] = (e - s) / NS if s is not None and e is not None else None
    report['topics'] = [{'name': t, 'type': summary['types'][t], 'count': summary['counts'].get(t, 0),
                         'qos': _parse_qos(summary.get('qos', {}).get(t, ''))} for t in summary['types']]
    if summary.get('profile') not in (None, 'ros2'):
        problems.append(f"MCAP profile is {summary.get('profile')!r}, not 'ros2'")

    # -- epoch metadata
    meta = summary.get('metadata', {}).get(BAG_METADATA_NAME, {})
    epoch: dict[str, Any] = {}
    for key in ('epoch', 'algorithm', 'task', 'seed', 'rollouts_used', 'noiseless_cost', 'task_achieved',
                'rollout_costs'):
        epoch[key] = _json_value(meta[key]) if key in meta else None
    for key in ('algorithm', 'task'):
        if epoch[key] is not None:
            epoch[key] = str(epoch[key])
    report['epoch'] = epoch
    if not meta:
        problems.append(f'no {BAG_METADATA_NAME!r} metadata record: not an epoch bag of the learner?')
    elif epoch['noiseless_cost'] is None:
        problems.append('epoch metadata lacks the final keys (noiseless_cost, rollout_costs): the epoch '
                        'was not finished')
    task = epoch['task'] if isinstance(epoch['task'], str) else None

    # -- settings, plant, task
    settings, source, sproblems = _run_settings(p, task)
    problems.extend(sproblems)
    report['settings_source'] = source
    core_task = plant = None
    n_steps = None
    if settings is not None:
        try:
            from ..core.engine import plant_from_settings
            from ..core.settings import n_steps as _n_steps
            from ..core.tasks import make_task
            core_task, plant, n_steps = make_task(settings), plant_from_settings(settings), _n_steps(settings)
        except Exception as exc:  # noqa: BLE001
            problems.append(f'cannot build the task/plant from the settings: {type(exc).__name__}: {exc}')

    # -- messages
    data = _read(p, summary.get('types', {}), problems)
    if data['decode_errors']:
        report['decode_errors'] = data['decode_errors']

    # -- learned policy and its re-evaluation
    report['policy'] = report['policy_error'] = report['reevaluation'] = None
    recorded = data['noiseless_cost']
    if recorded is None:
        recorded = _float_or_none(epoch['noiseless_cost'])
        if recorded is not None:
            problems.append('no learning/noiseless_cost message; using the metadata noiseless_cost')
    elif epoch['noiseless_cost'] is not None and _float_or_none(epoch['noiseless_cost']) != recorded:
        problems.append(f"learning/noiseless_cost {recorded!r} differs from the metadata "
                        f"noiseless_cost {epoch['noiseless_cost']!r}")
    report['recorded_noiseless_cost'] = recorded
    learned = data['learned_policy']
    if learned is None:
        problems.append('no learning/policy message: cannot re-evaluate the learned policy')
    else:
        try:
            policy, theta, checked = _policy_from_record(learned)
            report['policy'] = {'kind': learned[0], 'structure': checked['structure'], 'dim': int(theta.size),
                                'params': {k: np.asarray(v).tolist() for k, v in checked['params'].items()}}
        except Exception as exc:  # noqa: BLE001 - ValidationError, MessageError, anything odd
            report['policy_error'] = f'{type(exc).__name__}: {exc}'
            problems.append(f'learned policy rejected: {report["policy_error"]}')
            policy = theta = None
        if policy is not None and plant is not None and core_task is not None:
            if n_steps is not None and policy.structure['n_steps'] != n_steps:
                problems.append(f"policy has {policy.structure['n_steps']} steps, the settings {n_steps}")
            if abs(policy.structure['dt'] - plant.dt) > 1e-15:
                problems.append(f"policy dt {policy.structure['dt']} differs from the plant's {plant.dt}")
            try:
                from ..core.engine import rollout
                x0, v0 = settings['plant']['x0'], settings['plant']['v0']
                traj = rollout(policy.schedules(theta[None]), policy.kappa, plant, x0, v0, engine)
                cost = float(core_task.total_cost(traj)[0])
                ev: dict[str, Any] = {'cost': cost, 'recorded': recorded, 'rel_diff': None, 'agrees': None,
                                      'success': bool(core_task.success(traj)[0]), 'engine': engine}
                if recorded is not None:
                    ev['rel_diff'] = rel_diff(cost, recorded)
                    ev['agrees'] = ev['rel_diff'] <= AGREE_RTOL
                    ev['verdict'] = ('AGREES' if ev['agrees'] else 'DISAGREES') + \
                        f" (relative difference {ev['rel_diff']:.3g}, tolerance {AGREE_RTOL:g})"
                    if not ev['agrees']:
                        problems.append(f"re-evaluated noiseless cost {cost!r} disagrees with the recorded "
                                        f"{recorded!r} (relative difference {ev['rel_diff']:.3g})")
                else:
                    ev['verdict'] = 'no recorded noiseless cost to compare with'
                if isinstance(epoch['task_achieved'], bool) and epoch['task_achieved'] != ev['success']:
                    problems.append(f"re-evaluation says task achieved = {ev['success']}, the metadata "
                                    f"{epoch['task_achieved']}")
                report['reevaluation'] = ev
            except Exception as exc:  # noqa: BLE001
                problems.append(f're-evaluation failed: {type(exc).__name__}: {exc}')

    # -- recorded rollouts
    rows = []
    explo_costs: list[float] = []
    eval_row = None
    for rid in sorted(data['rollouts']):
        r = data['rollouts'][rid]
        role = 'unknown'
        if r.policy is not None and learned is not None:
            role = 'evaluation' if _same_theta(r.policy, learned) else 'exploration'
        elif r.policy is not None and learned is None:
            role = 'exploration?'
        steps = r.report.shape[0] if r.report is not None else len(r.states)
        row: dict[str, Any] = {'rollout_id': rid, 'namespace': r.ns or '/', 'role': role, 'steps': steps,
                               'done': r.done is not None, 'cost': None, 'error': None}
        if r.done is not None and len(r.done) > 1 and r.done[1] != 0:
            row['error'] = f'rollout/done status {r.done[1]}'
        elif plant is None or core_task is None:
            row['error'] = 'no settings to score it'
        else:
            try:
                row['cost'] = float(core_task.total_cost(_trajectory(r, plant, n_steps))[0])
            except Exception as exc:  # noqa: BLE001
                row['error'] = str(exc) if isinstance(exc, ValueError) else f'{type(exc).__name__}: {exc}'
            if row['error'] is None and r.done is None:
                row['error'] = 'no rollout/done (but all steps are there)'
        rows.append(row)
        if row['cost'] is not None:
            if role == 'evaluation':
                eval_row = row
            elif role.startswith('exploration'):
                explo_costs.append(row['cost'])
    report['rollouts'] = rows
    incomplete_rollouts = [r['rollout_id'] for r in rows if r['cost'] is None]
    if incomplete_rollouts:
        problems.append(f'{len(incomplete_rollouts)} rollout(s) could not be rebuilt: {incomplete_rollouts}')

    recorded_costs = data['costs']
    meta_costs = epoch['rollout_costs'] if isinstance(epoch['rollout_costs'], list) else None
    if recorded_costs is None and meta_costs is not None:
        recorded_costs = [float(c) for c in meta_costs]
        problems.append('no learning/costs message; using the metadata rollout_costs')
    elif recorded_costs is not None and meta_costs is not None and (
            len(meta_costs) != len(recorded_costs)
            or any(rel_diff(a, b) > 0 for a, b in zip(meta_costs, recorded_costs))):
        problems.append('learning/costs differs from the metadata rollout_costs')
    if recorded_costs is None:
        problems.append('no recorded rollout costs (learning/costs or metadata) to compare with')
        report['rollout_costs'] = {'recorded': None, 'recomputed': explo_costs, 'matched': 0, 'all_match': None}
    else:
        report['rollout_costs'] = _match_costs(explo_costs, recorded_costs)
        rc = report['rollout_costs']
        if not rc['all_match']:
            problems.append(f"{rc['matched']} of {len(recorded_costs)} recorded rollout costs reproduced "
                            f"({len(explo_costs)} exploration rollouts rebuilt)")
    if eval_row is not None and recorded is not None:
        d = rel_diff(eval_row['cost'], recorded)
        report['evaluation_rollout'] = {'rollout_id': eval_row['rollout_id'], 'cost': eval_row['cost'],
                                        'recorded': recorded, 'rel_diff': d, 'agrees': d <= AGREE_RTOL}
        if d > AGREE_RTOL:
            problems.append(f"evaluation rollout {eval_row['rollout_id']} scores {eval_row['cost']!r}, the recorded "
                            f"noiseless cost is {recorded!r}")
    else:
        report['evaluation_rollout'] = None

    # -- message counts per rollout topic
    n_roll = len(data['rollouts'])
    per_ns: dict[str, int] = {}
    for r in data['rollouts'].values():
        per_ns[r.ns] = per_ns.get(r.ns, 0) + 1
    per = n_steps or 0
    check = {}
    for t in report['topics']:
        role, ns, _ = _role(t['name'])
        n = per_ns.get(ns, 0)
        if role in ('state', 'command', 'stiffness', 'desired'):
            check[t['name']] = {'count': t['count'], 'expected': n * per, 'ok': t['count'] == n * per}
        elif role in ('policy', 'start', 'done'):
            check[t['name']] = {'count': t['count'], 'expected': n, 'ok': t['count'] == n}
    report['counts_check'] = {'rollouts': n_roll, 'rollouts_per_namespace': {k or '/': v for k, v in per_ns.items()},
                              'steps_per_rollout': n_steps, 'topics': check}
    if n_roll and n_steps and report['complete']:
        bad = [k for k, v in check.items() if not v['ok']]
        if bad:
            problems.append(f'message counts do not match the recorded rollouts x {n_steps} steps on {bad}')
    if not report['complete']:
        problems.insert(0, f"bag is INCOMPLETE: {report['reason']}")


def _fmt_time(ns) -> str:
    return '-' if ns is None else f'{ns / NS:.3f} s'


def _fmt_cost(c) -> str:
    return '-' if c is None else f'{c:.12g}'


def format_report(report: Mapping[str, Any]) -> str:
    """Render :func:`inspect_bag` output as text for a terminal."""
    r = report
    out = [f"bag:       {r['path']}"]
    size = r.get('size_bytes')
    out.append(f"status:    {r.get('status', '?')}" + (f" ({r['reason']})" if r.get('reason') else '')
               + (f", {size} bytes" if size is not None else ''))
    out.append(f"messages:  {r.get('message_count', 0)}, time {_fmt_time(r.get('start_time_ns'))} .. "
               f"{_fmt_time(r.get('end_time_ns'))}"
               + (f" ({r['duration_s']:.3f} s)" if r.get('duration_s') is not None else ''))
    ep = r.get('epoch') or {}
    out.append('epoch:     ' + ', '.join(f'{k} {ep.get(k) if ep.get(k) is not None else "?"}'
                                         for k in ('epoch', 'algorithm', 'task', 'seed', 'rollouts_used')))
    out.append(f"settings:  {r.get('settings_source', '?')}")
    topics = r.get('topics') or []
    if topics:
        w = max(len(t['name']) for t in topics)
        wt = max(len(t['type']) for t in topics)
        out.append('topics:')
        for t in topics:
            q = t.get('qos') or {}
            qs = (f"{q.get('reliability', '?')}/{q.get('durability', '?')}/"
                  f"{q.get('history', '?')} {q.get('depth', '?')}") if q else 'qos ?'
            out.append(f"  {t['name']:<{w}}  {t['type']:<{wt}}  {t['count']:>7}  {qs}")
    else:
        out.append('topics:    none')
    pol = r.get('policy')
    if pol is not None:
        st = pol['structure']
        out.append(f"policy:    {pol['kind']}, {st.get('n_basis')} basis functions, {st.get('n_steps')} steps of "
                   f"{st.get('dt')} s, kappa_v {st.get('kappa_v')}, {pol['dim']} parameters")
        for name, val in pol['params'].items():
            a = np.asarray(val)
            flat = ' (row-major per basis function)' if a.ndim > 2 else ''
            out.append(f"  {name} {a.shape}{flat}: " + np.array2string(a.reshape(a.shape[0], -1), precision=4,
                                                              max_line_width=100, threshold=80).replace('\n', '\n    '))
    elif r.get('policy_error'):
        out.append(f"policy:    rejected: {r['policy_error']}")
    else:
        out.append('policy:    not recorded')
    ev = r.get('reevaluation')
    out.append(f"noiseless cost (recorded):     {_fmt_cost(r.get('recorded_noiseless_cost'))}")
    if ev is not None:
        out.append(f"noiseless cost (re-evaluated): {_fmt_cost(ev['cost'])}  -> {ev.get('verdict')}")
    else:
        out.append('noiseless cost (re-evaluated): not possible')
    er = r.get('evaluation_rollout')
    if er is not None:
        out.append(f"evaluation rollout {er['rollout_id']} (rebuilt from messages): {_fmt_cost(er['cost'])} "
                   f"({'agrees' if er['agrees'] else 'DISAGREES'}, relative difference {er['rel_diff']:.3g})")
    rows = r.get('rollouts') or []
    rc = r.get('rollout_costs') or {}
    out.append(f"rollouts:  {len(rows)} recorded")
    pairs = {p[0]: p for p in rc.get('pairs') or []}
    recorded = rc.get('recorded') or []
    k = 0
    for row in rows:
        line = f"  #{row['rollout_id']:<5} {row['role']:<12} {row['steps']:>4} steps  cost {_fmt_cost(row['cost'])}"
        if row['cost'] is not None and row['role'].startswith('exploration'):
            pr = pairs.get(k)
            k += 1
            if pr is not None and pr[1] is not None:
                line += f"  = recorded[{pr[1]}] (rel diff {pr[2]:.2g})"
            elif recorded:
                line += '  NO MATCH'
        if row.get('error'):
            line += f"  ({row['error']})"
        out.append(line)
    if rc.get('recorded') is not None:
        out.append(f"rollout costs: {rc.get('matched', 0)} of {len(recorded)} recorded costs reproduced"
                   + (' -> ALL MATCH' if rc.get('all_match') else ' -> MISMATCH'))
    probs = r.get('problems') or []
    if probs:
        out.append('problems:')
        out.extend(f'  - {p}' for p in probs)
    else:
        out.append('problems:  none')
    return '\n'.join(out)
