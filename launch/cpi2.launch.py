# Copyright 2025 cpi2_ros developers
#
# Licensed under the Apache License, Version 2.0 (the "License");
# you may not use this file except in compliance with the License.
# You may obtain a copy of the License at
#
#     http://www.apache.org/licenses/LICENSE-2.0
#
# Unless required by applicable law or agreed to in writing, software
# distributed under the License is distributed on an "AS IS" BASIS,
# WITHOUT WARRANTIES OR CONDITIONS OF ANY KIND, either express or implied.
# See the License for the specific language governing permissions and
# limitations under the License.

r"""Bring up the C-PI² graph: the workers (simulator + impedance controller) and the learner.

Usage::

    ros2 launch cpi2_ros cpi2.launch.py -s          # the arguments, defaults, descriptions
    ros2 launch cpi2_ros cpi2.launch.py task:=via-points algorithm:=cpi2 seed:=0 \
        rollouts:=200 out_dir:=runs/demo workers:=2 compose:=true record:='state command'

It starts what ``cpi2 run`` starts, with the same parameters (``cpi2_ros.ros.launcher`` builds
both): each worker's simulator gets the plant of the task's settings (mass, damping, dt, x0, v0,
force field), its controller the settings' ``max_stiffness``; one worker runs in the launch
namespace, several in ``worker_0``, ``worker_1``, ... below it, each with its own ``clock``; a
token drawn per launch ties the workers to this launch's learner.  A crashed worker process is
started again (``respawn``), as ``cpi2 run`` does; the learner re-runs its rollout.

When the learner exits, the whole launch shuts down and ``ros2 launch`` returns.  launch has
no way to hand on a process's exit status (``LaunchService.run()`` returns 0, or 1 when an
exception was raised inside launch), so a learner that fails makes the exit handler raise:
``ros2 launch`` then logs the learner's status and exits with 1 instead of 0.

``params_file`` is loaded first and the arguments are applied on top of it; write its node
sections with the ``/**`` wildcard (``/**/simulator:``, ...) so that they match under any
namespace.  Unlike ``cpi2 run`` this launch neither pins workers to CPUs nor writes ``run.json``
(resume with ``resume:=true`` and the same arguments).
"""

import os

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import (
    DeclareLaunchArgument,
    EmitEvent,
    LogInfo,
    OpaqueFunction,
    RegisterEventHandler,
)
from launch.event_handlers import OnProcessExit
from launch.events import Shutdown
from launch_ros.actions import Node

from cpi2_ros.core.settings import ALGORITHMS, TASKS, load_settings
from cpi2_ros.ros.launcher import (
    WORKER_KINDS,
    check_worker_record,
    learner_parameters,
    new_run_token,
    step_offer,
    worker_namespaces,
    worker_kind,
    worker_parameters,
)
from cpi2_ros.graph.run_files import DEFAULT_RECORD, RECORDABLE, STEP_RELIABILITY_CHOICES

PACKAGE = 'cpi2_ros'


def launch_arguments(default_params_file):
    """``(name, default, description)`` of every argument, as ``ros2 launch -s`` lists them."""
    return [
        ('task', 'via-points', f"task to learn: {', '.join(TASKS)}"),
        ('algorithm', 'cpi2', f"policy-search algorithm of the learner: {', '.join(ALGORITHMS)}"),
        ('seed', '0', "seed of the learner's random numbers (integer >= 0)"),
        ('rollouts', '60', 'rollout budget: exploration rollouts of the run (integer >= 1)'),
        (
            'out_dir',
            '',
            'run folder for results.json, bags/, checkpoint.json, history.jsonl '
            "('': runs/<task>-<algorithm>-seed<seed> under the current directory)",
        ),
        (
            'workers',
            '1',
            'number of simulator + controller pairs; several run in the namespaces '
            'worker_0, worker_1, ... (integer >= 1)',
        ),
        (
            'compose',
            'false',
            "true: each worker's simulator and controller in one process (the "
            "'worker' executable), false: two processes",
        ),
        (
            'worker_kind',
            '',
            f"how each worker runs: {', '.join(WORKER_KINDS)} (engine: each rollout computed "
            "whole by the core's engine, the 'engine_worker' executable; '': composed when "
            'compose:=true, else separate)',
        ),
        (
            'record',
            ' '.join(DEFAULT_RECORD),
            f"what the epoch bags record, names of {', '.join(RECORDABLE)} "
            "separated by spaces or commas ('rollout' is always recorded)",
        ),
        (
            'settings_file',
            '',
            "YAML with the nested learning settings it changes ('': the task's defaults)",
        ),
        (
            'step_reliability',
            '',
            f"QoS offer of the per-step topics: {', '.join(STEP_RELIABILITY_CHOICES)} "
            "('': reliable when a per-step topic is recorded, else best_effort)",
        ),
        ('resume', 'false', 'true: continue the interrupted run in out_dir from its checkpoint'),
        ('namespace', '', 'namespace of the whole graph'),
        (
            'params_file',
            default_params_file,
            'ROS 2 parameters file loaded by every node before the arguments above',
        ),
    ]


def _flag(name, text):
    if text.lower() not in ('true', 'false'):
        raise ValueError(f"launch argument {name}:={text!r}: expected true or false")
    return text.lower() == 'true'


def _integer(name, text, low):
    try:
        value = int(text)
    except ValueError:
        value = None
    if value is None or value < low:
        raise ValueError(f'launch argument {name}:={text!r}: expected an integer >= {low}')
    return value


def _record(text):
    names = [n for n in text.replace(',', ' ').split() if n]
    bad = [n for n in names if n not in RECORDABLE]
    if bad:
        raise ValueError(
            f"launch argument record:={text!r}: unknown {', '.join(bad)}; "
            f"choose from {', '.join(RECORDABLE)}"
        )
    return list(dict.fromkeys(['rollout', *names]))


def learner_exited(event, context):
    """End the launch with the learner: a Shutdown when it succeeded, an error when it failed."""
    if event.returncode == 0:
        return [
            LogInfo(msg='cpi2: the learner finished; shutting the graph down'),
            EmitEvent(event=Shutdown(reason='the learner finished')),
        ]
    # launch exits non-zero only for an exception raised inside it (its shutdown follows)
    raise RuntimeError(
        f'the learner exited with status {event.returncode}; shutting the graph down'
    )


def graph(context):
    """Return the nodes for the arguments' values, and the handler that ends with the learner."""
    arg = context.launch_configurations
    task, algorithm = arg['task'], arg['algorithm']
    if task not in TASKS or algorithm not in ALGORITHMS:
        raise ValueError(
            f"launch arguments task:={task!r} algorithm:={algorithm!r}: choose the task from "
            f"{', '.join(TASKS)} and the algorithm from {', '.join(ALGORITHMS)}"
        )
    seed, rollouts = _integer('seed', arg['seed'], 0), _integer('rollouts', arg['rollouts'], 1)
    n_workers = _integer('workers', arg['workers'], 1)
    composed, resume = _flag('compose', arg['compose']), _flag('resume', arg['resume'])
    record = _record(arg['record'])
    try:
        kind = worker_kind(arg['worker_kind'] or None, composed)
        check_worker_record(kind, record)
    except ValueError as exc:
        raise ValueError(f"launch argument worker_kind:={arg['worker_kind']!r}: {exc}") from None
    if kind != 'composed' and arg['worker_kind'] and composed:
        raise ValueError(f"launch argument compose:=true contradicts worker_kind:={kind}")
    offer = step_offer(record, arg['step_reliability'] or None)
    settings_file = arg['settings_file']
    settings = load_settings(
        task, settings_file or None
    )  # the plant the simulators must integrate
    out = arg['out_dir'] or os.path.join('runs', f'{task}-{algorithm}-seed{seed}')
    base = '/' + arg['namespace'].strip('/') if arg['namespace'].strip('/') else ''
    namespaces = [base + ns for ns in worker_namespaces(n_workers)]
    params_file, token = arg['params_file'], new_run_token()

    actions = []
    for ns in namespaces:
        sim, ctl = worker_parameters(settings, n_workers > 1, offer)
        if kind != 'separate':
            pairs = [('worker' if kind == 'composed' else 'engine_worker', {**sim, **ctl})]
        else:
            pairs = [('simulator_node', sim), ('impedance_controller_node', ctl)]
        for executable, params in pairs:
            actions.append(
                Node(
                    package=PACKAGE,
                    executable=executable,
                    namespace=ns or '/',
                    respawn=True,
                    respawn_delay=0.5,
                    parameters=[params_file, {**params, 'run_token': token}],
                )
            )
    learner = Node(
        package=PACKAGE,
        executable='learner_node',
        namespace=base or '/',
        output='screen',
        emulate_tty=True,
        parameters=[
            params_file,
            learner_parameters(
                task,
                algorithm,
                seed,
                rollouts,
                os.path.abspath(out),
                os.path.abspath(settings_file) if settings_file else '',
                namespaces,
                token,
                record,
                resume,
            ),
        ],
    )
    actions += [
        learner,
        RegisterEventHandler(OnProcessExit(target_action=learner, on_exit=learner_exited)),
    ]
    return actions


def generate_launch_description():
    default_params_file = os.path.join(get_package_share_directory(PACKAGE), 'config', 'cpi2.yaml')
    return LaunchDescription(
        [
            *(
                DeclareLaunchArgument(name, default_value=default, description=description)
                for name, default, description in launch_arguments(default_params_file)
            ),
            OpaqueFunction(function=graph),
        ]
    )
