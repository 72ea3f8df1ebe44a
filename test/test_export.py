"""cpi2 export, in-process.

The time series against the core's schedules, the files, the round trip.

The comparison with what the controller node published through the graph is in
test_ros_user.py.  pandas is not among the test tools, so the CSV is read with
numpy.genfromtxt (``names=True``); ``pandas.read_csv(path, comment='#')`` reads it the same way.
"""

import json

import numpy as np
import pytest
import yaml

from cpi2_ros.cli import main as cli
from cpi2_ros.core.engine import plant_from_settings, rollout
from cpi2_ros.core.policies import make_policy, policy_structure
from cpi2_ros.core.settings import load_settings
from cpi2_ros.core.tasks import make_task
from cpi2_ros.export import (
    ExportError,
    Skill,
    basis_of,
    columns,
    export_skill,
    load_exported,
    load_skill,
    time_series,
)


def _skill(kind='cdmp', task='via-points', seed=0):
    """Return the initial policy of ``task``, moved a little so that nothing is symmetric."""
    s = load_settings(task)
    policy, theta = make_policy(s, kind)
    theta = policy.project(theta + np.random.default_rng(seed).normal(0, 0.01, theta.shape))
    return Skill(
        kind, policy_structure(s, kind), theta, {'kind': 'test', 'epoch': 0}, None, 'full'
    ), s


def noiseless_cost(policy, theta, settings) -> float:
    """Return the task's total cost of one noiseless rollout of ``theta`` (numpy engine)."""
    traj = rollout(
        policy.schedules(theta[None]),
        policy.kappa,
        plant_from_settings(settings),
        settings['plant']['x0'],
        settings['plant']['v0'],
        engine='numpy',
    )
    return float(make_task(settings).total_cost(traj)[0])


@pytest.mark.parametrize('kind', ['cdmp', 'dmp'])
def test_at_the_graph_rate_the_series_is_the_policy_schedule(kind):
    skill, _ = _skill(kind)
    sch = skill.policy.schedules(skill.theta[None])[0]
    ts = time_series(skill)
    n = sch.x_ref.shape[0]
    assert ts['rate_hz'] == 1 / skill.structure['dt'] and ts['t'].shape == (n,)
    np.testing.assert_allclose(ts['t'], np.arange(n) * skill.structure['dt'], rtol=0, atol=1e-15)
    assert np.array_equal(ts['x_d'], sch.x_ref) and np.array_equal(ts['K'], sch.K)
    assert np.array_equal(ts['xd_dot'], sch.v_ref)
    assert (kind == 'cdmp') == (not np.any(ts['xd_dot']))  # a C-DMP damps the velocity itself
    assert np.array_equal(ts['D'], np.broadcast_to(skill.policy.kappa * np.eye(2), (n, 2, 2)))


def test_resampling_at_twice_the_rate_interpolates_or_holds():
    skill, _ = _skill()
    sch = skill.policy.schedules(skill.theta[None])[0]
    n = sch.x_ref.shape[0]
    fast = time_series(skill, 2 / skill.structure['dt'])
    assert fast['t'].shape == (2 * n,)
    assert np.array_equal(fast['K'][::2], sch.K) and np.array_equal(fast['x_d'][::2], sch.x_ref)
    mid = 0.5 * (sch.x_ref[:-1] + sch.x_ref[1:])
    np.testing.assert_allclose(fast['x_d'][1:-1:2], mid, rtol=0, atol=1e-15)
    assert np.array_equal(fast['x_d'][-1], sch.x_ref[-1])  # past the last step: held
    held = time_series(skill, 2 / skill.structure['dt'], 'hold')
    assert np.array_equal(held['K'][1::2], sch.K) and np.array_equal(held['x_d'][1::2], sch.x_ref)
    slow = time_series(skill, 100.0)  # 1/5 of the rate: every fifth step
    assert np.array_equal(slow['K'], sch.K[::5])


def test_basis_centres_and_width_give_the_core_basis():
    skill, _ = _skill()
    b = basis_of(skill.structure)
    t = skill.policy.basis.t
    psi = np.exp(-0.5 * ((t[:, None] - np.asarray(b['centres'])[None]) / b['sigma']) ** 2)
    np.testing.assert_allclose(np.maximum(psi, 1e-300), skill.policy.basis.psi, rtol=1e-12, atol=0)
    h = psi / psi.sum(1, keepdims=True)
    np.testing.assert_allclose(h, skill.policy.basis.h, rtol=1e-12, atol=1e-300)


def test_csv_opens_with_named_columns(tmp_path):
    skill, _ = _skill()
    path = export_skill(skill, 'csv', tmp_path / 'skill.csv', rate_hz=1000.0)
    data = np.genfromtxt(path, delimiter=',', names=True)
    assert (
        list(data.dtype.names)
        == columns(2)
        == [
            't',
            'xd_x',
            'xd_y',
            'xd_dot_x',
            'xd_dot_y',
            'K_xx',
            'K_xy',
            'K_yx',
            'K_yy',
            'D_xx',
            'D_xy',
            'D_yx',
            'D_yy',
        ]
    )
    ts = time_series(skill, 1000.0)
    assert data.shape == (500,)
    assert np.array_equal(data['t'], ts['t']) and np.array_equal(data['xd_y'], ts['x_d'][:, 1])
    assert np.array_equal(data['K_xy'], ts['K'][:, 0, 1]) and np.array_equal(
        data['D_yy'], ts['D'][:, 1, 1]
    )
    # the metadata: comment lines of JSON after the names
    meta = {}
    for line in path.read_text().splitlines()[1:]:
        if line.startswith('# '):
            key, _, value = line[2:].partition(': ')
            meta[key] = json.loads(value)
    assert (
        meta['units']['t'] == 's'
        and meta['units']['x_d'] == 'm'
        and meta['frame'].startswith('world')
    )
    assert meta['time_series']['rate_hz'] == 1000.0 and meta['policy']['kind'] == 'cdmp'


@pytest.mark.parametrize('fmt', ['yaml', 'npz'])
@pytest.mark.parametrize(
    'kind, task', [('cdmp', 'via-points'), ('dmp', 'via-points'), ('cdmp', 'coupling')]
)
@pytest.mark.slow
def test_export_reloads_into_the_core_policy(tmp_path, fmt, kind, task):
    skill, settings = _skill(kind, task)
    path = export_skill(skill, fmt, tmp_path / f'skill.{fmt}')
    policy, theta, meta = load_exported(path)
    assert np.array_equal(theta, skill.theta)
    assert policy.structure == skill.policy.structure and policy.kind == kind
    want = noiseless_cost(skill.policy, skill.theta, settings)
    assert abs(noiseless_cost(policy, theta, settings) - want) <= 1e-12 * abs(want)
    assert meta['units']['K'].startswith('1/s^2') and meta['policy']['basis']['sigma'] > 0
    if fmt == 'yaml':  # the rows are there too, under their column names
        doc = yaml.safe_load(path.read_text())
        rows = np.array(doc['time_series']['rows'])
        assert rows.shape == (skill.structure['n_steps'], 13) and doc['time_series'][
            'columns'
        ] == columns(2)
        assert list(doc)[-1] == 'time_series'  # after the parameters
    else:
        with np.load(path) as data:
            assert np.array_equal(data['K'], time_series(skill)['K'])
            assert np.array_equal(
                data['param_mu' if kind == 'cdmp' else 'param_w'],
                skill.policy.split(skill.theta)['mu' if kind == 'cdmp' else 'w'],
            )


@pytest.mark.slow
def test_a_tampered_export_is_refused(tmp_path):
    skill, _ = _skill()
    path = export_skill(skill, 'yaml', tmp_path / 'skill.yaml')
    doc = yaml.safe_load(path.read_text())
    doc['policy']['params']['K'][0] = [
        [100.0, 300.0],
        [300.0, 100.0],
    ]  # not positive semi-definite
    path.write_text(yaml.safe_dump(doc))
    with pytest.raises(ValueError, match='semi-definite|SPD|eigen'):
        load_exported(path)
    path.write_text('a: 1\n')
    with pytest.raises(ExportError, match='not a cpi2_ros skill'):
        load_exported(path)


def test_bad_sources_and_options_are_one_line_errors(tmp_path, capsys):
    (tmp_path / 'empty').mkdir()
    with pytest.raises(ExportError, match='history.jsonl'):
        load_skill(tmp_path / 'empty')
    with pytest.raises(ExportError, match='neither a run folder nor a bag'):
        load_skill(tmp_path / 'missing')
    skill, _ = _skill()
    with pytest.raises(ExportError, match='rate'):
        time_series(skill, float('nan'))
    assert cli(['export', str(tmp_path / 'empty'), '--out', str(tmp_path / 'x.txt')]) == 2
    assert '--format' in capsys.readouterr().err
    assert (
        cli(['export', str(tmp_path / 'empty'), '--out', str(tmp_path / 'x.csv'), '--rate', '0'])
        == 2
    )
    assert cli(['export', str(tmp_path / 'empty'), '--out', str(tmp_path / 'x.csv')]) == 2
    assert 'history.jsonl' in capsys.readouterr().err
