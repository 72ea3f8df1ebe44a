"""The epoch bags' layout: log-time order and summary counts, read alike by rosbags and mcap.

A default bag has no message or chunk indexes; its messages are written sorted by log time,
which a linear read (rosbags' scan, mcap's non-seeking reader, rosbag2's file-order read)
needs.  Two workers' rollouts overlap in sim time and reach the writer in the order they end,
as in a graph run with two workers.
"""

from collections import Counter

import numpy as np
import pytest
from rclpy.serialization import serialize_message
from std_msgs.msg import Float64MultiArray, UInt64MultiArray

from cpi2_ros.bags import EpochBagWriter, bag_summary, read_raw
from cpi2_ros.graph.recorder import rollout_records
from cpi2_ros.ros.learner_files import WORKER_TOPICS
from cpi2_ros.ros.step_records import step_messages

N, D, DT_NS, NS = 40, 2, 2_000_000, 1_000_000_000
STEP_KEYS = ("state", "command", "stiffness", "desired")


def _topics(w: int) -> dict[str, str]:
    return {key: f"/worker_{w}/{key}" for key, _, _ in WORKER_TOPICS}


def _rollout(w: int, rollout_id: int, t0_ns: int, rng) -> list[tuple[str, bytes, int]]:
    """One rollout's records (policy, start, the per-step messages, report), as the learner's."""
    stamps = t0_ns + DT_NS * np.arange(N, dtype=np.int64)
    K = np.tile(np.diag([300.0, 200.0]), (N, 1, 1)) + rng.normal(0, 1, (N, 1, 1))
    made = step_messages(
        rollout_id,
        stamps * 1e-9,
        stamps,
        rng.normal(size=(N + 1, D)),
        rng.normal(size=(N + 1, D)),
        rng.normal(size=(N, D)),
        K,
        rng.normal(size=(N, D)),
    )
    topics = _topics(w)
    head = [
        (topics["policy"], serialize_message(Float64MultiArray(data=[float(rollout_id), 1.0]))),
        (topics["start"], serialize_message(UInt64MultiArray(data=[rollout_id, N, t0_ns]))),
    ]
    done = serialize_message(Float64MultiArray(data=rng.normal(size=7).tolist()))
    steps = [(topics[k], made[k]) for k in STEP_KEYS]
    tail = (topics["done"], done)
    return rollout_records(head, stamps.tolist(), steps, [], "/clock", tail, DT_NS)


def _write_epoch(path, indexed: bool) -> list[tuple[str, bytes, int]]:
    """Write two workers' overlapping rollouts in the order they end; return what was written."""
    rng = np.random.default_rng(5)
    written: list[tuple[str, bytes, int]] = []
    with EpochBagWriter(path, {"epoch": 2}, indexed=indexed) as bag:
        for w in (0, 1):
            for key, typ, _ in WORKER_TOPICS:
                bag.add_topic(_topics(w)[key], typ)
        bag.add_topic("/learning/noiseless_cost", "std_msgs/msg/Float64MultiArray")
        # worker 1 runs slower: its rollouts end after worker 0's later ones
        for w, rid, k in ((0, 1, 0), (0, 3, 1), (1, 2, 0), (0, 5, 2), (1, 4, 1), (1, 6, 2)):
            records = _rollout(w, rid, k * (N + 2) * DT_NS, rng)
            bag.write_many(records)
            bag.flush()
            written += records
        last = ("/learning/noiseless_cost", serialize_message(Float64MultiArray(data=[1.5])))
        end = max(t for _, _, t in written)
        bag.write_many([(*last, end)])
        written.append((*last, end))
    return written


def _numbers(m) -> list:
    """Return the numbers of a decoded message, whichever decoder made it."""
    if hasattr(m, "accel"):
        s, a = m.header.stamp, m.accel.linear
        return [s.sec, s.nanosec, a.x, a.y, a.z]
    if hasattr(m, "point"):
        s, p = m.header.stamp, m.point
        return [s.sec, s.nanosec, p.x, p.y, p.z]
    return [float(v) for v in m.data]


def _read_both(path):
    """Return (rosbags, mcap) reads: [(topic, log_time, bytes, numbers)] in the order given."""
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory
    from rosbags.highlevel import AnyReader

    with AnyReader([path]) as reader:
        by_rosbags = [
            (c.topic, t, bytes(raw), _numbers(reader.deserialize(raw, c.msgtype)))
            for c, t, raw in reader.messages()
        ]
        rosbags_counts = {c.topic: c.msgcount for c in reader.connections}
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        by_mcap = [
            (ch.topic, m.log_time, bytes(m.data), _numbers(d))
            for _, ch, m, d in reader.iter_decoded_messages(log_time_order=True)
        ]
    return by_rosbags, by_mcap, rosbags_counts, summary


@pytest.mark.parametrize("indexed", [False, True], ids=["default", "indexed"])
def test_bag_reads_alike_with_rosbags_and_mcap_in_log_time_order(tmp_path, indexed):
    """Both readers give every written message, byte for byte, in log-time order.

    The per-channel counts and times of the summary's statistics are those of the messages.
    """
    path = tmp_path / "epoch_0002.mcap"
    written = _write_epoch(path, indexed)
    times = [t for _, _, t in written]
    assert any(b < a for a, b in zip(times, times[1:]))  # written out of log-time order
    want = [(topic, t, data) for topic, data, t in sorted(written, key=lambda r: r[2])]

    by_rosbags, by_mcap, rosbags_counts, summary = _read_both(path)
    assert [r[:3] for r in by_rosbags] == want
    assert by_mcap == by_rosbags  # the same messages, decoded to the same numbers
    if not indexed:  # the file itself is in log-time order: a plain scan gives the same
        assert [(topic, t, data) for topic, _, t, data in read_raw(path)] == want

    counts = Counter(topic for topic, _, _ in written)
    stats = summary.statistics
    by_topic = {summary.channels[c].topic: n for c, n in stats.channel_message_counts.items()}
    assert by_topic == counts
    assert rosbags_counts == counts
    assert stats.message_count == len(written)
    assert (stats.message_start_time, stats.message_end_time) == (min(times), max(times))
    assert counts["/worker_1/state"] == counts["/worker_0/command"] == 3 * N

    s = bag_summary(path)
    assert s["complete"], s["reason"]
    assert s["metadata"]["cpi2_status"]["indexed"] == str(indexed).lower()
    if indexed:
        assert summary.chunk_indexes and s["indexes"]["message"] > 0
        assert all(c.message_index_length > 0 for c in summary.chunk_indexes)
    else:
        assert summary.chunk_indexes == [] and s["indexes"] == {"message": 0, "chunk": 0}
        assert s["chunk_count"] >= 1 and s["chunk_compression"] == ["zstd"]


def test_default_bag_is_smaller_by_its_indexes(tmp_path):
    """Print the bytes per message of the two layouts of one epoch's messages."""
    sizes = {}
    for indexed in (False, True):
        path = tmp_path / f"epoch_{int(indexed)}.mcap"
        n = len(_write_epoch(path, indexed))
        sizes[indexed] = path.stat().st_size
    print(
        f"\n{n} messages: default {sizes[False] / n:.1f} B/message, indexed "
        f"{sizes[True] / n:.1f} B/message"
    )
    # an index entry is 16 bytes per message, uncompressed; the layouts' chunks differ in
    # order only
    assert sizes[True] - sizes[False] > 8 * n
