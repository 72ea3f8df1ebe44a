"""What makes an MCAP file a rosbag2 bag: QoS offers, schemas, type hashes, ``metadata.yaml``.

rosbag2_storage_mcap (Jazzy/Kilted) writes, on top of the MCAP ``ros2`` profile:

* one schema per type: encoding ``ros2msg``, name ``pkg/msg/Name``, data
  :func:`msg_helpers.schema.schema_text` (the ``.msg`` texts concatenated under ``MSG:``
  headers) - :func:`schema_record`;
* per channel, metadata ``offered_qos_profiles`` (a YAML string in rosbag2's
  metadata-version-9 form, :func:`format_qos_profiles`) and ``topic_type_hash`` (RIHS01,
  :func:`msg_helpers.schema.type_hash`) - :func:`channel_metadata`;
* a metadata record ``rosbag2`` with key ``serialized_metadata``: the version-9
  ``BagMetadata`` YAML that ``ros2 bag info``/``play`` read for a bare ``.mcap`` path
  (:func:`bag_info`, :func:`serialized_metadata`).

Nothing here touches a file or imports rclpy; rclpy QoS profiles are read by attribute.
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from typing import Any

from msg_helpers.schema import schema_text, type_hash

from .yaml_text import FILE_NAME, HEAD_KEYS, TAIL_KEYS, head_text, head_yaml, tail_text
from .yaml_text import tail_yaml, yaml_block

__all__ = [
    'DURATION_INFINITE',
    'QOS_PRESETS',
    'ROSBAG2_METADATA_VERSION',
    'bag_info',
    'bag_yaml',
    'channel_metadata',
    'format_qos_profiles',
    'schema_record',
    'serialized_metadata',
]

ROSBAG2_METADATA_VERSION = 9

#: RMW_DURATION_INFINITE as rosbag2 stores it, ``(sec, nsec)`` (Fast DDS reports it for "unset").
DURATION_INFINITE = (9223372036, 854775807)

_QOS_DEFAULTS: dict[str, Any] = {
    'history': 'keep_last',
    'depth': 10,
    'reliability': 'reliable',
    'durability': 'volatile',
    'deadline': DURATION_INFINITE,
    'lifespan': DURATION_INFINITE,
    'liveliness': 'automatic',
    'liveliness_lease_duration': DURATION_INFINITE,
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
    'durability': {'system_default', 'transient_local', 'volatile', 'best_available', 'unknown'},
    'liveliness': {'system_default', 'automatic', 'manual_by_topic', 'best_available', 'unknown'},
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
        out[key] = DURATION_INFINITE if ns == 0 else divmod(ns, 1_000_000_000)
    return out


def _normalize_qos(qos) -> list[dict[str, Any]]:
    if isinstance(qos, (list, tuple)):
        return [p for item in qos for p in _normalize_qos(item)]
    if isinstance(qos, str):
        if qos not in QOS_PRESETS:
            raise ValueError(
                f'unknown QoS preset {qos!r}; use one of {sorted(QOS_PRESETS)} or a dict'
            )
        overrides: Mapping[str, Any] = QOS_PRESETS[qos]
    elif isinstance(qos, Mapping):
        overrides = qos
    elif hasattr(qos, 'reliability') and hasattr(qos, 'history'):
        overrides = _qos_from_rclpy(qos)
    else:
        raise TypeError(
            f'QoS must be a preset name, a dict, an rclpy QoSProfile or a list, '
            f'got {type(qos).__name__}'
        )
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
    """Return a hashable key for a preset name or an rclpy profile (None: not cached)."""
    if isinstance(qos, str):
        return ('preset', qos)
    if hasattr(qos, 'reliability') and hasattr(qos, 'history') and not isinstance(qos, Mapping):
        try:
            return (
                'rclpy',
                qos.history.name,
                int(qos.depth),
                qos.reliability.name,
                qos.durability.name,
                qos.liveliness.name,
                bool(qos.avoid_ros_namespace_conventions),
                *(getattr(qos, k).nanoseconds for k in _QOS_DURATIONS),
            )
        except AttributeError:
            return None
    return None


def _offered_qos(qos) -> tuple[list[dict[str, Any]], str]:
    """Return the normalized profiles and their rosbag2 text.

    The same few profiles are registered in every epoch's bag, so those given by name or as rclpy
    profiles are built once.
    """
    key = _qos_key(qos)
    hit = _OFFERED_QOS.get(key) if key is not None else None
    if hit is None:
        profiles = _normalize_qos(qos)
        hit = (profiles, format_qos_profiles(profiles))
        if key is not None and len(_OFFERED_QOS) < 256:
            _OFFERED_QOS[key] = hit
    return [dict(p) for p in hit[0]], hit[1]


def _qos_dicts(profiles: Sequence[Mapping[str, Any]]) -> list[dict[str, Any]]:
    return [
        {
            'history': p['history'],
            'depth': p['depth'],
            'reliability': p['reliability'],
            'durability': p['durability'],
            'deadline': {'sec': p['deadline'][0], 'nsec': p['deadline'][1]},
            'lifespan': {'sec': p['lifespan'][0], 'nsec': p['lifespan'][1]},
            'liveliness': p['liveliness'],
            'liveliness_lease_duration': {
                'sec': p['liveliness_lease_duration'][0],
                'nsec': p['liveliness_lease_duration'][1],
            },
            'avoid_ros_namespace_conventions': p['avoid_ros_namespace_conventions'],
        }
        for p in profiles
    ]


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
        lines.append(
            '  avoid_ros_namespace_conventions: '
            f"{'true' if p['avoid_ros_namespace_conventions'] else 'false'}"
        )
    return '\n'.join(lines)


# ------------------------------------------------------------------ schemas and channels


def schema_record(type_name: str) -> tuple[str, str, bytes]:
    """``(name, encoding, data)`` of the MCAP schema rosbag2 registers for ``type_name``.

    Raises
    ------
    msg_helpers.schema.SchemaNotFoundError
        If the type's ``.msg`` definitions are not installed.
    """
    return type_name, 'ros2msg', schema_text(type_name).encode()


def channel_metadata(
    type_name: str, qos="reliable"
) -> tuple[list[dict[str, Any]], dict[str, str]]:
    """Return the normalized QoS offers of a channel and its MCAP channel metadata.

    Parameters
    ----------
    type_name : str
        ``pkg/msg/Name``.
    qos : str, dict, rclpy.qos.QoSProfile or list
        See :func:`format_qos_profiles`.

    Returns
    -------
    (list of dict, dict)
        The profiles, and ``{"offered_qos_profiles": text, "topic_type_hash": RIHS01}``.
    """
    profiles, qos_text = _offered_qos(qos)
    return profiles, {'offered_qos_profiles': qos_text, 'topic_type_hash': type_hash(type_name)}


# ------------------------------------------------------------------ metadata.yaml


def _topic_metadata(t) -> dict[str, Any]:
    return {
        'name': t.name,
        'type': t.type_name,
        'serialization_format': 'cdr',
        'offered_qos_profiles': _qos_dicts(t.qos),
        'type_description_hash': t.type_hash,
    }


_TOPIC_YAML: dict[tuple, str] = {}


def _topic_yaml(t) -> str:
    """Return the ``- topic_metadata: ...`` block of one topic in rosbag2's metadata (cached)."""
    key = (t.name, t.type_name, t.qos_text, t.type_hash)
    text = _TOPIC_YAML.get(key)
    if text is None:
        if len(_TOPIC_YAML) > 4096:  # a long-lived process recording ever new topics
            _TOPIC_YAML.clear()
        text = _TOPIC_YAML[key] = yaml_block([{'topic_metadata': _topic_metadata(t)}])
    return text


def bag_info(
    file_name: str,
    topics: Sequence,
    message_count: int,
    start_ns: int | None,
    end_ns: int | None,
    custom_data: Mapping[str, str],
) -> dict[str, Any]:
    """Return the rosbag2 ``metadata.yaml`` content of a one-file bag, as a dict.

    Parameters
    ----------
    file_name : str
        The bag file's name (its only ``relative_file_paths`` entry).
    topics : sequence
        Per topic an object with ``name``, ``type_name``, ``qos`` (normalized profiles),
        ``qos_text``, ``type_hash`` and ``count`` (messages written).
    message_count : int
    start_ns, end_ns : int or None
        First and last log time (None when empty).
    custom_data : mapping of str to str
    """
    start = start_ns or 0
    duration = (end_ns - start_ns) if message_count else 0
    return {
        'version': ROSBAG2_METADATA_VERSION,
        'storage_identifier': 'mcap',
        'duration': {'nanoseconds': duration},
        'starting_time': {'nanoseconds_since_epoch': start},
        'message_count': message_count,
        'topics_with_message_count': [
            {
                'topic_metadata': _topic_metadata(t),
                'message_count': t.count,
            }
            for t in topics
        ],
        'compression_format': '',
        'compression_mode': '',
        'relative_file_paths': [file_name],
        'files': [
            {
                'path': file_name,
                'starting_time': {'nanoseconds_since_epoch': start},
                'duration': {'nanoseconds': duration},
                'message_count': message_count,
            }
        ],
        'custom_data': dict(custom_data),
        'ros_distro': os.environ.get('ROS_DISTRO') or 'kilted',
    }


def serialized_metadata(info: Mapping[str, Any], topics: Sequence) -> str:
    """``yaml.dump`` of :func:`bag_info` ``info``, with each topic's block dumped once per process.

    The topics' QoS profiles are most of the document and the same in every epoch's bag;
    dumping them took most of a bag's close.  The text equals the plain dump (a test compares
    them): PyYAML puts a mapping's block sequence at the mapping's indent, so the three parts
    concatenate.  ``topics`` are those ``info`` was made from, in the same order.
    """
    keys = list(info)
    cut = keys.index('topics_with_message_count')
    head = head_yaml(info) if keys[:cut] == list(HEAD_KEYS) else None
    if head is None:
        head = yaml_block({k: info[k] for k in keys[:cut]})
    tail = tail_yaml(info) if keys[cut + 1 :] == list(TAIL_KEYS) else None
    if tail is None:
        tail = yaml_block({k: info[k] for k in keys[cut + 1 :]})
    return _document(head, topics, tail)


def _document(head: str, topics: Sequence, tail: str) -> str:
    blocks = ''.join(f'{_topic_yaml(t)}  message_count: {t.count}\n' for t in topics)
    return (
        head + 'topics_with_message_count:' + ('\n' + blocks if blocks else ' []\n') + tail
    ).strip()


def bag_yaml(file_name: str, topics: Sequence, message_count: int, start_ns, end_ns, custom_data):
    """Return ``serialized_metadata(bag_info(file_name, (), ...), topics)``, the same text.

    Formatted from the numbers at once for the shape every epoch's bag has (integer times
    and counts, a plain file name), not from :func:`bag_info`'s dict; anything else is that.
    """
    start = start_ns or 0
    duration = (end_ns - start_ns) if message_count else 0
    if not (
        type(start) is int
        and type(duration) is int
        and type(message_count) is int
        and isinstance(custom_data, Mapping)
        and FILE_NAME.fullmatch(file_name)
    ):
        info = bag_info(file_name, (), message_count, start_ns, end_ns, custom_data)
        return serialized_metadata(info, topics)
    head = head_text(ROSBAG2_METADATA_VERSION, duration, start, message_count)
    distro = os.environ.get('ROS_DISTRO') or 'kilted'
    tail = tail_text(file_name, start, duration, message_count, custom_data, distro)
    return _document(head, topics, tail)
