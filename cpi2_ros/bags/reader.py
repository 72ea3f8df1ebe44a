"""Read MCAP bags, finished or ``.partial``.

:func:`read_raw`, :func:`read_messages`, :func:`bag_summary`.

They scan the file sequentially (the MCAP stream reader), so they work the same on finished
bags and on truncated ``.partial`` files, with or without message and chunk indexes: they
return every message of every chunk that is intact (CRC-checked) and stop quietly at a
truncated tail.  Messages come in file order, which for the learner's bags is log-time order
(an unindexed bag is written sorted, see :mod:`cpi2_ros.bags.writer`).  Only
:func:`read_messages` with ``decoder="rclpy"`` imports rclpy.
"""

from __future__ import annotations

import importlib
import os
from collections import Counter
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from mcap.exceptions import McapError
from mcap.records import Channel, Chunk, ChunkIndex, DataEnd, Footer, Header, Message
from mcap.records import MessageIndex, Metadata, Schema, Statistics
from mcap.stream_reader import StreamReader, breakup_chunk

from .writer import PARTIAL_SUFFIX, STATUS_METADATA_NAME

__all__ = ['bag_summary', 'message_class', 'read_messages', 'read_raw']


class _Scan:
    """Sequential, fault-tolerant pass over an MCAP file."""

    def __init__(self, path):
        self.path = Path(os.fspath(path))
        self.header: Header | None = None
        self.schemas: dict[int, Schema] = {}
        self.channels: dict[int, Channel] = {}
        self.metadata: list[tuple[str, dict[str, str]]] = []
        self.compressions: Counter = Counter()
        self.statistics: Statistics | None = None
        self.data_end = False
        self.footer: Footer | None = None
        self.finished = False  # footer and closing magic read
        self.errors: list[str] = []
        self.corrupt_chunks = 0
        self.message_count = 0
        self.indexes = Counter()  # 'message', 'chunk': index records seen

    def _handle(self, record) -> Message | None:
        if isinstance(record, Message):
            if record.channel_id not in self.channels:
                self.errors.append(f'message on unknown channel {record.channel_id}')
                return None
            self.message_count += 1
            return record
        if isinstance(record, Schema):
            self.schemas[record.id] = record
        elif isinstance(record, Channel):
            self.channels[record.id] = record
        elif isinstance(record, Metadata):
            self.metadata.append((record.name, dict(record.metadata)))
        elif isinstance(record, Header):
            self.header = record
        elif isinstance(record, Statistics):
            self.statistics = record
        elif isinstance(record, MessageIndex):
            self.indexes['message'] += 1
        elif isinstance(record, ChunkIndex):
            self.indexes['chunk'] += 1
        elif isinstance(record, DataEnd):
            self.data_end = True
        elif isinstance(record, Footer):
            self.footer = record
        return None

    def messages(self) -> Iterator[Message]:
        try:
            size = self.path.stat().st_size
            fh = open(self.path, 'rb')  # noqa: SIM115
        except OSError as exc:
            self.errors.append(f'cannot open: {exc}')
            return
        with fh:
            # a record cannot be longer than the file: stops garbage lengths early
            reader = StreamReader(
                fh, emit_chunks=True, validate_crcs=True, record_size_limit=max(size, 1)
            )
            records = reader.records
            while True:
                try:
                    record = next(records)
                except StopIteration:
                    self.finished = self.footer is not None
                    return
                except Exception as exc:  # noqa: BLE001 - truncated or corrupt tail
                    detail = f'{type(exc).__name__}: {exc}' if str(exc) else type(exc).__name__
                    self.errors.append(f'stopped reading at byte {fh.tell()} of {size}: {detail}')
                    return
                if isinstance(record, Chunk):
                    self.compressions[record.compression or 'none'] += 1
                    try:
                        inner = breakup_chunk(record, validate_crc=True)
                    except Exception as exc:  # noqa: BLE001 - skip a corrupt chunk
                        self.corrupt_chunks += 1
                        self.errors.append(f'corrupt chunk: {type(exc).__name__}: {exc}')
                        continue
                    for rec in inner:
                        msg = self._handle(rec)
                        if msg is not None:
                            yield msg
                else:
                    msg = self._handle(record)
                    if msg is not None:
                        yield msg

    def merged_metadata(self) -> dict[str, dict[str, str]]:
        out: dict[str, dict[str, str]] = {}
        for name, data in self.metadata:
            out.setdefault(name, {}).update(data)
        return out

    def type_of(self, channel: Channel) -> str:
        schema = self.schemas.get(channel.schema_id)
        return schema.name if schema is not None else ''


def read_raw(path) -> Iterator[tuple[str, str, int, bytes]]:
    """Yield the serialized messages of a bag, finished or ``.partial``.

    Parameters
    ----------
    path : str or os.PathLike
        An MCAP file.

    Yields
    ------
    topic : str
    type_name : str
        ``pkg/msg/Name``.
    log_time_ns : int
    data : bytes
        The CDR bytes, ready for ``rclpy.serialization.deserialize_message``
        or a raw publisher.
    """
    scan = _Scan(path)
    for msg in scan.messages():
        channel = scan.channels[msg.channel_id]
        yield channel.topic, scan.type_of(channel), msg.log_time, msg.data


def message_class(type_name: str):
    """Return the installed generated message class of ``pkg/msg/Name``.

    Raises
    ------
    ImportError, AttributeError, ValueError
        If the package or the type is not installed, or the name is not ``pkg/msg/Name``.
    """
    pkg, namespace, name = type_name.split('/')
    return getattr(importlib.import_module(f'{pkg}.{namespace}'), name)


def read_messages(path, decoder: str = 'mcap_ros2') -> Iterator[tuple[str, str, int, Any]]:
    """Yield the decoded messages of a bag, finished or ``.partial``.

    Parameters
    ----------
    path : str or os.PathLike
        An MCAP file.
    decoder : {"mcap_ros2", "rclpy"}, optional
        ``"mcap_ros2"`` (default) decodes with the ``mcap_ros2`` decoder from
        the schema embedded in the bag (attribute access like rclpy
        messages); ``"rclpy"`` deserializes into the installed rclpy classes.

    Yields
    ------
    topic : str
    type_name : str
    log_time_ns : int
    msg : object
        The decoded message.

    Raises
    ------
    mcap.exceptions.McapError
        If an intact message cannot be decoded with its schema.
    """
    if decoder not in ('mcap_ros2', 'rclpy'):
        raise ValueError(f'decoder must be "mcap_ros2" or "rclpy", got {decoder!r}')
    scan = _Scan(path)
    decoders: dict[int, Any] = {}
    if decoder == 'mcap_ros2':
        from mcap_ros2.decoder import DecoderFactory

        factory = DecoderFactory()
    else:
        from rclpy.serialization import deserialize_message
    for msg in scan.messages():
        channel = scan.channels[msg.channel_id]
        decode = decoders.get(msg.channel_id)
        if decode is None:
            schema = scan.schemas.get(channel.schema_id)
            if decoder == 'mcap_ros2':
                decode = factory.decoder_for(channel.message_encoding, schema)
                if decode is None:
                    raise McapError(
                        f'no ROS 2 decoder for topic {channel.topic!r} '
                        f'(encoding {channel.message_encoding!r})'
                    )
            else:
                cls = message_class(scan.type_of(channel))
                decode = (lambda c: lambda data: deserialize_message(data, c))(cls)
            decoders[msg.channel_id] = decode
        yield channel.topic, scan.type_of(channel), msg.log_time, decode(msg.data)


def _nonzero(counts) -> dict[int, int]:
    return {k: v for k, v in counts.items() if v}


def _incomplete_reasons(p: Path, scan, counts, status) -> list[str]:
    """Return why a scanned bag is not complete (empty when it is)."""
    reasons = []
    if not scan.finished:
        reasons.append('file is not finished (no footer): truncated or still being written')
    if scan.corrupt_chunks:
        reasons.append(f'{scan.corrupt_chunks} corrupt chunk(s)')
    stats = scan.statistics
    if stats is not None and stats.message_count != scan.message_count:
        n = stats.message_count
        reasons.append(f'statistics count {n} messages, {scan.message_count} read')
    elif stats is not None and _nonzero(stats.channel_message_counts) != _nonzero(counts):
        reasons.append('statistics count other messages per channel than those read')
    if status.get('complete', 'true') != 'true':
        reasons.append(
            'marked incomplete by its writer'
            + (f" ({status['error']})" if status.get('error') else '')
        )
    if p.name.endswith(PARTIAL_SUFFIX):
        reasons.append('name ends in .partial')
    return reasons


def bag_summary(path) -> dict[str, Any]:
    """Summarize a bag without decoding it; never raises for a bad file.

    Parameters
    ----------
    path : str or os.PathLike
        An MCAP file, finished or ``.partial`` (possibly truncated).

    Returns
    -------
    dict
        ``path``, ``size_bytes``, ``profile``, ``library``,
        ``topics`` (sorted list), ``types`` ({topic: type}), ``counts``
        ({topic: messages read}), ``qos`` ({topic: offered_qos_profiles}),
        ``message_count``, ``start_time_ns`` and ``end_time_ns`` (None when
        empty), ``metadata`` ({record name: merged str dict}),
        ``chunk_count``, ``chunk_compression`` (sorted list, e.g.
        ``["zstd"]``), ``indexes`` ({"message": n, "chunk": n}: the index
        records found; zero for the default unindexed layout),
        ``corrupt_chunks``, ``complete`` (bool), ``reason`` (why not
        complete, or None) and ``errors`` (list of str).

        ``complete`` is True only for a file read to its footer and closing
        magic without a corrupt chunk, whose statistics (total and per
        channel) agree with the messages read, whose name does not end in
        ``.partial`` and which is not marked ``cpi2_status.complete = "false"``.
    """
    p = Path(os.fspath(path))
    scan = _Scan(p)
    counts: Counter = Counter()
    start = end = None
    for msg in scan.messages():
        counts[msg.channel_id] += 1
        t = msg.log_time
        start = t if start is None or t < start else start
        end = t if end is None or t > end else end
    metadata = scan.merged_metadata()
    topics = {c.topic: c for c in scan.channels.values()}
    reasons = _incomplete_reasons(p, scan, counts, metadata.get(STATUS_METADATA_NAME, {}))
    try:
        size = p.stat().st_size
    except OSError:
        size = None
    return {
        'path': str(p),
        'size_bytes': size,
        'profile': scan.header.profile if scan.header else None,
        'library': scan.header.library if scan.header else None,
        'topics': sorted(topics),
        'types': {t: scan.type_of(c) for t, c in sorted(topics.items())},
        'counts': {t: counts.get(c.id, 0) for t, c in sorted(topics.items())},
        'qos': {t: c.metadata.get('offered_qos_profiles', '') for t, c in sorted(topics.items())},
        'message_count': scan.message_count,
        'start_time_ns': start,
        'end_time_ns': end,
        'metadata': metadata,
        'chunk_count': sum(scan.compressions.values()),
        'chunk_compression': sorted(scan.compressions),
        'indexes': {'message': scan.indexes['message'], 'chunk': scan.indexes['chunk']},
        'corrupt_chunks': scan.corrupt_chunks,
        'complete': not reasons,
        'reason': '; '.join(reasons) or None,
        'errors': list(scan.errors),
    }
