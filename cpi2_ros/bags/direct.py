"""An unindexed epoch bag's whole file without mcap's ``Writer``: :class:`DirectFile`.

An :class:`~cpi2_ros.bags.EpochBagWriter` given a :class:`~cpi2_ros.bags.BagLayout` and no
indexes (the learner's bags) writes a file whose every record but the chunks and a few numbers
is the same from epoch to epoch: the header, the start metadata, the schema and channel
records in the first chunk and in the summary.  Made through mcap's ``Writer`` it costs the
Writer's construction and its record builders; :class:`DirectFile` writes the same bytes
itself: the layout's cached records, the held messages as zstd chunks (the batch paths of
:func:`~cpi2_ros.bags.blocks.add_held` and the writer's ``_add_messages``, on the chunk
builder and statistics here, which have the fields of mcap's), the Metadata records, and the
summary from :func:`~cpi2_ros.bags.layout.summary`, all handed to the file stream as parts
that reach the file in one ``writev``.

The file is byte for byte the one mcap's ``Writer`` writes with the writer's options
(``test/test_bag_direct.py`` compares them); :func:`available` says whether the installed mcap
is one whose ``Writer`` the writer's fast path reads (the same state, so the same records).
"""

from __future__ import annotations

import io
import threading
from collections import defaultdict
from collections.abc import Mapping

from mcap.opcode import Opcode
from mcap.records import MetadataIndex

from . import layout as _layout

__all__ = ['DirectFile', 'available']

_DATA_END = _layout._DATA_END.pack(Opcode.DATA_END, 4, 0)  # no data CRC: 0
_AVAILABLE: list[bool] = []


def available(make_writer) -> bool:
    """Return True if ``make_writer(stream)``'s mcap Writer has the state the layout reads.

    Checked once: the files of :class:`DirectFile` are those of such a Writer.
    """
    if not _AVAILABLE:
        probe = make_writer(io.BytesIO())
        _AVAILABLE.append(
            _layout.writer_state(probe) is not None and _layout.chunk_state(probe) is not None
        )
    return _AVAILABLE[0]


_BUFFERS = threading.local()


class _Records:
    """The chunk's records so far: mcap's ``RecordBuilder``'s ``write`` and ``count``.

    Copied into a buffer of the writing thread, kept from chunk to chunk and bag to bag: memory
    fresh from the system costs a page fault a page when first written, more than the copy
    (a chunk of every step is a megabyte).  A chunk's records are written and compressed in
    one call of the bag's writer on one thread (its finish or abort), one bag at a time; the
    buffer holds the records of the chunk that wrote into it last, and a chunk that finds
    another's there raises rather than compress them.  Until its first record the chunk's
    first bytes (the layout's) wait as they are: a flush() starts the file on another thread.
    """

    __slots__ = ('head', 'count')

    def __init__(self, head: bytes):
        self.head, self.count = head, len(head)

    def write(self, data) -> None:
        held = _BUFFERS.__dict__
        if self.head is not None:  # the chunk's first record: the buffer is this chunk's
            held['owner'] = self
            buf = held.get('buf')
            if buf is None:
                buf = held['buf'] = bytearray()
            buf[: len(self.head)] = self.head
            self.head = None
        elif held.get('owner') is not self:
            raise RuntimeError('a bag chunk was written on two threads, or two at once')
        else:
            buf = held['buf']
        n, view = self.count, memoryview(data)
        end = n + view.nbytes
        buf[n:end] = view  # the caller's buffer may be reused: copied
        self.count = end

    def end(self) -> memoryview:
        """Return the records (valid until the thread's next chunk) and start again, empty."""
        n, head = self.count, self.head
        self.head, self.count = b'', 0
        if head is not None:
            return memoryview(head)
        held = _BUFFERS.__dict__
        if held.get('owner') is not self:
            raise RuntimeError('a bag chunk was written on two threads, or two at once')
        return memoryview(held['buf'])[:n]


class _ChunkBuilder:
    """The fields of mcap's ``ChunkBuilder`` that the batch paths read and update."""

    __slots__ = (
        'record_writer',
        'num_messages',
        'message_start_time',
        'message_end_time',
        'message_indices',
    )

    def __init__(self, records: bytes):
        self.record_writer = _Records(records)
        self.num_messages = self.message_start_time = self.message_end_time = 0
        self.message_indices: dict = {}  # none is written: the bag is unindexed


class _Statistics:
    """The fields of mcap's ``Statistics`` (its Statistics record's)."""

    __slots__ = (
        'message_count',
        'schema_count',
        'channel_count',
        'attachment_count',
        'metadata_count',
        'chunk_count',
        'message_start_time',
        'message_end_time',
        'channel_message_counts',
    )

    def __init__(self, schemas: int, channels: int):
        self.message_count = self.attachment_count = self.metadata_count = 0
        self.chunk_count = self.message_start_time = self.message_end_time = 0
        self.schema_count, self.channel_count = schemas, channels
        self.channel_message_counts: defaultdict[int, int] = defaultdict(int)


class DirectFile:
    """The file of an unindexed layout bag, written to ``stream`` as mcap's Writer would.

    Parameters
    ----------
    stream : FileStream
        The bag's stream, at the file's start.
    layout : BagLayout
        The bag's topics.
    header : bytes
        The magic and Header record (:meth:`BagLayout.header`).
    chunk_size : int
        Uncompressed bytes after which a chunk ends (mcap's rule: after the record that
        takes it past them).
    level : int
        The chunks' zstd level.

    Notes
    -----
    :attr:`state`, made by :meth:`start` (on the thread that writes the file, not the one
    that opens the bag), is what :func:`~cpi2_ros.bags.layout.chunk_state` returns of a
    Writer: the batch paths append the messages through it, and :meth:`end_chunk` ends a
    chunk.
    """

    def __init__(self, stream, layout, header: bytes, chunk_size: int, level: int):
        self.stream, self.layout, self.header = stream, layout, header
        self.chunk_size, self.level = int(chunk_size), level
        self.started = False
        self.indexes: list[MetadataIndex] = []

    def start(self, name: str, data: Mapping[str, str]) -> None:
        """Write the header and the start Metadata record ``name``, once."""
        if not self.started:
            self.started = True
            layout = self.layout
            self.builder = _ChunkBuilder(layout.chunk_records)
            self.stats = _Statistics(len(layout.schemas), len(layout.channels))
            self.state = (self.builder, self.stats, self.chunk_size, self.end_chunk)
            self.stream.write(self.header)
            self.add_metadata(name, data)

    def add_metadata(self, name: str, data: Mapping[str, str]) -> None:
        """Write a Metadata record, as ``Writer.add_metadata`` does (indexed in the summary)."""
        stream = self.stream
        record = _layout.metadata_bytes(name, data)
        self.indexes.append(MetadataIndex(offset=stream.tell(), length=len(record), name=name))
        self.stats.metadata_count += 1
        stream.write(record)

    def end_chunk(self) -> None:
        """Write the chunk in progress, if it holds a message, and start the next one."""
        builder = self.builder
        if builder.num_messages == 0:
            return
        self.stats.chunk_count += 1
        with builder.record_writer.end() as data:  # released: the buffer may grow
            compressed = _layout._compressor(self.level)(data)  # the writing thread's
            size, crc = len(data), _layout.crc32(data)
        self.stream.write(
            _layout._ZSTD_CHUNK.pack(
                Opcode.CHUNK,
                _layout._ZSTD_CHUNK.size - 9 + len(compressed),
                builder.message_start_time,
                builder.message_end_time,
                size,
                crc,
                4,
                b'zstd',
                len(compressed),
            )
        )
        self.stream.write(compressed)
        builder.num_messages = builder.message_start_time = builder.message_end_time = 0

    def finish(self) -> None:
        """Write the last chunk, the data end, the summary and the footer."""
        self.end_chunk()
        stream = self.stream
        stream.write(_DATA_END)
        groups = (
            (Opcode.ATTACHMENT_INDEX, b''),
            (Opcode.METADATA_INDEX, _layout.metadata_indexes(self.indexes)),
        )
        stats = _layout.statistics(self.stats)
        for part in _layout.summary(self.layout, stream.tell(), stats, groups):
            stream.write(part)
