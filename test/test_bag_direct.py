"""An unindexed layout bag written without mcap's Writer is the file the Writer writes.

The direct path (:class:`~cpi2_ros.bags.direct.DirectFile`: the layout's records, the chunks,
the metadata records and the summary as bytes) against the same writer made to take mcap's
``Writer`` (``available`` False): the same epochs through both, byte for byte, over layouts
with and without per-step topics, D = 1, 2 and 3, record blocks and single records, empty
epochs, metadata of every kind, chunks ending at flushes and at the chunk size, aborts, extra
metadata records and a topic registered after a flush.
"""

import numpy as np
import pytest
from test_bag_blocks import _as_block, _as_records, _bag_topics, _epoch, _learner_records
from test_bag_prepared import _epoch_records, _topics

from cpi2_ros.bags import BagLayout, EpochBagWriter, bag_summary, read_raw
from cpi2_ros.bags import direct as direct_module
from cpi2_ros.bags import writer as writer_module
from cpi2_ros.graph.recorder import ZSTD_LEVEL

METADATA = [
    {},
    {"epoch": 3, "task": "via-points"},
    {"text": "ünïcødé ✓", "list": [1.5, 2, None], "nested": {"a": [True, False]}, "": ""},
    {f"key_{i}": "x" * i for i in range(40)},
]


def _bag(path, layout, metadata, chunk_size, level, direct: bool, monkeypatch):
    """Open an unindexed bag of ``layout``, direct or through mcap's Writer."""
    with monkeypatch.context() as m:
        if not direct:
            m.setattr(writer_module, "available", lambda make: False)
        bag = EpochBagWriter(
            path, metadata, overwrite=True, layout=layout, chunk_size=chunk_size, level=level
        )
    assert (bag._direct is not None) is direct
    return bag


def _both(tmp_path, monkeypatch, fill, layout, metadata=None, chunk_size=1 << 20, level=None):
    """Write one bag both ways with ``fill(bag)``; return the two files' bytes."""
    files = []
    for direct in (True, False):
        path = tmp_path / ("direct" if direct else "writer") / "epoch_0007.mcap"
        bag = _bag(path, layout, metadata, chunk_size, level, direct, monkeypatch)
        made = fill(bag)
        files.append((made or path).read_bytes())
        assert (bag._writer is None) is direct or bag._direct is None
    return files


def _finish(bag, update=None):
    bag.update_metadata(update or {"noiseless_cost": 1.25, "rollout_costs": [0.5, 0.25]})
    bag.finish()()


@pytest.mark.parametrize("steps", [False, True])
@pytest.mark.parametrize("metadata", METADATA)
def test_direct_bags_equal_the_writers_over_layouts_and_metadata(
    tmp_path, monkeypatch, steps, metadata
):
    topics = _topics(steps)
    layout = BagLayout(topics)

    def fill(bag):
        for records in _epoch_records(topics, 2):
            bag.write_many(records)
        _finish(bag, metadata)

    direct, writer = _both(tmp_path, monkeypatch, fill, layout, metadata)
    assert direct == writer
    s = bag_summary(tmp_path / "direct" / "epoch_0007.mcap")
    assert s["complete"] and s["chunk_count"] == 1


@pytest.mark.parametrize("D", [1, 2, 3])
@pytest.mark.parametrize("workers", [1, 2])
@pytest.mark.parametrize("flush", ["none", "rollout", "twice"])
def test_direct_bags_equal_the_writers_with_blocks_cuts_and_chunk_sizes(
    tmp_path, monkeypatch, D, workers, flush
):
    """Record blocks and records, flushes that end chunks, chunks that end at their size."""
    rollouts = _epoch(workers, 60, D, clocks=True, seed=D)
    layout = BagLayout(_bag_topics(workers, True))
    for chunk_size in (1 << 20, 7000):
        for k, make in enumerate((_as_block, _as_records)):

            def fill(bag, make=make):
                if flush == "twice":
                    bag.flush()  # before any message
                for i, args in enumerate(rollouts):
                    made = make(args)
                    bag.write_block(made) if make is _as_block else bag.write_many(made)
                    if flush == "rollout" or (flush == "twice" and i == 2):
                        bag.flush()
                bag.write_many(_learner_records(rollouts))
                _finish(bag)

            direct, writer = _both(
                tmp_path / f"{chunk_size}_{k}", monkeypatch, fill, layout, {"epoch": 7}, chunk_size
            )
            assert direct == writer
    s = bag_summary(tmp_path / "7000_0" / "direct" / "epoch_0007.mcap")
    assert s["complete"] and s["chunk_count"] > len(rollouts) // 2


@pytest.mark.parametrize("level", [None, 1, ZSTD_LEVEL])
@pytest.mark.parametrize("flushed", [False, True])
def test_empty_direct_bags_equal_the_writers(tmp_path, monkeypatch, level, flushed):
    """No message: no chunk, zero times in the statistics; the same at any zstd level."""
    layout = BagLayout(_topics(True))

    def fill(bag):
        if flushed:
            bag.flush()
        _finish(bag)

    direct, writer = _both(tmp_path, monkeypatch, fill, layout, {"epoch": 7}, level=level)
    assert direct == writer
    s = bag_summary(tmp_path / "direct" / "epoch_0007.mcap")
    assert s["complete"] and s["message_count"] == 0 and s["chunk_count"] == 0


@pytest.mark.parametrize("flushed", [False, True])
def test_aborted_direct_bags_and_extra_metadata_equal_the_writers(tmp_path, monkeypatch, flushed):
    topics = _topics(False)
    layout = BagLayout(topics)

    def fill(bag):
        records = _epoch_records(topics, 4)
        bag.write_many(records[0])
        if flushed:
            bag.flush()
        bag.add_metadata("extra", {"k": "v", "n": 3})
        bag.write_many(records[1])
        return bag.abort(RuntimeError("stopped"))

    direct, writer = _both(tmp_path, monkeypatch, fill, layout, {"epoch": 7})
    assert direct == writer
    s = bag_summary(tmp_path / "direct" / "epoch_0007.mcap.partial")
    assert s["complete"] is False and s["metadata"]["extra"] == {"k": "v", "n": "3"}


@pytest.mark.parametrize("metadata", [False, True])
def test_a_topic_added_after_a_flush_goes_on_with_mcaps_writer(tmp_path, monkeypatch, metadata):
    """The direct file's start is kept: the Writer takes the header and metadata as written."""
    topics = _topics(False)
    layout = BagLayout(topics)
    extra = ("/extra", "std_msgs/msg/Float64", "reliable")

    def fill(bag):
        bag.write(topics[0][0], b"abc", 3)
        bag.flush()
        if metadata:
            bag.add_metadata("extra", {"k": "v"})
        bag.add_topic(*extra)
        assert bag._direct is None and bag._writer is not None
        bag.write("/extra", b"\x00\x01\x00\x00" + bytes(8), 5)
        bag.flush()
        _finish(bag)

    direct, writer = _both(tmp_path, monkeypatch, fill, layout, {"epoch": 7})
    assert direct == writer
    path = tmp_path / "direct" / "epoch_0007.mcap"
    assert ("extra" in bag_summary(path)["metadata"]) is metadata
    assert [(t, d) for t, _, _, d in read_raw(path)] == [
        (topics[0][0], b"abc"),
        ("/extra", b"\x00\x01\x00\x00" + bytes(8)),
    ]


def test_the_direct_path_needs_the_writer_state_the_layout_reads(tmp_path, monkeypatch):
    """An mcap whose Writer keeps its state elsewhere: the bags take the Writer."""
    monkeypatch.setattr(direct_module, "_AVAILABLE", [])
    assert direct_module.available(writer_module.McapWriter) is True
    monkeypatch.setattr(direct_module, "_AVAILABLE", [])
    monkeypatch.setattr(direct_module._layout, "writer_state", lambda writer: None)
    assert direct_module.available(writer_module.McapWriter) is False
    bag = EpochBagWriter(tmp_path / "epoch_0000.mcap", layout=BagLayout(_topics(False)))
    assert bag._direct is None and bag._writer is None
    bag.abort()


def test_direct_bags_read_back_the_messages(tmp_path):
    rollouts = _epoch(2, 30, 2, clocks=False, seed=5)
    layout = BagLayout(_bag_topics(2, False))
    with EpochBagWriter(tmp_path / "epoch_0000.mcap", {"epoch": 0}, layout=layout) as bag:
        assert bag._direct is not None
        records = [r for args in rollouts for r in _as_records(args)]
        bag.write_many(records)
    got = list(read_raw(tmp_path / "epoch_0000.mcap"))
    want = sorted(records, key=lambda r: r[2])  # a stable sort by log time
    assert [(t, d, s) for t, _, s, d in got] == [(t, d, s) for t, d, s in want]
    assert np.all(np.diff([s for _, _, s, _ in got]) >= 0)


def test_a_chunk_whose_buffer_another_took_raises(tmp_path):
    """Two chunks written at once on one thread: the first to end finds the other's records."""
    import io

    from cpi2_ros.bags.layout import FileStream

    layout = BagLayout(_topics(False))
    files = [
        direct_module.DirectFile(FileStream(io.BytesIO()), layout, b"", 1 << 20, 3)
        for _ in range(2)
    ]
    for f in files:
        f.start("cpi2_epoch_start", {})
    first, second = (f.builder.record_writer for f in files)
    first.write(b"a" * 10)
    second.write(b"b" * 10)
    with pytest.raises(RuntimeError, match="two at once"):
        first.end()
    with second.end() as data:
        assert bytes(data) == layout.chunk_records + b"b" * 10
