"""A run's bags written from a BagLayout's prepared bytes are the files mcap's calls write.

The reference is EpochBagWriter without a layout: ``add_topic`` per topic and mcap's
``Writer`` for the header, records, summary and footer.  The same content goes through both
and the files are compared byte for byte; rosbags and mcap read the fast path's files.
"""

import json
from pathlib import Path

import numpy as np
import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from mcap.reader import make_reader
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy

from cpi2_ros.bags import BagLayout, EpochBagWriter, bag_summary, read_raw
from cpi2_ros.bags.layout import writer_state
from cpi2_ros.graph.recorder import EpochRecorder
from cpi2_ros.ros.learner_files import LEARNER_TOPICS, WORKER_TOPICS

RELIABLE = QoSProfile(depth=50, reliability=ReliabilityPolicy.RELIABLE)
LATCHED = QoSProfile(
    depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL
)


def _topics(steps: bool) -> list:
    """Return the learner's topics for two workers (with or without the per-step ones)."""
    out = []
    for w in (0, 1):
        out += [
            (f"/worker_{w}/{key}", typ, qos)
            for key, typ, qos in WORKER_TOPICS
            if steps or key in ("policy", "start", "done")
        ]
    return out + [(f"/{name}", typ, qos) for name, typ, qos in LEARNER_TOPICS]


def _epoch_records(topics, epoch: int, rollouts: int = 6) -> list[list[tuple[str, bytes, int]]]:
    """Per rollout: a message on every topic, at times that overlap between the workers."""
    rng = np.random.default_rng(epoch)
    out = []
    for r in range(rollouts):
        t0 = 1_000_000 * (epoch * 100 + r // 2 * 7 + r % 2 * 3)
        out.append(
            [
                (name, rng.bytes(int(rng.integers(4, 3000))), t0 + 10_000 * i)
                for i, (name, _, _) in enumerate(topics)
                if name.startswith(f"/worker_{r % 2}/") or r == rollouts - 1
            ]
        )
    return out


def _write(path, topics, epoch, layout, indexed, abort=False) -> Path:
    bag = EpochBagWriter(
        path, {"epoch": epoch, "task": "t"}, overwrite=True, indexed=indexed, layout=layout
    )
    assert bag._layout is layout  # the prepared bytes, or mcap's calls without a layout
    if layout is None:
        for name, typ, qos in topics:
            if name not in bag.topics:
                bag.add_topic(name, typ, qos)
    for records in _epoch_records(topics, epoch):
        bag.write_many(records)
        bag.flush()
    bag.add_metadata("extra", {"k": "v", "n": 3})
    bag.update_metadata({"noiseless_cost": 1.25, "rollout_costs": [0.5] * 6})
    if abort:
        return bag.abort(RuntimeError("stopped"))
    return bag.finish()()


@pytest.mark.parametrize("indexed", [False, True])
@pytest.mark.parametrize("steps", [False, True])
def test_layout_bags_equal_the_reference_bags(tmp_path, indexed, steps):
    topics = _topics(steps)
    layout = BagLayout(topics)
    for epoch in range(3):
        fast = _write(
            tmp_path / "fast" / f"epoch_{epoch:04d}.mcap", topics, epoch, layout, indexed
        )
        ref = _write(tmp_path / "ref" / f"epoch_{epoch:04d}.mcap", topics, epoch, None, indexed)
        assert fast.read_bytes() == ref.read_bytes()
        assert bag_summary(fast)["complete"]


def test_aborted_and_empty_layout_bags_equal_the_reference(tmp_path):
    topics = _topics(False)
    layout = BagLayout(topics)
    fast = _write(tmp_path / "a" / "epoch_0000.mcap", topics, 0, layout, False, abort=True)
    ref = _write(tmp_path / "b" / "epoch_0000.mcap", topics, 0, None, False, abort=True)
    assert fast.read_bytes() == ref.read_bytes()
    paths = []
    for folder, lay in (("c", layout), ("d", None)):
        bag = EpochBagWriter(tmp_path / folder / "epoch_0001.mcap", {"epoch": 1}, layout=lay)
        if lay is None:
            for name, typ, qos in topics:
                bag.add_topic(name, typ, qos)
        paths.append(bag.close())
    assert paths[0].read_bytes() == paths[1].read_bytes()
    assert sorted(bag_summary(paths[0])["topics"]) == sorted(name for name, _, _ in topics)


def test_topic_added_after_the_layout_falls_back_to_mcap(tmp_path):
    topics = _topics(False)
    extra = ("/extra", "std_msgs/msg/Float64", "reliable")
    paths = []
    for folder, lay in (("a", BagLayout(topics)), ("b", None)):
        bag = EpochBagWriter(tmp_path / folder / "epoch_0000.mcap", {"epoch": 0}, layout=lay)
        for name, typ, qos in ([] if lay else topics) + [extra]:
            bag.add_topic(name, typ, qos)
        bag.write("/extra", b"\x00\x01\x00\x00" + bytes(8), 5)
        bag.write(topics[0][0], b"abc", 3)
        paths.append(bag.close())
    assert paths[0].read_bytes() == paths[1].read_bytes()


def test_a_repeated_topic_is_registered_once_as_first_given():
    layout = BagLayout(
        [("/a", "std_msgs/msg/Float64", "reliable"), ("/a", "std_msgs/msg/String", "best_effort")]
    )
    assert [(e[0], e[1]) for e in layout.entries] == [("/a", "std_msgs/msg/Float64")]
    assert len(layout.schemas) == len(layout.channels) == 1


def test_layout_matches_the_same_topics_only():
    topics = [
        ("/a", "std_msgs/msg/Float64", {"depth": 3}),
        ("/b", "std_msgs/msg/Float64", RELIABLE),
    ]
    layout = BagLayout(topics)
    assert layout.matches(list(topics))
    assert layout.matches([("/a", "std_msgs/msg/Float64", {"depth": 3}), topics[1]])
    topics[0][2]["depth"] = 4  # a QoS dict changed in place is another QoS
    assert not layout.matches(topics)
    assert not layout.matches(topics[1:])
    assert not layout.matches([topics[0], ("/b", "std_msgs/msg/Float64", LATCHED)])
    from rclpy.duration import Duration

    deadline = {"sec": 1, "nsec": 5}
    both = [("/c", "std_msgs/msg/Float64", [RELIABLE, {"deadline": deadline}])]
    both.append(("/d", "std_msgs/msg/Float64", {"lifespan": Duration(seconds=2)}))
    layout = BagLayout(both)
    assert layout.matches(both)
    deadline["nsec"] = 6
    assert not layout.matches(both)


def test_writer_state_refuses_other_writer_options(tmp_path):
    from mcap.writer import Writer

    with open(tmp_path / "x.mcap", "wb") as fh:
        assert writer_state(Writer(fh)) is not None
        assert writer_state(Writer(fh, use_statistics=False)) is None
        assert writer_state(Writer(fh, enable_data_crcs=True)) is None
        assert writer_state(object()) is None


def _run_bags(out: Path, epochs, replace=()) -> dict[int, bytes]:
    topics = _topics(False)
    rec = EpochRecorder(out, {"algorithm": "cpi2", "seed": 0})
    rec.replace_bags = set(replace)
    for epoch in epochs:
        rec.open(epoch, topics)
        *rollouts, last = _epoch_records(topics, epoch)
        for records in rollouts:
            rec.write(epoch, records)
        rec.finish(epoch, last, {"noiseless_cost": 0.5 + epoch}, f"{epoch}\n", f"{epoch}")
    rec.close()
    return {e: (out / "bags" / f"epoch_{e:04d}.mcap").read_bytes() for e in epochs}


def test_recorder_bags_equal_the_reference_and_resume_replaces_them(tmp_path, monkeypatch):
    fast = _run_bags(tmp_path / "fast", range(3))
    resumed = _run_bags(tmp_path / "fast", [1, 2], replace=[1, 2])  # overwrite, as a resume
    monkeypatch.setattr(BagLayout, "start", lambda *args: False)  # mcap's calls
    ref = _run_bags(tmp_path / "ref", range(3))
    assert fast == ref
    assert resumed == {e: ref[e] for e in (1, 2)}


def test_layout_bags_read_with_rosbags_and_mcap(tmp_path):
    from rosbags.highlevel import AnyReader

    topics = _topics(True)
    path = _write(tmp_path / "epoch_0000.mcap", topics, 0, BagLayout(topics), False)
    written = sorted(
        (t, name, data) for records in _epoch_records(topics, 0) for name, data, t in records
    )
    with open(path, "rb") as fh:
        reader = make_reader(fh)
        got = [(m.log_time, c.topic, m.data) for _, c, m in reader.iter_messages()]
        assert reader.get_summary().statistics.message_count == len(written)
    assert sorted(got) == written
    assert sorted((t, name, bytes(d)) for name, _, t, d in read_raw(path)) == written
    with AnyReader([path]) as reader:
        seen = sorted(
            (t, c.topic, bytes(raw))
            for c, t, raw in reader.messages(connections=reader.connections)
        )
        assert {c.topic: c.msgtype for c in reader.connections} == {
            name: typ for name, typ, _ in topics
        }
    assert seen == written


_SCALARS = st.one_of(
    st.sampled_from(["", "y", "true", "False", "NULL", "~", "on", "007", "-0", "1e-05", "é"]),
    st.from_regex(r"-?[0-9]{1,4}(\.[0-9]{1,4})?", fullmatch=True),
    st.from_regex(r"[A-Za-z_][A-Za-z0-9_]{0,70}", fullmatch=True),
    st.lists(st.floats(allow_nan=False), max_size=40).map(json.dumps),
    st.lists(st.integers(-(10**12), 10**12), max_size=60).map(json.dumps),
    st.lists(st.floats(-1e300, 1e-300), max_size=4).map(
        lambda v: json.dumps(v).replace(" ", "  ")
    ),
    st.text(max_size=90),
)


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    custom=st.dictionaries(st.one_of(_SCALARS, st.sampled_from(["epoch", "seed"])), _SCALARS),
    name=st.one_of(st.just("epoch_0001.mcap"), st.text(max_size=20).map(lambda s: s + ".mcap")),
    distro=st.sampled_from(["kilted", "jazzy", "yes", "2"]),
)
@pytest.mark.slow
def test_formatted_rosbag2_metadata_equals_the_dump(custom, name, distro):
    """The document's keys after the topics, formatted by hand, are what yaml.dump writes."""
    from cpi2_ros.bags.rosbag2 import bag_info, serialized_metadata
    from cpi2_ros.bags.yaml_text import YAML_DUMPER as _YAML_DUMPER

    info = bag_info(name, (), 3, 10, 25, custom)
    info["ros_distro"] = distro
    plain = yaml.dump(info, Dumper=_YAML_DUMPER, default_flow_style=False, sort_keys=False)
    assert serialized_metadata(info, ()) == plain.strip()


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    custom=st.dictionaries(st.one_of(_SCALARS, st.sampled_from(["epoch", "seed"])), _SCALARS),
    name=st.one_of(st.just("epoch_0001.mcap"), st.text(max_size=20).map(lambda s: s + ".mcap")),
    counts=st.lists(st.integers(0, 10**6), min_size=9, max_size=9),
    times=st.one_of(st.none(), st.tuples(st.integers(0, 10**12), st.integers(0, 10**12))),
)
def test_bag_yaml_equals_the_metadata_of_bag_info(custom, name, counts, times):
    """The rosbag2 document formatted from the numbers is the one made from bag_info's dict."""
    from cpi2_ros.bags.rosbag2 import bag_info, bag_yaml, serialized_metadata
    from cpi2_ros.bags.writer import _TopicInfo

    topics = [_TopicInfo(*entry) for entry in BagLayout(_topics(False)).entries]
    for info, n in zip(topics, counts):
        info.count = n
    total = sum(counts) if times else 0
    lo, hi = (min(times), max(times)) if times else (None, None)
    want = serialized_metadata(bag_info(name, (), total, lo, hi, custom), topics)
    assert bag_yaml(name, topics, total, lo, hi, custom) == want


def test_learner_metadata_is_formatted_without_a_dump(monkeypatch):
    from cpi2_ros.bags import rosbag2, yaml_text

    custom = {"epoch": "12", "algorithm": "cpi2", "task": "via_point", "seed": "0"}
    custom |= {"noiseless_cost": "0.25", "task_achieved": "false", "rollouts_used": "72"}
    custom["rollout_costs"] = json.dumps([0.123456789] * 6)
    info = rosbag2.bag_info("epoch_0012.mcap", (), 21, 5, 90, custom)
    yaml_text.tail_yaml(info)  # the ros_distro line is dumped once per process
    dumps = []
    monkeypatch.setattr(
        yaml_text, "yaml_block", lambda d, f=yaml_text.yaml_block: dumps.append(d) or f(d)
    )
    assert yaml_text.tail_yaml(info) is not None
    assert dumps == []
    custom["rollout_costs"] = "[NaN]"  # not formatted here: dumped
    assert yaml_text.tail_yaml(rosbag2.bag_info("epoch_0012.mcap", (), 1, 5, 5, custom))
    assert dumps == [{"custom_data": {"rollout_costs": "[NaN]"}}]


@pytest.mark.parametrize("indexed", [False, True])
def test_layout_bags_equal_mcap_writing_to_the_file_itself(tmp_path, monkeypatch, indexed):
    """The reference without FileStream too: mcap's Writer on a BufferedWriter of the file."""
    import io

    from cpi2_ros.bags import layout

    topics = _topics(True)
    fast = _write(tmp_path / "a" / "epoch_0001.mcap", topics, 1, BagLayout(topics), indexed)
    monkeypatch.setattr(layout, "FileStream", lambda fh, limit=0: io.BufferedWriter(fh))
    ref = _write(tmp_path / "b" / "epoch_0001.mcap", topics, 1, None, indexed)
    assert fast.read_bytes() == ref.read_bytes()


def test_file_stream_counts_holds_and_writes(tmp_path):
    from cpi2_ros.bags.layout import FileStream

    with open(tmp_path / "f", "wb") as fh:
        s = FileStream(fh, limit=10)
        s.write(b"abc")
        s.write(bytearray(b"de"))
        assert s.tell() == 5 and fh.tell() == 0  # held
        s.write(b"0123456789")  # past the limit: handed to the file
        assert fh.tell() == 15
        s.write(b"xy")
        s.flush()
        assert s.tell() == 17
        assert (tmp_path / "f").read_bytes() == b"abcde0123456789xy"


@pytest.mark.parametrize("takes", [None, 0, 4, 11])
def test_file_stream_hands_its_parts_to_an_unbuffered_file_at_once(tmp_path, monkeypatch, takes):
    """Parts go to a raw file in one writev; what a short writev leaves is written after."""
    import os

    from cpi2_ros.bags import layout

    if takes is not None:  # a writev that takes only the first bytes
        monkeypatch.setattr(
            layout, "_WRITEV", lambda fd, parts: os.write(fd, b"".join(parts)[:takes])
        )
    with open(tmp_path / "f", "wb", buffering=0) as fh:
        s = layout.FileStream(fh, limit=100)
        for part in (b"abc", b"", b"defgh", b"0123456789"):
            s.write(part)
        s.flush()
        assert s.tell() == 18
    assert (tmp_path / "f").read_bytes() == b"abcdefgh0123456789"


def test_file_stream_writes_everything_to_a_file_that_takes_a_part_a_call():
    from cpi2_ros.bags.layout import FileStream

    class Raw:  # an unbuffered file may write fewer bytes than given
        def __init__(self):
            self.data = bytearray()

        def write(self, data):
            self.data += bytes(data[:3])
            return min(3, len(data))

        def flush(self):
            pass

    raw = Raw()
    s = FileStream(raw, limit=4)
    s.write(b"abcde")
    s.write(b"fghijklm")
    s.flush()
    assert bytes(raw.data) == b"abcdefghijklm" and s.tell() == 13


def _write_level(path, topics, layout, indexed: bool, level) -> Path:
    """Write an epoch of compressible messages at zstd ``level`` (None: mcap's own calls)."""
    bag = EpochBagWriter(
        path, {"epoch": 0}, overwrite=True, indexed=indexed, layout=layout, level=level
    )
    if layout is None:
        for name, typ, qos in topics:
            bag.add_topic(name, typ, qos)
    for r in range(6):
        bag.write_many(
            [
                (name, bytes(range(i % 7, i % 7 + 60)) * (20 + r), 1_000 * (10 * r + i))
                for i, (name, _, _) in enumerate(topics)
            ]
        )
        bag.flush()
    return bag.finish()()


@pytest.mark.parametrize("indexed", [False, True])
def test_chunks_at_another_zstd_level_hold_the_same_messages(tmp_path, indexed, monkeypatch):
    import cpi2_ros.bags.layout as layout_module

    topics = _topics(False)
    layout = BagLayout(topics)
    ref = _write_level(tmp_path / "ref" / "epoch_0000.mcap", topics, None, indexed, None)
    monkeypatch.setattr(layout_module, "MCAP_ZSTD_LEVEL", None)  # level 3 by zstd_chunks too
    for folder, lay in (("a", layout), ("b", None)):
        same = _write_level(tmp_path / folder / "epoch_0000.mcap", topics, lay, indexed, 3)
        assert same.read_bytes() == ref.read_bytes()
    fast = _write_level(tmp_path / "c" / "epoch_0000.mcap", topics, layout, indexed, 1)
    slow = _write_level(tmp_path / "d" / "epoch_0000.mcap", topics, None, indexed, 1)
    assert fast.read_bytes() == slow.read_bytes() != ref.read_bytes()
    assert list(read_raw(fast)) == list(read_raw(ref))
    s = bag_summary(fast)
    assert s["complete"] and s["chunk_compression"] == ["zstd"] and s["chunk_count"] == 6
    with open(fast, "rb") as fh:
        got = [(c.topic, m.log_time, m.data) for _, c, m in make_reader(fh).iter_messages()]
    assert got == [(n, t, d) for n, _, t, d in read_raw(ref)]


def test_an_unindexed_layout_bag_writes_its_file_without_mcaps_writer(tmp_path):
    """Opened, it has no Writer; a flush writes its start, the finish the rest: no Writer.

    A dropped one names its epoch.
    """
    topics = _topics(False)
    layout = BagLayout(topics)
    bag = EpochBagWriter(tmp_path / "epoch_0000.mcap", {"epoch": 0}, layout=layout)
    assert bag._writer is None and bag.partial_path.exists() and bag.topics
    bag.write_many(_epoch_records(topics, 0)[0])
    bag.update_metadata({"noiseless_cost": 2.0})
    assert bag._writer is None
    bag.flush()
    assert bag._writer is None and bag.partial_path.stat().st_size > 0
    dropped = EpochBagWriter(tmp_path / "epoch_0001.mcap", {"epoch": 1}, layout=layout)
    partial = dropped.partial_path
    del dropped  # abandoned: its .partial is closed with the opening metadata
    s = bag_summary(partial)
    assert s["complete"] is False and s["metadata"]["cpi2_epoch_start"] == {"epoch": "1"}
    assert bag_summary(bag.close())["metadata"]["cpi2_epoch_start"] == {"epoch": "0"}
    assert bag._writer is None


@settings(max_examples=100, deadline=None)
@given(data=st.binary(max_size=70000), start=st.integers(0, 2**32 - 1))
def test_the_chunks_crc_is_zlibs(data, start):
    """The CRC-32 the chunks and the summary take (ISA-L's when installed) is zlib's."""
    import zlib

    from cpi2_ros.bags import layout

    assert layout.crc32(data) == zlib.crc32(data)
    assert layout.crc32(data, start) == zlib.crc32(data, start)


@pytest.mark.parametrize(
    ("flushes", "layout"),
    [((), "mC"), ((0,), "mC"), ((6,), "Cm"), ((3,), "CmC"), ((3, 6), "CCm"), ((0, 2, 4), "CCmC")],
)
def test_a_flush_ends_a_chunk_of_the_held_messages_there(tmp_path, flushes, layout):
    """A chunk ends at each flush() between or after the held messages; the last at the finish.

    ``layout``: the file's chunks (C) and its finishing metadata records (m) in order.
    """
    from mcap.records import Chunk, Metadata
    from mcap.stream_reader import StreamReader

    topics = _topics(False)
    records = [(topics[0][0], bytes([k]) * 40, 1000 * k) for k in range(6)]  # in time order
    bag = EpochBagWriter(tmp_path / "epoch_0001.mcap", {"epoch": 1}, layout=BagLayout(topics))
    for k, record in enumerate(records):
        if k in flushes:
            bag.flush()
        bag.write_many([record])
    if len(records) in flushes:
        bag.flush()
    with open(bag.close(), "rb") as fh:
        got = "".join(
            "C" if type(r) is Chunk else "m"
            for r in StreamReader(fh, emit_chunks=True).records
            if type(r) is Chunk or (type(r) is Metadata and r.name == "rosbag2")
        )
    assert got == layout


def test_a_layout_bag_whose_writer_cannot_be_made_raises_that_error(tmp_path, monkeypatch):
    """The error of making mcap's Writer at the finish is the one the commit raises.

    Uncompressed chunks: a zstd bag of a layout is written without the Writer.
    """
    from cpi2_ros.bags import writer

    path = tmp_path / "epoch_0000.mcap"
    layout = BagLayout(_topics(False))
    bag = EpochBagWriter(path, {"epoch": 0}, layout=layout, compression="none")
    errors = iter([OSError("first"), RuntimeError("again")])

    def refuse(*args, **kwargs):
        raise next(errors)

    monkeypatch.setattr(writer, "McapWriter", refuse)
    commit = bag.seal()
    with pytest.raises(OSError, match="first"):
        commit()
    assert bag.closed and not path.exists() and bag.abort() == bag.partial_path
