"""Per-epoch MCAP bags, written the way rosbag2's MCAP storage writes them.

Writing
-------
:class:`EpochBagWriter` writes ``PATH.partial`` and only renames it to
``PATH`` (``…/bags/epoch_NNNN.mcap``) in :meth:`EpochBagWriter.close`, after
finishing the MCAP summary, flushing and fsyncing, so that a finished-looking
bag is always a complete one. The file follows the MCAP ``ros2`` profile as
rosbag2_storage_mcap (Jazzy/Kilted) produces it:

* header profile ``ros2``; zstd-compressed chunks with CRCs, message indexes,
  chunk indexes, statistics and summary offsets;
* one schema per type: encoding ``ros2msg``, name ``pkg/msg/Name``, data
  :func:`msg_helpers.schema.schema_text` (the ``.msg`` texts concatenated under
  ``MSG:`` headers);
* one channel per topic: message encoding ``cdr`` and metadata
  ``offered_qos_profiles`` (a YAML string in rosbag2's metadata-version-9
  form, see :func:`format_qos_profiles`) and ``topic_type_hash`` (RIHS01);
* a metadata record ``rosbag2`` with key ``serialized_metadata`` (the
  version-9 ``BagMetadata`` YAML that ``ros2 bag info``/``play`` read for a
  bare ``.mcap`` path; its ``custom_data`` holds the epoch metadata);
* metadata records ``cpi2_epoch`` (the string key/values passed as
  ``metadata``; later :meth:`~EpochBagWriter.update_metadata` calls append
  another, and readers merge them in file order) and ``cpi2_status``
  (``complete: "true"`` on close, ``"false"`` plus ``error`` on abort).

Messages are written as the raw CDR bytes that rclpy raw subscriptions
deliver (:meth:`~EpochBagWriter.write`), or serialized from message objects
(:meth:`~EpochBagWriter.write_message`). Only whole chunks reach the disk:
call :meth:`~EpochBagWriter.flush` at rollout boundaries so that a crash loses
at most the rollout in progress.

Reading
-------
:func:`read_raw`, :func:`read_messages` and :func:`bag_summary` scan the file
sequentially (the MCAP stream reader), so they work the same on finished bags
and on truncated ``.partial`` files: they return every message of every chunk
that is intact (CRC-checked) and stop quietly at a truncated tail. Messages
come in file order, which for these bags is write order.

Other readers
-------------
``rosbags`` (0.11.9) opens the file itself: ``rosbags.rosbag2.Reader(path)``
and ``rosbags.highlevel.AnyReader([Path(path)])`` pick their MCAP storage
reader from the ``.mcap`` suffix and need no ``metadata.yaml``; AnyReader
builds its types from the embedded ``ros2msg`` schemas. ``ros2 bag info``
and ``ros2 bag play`` (Jazzy and later) take the ``.mcap`` path too.
"""

from __future__ import annotations

import json
import os
import threading
from collections import Counter
from collections.abc import Callable, Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

import yaml
from mcap.exceptions import McapError
from mcap.records import Channel, Chunk, DataEnd, Footer, Header, Message, Metadata, Schema
from mcap.records import Statistics
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap.writer import LIBRARY_IDENTIFIER as MCAP_LIBRARY
from mcap.writer import CompressionType
from mcap.writer import Writer as McapWriter

from msg_helpers.schema import schema_text, type_hash, type_name_of

__all__ = [
    'BAG_METADATA_NAME',
    'EpochBagWriter',
    'QOS_PRESETS',
    'STATUS_METADATA_NAME',
    'bag_summary',
    'format_qos_profiles',
    'read_messages',
    'read_raw',
]

#: Name of the MCAP metadata record holding the writer's ``metadata`` dict.
BAG_METADATA_NAME = 'cpi2_epoch'
#: Name of the MCAP metadata record marking a bag complete or aborted.
STATUS_METADATA_NAME = 'cpi2_status'
PARTIAL_SUFFIX = '.partial'
ROSBAG2_METADATA_VERSION = 9

try:
    from importlib.metadata import version as _pkg_version
    _VERSION = _pkg_version('cpi2_ros')
except Exception:  # noqa: BLE001 - not installed as a distribution
    _VERSION = '0.1.0'
LIBRARY = f'cpi2_ros/{_VERSION} {MCAP_LIBRARY}'

# RMW_DURATION_INFINITE as rosbag2 stores it (Fast DDS reports it for "unset").
_INFINITE = (9223372036, 854775807)

_QOS_DEFAULTS: dict[str, Any] = {
    'history': 'keep_last',
    'depth': 10,
    'reliability': 'reliable',
    'durability': 'volatile',
    'deadline': _INFINITE,
    'lifespan': _INFINITE,
    'liveliness': 'automatic',
    'liveliness_lease_duration': _INFINITE,
    'avoid_ros_namespace_conventions': False,
}

#: Named QoS offers accepted by :meth:`EpochBagWriter.add_topic`.
QOS_PRESETS: dict[str, dict[str, Any]] = {
    'reliable': {},
    'best_effort': {'reliability': 'best_effort'},
    'transient_local': {'depth': 1, 'durability': 'transient_local'},
    'sensor_data': {'depth': 5, 'reliability': 'best_effort'},
}

_QOS_ENUMS = {
    'history': {'system_default', 'keep_last', 'keep_all', 'unknown'},
    'reliability': {'system_default', 'reliable', 'best_effort', 'best_available', 'unknown'},
    'durability': {'system_default', 'transient_local', 'volatile', 'best_available',
                   'unknown'},
    'liveliness': {'system_default', 'automatic', 'manual_by_topic', 'best_available',
                   'unknown'},
}
_QOS_DURATIONS = ('deadline', 'lifespan', 'liveliness_lease_duration')


# ------------------------------------------------------------------ QoS


def _duration(value, key: str) -> tuple[int, int]:
    if isinstance(value, Mapping):
        return int(value['sec']), int(value['nsec'])
    if isinstance(value, tuple) and len(value) == 2:
        return int(value[0]), int(value[1])
    ns = getattr(value, 'nanoseconds', value)  # rclpy Duration or int ns
    if isinstance(ns, int) and not isinstance(ns, bool) and ns >= 0:
        return divmod(ns, 1_000_000_000)
    raise ValueError(f'QoS {key} must be {{sec, nsec}}, (sec, nsec) or int ns, got {value!r}')


def _qos_from_rclpy(profile) -> dict[str, Any]:
    # Report an rclpy profile the way rmw_fastrtps reports it to rosbag2:
    # unset durations become infinite, default liveliness becomes automatic.
    out = {
        'history': profile.history.name.lower(),
        'depth': int(profile.depth),
        'reliability': profile.reliability.name.lower(),
        'durability': profile.durability.name.lower(),
        'liveliness': profile.liveliness.name.lower(),
        'avoid_ros_namespace_conventions': bool(profile.avoid_ros_namespace_conventions),
    }
    if out['liveliness'] == 'system_default':
        out['liveliness'] = 'automatic'
    for key in _QOS_DURATIONS:
        ns = getattr(profile, key).nanoseconds
        out[key] = _INFINITE if ns == 0 else divmod(ns, 1_000_000_000)
    return out


def _normalize_qos(qos) -> list[dict[str, Any]]:
    if isinstance(qos, (list, tuple)):
        return [p for item in qos for p in _normalize_qos(item)]
    if isinstance(qos, str):
        if qos not in QOS_PRESETS:
            raise ValueError(f'unknown QoS preset {qos!r}; use one of {sorted(QOS_PRESETS)} '
                             'or a dict')
        overrides: Mapping[str, Any] = QOS_PRESETS[qos]
    elif isinstance(qos, Mapping):
        overrides = qos
    elif hasattr(qos, 'reliability') and hasattr(qos, 'history'):
        overrides = _qos_from_rclpy(qos)
    else:
        raise TypeError(f'QoS must be a preset name, a dict, an rclpy QoSProfile or a list, '
                        f'got {type(qos).__name__}')
    unknown = set(overrides) - set(_QOS_DEFAULTS)
    if unknown:
        raise ValueError(f'unknown QoS keys {sorted(unknown)}')
    profile = {**_QOS_DEFAULTS, **overrides}
    for key, allowed in _QOS_ENUMS.items():
        value = profile[key]
        value = getattr(value, 'name', value)
        if not isinstance(value, str) or value.lower() not in allowed:
            raise ValueError(f'QoS {key} must be one of {sorted(allowed)}, got {value!r}')
        profile[key] = value.lower()
    depth = profile['depth']
    if not isinstance(depth, int) or isinstance(depth, bool) or depth < 0:
        raise ValueError(f'QoS depth must be a non-negative int, got {depth!r}')
    for key in _QOS_DURATIONS:
        profile[key] = _duration(profile[key], key)
    profile['avoid_ros_namespace_conventions'] = bool(profile['avoid_ros_namespace_conventions'])
    return [profile]


_OFFERED_QOS: dict[tuple, tuple[list[dict[str, Any]], str]] = {}


def _qos_key(qos) -> tuple | None:
    """A hashable key for a preset name or an rclpy profile (None: not cached)."""
    if isinstance(qos, str):
        return ('preset', qos)
    if hasattr(qos, 'reliability') and hasattr(qos, 'history') and not isinstance(qos, Mapping):
        try:
            return ('rclpy', qos.history.name, int(qos.depth), qos.reliability.name, qos.durability.name,
                    qos.liveliness.name, bool(qos.avoid_ros_namespace_conventions),
                    *(getattr(qos, k).nanoseconds for k in _QOS_DURATIONS))
        except AttributeError:
            return None
    return None


def _offered_qos(qos) -> tuple[list[dict[str, Any]], str]:
    """The normalized profiles and their rosbag2 text; the same few profiles are registered
    in every epoch's bag, so those given by name or as rclpy profiles are built once."""
    key = _qos_key(qos)
    hit = _OFFERED_QOS.get(key) if key is not None else None
    if hit is None:
        profiles = _normalize_qos(qos)
        hit = (profiles, format_qos_profiles(profiles))
        if key is not None and len(_OFFERED_QOS) < 256:
            _OFFERED_QOS[key] = hit
    return [dict(p) for p in hit[0]], hit[1]


def _qos_dicts(profiles: Sequence[Mapping[str, Any]]) -> list[dict[str, Any]]:
    return [{
        'history': p['history'],
        'depth': p['depth'],
        'reliability': p['reliability'],
        'durability': p['durability'],
        'deadline': {'sec': p['deadline'][0], 'nsec': p['deadline'][1]},
        'lifespan': {'sec': p['lifespan'][0], 'nsec': p['lifespan'][1]},
        'liveliness': p['liveliness'],
        'liveliness_lease_duration': {'sec': p['liveliness_lease_duration'][0],
                                      'nsec': p['liveliness_lease_duration'][1]},
        'avoid_ros_namespace_conventions': p['avoid_ros_namespace_conventions'],
    } for p in profiles]


def format_qos_profiles(qos="reliable") -> str:
    """Return the ``offered_qos_profiles`` string that rosbag2 stores per channel.

    The format is what rosbag2 (metadata version 9, Jazzy and later) writes
    with ``YAML::Dump`` of the profile list: a block sequence of maps with the
    keys in rmw order and enum values as rmw strings, no trailing newline::

        - history: keep_last
          depth: 10
          reliability: reliable
          durability: volatile
          deadline:
            sec: 9223372036
            nsec: 854775807
          lifespan:
            sec: 9223372036
            nsec: 854775807
          liveliness: automatic
          liveliness_lease_duration:
            sec: 9223372036
            nsec: 854775807
          avoid_ros_namespace_conventions: false

    Parameters
    ----------
    qos : str, dict, rclpy.qos.QoSProfile or list of these
        A preset name from :data:`QOS_PRESETS`, a dict of overrides of the
        ``"reliable"`` offer (durations as ``{"sec", "nsec"}``, ``(sec,
        nsec)`` or int ns), an rclpy profile, or one entry per publisher.

    Returns
    -------
    str
        The YAML text.

    Raises
    ------
    ValueError, TypeError
        For unknown presets, keys or enum values.
    """
    lines = []
    for p in _normalize_qos(qos):
        lines += [
            f"- history: {p['history']}",
            f"  depth: {p['depth']}",
            f"  reliability: {p['reliability']}",
            f"  durability: {p['durability']}",
        ]
        for key in ('deadline', 'lifespan'):
            lines += [f'  {key}:', f'    sec: {p[key][0]}', f'    nsec: {p[key][1]}']
        lines.append(f"  liveliness: {p['liveliness']}")
        d = p['liveliness_lease_duration']
        lines += ['  liveliness_lease_duration:', f'    sec: {d[0]}', f'    nsec: {d[1]}']
        lines.append('  avoid_ros_namespace_conventions: '
                     f"{'true' if p['avoid_ros_namespace_conventions'] else 'false'}")
    return '\n'.join(lines)


# ----------------------------------------------------------------- writer


def _json_default(value):
    if hasattr(value, 'tolist'):
        return value.tolist()
    return str(value)


def _metadata_strings(data: Mapping | None) -> dict[str, str]:
    """MCAP metadata is str -> str: keep strings, JSON-encode anything else."""
    out = {}
    for key, value in (data or {}).items():
        out[str(key)] = value if isinstance(value, str) else json.dumps(
            value, sort_keys=True, default=_json_default)
    return out


_YAML_DUMPER = getattr(yaml, 'CSafeDumper', yaml.SafeDumper)  # libyaml: about 10x faster


def _yaml_block(data) -> str:
    return yaml.dump(data, Dumper=_YAML_DUMPER, default_flow_style=False, sort_keys=False)


def _topic_metadata(t: '_TopicInfo') -> dict[str, Any]:
    return {'name': t.name, 'type': t.type_name, 'serialization_format': 'cdr',
            'offered_qos_profiles': _qos_dicts(t.qos), 'type_description_hash': t.type_hash}


_TOPIC_YAML: dict[tuple, str] = {}


def _topic_yaml(t: '_TopicInfo') -> str:
    """The ``- topic_metadata: ...`` block of one topic in rosbag2's metadata (cached)."""
    key = (t.name, t.type_name, t.qos_text, t.type_hash)
    text = _TOPIC_YAML.get(key)
    if text is None:
        if len(_TOPIC_YAML) > 4096:  # a long-lived process recording ever new topics
            _TOPIC_YAML.clear()
        text = _TOPIC_YAML[key] = _yaml_block([{'topic_metadata': _topic_metadata(t)}])
    return text


class _TopicInfo:
    __slots__ = ('name', 'type_name', 'channel_id', 'qos', 'qos_text', 'type_hash', 'count',
                 'sequence', 'msg_class')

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
        Epoch metadata, written at once as the ``cpi2_epoch`` metadata record
        (non-str values JSON-encoded) and, on close, as rosbag2
        ``custom_data``.
    overwrite : bool, optional
        Replace an existing finished bag at ``path``. Default False.
    chunk_size : int, optional
        Uncompressed bytes after which a chunk is compressed and written.
    compression : {"zstd", "lz4", "none"}, optional
        Chunk compression, zstd by default.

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

    def __init__(self, path, metadata: Mapping | None = None, *, overwrite: bool = False,
                 chunk_size: int = 1024 * 1024, compression: str = 'zstd'):
        self.path = Path(os.fspath(path))
        if self.path.suffix != '.mcap':
            raise ValueError(f'bag path must end in .mcap, got {str(self.path)!r}')
        if self.path.exists() and not overwrite:
            raise FileExistsError(f'refusing to overwrite finished bag {str(self.path)!r}')
        compressions = {'zstd': CompressionType.ZSTD, 'lz4': CompressionType.LZ4,
                        'none': CompressionType.NONE}
        if compression not in compressions:
            raise ValueError(f'compression must be one of {sorted(compressions)}')
        self.partial_path = self.path.with_name(self.path.name + PARTIAL_SUFFIX)
        self.overwrite = overwrite
        self.compression = compression
        self.metadata = _metadata_strings(metadata)
        self._lock = threading.RLock()
        self._topics: dict[str, _TopicInfo] = {}
        self._schemas: dict[str, int] = {}
        self._start_ns: int | None = None
        self._end_ns: int | None = None
        self._count = 0
        self._state = 'open'
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._fh = open(self.partial_path, 'wb')  # noqa: SIM115 - closed in close()/abort()
        try:
            self._writer = McapWriter(self._fh, chunk_size=chunk_size,
                                      compression=compressions[compression], enable_crcs=True)
            self._writer.start(profile='ros2', library=LIBRARY)
            self._writer.add_metadata(BAG_METADATA_NAME, dict(self.metadata))
        except BaseException:
            self._fh.close()
            raise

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
                    raise ValueError(f'topic {topic!r} already registered with type '
                                     f'{existing.type_name!r}, not {type_name!r}')
                return existing.channel_id
            profiles, qos_text = _offered_qos(qos)
            schema_id = self._schemas.get(type_name)
            if schema_id is None:
                text = schema_text(type_name)
                schema_id = self._writer.register_schema(type_name, 'ros2msg', text.encode())
                self._schemas[type_name] = schema_id
            digest = type_hash(type_name)
            channel_id = self._writer.register_channel(
                topic=topic, message_encoding='cdr', schema_id=schema_id,
                metadata={'offered_qos_profiles': qos_text, 'topic_type_hash': digest})
            self._topics[topic] = _TopicInfo(topic, type_name, channel_id, profiles, qos_text,
                                             digest)
            return channel_id

    def write(self, topic: str, serialized, log_time_ns: int,
              publish_time_ns: int | None = None) -> None:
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
            info.sequence += 1
            self._writer.add_message(channel_id=info.channel_id, log_time=log_time_ns,
                                     data=serialized, publish_time=publish_time_ns,
                                     sequence=info.sequence & 0xFFFFFFFF)
            info.count += 1
            self._count += 1
            if self._start_ns is None or log_time_ns < self._start_ns:
                self._start_ns = log_time_ns
            if self._end_ns is None or log_time_ns > self._end_ns:
                self._end_ns = log_time_ns

    def write_many(self, records) -> None:
        """Write ``(topic, serialized, log_time_ns)`` records in order: :meth:`write` for a batch.

        The checks are those of :meth:`write`, on every record; the lock is taken once. A
        record that fails them raises before anything of the batch is written.
        """
        checked = []
        for topic, serialized, t in records:
            info = self._topics.get(topic)
            if info is None:
                raise KeyError(f'topic {topic!r} is not registered; call add_topic first')
            t = int(t)
            if t < 0:
                raise ValueError('MCAP timestamps must be non-negative')
            checked.append((info, serialized if isinstance(serialized, bytes) else bytes(serialized), t))
        if not checked:
            return
        add = self._writer.add_message
        with self._lock:
            self._check_open()
            for info, data, t in checked:
                info.sequence += 1
                add(channel_id=info.channel_id, log_time=t, data=data, publish_time=t,
                    sequence=info.sequence & 0xFFFFFFFF)
                info.count += 1
            self._count += len(checked)
            times = [t for _, _, t in checked]
            lo, hi = min(times), max(times)
            self._start_ns = lo if self._start_ns is None else min(self._start_ns, lo)
            self._end_ns = hi if self._end_ns is None else max(self._end_ns, hi)

    def write_message(self, topic: str, msg, t_ns: int,
                      publish_time_ns: int | None = None) -> None:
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
                raise TypeError(f'topic {topic!r} has type {info.type_name!r}, '
                                f'got {type_name_of(cls)!r}')
            info.msg_class = cls
        self.write(topic, serialize_message(msg), t_ns, publish_time_ns)

    def add_metadata(self, name: str, data: Mapping) -> None:
        """Write an extra MCAP metadata record (values JSON-encoded unless str)."""
        with self._lock:
            self._check_open()
            self._writer.add_metadata(str(name), _metadata_strings(data))

    def update_metadata(self, data: Mapping) -> None:
        """Merge keys into the epoch metadata and append a ``cpi2_epoch`` record."""
        with self._lock:
            self._check_open()
            self.metadata.update(_metadata_strings(data))
            self._writer.add_metadata(BAG_METADATA_NAME, dict(self.metadata))

    def flush(self, fsync: bool = False) -> None:
        """End the current chunk and push it to the file.

        Messages are on disk (recoverable from a ``.partial`` after a crash)
        only once their chunk is written; call this at rollout boundaries.
        Each call ends a chunk, so calling it per message hurts compression.

        Parameters
        ----------
        fsync : bool, optional
            Also fsync the file.
        """
        with self._lock:
            self._check_open()
            flush = getattr(self._writer, 'flush', None)
            if flush is not None:  # mcap >= 1.3
                flush()
            self._fh.flush()
            if fsync:
                os.fsync(self._fh.fileno())

    # -- finishing

    def _rosbag2_info(self) -> dict[str, Any]:
        """The rosbag2 ``metadata.yaml`` content of the bag as written so far, as a dict."""
        start = self._start_ns or 0
        duration = (self._end_ns - self._start_ns) if self._count else 0
        name = self.path.name
        return {
            'version': ROSBAG2_METADATA_VERSION,
            'storage_identifier': 'mcap',
            'duration': {'nanoseconds': duration},
            'starting_time': {'nanoseconds_since_epoch': start},
            'message_count': self._count,
            'topics_with_message_count': [{
                'topic_metadata': _topic_metadata(t),
                'message_count': t.count,
            } for t in self._topics.values()],
            'compression_format': '',
            'compression_mode': '',
            'relative_file_paths': [name],
            'files': [{
                'path': name,
                'starting_time': {'nanoseconds_since_epoch': start},
                'duration': {'nanoseconds': duration},
                'message_count': self._count,
            }],
            'custom_data': dict(self.metadata),
            'ros_distro': os.environ.get('ROS_DISTRO') or 'kilted',
        }

    def _rosbag2_metadata(self) -> str:
        """``yaml.dump`` of :meth:`_rosbag2_info`, with each topic's block dumped once per process.

        The topics' QoS profiles are most of the document and the same in every epoch's bag;
        dumping them took most of a bag's close.  The text equals the plain dump (a test
        compares them): PyYAML puts a mapping's block sequence at the mapping's indent, so the
        three parts concatenate.
        """
        info = self._rosbag2_info()
        keys = list(info)
        cut = keys.index('topics_with_message_count')
        head = _yaml_block({k: info[k] for k in keys[:cut]})
        tail = _yaml_block({k: info[k] for k in keys[cut + 1:]})
        topics = ''.join(f'{_topic_yaml(t)}  message_count: {t.count}\n' for t in self._topics.values())
        return (head + 'topics_with_message_count:' + ('\n' + topics if topics else ' []\n') + tail).strip()

    def _finish_file(self, status: dict[str, str], sync: bool = True) -> None:
        try:
            self._writer.add_metadata(STATUS_METADATA_NAME, status)
            self._writer.finish()
        finally:
            self._fh.flush()
            if sync:
                self._sync_and_close()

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
            return self.finish()()

    def finish(self) -> Callable[[], Path]:
        """Write the bag's summary and rosbag2 metadata; return ``commit``, which fsyncs the
        file and renames it to the final path (what :meth:`close` does, in two halves).

        ``commit`` only waits on the disk, so a caller can run it on another thread while it
        goes on (the learner does); the writer takes no more messages meanwhile.  Until
        ``commit`` returns, only the ``.partial`` exists.

        Returns
        -------
        callable
            ``commit() -> pathlib.Path``, the final path; it raises as :meth:`close` does.
        """
        with self._lock:
            self._check_open()
            self._state = 'closing'
            try:
                self._writer.add_metadata('rosbag2',
                                          {'serialized_metadata': self._rosbag2_metadata()})
                self._finish_file({'complete': 'true', 'message_count': str(self._count)}, sync=False)
            except BaseException:
                self._state = 'aborted'
                if not self._fh.closed:
                    self._fh.close()
                raise

        def commit() -> Path:
            with self._lock:
                try:
                    self._sync_and_close()
                    self._publish()
                except BaseException:
                    self._state = 'aborted'
                    if not self._fh.closed:
                        self._fh.close()
                    raise
                self._state = 'closed'
                return self.path

        return commit

    def _publish(self) -> None:
        if self.overwrite:
            os.replace(self.partial_path, self.path)
        else:
            try:  # link() fails atomically if the target exists: no clobbering
                os.link(self.partial_path, self.path)
            except FileExistsError:
                raise FileExistsError(
                    f'refusing to overwrite finished bag {str(self.path)!r}; data kept in '
                    f'{str(self.partial_path)!r}') from None
            except OSError:  # file system without hard links
                if self.path.exists():
                    raise FileExistsError(
                        f'refusing to overwrite finished bag {str(self.path)!r}') from None
                os.replace(self.partial_path, self.path)
            else:
                os.unlink(self.partial_path)
        try:
            dir_fd = os.open(self.path.parent, os.O_RDONLY)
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
            reason = '' if error is None else (
                error if isinstance(error, str) else f'{type(error).__name__}: {error}')
            try:
                self._finish_file({'complete': 'false', 'error': reason,
                                   'message_count': str(self._count)})
            except Exception:  # noqa: BLE001 - keep the original error; file is best effort
                if not self._fh.closed:
                    self._fh.close()
            return self.partial_path

    def __del__(self):
        # An abandoned writer leaves an unfinished .partial, never a final bag.
        fh = getattr(self, '_fh', None)
        if fh is not None and not fh.closed:
            try:
                fh.close()
            except Exception:  # noqa: BLE001
                pass


# ----------------------------------------------------------------- reader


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
            reader = StreamReader(fh, emit_chunks=True, validate_crcs=True,
                                  record_size_limit=max(size, 1))
            records = reader.records
            while True:
                try:
                    record = next(records)
                except StopIteration:
                    self.finished = self.footer is not None
                    return
                except Exception as exc:  # noqa: BLE001 - truncated or corrupt tail
                    detail = f'{type(exc).__name__}: {exc}' if str(exc) else type(exc).__name__
                    self.errors.append(f'stopped reading at byte {fh.tell()} of {size}: '
                                       f'{detail}')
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


def _rclpy_class(type_name: str):
    import importlib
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
                    raise McapError(f'no ROS 2 decoder for topic {channel.topic!r} '
                                    f'(encoding {channel.message_encoding!r})')
            else:
                cls = _rclpy_class(scan.type_of(channel))
                decode = (lambda c: (lambda data: deserialize_message(data, c)))(cls)
            decoders[msg.channel_id] = decode
        yield channel.topic, scan.type_of(channel), msg.log_time, decode(msg.data)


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
        ``["zstd"]``), ``corrupt_chunks``, ``complete`` (bool), ``reason``
        (why not complete, or None) and ``errors`` (list of str).

        ``complete`` is True only for a file read to its footer and closing
        magic without a corrupt chunk, whose statistics agree with the
        messages read, whose name does not end in ``.partial`` and which is
        not marked ``cpi2_status.complete = "false"``.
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
    status = metadata.get(STATUS_METADATA_NAME, {})
    reasons = []
    if not scan.finished:
        reasons.append('file is not finished (no footer): truncated or still being written')
    if scan.corrupt_chunks:
        reasons.append(f'{scan.corrupt_chunks} corrupt chunk(s)')
    if scan.statistics is not None and scan.statistics.message_count != scan.message_count:
        reasons.append(f'statistics count {scan.statistics.message_count} messages, '
                       f'{scan.message_count} read')
    if status.get('complete', 'true') != 'true':
        reasons.append('marked incomplete by its writer'
                       + (f" ({status['error']})" if status.get('error') else ''))
    if p.name.endswith(PARTIAL_SUFFIX):
        reasons.append('name ends in .partial')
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
        'corrupt_chunks': scan.corrupt_chunks,
        'complete': not reasons,
        'reason': '; '.join(reasons) or None,
        'errors': list(scan.errors),
    }
