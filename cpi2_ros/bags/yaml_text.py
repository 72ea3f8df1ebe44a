"""The rosbag2 ``metadata.yaml`` text, as ``yaml.dump`` writes it: formatted here where it can be.

Every epoch's bag has the same document but for the counts, times, file name and
``custom_data``; a dump of it took as long as the rest of the bag's finish.  :func:`head_yaml`
and :func:`tail_yaml` format the keys before and after the topics for the shapes the bags have
(integers, a file name, and ``custom_data`` strings that are words, numbers or JSON lists of
numbers, :func:`custom_yaml`) and return None for any other, which is dumped; tests compare
them with ``yaml.dump`` on generated values.
"""

from __future__ import annotations

import re
from collections.abc import Mapping
from typing import Any

import yaml

__all__ = [
    'FILE_NAME',
    'HEAD_KEYS',
    'TAIL_KEYS',
    'YAML_DUMPER',
    'custom_yaml',
    'head_text',
    'head_yaml',
    'tail_text',
    'tail_yaml',
    'yaml_block',
]

YAML_DUMPER = getattr(yaml, 'CSafeDumper', yaml.SafeDumper)  # libyaml: about 10x faster


def yaml_block(data) -> str:
    return yaml.dump(data, Dumper=YAML_DUMPER, default_flow_style=False, sort_keys=False)


HEAD_KEYS = ('version', 'storage_identifier', 'duration', 'starting_time', 'message_count')


def head_yaml(info: Mapping[str, Any]) -> str | None:
    """Return the YAML of the document's first keys, as ``yaml.dump`` writes them, or None.

    They are integers and ``mcap`` in every bag, so they are formatted here (a dump took as
    long as the rest of the bag's close); None for anything else, which is dumped.
    """
    numbers = (
        info['version'],
        info['duration'].get('nanoseconds'),
        info['starting_time'].get('nanoseconds_since_epoch'),
        info['message_count'],
    )
    if (
        info['storage_identifier'] != 'mcap'
        or list(info['duration']) != ['nanoseconds']
        or list(info['starting_time']) != ['nanoseconds_since_epoch']
        or any(type(n) is not int for n in numbers)
    ):
        return None
    return head_text(*numbers)


def head_text(version: int, duration: int, start: int, count: int) -> str:
    """Return :func:`head_yaml`'s text of these integers (storage ``mcap``)."""
    return (
        f'version: {version}\nstorage_identifier: mcap\nduration:\n  nanoseconds: {duration}\n'
        f'starting_time:\n  nanoseconds_since_epoch: {start}\nmessage_count: {count}\n'
    )


TAIL_KEYS = (
    'compression_format',
    'compression_mode',
    'relative_file_paths',
    'files',
    'custom_data',
    'ros_distro',
)
_FILE_KEYS = ['path', 'starting_time', 'duration', 'message_count']
# Scalars yaml.dump writes as they are: a letter or underscore first (no number, timestamp or
# indicator starts so), and no word that YAML 1.1 resolves to a bool or null; those words and
# plain decimal numbers it writes single-quoted (they would read back as bools or numbers).
_PLAIN = re.compile(r'[A-Za-z_][A-Za-z0-9_]{0,63}')
_QUOTED = re.compile(r'-?(?:0|[1-9][0-9]{0,30})(?:\.[0-9]{1,30})?')
FILE_NAME = re.compile(r'[A-Za-z_][A-Za-z0-9_]{0,63}\.mcap')  # one yaml.dump writes plain
_BOOL_NULL = frozenset(
    'yes Yes YES no No NO true True TRUE false False FALSE on On ON off Off OFF '
    'null Null NULL'.split()
)
# A JSON list of numbers: single-quoted ('[' starts a flow sequence), folded at spaces
_NUMBERS = re.compile(r'\[(?:-?[0-9][0-9.eE+-]{0,30}(?:, -?[0-9][0-9.eE+-]{0,30}){0,4096})?\]')
_WIDTH = 80  # yaml.dump's best_width
_DISTRO_YAML: dict[str, str] = {}


def _scalar_yaml(value) -> str | None:
    """Return ``value`` as yaml.dump writes a str in a block mapping, or None if not so simple."""
    if type(value) is not str:
        return None
    if value in _BOOL_NULL or (not value) or _QUOTED.fullmatch(value):
        return f"'{value}'"
    return value if _PLAIN.fullmatch(value) else None


def _folded_yaml(key: str, value: str) -> str:
    """Return the ``custom_data`` pair of a :data:`_NUMBERS` value as yaml.dump writes it.

    Single-quoted, and a space past column :data:`_WIDTH` starts a line indented under the
    key instead, as libyaml's emitter folds a quoted scalar.
    """
    words = value.split(' ')
    parts = [f"  {key}: '", words[0]]
    column = len(key) + 5 + len(words[0])
    for word in words[1:]:
        if column > _WIDTH:
            parts.append('\n    ')
            column = 4
        else:
            parts.append(' ')
            column += 1
        parts.append(word)
        column += len(word)
    parts.append("'\n")
    return ''.join(parts)


_PAIR_YAML: dict[tuple, str] = {}


def _dumped_pair(key, value) -> str:
    """Return one ``custom_data`` pair as yaml.dump writes it, dumped once per process.

    The pair that needs the dump is mostly one that every bag of a run has (the task name).
    """
    text = _PAIR_YAML.get((key, value))
    if text is None:
        if len(_PAIR_YAML) >= 256:  # values that differ every epoch: keep the cache small
            _PAIR_YAML.clear()
        text = yaml_block({'custom_data': {key: value}})[len('custom_data:\n') :]
        _PAIR_YAML[(key, value)] = text
    return text


def custom_yaml(custom: Mapping[str, str]) -> str:
    """Return the ``custom_data`` block as yaml.dump writes it.

    Simple keys and values, and lists of numbers (the learner's rollout costs), are formatted
    here; one other pair is dumped alone, more are dumped together.
    """
    if not custom:
        return 'custom_data: {}\n'
    lines, dumped = ['custom_data:\n'], False
    for key, value in custom.items():
        v = _scalar_yaml(value)
        plain_key = _scalar_yaml(key) == key
        if v is None and plain_key and type(value) is str and _NUMBERS.fullmatch(value):
            lines.append(_folded_yaml(key, value))
        elif v is None or not plain_key:
            if dumped:
                return yaml_block({'custom_data': dict(custom)})
            dumped = True
            lines.append(_dumped_pair(key, value))
        else:
            lines.append(f'  {key}: {v}\n')
    return ''.join(lines)


def tail_yaml(info: Mapping[str, Any]) -> str | None:
    """Return the YAML of the keys after the topics, as ``yaml.dump`` writes them, or None.

    The same shape in every bag: the file name, times, counts and ``custom_data`` are filled
    in (:func:`custom_yaml`); None for anything else, which is dumped.
    """
    names, files = info['relative_file_paths'], info['files']
    if (
        info['compression_format'] != ''
        or info['compression_mode'] != ''
        or type(names) is not list
        or len(names) != 1
        or type(files) is not list
        or len(files) != 1
        or list(files[0]) != _FILE_KEYS
        or files[0]['path'] != names[0]
        or type(names[0]) is not str
        or not FILE_NAME.fullmatch(names[0])
        or list(files[0]['starting_time']) != ['nanoseconds_since_epoch']
        or list(files[0]['duration']) != ['nanoseconds']
        or type(info['ros_distro']) is not str
        or not isinstance(info['custom_data'], Mapping)
    ):
        return None
    f = files[0]
    start, duration = f['starting_time']['nanoseconds_since_epoch'], f['duration']['nanoseconds']
    if any(type(n) is not int for n in (start, duration, f['message_count'])):
        return None
    return tail_text(
        names[0], start, duration, f['message_count'], info['custom_data'], info['ros_distro']
    )


def tail_text(name: str, start: int, duration: int, count: int, custom, distro: str) -> str:
    """Return :func:`tail_yaml`'s text of one file ``name`` (a :data:`FILE_NAME`) and these."""
    distro_text = _DISTRO_YAML.get(distro)
    if distro_text is None:
        distro_text = _DISTRO_YAML.setdefault(distro, yaml_block({'ros_distro': distro}))
    return (
        f"compression_format: ''\ncompression_mode: ''\nrelative_file_paths:\n- {name}\n"
        f'files:\n- path: {name}\n  starting_time:\n    nanoseconds_since_epoch: {start}\n'
        f"  duration:\n    nanoseconds: {duration}\n  message_count: {count}\n"
        + custom_yaml(custom)
        + distro_text
    )
