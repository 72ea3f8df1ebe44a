"""launch/cpi2.launch.py.

Its arguments, the graph it starts, and the shutdown on the learner's exit.

launch and launch_ros are not on PyPI, so the description is built against stand-ins that
record how each action was constructed; the graph itself is the launch file's OpaqueFunction,
called with a context holding the arguments' values.  What it starts is compared with what
``cpi2 run`` starts (:func:`cpi2_ros.ros.launcher.worker_commands`).
"""

import importlib.util
import sys
import types
from pathlib import Path
from types import SimpleNamespace

import pytest
import yaml

from cpi2_ros.core.settings import load_settings
from cpi2_ros.ros.launcher import worker_commands, worker_parameters

ROOT = Path(__file__).resolve().parents[1]
PKG = 'cpi2_ros'
ARGUMENTS = {
    'task',
    'algorithm',
    'seed',
    'rollouts',
    'out_dir',
    'workers',
    'compose',
    'worker_kind',
    'record',
    'settings_file',
    'step_reliability',
    'resume',
    'namespace',
    'params_file',
}


class _Action:
    """A stand-in action: keeps its constructor's arguments."""

    def __init__(self, *args, **kwargs):
        self.args, self.kwargs = args, kwargs


def _stand_ins():
    names = (
        'LaunchDescription',
        'DeclareLaunchArgument',
        'EmitEvent',
        'LogInfo',
        'OpaqueFunction',
        'RegisterEventHandler',
        'OnProcessExit',
        'Shutdown',
        'Node',
    )
    cls = {n: type(n, (_Action,), {}) for n in names}
    modules = {
        name: types.ModuleType(name)
        for name in (
            'launch',
            'launch.actions',
            'launch.event_handlers',
            'launch.events',
            'launch_ros',
            'launch_ros.actions',
        )
    }
    modules['launch'].LaunchDescription = cls['LaunchDescription']
    for n in (
        'DeclareLaunchArgument',
        'EmitEvent',
        'LogInfo',
        'OpaqueFunction',
        'RegisterEventHandler',
    ):
        setattr(modules['launch.actions'], n, cls[n])
    modules['launch.event_handlers'].OnProcessExit = cls['OnProcessExit']
    modules['launch.events'].Shutdown = cls['Shutdown']
    modules['launch_ros.actions'].Node = cls['Node']
    return modules, SimpleNamespace(**cls)


@pytest.fixture()
def launch(monkeypatch, tmp_path):
    """Return the description, stand-in classes, an expand function and the params file.

    ``(description, stand-in classes, expand(**arguments) -> actions, default params file)``.
    """
    modules, cls = _stand_ins()
    for name, module in modules.items():
        monkeypatch.setitem(sys.modules, name, module)
    marker = tmp_path / 'share' / 'ament_index' / 'resource_index' / 'packages' / PKG
    marker.parent.mkdir(parents=True)
    marker.touch()
    (tmp_path / 'share' / PKG).mkdir()
    monkeypatch.setenv('AMENT_PREFIX_PATH', str(tmp_path))
    monkeypatch.chdir(tmp_path)
    spec = importlib.util.spec_from_file_location(
        'cpi2_launch', ROOT / 'launch' / 'cpi2.launch.py'
    )
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    description = module.generate_launch_description()
    entities = description.args[0]
    declared = [e for e in entities if isinstance(e, cls.DeclareLaunchArgument)]
    defaults = {a.args[0]: a.kwargs['default_value'] for a in declared}
    graph = [e for e in entities if isinstance(e, cls.OpaqueFunction)]
    assert len(graph) == 1

    def expand(**values):
        context = SimpleNamespace(launch_configurations={**defaults, **values})
        return graph[0].kwargs['function'](context)

    return entities, cls, expand, str(tmp_path / 'share' / PKG / 'config' / 'cpi2.yaml')


def _nodes(actions, cls):
    return [a.kwargs for a in actions if isinstance(a, cls.Node)]


def test_every_argument_has_a_default_and_a_description(launch):
    entities, cls, _, params_file = launch
    declared = {a.args[0]: a.kwargs for a in entities if isinstance(a, cls.DeclareLaunchArgument)}
    assert set(declared) == ARGUMENTS
    for name, kw in declared.items():
        assert isinstance(kw['default_value'], str), name
        assert len(kw['description']) > 20, name  # what `ros2 launch -s` prints under the name
    defaults = {name: kw['default_value'] for name, kw in declared.items()}
    assert defaults == {
        'task': 'via-points',
        'algorithm': 'cpi2',
        'seed': '0',
        'rollouts': '60',
        'out_dir': '',
        'workers': '1',
        'compose': 'false',
        'worker_kind': '',
        'record': 'rollout steps',
        'settings_file': '',
        'step_reliability': '',
        'resume': 'false',
        'namespace': '',
        'params_file': params_file,
    }
    # the declarations come first, so that `ros2 launch -s` lists all of them
    kinds = [type(e).__name__ for e in entities]
    assert kinds == ['DeclareLaunchArgument'] * len(ARGUMENTS) + ['OpaqueFunction']


def test_default_graph_is_what_cpi2_run_starts(launch, tmp_path):
    _, cls, expand, params_file = launch
    actions = expand()
    nodes = {n['executable']: n for n in _nodes(actions, cls)}
    assert set(nodes) == {'simulator_node', 'impedance_controller_node', 'learner_node'}
    settings = load_settings('via-points')
    sim, ctl = worker_parameters(settings, False, 'best_effort')
    token = nodes['learner_node']['parameters'][1]['run_token']
    assert 0 < token < 2**48
    for executable, want in (('simulator_node', sim), ('impedance_controller_node', ctl)):
        n = nodes[executable]
        assert n['package'] == PKG and n['namespace'] == '/' and n['respawn'] is True
        assert n['parameters'] == [params_file, {**want, 'run_token': token}]
    learner = nodes['learner_node']
    assert learner['namespace'] == '/' and not learner.get('respawn')
    assert learner['parameters'] == [
        params_file,
        {
            'task': 'via-points',
            'algorithm': 'cpi2',
            'seed': 0,
            'rollouts': 60,
            'out_dir': str(tmp_path / 'runs' / 'via-points-cpi2-seed0'),
            'settings_file': '',
            'workers': [''],
            'resume': False,
            'run_token': token,
            'record': ['rollout', 'steps'],
        },
    ]
    # the same parameters as `cpi2 run` passes on its command lines
    for name, argv in worker_commands(settings, '', False):
        params = dict(a.split(':=', 1) for a in argv if ':=' in a and not a.startswith('__'))
        executable = (
            'simulator_node' if name.endswith('simulator') else 'impedance_controller_node'
        )
        launched = {
            k: v for k, v in nodes[executable]['parameters'][1].items() if k != 'run_token'
        }
        assert {k: yaml.safe_load(v) for k, v in params.items()} == launched
    assert expand()[-2].kwargs['parameters'][1]['run_token'] != token  # a new token per launch


def test_the_launch_ends_with_the_learner(launch):
    """One OnProcessExit handler, on the learner's process.

    A Shutdown when it succeeded, an exception (launch's only non-zero exit) with its status when
    it failed.
    """
    _, cls, expand, _ = launch
    actions = expand()
    learner = [
        a for a in actions if isinstance(a, cls.Node) and a.kwargs['executable'] == 'learner_node'
    ]
    handlers = [a.args[0] for a in actions if isinstance(a, cls.RegisterEventHandler)]
    assert len(learner) == 1 and len(handlers) == 1
    handler = handlers[0]
    assert isinstance(handler, cls.OnProcessExit)
    assert handler.kwargs['target_action'] is learner[0]
    on_exit = handler.kwargs['on_exit']
    done = on_exit(SimpleNamespace(returncode=0), None)
    shutdowns = [e.kwargs['event'] for e in done if isinstance(e, cls.EmitEvent)]
    assert len(shutdowns) == 1 and isinstance(shutdowns[0], cls.Shutdown)
    assert 'learner' in shutdowns[0].kwargs['reason']
    with pytest.raises(RuntimeError, match='status 3'):
        on_exit(SimpleNamespace(returncode=3), None)


@pytest.mark.parametrize('composed', [False, True])
def test_several_workers_in_their_namespaces(launch, composed, tmp_path):
    _, cls, expand, params_file = launch
    config = tmp_path / 'plant.yaml'
    config.write_text('plant:\n  mass: 2.5\n')
    actions = expand(
        task='coupling',
        algorithm='power',
        seed='4',
        rollouts='30',
        workers='3',
        compose='true' if composed else 'false',
        record='state, command',
        namespace='run1',
        out_dir='out',
        settings_file=str(config),
    )
    nodes = _nodes(actions, cls)
    learner = [n for n in nodes if n['executable'] == 'learner_node'][0]
    workers = [n for n in nodes if n['executable'] != 'learner_node']
    spaces = [f'/run1/worker_{i}' for i in range(3)]
    settings = load_settings('coupling', str(config))
    sim, ctl = worker_parameters(settings, True, 'reliable')  # per-step topics recorded: reliable
    assert sim['mass'] == 2.5 and sim['clock_topic'] == 'clock'
    token = learner['parameters'][1]['run_token']
    if composed:
        assert [(n['executable'], n['namespace']) for n in workers] == [
            ('worker', ns) for ns in spaces
        ]
        assert all(n['parameters'][1] == {**sim, **ctl, 'run_token': token} for n in workers)
        for n, (_, argv) in zip(
            workers,
            (
                worker_commands(settings, f'/worker_{i}', True, 'reliable', True)[0]
                for i in range(3)
            ),
        ):
            params = dict(a.split(':=', 1) for a in argv if ':=' in a and not a.startswith('__'))
            assert {k: yaml.safe_load(v) for k, v in params.items()} == {
                k: v for k, v in n['parameters'][1].items() if k != 'run_token'
            }
    else:
        assert [(n['executable'], n['namespace']) for n in workers] == [
            (e, ns) for ns in spaces for e in ('simulator_node', 'impedance_controller_node')
        ]
        assert [n['parameters'][1] for n in workers] == [
            {**sim, 'run_token': token},
            {**ctl, 'run_token': token},
        ] * 3
    assert learner['namespace'] == '/run1'
    lp = learner['parameters'][1]
    assert (lp['task'], lp['algorithm'], lp['seed'], lp['rollouts']) == (
        'coupling',
        'power',
        4,
        30,
    )
    assert lp['workers'] == spaces and lp['record'] == ['rollout', 'state', 'command']
    assert lp['out_dir'] == str(tmp_path / 'out') and lp['settings_file'] == str(config)
    assert all(n['parameters'][0] == params_file for n in nodes)


@pytest.mark.parametrize(
    'values, message',
    [
        ({'workers': '0'}, 'workers'),
        ({'workers': 'two'}, 'workers'),
        ({'compose': 'maybe'}, 'compose'),
        ({'worker_kind': 'threads'}, 'worker_kind'),
        ({'worker_kind': 'engine', 'record': 'state'}, 'worker_kind'),
        ({'worker_kind': 'engine', 'compose': 'true'}, 'compose'),
        ({'record': 'state,speed'}, 'speed'),
        ({'task': 'juggling'}, 'task'),
        ({'seed': '-1'}, 'seed'),
        ({'step_reliability': 'sometimes'}, 'step_reliability'),
    ],
)
def test_bad_arguments_are_refused_with_their_name(launch, values, message):
    _, _, expand, _ = launch
    with pytest.raises(ValueError, match=message):
        expand(**values)


def test_engine_workers_are_what_cpi2_run_starts(launch):
    _, cls, expand, _ = launch
    nodes = _nodes(expand(workers='2', worker_kind='engine'), cls)
    workers = [n for n in nodes if n['executable'] != 'learner_node']
    assert [(n['executable'], n['namespace']) for n in workers] == [
        ('engine_worker', f'/worker_{i}') for i in range(2)
    ]
    settings = load_settings('via-points')
    for i, n in enumerate(workers):
        ((name, argv),) = worker_commands(settings, f'/worker_{i}', True, kind='engine')
        assert name == f'worker_{i}_engine' and 'cpi2_ros.ros.engine_worker_node' in argv
        params = dict(a.split(':=', 1) for a in argv if ':=' in a and not a.startswith('__'))
        assert {k: yaml.safe_load(v) for k, v in params.items()} == {
            k: v for k, v in n['parameters'][1].items() if k != 'run_token'
        }
    # worker_kind composed is compose:=true
    composed = _nodes(expand(worker_kind='composed'), cls)
    assert [n['executable'] for n in composed] == ['worker', 'learner_node']
