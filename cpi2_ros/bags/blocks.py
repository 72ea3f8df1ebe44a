"""Batches of MCAP Message records as numpy arrays: :class:`RecordBlock` and its sorted write.

A rollout's per-step messages are a thousand small records of a few fixed sizes.  Handled one
Python call a message (checked, held, sorted, packed into the chunk) they cost a few
microseconds each.  A :class:`RecordBlock` holds one rollout's records as they come: its few
single messages (policy, start, clocks, report) as bytes, and each per-step topic's N messages
as rows of one size (an (N, L) array, or an object that writes them, such as
:class:`~cpi2_ros.ros.step_records.TemplateRows`), so that it costs a few Python calls to make
and to hold.

:func:`add_held` writes an unindexed :class:`~cpi2_ros.bags.EpochBagWriter`'s held records,
blocks and single messages alike, the way its per-message path does (stable sort by log time,
chunks ending at the flush points the order allows and once they exceed the chunk size,
the same statistics): the files are byte for byte the same.  It works on a whole epoch at
once: a step's records (one per topic, at one log time, one after the other) stay together
through the stable sort, so the epoch's steps of one layout are the rows of one (M, W) array
in log-time order, written with numpy (the Message record heads as a structured array, each
topic's messages from their template or rows); the epoch's records are these runs of rows
and the single messages between them, joined once and cut into chunks.
"""

from __future__ import annotations

import struct
import threading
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

_SCRATCH = threading.local()


def _scratch(slot, nbytes: int) -> np.ndarray:
    """Return a uint8 buffer of ``nbytes``, this thread's for ``slot``, kept from call to call.

    Memory fresh from the system costs a page fault a page when first written (here more than
    the writing itself): the epoch's rows and chunks are written into buffers kept instead.
    What such a buffer holds is valid until the thread asks for the slot again.
    """
    kept = getattr(_SCRATCH, 'buffers', None)
    if kept is None:
        kept = _SCRATCH.buffers = {}
    buf = kept.get(slot)
    if buf is None or len(buf) < nbytes:
        buf = kept[slot] = np.empty(max(nbytes, 2 * len(buf) if buf is not None else 0), np.uint8)
    return buf[:nbytes]


@dataclass(frozen=True)
class RecordBlock:
    """One rollout's Message records: its single messages and its per-step rows.

    Attributes
    ----------
    topics : tuple of str
        The block's topics.
    times : ndarray of int64, shape (N,)
        Each step's log time (and publish time), ns.
    steps : tuple of (int, rows)
        Per per-step topic, its index in ``topics`` and its N messages of one size: an (N, L)
        uint8 array, or an object with ``shape`` (N, L), ``write_into(out)`` and
        ``__array__`` (and, to be taken rows of several at once, ``stack(sources, index)``).
    singles : tuple of (int, bytes, int)
        The other messages, ``(topic index, data, log time)``, in write order.
    single_at : tuple of int
        Each single message's place in the block's write order, among the singles and the
        N steps (a step: each ``steps`` topic's message, one after the other), ascending.
    """

    topics: tuple[str, ...]
    times: np.ndarray
    steps: tuple
    singles: tuple
    single_at: tuple

    @property
    def n_steps(self) -> int:
        """Return the steps that hold messages (none without per-step topics)."""
        return len(self.times) if self.steps else 0

    def __len__(self) -> int:
        return len(self.singles) + self.n_steps * len(self.steps)

    @property
    def data_bytes(self) -> int:
        """Return the messages' bytes (the records' without their heads)."""
        rows = sum(r.shape[1] for _, r in self.steps)
        return sum(len(d) for _, d, _ in self.singles) + self.n_steps * rows

    def time_span(self) -> tuple[int, int]:
        """Return the first and last log time of the records."""
        if self.n_steps:
            lo, hi = int(self.times.min()), int(self.times.max())
        else:
            lo = hi = self.singles[0][2]
        for _, _, t in self.singles:
            lo, hi = min(lo, t), max(hi, t)
        return lo, hi

    def indexed_records(self) -> list[tuple[int, bytes, int]]:
        """Return the ``(topic index, serialized, log_time_ns)`` records, in write order."""
        rows = [(k, np.asarray(r)) for k, r in self.steps]
        times, singles = self.times.tolist(), dict(zip(self.single_at, self.singles))
        out, i = [], 0
        for place in range(len(self.singles) + self.n_steps):
            one = singles.get(place)
            if one is not None:
                out.append(one)
                continue
            out.extend((k, r[i].tobytes(), times[i]) for k, r in rows)
            i += 1
        return out

    def records(self) -> list[tuple[str, bytes, int]]:
        """Return the ``(topic, serialized, log_time_ns)`` records, in write order."""
        return [(self.topics[k], d, t) for k, d, t in self.indexed_records()]


def step_block(
    head: Sequence[tuple[str, bytes]],
    stamps,
    steps: Sequence[tuple[str, object]],
    clocks: Sequence[tuple[int, bytes]],
    clock_topic: str,
    tail: tuple[str, bytes],
    dt_ns: int,
) -> RecordBlock:
    """Return one rollout's block: ``head`` at the first stamp, steps, clocks, ``tail`` last.

    Per step i each ``steps`` topic's message i at ``stamps[i]``, with the clock messages
    (sorted (stamp, bytes)) up to it before; ``tail`` one period after the last step.
    """
    t = np.asarray(stamps, np.int64)
    N, C, h = len(t), len(clocks), len(head)
    names = [topic for topic, _ in head] + [topic for topic, _ in steps]
    names += [clock_topic] * bool(C) + [tail[0]]
    at = {topic: k for k, topic in enumerate(dict.fromkeys(names))}
    t0, t_end = int(t[0]), int(t[-1]) + dt_ns
    singles = [(at[topic], data, t0) for topic, data in head]
    singles += [(at[clock_topic], data, ts) for ts, data in clocks]
    singles.append((at[tail[0]], tail[1], t_end))
    n, place = (N if steps else 0), list(range(h))
    if C:  # clock j before the first step at or after its time
        ticks = np.array([ts for ts, _ in clocks], np.int64)
        p = np.searchsorted(np.maximum.accumulate(t), ticks, side='left') if n else 0
        place += (h + p + np.arange(C)).tolist()
    place.append(h + n + C)
    steps = tuple((at[topic], rows) for topic, rows in steps)
    return RecordBlock(tuple(at), t, steps, tuple(singles), tuple(place))


class HeldBlock:
    """A block held by an unindexed writer, with the channel id of each of its topics."""

    __slots__ = ('block', 'channels')

    def __init__(self, block: RecordBlock, channels: list[int]):
        self.block, self.channels = block, channels

    def __len__(self) -> int:
        return len(self.block)

    def messages(self) -> list[tuple[int, int, bytes, int, int]]:
        """Return the records as the writer holds messages: ``(log_time, channel, data, t, 0)``."""
        ids = self.channels
        return [(t, ids[k], data, t, 0) for k, data, t in self.block.indexed_records()]


class _Stream:
    """The held blocks whose steps have one layout: their topics' rows and sizes agree."""

    __slots__ = ('blocks', 'first_row', 'rows', 'number')

    def __init__(self, number: int):
        self.blocks: list[HeldBlock] = []
        self.first_row: list[int] = []  # each block's first step among the stream's
        self.rows, self.number = 0, number


def _layout_key(block: RecordBlock) -> tuple:
    return tuple((type(r), getattr(r, 'template', None), r.shape[1]) for _, r in block.steps)


class _Epoch:
    """The held records as units, in write order: single messages, and steps of blocks.

    A unit is one single message (its record packed here) or one step of a block (its
    topics' records, which share a log time and are written one after the other).  Singles
    come first in the unit arrays, then every block's steps; ``seq`` is each unit's place
    in write order.  ``table_size`` and ``table_channel`` hold each single's record and
    each block's step records (one per topic): ``first`` is a unit's first entry there.
    """

    def __init__(self, held: list):
        pack, opcode = HEAD_STRUCT.pack, Opcode.MESSAGE
        self.singles: list[bytes] = []
        s_time, steps_before, sizes, chans = [], [], [], []  # per single
        self.blocks: list[HeldBlock] = []  # the blocks with steps
        self.streams: dict[tuple, _Stream] = {}
        in_stream = []  # each block's stream and its place there
        self.units_before = [0]  # units held before each held item, and in all
        steps = 0  # of the blocks so far
        for item in held:
            if type(item) is not HeldBlock:
                t, cid, data, publish, seq = item
                self.singles.append(pack(opcode, FIELDS + len(data), cid, seq, t, publish) + data)
                s_time.append(t), steps_before.append(steps), chans.append(cid)
                sizes.append(HEAD.itemsize + len(data))
                self.units_before.append(self.units_before[-1] + 1)
                continue
            b, ids = item.block, item.channels
            for j, ((k, data, t), place) in enumerate(zip(b.singles, b.single_at)):
                self.singles.append(pack(opcode, FIELDS + len(data), ids[k], 0, t, t) + data)
                s_time.append(t), steps_before.append(steps + place - j), chans.append(ids[k])
                sizes.append(HEAD.itemsize + len(data))
            n = b.n_steps
            if n:
                self.blocks.append(item)
                key = _layout_key(b)
                stream = self.streams.get(key)
                if stream is None:
                    stream = self.streams[key] = _Stream(len(self.streams))
                in_stream.append((stream.number, len(stream.blocks)))
                stream.blocks.append(item), stream.first_row.append(stream.rows)
                stream.rows += n
                steps += n
            self.units_before.append(self.units_before[-1] + len(b.singles) + n)
        self.S = S = len(self.singles)
        self.block_stream, self.block_local = np.array(in_stream, np.intp).reshape(-1, 2).T
        # a unit's place in write order: the units written before it, singles and steps
        before = np.array(steps_before, np.int64)
        at = np.arange(steps)
        self.seq = np.concatenate(
            (np.arange(S) + before, at + np.searchsorted(before, at, 'right'))
        )
        self._tables(s_time, sizes, chans)

    def _tables(self, s_time, sizes, chans) -> None:
        blocks = self.blocks
        n = np.array([b.block.n_steps for b in blocks], np.int64)
        K = np.array([len(b.block.steps) for b in blocks], np.int64)
        step_sizes = [HEAD.itemsize + r.shape[1] for b in blocks for _, r in b.block.steps]
        step_chans = [b.channels[k] for b in blocks for k, _ in b.block.steps]
        self.table_size = np.array(sizes + step_sizes, np.int64)
        self.table_channel = np.array(chans + step_chans, np.uint16)
        #: each group unit's block, and its step there
        self.group_block = np.repeat(np.arange(len(blocks)), n)
        self.group_step = np.arange(len(self.group_block)) - np.repeat(np.cumsum(n) - n, n)
        times = [np.array(s_time, np.int64)] + [b.block.times for b in blocks]
        self.time = np.concatenate(times) if len(times) > 1 else times[0]
        block_first = self.S + np.cumsum(K) - K
        self.first = np.concatenate((np.arange(self.S), block_first[self.group_block]))
        self.count = np.concatenate((np.ones(self.S, np.int64), K[self.group_block]))


def _stacked(sources: list, index: np.ndarray):
    """Return rows ``index`` of the sources' rows one after the other."""
    stack = getattr(type(sources[0]), 'stack', None)
    if stack is not None:  # one type and template: the block layout's key
        return stack(sources, index)
    return np.concatenate([np.asarray(s, np.uint8) for s in sources]).take(index, axis=0)


_ROW_LAYOUTS: dict[tuple, tuple] = {}


def _row_layout(key: tuple, steps) -> tuple:
    """Return a step's bytes but for the variable fields, and its record heads' fields.

    The fields (a structured dtype over the step's W bytes): each record's channel id
    ``c{k}``, and its log and publish time ``t{k}``.
    """
    made = _ROW_LAYOUTS.get(key)
    if made is None:
        parts, names, formats, offsets, at = [], [], [], [], 0
        for k, (_, r) in enumerate(steps):
            L = r.shape[1]
            parts.append(HEAD_STRUCT.pack(Opcode.MESSAGE, FIELDS + L, 0, 0, 0, 0))
            tpl = getattr(r, 'row_template', None)
            parts.append(bytes(L) if tpl is None else np.asarray(tpl, np.uint8).tobytes())
            names += [f'c{k}', f't{k}']  # the log and publish times: one field of two
            formats += [HEAD.fields['channel'][0], ('<u8', (2,))]
            offsets += [at + HEAD.fields['channel'][1], at + HEAD.fields['log_time'][1]]
            at += HEAD.itemsize + L
        fields = {'names': names, 'formats': formats, 'offsets': offsets, 'itemsize': at}
        made = _ROW_LAYOUTS.setdefault(
            key, (np.frombuffer(b''.join(parts), np.uint8), np.dtype(fields))
        )
    return made


def _stream_rows(ep: _Epoch, stream: _Stream, units: np.ndarray) -> np.ndarray:
    """Return the stream's steps ``units`` (group units, in log-time order) as (M, W) rows.

    The rows are written in that order: the values, stamps, times and channel ids are taken
    in it first (each topic's of every block at once).
    """
    g = units - ep.S
    blocks = stream.blocks
    where = ep.block_local[ep.group_block[g]]  # each row's block
    rows = np.asarray(stream.first_row, np.int64)[where] + ep.group_step[g]
    steps = blocks[0].block.steps
    row, heads = _row_layout(_layout_key(blocks[0].block), steps)
    out = _scratch(('rows', stream.number), len(g) * len(row)).reshape(len(g), len(row))
    out[:] = row
    rec = out.view(heads)[:, 0]
    ids = np.array([[b.channels[k] for k, _ in b.block.steps] for b in blocks], np.uint16)
    chans, times = ids.take(where, axis=0), ep.time[units][:, None]
    at = 0
    for k, (_, r) in enumerate(steps):
        rec[f'c{k}'], rec[f't{k}'] = chans[:, k], times
        data = out[:, at + HEAD.itemsize : at + HEAD.itemsize + r.shape[1]]
        made = _stacked([b.block.steps[k][1] for b in blocks], rows)
        if hasattr(made, 'write_values'):
            made.write_values(data)
        elif hasattr(made, 'write_into'):
            made.write_into(data)
        else:
            data[:] = made
        at += HEAD.itemsize + r.shape[1]
    return out


def _sorted_pieces(ep: _Epoch, order: np.ndarray) -> list:
    """Return the records of the units ``order`` (all, in log-time order) as byte pieces.

    A piece is a single's record or a run of one stream's step rows (a flat uint8 view of
    a buffer kept for the next epoch: valid until then).
    """
    S = ep.S
    kind = np.full(len(order), -1, np.int64)  # a single's own run, or its stream's number
    group = order >= S
    rank = np.zeros(len(order), np.int64)
    rows = []
    kind[group] = ep.block_stream[ep.group_block[order[group] - S]]
    for s, stream in enumerate(ep.streams.values()):
        at = np.flatnonzero(kind == s)
        rank[at] = np.arange(len(at))
        rows.append(_stream_rows(ep, stream, order[at]))
    start = np.flatnonzero(np.concatenate(([True], (kind[1:] != kind[:-1]) | (kind[1:] < 0))))
    stop = np.append(start[1:], len(order)).tolist()
    parts, singles = [], ep.singles
    for a, b, k in zip(start.tolist(), stop, kind[start].tolist()):
        if k < 0:
            parts.append(singles[int(order[a])])
        else:
            parts.append(rows[k][int(rank[a]) : int(rank[a]) + b - a].reshape(-1))
    return parts


class _Pieces:
    """Byte pieces read in order, a range at a time, without joining them all first."""

    __slots__ = ('pieces', 'ends', 'i', 'start')

    def __init__(self, pieces: list):
        self.pieces, self.ends = pieces, np.cumsum([len(p) for p in pieces]).tolist()
        self.i = self.start = 0  # the piece the next range starts in, and its first byte

    def take(self, lo: int, hi: int) -> np.ndarray:
        """Return bytes ``lo:hi`` joined (valid until the next call); ``lo``: the last ``hi``."""
        out, at = _scratch('chunk', hi - lo), 0
        while lo < hi:
            piece, end = self.pieces[self.i], self.ends[self.i]
            a, b = lo - self.start, min(hi, end) - self.start
            if type(piece) is bytes:
                piece = np.frombuffer(piece, np.uint8)
            out[at : at + b - a] = piece[a:b]
            at += b - a
            lo = min(hi, end)
            if lo == end:
                self.i, self.start = self.i + 1, end
        return out


def _count(stats, ep: _Epoch, order: np.ndarray, n_before: np.ndarray) -> None:
    """Add the sorted records to mcap's statistics as add_message does, channel counts included.

    New channels enter the counts in the order their first message comes: the Statistics
    record lists them in that order.  Counted per table entry (a single's record, or one
    topic's records of a block): its records and where the first of them is.
    """
    lo, hi = int(ep.time.min()), int(ep.time.max())
    stats.message_start_time = (
        lo if stats.message_count == 0 else min(stats.message_start_time, lo)
    )
    stats.message_end_time = max(stats.message_end_time, hi)
    stats.message_count += int(n_before[-1])
    place = np.empty_like(order)  # each unit's place in log-time order
    place[order] = np.arange(len(order))
    S = ep.S
    uses, first, within = [1] * S, [place[:S]], [np.zeros(S, np.int64)]
    if ep.blocks:
        n = [b.block.n_steps for b in ep.blocks]
        K = [len(b.block.steps) for b in ep.blocks]
        uses += [m for m, k in zip(n, K) for _ in range(k)]
        first.append(np.repeat(np.minimum.reduceat(place[S:], np.cumsum([0, *n[:-1]])), K))
        within.append(np.arange(sum(K)) - np.repeat(np.cumsum(K) - K, K))
    at = n_before[np.concatenate(first)] + np.concatenate(within)  # each entry's first record
    counts, chans = stats.channel_message_counts, ep.table_channel.tolist()
    for e in np.argsort(at).tolist():
        counts[chans[e]] += uses[e]


def add_held(state: tuple, held: list, cuts: set[int], end_chunk: Callable | None) -> None:
    """Write held records sorted by log time into mcap's chunks, as the per-message path does.

    ``state`` is :func:`~cpi2_ros.bags.layout.chunk_state`'s (of an mcap writer that writes no
    message index: none is kept); ``cuts`` the held item counts at each flush.  A chunk ends at
    a cut where every record held before it sorts before every record after it
    (``end_chunk``), and once it holds more than the chunk size.
    """
    ep = _Epoch(held)
    if len(ep.time) == 0:
        return
    order = np.lexsort((ep.seq, ep.time))  # stable: a step's records stay together
    top = np.maximum.accumulate(ep.seq[order])
    count = ep.count[order]
    n_before = np.zeros(len(order) + 1, np.int64)  # records before each sorted unit
    np.cumsum(count, out=n_before[1:])
    before = ep.units_before
    cut = sorted({before[c] for c in cuts if 0 < c < len(before)}) if end_chunk else []
    cut = [int(n_before[c]) for c in cut if top[c - 1] == c - 1]  # all before sort before
    n = int(n_before[-1])
    # each sorted record's entry in the table: its unit's first entry, then one a record
    entry = np.arange(n) + np.repeat(ep.first[order] - n_before[:-1], count)
    total = np.zeros(n + 1, np.int64)
    np.cumsum(ep.table_size[entry], out=total[1:])
    _count(state[1], ep, order, n_before)
    sorted_units = (ep.time[order], n_before, total)
    pieces = _Pieces(_sorted_pieces(ep, order))
    a = 0
    for b in [*cut, n] if not cut or cut[-1] < n else cut:
        while a < b:
            a = _add_chunk_part(state, pieces, sorted_units, a, b)
        if cut and b <= cut[-1]:
            end_chunk()


def _add_chunk_part(state, pieces: _Pieces, sorted_units, a: int, b: int) -> int:
    """Append sorted records ``a`` up to at most ``b`` to the chunk; return where it stopped.

    The chunk ends (``finalize``) after the record that takes it past the chunk size.
    ``sorted_units``: the units' log times in log-time order, the records before each, and
    the bytes before each record.
    """
    builder, _, chunk_size, finalize = state
    times, n_before, total = sorted_units
    room = int(total[a]) + chunk_size - builder.record_writer.count
    stop = min(max(int(np.searchsorted(total, room, side='right')), a + 1), b)
    full = builder.record_writer.count + int(total[stop] - total[a]) > chunk_size
    first, last = np.searchsorted(n_before, (a, stop - 1), side='right') - 1
    lo, hi = int(times[first : last + 1].min()), int(times[first : last + 1].max())
    if builder.num_messages == 0:
        builder.message_start_time = lo
    builder.message_start_time = min(builder.message_start_time, lo)
    builder.message_end_time = max(builder.message_end_time, hi)
    builder.num_messages += stop - a
    builder.record_writer.write(pieces.take(int(total[a]), int(total[stop])))
    if full:
        finalize()
    return stop
