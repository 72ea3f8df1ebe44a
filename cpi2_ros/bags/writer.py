"""Write one epoch's MCAP bag atomically: :class:`EpochBagWriter`.

The writer writes ``PATH.partial`` and only renames it to ``PATH`` (``…/bags/epoch_NNNN.mcap``)
in :meth:`EpochBagWriter.close`, after finishing the MCAP summary, flushing and fsyncing, so
that a finished-looking bag is always a complete one.  The file follows the MCAP ``ros2``
profile as rosbag2_storage_mcap (Jazzy/Kilted) produces it (the rosbag2 parts are in
:mod:`cpi2_ros.bags.rosbag2`):

* header profile ``ros2``; zstd-compressed chunks with CRCs; a summary with the schemas,
  channels, statistics (message counts per channel, first and last log time), metadata
  indexes and summary offsets;
* by default (``indexed=False``) no message index and no chunk index records: the messages
  are held until the bag is finished and written sorted by log time (a stable sort: messages
  of one time keep their write order), so readers scan the chunks linearly and get them in
  log-time order.  The indexes cost 16 bytes per message, uncompressed, more than a
  per-step message compresses to; what they buy is seeking (a start offset or a time window
  read without decompressing the chunks before it) and time-ordered reads of files written
  out of order.  A chunk still ends at a :meth:`~EpochBagWriter.flush` where the sort keeps
  what was written before it in front (one worker's rollouts), so a truncated bag recovers
  whole rollouts.  ``indexed=True`` writes the indexes, and each chunk when it fills or at
  :meth:`~EpochBagWriter.flush`;
* one ``ros2msg`` schema per type and one ``cdr`` channel per topic, with the rosbag2 channel
  metadata (offered QoS profiles, type hash);
* a metadata record ``rosbag2`` (``serialized_metadata``: the ``BagMetadata`` YAML, whose
  ``custom_data`` holds the epoch metadata);
* metadata records ``cpi2_epoch_start`` (the string key/values passed as ``metadata``,
  written at once, so that a bag cut short by a crash still says what it is), ``cpi2_epoch``
  (the same merged with those of every :meth:`~EpochBagWriter.update_metadata` call, written
  once, when the bag is finished or aborted; a bag with several records of a name is read with
  them merged in file order) and ``cpi2_status`` (``complete: "true"`` on close, ``"false"``
  plus ``error`` on abort; ``indexed``: ``"true"`` or ``"false"``, the layout above).  A
  ``.partial`` left by a killed process has only the first, and, if it was written
  ``indexed``, the chunks flushed so far.

A run's bags share their header and their schema and channel records: given a
:class:`~cpi2_ros.bags.BagLayout`, the writer writes those, its summary and its metadata records
as prepared bytes (:mod:`cpi2_ros.bags.layout`; the same file as mcap's own calls write).
Unindexed, such a bag writes nothing before its first :meth:`~EpochBagWriter.flush` or its
finish (its open is the checks, the ``.partial`` and the topics' counters), and with zstd
chunks it writes the whole file without mcap's ``Writer``
(:class:`~cpi2_ros.bags.direct.DirectFile`, the same bytes); a topic added to it makes the
Writer, which goes on from what was written.

Messages are written as the raw CDR bytes that rclpy raw subscriptions deliver
(:meth:`~EpochBagWriter.write`), serialized from message objects
(:meth:`~EpochBagWriter.write_message`, the only use of rclpy here, imported when called), or
as numpy blocks of records (:meth:`~EpochBagWriter.write_block`, :mod:`cpi2_ros.bags.blocks`).
Only whole chunks reach the disk: with ``indexed=True``, call :meth:`~EpochBagWriter.flush`
at rollout boundaries so that a crash loses at most the rollout in progress; without indexes
a crash loses the messages of the bag (the learner runs that epoch again on a resume anyway).

:meth:`~EpochBagWriter.close` is :meth:`~EpochBagWriter.finish` (the file written) and its
commit (fsync and rename); :meth:`~EpochBagWriter.seal` leaves the writing too (the held
messages' sort, the chunks' compression, the summary) to the commit it returns
(:class:`BagCommit`), for a caller that runs it on another thread.

The module is over 500 lines: it is one class, most of it the numpydoc of its public methods,
and the batch path of :meth:`~EpochBagWriter.write_many` (two functions that work on mcap's
writer, kept beside their one caller); it stays whole rather than be split.
"""

from __future__ import annotations

import io
import json
import os
import struct
import threading
from collections.abc import Callable, Mapping
from operator import itemgetter
from pathlib import Path
from typing import Any

from mcap.opcode import Opcode
from mcap.records import MessageIndex
from mcap.writer import LIBRARY_IDENTIFIER as MCAP_LIBRARY
from mcap.writer import CompressionType, IndexType
from mcap.writer import Writer as McapWriter

from msg_helpers.schema import type_name_of

from . import layout as _layout
from .direct import DirectFile, available
from .blocks import HeldBlock, RecordBlock, add_held
from .layout import BagLayout
from .rosbag2 import bag_info, bag_yaml, channel_metadata, schema_record

__all__ = [
    'BAG_METADATA_NAME',
    'PARTIAL_SUFFIX',
    'START_METADATA_NAME',
    'STATUS_METADATA_NAME',
    'BagCommit',
    'EpochBagWriter',
]

#: Name of the MCAP metadata record holding the writer's ``metadata`` dict, final values.
BAG_METADATA_NAME = 'cpi2_epoch'
#: Name of the MCAP metadata record holding the ``metadata`` dict the bag was opened with.
START_METADATA_NAME = 'cpi2_epoch_start'
#: Name of the MCAP metadata record marking a bag complete or aborted.
STATUS_METADATA_NAME = 'cpi2_status'
#: Suffix of a bag that is being written, or was aborted.
PARTIAL_SUFFIX = '.partial'

try:
    from importlib.metadata import version as _pkg_version

    _VERSION = _pkg_version('cpi2_ros')
except Exception:  # noqa: BLE001 - not installed as a distribution
    _VERSION = '0.1.0'
LIBRARY = f'cpi2_ros/{_VERSION} {MCAP_LIBRARY}'
# The summary keeps the metadata indexes: readers find the rosbag2 and cpi2 records by them.
_UNINDEXED = IndexType.ATTACHMENT | IndexType.METADATA


def _json_default(value):
    if hasattr(value, 'tolist'):
        return value.tolist()
    return str(value)


# one encoder for every call: json.dumps with options makes a new one each time
_JSON = json.JSONEncoder(sort_keys=True, default=_json_default)
_BOOL_TEXT = {True: 'true', False: 'false'}
_COMPRESSIONS = {
    'zstd': CompressionType.ZSTD,
    'lz4': CompressionType.LZ4,
    'none': CompressionType.NONE,
}


def _plain_bag_name(name) -> bool:
    """Return True for a str path to a ``.mcap`` file that ``str(Path(name))`` leaves as it is.

    No empty or ``.`` parts, no trailing separator, a file name that is not a dot file:
    the learner's bag paths.  Any other is taken through Path.
    """
    return (
        type(name) is str
        and name.endswith('.mcap')
        and not name.startswith('.')
        and '//' not in name
        and '/.' not in name
        and os.sep == '/'
    )


def _metadata_strings(data: Mapping | None) -> dict[str, str]:
    """MCAP metadata is str -> str: keep strings, JSON-encode anything else."""
    out = {}
    for key, value in (data or {}).items():
        kind = type(value)
        if kind is str:
            text = value
        elif kind is int:
            text = int.__repr__(value)  # what json writes for an int
        elif kind is bool:
            text = _BOOL_TEXT[value]
        elif isinstance(value, str):
            text = value
        else:
            text = _JSON.encode(value)
        out[key if type(key) is str else str(key)] = text
    return out


_LOG_TIME = itemgetter(0)  # of a held message

#: A Message record up to its data: opcode, record length, channel id, sequence, log and
#: publish time.
_MESSAGE_HEAD = struct.Struct('<BQHIQQ')
_MESSAGE_FIELDS = _MESSAGE_HEAD.size - 9  # what the record length counts besides the data


def _add_messages(state: tuple, records, index: bool = True) -> None:
    """Append ``(log_time, channel_id, data, publish_time, sequence)`` records as ``add_message``.

    The same records, message index entries, statistics and chunk ends (a chunk ends once it
    holds more than the chunk size), so the file is byte for byte the same.  ``index=False``
    keeps no message index entries, for a writer that writes none (unindexed).  ``state`` is
    :func:`~cpi2_ros.bags.layout.chunk_state`'s.  The counters live in locals and are stored
    back before a chunk ends and at the end.
    """
    builder, stats, chunk_size, finalize = state
    pack, fields, opcode = _MESSAGE_HEAD.pack, _MESSAGE_FIELDS, Opcode.MESSAGE
    counts, indices = stats.channel_message_counts, builder.message_indices
    s_n, s_lo, s_hi = stats.message_count, stats.message_start_time, stats.message_end_time
    b_n, b_lo, b_hi = builder.num_messages, builder.message_start_time, builder.message_end_time
    appends: dict[int, Callable] = {}  # per channel: its message index's records.append
    parts: list[bytes] = []
    offset = builder.record_writer.count
    for t, cid, data, publish, seq in records:
        if s_n == 0 or t < s_lo:
            s_lo = t
        if t > s_hi:
            s_hi = t
        s_n += 1
        counts[cid] += 1
        if b_n == 0 or t < b_lo:
            b_lo = t
        if t > b_hi:
            b_hi = t
        b_n += 1
        if index:
            add = appends.get(cid)
            if add is None:
                entries = indices.get(cid)
                if entries is None:
                    entries = indices[cid] = MessageIndex(channel_id=cid, records=[])
                add = appends[cid] = entries.records.append
            add((t, offset))
        size = len(data)
        parts.append(pack(opcode, fields + size, cid, seq, t, publish))
        parts.append(data)
        offset += fields + 9 + size
        if offset > chunk_size:
            stats.message_count, stats.message_start_time, stats.message_end_time = s_n, s_lo, s_hi
            builder.num_messages, builder.message_start_time, builder.message_end_time = (
                b_n,
                b_lo,
                b_hi,
            )
            builder.record_writer.write(b''.join(parts))
            parts.clear()
            finalize()  # resets the builder: its indexes, counts and times
            appends.clear()
            b_n, b_lo, b_hi = (
                builder.num_messages,
                builder.message_start_time,
                builder.message_end_time,
            )
            offset = builder.record_writer.count
    stats.message_count, stats.message_start_time, stats.message_end_time = s_n, s_lo, s_hi
    builder.num_messages, builder.message_start_time, builder.message_end_time = b_n, b_lo, b_hi
    builder.record_writer.write(b''.join(parts))


def _numbered(checked) -> list[tuple[int, int, bytes, int, int]]:
    """Return checked ``(topic info, data, log_time)`` records numbered per topic for mcap."""
    out = []
    append = out.append
    for info, data, t in checked:
        info.sequence += 1
        info.count += 1
        append((t, info.channel_id, data, t, info.sequence & 0xFFFFFFFF))
    return out


class _TopicInfo:
    __slots__ = (
        'name',
        'type_name',
        'channel_id',
        'qos',
        'qos_text',
        'type_hash',
        'count',
        'sequence',
        'msg_class',
    )

    def __init__(self, name, type_name, channel_id, qos, qos_text, type_hash_):
        self.name = name
        self.type_name = type_name
        self.channel_id = channel_id
        self.qos = qos
        self.qos_text = qos_text
        self.type_hash = type_hash_
        self.count = 0
        self.sequence = 0
        self.msg_class = None


class EpochBagWriter:
    """Write one epoch's messages to an MCAP bag, atomically.

    Parameters
    ----------
    path : str or os.PathLike
        Final path, ending in ``.mcap``. Data goes to ``path + ".partial"``
        (replacing a stale one from an earlier crash) until :meth:`close`.
    metadata : dict, optional
        Epoch metadata (non-str values JSON-encoded), written at once as the
        ``cpi2_epoch_start`` metadata record and, with the updates, when the
        bag is finished as the ``cpi2_epoch`` record and as rosbag2
        ``custom_data``.
    overwrite : bool, optional
        Replace an existing finished bag at ``path``. Default False.
    chunk_size : int, optional
        Uncompressed bytes after which a chunk is compressed and written.
    compression : {"zstd", "lz4", "none"}, optional
        Chunk compression, zstd by default.
    indexed : bool, optional
        Write message indexes and chunk indexes, and each chunk as it fills. Default False:
        hold the messages and write them sorted by log time when the bag is finished (or
        aborted), without those indexes (see the module's docstring).
    layout : BagLayout, optional
        Topics to register at once, as :meth:`add_topic` would, in their order; the records
        a run's bags share are then written as the layout's bytes (the same file).
    level : int, optional
        The zstd level of the chunks (default: mcap's, 3).  Lower levels cost less CPU for
        a slightly larger file (:func:`~cpi2_ros.bags.layout.zstd_chunks`).

    Raises
    ------
    FileExistsError
        If ``path`` exists and ``overwrite`` is False.
    ValueError
        If ``path`` does not end in ``.mcap``.

    Notes
    -----
    As a context manager, a normal exit calls :meth:`close`; an exception
    calls :meth:`abort`, which finishes the ``.partial`` file as far as
    possible (so that it can be read and recovered), marks it
    ``cpi2_status.complete = "false"``, never renames it, and re-raises.
    Methods are thread-safe.
    """

    def __init__(
        self,
        path,
        metadata: Mapping | None = None,
        *,
        overwrite: bool = False,
        chunk_size: int = 1024 * 1024,
        compression: str = 'zstd',
        indexed: bool = False,
        layout: BagLayout | None = None,
        level: int | None = None,
    ):
        name = os.fspath(path)
        self._path: Path | None = None  # made when asked for: a Path costs more than the open
        if not _plain_bag_name(name):  # one that Path would spell otherwise, or not a .mcap
            self._path = Path(name)
            if self._path.suffix != '.mcap':
                raise ValueError(f'bag path must end in .mcap, got {str(self._path)!r}')
            name = str(self._path)  # os calls on the str: a Path's cost more than the syscall
        if not overwrite and os.path.exists(name):
            raise FileExistsError(f'refusing to overwrite finished bag {name!r}')
        if compression not in _COMPRESSIONS:
            raise ValueError(f'compression must be one of {sorted(_COMPRESSIONS)}')
        self._name, self._partial = name, name + PARTIAL_SUFFIX
        partial = self._partial
        self.overwrite = overwrite
        self.compression = compression
        self.metadata = _metadata_strings(metadata)
        self.indexed = bool(indexed)
        # without indexes: (log_time, channel_id, data, publish_time, sequence) until finished
        self._held: list[tuple[int, int, bytes, int, int]] | None = None if indexed else []
        self._cuts: set[int] = set()  # len(self._held) at each flush(): where a chunk may end
        self._lock = threading.RLock()
        self._topics: dict[str, _TopicInfo] = {}
        self._schemas: dict[str, int] = {}
        self._start_ns: int | None = None
        self._end_ns: int | None = None
        self._count = 0
        self._state = 'open'
        # unbuffered: the FileStream below holds what is written and hands it over in one call
        try:  # the folder is made when missing (a mkdir each bag cost as much as the open)
            self._fh = open(partial, 'wb', buffering=0)  # noqa: SIM115 - closed in close()/abort()
        except FileNotFoundError:
            os.makedirs(os.path.dirname(name) or '.', exist_ok=True)
            self._fh = open(partial, 'wb', buffering=0)  # noqa: SIM115
        # indexed, a chunk reaches the file as it is written, as through a BufferedWriter;
        # unindexed, nothing is written between flush() calls but the finish, in one write
        self._stream = _layout.FileStream(self._fh, io.DEFAULT_BUFFER_SIZE if indexed else 1 << 22)
        self._writer: McapWriter | None = None
        self._fast = self._bulk = self._direct = None
        self._layout, self._options = layout, (chunk_size, compression, level)
        self._start_metadata = dict(self.metadata)  # update_metadata changes self.metadata
        if layout is not None and not indexed:
            # Nothing reaches the file before a flush() or the finish, and with zstd the file
            # is written without mcap's Writer (DirectFile); else the Writer is made then
            # (:meth:`_mcap`), off the caller's thread when the finish is a commit's.
            self._topics = {entry[0]: _TopicInfo(*entry) for entry in layout.entries}
            self._schemas = dict(layout.schema_ids)
            if compression == 'zstd' and available(self._new_writer):
                self._direct = DirectFile(
                    self._stream,
                    layout,
                    layout.header('ros2', LIBRARY),
                    chunk_size,
                    _layout.MCAP_ZSTD_LEVEL if level is None else level,
                )
        else:
            try:
                self._mcap()
            except BaseException:
                self._fh.close()
                raise

    def _new_writer(self, stream) -> McapWriter:
        """Return an mcap Writer of ``stream`` with the bag's options, not started."""
        chunk_size, compression, _ = self._options
        return McapWriter(
            stream,
            chunk_size=chunk_size,
            compression=_COMPRESSIONS[compression],
            index_types=IndexType.ALL if self.indexed else _UNINDEXED,
            enable_crcs=True,
        )

    def _mcap(self) -> McapWriter:
        """Return mcap's Writer, made on the first call: header, start metadata, topics.

        A bag whose DirectFile wrote its start already (a flush) goes on with the Writer
        after it: a topic not in the layout takes the Writer's registration.
        """
        writer = self._writer
        if writer is None:
            level = self._options[2]
            writer = self._writer = self._new_writer(self._stream)
            if level is not None and level != _layout.MCAP_ZSTD_LEVEL:
                _layout.zstd_chunks(writer, level)
            direct, self._direct = self._direct, None
            self._start(self._layout, direct if direct is not None and direct.started else None)
            self._bulk = _layout.chunk_state(writer)
        return writer

    def _begin(self) -> None:
        """Write the header and the start metadata, once: the DirectFile's, or the Writer's."""
        direct = self._direct
        if direct is None:
            self._mcap()
        elif not direct.started:
            direct.start(START_METADATA_NAME, self._start_metadata)
            self._bulk = direct.state

    def _start(self, layout: BagLayout | None, direct: DirectFile | None = None) -> None:
        """Write the header and the start metadata, and register the layout's topics.

        With ``direct``, a DirectFile that wrote the header and the start metadata (and
        maybe other metadata records), the Writer takes them as written.
        """
        fast = None if layout is None else _layout.writer_state(self._writer)
        if fast is not None and layout.start(fast, 'ros2', LIBRARY, header=direct is None):
            self._fast = fast
            if direct is None:
                _layout.add_metadata(fast, START_METADATA_NAME, self._start_metadata)
            else:  # the start and any metadata record written after it
                fast.stats.metadata_count += len(direct.indexes)
                if fast.index_metadata:
                    fast.metadata_indexes.extend(direct.indexes)
            if not self._topics:
                self._topics = {entry[0]: _TopicInfo(*entry) for entry in layout.entries}
                self._schemas = dict(layout.schema_ids)
            return
        if direct is not None:  # not available() then
            raise RuntimeError('mcap Writer cannot take over a bag started without it')
        self._fast = self._layout = None
        self._schemas = {}  # registered with the Writer below, the layout's topics in order
        self._writer.start(profile='ros2', library=LIBRARY)
        self._writer.add_metadata(START_METADATA_NAME, dict(self._start_metadata))
        for name, typ, qos in () if layout is None else layout.registered:
            self._register(name, typ if isinstance(typ, str) else type_name_of(typ), qos)

    def _add_metadata(self, name: str, data: dict[str, str]) -> None:
        if self._direct is not None:
            self._direct.add_metadata(name, data)
        elif self._fast is not None:
            _layout.add_metadata(self._fast, name, data)
        else:
            self._writer.add_metadata(name, data)

    # -- context manager

    def __enter__(self) -> EpochBagWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> bool:
        if exc_type is None:
            self.close()
        else:
            self.abort(exc)
        return False

    # -- properties

    @property
    def path(self) -> Path:
        """The final path, ending in ``.mcap``."""
        if self._path is None:
            self._path = Path(self._name)
        return self._path

    @property
    def partial_path(self) -> Path:
        """The file being written: the final path with ``.partial`` appended."""
        return Path(self._partial)

    @property
    def closed(self) -> bool:
        """True once :meth:`close` or :meth:`abort` ran."""
        return self._state != 'open'

    @property
    def topics(self) -> dict[str, str]:
        """Registered topics and their types."""
        return {name: t.type_name for name, t in self._topics.items()}

    @property
    def message_count(self) -> int:
        """Messages written so far."""
        return self._count

    def _check_open(self) -> None:
        if self._state != 'open':
            raise RuntimeError(f'bag writer for {str(self.path)!r} is {self._state}')

    # -- writing

    def add_topic(self, topic: str, type_name, qos="reliable") -> int:
        """Register a topic (schema + channel) and return its channel id.

        Parameters
        ----------
        topic : str
            Topic name as recorded, e.g. ``"/worker_0/state"``.
        type_name : str or message class
            ``pkg/msg/Name`` or a generated message class.
        qos : str, dict, rclpy.qos.QoSProfile or list, optional
            The offered QoS, see :func:`format_qos_profiles`. Default
            ``"reliable"`` (keep_last 10, reliable, volatile).

        Returns
        -------
        int
            The MCAP channel id. Registering a topic again with the same
            type returns the existing id.

        Raises
        ------
        ValueError
            If the topic is already registered with another type, or the QoS
            is invalid.
        msg_helpers.schema.SchemaNotFoundError
            If the type's ``.msg`` definitions are not installed.
        """
        if not isinstance(type_name, str):
            type_name = type_name_of(type_name)
        if not isinstance(topic, str) or not topic:
            raise ValueError(f'topic must be a non-empty str, got {topic!r}')
        with self._lock:
            self._check_open()
            existing = self._topics.get(topic)
            if existing is not None:
                if existing.type_name != type_name:
                    raise ValueError(
                        f'topic {topic!r} already registered with type '
                        f'{existing.type_name!r}, not {type_name!r}'
                    )
                return existing.channel_id
            self._mcap()
            return self._register(topic, type_name, qos)

    def _register(self, topic: str, type_name: str, qos) -> int:
        """Register a schema (if new) and a channel with mcap's Writer; keep a topic's info.

        A topic held already (a layout's, counted before the Writer was made) keeps its info:
        mcap numbers the layout's topics in the layout's order, as the layout does.
        """
        profiles, metadata = channel_metadata(type_name, qos)
        schema_id = self._schemas.get(type_name)
        if schema_id is None:
            schema_id = self._writer.register_schema(*schema_record(type_name))
            self._schemas[type_name] = schema_id
        channel_id = self._writer.register_channel(
            topic=topic, message_encoding='cdr', schema_id=schema_id, metadata=metadata
        )
        if topic not in self._topics:
            self._topics[topic] = _TopicInfo(
                topic,
                type_name,
                channel_id,
                profiles,
                metadata['offered_qos_profiles'],
                metadata['topic_type_hash'],
            )
        return channel_id

    def write(
        self, topic: str, serialized, log_time_ns: int, publish_time_ns: int | None = None
    ) -> None:
        """Write one message given as serialized CDR bytes.

        Parameters
        ----------
        topic : str
            A registered topic.
        serialized : bytes-like
            CDR bytes, e.g. from an rclpy subscription with ``raw=True``.
        log_time_ns : int
            Receive/log time (sim time for these bags), nanoseconds >= 0.
        publish_time_ns : int, optional
            Publish time; defaults to ``log_time_ns``.

        Raises
        ------
        KeyError
            If the topic is not registered.
        RuntimeError
            If the writer is closed.
        """
        info = self._topics.get(topic)
        if info is None:
            raise KeyError(f'topic {topic!r} is not registered; call add_topic first')
        log_time_ns = int(log_time_ns)
        publish_time_ns = log_time_ns if publish_time_ns is None else int(publish_time_ns)
        if log_time_ns < 0 or publish_time_ns < 0:
            raise ValueError('MCAP timestamps must be non-negative')
        if not isinstance(serialized, bytes):
            serialized = bytes(serialized)
        with self._lock:
            self._check_open()
            if self._held is None:
                self._add_message(info, serialized, log_time_ns, publish_time_ns)
            else:
                info.count += 1
                self._held.append((log_time_ns, info.channel_id, serialized, publish_time_ns, 0))
            self._count += 1
            if self._start_ns is None or log_time_ns < self._start_ns:
                self._start_ns = log_time_ns
            if self._end_ns is None or log_time_ns > self._end_ns:
                self._end_ns = log_time_ns

    def _add_message(self, info: _TopicInfo, data: bytes, log_time: int, publish_time: int):
        info.sequence += 1
        self._writer.add_message(
            channel_id=info.channel_id,
            log_time=log_time,
            data=data,
            publish_time=publish_time,
            sequence=info.sequence & 0xFFFFFFFF,
        )
        info.count += 1

    def write_many(self, records) -> None:
        """Write ``(topic, serialized, log_time_ns)`` records in order: :meth:`write` for a batch.

        The checks are those of :meth:`write`, on every record; the lock is taken once. A
        record that fails them raises before anything of the batch is written.
        """
        checked, topics = [], self._topics
        append = checked.append
        for topic, serialized, t in records:
            info = topics.get(topic)
            if info is None:
                raise KeyError(f'topic {topic!r} is not registered; call add_topic first')
            if type(t) is not int:
                t = int(t)
            if t < 0:
                raise ValueError('MCAP timestamps must be non-negative')
            append((info, serialized if type(serialized) is bytes else bytes(serialized), t))
        if not checked:
            return
        with self._lock:
            self._check_open()
            if self._held is not None:
                self._hold(checked)
            else:
                self._add_sorted(_numbered(checked))
            self._count += len(checked)
            times = [t for _, _, t in checked]
            lo, hi = min(times), max(times)
            self._start_ns = lo if self._start_ns is None else min(self._start_ns, lo)
            self._end_ns = hi if self._end_ns is None else max(self._end_ns, hi)

    def _hold(self, checked) -> None:
        """Hold checked ``(topic info, data, log_time)`` records until the bag is finished."""
        hold = self._held.append
        for info, data, t in checked:
            info.count += 1
            hold((t, info.channel_id, data, t, 0))

    def write_block(self, block: RecordBlock) -> None:
        """Write a :class:`~cpi2_ros.bags.blocks.RecordBlock`: :meth:`write_many` of its records.

        The same checks and the same file; an unindexed writer holds the block as it is.
        """
        infos = []
        for topic in block.topics:
            info = self._topics.get(topic)
            if info is None:
                raise KeyError(f'topic {topic!r} is not registered; call add_topic first')
            infos.append(info)
        if len(block) == 0:
            return
        lo, hi = block.time_span()
        if lo < 0:
            raise ValueError('MCAP timestamps must be non-negative')
        with self._lock:
            self._check_open()
            if self._held is None:
                self.write_many(block.records())
                return
            for k, _, _ in block.singles:
                infos[k].count += 1
            for k, _ in block.steps:
                infos[k].count += block.n_steps
            self._held.append(HeldBlock(block, [info.channel_id for info in infos]))
            self._count += len(block)
            self._start_ns = lo if self._start_ns is None else min(self._start_ns, lo)
            self._end_ns = hi if self._end_ns is None else max(self._end_ns, hi)

    def _write_held(self) -> None:
        """Write the held messages sorted by log time (stable: one time keeps write order).

        A chunk ends where :meth:`flush` was called if the messages held before that call sort
        before all those after it (always so for one worker's rollouts), so that a truncated
        bag recovers whole rollouts, as an indexed one does.  Their sequence is 0, as
        rosbag2_storage_mcap writes it: a per-topic counter costs about a byte per step
        compressed, and no reader of these bags uses it.  Held blocks go through
        :func:`~cpi2_ros.bags.blocks.add_held`, which writes the same bytes with numpy
        (the writer writes no message index: none is kept); messages alone, one at a time.
        """
        held, self._held = self._held, []
        cuts, self._cuts = self._cuts, set()
        if self._direct is not None:
            end_chunk = self._direct.end_chunk
        else:
            end_chunk = getattr(self._writer, 'flush', None)  # mcap >= 1.3
        blocks = any(type(h) is HeldBlock for h in held)
        if self._bulk is not None and blocks:
            add_held(self._bulk, held, cuts, end_chunk)
            return
        if blocks:  # an mcap without the batch path
            cuts = {sum(len(h) if type(h) is HeldBlock else 1 for h in held[:c]) for c in cuts}
            held = [r for h in held for r in (h.messages() if type(h) is HeldBlock else [h])]
        if end_chunk is None or not any(0 < c <= len(held) for c in cuts):
            self._add_sorted(sorted(held, key=_LOG_TIME))  # no flush() ends a chunk
            return
        order = sorted(range(len(held)), key=lambda i: held[i][0])
        segment, last = [], -1
        for k, i in enumerate(order):
            segment.append(held[i])
            last = max(last, i)
            if last == k and k + 1 in cuts and end_chunk is not None:
                self._add_sorted(segment)
                segment = []
                end_chunk()  # what precedes is exactly the messages held before that flush
        self._add_sorted(segment)

    def _add_sorted(self, records) -> None:
        """Append ``_add_messages`` records: the batch path, or mcap's one-message call."""
        if self._bulk is not None:
            _add_messages(self._bulk, records, self.indexed)
            return
        for t, channel_id, data, publish_time, sequence in records:
            self._writer.add_message(
                channel_id=channel_id,
                log_time=t,
                data=data,
                publish_time=publish_time,
                sequence=sequence,
            )

    def write_message(
        self, topic: str, msg, t_ns: int, publish_time_ns: int | None = None
    ) -> None:
        """Serialize a message object with rclpy and write it.

        Parameters
        ----------
        topic : str
            A registered topic; the message type must match its type.
        msg : rclpy message
            The message.
        t_ns : int
            Log time in nanoseconds.
        publish_time_ns : int, optional
            Publish time; defaults to ``t_ns``.

        Raises
        ------
        TypeError
            If the message type differs from the topic's type.
        """
        from rclpy.serialization import serialize_message

        info = self._topics.get(topic)
        if info is None:
            raise KeyError(f'topic {topic!r} is not registered; call add_topic first')
        cls = type(msg)
        if cls is not info.msg_class:
            if type_name_of(cls) != info.type_name:
                raise TypeError(
                    f'topic {topic!r} has type {info.type_name!r}, got {type_name_of(cls)!r}'
                )
            info.msg_class = cls
        self.write(topic, serialize_message(msg), t_ns, publish_time_ns)

    def add_metadata(self, name: str, data: Mapping) -> None:
        """Write an extra MCAP metadata record (values JSON-encoded unless str)."""
        with self._lock:
            self._check_open()
            self._begin()
            self._add_metadata(str(name), _metadata_strings(data))

    def update_metadata(self, data: Mapping) -> None:
        """Merge keys into the epoch metadata (the ``cpi2_epoch`` record written at the end)."""
        with self._lock:
            self._check_open()
            self.metadata.update(_metadata_strings(data))

    def flush(self, fsync: bool = False) -> None:
        """End the current chunk and push it to the file.

        Messages are on disk (recoverable from a ``.partial`` after a crash)
        only once their chunk is written; call this at rollout boundaries.
        Each call ends a chunk, so calling it per message hurts compression.
        Without indexes the messages stay held until the bag is finished, and
        this marks where a chunk may end then.

        Parameters
        ----------
        fsync : bool, optional
            Also fsync the file.
        """
        with self._lock:
            self._check_open()
            if self._held is not None:
                self._cuts.add(len(self._held))
            if self._direct is not None:  # held until the finish: the file's start alone
                self._begin()
            else:
                flush = getattr(self._mcap(), 'flush', None)
                if flush is not None:  # mcap >= 1.3
                    flush()
            self._stream.flush()
            if fsync:
                os.fsync(self._fh.fileno())

    # -- finishing

    def _rosbag2_info(self) -> dict[str, Any]:
        """Return the rosbag2 ``metadata.yaml`` content of the bag as written so far, as a dict."""
        return bag_info(
            self.path.name,
            list(self._topics.values()),
            self._count,
            self._start_ns,
            self._end_ns,
            self.metadata,
        )

    def _rosbag2_metadata(self) -> str:
        """:meth:`_rosbag2_info` as the YAML text of the ``rosbag2`` metadata record."""
        return bag_yaml(
            os.path.basename(self._name),
            list(self._topics.values()),
            self._count,
            self._start_ns,
            self._end_ns,
            self.metadata,
        )

    def _finish_file(self, status: dict[str, str], sync: bool = True) -> None:
        try:
            status['indexed'] = 'true' if self.indexed else 'false'
            self._add_metadata(BAG_METADATA_NAME, dict(self.metadata))
            self._add_metadata(STATUS_METADATA_NAME, status)
            if self._direct is not None:
                self._direct.finish()
            elif self._fast is None or not _layout.finish(self._fast, self._layout):
                self._writer.finish()
        finally:
            self._stream.flush()
            if sync:
                self._sync_and_close()

    def _close_file(self) -> None:
        """Close the file after an error, with what was written to it so far."""
        if not self._fh.closed:
            try:
                if self._writer is None:  # what a flush() would have written: the start
                    try:
                        self._begin()
                    except Exception:  # noqa: BLE001, S110 - the error being handled stands
                        pass
                self._stream.drain()
            finally:
                self._fh.close()

    def _sync_and_close(self) -> None:
        try:
            os.fsync(self._fh.fileno())
        finally:
            self._fh.close()

    def close(self) -> Path:
        """Finish the bag, fsync it and rename ``.partial`` to the final path.

        The same as ``finish()()``.

        Returns
        -------
        pathlib.Path
            The final path.

        Raises
        ------
        FileExistsError
            If a bag appeared at the final path meanwhile and ``overwrite``
            is False (the ``.partial`` is then kept).
        """
        with self._lock:
            if self._state == 'closed':
                return self.path
            self.finish().publish()
            return self.path

    def finish(self) -> BagCommit:
        """Write the bag's summary and rosbag2 metadata.

        Return ``commit``, which fsyncs the file and renames it to the final path (what
        :meth:`close` does, in two halves): :meth:`seal`, with its file written at once.

        ``commit`` only waits on the disk, so a caller can run it on another thread while it
        goes on; the writer takes no more messages meanwhile.  Until ``commit`` returns, only
        the ``.partial`` exists.  ``commit(sync_dir=False)`` leaves out the folder's fsync
        after the rename, for a caller that renames several bags and fsyncs their folder once.

        Returns
        -------
        BagCommit
            ``commit() -> pathlib.Path``, the final path; it raises as :meth:`close` does.
        """
        commit = self.seal()
        commit.write()
        return commit

    def seal(self) -> BagCommit:
        """Take no more messages; return the commit that writes the file and publishes it.

        What :meth:`finish` does but for the writing: the held messages' sort, the chunks'
        compression, the summary and the rosbag2 metadata are :meth:`BagCommit.write`'s,
        which ``commit()`` runs first if it has not run, on whichever thread calls it (the
        learner's writer thread: zstd releases the GIL, so the chunks compress on the other
        core while the event loop goes on).  Until ``write`` has run the ``.partial`` holds
        what :meth:`flush` pushed to it, as before :meth:`finish`.
        """
        with self._lock:
            self._check_open()
            self._state = 'closing'
        return BagCommit(self)

    def _write_file(self) -> None:
        """Write the held messages, the metadata records and the summary (state 'closing')."""
        with self._lock:
            if self._state != 'closing':
                raise RuntimeError(f'bag writer for {str(self.path)!r} is {self._state}')
            try:
                self._begin()
                if self._held is not None:
                    self._write_held()
                self._add_metadata('rosbag2', {'serialized_metadata': self._rosbag2_metadata()})
                self._finish_file(
                    {'complete': 'true', 'message_count': str(self._count)}, sync=False
                )
            except BaseException:
                self._state = 'aborted'
                self._close_file()
                raise

    def _commit(self, sync_dir: bool) -> None:
        with self._lock:
            try:
                self._sync_and_close()
                self._publish(sync_dir)
            except BaseException:
                self._state = 'aborted'
                self._close_file()
                raise
            self._state = 'closed'

    def _publish(self, sync_dir: bool = True) -> None:
        partial, name = self._partial, self._name
        if self.overwrite:
            os.replace(partial, name)
        else:
            try:  # link() fails atomically if the target exists: no clobbering
                os.link(partial, name)
            except FileExistsError:
                raise FileExistsError(
                    f'refusing to overwrite finished bag {str(self.path)!r}; data kept in '
                    f'{str(self.partial_path)!r}'
                ) from None
            except OSError:  # file system without hard links
                if os.path.exists(name):
                    raise FileExistsError(f'refusing to overwrite finished bag {name!r}') from None
                os.replace(partial, name)
            else:
                os.unlink(partial)
        if not sync_dir:
            return
        try:
            dir_fd = os.open(os.path.dirname(name) or '.', os.O_RDONLY)
        except OSError:
            return
        try:
            os.fsync(dir_fd)
        except OSError:
            pass
        finally:
            os.close(dir_fd)

    def abort(self, error: BaseException | str | None = None) -> Path:
        """Finish the ``.partial`` file as far as possible without publishing it.

        Parameters
        ----------
        error : exception or str, optional
            Recorded in the ``cpi2_status`` metadata.

        Returns
        -------
        pathlib.Path
            The ``.partial`` path, which is left in place.
        """
        with self._lock:
            if self._state != 'open':
                return self.partial_path
            self._state = 'aborted'
            reason = (
                ''
                if error is None
                else (error if isinstance(error, str) else f'{type(error).__name__}: {error}')
            )
            try:
                self._begin()
                if self._held is not None:
                    self._write_held()
                self._finish_file(
                    {'complete': 'false', 'error': reason, 'message_count': str(self._count)}
                )
            except Exception:  # noqa: BLE001 - keep the original error; file is best effort
                self._close_file()
            return self.partial_path

    def __del__(self):
        # An abandoned writer leaves an unfinished .partial, never a final bag.
        if getattr(self, '_stream', None) is not None:
            try:
                self._close_file()
            except Exception:  # noqa: BLE001
                pass


class BagCommit:
    """The second half of :meth:`EpochBagWriter.close`: ``commit(sync_dir=True) -> Path``.

    :meth:`write` finishes the ``.partial`` file (not fsynced); calling the commit writes it
    if that has not run, fsyncs it and renames it to the final path.  Both raise as
    :meth:`EpochBagWriter.close` does, and leave the writer aborted then.
    """

    __slots__ = ('_bag', '_written', '_error')

    def __init__(self, bag: EpochBagWriter):
        self._bag, self._written, self._error = bag, False, None

    def write(self) -> None:
        """Write the held messages, the summary and the metadata into the ``.partial``.

        Once only; a call after one that raised raises the same error.
        """
        if self._error is not None:
            raise self._error
        if not self._written:
            try:
                self._bag._write_file()
            except BaseException as exc:
                self._error = exc
                raise
            self._written = True

    def __call__(self, sync_dir: bool = True) -> Path:
        self.publish(sync_dir)
        return self._bag.path

    def publish(self, sync_dir: bool = True) -> None:
        """Commit as the call does, returning nothing (a Path costs more than the rename)."""
        self.write()
        self._bag._commit(sync_dir)
