r"""``cpi2 export``: a learned skill as parameters and as a time series for another controller.

The skill is a policy :math:`\theta` of the core (:mod:`cpi2_ros.core.policies`) and the law the
impedance controller runs with it, eq. (1):

.. math::
    \ddot x_{t,d} = K_t (x_{t,d} - x_t) + D_t (\dot x_{t,d} - \dot x_t),\qquad D_t = \kappa^V I

(:func:`cpi2_ros.core.dynamics.impedance_command`), with :math:`\dot x_{t,d} = 0` for a C-DMP.
An export holds

* the **parameters**: the policy kind, its structure (``n_steps``, ``dt``, ``n_basis``,
  ``width``, ``kappa_v``, ...), :math:`\theta`'s named parts (``mu`` and ``K``: :math:`\mu_j`,
  :math:`K_j` of a C-DMP; ``w`` and ``k`` of the per-DoF DMP) and the basis, Gaussians in time
  with centres :math:`c_j` equally spaced on :math:`[0, T]` and standard deviation
  :math:`\sigma`, normalised, :math:`h_j(t) = \psi_j(t) / \sum_l \psi_l(t)`;
* the **time series** at a controller's rate: :math:`t`, :math:`x_{t,d}`,
  :math:`\dot x_{t,d}`, :math:`K_t` and :math:`D_t`, taken from the policy's own schedules
  (the per-step values the controller node uses) and resampled, linearly or held, at
  ``rate_hz``: at the graph's rate :math:`1/\Delta t` they are the controller's values exactly.

Units and frame go with the file.  Sources: a run folder (its ``history.jsonl``, one mean per
epoch, with the run's settings) or an epoch bag (its ``learning/policy`` message).  Nothing here
starts ROS; the dimension :math:`D` is read from the arrays.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from .core.learners import ALGORITHM_POLICY
from .core.policies import build_policy, policy_structure

__all__ = [
    'FORMATS',
    'Skill',
    'ExportError',
    'export_skill',
    'load_exported',
    'load_skill',
    'time_series',
]

FORMATS = ('yaml', 'csv', 'npz')
INTERPOLATIONS = ('linear', 'hold')
FORMAT_NAME, FORMAT_VERSION = 'cpi2_ros skill', 1
FRAME = (
    'world: the frame_id of the controller\'s command and desired messages; positions are '
    'in its x, y (, z) axes'
)


class ExportError(ValueError):
    """A source that cannot be exported, or bad options: one line for the user."""


@dataclass
class Skill:
    r"""A policy and :math:`\theta` to export, and where they came from."""

    kind: str
    structure: dict
    theta: np.ndarray
    source: dict
    plant: dict | None = None
    stiffness_structure: str | None = None
    policy: Any = field(init=False, repr=False)

    def __post_init__(self):
        self.policy = build_policy(self.kind, self.structure)
        self.theta = np.asarray(self.theta, float)


def _plain(value):
    """Numpy values as plain Python (for YAML and JSON)."""
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    return value


# ------------------------------------------------------------------ sources


def load_skill(source: str | Path, epoch: int | None = None) -> Skill:
    """Return the skill of a run folder (the final epoch's mean, or ``epoch``'s) or of a bag."""
    path = Path(source).expanduser()
    if path.is_dir():
        return _from_run(path, epoch)
    if path.is_file():
        return _from_bag(path, epoch)
    raise ExportError(f'{str(source)!r} is neither a run folder nor a bag file')


def _run_identity(out: Path) -> dict:
    """``task, algorithm, seed`` of a run.

    Results.json, else run.json, else a finished bag's metadata.
    """
    results = out / 'results.json'
    if results.is_file():
        data = json.loads(results.read_text())
        ((algorithm, r),) = data['algorithms'].items()
        return {'task': data['task'], 'algorithm': algorithm, 'seed': r['seeds'][0]}
    if (out / 'run.json').is_file():
        data = json.loads((out / 'run.json').read_text())
        return {k: data[k] for k in ('task', 'algorithm', 'seed')}
    from .bags import BAG_METADATA_NAME, bag_summary

    for bag in sorted((out / 'bags').glob('epoch_*.mcap'), reverse=True):
        meta = bag_summary(bag)['metadata'].get(BAG_METADATA_NAME, {})
        if {'task', 'algorithm', 'seed'} <= set(meta):
            return {
                'task': meta['task'],
                'algorithm': meta['algorithm'],
                'seed': int(meta['seed']),
            }
    raise ExportError(
        f'{out}: no results.json, run.json or finished bag names the run\'s task and algorithm'
    )


def _from_run(out: Path, epoch: int | None) -> Skill:
    history = out / 'history.jsonl'
    if not history.is_file():
        raise ExportError(
            f'{out}: no history.jsonl (not a run folder of cpi2 run or the launch file?)'
        )
    try:
        who = _run_identity(out)
        lines = [json.loads(line) for line in history.read_text().splitlines() if line.strip()]
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise ExportError(f'{out}: cannot read the run: {exc}') from None
    if not lines:
        raise ExportError(f'{out}: no finished epoch in history.jsonl')
    by_epoch = {int(line['epoch']): line for line in lines}
    e = max(by_epoch) if epoch is None else epoch
    if e not in by_epoch:
        raise ExportError(
            f'{out}: no epoch {e}; the run has epochs {min(by_epoch)}..{max(by_epoch)}'
        )
    from .ros.inspect_bag import run_settings

    settings, where, problems = run_settings(out, who['task'])
    if settings is None:
        raise ExportError(f'{out}: no settings for the run: {"; ".join(problems)}')
    kind = ALGORITHM_POLICY[who['algorithm']]
    line = by_epoch[e]
    source = {
        'kind': 'run',
        'path': str(out.resolve()),
        'epoch': e,
        **who,
        'settings': where,
        'eval_rollouts': line.get('eval_rollouts'),
        'noiseless_cost': line['noiseless_cost'][0],
    }
    return Skill(
        kind,
        policy_structure(settings, kind),
        np.asarray(line['mean'][0], float),
        source,
        _plant(settings),
        settings['policy']['stiffness_structure'],
    )


def _plant(settings: dict) -> dict:
    p = settings['plant']
    return {
        'mass': p['mass'],
        'damping': p['damping'],
        'dt': p['dt'],
        'x0': p['x0'],
        'v0': p['v0'],
    }


def _from_bag(path: Path, epoch: int | None) -> Skill:
    from .bags import BAG_METADATA_NAME, bag_summary, read_messages
    from .graph.protocol import LEARNED_POLICY
    from .ros.bag_rollouts import policy_from_record
    from .ros.inspect_bag import run_settings
    import msg_helpers as mh

    meta = bag_summary(path)['metadata'].get(BAG_METADATA_NAME, {})
    record = None
    try:
        for topic, _, _, msg in read_messages(path):
            if topic.rstrip('/').endswith('/' + LEARNED_POLICY):
                record = mh.unpack_record(msg)
    except Exception as exc:  # noqa: BLE001 - a foreign or damaged file: one line for the user
        raise ExportError(f'{path}: cannot read the bag: {type(exc).__name__}: {exc}') from None
    if record is None:
        raise ExportError(f'{path}: no {LEARNED_POLICY} message (an unfinished epoch?)')
    bag_epoch = int(meta['epoch']) if 'epoch' in meta else None
    if epoch is not None and epoch != bag_epoch:
        raise ExportError(f'{path} holds epoch {bag_epoch}, not {epoch}: a bag holds one epoch')
    _, theta, checked = policy_from_record(record)
    source = {
        'kind': 'bag',
        'path': str(path.resolve()),
        'epoch': bag_epoch,
        **{k: meta.get(k) for k in ('task', 'algorithm')},
        'seed': int(meta['seed']) if 'seed' in meta else None,
        'noiseless_cost': float(meta['noiseless_cost']) if 'noiseless_cost' in meta else None,
    }
    settings, where, _ = run_settings(path.resolve().parent.parent, meta.get('task'))
    source['settings'] = where
    return Skill(
        record[0],
        checked['structure'],
        theta,
        source,
        None if settings is None else _plant(settings),
        None if settings is None else settings['policy']['stiffness_structure'],
    )


# ------------------------------------------------------------------ what is written


def basis_of(structure: dict) -> dict:
    r"""Return the centres and standard deviation of the basis Gaussians.

    :math:`c_j = jT/(P-1)`, :math:`\sigma = w\,T/(P-1)` with :math:`T = N\Delta t`
    (:func:`cpi2_ros.core.basis.make_basis`).
    """
    n, dt, p, width = (
        int(structure['n_steps']),
        float(structure['dt']),
        int(structure['n_basis']),
        float(structure['width']),
    )
    duration = n * dt
    return {
        'centres': np.linspace(0.0, duration, p).tolist(),
        'sigma': width * duration / (p - 1),
        'normalised': True,
    }


def time_series(skill: Skill, rate_hz: float | None = None, interpolation: str = 'linear') -> dict:
    r"""Sample :math:`t, x_{t,d}, \dot x_{t,d}, K_t, D_t` at ``rate_hz``.

    The rate defaults to the graph's, :math:`1/\Delta t`.  Sample :math:`k` is at
    :math:`t_k = k/f`, :math:`k = 0..M-1`, :math:`M = \lfloor T f\rceil`, and takes the schedule at
    the fractional step :math:`s = t_k/\Delta t`, interpolated linearly between steps or held (the
    value of step :math:`\lfloor s\rfloor`, what the simulated controller applies through a step);
    past the last step the last value is held.
    """
    if interpolation not in INTERPOLATIONS:
        raise ExportError(
            f'interpolation must be one of {", ".join(INTERPOLATIONS)}, got {interpolation!r}'
        )
    sch = skill.policy.schedules(skill.theta[None])[0]
    x_ref, v_ref, K = sch.x_ref, sch.v_ref, sch.K
    n, dim = x_ref.shape
    dt = float(skill.structure['dt'])
    rate = 1.0 / dt if rate_hz is None else float(rate_hz)
    if not (math.isfinite(rate) and rate > 0):
        raise ExportError(f'--rate must be a positive number of Hz, got {rate_hz!r}')
    m = int(round(n * dt * rate))
    if m < 1:
        raise ExportError(f'--rate {rate} Hz gives no sample in the rollout\'s {n * dt} s')
    k = np.arange(m, dtype=float)
    s = k / (rate * dt)
    s = np.where(
        np.abs(s - np.round(s)) < 1e-9, np.round(s), s
    )  # a sample on a step takes that step's values
    i0 = np.minimum(np.floor(s).astype(int), n - 1)
    frac = np.where(i0 < n - 1, s - i0, 0.0) if interpolation == 'linear' else np.zeros(m)
    i1 = np.minimum(i0 + 1, n - 1)

    def at(a):
        w = frac.reshape((m,) + (1,) * (a.ndim - 1))
        return np.where(w == 0.0, a[i0], a[i0] + w * (a[i1] - a[i0]))

    D = np.broadcast_to(skill.policy.kappa * np.eye(dim), (m, dim, dim)).copy()
    return {
        't': k / rate,
        'x_d': at(x_ref),
        'xd_dot': at(v_ref),
        'K': at(K),
        'D': D,
        'rate_hz': rate,
        'interpolation': interpolation,
    }


def _axes(dim: int) -> list[str]:
    return list('xyz'[:dim]) if dim <= 3 else [str(i) for i in range(dim)]


def columns(dim: int) -> list[str]:
    """Return the time series' column names.

    ``t, xd_x, xd_y, xd_dot_x, ..., K_xx, K_xy, ..., D_xx, ...``.
    """
    ax = _axes(dim)
    return (
        ['t']
        + [f'xd_{a}' for a in ax]
        + [f'xd_dot_{a}' for a in ax]
        + [f'K_{a}{b}' for a in ax for b in ax]
        + [f'D_{a}{b}' for a in ax for b in ax]
    )


def _rows(ts: dict) -> np.ndarray:
    m = ts['t'].shape[0]
    return np.column_stack(
        [ts['t'], ts['x_d'], ts['xd_dot'], ts['K'].reshape(m, -1), ts['D'].reshape(m, -1)]
    )


def metadata(skill: Skill, ts: dict) -> dict:
    """Everything but the time series' numbers: source, frame, units, control law, parameters."""
    dim = ts['x_d'].shape[1]
    return {
        'format': FORMAT_NAME,
        'version': FORMAT_VERSION,
        'source': _plain(skill.source),
        'frame': FRAME,
        'units': {
            't': 's',
            'x_d': 'm',
            'xd_dot': 'm/s',
            'K': '1/s^2: commanded acceleration per metre of position error (N/m per kg of moved '
            'mass)',
            'D': '1/s: commanded acceleration per m/s of velocity error (N s/m per kg)',
            'mu': 'm',
            'w': 'm (DMP forcing weights)',
            'k': '1/s^2',
            'centres': 's',
            'sigma': 's',
        },
        'control_law': (
            'a_d = K_t (x_d - x) + D_t (xd_dot - v), D_t = kappa_v I; the simulated plant is '
            'driven so that its acceleration is a_d (u = m a_d + d v on a point mass of mass m '
            'and '
            'viscous damping d). On a Cartesian impedance controller with end-effector inertia '
            'Lambda the same motion takes stiffness Lambda K_t and damping Lambda D_t '
            '(m K_t and m D_t for a mass m)'
        ),
        'xd_dot': 'the reference velocity of the damping term: zero for a cdmp, whose law damps '
        'the velocity itself',
        'plant': _plain(skill.plant),
        'time_series': {
            'rate_hz': ts['rate_hz'],
            'interpolation': ts['interpolation'],
            'samples': int(len(ts['t'])),
            'dim': int(dim),
            'columns': columns(dim),
            'resampling': 'sample k at t_k = k / rate_hz; the per-step schedule of the policy at '
            'the '
            'fractional step t_k / dt, linear between steps or held; the last step '
            'held to the end',
        },
        'policy': {
            'kind': skill.kind,
            'stiffness_structure': skill.stiffness_structure,
            'structure': _plain(skill.structure),
            'params': _plain(skill.policy.split(skill.theta)),
            'basis': basis_of(skill.structure),
            'definition': (
                'cdmp: x_d(t) = sum_j h_j(t) mu_j, K(t) = sum_j h_j(t) K_j; dmp: y(t) from the '
                'per-DoF DMP with forcing weights w integrated at dt, K(t) = diag(sum_j h_j(t) '
                'k_j); h_j(t) = psi_j(t) / sum_l psi_l(t), psi_j(t) = exp(-(t - c_j)^2 / '
                '(2 sigma^2)), on the steps t_i = i dt, i = 0..n_steps-1'
            ),
        },
    }


def export_skill(
    skill: Skill,
    fmt: str,
    out: str | Path,
    rate_hz: float | None = None,
    interpolation: str = 'linear',
) -> Path:
    """Write ``skill`` as ``fmt`` (yaml, csv or npz) to ``out``; return the path written."""
    if fmt not in FORMATS:
        raise ExportError(f'format must be one of {", ".join(FORMATS)}, got {fmt!r}')
    ts = time_series(skill, rate_hz, interpolation)
    meta = metadata(skill, ts)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    rows = _rows(ts)
    if fmt == 'yaml':
        # the parameters first, the long list of rows last
        doc = {k: v for k, v in meta.items() if k != 'time_series'}
        doc['time_series'] = {**meta['time_series'], 'rows': rows.tolist()}
        out.write_text(yaml.safe_dump(doc, sort_keys=False, default_flow_style=None, width=10_000))
    elif fmt == 'csv':
        # names first (numpy.genfromtxt(names=True) and pandas.read_csv(comment='#') read them),
        # then the metadata as comment lines, then one row per sample
        lines = [','.join(meta['time_series']['columns'])]
        lines += [f'# {key}: {json.dumps(value)}' for key, value in meta.items()]
        lines += [','.join(repr(float(v)) for v in row) for row in rows]
        out.write_text('\n'.join(lines) + '\n')
    else:
        arrays = {name: ts[name] for name in ('t', 'x_d', 'xd_dot', 'K', 'D')}
        arrays.update(
            {f'param_{k}': np.asarray(v) for k, v in skill.policy.split(skill.theta).items()}
        )
        arrays['basis_centres'] = np.asarray(meta['policy']['basis']['centres'])
        with open(out, 'wb') as fh:
            np.savez(fh, metadata=np.array(json.dumps(meta)), **arrays)
    return out


def load_exported(path: str | Path) -> tuple[Any, np.ndarray, dict]:
    """Return a yaml or npz export, back as the core policy: ``(policy, theta, metadata)``.

    The parameters go through the controller's own check
    (:func:`cpi2_ros.core.validation.validate_policy`: layout, finiteness, SPD stiffness).
    """
    from .ros.bag_rollouts import policy_from_record

    path = Path(path)
    if path.suffix == '.npz':
        with np.load(path) as data:
            meta = json.loads(str(data['metadata']))
    else:
        meta = yaml.safe_load(path.read_text())
    if not isinstance(meta, dict) or meta.get('format') != FORMAT_NAME:
        raise ExportError(f'{path} is not a {FORMAT_NAME} export')
    pol = meta['policy']
    fields = {
        'rollout_id': np.zeros(1),
        **{
            k: np.atleast_1d(np.asarray(v, float))
            for k, v in {**pol['structure'], **pol['params']}.items()
        },
    }
    policy, theta, _ = policy_from_record((pol['kind'], fields))
    return policy, theta, meta
