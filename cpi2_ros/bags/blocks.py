"""Batches of MCAP Message records as numpy arrays: :class:`RecordBlock` and its sorted write.

A rollout's per-step messages are a thousand small records of a few fixed sizes.  Handled one
Python tuple at a time (checked, held, sorted, packed into the chunk) they cost a few
microseconds each; as a block they are one byte buffer holding the Message records (the
31-byte head, then the data) in write order, with one log time, topic and offset per record,
so that holding, sorting by log time and copying into a chunk are a few numpy calls a batch.

:func:`add_held` writes an unindexed :class:`~cpi2_ros.bags.EpochBagWriter`'s held records,
blocks and single messages alike, the way its per-message path does (stable sort by log time,
chunks ending at the flush points the order allows and once they exceed the chunk size,
the same statistics): the files are byte for byte the same.
"""

from __future__ import annotations

import struct
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
from mcap.opcode import Opcode

#: A Message record up to its data (packed, little-endian): opcode, record length, channel id,
#: sequence, log time, publish time.
HEAD = np.dtype(
    [
        ('opcode', 'u1'),
        ('length', '<u8'),
        ('channel', '<u2'),
        ('sequence', '<u4'),
        ('log_time', '<u8'),
        ('publish_time', '<u8'),
    ]
)
HEAD_STRUCT = struct.Struct('<BQHIQQ')
FIELDS = HEAD.itemsize - 9  # what the record length counts besides the data
_CHANNEL = HEAD.fields['channel'][1]  # the channel id's offset in a record
_LONG_SPAN = 2048  # bytes: a gather's mean slice from which memoryviews copy it cheaper


@dataclass(frozen=True)
class RecordBlock:
    """Message records in write order, as one buffer.

    Attributes
    ----------
    topics : tuple of str
        The block's topics.
    topic_index : ndarray of intp, shape (n,)
        Each record's topic, an index into ``topics``.
    times : ndarray of int64, shape (n,)
        Each record's log time (and publish time), ns.
    starts : ndarray of int64, shape (n + 1,)
        Where each record starts in ``buf``; the last entry is its size.
    buf : bytes or bytearray
        The Message records: head (channel id 0 and sequence 0: the writer sets the channel)
        and data.
    """

    topics: tuple[str, ...]
    topic_index: np.ndarray
    times: np.ndarray
    starts: np.ndarray
    buf: bytes | bytearray

    def __len__(self) -> int:
        return len(self.times)

    @property
    def data_bytes(self) -> int:
        """Return the messages' bytes (the records' without their heads)."""
        return int(self.starts[-1]) - HEAD.itemsize * len(self.times)

    def records(self) -> list[tuple[str, bytes, int]]:
        """Return the ``(topic, serialized, log_time_ns)`` records, in write order."""
        raw, head = bytes(self.buf), HEAD.itemsize
        s = self.starts.tolist()
        return [
            (self.topics[k], raw[s[i] + head : s[i + 1]], t)
            for i, (k, t) in enumerate(zip(self.topic_index.tolist(), self.times.tolist()))
        ]


def single_records(records: Sequence[tuple[bytes, int]]) -> tuple[bytes, np.ndarray]:
    """Return the Message records of ``(data, log_time)`` pairs and their sizes."""
    pack, parts = HEAD_STRUCT.pack, []
    for data, t in records:
        parts += (pack(Opcode.MESSAGE, FIELDS + len(data), 0, 0, t, t), data)
    return b''.join(parts), np.array([len(d) for d, _ in records], np.int64) + HEAD.itemsize


def row_sizes(rows: Sequence) -> np.ndarray:
    """Return the sizes of the records of :func:`write_rows`, one per topic."""
    return HEAD.itemsize + np.array([r.shape[1] for r in rows], np.int64)


def write_rows(group: np.ndarray, rows: Sequence, times: np.ndarray) -> None:
    """Write step i's records of every ``rows`` topic into row i of ``group`` (N, W).

    ``rows[k]`` (N, L_k), an array or an object whose ``write_into(out)`` writes it, holds
    topic k's N messages of L_k bytes, each logged at ``times[i]``; step i's records are
    contiguous: topic 0's message i, topic 1's, ...
    """
    N, K = len(times), len(rows)
    sizes = row_sizes(rows)
    heads = np.zeros((N, K), HEAD)
    heads['opcode'] = Opcode.MESSAGE
    heads['length'] = sizes - 9
    heads['log_time'] = heads['publish_time'] = np.asarray(times, np.int64)[:, None]
    h = heads.view(np.uint8).reshape(N, K, HEAD.itemsize)
    at = 0
    for k, r in enumerate(rows):
        group[:, at : at + HEAD.itemsize] = h[:, k]
        data = group[:, at + HEAD.itemsize : at + int(sizes[k])]
        if hasattr(r, 'write_into'):
            r.write_into(data)
        else:
            data[:] = r
        at += int(sizes[k])


def gather(raws: Sequence[bytes], item, starts, sizes, order, lo=0, hi=None) -> bytearray:
    """Return the records ``order[lo:hi]``, one after the other.

    Record i is ``raws[item[i]][starts[i] : starts[i] + sizes[i]]``; records adjacent in their
    buffer and in ``order`` are copied as one slice: of bytes (cheaper than of a memoryview)
    for short slices, of a memoryview (copied once, not twice) for long ones, as one worker's
    sorted rollouts give.
    """
    sel = order[lo:hi]
    if len(sel) == 0:
        return bytearray()
    src, of = starts[sel], item[sel]
    end = src + sizes[sel]
    runs = np.flatnonzero((src[1:] != end[:-1]) | (of[1:] != of[:-1])) + 1
    first = np.concatenate(([0], runs))
    last = np.concatenate((runs - 1, [len(sel) - 1]))
    lo_at, hi_at = src[first].tolist(), end[last].tolist()
    spans = zip(of[first].tolist(), lo_at, hi_at)
    if len(lo_at) * _LONG_SPAN < sum(hi_at) - sum(lo_at):
        views = [memoryview(r) for r in raws]
        return bytearray().join([views[i][a:b] for i, a, b in spans])
    return bytearray().join([raws[i][a:b] for i, a, b in spans])


def assemble(topics, index, times, sizes, buf: bytes, position=None) -> RecordBlock:
    """Return the block of records stored in ``buf`` one after the other.

    ``position``, if given, is each record's place in the block's write order (a permutation).
    """
    index, times, sizes = (
        np.asarray(a, dt) for a, dt in ((index, np.intp), (times, np.int64), (sizes, np.int64))
    )
    starts = np.zeros(len(sizes) + 1, np.int64)
    np.cumsum(sizes, out=starts[1:])
    if position is not None:
        order = np.empty_like(position)
        order[position] = np.arange(len(position))
        buf = bytes(gather([buf], np.zeros(len(sizes), np.intp), starts, sizes, order))
        index, times, sizes = index[order], times[order], sizes[order]
        np.cumsum(sizes, out=starts[1:])
    return RecordBlock(tuple(topics), index, times, starts, buf)


class HeldBlock:
    """A block held by an unindexed writer, with the channel id of each record."""

    __slots__ = ('block', 'channels')

    def __init__(self, block: RecordBlock, channels: np.ndarray):
        self.block, self.channels = block, channels

    def __len__(self) -> int:
        return len(self.block)

    def messages(self) -> list[tuple[int, int, bytes, int, int]]:
        """Return the records as the writer holds messages: ``(log_time, channel, data, t, 0)``."""
        ids = self.channels.tolist()
        return [(t, ids[i], data, t, 0) for i, (_, data, t) in enumerate(self.block.records())]


def _held_arrays(held: list) -> tuple:
    """Return held blocks and ``(log_time, channel, data, publish, sequence)`` messages as arrays.

    Per record: time, channel, its buffer (an index into the buffers), start and size there;
    the buffers (a block's, the Message records of consecutive messages), and the number of
    records before each held item and after the last.
    """
    times, chans, starts, sizes, raws, counts = [], [], [], [], [], []
    i = 0
    while i < len(held):
        if type(held[i]) is HeldBlock:
            b = held[i].block
            times.append(b.times), chans.append(held[i].channels), raws.append(b.buf)
            starts.append(b.starts[:-1]), sizes.append(np.diff(b.starts)), counts.append(len(b))
            i += 1
            continue
        j = i
        while j < len(held) and type(held[j]) is not HeldBlock:
            j += 1
        run, pack, parts = held[i:j], HEAD_STRUCT.pack, []
        for t, cid, data, publish, seq in run:
            parts += (pack(Opcode.MESSAGE, FIELDS + len(data), cid, seq, t, publish), data)
        times.append(np.array([r[0] for r in run], np.int64))
        chans.append(np.array([r[1] for r in run], np.uint16))
        size = np.array([len(r[2]) for r in run], np.int64) + HEAD.itemsize
        starts.append(np.cumsum(size) - size), sizes.append(size), raws.append(b''.join(parts))
        counts += [1] * len(run)
        i = j
    item = np.repeat(np.arange(len(raws)), [len(t) for t in times])
    before = np.zeros(len(counts) + 1, np.int64)
    np.cumsum(counts, out=before[1:])
    cat = np.concatenate
    return cat(times), cat(chans).astype('<u2'), item, cat(starts), cat(sizes), raws, before


def _count(stats, times: np.ndarray, channels: np.ndarray) -> None:
    """Add sorted records to mcap's statistics as add_message does, channel counts included.

    New channels enter the counts in the order their first message comes: the Statistics
    record lists them in that order.
    """
    lo, hi = int(times.min()), int(times.max())
    stats.message_start_time = (
        lo if stats.message_count == 0 else min(stats.message_start_time, lo)
    )
    stats.message_end_time = max(stats.message_end_time, hi)
    stats.message_count += len(times)
    ids, first, n = np.unique(channels, return_index=True, return_counts=True)
    counts = stats.channel_message_counts
    for k in np.argsort(first, kind='stable').tolist():
        counts[int(ids[k])] += int(n[k])


def add_held(state: tuple, held: list, cuts: set[int], end_chunk: Callable | None) -> None:
    """Write held records sorted by log time into mcap's chunks, as the per-message path does.

    ``state`` is :func:`~cpi2_ros.bags.layout.chunk_state`'s (of an mcap writer that writes no
    message index: none is kept); ``cuts`` the held item counts at each flush.  A chunk ends at
    a cut where every record held before it sorts before every record after it
    (``end_chunk``), and once it holds more than the chunk size.
    """
    times, chans, item, starts, sizes, raws, before = _held_arrays(held)
    n = len(times)
    if n == 0:
        return
    order = np.argsort(times, kind='stable')
    top = np.maximum.accumulate(order)
    cut = sorted({int(before[c]) for c in cuts if 0 < c < len(before)}) if end_chunk else []
    cut = [c for c in cut if top[c - 1] == c - 1]  # all held before it sort before the rest
    t_sorted, c_sorted, total = times[order], chans[order], np.zeros(n + 1, np.int64)
    np.cumsum(sizes[order], out=total[1:])
    _count(state[1], t_sorted, c_sorted)
    records = (raws, item, starts, sizes, order)
    a = 0
    for b in [*cut, n] if not cut or cut[-1] < n else cut:
        while a < b:
            a = _add_chunk_part(state, records, t_sorted, c_sorted, total, a, b)
        if cut and b <= cut[-1]:
            end_chunk()


def _add_chunk_part(state, records, t_sorted, c_sorted, total, a: int, b: int) -> int:
    """Append sorted records ``a`` up to at most ``b`` to the chunk; return where it stopped.

    The chunk ends (``finalize``) after the record that takes it past the chunk size.  The
    records' channel ids are written into their copy here.
    """
    builder, _, chunk_size, finalize = state
    room = int(total[a]) + chunk_size - builder.record_writer.count
    stop = min(max(int(np.searchsorted(total, room, side='right')), a + 1), b)
    full = builder.record_writer.count + int(total[stop] - total[a]) > chunk_size
    lo, hi = int(t_sorted[a:stop].min()), int(t_sorted[a:stop].max())
    if builder.num_messages == 0:
        builder.message_start_time = lo
    builder.message_start_time = min(builder.message_start_time, lo)
    builder.message_end_time = max(builder.message_end_time, hi)
    builder.num_messages += stop - a
    out = gather(*records, a, stop)
    at, ids = total[a:stop] - total[a] + _CHANNEL, c_sorted[a:stop]
    view = np.frombuffer(out, np.uint8)
    view[at], view[at + 1] = ids & 0xFF, ids >> 8
    del view  # a bytearray with a view on it cannot be resized
    builder.record_writer.write(out)
    if full:
        finalize()
    return stop
