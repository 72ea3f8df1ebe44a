"""A rollout written as one record block makes the same bag, byte for byte, as its records.

The reference is the per-message path: :func:`rollout_records` tuples through
``EpochBagWriter.write_many``.  The block path: :func:`rollout_block` (the per-step messages
as numpy rows) through ``write_block``, held and sorted as arrays.  Both go through
:class:`EpochRecorder` as the learner's rollouts do (a flush each FLUSH_BYTES), and through the
writer directly with a flush after each rollout, for one worker's rollouts and two workers'
overlapping ones, with and without clock messages, for D=2 and D=3.
"""

import dataclasses

import numpy as np
import pytest
from rclpy.serialization import serialize_message
from std_msgs.msg import Float64MultiArray, UInt64MultiArray

from cpi2_ros.bags import EpochBagWriter, bag_summary, read_raw
from cpi2_ros.bags.blocks import RecordBlock
from cpi2_ros.graph.recorder import EpochRecorder, rollout_block, rollout_records
from cpi2_ros.ros.learner_files import WORKER_TOPICS
from cpi2_ros.ros.step_records import STEP_KEYS, message_rows, step_rows

DT_NS = 2_000_000
CLOCK = "rosgraph_msgs/msg/Clock"
COST = serialize_message(Float64MultiArray(data=[1.5]))  # once: its padding bytes are arbitrary


def _topics(w: int) -> dict[str, str]:
    return {key: f"/worker_{w}/{key}" for key, _, _ in WORKER_TOPICS}


def _clock(ts: int) -> bytes:
    return b"\x00\x01\x00\x00" + np.array([ts // 10**9, ts % 10**9], "<u4").tobytes()


def _rollout(w, rollout_id, t0, N, D, rng, clocks):
    """Return the arguments of rollout_records / rollout_block for one rollout of worker w."""
    stamps = t0 + DT_NS * np.arange(N, dtype=np.int64)
    shapes = {"x": (N + 1, D), "v": (N + 1, D), "a": (N, D), "K": (N, D, D), "x_ref": (N, D)}
    values = {key: rng.normal(size=shape) for key, shape in shapes.items()}
    rows = step_rows(rollout_id, stamps * 1e-9, stamps, **values, lazy=True)
    topics = _topics(w)
    head = [
        (topics["policy"], serialize_message(Float64MultiArray(data=[float(rollout_id)] * 5))),
        (topics["start"], serialize_message(UInt64MultiArray(data=[rollout_id, N, t0]))),
    ]
    done = serialize_message(Float64MultiArray(data=rng.normal(size=3 + 7 * N).tolist()))
    ticks = []
    if clocks:  # the previous rollout's end, each step but one (a lost message), the end
        ends = [int(t0 - DT_NS)] if t0 else []
        ticks = ends + [int(s) for s in stamps if s != stamps[N // 2]] + [int(stamps[-1]) + DT_NS]
    steps = [(topics[k], rows[k]) for k in STEP_KEYS]
    return (
        head,
        stamps,
        steps,
        [(ts, _clock(ts)) for ts in ticks],
        f"/worker_{w}/clock",
        (
            topics["done"],
            done,
        ),
    )


def _as_records(args):
    head, stamps, steps, clocks, clock_topic, tail = args
    lists = [(topic, [r.tobytes() for r in np.asarray(rows)]) for topic, rows in steps]
    return rollout_records(head, stamps.tolist(), lists, clocks, clock_topic, tail, DT_NS)


def _as_block(args):
    head, stamps, steps, clocks, clock_topic, tail = args
    return rollout_block(head, stamps.tolist(), steps, clocks, clock_topic, tail, DT_NS)


def _epoch(workers, N, D, clocks, seed=3):
    """Return rollouts in the order they end: two workers' overlap in sim time."""
    rng, out = np.random.default_rng(seed), []
    order = (
        [(0, 0), (0, 1), (1, 0), (0, 2), (1, 1), (1, 2)]
        if workers == 2
        else [(0, k) for k in range(4)]
    )
    for rid, (w, k) in enumerate(order):
        t0 = k * (N + 1) * DT_NS + (DT_NS // 2 if w else 0) * (k % 2)
        out.append(_rollout(w, rid, t0, N, D, rng, clocks))
    return out


def _bag_topics(workers, clocks):
    out = []
    for w in range(workers):
        out += [(_topics(w)[k], typ, "reliable") for k, typ, _ in WORKER_TOPICS]
        if clocks:
            out.append((f"/worker_{w}/clock", CLOCK, "reliable"))
    return out + [("/learning/noiseless_cost", "std_msgs/msg/Float64MultiArray", "reliable")]


def _learner_records(rollouts):
    end = max(int(r[1][-1]) for r in rollouts) + 2 * DT_NS
    return [("/learning/noiseless_cost", COST, end)]


def _recorded(tmp_path, name, rollouts, make, workers, clocks) -> bytes:
    out = tmp_path / name / "run"  # one name: the bag's metadata holds it
    rec = EpochRecorder(out, {"algorithm": "cpi2"})
    rec.open(0, _bag_topics(workers, clocks))
    for args in rollouts:
        rec.write(0, make(args))
    rec.finish(0, _learner_records(rollouts), {"noiseless_cost": 1.5}, '{"epoch": 0}\n', "{}")
    rec.wait()
    rec.close()
    return (out / "bags" / "epoch_0000.mcap").read_bytes()


@pytest.mark.parametrize("workers", [1, 2])
@pytest.mark.parametrize("clocks", [False, True], ids=["no_clock", "clock"])
@pytest.mark.parametrize("D", [2, 3])
def test_the_recorder_writes_blocks_as_it_writes_records(tmp_path, workers, clocks, D):
    """The same file from blocks and from records; several chunks, flushed mid-epoch."""
    rollouts = _epoch(workers, 250, D, clocks)
    ref = _recorded(tmp_path, "records", rollouts, _as_records, workers, clocks)
    got = _recorded(tmp_path, "blocks", rollouts, _as_block, workers, clocks)
    assert got == ref
    s = bag_summary(tmp_path / "blocks" / "run" / "bags" / "epoch_0000.mcap")
    assert s["complete"] and s["chunk_count"] >= 2  # the recorder flushed in the middle
    assert s["message_count"] == sum(len(_as_records(r)) for r in rollouts) + 1


@pytest.mark.parametrize("workers", [1, 2])
@pytest.mark.parametrize("clocks", [False, True], ids=["no_clock", "clock"])
@pytest.mark.parametrize("batch", [True, False], ids=["numpy", "add_message"])
def test_the_writer_writes_blocks_as_records_flushed_and_chunked(tmp_path, workers, clocks, batch):
    """A flush after every rollout and a small chunk size: the chunk ends agree too.

    Without mcap's chunk builder at hand (``add_message`` a message) blocks are written as
    their records.
    """
    rollouts = _epoch(workers, 40, 2, clocks, seed=11)
    files = {}
    for name, make in (("records", _as_records), ("blocks", _as_block)):
        path = tmp_path / name / "epoch_0001.mcap"
        with EpochBagWriter(path, {"epoch": 1}, chunk_size=9000) as bag:
            for topic, typ, qos in _bag_topics(workers, clocks):
                bag.add_topic(topic, typ, qos)
            if not batch and name == "blocks":
                bag._bulk = None
            bag.flush()  # before any message: no chunk may end there
            for args in rollouts:
                made = make(args)
                if name == "blocks":
                    bag.write_block(made)
                else:
                    bag.write_many(made)
                bag.flush()
            bag.write("/learning/noiseless_cost", b"\x00\x01\x00\x00", 5, publish_time_ns=7)
            bag.flush()  # after the last message too
        files[name] = path.read_bytes()
    assert files["blocks"] == files["records"]
    s = bag_summary(tmp_path / "blocks" / "epoch_0001.mcap")
    assert s["chunk_count"] > len(rollouts)  # chunks end at flushes and at the chunk size


def test_a_block_holds_the_records_in_their_order():
    """rollout_block's records, order and sizes are rollout_records', from rows or arrays."""
    for clocks in (False, True):
        args = _epoch(2, 9, 3, clocks)[3]
        block = _as_block(args)
        assert isinstance(block, RecordBlock)
        want = _as_records(args)
        assert block.records() == want
        head, stamps, steps, *rest = args
        arrays = [(topic, np.asarray(rows)) for topic, rows in steps]  # recorded messages
        assert _as_block((head, stamps, arrays, *rest)).records() == want
        assert block.data_bytes == sum(len(d) for _, d, _ in want)


def test_an_indexed_writer_and_a_plain_read_give_the_block_records(tmp_path):
    """An indexed bag takes blocks as records; a default bag reads back in log-time order."""
    rollouts = _epoch(2, 12, 2, True)
    want = sorted((r for a in rollouts for r in _as_records(a)), key=lambda r: r[2])
    for indexed in (False, True):
        path = tmp_path / f"epoch_{int(indexed)}.mcap"
        with EpochBagWriter(path, indexed=indexed) as bag:
            for topic, typ, qos in _bag_topics(2, True)[:-1]:
                bag.add_topic(topic, typ, qos)
            for args in rollouts:
                bag.write_block(_as_block(args))
        got = [(topic, data, t) for topic, _, t, data in read_raw(path)]
        assert sorted(got, key=lambda r: r[2]) == want
        if not indexed:
            assert got == want


def test_a_block_with_an_unregistered_topic_or_negative_time_is_refused(tmp_path):
    args = _epoch(1, 5, 2, False)[0]
    with EpochBagWriter(tmp_path / "a.mcap") as bag:
        with pytest.raises(KeyError, match="not registered"):
            bag.write_block(_as_block(args))
        for topic, typ, qos in _bag_topics(1, False):
            bag.add_topic(topic, typ, qos)
        block = _as_block(args)
        bad = dataclasses.replace(block, times=block.times - int(block.times[3]) - 1)
        with pytest.raises(ValueError, match="non-negative"):
            bag.write_block(bad)
        assert bag.message_count == 0


def test_message_rows_of_recorded_messages():
    """Recorded messages of one size become rows; of several sizes, None."""
    msgs = [bytes([i]) * 4 for i in range(3)]
    assert message_rows(msgs, 3).tolist() == [[i] * 4 for i in range(3)]
    assert message_rows(msgs + [b"x"], 4) is None
    assert message_rows(msgs, 4) is None


def _mixed_epoch(clocks):
    """Two workers' rollouts of other D and row kinds: template rows, recorded arrays."""
    rng, out = np.random.default_rng(5), []
    for rid, (w, k) in enumerate([(0, 0), (1, 0), (0, 1), (1, 1), (0, 2), (1, 2)]):
        t0 = (k * 41 + 1) * DT_NS + (DT_NS // 2 if w else 0)
        args = _rollout(w, rid, t0, 40, 2 + w, rng, clocks)
        if rid % 3 == 2:  # some rollouts' steps as recorded messages: (N, L) arrays
            head, stamps, steps, *rest = args
            args = (head, stamps, [(topic, np.asarray(rows)) for topic, rows in steps], *rest)
        out.append(args)
    return out


@pytest.mark.parametrize("clocks", [False, True], ids=["no_clock", "clock"])
def test_blocks_of_several_layouts_in_one_epoch_make_the_records_file(tmp_path, clocks):
    """Steps of other sizes and kinds (several arrays of rows in one epoch): the same file."""
    rollouts = _mixed_epoch(clocks)
    files = {}
    for name, make in (("records", _as_records), ("blocks", _as_block)):
        path = tmp_path / name / "epoch_0002.mcap"
        with EpochBagWriter(path, {"epoch": 2}, chunk_size=20_000) as bag:
            for topic, typ, qos in _bag_topics(2, clocks):
                bag.add_topic(topic, typ, qos)
            for i, args in enumerate(rollouts):
                made = make(args)
                bag.write_block(made) if name == "blocks" else bag.write_many(made)
                if i % 2:
                    bag.flush()
            bag.write("/learning/noiseless_cost", COST, 7 * DT_NS)  # among the steps
        files[name] = path.read_bytes()
    assert files["blocks"] == files["records"]
    got = [
        (topic, data, t) for topic, _, t, data in read_raw(tmp_path / "blocks" / "epoch_0002.mcap")
    ]
    want = sorted(
        [r for a in rollouts for r in _as_records(a)]
        + [("/learning/noiseless_cost", COST, 7 * DT_NS)],
        key=lambda r: r[2],
    )
    assert got == want
