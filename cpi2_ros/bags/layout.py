"""What every epoch bag of a run shares, as bytes: :class:`BagLayout`.

Every bag of a run starts with the same header and registers the same topics: the schema and
channel records (in the first chunk and again in the summary), the offered QoS texts, the type
hashes and the topics' blocks of the rosbag2 ``metadata.yaml`` are the same in each.  Built
field by field with mcap's ``Writer`` they would be most of an epoch's bag open and finish.  A
:class:`BagLayout` builds them once; :class:`~cpi2_ros.bags.EpochBagWriter` given one
(``layout=``) writes them as bytes (:meth:`BagLayout.start`), and its summary, metadata records
and footer with :func:`finish` and :func:`add_metadata`, filling in only what differs per
epoch: the metadata, statistics, indexes, offsets and CRC.

The file is byte for byte the one mcap's own calls write (``add_topic`` for each topic,
``add_metadata``, ``finish``; tests compare them).  An unindexed bag with zstd chunks is
written without mcap's ``Writer`` (:mod:`cpi2_ros.bags.direct`, from these bytes and
:func:`summary`); in the others the messages still go through mcap's ``Writer``, whose state
these functions read and update: mcap 1.x keeps it in private
attributes, read here (:func:`writer_state`, and :func:`chunk_state` for the messages' batch
path) and nowhere else.  With an mcap that keeps them elsewhere both are None and the writer
takes mcap's calls.

The module is over 500 lines: it is the one module that reads mcap's private state (the
chunks' zstd hook and the file stream beside it), kept whole so that nothing else does.
"""

from __future__ import annotations

import io
import os
import struct
import threading
from collections import OrderedDict
from collections.abc import Callable, Iterable, Mapping
from operator import attrgetter
from typing import Any

import zstandard
from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import Channel, Chunk, ChunkIndex, MetadataIndex, Schema
from mcap.writer import CompressionType, IndexType

from msg_helpers.schema import type_name_of

from .rosbag2 import channel_metadata, schema_record

__all__ = ['BagLayout', 'FileStream', 'add_metadata', 'chunk_state', 'finish', 'writer_state']
__all__ += ['metadata_indexes', 'statistics', 'summary', 'zstd_chunks']

try:  # ISA-L's CRC-32: zlib's function, several times faster (the "fast" extra)
    from isal.isal_zlib import crc32
except ImportError:  # pragma: no cover - without the extra
    from zlib import crc32

MCAP_MAGIC = bytes((137, 77, 67, 65, 80, 48, 13, 10))
_U32 = struct.Struct('<I')
_RECORD_HEAD = struct.Struct('<BQ')
_STATISTICS = struct.Struct('<BQQHIIIIQQI')
_COUNT = struct.Struct('<HQ')
_SUMMARY_OFFSET = struct.Struct('<BQBQQ')
_DATA_END = struct.Struct('<BQI')
_FOOTER = struct.Struct('<BQQQI')
_FOOTER_FIELDS = struct.Struct('<BQQQ')  # what the summary CRC covers of the footer


def _text(value: str) -> bytes:
    data = value.encode()
    return _U32.pack(len(data)) + data


def _string_map(data: Mapping[str, str]) -> bytes:
    pack, parts = _U32.pack, [b'']
    for key, value in data.items():
        k, v = key.encode(), value.encode()
        parts += (pack(len(k)), k, pack(len(v)), v)
    parts[0] = pack(sum(map(len, parts)))
    return b''.join(parts)


def _record(opcode: int, body: bytes) -> bytes:
    return _RECORD_HEAD.pack(opcode, len(body)) + body


def schema_bytes(schema: Schema) -> bytes:
    """Return an MCAP Schema record, as ``Schema.write`` writes it."""
    body = (
        struct.pack('<H', schema.id)
        + _text(schema.name)
        + _text(schema.encoding)
        + _U32.pack(len(schema.data))
        + schema.data
    )
    return _record(Opcode.SCHEMA, body)


def channel_bytes(channel: Channel) -> bytes:
    """Return an MCAP Channel record, as ``Channel.write`` writes it."""
    body = (
        struct.pack('<HH', channel.id, channel.schema_id)
        + _text(channel.topic)
        + _text(channel.message_encoding)
        + _string_map(channel.metadata)
    )
    return _record(Opcode.CHANNEL, body)


def metadata_bytes(name: str, data: Mapping[str, str]) -> bytes:
    """Return an MCAP Metadata record, as ``Metadata.write`` writes it."""
    return _record(Opcode.METADATA, _text(name) + _string_map(data))


def header_bytes(profile: str, library: str) -> bytes:
    """Return the magic and the Header record that ``Writer.start`` writes."""
    return MCAP_MAGIC + _record(Opcode.HEADER, _text(profile) + _text(library))


def _frozen(qos):
    """Return what a later call's QoS is compared with: dicts and lists copied, all levels."""
    if isinstance(qos, Mapping):
        return {key: _frozen(value) for key, value in qos.items()}
    if isinstance(qos, list):
        return [_frozen(item) for item in qos]
    return qos


class BagLayout:
    """The records every bag of a run registers, built once for its topics.

    Parameters
    ----------
    topics : iterable of (str, str or message class, QoS)
        ``(topic, type, offered QoS)`` in the order :meth:`EpochBagWriter.add_topic
        <cpi2_ros.bags.EpochBagWriter.add_topic>` would register them; a topic given again
        is left out (the first one is registered).

    Raises
    ------
    ValueError
        For an empty topic name or an invalid QoS.
    msg_helpers.schema.SchemaNotFoundError
        If a type's ``.msg`` definitions are not installed.

    Notes
    -----
    :meth:`matches` compares later topics with these: by value, and an rclpy QoS profile
    also by identity, so a profile changed in place after the layout was built is not seen.
    """

    def __init__(self, topics: Iterable[tuple[str, Any, Any]]):
        self.given = [(name, typ, _frozen(qos)) for name, typ, qos in topics]
        #: ``(topic, type, QoS)`` as registered: the first of each topic
        self.registered: list[tuple[str, Any, Any]] = []
        self.entries: list[tuple[str, str, int, list, str, str]] = []
        self.schemas: OrderedDict[int, Schema] = OrderedDict()
        self.channels: OrderedDict[int, Channel] = OrderedDict()
        chunk, schema_ids = [], {}
        for name, typ, qos in self.given:
            if not isinstance(name, str) or not name:
                raise ValueError(f'topic must be a non-empty str, got {name!r}')
            if any(name == r[0] for r in self.registered):
                continue
            self.registered.append((name, typ, qos))
            type_name = typ if isinstance(typ, str) else type_name_of(typ)
            profiles, metadata = channel_metadata(type_name, qos)
            schema_id = schema_ids.get(type_name)
            if schema_id is None:
                schema_name, encoding, data = schema_record(type_name)
                schema_id = schema_ids[type_name] = len(self.schemas) + 1
                schema = Schema(id=schema_id, data=data, encoding=encoding, name=schema_name)
                self.schemas[schema_id] = schema
                chunk.append(schema_bytes(schema))
            channel_id = len(self.channels) + 1
            channel = Channel(
                id=channel_id,
                topic=name,
                message_encoding='cdr',
                schema_id=schema_id,
                metadata=metadata,
            )
            self.channels[channel_id] = channel
            chunk.append(channel_bytes(channel))
            self.entries.append(
                (
                    name,
                    type_name,
                    channel_id,
                    profiles,
                    metadata['offered_qos_profiles'],
                    metadata['topic_type_hash'],
                )
            )
        #: the records as the first chunk holds them, in registration order
        self.chunk_records = b''.join(chunk)
        self.summary_schemas = b''.join(schema_bytes(s) for s in self.schemas.values())
        self.summary_channels = b''.join(channel_bytes(c) for c in self.channels.values())
        #: the CRC-32 of the summary's first two groups: the schemas and the channels
        self.summary_crc = crc32(self.summary_channels, crc32(self.summary_schemas))
        self.schema_ids = schema_ids
        self._headers: dict[tuple[str, str], bytes] = {}

    def matches(self, topics) -> bool:
        """Return True if ``topics`` are those the layout was built from, in the same order."""
        given = self.given
        if len(topics) != len(given):
            return False
        for (name, typ, qos), (g_name, g_typ, g_qos) in zip(topics, given):
            if name != g_name or typ != g_typ or not (qos is g_qos or qos == g_qos):
                return False
        return True

    def header(self, profile: str, library: str) -> bytes:
        """Return the magic and the Header record, as ``Writer.start(profile, library)``."""
        header = self._headers.get((profile, library))
        if header is None:
            header = self._headers[(profile, library)] = header_bytes(profile, library)
        return header

    def start(self, state: _WriterState, profile: str, library: str, header=True) -> bool:
        """Start a new writer (:func:`writer_state`'s ``state``) with the layout's topics.

        What ``Writer.start(profile, library)`` and registering each topic do: the header goes
        to the stream (unless ``header`` is False: it is there already), the schema and channel
        records into the first chunk.  Returns False, having done nothing, if the writer has
        registered anything already.
        """
        if state.schemas or state.channels or state.builder.count:
            return False
        if header:
            state.stream.write(self.header(profile, library))
        state.schemas.update(self.schemas)
        state.channels.update(self.channels)
        state.stats.schema_count += len(self.schemas)
        state.stats.channel_count += len(self.channels)
        state.builder.record_writer.write(self.chunk_records)
        return True


# a file's parts in one call, not joined first (at most 512 parts: IOV_MAX is 1024 on Linux)
_WRITEV = getattr(os, 'writev', None)


class FileStream:
    """The file as mcap's ``Writer`` writes it: bytes held and written to ``fh`` in one call.

    The position is counted (``BufferedWriter.tell`` asks the file, an lseek, and mcap asks
    for it around every record), and what is written waits until :meth:`flush` or until
    ``limit`` bytes are held, as a ``BufferedWriter`` with that buffer would.

    Parameters
    ----------
    fh : binary file
        Opened for writing, at its start.
    limit : int, optional
        Bytes held before they go to ``fh`` without a :meth:`flush`.
    """

    __slots__ = ('fh', 'limit', 'pos', '_held', '_size')

    def __init__(self, fh, limit: int = 8192):
        self.fh, self.limit, self.pos = fh, limit, 0
        self._held: list[bytes] = []
        self._size = 0

    def write(self, data) -> int:
        """Take ``data`` (bytes-like; copied unless bytes)."""
        data = data if type(data) is bytes else bytes(data)
        self._held.append(data)
        n = len(data)
        self.pos += n
        self._size += n
        if self._size >= self.limit:
            self.drain()
        return n

    def tell(self) -> int:
        """Return the bytes written so far."""
        return self.pos

    def drain(self) -> None:
        """Hand what is held to ``fh`` (its buffer, or the file: all of it, however many calls)."""
        if self._held:
            held, self._held, self._size = self._held, [], 0
            if _WRITEV is not None and type(self.fh) is io.FileIO and 1 < len(held) <= 512:
                done = _WRITEV(self.fh.fileno(), held)  # the parts as they are: no join
                if done == sum(map(len, held)):
                    return
                held = [b''.join(held)[done:]]  # the rest, as an unbuffered file takes it
            data = held[0] if len(held) == 1 else b''.join(held)
            done = self.fh.write(data)
            if done is not None and done < len(data):  # an unbuffered file may take a part
                view = memoryview(data)
                while done < len(data):
                    done += self.fh.write(view[done:])

    def flush(self) -> None:
        """Write what is held to the file."""
        self.drain()
        self.fh.flush()


#: The slots of :class:`_WriterState` after ``writer`` and the mcap ``Writer`` attributes
#: (``_Writer__<name>``) they hold.
_PRIVATE = {
    'stream': 'stream',
    'flush': 'flush',
    'finalize_chunk': 'finalize_chunk',
    'builder': 'chunk_builder',
    'schemas': 'schemas',
    'channels': 'channels',
    'stats': 'statistics',
    'chunk_indexes': 'chunk_indices',
    'attachment_indexes': 'attachment_indexes',
    'metadata_indexes': 'metadata_indexes',
    'index_types': 'index_types',
    'data_crc': 'data_section_crc',
}
#: The Writer options :func:`finish` writes the summary of: (attribute, value it must have).
_OPTIONS = (
    ('repeat_schemas', True),
    ('repeat_channels', True),
    ('use_statistics', True),
    ('use_summary_offsets', True),
    ('enable_crcs', True),
    ('enable_data_crcs', False),
    ('should_close', False),
)


# one C call each for a bag's open
_PRIVATE_GET = attrgetter(*(f'_Writer__{name}' for name in _PRIVATE.values()))
_OPTIONS_GET = attrgetter(*(f'_Writer__{name}' for name, _ in _OPTIONS))
_OPTION_VALUES = tuple(value for _, value in _OPTIONS)


class _WriterState:
    """The parts of an mcap 1.x ``Writer`` that :class:`BagLayout` and :func:`finish` use.

    :func:`writer_state` fills the first ones in the order of :data:`_PRIVATE`.
    """

    __slots__ = ('writer', *_PRIVATE, 'index_chunks', 'index_attachments', 'index_metadata')


def chunk_state(writer) -> tuple | None:
    """Return the chunk builder, statistics, chunk size and chunk end of an mcap ``Writer``.

    mcap's Writer takes one message a call, about 8 us of Python each, and a rollout has a
    thousand per-step messages.  The writer's ``_add_messages`` appends a batch to the same
    chunk builder and statistics, which mcap 1.x keeps in private attributes (read in this
    module only).  None, with an mcap that keeps them elsewhere: then ``add_message`` it is.
    """
    try:
        builder = writer._Writer__chunk_builder
        state = (
            builder,
            writer._Writer__statistics,
            int(writer._Writer__chunk_size),
            writer._Writer__finalize_chunk,
        )
        builder.record_writer.write, builder.message_indices, builder.num_messages  # noqa: B018
        builder.message_start_time, builder.message_end_time  # noqa: B018
        state[1].channel_message_counts, state[1].message_count  # noqa: B018
    except AttributeError:
        return None
    return state


#: mcap's own zstd level (``zstandard.compress``'s default)
MCAP_ZSTD_LEVEL = 3


_COMPRESSORS = threading.local()


def _compressor(level: int) -> Callable[[bytes], bytes]:
    """Return ``compress`` of a ZstdCompressor at ``level``, one per thread and level.

    Made once, not once a bag; a compressor is not for two threads at once, and a thread
    compresses one chunk at a time.
    """
    made = getattr(_COMPRESSORS, 'made', None)
    if made is None:
        made = _COMPRESSORS.made = {}
    compress = made.get(level)
    if compress is None:
        compress = made[level] = zstandard.ZstdCompressor(level=level).compress
    return compress


#: A zstd Chunk record up to its data: opcode, record length, message start and end time,
#: uncompressed size and CRC, the compression's name, the data's length.
_ZSTD_CHUNK = struct.Struct('<BQQQQII4sQ')


def _chunk_head(chunk: Chunk) -> bytes:
    """Return a zstd Chunk record's bytes before its data, as ``Chunk.write`` writes them."""
    n = len(chunk.data)
    return _ZSTD_CHUNK.pack(
        Opcode.CHUNK,
        _ZSTD_CHUNK.size - 9 + n,
        chunk.message_start_time,
        chunk.message_end_time,
        chunk.uncompressed_size,
        chunk.uncompressed_crc,
        4,
        b'zstd',
        n,
    )


def zstd_chunks(writer, level: int) -> bool:
    """Make an mcap ``Writer`` made with zstd compression compress its chunks at ``level``.

    Its chunk end (``__finalize_chunk``, which every one of its calls takes) is replaced by
    one that writes the same records, the chunk compressed by a ``ZstdCompressor`` of that
    level, reused: at :data:`MCAP_ZSTD_LEVEL` the file is byte for byte mcap's.  Returns
    False, having done nothing, for another compression or an mcap without those attributes.
    """
    try:
        if writer._Writer__compression != CompressionType.ZSTD:
            return False
        builder, stats = writer._Writer__chunk_builder, writer._Writer__statistics
        records, flush = writer._Writer__record_builder, writer._Writer__flush
        stream, indexes = writer._Writer__stream, writer._Writer__chunk_indices
        crcs, index_types = writer._Writer__enable_crcs, writer._Writer__index_types
        direct = not writer._Writer__enable_data_crcs  # else its flush sees every record
        message_indexes = bool(_flag_bits(index_types) & _MESSAGE_BIT)
        builder.end, builder.reset, builder.message_indices  # noqa: B018
    except AttributeError:  # also an unchunked writer's builder (None)
        return False

    def finalize_chunk() -> None:
        if builder.num_messages == 0:
            return
        stats.chunk_count += 1
        data = builder.end()
        chunk = Chunk(
            compression='zstd',
            data=_compressor(level)(data),  # the compressor of the thread that writes
            message_start_time=builder.message_start_time,
            message_end_time=builder.message_end_time,
            uncompressed_crc=crc32(data) if crcs else 0,
            uncompressed_size=len(data),
        )
        flush()
        start = stream.tell()
        if direct:  # the record as Chunk.write writes it, its data not copied on the way
            stream.write(_chunk_head(chunk))
            stream.write(chunk.data)
            length = stream.tell() - start
        else:
            chunk.write(records)
            length = records.count
        index = ChunkIndex(
            message_start_time=chunk.message_start_time,
            message_end_time=chunk.message_end_time,
            chunk_start_offset=start,
            chunk_length=length,
            message_index_offsets={},
            message_index_length=0,
            compression=chunk.compression,
            compressed_size=len(chunk.data),
            uncompressed_size=chunk.uncompressed_size,
        )
        flush()
        if message_indexes:
            at = stream.tell()
            for cid, message_index in builder.message_indices.items():
                index.message_index_offsets[cid] = at + records.count
                message_index.write(records)
        index.message_index_length = records.count
        flush()
        indexes.append(index)
        builder.reset()

    writer._Writer__finalize_chunk = finalize_chunk  # what the Writer's own calls find first
    return True


def writer_state(writer) -> _WriterState | None:
    """Return the private state of an mcap ``Writer`` made as EpochBagWriter makes it, or None.

    None if an attribute is missing, or the writer was made with other options than the ones
    :func:`finish` writes the summary of (repeated schemas and channels, statistics, summary
    offsets, chunks, summary CRC, no data CRC).
    """
    s = _WriterState()
    s.writer = writer
    try:
        (  # the order of _PRIVATE
            s.stream,
            s.flush,
            s.finalize_chunk,
            s.builder,
            s.schemas,
            s.channels,
            s.stats,
            s.chunk_indexes,
            s.attachment_indexes,
            s.metadata_indexes,
            s.index_types,
            s.data_crc,
        ) = _PRIVATE_GET(writer)
        usual = s.builder is not None and tuple(map(bool, _OPTIONS_GET(writer))) == _OPTION_VALUES
        s.builder.count, s.builder.record_writer.write  # noqa: B018
        kinds = _flag_bits(s.index_types)
    except AttributeError:
        return None
    s.index_chunks = bool(kinds & _CHUNK_BIT)
    s.index_attachments = bool(kinds & _ATTACHMENT_BIT)
    s.index_metadata = bool(kinds & _METADATA_BIT)
    return s if usual else None


# an enum.Flag's & is Python code: its bits are tested as an int
_MESSAGE_BIT, _CHUNK_BIT = IndexType.MESSAGE.value, IndexType.CHUNK.value
_ATTACHMENT_BIT, _METADATA_BIT = IndexType.ATTACHMENT.value, IndexType.METADATA.value


def _flag_bits(kinds) -> int:
    """Return the int of an ``IndexType`` (what mcap keeps; an int as it is)."""
    return kinds if type(kinds) is int else kinds.value


def add_metadata(state: _WriterState, name: str, data: Mapping[str, str]) -> None:
    """Write a Metadata record as ``Writer.add_metadata(name, data)`` does.

    ``state`` is :func:`writer_state`'s.
    """
    state.flush()
    offset = state.stream.tell()
    state.stats.metadata_count += 1
    record = metadata_bytes(name, data)
    state.stream.write(record)
    if state.index_metadata:
        state.metadata_indexes.append(MetadataIndex(offset=offset, length=len(record), name=name))


def _index_bytes(records) -> bytes:
    builder = RecordBuilder()
    for record in records:
        record.write(builder)
    return builder.end()


def _metadata_index_bytes(index: MetadataIndex) -> bytes:
    return _record(
        Opcode.METADATA_INDEX, struct.pack('<QQ', index.offset, index.length) + _text(index.name)
    )


def statistics(stats) -> bytes:
    """Return the Statistics record of mcap's ``Statistics`` (or an object with its fields)."""
    counts = stats.channel_message_counts
    return _STATISTICS.pack(
        Opcode.STATISTICS,
        46 + 10 * len(counts),
        stats.message_count,
        stats.schema_count,
        stats.channel_count,
        stats.attachment_count,
        stats.metadata_count,
        stats.chunk_count,
        stats.message_start_time,
        stats.message_end_time,
        10 * len(counts),
    ) + b''.join(_COUNT.pack(cid, n) for cid, n in counts.items())


def metadata_indexes(indexes) -> bytes:
    """Return the MetadataIndex records of ``MetadataIndex`` objects, one after the other."""
    return b''.join(_metadata_index_bytes(i) for i in indexes)


def summary(layout: BagLayout, start: int, stats: bytes, indexes) -> tuple[bytes, bytes, bytes]:
    """Return the summary section from ``start``, its footer and the closing magic, as parts.

    The schema and channel groups are ``layout``'s bytes, then the Statistics record
    ``stats``, then each ``(opcode, records)`` group of ``indexes`` (an empty one included, as
    mcap writes it), the summary offsets and the footer, whose CRC covers the summary (the
    layout's groups' part of it computed once).
    """
    schemas, channels = layout.summary_schemas, layout.summary_channels
    pack, opcode = _SUMMARY_OFFSET.pack, Opcode.SUMMARY_OFFSET
    at = start + len(schemas) + len(channels)
    parts = [stats]
    offsets = [
        pack(opcode, 17, Opcode.SCHEMA, start, len(schemas)),
        pack(opcode, 17, Opcode.CHANNEL, start + len(schemas), len(channels)),
        pack(opcode, 17, Opcode.STATISTICS, at, len(stats)),
    ]
    at += len(stats)
    for group, data in indexes:
        parts.append(data)
        offsets.append(pack(opcode, 17, group, at, len(data)))
        at += len(data)
    tail = b''.join(parts + offsets)
    footer = _FOOTER_FIELDS.pack(Opcode.FOOTER, 20, start, at)
    crc = crc32(footer, crc32(tail, layout.summary_crc))
    return schemas, channels, tail + _FOOTER.pack(Opcode.FOOTER, 20, start, at, crc) + MCAP_MAGIC


def finish(state: _WriterState, layout: BagLayout) -> bool:
    """Write the last chunk, the summary and the footer as ``Writer.finish()`` does.

    ``state`` is :func:`writer_state`'s.  The schema and channel groups are ``layout``'s
    bytes.  Returns False, having done nothing, if the writer registered other schemas or
    channels than ``layout``'s: then call ``Writer.finish()``.
    """
    if len(state.schemas) != len(layout.schemas) or len(state.channels) != len(layout.channels):
        return False
    state.finalize_chunk()
    state.flush()
    stream = state.stream
    stream.write(_DATA_END.pack(Opcode.DATA_END, 4, state.data_crc))
    summary_start = stream.tell()
    stats = state.stats
    groups = []  # the index groups after the statistics
    if state.index_chunks:
        groups.append((Opcode.CHUNK_INDEX, _index_bytes(state.chunk_indexes)))
    if state.index_attachments:
        groups.append((Opcode.ATTACHMENT_INDEX, _index_bytes(state.attachment_indexes)))
    if state.index_metadata:
        groups.append((Opcode.METADATA_INDEX, metadata_indexes(state.metadata_indexes)))
    for part in summary(layout, summary_start, statistics(stats), groups):
        stream.write(part)
    return True
