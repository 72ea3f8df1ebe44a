"""``cpi2 inspect`` / ``cpi2 replay`` on real epoch bags written by the node graph.

One learning run through the three nodes (simulator, impedance controller, learner, as
separate processes on a private ROS domain) writes two epoch bags; the tests inspect them,
re-check their costs with the core, truncate one, and replay one into a subscriber process.
Over 500 lines: both commands' tests share the one expensive graph run that writes the bags.
"""

import json
import os
import select
import shutil
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from graph_util import STALL_S, communicate

from cpi2_ros.bags import bag_summary, read_messages, read_raw
from cpi2_ros.ros.inspect_bag import AGREE_RTOL, inspect_bag
from cpi2_ros.ros.inspect_format import format_report
from cpi2_ros.ros.replay import replay_bag
from msg_helpers.raw import state_decoder

pytestmark = pytest.mark.graph  # the bags come from a graph run; replays start a node
N_STEPS = 250  # default via-points settings: 0.5 s at dt 0.002
ROLLOUTS = 15  # 10 in epoch 0, then 5 new ones (5 reused) in epoch 1
SEED = 3
WORKER_TOPICS = {
    '/state': 'std_msgs/msg/Float64MultiArray',
    '/command': 'geometry_msgs/msg/AccelStamped',
    '/stiffness': 'std_msgs/msg/Float64MultiArray',
    '/desired': 'geometry_msgs/msg/PointStamped',
    '/policy': 'std_msgs/msg/Float64MultiArray',
    '/rollout/start': 'std_msgs/msg/UInt64MultiArray',
    '/rollout/done': 'std_msgs/msg/Float64MultiArray',
    '/clock': 'rosgraph_msgs/msg/Clock',
}
LEARNING_TOPICS = {
    '/learning/noiseless_cost': 'std_msgs/msg/Float64',
    '/learning/policy': 'std_msgs/msg/Float64MultiArray',
    '/learning/costs': 'std_msgs/msg/Float64MultiArray',
}


def _ros_env():
    try:  # the session-wide allocator of the graph tests, so that no two tests share a domain
        from graph_util import fresh_domain_id

        domain = fresh_domain_id()
    except ImportError:  # pragma: no cover - run from elsewhere
        domain = 150 + os.getpid() % 50
    env = dict(os.environ)
    env['ROS_DOMAIN_ID'] = str(domain)
    env['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    env.pop('ROS_STATIC_PEERS', None)
    env['PYTHONUNBUFFERED'] = '1'
    return env


def _node_cmd(name):
    exe = Path(sys.executable).parent / name
    if exe.exists():
        return [str(exe)]
    found = shutil.which(name)
    return [found] if found else [sys.executable, '-m', f'cpi2_ros.ros.{name}']


def _stop(proc):
    if proc is None or proc.poll() is not None:
        return
    proc.send_signal(signal.SIGINT)
    try:
        proc.wait(timeout=5)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(timeout=5)


@pytest.fixture(scope='module')
def ros_env(monkeypatch_module):
    env = _ros_env()
    for key in ('ROS_DOMAIN_ID', 'ROS_AUTOMATIC_DISCOVERY_RANGE'):
        monkeypatch_module.setenv(key, env[key])  # the in-process replay uses the same domain
    monkeypatch_module.delenv('ROS_STATIC_PEERS', raising=False)
    return env


@pytest.fixture(scope='module')
def monkeypatch_module():
    mp = pytest.MonkeyPatch()
    yield mp
    mp.undo()


EVERYTHING = "record:=['state','command','clock','stiffness','desired']"


def _graph_run(tmp_path_factory, ros_env, rollouts: int, *learner_params: str) -> Path:
    """Start a simulator, a controller and a learner_node by hand (as a ROS user would).

    Workers whose per-step topics the learner records publish them reliably (step_reliability).
    """
    out = tmp_path_factory.mktemp('graph_run')
    logs = out.parent / f'{out.name}_logs'
    logs.mkdir()
    procs = []
    offer = ['--ros-args', '-p', 'step_reliability:=reliable'] if learner_params else []
    try:
        for name in ('simulator_node', 'impedance_controller_node'):
            with open(logs / f'{name}.log', 'w') as log:
                procs.append(
                    subprocess.Popen(
                        _node_cmd(name) + offer,
                        env=ros_env,
                        stdout=log,
                        stderr=subprocess.STDOUT,
                        cwd=out,
                    )
                )
        cmd = _node_cmd('learner_node') + [
            '--ros-args',
            '-p',
            f'rollouts:={rollouts}',
            '-p',
            f'seed:={SEED}',
            '-p',
            f'out_dir:={out}',
            '-p',
            'write_figures:=false',
            '-p',
            'rollout_timeout:=5.0',
            *[a for p in learner_params for a in ('-p', p)],
        ]
        learner = subprocess.Popen(
            cmd, env=ros_env, cwd=out, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True
        )
        try:
            stdout = communicate(learner)  # as long as it makes progress
            failure = (
                None
                if learner.returncode == 0
                else f'learner exited with {learner.returncode}:\n{stdout}'
            )
        except AssertionError as exc:
            failure = f'learner stalled: {exc}'
    finally:
        for p in procs:
            _stop(p)
    if failure:
        node_logs = ''.join(
            f'--- {f.name}\n{f.read_text()[-2000:]}' for f in sorted(logs.glob('*.log'))
        )
        pytest.fail(f'{failure}\n{node_logs}')
    assert (out / 'results.json').exists()
    return out


@pytest.fixture(scope='module')
def run_dir(tmp_path_factory, ros_env):
    """Return a run that records every per-step topic."""
    return _graph_run(tmp_path_factory, ros_env, ROLLOUTS, EVERYTHING)


@pytest.fixture(scope='module')
def default_bag(tmp_path_factory, ros_env):
    """Return the epoch bag of a 10-rollout run recording the reports only (no per-step topics)."""
    out = _graph_run(tmp_path_factory, ros_env, 10, "record:=['rollout']")
    return out / 'bags' / 'epoch_0000.mcap'


@pytest.fixture(scope='module')
def steps_bag(tmp_path_factory, ros_env):
    """Return the epoch bag of a 10-rollout run with the default recording (steps rebuilt)."""
    out = _graph_run(tmp_path_factory, ros_env, 10)
    return out / 'bags' / 'epoch_0000.mcap'


@pytest.fixture(scope='module')
def bags(run_dir):
    found = sorted((run_dir / 'bags').glob('epoch_*.mcap'))
    assert [p.name for p in found] == ['epoch_0000.mcap', 'epoch_0001.mcap']
    return found


@pytest.fixture(scope='module')
def reports(bags):
    return [inspect_bag(p) for p in bags]


def test_inspect_topics_counts_and_metadata(reports):
    used = [10, 15]
    for e, r in enumerate(reports):
        assert r['complete'] and r['status'] == 'COMPLETE', r['reason']
        types = {t['name']: t['type'] for t in r['topics']}
        assert types == {**WORKER_TOPICS, **LEARNING_TOPICS}
        counts = {t['name']: t['count'] for t in r['topics']}
        ep = r['epoch']
        assert (ep['epoch'], ep['algorithm'], ep['task'], ep['seed'], ep['rollouts_used']) == (
            e,
            'cpi2',
            'via-points',
            SEED,
            used[e],
        )
        n_explo = len(ep['rollout_costs'])
        assert n_explo == used[e] - (used[e - 1] if e else 0)
        n = n_explo + 1  # the bag also holds the epoch's noiseless evaluation rollout
        for topic in ('/state', '/command', '/stiffness', '/desired'):
            assert counts[topic] == n * N_STEPS, topic
        for topic in ('/policy', '/rollout/start', '/rollout/done'):
            assert counts[topic] == n, topic
        # one clock per step at least; a re-run rollout leaves its first attempt's clocks in the
        # bag
        assert counts['/clock'] >= n * N_STEPS
        assert all(counts[t] == 1 for t in LEARNING_TOPICS)
        assert r['message_count'] == sum(counts.values())
        assert r['start_time_ns'] is not None and r['end_time_ns'] > r['start_time_ns']
        qos = {t['name']: t['qos'] for t in r['topics']}
        assert qos['/policy']['durability'] == 'transient_local'
        assert (
            qos['/state']['durability'] == 'volatile'
            and qos['/state']['reliability'] == 'reliable'
        )
        assert r['counts_check']['rollouts'] == n
        assert all(v['ok'] for v in r['counts_check']['topics'].values())
        assert r['problems'] == []
    # Sim time never goes back on one worker: each rollout's states are one dt apart, and no two
    # rollouts of the run overlap.  An epoch's noiseless evaluation runs behind the next epoch's
    # exploration rollouts (no update needs its cost), so rollout ids follow sim time and epoch 0's
    # evaluation comes between epoch 1's exploration rollouts and its evaluation.
    unpack = state_decoder().unpack
    spans, ids = [], []
    for r in reports:
        by_rollout: dict[int, list[int]] = {}
        for topic, _, t, data in read_raw(r['path']):
            if topic == '/state':
                by_rollout.setdefault(int(unpack(data)[0]), []).append(t)
        for rid, ts in by_rollout.items():
            assert len(ts) == N_STEPS and all(b - a == 2_000_000 for a, b in zip(ts, ts[1:])), rid
            spans.append((ts[0], ts[-1], rid))
        ids.append(sorted(by_rollout))
    spans.sort()
    assert all(a[1] < b[0] for a, b in zip(spans, spans[1:])), spans
    assert [rid for _, _, rid in spans] == sorted(rid for _, _, rid in spans)
    explore0, eval0, explore1, eval1 = ids[0][:-1], ids[0][-1], ids[1][:-1], ids[1][-1]
    assert max(explore0) < min(explore1) and max(explore1) < eval0 < eval1


def test_reevaluated_noiseless_cost_agrees(reports, run_dir):
    results = json.loads((run_dir / 'results.json').read_text())
    costs = results['algorithms']['cpi2']['noiseless_cost'][0]
    for e, r in enumerate(reports):
        assert r['settings_source'] == str((run_dir / 'results.json').resolve())
        assert r['policy']['kind'] == 'cdmp' and r['policy']['dim'] == 50
        assert r['policy']['structure']['n_steps'] == N_STEPS
        ev = r['reevaluation']
        assert (
            ev['recorded']
            == r['recorded_noiseless_cost']
            == r['epoch']['noiseless_cost']
            == costs[e]
        )
        assert ev['rel_diff'] <= AGREE_RTOL and ev['agrees'] is True
        assert ev['success'] == r['epoch']['task_achieved']
        # the evaluation rollout rebuilt from its messages scores the same
        assert r['evaluation_rollout']['agrees']


def test_recomputed_rollout_costs_match(reports):
    for r in reports:
        rc = r['rollout_costs']
        n_explo = len(r['epoch']['rollout_costs'])
        assert rc['recorded'] == r['epoch']['rollout_costs']
        assert rc['all_match'] and rc['matched'] == n_explo == len(rc['recomputed'])
        assert rc['max_rel_diff'] <= AGREE_RTOL
        roles = [row['role'] for row in r['rollouts']]
        assert roles.count('evaluation') == 1 and roles.count('exploration') == n_explo
        assert all(row['steps'] == N_STEPS and row['error'] is None for row in r['rollouts'])


def test_format_report(reports):
    text = format_report(reports[0])
    for part in (
        'COMPLETE',
        '/state',
        'cdmp',
        'AGREES',
        'ALL MATCH',
        'problems:  none',
        'epoch 0, algorithm cpi2, task via-points, seed 3, rollouts_used 10',
    ):
        assert part in text, part
    assert 'INCOMPLETE' not in text


def test_truncated_bag_is_reported_incomplete(bags, reports, tmp_path):
    data = bags[0].read_bytes()
    cut = tmp_path / 'bags' / 'epoch_0000.mcap.partial'
    cut.parent.mkdir()
    cut.write_bytes(data[: int(len(data) * 0.6)])
    r = inspect_bag(cut)
    assert not r['complete'] and r['status'] == 'INCOMPLETE'
    assert r['problems'] and 'INCOMPLETE' in r['problems'][0]
    full = {t['name']: t['count'] for t in reports[0]['topics']}
    counts = {t['name']: t['count'] for t in r['topics']}
    assert 0 < r['message_count'] < reports[0]['message_count']
    # the writer flushes whole rollouts: what is recovered is whole rollouts
    assert 0 < counts['/state'] < full['/state'] and counts['/state'] % N_STEPS == 0
    assert counts['/learning/policy'] == 0 and r['reevaluation'] is None
    assert r['settings_source'].startswith('defaults')
    # every recovered rollout is rebuilt and scores what the learner recorded for it
    costs = [row['cost'] for row in r['rollouts']]
    k = counts['/state'] // N_STEPS
    assert len(costs) == k and None not in costs
    assert costs == reports[0]['rollout_costs']['recorded'][:k]
    text = format_report(r)
    assert 'INCOMPLETE' in text and 'not recorded' in text


@pytest.mark.parametrize('content', [b'', b'not an mcap file' * 100, None])
def test_foreign_or_missing_file_does_not_raise(tmp_path, content):
    path = tmp_path / 'x.mcap'
    if content is not None:
        path.write_bytes(content)
    r = inspect_bag(path)
    assert not r['complete'] and r['problems']
    assert r['reevaluation'] is None and r['rollouts'] == []
    assert 'INCOMPLETE' in format_report(r)


SUBSCRIBER = textwrap.dedent('''
    import faulthandler, importlib, json, sys, time
    # give up after this long without a message (deadlines move with progress)
    stall = float(sys.argv[2])
    # a hang shows where, in the test's message
    faulthandler.dump_traceback_later(stall + 20, exit=True)
    import rclpy
    from rclpy.node import Node
    from rclpy.parameter import Parameter
    from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
    from rclpy.serialization import deserialize_message

    spec = json.loads(sys.argv[1])  # {topic: [type, expected count, volatile?]}
    rclpy.init()
    node = Node(
        'replay_listener',
        parameter_overrides=[Parameter('use_sim_time', Parameter.Type.BOOL, True)],
    )
    counts = {t: 0 for t in spec}
    first = {}
    qos = QoSProfile(
        history=HistoryPolicy.KEEP_ALL, depth=10, reliability=ReliabilityPolicy.RELIABLE
    )

    def cls(name):
        pkg, ns, n = name.split('/')
        return getattr(importlib.import_module(pkg + '.' + ns), n)

    for topic, (typ, _, _) in spec.items():
        def cb(data, topic=topic):
            counts[topic] += 1
            first.setdefault(topic, data)
        node.create_subscription(cls(typ), topic, cb, qos, raw=True)
    print('ready', flush=True)
    t0 = last = time.monotonic()
    seen = -1
    durability = {}
    asked = 0.0
    while time.monotonic() - last < stall:
        rclpy.spin_once(node, timeout_sec=0.05)
        total = sum(counts.values())
        # while the replay node is alive: the QoS it offers. Each endpoint is discovered on its
        # own, so data on one topic does not mean the graph cache knows the other's publisher yet.
        if total and len(durability) < 2 and time.monotonic() - asked > 0.1:
            asked = time.monotonic()
            for t in ('/learning/policy', '/state'):
                for p in node.get_publishers_info_by_topic(t):
                    if p.node_name == 'cpi2_replay':
                        durability[t] = p.qos_profile.durability.name.lower()
        if total != seen:
            seen, last = total, time.monotonic()
            faulthandler.cancel_dump_traceback_later()
            faulthandler.dump_traceback_later(stall + 20, exit=True)
        done = all(counts[t] >= n for t, (_, n, volatile) in spec.items() if volatile)
        if done and time.monotonic() - last > 0.5:
            break
    for _ in range(20):  # let the time source take the last /clock
        rclpy.spin_once(node, timeout_sec=0.01)
    # Leave only after the replay node has: Fast DDS 3.2 can deadlock a participant's destruction
    # (rmw destroy_participant in set_listener) against a discovery callback for a peer leaving
    # at that moment (seen here once in about 40 runs: the replay hung in destroy_node).
    end = time.monotonic() + 8
    while time.monotonic() < end and 'cpi2_replay' in node.get_node_names():
        rclpy.spin_once(node, timeout_sec=0.05)
    state = None
    if '/state' in first:
        state = list(deserialize_message(first['/state'], cls(spec['/state'][0])).data)
    report = {
        'counts': counts,
        'first_state': state,
        'sim_now_ns': node.get_clock().now().nanoseconds,
        'durability': durability,
    }
    print(json.dumps(report), flush=True)
    node.destroy_node()
    rclpy.shutdown()
''')


def _readline(proc, timeout):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        r, _, _ = select.select([proc.stdout], [], [], max(0.0, end - time.monotonic()))
        if r:
            return proc.stdout.readline()
        if proc.poll() is not None:
            break
    return ''


def _replay_into_subscriber(bag, spec: dict, env: dict) -> tuple[int, str, str]:
    """Replay ``bag`` at rate 50 into a SUBSCRIBER process expecting ``spec``.

    The replay's status and the subscriber's output and errors.
    """
    sub = subprocess.Popen(
        [sys.executable, '-c', SUBSCRIBER, json.dumps(spec), str(STALL_S)],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        assert _readline(sub, STALL_S).strip() == 'ready', (
            sub.stderr.read() if sub.poll() is not None else ''
        )
        code = replay_bag(bag, rate=50, delay=10)
        out, err = sub.communicate(timeout=2 * STALL_S)
    finally:
        _stop(sub)
    return code, out, err


@pytest.fixture
def quiet_domain(ros_env, monkeypatch):
    """Return a domain of its own (for this process's replay, too).

    The graph run's endpoints in the module's domain could still be known when a publisher counts
    its subscribers.
    """
    env = _ros_env()
    monkeypatch.setenv('ROS_DOMAIN_ID', env['ROS_DOMAIN_ID'])
    return env


def test_replay_into_a_subscriber(bags, quiet_domain, capsys):
    ros_env = quiet_domain
    bag = bags[1]
    summary = bag_summary(bag)
    spec = {
        t: [typ, summary['counts'][t], 'transient_local' not in summary['qos'][t]]
        for t, typ in summary['types'].items()
    }
    code, out, err = _replay_into_subscriber(bag, spec, ros_env)
    assert code == 0
    assert out.strip(), err
    line = capsys.readouterr().out.strip().splitlines()[-1]
    assert line.startswith(
        f"replayed {summary['message_count']} of {summary['message_count']} messages on 11 topics"
    )
    got = json.loads(out.strip().splitlines()[-1])
    # every volatile topic arrives complete (keep-all publishers: a slow subscriber slows the
    # replay)
    for t, (_, n, volatile) in spec.items():
        if volatile:
            assert got['counts'][t] == n, (t, got['counts'][t], n, err)
        else:
            assert got['counts'][t] >= 1, t  # latched depth 1, as recorded
    assert got['counts']['/state'] == summary['counts']['/state'] == 6 * N_STEPS
    first = next(m for topic, _, _, m in read_messages(bag, decoder='rclpy') if topic == '/state')
    assert got['first_state'] == list(first.data)
    # the replayed /clock drove the subscriber's sim time
    clocks = [
        m.clock.sec * 10**9 + m.clock.nanosec
        for topic, _, _, m in read_messages(bag, decoder='rclpy')
        if topic == '/clock'
    ]
    # rclpy's time source takes /clock best effort, depth 1: under the replay's burst at rate 50
    # it may lose any share of the clocks (seen: all after the first rollout, on a loaded machine),
    # so it must have moved to a replayed time past the first, not to a particular one
    assert got['sim_now_ns'] in set(clocks) and got['sim_now_ns'] > min(clocks)
    assert got['durability'] == {'/learning/policy': 'transient_local', '/state': 'volatile'}


def test_foreign_and_corrupt_bags_do_not_raise(bags, tmp_path):
    from rclpy.serialization import serialize_message
    from std_msgs.msg import Float64MultiArray, String

    from cpi2_ros.bags import EpochBagWriter

    path = tmp_path / 'foreign.mcap'
    with EpochBagWriter(
        path
    ) as w:  # no epoch metadata, a /state of another type, a garbled policy
        w.add_topic('/state', 'std_msgs/msg/String')
        w.add_topic('/robot/policy', 'std_msgs/msg/Float64MultiArray')
        w.add_topic('/learning/policy', 'std_msgs/msg/Float64MultiArray')
        w.write('/state', serialize_message(String(data='hello')), 1)
        w.write('/robot/policy', serialize_message(Float64MultiArray(data=[1.0, 2.0])), 2)
        w.write('/learning/policy', b'\x00\x01\x00\x00garbage', 3)
    r = inspect_bag(path)
    assert r['complete'] and r['message_count'] == 3
    assert any('type std_msgs/msg/String' in p for p in r['problems'])
    assert any('undecodable' in p for p in r['problems'])
    assert r['reevaluation'] is None
    format_report(r)
    # a flipped byte in the middle of a real bag: that chunk fails its CRC, the rest is read
    data = bytearray(bags[1].read_bytes())
    data[len(data) // 2] ^= 0xFF
    bad = tmp_path / 'flipped.mcap'
    bad.write_bytes(bytes(data))
    r = inspect_bag(bad)
    assert not r['complete'] and r['problems']
    format_report(r)


def test_default_bag_is_inspected_from_its_reports_and_policies(default_bag):
    """Check that inspect rebuilds rollouts from reports and reproduces every recorded cost.

    With no per-step topic recorded, inspect takes each rollout's states and commands from its
    rollout/done report, and K_t and x_d from its policy message.
    """
    r = inspect_bag(default_bag)
    assert r['complete'] and r['problems'] == [], r['problems']
    counts = {t['name']: t['count'] for t in r['topics']}
    assert not {'/state', '/command', '/stiffness', '/desired', '/clock'} & set(counts)
    assert counts['/rollout/done'] == counts['/policy'] == 11
    assert [row['steps'] for row in r['rollouts']] == [N_STEPS] * 11
    assert all(v['ok'] for v in r['counts_check']['topics'].values())
    assert r['reevaluation']['agrees'] and r['evaluation_rollout']['agrees']
    rc = r['rollout_costs']
    assert rc['all_match'] and rc['matched'] == 10 and rc['max_rel_diff'] <= AGREE_RTOL


@pytest.mark.slow
def test_replay_of_a_default_bag_publishes_the_reported_steps_and_clock(
    default_bag, ros_env, capsys
):
    """No per-step topic recorded.

    The replay publishes each report's states and commands on state and command at their sim times,
    and a /clock at each new time, as the graph did.
    """
    from rclpy.serialization import deserialize_message
    from std_msgs.msg import Float64MultiArray

    from msg_helpers import parse_done

    log_times, reports = set(), []
    for topic, _, t, data in read_raw(default_bag):
        log_times.add(t)
        if topic == '/rollout/done':
            reports.append(parse_done(deserialize_message(bytes(data), Float64MultiArray)))
    step_times = {int(round(t * 1e9)) for *_, rows in reports for t in rows[:, 0].tolist()}
    stamps = sorted(log_times | step_times)
    n_steps = sum(len(rows) for *_, rows in reports)
    assert n_steps == 11 * N_STEPS
    spec = {
        '/clock': ['rosgraph_msgs/msg/Clock', len(stamps), True],
        '/state': ['std_msgs/msg/Float64MultiArray', n_steps, True],
        '/command': ['geometry_msgs/msg/AccelStamped', n_steps, True],
    }
    code, out, err = _replay_into_subscriber(default_bag, spec, ros_env)
    assert code == 0
    line = capsys.readouterr().out.strip().splitlines()[-1]
    assert f'with {2 * n_steps} state/command messages from the rollout/done reports' in line, line
    assert f'with {len(stamps)} /clock messages made from the log times' in line, line
    got = json.loads(out.strip().splitlines()[-1])
    assert got['counts'] == {'/clock': len(stamps), '/state': n_steps, '/command': n_steps}, err
    rid, _, _, rows = reports[0]
    assert got['first_state'] == [rid, 0, *rows[0, :5].tolist()]
    assert got['sim_now_ns'] in set(stamps) and got['sim_now_ns'] > stamps[len(stamps) // 2]


def test_replay_without_steps_publishes_only_the_bag(default_bag, ros_env, capsys):
    """``steps=False`` (``cpi2 replay --no-steps``): the bag's messages and a /clock per time."""
    n = bag_summary(default_bag)['message_count']
    times = {t for _, _, t, _ in read_raw(default_bag)}
    assert replay_bag(default_bag, rate=0, delay=0, ack_timeout=0, steps=False) == 0
    line = capsys.readouterr().out.strip().splitlines()[-1]
    assert f'replayed {n + len(times)} of {n + len(times)} messages' in line, line
    assert 'state/command' not in line and f'with {len(times)} /clock messages' in line, line


HUNG_SHUTDOWN = textwrap.dedent('''
    import sys, time
    import rclpy.node
    from cpi2_ros.ros.replay import replay_bag

    rclpy.node.Node.destroy_node = lambda self: time.sleep(120)  # as in the Fast DDS deadlock
    sys.exit(replay_bag(sys.argv[1], rate=0, delay=0.2, exit_watchdog_s=1.0))
''')


def test_replay_ends_with_its_status_when_the_ros_shutdown_hangs(bags, quiet_domain):
    """``cpi2 replay`` must not hang at exit when rmw's participant destruction does."""
    t0 = time.monotonic()
    p = subprocess.run(
        [sys.executable, '-c', HUNG_SHUTDOWN, str(bags[0])],
        env=quiet_domain,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert p.returncode == 0, p.stderr[-2000:]
    n = bag_summary(bags[0])['message_count']
    assert (
        'did not finish within 1 s' in p.stderr
        and f'{n} of {n} messages were published' in p.stderr
    ), p.stderr
    assert time.monotonic() - t0 < 40  # not the 120 s of the hung destroy_node


def test_default_bag_holds_every_step_rebuilt_from_the_reports(steps_bag):
    """Check the default bag's per-step topics: one message per step, equal to the reports.

    States and commands carry the report's numbers; stiffness and desired positions are the
    policy's K_t and x_d, which inspect checks every command against.
    """
    import numpy as np
    from rosbags.highlevel import AnyReader

    r = inspect_bag(steps_bag)
    assert r['complete'] and r['problems'] == [], r['problems']
    counts = {t['name']: t['count'] for t in r['topics']}
    assert counts['/rollout/done'] == 11
    for topic in ('/state', '/command', '/stiffness', '/desired'):
        assert counts[topic] == 11 * N_STEPS, (topic, counts)
    assert all(v['ok'] for v in r['counts_check']['topics'].values())
    assert r['rollout_costs']['all_match'] and r['reevaluation']['agrees']
    from msg_helpers import DoneDecoder

    reports, states, commands = {}, {}, {}
    with AnyReader([steps_bag]) as reader:
        for con, _t, raw in reader.messages():
            if con.topic == '/rollout/done':
                rid, _status, _final, rows = DoneDecoder(N_STEPS).decode(raw)
                reports[rid] = rows
            elif con.topic == '/state':
                d = reader.deserialize(raw, con.msgtype).data
                states.setdefault(int(d[0]), []).append(d)
            elif con.topic == '/command':
                m = reader.deserialize(raw, con.msgtype)
                commands.setdefault(
                    m.header.stamp.sec * 10**9 + m.header.stamp.nanosec, []
                ).append([m.accel.linear.x, m.accel.linear.y])
    assert set(states) == set(reports)
    for rid, rows in reports.items():
        got = np.array(states[rid])
        np.testing.assert_array_equal(got[:, 1], np.arange(N_STEPS))
        np.testing.assert_array_equal(got[:, 2:], rows[:, :5])
        stamps = np.rint(rows[:, 0] * 1e9).astype(np.int64)
        np.testing.assert_array_equal([commands[int(t)][0] for t in stamps], rows[:, 5:7])
