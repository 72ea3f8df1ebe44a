"""What a ROS user does with a run: open its bags in Foxglove, export the skill, read its files.

One ``cpi2 run`` recording the per-step topics (``--record state command stiffness desired
clock``) serves every test here:

* the Foxglove layout ``config/foxglove/cpi2.json`` names only topics and fields its bags hold;
* ``cpi2 export`` at the graph's rate gives exactly the ``stiffness`` and ``desired`` messages
  the controller published during each epoch's evaluation rollout, and the exported YAML, loaded
  back into the core's policy, reproduces the run's noiseless cost;
* the run folder's JSON files have the mode of its other files.
"""

import json
import os
import re
import stat
from pathlib import Path

import numpy as np
import pytest

from graph_util import communicate, cpi2, fresh_domain_id, reap
from test_export import noiseless_cost

pytestmark = pytest.mark.graph  # the run starts ROS 2 nodes

ROOT = Path(__file__).resolve().parents[1]
LAYOUT = ROOT / 'config' / 'foxglove' / 'cpi2.json'
RECORD = ('state', 'command', 'stiffness', 'desired', 'clock')


@pytest.fixture(scope='module')
def run(tmp_path_factory):
    out, domain = tmp_path_factory.mktemp('ros_user') / 'run', fresh_domain_id()
    proc = cpi2(
        'run',
        '--rollouts',
        '20',
        '--seed',
        '1',
        '--out',
        str(out),
        '--domain-id',
        str(domain),
        '--record',
        *RECORD,
        domain_id=domain,
    )
    try:
        stdout = communicate(proc)
    finally:
        reap(proc)
    assert proc.returncode == 0, stdout[-3000:]
    assert len(list((out / 'bags').glob('epoch_*.mcap'))) >= 2
    return out


def _export(*args):
    proc = cpi2('export', *args, domain_id=0)
    stdout = communicate(proc)
    assert proc.returncode == 0, stdout
    return stdout


# ------------------------------------------------------------------ Foxglove


def _message_paths(config: dict) -> list[str]:
    """Every message path a panel config names (plot series, x-axis paths, raw-message topics)."""
    found = []
    for panel in config.values():
        found += [p['value'] for p in panel.get('paths', [])]
        if 'xAxisPath' in panel:
            found.append(panel['xAxisPath']['value'])
        if 'topicPath' in panel:
            found.append(panel['topicPath'])
    return found


def _resolve(msg, fields: str):
    """Follow ``.name`` and ``[i]`` steps of a message path.

    KeyError/IndexError if one does not exist.
    """
    value = msg
    for name, index in re.findall(r'\.([A-Za-z_][A-Za-z0-9_]*)|\[(-?\d+)\]', fields):
        if name:
            if not hasattr(value, name):
                raise KeyError(name)
            value = getattr(value, name)
        else:
            value = value[int(index)]
    return value


def _panel_ids(tree) -> list[str]:
    if isinstance(tree, str):
        return [tree]
    assert tree['direction'] in ('row', 'column') and 0 < tree['splitPercentage'] < 100
    return _panel_ids(tree['first']) + _panel_ids(tree['second'])


def test_foxglove_layout_names_only_what_the_bags_hold(run):
    from cpi2_ros.bags import read_messages

    layout = json.loads(LAYOUT.read_text())
    config = layout['configById']
    assert sorted(_panel_ids(layout['layout'])) == sorted(
        config
    )  # every panel placed, none missing
    for key, panel in config.items():
        assert re.fullmatch(r'(Plot|RawMessages)![a-z]+', key) and panel['foxglovePanelTitle'], key
    paths = _message_paths(config)
    assert {
        '/state.data[3]',
        '/state.data[4]',
        '/stiffness.data[0]',
        '/stiffness.data[1]',
        '/stiffness.data[3]',
        '/learning/noiseless_cost.data',
    } <= set(paths)  # x, y against time; K_t; the cost per epoch
    bag = sorted((run / 'bags').glob('epoch_*.mcap'))[-1]
    first = {}
    for topic, _, _, msg in read_messages(bag):
        first.setdefault(topic, msg)
    for path in paths:
        topic, dot, fields = path.partition('.')
        assert topic in first, f'{path}: no topic {topic} in {bag.name} (has {sorted(first)})'
        if not dot:
            continue
        value = _resolve(first[topic], '.' + fields)
        assert isinstance(value, float), f'{path} is {value!r}, not a number to plot'
    # the indices the layout reads are x and y of the state, and K_xx, K_xy, K_yy of the stiffness
    import msg_helpers as mh

    _, _, _, x, _ = mh.parse_state(first['/state'])
    assert [_resolve(first['/state'], f'.data[{i}]') for i in (3, 4)] == x.tolist()
    K = mh.parse_stiffness(first['/stiffness'])
    assert [_resolve(first['/stiffness'], f'.data[{i}]') for i in (0, 1, 3)] == [
        K[0, 0],
        K[0, 1],
        K[1, 1],
    ]


# ------------------------------------------------------------------ export


def _evaluation_rollouts(bag: Path):
    """Return the recorded rollouts of the bag's learned policy, with stiffness and desired.

    The rollouts of its evaluation.
    """
    from cpi2_ros.bags import bag_summary
    from cpi2_ros.ros.bag_rollouts import read_rollouts, same_theta

    data = read_rollouts(bag, bag_summary(bag)['types'], [])
    learned = data['learned_policy']
    return [
        r
        for r in data['rollouts'].values()
        if r.policy is not None and same_theta(r.policy, learned)
    ]


def test_export_at_the_graph_rate_is_what_the_controller_published(run, tmp_path):
    from cpi2_ros.export import columns

    names = columns(2)
    bags = sorted((run / 'bags').glob('epoch_*.mcap'))
    for bag in bags:
        e = int(bag.stem.split('_')[1])
        evaluations = _evaluation_rollouts(bag)
        assert len(evaluations) == 1, bag.name
        r = evaluations[0]
        _export(str(bag), '--out', str(tmp_path / f'{e}.csv'))
        data = np.genfromtxt(tmp_path / f'{e}.csv', delimiter=',', names=True)
        K = np.array(r.stiffness)
        x_d = np.array([p for _, p in r.desired])
        assert len(data) == len(K) == len(x_d) == 250
        assert np.array_equal(
            np.column_stack([data[n] for n in ('K_xx', 'K_xy', 'K_yx', 'K_yy')]), K.reshape(-1, 4)
        ), bag.name
        assert np.array_equal(np.column_stack([data['xd_x'], data['xd_y']]), x_d), bag.name
        # the step times: the desired messages' stamps are the rollout's own sim time, from its
        # start
        stamps = np.array([s for s, _ in r.desired]) - r.desired[0][0]
        np.testing.assert_allclose(data['t'] * 1e9, stamps, rtol=0, atol=1.0)
        # the run folder gives the same file for that epoch
        _export(
            str(run), '--epoch', str(e), '--format', 'csv', '--out', str(tmp_path / f'run{e}.csv')
        )
        from_run = np.genfromtxt(tmp_path / f'run{e}.csv', delimiter=',', names=True)
        assert all(np.array_equal(from_run[n], data[n]) for n in names)


def test_exported_yaml_reproduces_the_run_noiseless_cost(run, tmp_path):
    from cpi2_ros.core.settings import load_settings
    from cpi2_ros.export import load_exported

    results = json.loads((run / 'results.json').read_text())
    cfg = dict(results['settings'])
    cfg['task'] = {k: v for k, v in cfg['task'].items() if k != 'name'}
    settings = load_settings(results['task'], cfg)
    history = [json.loads(line) for line in (run / 'history.jsonl').read_text().splitlines()]
    for e, want in (
        (None, results['algorithms']['cpi2']['final_noiseless_cost'][0]),
        (0, history[0]['noiseless_cost'][0]),
    ):
        out = tmp_path / f'skill_{e}.yaml'
        _export(
            str(run),
            *(() if e is None else ('--epoch', str(e))),
            '--out',
            str(out),
            '--rate',
            '1000',
        )
        policy, theta, meta = load_exported(out)
        cost = noiseless_cost(policy, theta, settings)
        print(f'epoch {meta["source"]["epoch"]}: exported policy cost {cost!r}, recorded {want!r}')
        assert abs(cost - want) <= 1e-12 * abs(want)
        assert meta['time_series']['rate_hz'] == 1000.0 and meta['time_series']['samples'] == 500


# ------------------------------------------------------------------ the run folder


def test_run_files_have_the_mode_of_the_other_files(run):
    """0666 less the umask the run started with, like every file it writes with open()."""
    umask = os.umask(0)
    os.umask(umask)
    modes = {p.name: stat.S_IMODE(p.stat().st_mode) for p in run.iterdir() if p.is_file()}
    assert {
        'results.json',
        'checkpoint.json',
        'run.json',
        'history.jsonl',
        'settings.yaml',
    } <= set(modes)
    assert set(modes.values()) == {0o666 & ~umask}, modes
