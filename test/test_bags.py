"""Tests for cpi2_ros.bags: rosbag2-compatible per-epoch MCAP bags.

Over 500 lines: the writer, the reader, crash recovery and the rosbag2 interoperability of
one file format, which share their bag fixtures.
"""

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import msg_helpers as mh
from cpi2_ros.bags import EpochBagWriter, bag_summary, format_qos_profiles, read_messages, read_raw

from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from rclpy.serialization import serialize_message
from std_msgs.msg import Float64MultiArray

REPO = Path(__file__).resolve().parents[1]
TOPICS = {
    '/state': 'std_msgs/msg/Float64MultiArray',
    '/command': 'geometry_msgs/msg/AccelStamped',
    '/stiffness': 'std_msgs/msg/Float64MultiArray',
    '/desired': 'geometry_msgs/msg/PointStamped',
    '/clock': 'rosgraph_msgs/msg/Clock',
}
DT_NS = 4_000_000

RELIABLE_YAML = """\
- history: keep_last
  depth: 10
  reliability: reliable
  durability: volatile
  deadline:
    sec: 9223372036
    nsec: 854775807
  lifespan:
    sec: 9223372036
    nsec: 854775807
  liveliness: automatic
  liveliness_lease_duration:
    sec: 9223372036
    nsec: 854775807
  avoid_ros_namespace_conventions: false"""


def rollout_steps(n_steps=250, seed=0, rollout_id=0, t0_ns=0):
    """Random-walk data for one rollout: (t_ns, x, v, a, K, p) per step."""
    rng = np.random.default_rng(seed)
    x = np.zeros(2)
    v = np.zeros(2)
    K = np.diag([300.0, 200.0])
    for i in range(n_steps):
        a = rng.normal(0, 1, 2)
        v = v + 0.004 * a
        x = x + 0.004 * v
        K = K + rng.normal(0, 0.5, (2, 2))
        K = 0.5 * (K + K.T)
        yield t0_ns + i * DT_NS, rollout_id, i, x.copy(), v.copy(), a, K.copy(), x + 0.01


def write_epoch(writer, n_steps=250, topics=TOPICS, seed=0, rollout_id=0, t0_ns=0):
    """Write a rollout through the fill_* helpers; return what was written."""
    for topic, type_name in topics.items():
        writer.add_topic(topic, type_name, qos='best_effort' if topic == '/clock' else 'reliable')
    state, cmd, stiff, clock, desired = (
        mh.make_state_msg(),
        mh.make_command_msg(),
        mh.make_stiffness_msg(),
        mh.make_clock_msg(),
        mh.make_point_msg(),
    )
    written = []
    for t, rid, i, x, v, a, K, p in rollout_steps(n_steps, seed, rollout_id, t0_ns):
        msgs = {
            '/clock': mh.fill_clock(clock, t),
            '/state': mh.fill_state(state, rid, i, t * 1e-9, x, v),
            '/command': mh.fill_command(cmd, t, a),
            '/stiffness': mh.fill_stiffness(stiff, K),
            '/desired': mh.fill_point(desired, t, p),
        }
        for topic, msg in msgs.items():
            if topic in topics:
                data = serialize_message(msg)
                writer.write(topic, data, t)
                written.append(
                    (topic, t, data, {'x': x, 'v': v, 'a': a, 'K': K, 'p': p, 'rid': rid, 'i': i})
                )
    return written


@pytest.fixture
def bag(tmp_path):
    path = tmp_path / 'bags' / 'epoch_0001.mcap'
    meta = {'epoch': 1, 'algorithm': 'cpi2', 'seed': 7, 'noiseless_cost': 3.5e3}
    with EpochBagWriter(path, meta) as w:
        written = write_epoch(w)
    return path, written, meta


def numbers_of(topic, m):
    """Extract comparable numbers from a decoded message (any decoder)."""
    if topic == '/clock':
        return [m.clock.sec * 10**9 + m.clock.nanosec]
    if topic in ('/state', '/stiffness'):
        return [float(v) for v in m.data]
    if topic == '/command':
        return [
            m.header.stamp.sec * 10**9 + m.header.stamp.nanosec,
            m.accel.linear.x,
            m.accel.linear.y,
            m.accel.linear.z,
        ]
    return [m.header.stamp.sec * 10**9 + m.header.stamp.nanosec, m.point.x, m.point.y]


def expected_numbers(topic, t, info):
    if topic == '/clock':
        return [t]
    if topic == '/state':
        return [info['rid'], info['i'], t * 1e-9, *info['x'], *info['v']]
    if topic == '/stiffness':
        return list(info['K'].ravel())
    if topic == '/command':
        return [t, *info['a'], 0.0]
    return [t, *info['p']]


# ------------------------------------------------------------ round trips


def test_decoded_with_mcap_ros2_matches_written(bag):
    path, written, _ = bag
    got = list(read_messages(path))
    assert len(got) == len(written) == 5 * 250
    for (topic, type_name, t, m), (wtopic, wt, _, info) in zip(got, written):
        assert (topic, t) == (wtopic, wt)
        assert type_name == TOPICS[topic]
        assert numbers_of(topic, m) == expected_numbers(topic, t, info)


def test_decoded_with_rclpy_matches_written(bag):
    path, written, _ = bag
    got = list(read_messages(path, decoder='rclpy'))
    assert len(got) == len(written)
    for (topic, _, t, m), (_, _, _, info) in zip(got, written):
        assert type(m).__name__ == TOPICS[topic].rsplit('/', 1)[1]
        assert numbers_of(topic, m) == expected_numbers(topic, t, info)
    states = [m for topic, _, _, m in got if topic == '/state']
    assert mh.parse_state(states[10])[1] == 10


def test_raw_bytes_are_preserved(bag):
    path, written, _ = bag
    raw = list(read_raw(path))
    assert [(topic, t, data) for topic, _, t, data in raw] == [
        (topic, t, data) for topic, t, data, _ in written
    ]


def test_mcap_seeking_reader_with_ros2_decoder(bag):
    """The stock mcap reader decodes every message (a linear read: the bag has no chunk index)."""
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    path, written, _ = bag
    with open(path, 'rb') as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        got = [
            (ch.topic, m.log_time, numbers_of(ch.topic, d))
            for _, ch, m, d in reader.iter_decoded_messages(log_time_order=True)
        ]
    want = [(topic, t, expected_numbers(topic, t, info)) for topic, t, _, info in written]
    assert sorted(got, key=lambda x: (x[1], x[0])) == sorted(want, key=lambda x: (x[1], x[0]))


def test_rosbags_reader_opens_the_mcap_file_directly(bag):
    from rosbags.rosbag2 import Reader
    from rosbags.interfaces import QosReliability

    path, written, _ = bag
    with Reader(path) as reader:  # a single .mcap path, no metadata.yaml needed
        assert reader.message_count == len(written)
        assert {c.topic: c.msgtype for c in reader.connections} == TOPICS
        qos = {c.topic: c.ext.offered_qos_profiles for c in reader.connections}
        assert qos['/state'][0].reliability == QosReliability.RELIABLE
        assert qos['/clock'][0].reliability == QosReliability.BEST_EFFORT
        assert qos['/state'][0].depth == 10
        assert reader.start_time == 0
        assert reader.end_time == 249 * DT_NS + 1
        raw = [(c.topic, t, bytes(d)) for c, t, d in reader.messages()]
    assert raw == [(topic, t, data) for topic, t, data, _ in written]


def test_rosbags_anyreader_decodes_with_embedded_schemas(bag):
    from rosbags.highlevel import AnyReader

    path, written, _ = bag
    with AnyReader([path]) as reader:  # types come from the bag's ros2msg schemas
        got = [
            (c.topic, t, numbers_of(c.topic, reader.deserialize(d, c.msgtype)))
            for c, t, d in reader.messages()
        ]
    assert got == [(topic, t, expected_numbers(topic, t, info)) for topic, t, _, info in written]


# ------------------------------------------------------------ file format


def test_rosbag2_file_format(bag):
    from mcap.reader import make_reader

    path, _, meta = bag
    with open(path, 'rb') as f:
        reader = make_reader(f)
        header = reader.get_header()
        summary = reader.get_summary()
        metadata = {m.name: m.metadata for m in reader.iter_metadata()}
    assert header.profile == 'ros2'
    assert header.library.startswith('cpi2_ros/')
    schemas = {s.name: s for s in summary.schemas.values()}
    assert set(schemas) == set(TOPICS.values())  # one schema per type, shared by topics
    for name, schema in schemas.items():
        assert schema.encoding == 'ros2msg'
        assert schema.data.decode() == mh.schema_text(name)
    for channel in summary.channels.values():
        assert channel.message_encoding == 'cdr'
        assert summary.schemas[channel.schema_id].name == TOPICS[channel.topic]
        assert channel.metadata['topic_type_hash'] == mh.type_hash(TOPICS[channel.topic])
        want = (
            RELIABLE_YAML
            if channel.topic != '/clock'
            else RELIABLE_YAML.replace('reliability: reliable', 'reliability: best_effort')
        )
        assert channel.metadata['offered_qos_profiles'] == want
    # zstd chunks, without chunk or message indexes; the statistics count per channel
    assert summary.chunk_indexes == []
    assert bag_summary(path)['chunk_compression'] == ['zstd']
    assert bag_summary(path)['indexes'] == {'message': 0, 'chunk': 0}
    assert summary.statistics.message_count == 1250
    assert sorted(summary.statistics.channel_message_counts.values()) == [250] * 5
    assert {m.name for m in summary.metadata_indexes} >= {'rosbag2', 'cpi2_epoch', 'cpi2_status'}
    # metadata records
    assert metadata['cpi2_epoch'] == {k: str(v) for k, v in meta.items()}
    assert metadata['cpi2_status']['complete'] == 'true'
    assert metadata['cpi2_status']['indexed'] == 'false'
    rb = yaml.safe_load(metadata['rosbag2']['serialized_metadata'])
    assert rb['version'] == 9
    assert rb['storage_identifier'] == 'mcap'
    assert rb['message_count'] == 1250
    assert rb['relative_file_paths'] == ['epoch_0001.mcap']
    assert rb['custom_data'] == {k: str(v) for k, v in meta.items()}
    assert rb['duration']['nanoseconds'] == 249 * DT_NS
    topics = {t['topic_metadata']['name']: t for t in rb['topics_with_message_count']}
    assert set(topics) == set(TOPICS)
    assert all(t['message_count'] == 250 for t in topics.values())
    assert topics['/state']['topic_metadata']['offered_qos_profiles'] == yaml.safe_load(
        RELIABLE_YAML
    )
    assert rb['files'][0]['message_count'] == 1250


def test_bag_summary_of_complete_bag(bag):
    path, _, meta = bag
    s = bag_summary(path)
    assert s['complete'] is True and s['reason'] is None and s['errors'] == []
    assert s['topics'] == sorted(TOPICS)
    assert s['types'] == dict(sorted(TOPICS.items()))
    assert s['counts'] == {t: 250 for t in TOPICS}
    assert s['message_count'] == 1250
    assert (s['start_time_ns'], s['end_time_ns']) == (0, 249 * DT_NS)
    assert s['chunk_compression'] == ['zstd'] and s['chunk_count'] >= 1
    assert s['metadata']['cpi2_epoch']['algorithm'] == 'cpi2'
    assert s['profile'] == 'ros2'
    assert s['size_bytes'] == path.stat().st_size


def test_metadata_values_are_strings_and_updates_merge(tmp_path):
    path = tmp_path / 'epoch_0002.mcap'
    with EpochBagWriter(path, {'policy': np.arange(3.0), 'note': 'x'}) as w:
        w.add_topic('/clock', 'rosgraph_msgs/msg/Clock')
        w.write_message('/clock', mh.fill_clock(mh.make_clock_msg(), 5), 5)
        w.update_metadata({'noiseless_cost': 12.5})
        w.add_metadata('learner', {'sigma': [1, 2]})
    md = bag_summary(path)['metadata']
    assert md['cpi2_epoch'] == {'policy': '[0.0, 1.0, 2.0]', 'note': 'x', 'noiseless_cost': '12.5'}
    assert md['learner'] == {'sigma': '[1, 2]'}
    rb = yaml.safe_load(md['rosbag2']['serialized_metadata'])
    assert rb['custom_data']['noiseless_cost'] == '12.5'


def _metadata_records(path):
    from mcap.reader import make_reader

    with open(path, 'rb') as f:
        return [(m.name, dict(m.metadata)) for m in make_reader(f).iter_metadata()]


def test_one_epoch_record_with_the_final_values(tmp_path):
    """A finished bag holds one cpi2_epoch record, with the values of the last update."""
    path = tmp_path / 'epoch_0003.mcap'
    with EpochBagWriter(path, {'epoch': 3, 'task': 'via-points'}) as w:
        write_epoch(w, n_steps=5)
        w.update_metadata({'noiseless_cost': 1.5})
        w.update_metadata({'noiseless_cost': 2.5, 'rollout_costs': [1.0, 2.0]})
    records = _metadata_records(path)
    assert [data for name, data in records if name == 'cpi2_epoch'] == [
        {
            'epoch': '3',
            'task': 'via-points',
            'noiseless_cost': '2.5',
            'rollout_costs': '[1.0, 2.0]',
        }
    ]
    assert [data for name, data in records if name == 'cpi2_epoch_start'] == [
        {'epoch': '3', 'task': 'via-points'}
    ]
    assert [name for name, _ in records][0] == 'cpi2_epoch_start'  # before the messages' chunks
    # an aborted bag gets the values known when it was aborted
    w = EpochBagWriter(tmp_path / 'epoch_0004.mcap', {'epoch': 4})
    w.update_metadata({'rollouts_used': 10})
    partial = w.abort('stopped')
    assert [data for name, data in _metadata_records(partial) if name == 'cpi2_epoch'] == [
        {'epoch': '4', 'rollouts_used': '10'}
    ]


def test_bags_with_several_epoch_records_still_read(tmp_path):
    """Older bags carry one cpi2_epoch record at the start and one per update.

    Merged in file order.
    """
    from mcap.writer import Writer

    path = tmp_path / 'epoch_0001.mcap'
    with open(path, 'wb') as f:
        w = Writer(f)
        w.start(profile='ros2', library='test')
        w.add_metadata('cpi2_epoch', {'epoch': '1', 'task': 'via-points'})
        w.add_metadata(
            'cpi2_epoch', {'epoch': '1', 'task': 'via-points', 'noiseless_cost': '7.25'}
        )
        w.add_metadata('cpi2_status', {'complete': 'true', 'message_count': '0'})
        w.finish()
    assert [n for n, _ in _metadata_records(path)].count('cpi2_epoch') == 2
    assert bag_summary(path)['metadata']['cpi2_epoch'] == {
        'epoch': '1',
        'task': 'via-points',
        'noiseless_cost': '7.25',
    }
    from cpi2_ros.ros.inspect_bag import inspect_bag

    epoch = inspect_bag(path)['epoch']
    assert (epoch['epoch'], epoch['task'], epoch['noiseless_cost']) == (1, 'via-points', 7.25)


def test_empty_bag_is_valid(tmp_path):
    from rosbags.rosbag2 import Reader

    path = tmp_path / 'epoch_0000.mcap'
    with EpochBagWriter(path) as w:
        w.add_topic('/state', Float64MultiArray)
    s = bag_summary(path)
    assert s['complete'] and s['message_count'] == 0 and s['start_time_ns'] is None
    assert s['topics'] == ['/state']
    with Reader(path) as r:
        assert r.message_count == 0


# --------------------------------------------------------- atomic publish


def test_partial_until_close(tmp_path):
    path = tmp_path / 'epoch_0003.mcap'
    w = EpochBagWriter(path)
    write_epoch(w, n_steps=5)
    assert not path.exists() and w.partial_path.exists()
    assert w.partial_path.name == 'epoch_0003.mcap.partial'
    assert w.close() == path
    assert path.exists() and not w.partial_path.exists()
    assert w.closed and w.close() == path  # idempotent
    with pytest.raises(RuntimeError):
        w.write('/state', b'', 0)


def test_exception_in_context_leaves_only_partial(tmp_path):
    path = tmp_path / 'epoch_0004.mcap'
    with pytest.raises(ZeroDivisionError):
        with EpochBagWriter(path, {'epoch': 4}) as w:
            written = write_epoch(w, n_steps=40)
            1 / 0
    partial = Path(str(path) + '.partial')
    assert not path.exists()
    assert partial.exists()
    s = bag_summary(partial)
    assert s['complete'] is False
    assert 'ZeroDivisionError' in s['reason'] and '.partial' in s['reason']
    assert s['metadata']['cpi2_status']['complete'] == 'false'
    # abort finishes the file, so every message written before the error is there
    assert s['message_count'] == len(written) == 200
    assert [d for _, _, _, d in read_raw(partial)] == [d for _, _, d, _ in written]


def test_renaming_a_partial_does_not_make_it_complete(tmp_path):
    path = tmp_path / 'epoch_0005.mcap'
    w = EpochBagWriter(path)
    write_epoch(w, n_steps=3)
    w.abort('learner died')
    fake = tmp_path / 'renamed.mcap'
    os.rename(w.partial_path, fake)
    s = bag_summary(fake)
    assert s['complete'] is False and 'learner died' in s['reason']


CRASH_SCRIPT = textwrap.dedent('''
    import os, sys
    sys.path.insert(0, {repo!r})
    from test_bags import EpochBagWriter, write_epoch
    w = EpochBagWriter({path!r}, {{'epoch': 6}}, indexed={indexed!r})
    write_epoch(w, n_steps=30, seed=1)
    w.flush()                 # a rollout boundary: chunk on disk
    write_epoch(w, n_steps=30, seed=2, rollout_id=1, t0_ns=10**9, topics={{}})
    os._exit(3)               # killed: no finish, no close
''')


def _crash_writer(tmp_path, indexed=True):
    path = tmp_path / 'epoch_0006.mcap'
    script = CRASH_SCRIPT.format(repo=str(REPO), path=str(path), indexed=indexed)
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(REPO / 'test'), str(REPO)]))
    proc = subprocess.run(
        [sys.executable, '-c', script], env=env, capture_output=True, timeout=120
    )
    assert proc.returncode == 3, proc.stderr.decode()
    return path


@pytest.mark.slow
def test_crashed_writer_leaves_recoverable_partial(tmp_path):
    path = _crash_writer(tmp_path)
    partial = Path(str(path) + '.partial')
    assert not path.exists() and partial.exists()
    s = bag_summary(partial)
    assert s['complete'] is False
    assert 'not finished' in s['reason']
    # the 150 messages before the flush() chunk boundary are recovered
    assert s['message_count'] == 150
    assert s['counts'] == {t: 30 for t in TOPICS}
    # the final epoch metadata is written when a bag is finished: a killed writer's has the opening
    # one
    assert 'cpi2_epoch' not in s['metadata'] and s['metadata']['cpi2_epoch_start'] == {
        'epoch': '6'
    }
    got = list(read_messages(partial))
    assert len(got) == 150
    assert numbers_of('/clock', got[-5][3]) == [29 * DT_NS]


@pytest.mark.slow
def test_crashed_unindexed_writer_leaves_a_partial_that_says_what_it_was(tmp_path):
    """Without indexes the messages wait for the finish: a killed writer's ``.partial`` has none.

    It still reads, as an incomplete bag of the epoch its opening metadata names.
    """
    partial = Path(str(_crash_writer(tmp_path, indexed=False)) + '.partial')
    s = bag_summary(partial)
    assert s['complete'] is False and 'not finished' in s['reason']
    assert s['message_count'] == 0 and list(read_raw(partial)) == []
    assert s['metadata']['cpi2_epoch_start'] == {'epoch': '6'}


def test_unflushed_tail_is_lost_but_reading_never_crashes(tmp_path):
    path = tmp_path / 'epoch_0007.mcap'
    w = EpochBagWriter(path, chunk_size=4096, indexed=True)  # size-based chunk boundaries
    written = write_epoch(w, n_steps=100)
    w._fh.flush()  # what the OS has of a killed process; no finish()
    s = bag_summary(w.partial_path)
    assert s['complete'] is False
    assert 0 < s['message_count'] < len(written)
    got = [d for _, _, _, d in read_raw(w.partial_path)]
    assert got == [d for _, _, d, _ in written[: len(got)]]
    w.abort()


@pytest.fixture(scope='module')
def complete_bytes(tmp_path_factory):
    path = tmp_path_factory.mktemp('trunc') / 'epoch_0008.mcap'
    with EpochBagWriter(path, chunk_size=2048) as w:
        written = write_epoch(w, n_steps=40)
    return path.read_bytes(), [d for _, _, d, _ in written]


@settings(
    max_examples=200,
    deadline=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
)
@given(st.data())
def test_truncated_files_recover_a_prefix(complete_bytes, tmp_path, data):
    blob, written = complete_bytes
    cut = data.draw(st.integers(0, len(blob) - 1))
    partial = tmp_path / 'cut.mcap.partial'
    partial.write_bytes(blob[:cut])
    s = bag_summary(partial)
    assert s['complete'] is False
    got = [d for _, _, _, d in read_raw(partial)]
    assert len(got) == s['message_count'] <= len(written)
    assert got == written[: len(got)]


@settings(
    max_examples=150,
    deadline=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
)
@pytest.mark.slow
@given(st.data())
def test_corrupted_files_never_crash_the_summary(complete_bytes, tmp_path, data):
    blob, written = complete_bytes
    pos = data.draw(st.integers(0, len(blob) - 1))
    junk = data.draw(st.binary(min_size=1, max_size=16))
    corrupted = blob[:pos] + junk + blob[pos + len(junk) :]
    path = tmp_path / 'bad.mcap'
    path.write_bytes(corrupted)
    s = bag_summary(path)
    assert s['message_count'] <= len(written) + 1
    assert isinstance(s['complete'], bool)
    list(read_raw(path))


def test_garbage_and_missing_files(tmp_path):
    p = tmp_path / 'x.mcap'
    p.write_bytes(b'not an mcap at all')
    s = bag_summary(p)
    assert s['complete'] is False and s['message_count'] == 0 and s['errors']
    s = bag_summary(tmp_path / 'missing.mcap')
    assert s['complete'] is False and 'cannot open' in s['errors'][0]
    assert list(read_raw(tmp_path / 'missing.mcap')) == []


# ------------------------------------------------------------ refusals


def test_refuses_to_overwrite_a_finished_bag(bag):
    path, written, _ = bag
    before = path.read_bytes()
    with pytest.raises(FileExistsError):
        EpochBagWriter(path)
    assert path.read_bytes() == before
    with EpochBagWriter(path, overwrite=True) as w:
        write_epoch(w, n_steps=2)
    assert bag_summary(path)['message_count'] == 10


def test_bag_appearing_during_writing_is_not_clobbered(tmp_path):
    path = tmp_path / 'epoch_0009.mcap'
    w = EpochBagWriter(path)
    write_epoch(w, n_steps=2)
    path.write_bytes(b'someone else')
    with pytest.raises(FileExistsError):
        w.close()
    assert path.read_bytes() == b'someone else'
    assert w.partial_path.exists()


def test_writer_argument_checks(tmp_path):
    with pytest.raises(ValueError, match='.mcap'):
        EpochBagWriter(tmp_path / 'epoch.bag')
    with EpochBagWriter(tmp_path / 'e.mcap') as w:
        cid = w.add_topic('/state', 'std_msgs/msg/Float64MultiArray')
        assert w.add_topic('/state', Float64MultiArray) == cid
        with pytest.raises(ValueError, match='already registered'):
            w.add_topic('/state', 'geometry_msgs/msg/AccelStamped')
        with pytest.raises(KeyError):
            w.write('/nope', b'', 0)
        with pytest.raises(TypeError, match='has type'):
            w.write_message('/state', mh.make_command_msg(), 0)
        with pytest.raises(ValueError, match='non-negative'):
            w.write('/state', serialize_message(mh.make_state_msg()), -1)
        w.write('/state', memoryview(serialize_message(mh.make_state_msg())), 1)
        assert w.topics == {'/state': 'std_msgs/msg/Float64MultiArray'}
        assert w.message_count == 1


# ------------------------------------------------------------------ QoS


def test_qos_formats():
    assert format_qos_profiles('reliable') == RELIABLE_YAML
    assert format_qos_profiles() == RELIABLE_YAML
    tl = yaml.safe_load(format_qos_profiles('transient_local'))
    assert tl[0]['durability'] == 'transient_local' and tl[0]['depth'] == 1
    prof = QoSProfile(
        depth=1,
        reliability=ReliabilityPolicy.RELIABLE,
        durability=DurabilityPolicy.TRANSIENT_LOCAL,
    )
    assert format_qos_profiles(prof) == format_qos_profiles('transient_local')
    custom = yaml.safe_load(format_qos_profiles({'depth': 3, 'deadline': 1_500_000_000}))
    assert custom[0]['depth'] == 3 and custom[0]['deadline'] == {'sec': 1, 'nsec': 500000000}
    two = yaml.safe_load(format_qos_profiles(['reliable', 'best_effort']))
    assert [p['reliability'] for p in two] == ['reliable', 'best_effort']
    for bad in ('fast', {'colour': 1}, {'reliability': 'sometimes'}, {'depth': -1}, 3.0):
        with pytest.raises((ValueError, TypeError)):
            format_qos_profiles(bad)


def test_rosbag2_metadata_equals_the_plain_dump(tmp_path):
    """The cached per-topic blocks give the text a plain ``yaml.dump`` of the whole gives."""
    from cpi2_ros.bags.yaml_text import YAML_DUMPER as _YAML_DUMPER

    depth3 = QoSProfile(
        depth=3, reliability=ReliabilityPolicy.BEST_EFFORT, durability=DurabilityPolicy.VOLATILE
    )
    texts = []
    for e, n in enumerate((0, 1, 7)):  # no topics, then the same topics again with other counts
        with EpochBagWriter(tmp_path / f'epoch_{e:04d}.mcap', {'epoch': e}) as w:
            if n:
                w.add_topic('/a', Float64MultiArray, 'transient_local')
                w.add_topic('/b', 'rosgraph_msgs/msg/Clock', depth3)
                w.add_topic('/c', Float64MultiArray, ['reliable', 'best_effort'])
            for i in range(n):
                w.write('/a', serialize_message(Float64MultiArray(data=[float(i)])), i)
                if i % 2:
                    w.write('/b', serialize_message(mh.fill_clock(mh.make_clock_msg(), i)), i)
            text = w._rosbag2_metadata()
            plain = yaml.dump(
                w._rosbag2_info(), Dumper=_YAML_DUMPER, default_flow_style=False, sort_keys=False
            ).strip()
            assert text == plain
            texts.append(text)
        stored = bag_summary(tmp_path / f'epoch_{e:04d}.mcap')['metadata']['rosbag2']
        rb = yaml.safe_load(stored['serialized_metadata'])
        counts = {
            t['topic_metadata']['name']: t['message_count']
            for t in rb['topics_with_message_count']
        }
        assert counts == ({} if not n else {'/a': n, '/b': n // 2, '/c': 0})
        assert rb['message_count'] == n + n // 2
    assert 'message_count: 7' in texts[2] and 'message_count: 1\n' in texts[1]
    qos = {
        t['topic_metadata']['name']: t['topic_metadata']['offered_qos_profiles']
        for t in yaml.safe_load(texts[2])['topics_with_message_count']
    }
    assert qos['/b'][0]['depth'] == 3 and qos['/b'][0]['reliability'] == 'best_effort'
    assert [p['reliability'] for p in qos['/c']] == ['reliable', 'best_effort']


def test_offered_qos_cache_hands_out_copies():
    from cpi2_ros.bags.rosbag2 import _offered_qos

    a, text_a = _offered_qos('transient_local')
    a[0]['depth'] = 99
    b, text_b = _offered_qos('transient_local')
    assert b[0]['depth'] == 1 and text_a == text_b == format_qos_profiles('transient_local')
    # rclpy profiles that differ in one field are different entries
    p1 = QoSProfile(depth=5, reliability=ReliabilityPolicy.RELIABLE)
    p2 = QoSProfile(depth=6, reliability=ReliabilityPolicy.RELIABLE)
    assert _offered_qos(p1)[1] != _offered_qos(p2)[1]
    assert _offered_qos(p2)[1] == format_qos_profiles(p2)


def test_finish_then_commit_publishes_only_at_commit(tmp_path):
    """``finish()`` writes the summary but leaves only the ``.partial``.

    Its ``commit`` (run on another thread by the learner) fsyncs and renames, as ``close`` does.
    """
    import threading

    path = tmp_path / 'epoch_0004.mcap'
    w = EpochBagWriter(path, {'epoch': 4})
    w.add_topic('/a', Float64MultiArray)
    w.write('/a', serialize_message(Float64MultiArray(data=[1.0])), 7)
    commit = w.finish()
    assert w.closed and not path.exists() and w.partial_path.exists()
    with pytest.raises(RuntimeError):
        w.write('/a', serialize_message(Float64MultiArray(data=[2.0])), 8)
    got = []
    t = threading.Thread(target=lambda: got.append(commit()))
    t.start()
    t.join()
    assert got == [path] and path.exists() and not w.partial_path.exists()
    s = bag_summary(path)
    assert (
        s['complete'] and s['message_count'] == 1 and s['metadata']['cpi2_epoch'] == {'epoch': '4'}
    )
    assert w.close() == path  # closed: a no-op


def test_metadata_values_are_written_as_json_writes_them():
    """Strings as they are, anything else as ``json.dumps(sort_keys=True)``, arrays as lists."""
    import json

    from cpi2_ros.bags.writer import _metadata_strings

    values = {
        'epoch': 5,
        'big': 10**30,
        'neg': -7,
        'flag': True,
        'off': False,
        'cost': 631720055.9005451,
        'tiny': 1e-300,
        'nan': float('nan'),
        'inf': float('-inf'),
        'costs': [765901017.5518527, 2, None],
        'nested': {'z': 1, 'a': [1.5]},
        'none': None,
        'task': 'via-points',
        7: 'seven',
        'np_float': np.float64(0.1),
        'np_int': np.int64(3),
        'array': np.arange(3),
    }
    want = {
        str(k): v
        if isinstance(v, str)
        else json.dumps(v, sort_keys=True, default=lambda x: x.tolist())
        for k, v in values.items()
    }
    assert _metadata_strings(values) == want


def test_seal_leaves_the_writing_to_its_commit(tmp_path):
    """``seal()`` takes no more messages and writes nothing; ``write()`` finishes the file.

    Sealed on one thread, written and published on another: the same bag as ``close``.
    """
    import threading

    path = tmp_path / 'epoch_0002.mcap'
    w = EpochBagWriter(path, {'epoch': 2})
    w.add_topic('/a', Float64MultiArray)
    w.write('/a', serialize_message(Float64MultiArray(data=[1.0])), 7)
    commit = w.seal()
    assert w.closed and w.partial_path.stat().st_size == 0 and not path.exists()
    with pytest.raises(RuntimeError):
        w.write('/a', serialize_message(Float64MultiArray(data=[2.0])), 8)
    t = threading.Thread(target=commit.write)
    t.start()
    t.join()
    s = bag_summary(w.partial_path)  # whole, but neither fsynced nor renamed
    assert s['metadata']['cpi2_status']['complete'] == 'true' and s['message_count'] == 1
    assert not s['errors'] and not path.exists()
    commit.write()  # once only
    assert commit() == path and not w.partial_path.exists()
    assert [r[2] for r in read_raw(path)] == [7] and bag_summary(path)['complete']


def test_a_sealed_bag_whose_write_failed_is_aborted(tmp_path, monkeypatch):
    path = tmp_path / 'epoch_0003.mcap'
    w = EpochBagWriter(path, {'epoch': 3})
    w.add_topic('/a', Float64MultiArray)
    w.write('/a', serialize_message(Float64MultiArray(data=[1.0])), 7)
    commit = w.seal()
    monkeypatch.setattr(w, '_write_held', lambda: (_ for _ in ()).throw(OSError('disk full')))
    with pytest.raises(OSError, match='disk full'):
        commit.write()
    with pytest.raises(OSError, match='disk full'):  # the same error from the commit
        commit()
    assert w.closed and not path.exists()
    with pytest.raises(RuntimeError, match='aborted'):
        w.seal()


# ---------------------------------------------------------- measurement


def test_measure_bytes_per_step(tmp_path):
    """250 steps x (state, command, stiffness, clock), random walk: print B/step."""
    topics = {k: TOPICS[k] for k in ('/state', '/command', '/stiffness', '/clock')}
    path = tmp_path / 'epoch_size.mcap'
    with EpochBagWriter(path) as w:
        written = write_epoch(w, n_steps=250, topics=topics)
    payload = sum(len(d) for _, _, d, _ in written)
    size = path.stat().st_size
    per_topic = {t: len(next(d for tt, _, d, _ in written if tt == t)) for t in topics}
    print(
        f'\nCDR payload: {payload / 250:.1f} B/step {per_topic}; on disk: {size} B = '
        f'{size / 250:.1f} B/step = {size / len(written):.1f} B/message '
        f'(includes schemas, metadata and summary)'
    )
    assert bag_summary(path)['message_count'] == 1000


def test_write_many_equals_write_one_by_one(tmp_path):
    """The learner's batch write gives the same records, counts and times.

    A bad record writes nothing.
    """
    from cpi2_ros.bags import read_raw

    rng = np.random.default_rng(3)
    s, c = mh.make_state_msg(), mh.make_command_msg()
    recs = []
    for i in range(30):
        t = 5 * 10**9 + i * DT_NS
        recs.append(
            (
                '/state',
                serialize_message(
                    mh.fill_state(s, 1, i, t / 1e9, rng.normal(size=2), rng.normal(size=2))
                ),
                t,
            )
        )
        recs.append(('/command', serialize_message(mh.fill_command(c, t, rng.normal(size=2))), t))
    out = []
    for name, many in (('one.mcap', False), ('many.mcap', True)):
        with EpochBagWriter(tmp_path / name) as w:
            w.add_topic('/state', TOPICS['/state'])
            w.add_topic('/command', TOPICS['/command'])
            if many:
                with pytest.raises(KeyError):
                    w.write_many([recs[0], ('/nope', b'', 1)])
                with pytest.raises(ValueError, match='non-negative'):
                    w.write_many([recs[0], ('/state', recs[0][1], -5)])
                assert w.message_count == 0  # a failed batch wrote nothing
                w.write_many(recs[:10])
                w.write_many(recs[10:])
            else:
                for r in recs:
                    w.write(*r)
            assert w.message_count == len(recs)
        out.append(list(read_raw(tmp_path / name)))
    one, many = ([(t, bytes(d), ts) for t, _, ts, d in o] for o in out)
    assert one == many == recs


@pytest.mark.parametrize('indexed', [False, True])
@pytest.mark.parametrize('chunk_size', [1024 * 1024, 3000])
def test_batched_messages_give_the_file_add_message_gives(tmp_path, chunk_size, indexed):
    """The batch path writes the very bytes of mcap's one-message calls, in both layouts.

    Records, message indexes, chunk ends (a small chunk size ends chunks inside a batch; the
    unindexed layout also ends one at the flush), statistics and summary: the files are byte
    for byte the same.
    """
    from cpi2_ros.bags import layout as bag_layout

    rng = np.random.default_rng(5)
    recs = [
        (f'/t{i % 3}', rng.bytes(int(rng.integers(1, 400))), 7 * 10**9 + (i // 2) * DT_NS)
        for i in range(200)
    ]
    recs.insert(17, ('/t1', b'', 3 * 10**9))  # an earlier stamp than the chunk's start
    files = []
    for name, bulk in (('one', False), ('many', True)):  # the name goes into the metadata
        path = tmp_path / name / 'epoch_0003.mcap'
        w = EpochBagWriter(path, {'epoch': 3}, chunk_size=chunk_size, indexed=indexed)
        assert w._bulk is not None  # this mcap keeps what the batch path needs
        if not bulk:
            w._bulk = None  # what the writer does with an mcap that keeps them elsewhere
        for i in range(3):
            w.add_topic(f'/t{i}', Float64MultiArray)
        w.write_many(recs[:50])
        w.flush()
        w.write_many(recs[50:])
        w.close()
        files.append(path.read_bytes())
    assert files[0] == files[1]
    summary = bag_summary(path)
    assert summary['message_count'] == len(recs) and summary['complete']
    assert (summary['chunk_count'] > 2) == (chunk_size < 10**4)
    got = [(t, bytes(d), ts) for t, _, ts, d in read_raw(path)]
    assert sorted(got, key=lambda r: (r[2], r[0], r[1])) == sorted(
        recs, key=lambda r: (r[2], r[0], r[1])
    )
    assert bag_layout.chunk_state(object()) is None


def test_formatted_head_equals_the_dump():
    """The rosbag2 document's first keys, formatted by hand, are what yaml.dump writes."""
    from cpi2_ros.bags.rosbag2 import bag_info
    from cpi2_ros.bags.yaml_text import YAML_DUMPER as _YAML_DUMPER
    from cpi2_ros.bags.yaml_text import head_yaml as _head_yaml

    for count, start, end in ((0, None, None), (1, 5, 5), (12345, 0, 2**62), (3, 10**18, 2**63)):
        info = bag_info('epoch_0001.mcap', (), count, start, end, {'epoch': '1'})
        head = {k: info[k] for k in list(info)[:5]}
        assert _head_yaml(info) == yaml.dump(
            head, Dumper=_YAML_DUMPER, default_flow_style=False, sort_keys=False
        )
    info['message_count'] = np.int64(3)  # not a Python int: left to yaml
    assert _head_yaml(info) is None


@settings(max_examples=300, deadline=None)
@given(name=st.text(alphabet='ab./_', max_size=12).map(lambda s: s + '.mcap'))
def test_a_plain_bag_name_is_the_one_path_spells(name):
    """A name taken without Path is its str(Path); the others are spelled by Path."""
    from cpi2_ros.bags.writer import _plain_bag_name

    if _plain_bag_name(name):
        assert str(Path(name)) == name and Path(name).suffix == '.mcap'


def test_bag_paths_are_spelled_as_path_spells_them(tmp_path):
    w = EpochBagWriter(f'{tmp_path}//epoch_0001.mcap', {'epoch': 1})
    assert w.path == tmp_path / 'epoch_0001.mcap' and w.close().exists()
    w = EpochBagWriter(f'{tmp_path}/epoch_0002.mcap', {'epoch': 2})
    assert str(w.path) == f'{tmp_path}/epoch_0002.mcap' and w.partial_path.exists()
    w.close()
    with pytest.raises(ValueError):
        EpochBagWriter(f'{tmp_path}/.mcap')
