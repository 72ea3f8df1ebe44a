r"""ros2msg schema texts, built the way rosbag2 builds them.

rosbag2 (``rosbag2_cpp::LocalMessageDefinitionSource``, used by
``rosbag2_storage_mcap``) stores, for every topic type, a schema of encoding
``ros2msg`` whose data is:

* the verbatim contents of the root type's ``.msg`` file (comments kept);
* then, for every dependency not yet emitted, depth first, in sorted order of
  the dependency names of each definition: ``"\n"``, a line of exactly 80
  ``=``, a line ``MSG: <name>``, and that dependency's verbatim ``.msg`` text.

``<name>`` is spelled as the field type is written in the referencing
``.msg`` file: ``std_msgs/Header`` for ``std_msgs/Header header``, and
``<package of the referencing file>/<Type>`` for an unqualified ``Accel
accel``. It is therefore usually ``pkg/Name``, not ``pkg/msg/Name``; both the
``mcap_ros2`` decoder and ``rosbags`` accept either spelling. Dependencies are
discovered on the raw text with the same rule as rosbag2 (the first token of a
line that is not a primitive type), so the output is byte-for-byte what a
``ros2 bag record`` of the same types writes.

The ``.msg`` files are looked up in ``<prefix>/share/<pkg>/msg/`` where
``<prefix>`` comes from ``AMENT_PREFIX_PATH`` (via ``ament_index_python`` when
it is set), from the location of the installed Python package ``<pkg>`` (the
PyPI ROS wheels install ``share/`` next to ``lib/pythonX.Y/site-packages``),
and from ``sys.prefix``. Results are cached.
"""

from __future__ import annotations

import functools
import json
import os
import re
import sys
from pathlib import Path

__all__ = [
    'SchemaNotFoundError',
    'find_interface_file',
    'schema_text',
    'type_hash',
    'type_name_of',
]

#: Separator line between concatenated definitions (80 ``=``).
SEPARATOR = '=' * 80

_PRIMITIVES = frozenset(
    {
        'bool',
        'byte',
        'char',
        'float32',
        'float64',
        'int8',
        'uint8',
        'int16',
        'uint16',
        'int32',
        'uint32',
        'int64',
        'uint64',
        'string',
    }
)

# Same rule as rosbag2's MSG_FIELD_TYPE_REGEX: first token of a line, with an
# optional array suffix, followed by whitespace.
_FIELD_TYPE_RE = re.compile(r'(?:^|\n)\s*([a-zA-Z0-9_/]+)(?:\[[^\]]*\])?\s+')
_TYPE_NAME_RE = re.compile(
    r'^([a-zA-Z][a-zA-Z0-9_]*)/(?:([a-zA-Z][a-zA-Z0-9_]*)/)?([a-zA-Z][a-zA-Z0-9_]*)$'
)
_MAX_DEPTH = 50


class SchemaNotFoundError(LookupError):
    """No ``.msg`` definition could be found for a type name."""


def _split_type_name(type_name: str) -> tuple[str, str, str]:
    """Split ``pkg/Name`` or ``pkg/msg/Name`` into (pkg, 'msg', Name)."""
    if not isinstance(type_name, str):
        raise TypeError(f'type name must be a str, got {type(type_name).__name__}')
    match = _TYPE_NAME_RE.match(type_name)
    if match is None:
        raise ValueError(
            f'invalid ROS type name {type_name!r}: expected "pkg/msg/Name" or "pkg/Name"'
        )
    pkg, namespace, name = match.groups()
    return pkg, namespace or 'msg', name


def _candidate_prefixes(package: str) -> list[Path]:
    prefixes: list[Path] = []
    try:  # the ament index is authoritative when a workspace is sourced
        from ament_index_python.packages import get_package_prefix

        prefixes.append(Path(get_package_prefix(package)))
    except Exception:  # noqa: BLE001 - unset AMENT_PREFIX_PATH, unknown package
        pass
    for var in ('AMENT_PREFIX_PATH', 'CMAKE_PREFIX_PATH'):
        prefixes.extend(Path(p) for p in os.environ.get(var, '').split(os.pathsep) if p)
    # PyPI wheels: <prefix>/lib/pythonX.Y/site-packages/<pkg> and <prefix>/share/<pkg>
    try:
        import importlib.util

        spec = importlib.util.find_spec(package)
    except (ImportError, ValueError):
        spec = None
    if spec is not None:
        locations = list(spec.submodule_search_locations or [])
        if spec.origin:
            locations.append(str(Path(spec.origin).parent))
        for loc in locations:
            prefixes.extend(Path(loc).resolve().parents)
    prefixes.extend(Path(p) for p in (sys.prefix, sys.base_prefix, sys.exec_prefix))
    seen: set[Path] = set()
    unique = []
    for p in prefixes:
        if p not in seen:
            seen.add(p)
            unique.append(p)
    return unique


@functools.lru_cache(maxsize=None)
def find_interface_file(type_name: str, extension: str = '.msg') -> Path:
    """Locate the installed interface file of a type.

    Parameters
    ----------
    type_name : str
        ``pkg/msg/Name`` or ``pkg/Name``.
    extension : str, optional
        ``.msg`` (default), ``.idl`` or ``.json``.

    Returns
    -------
    pathlib.Path
        Path of ``<prefix>/share/<pkg>/<namespace>/<Name><extension>``.

    Raises
    ------
    SchemaNotFoundError
        If no installed file is found.
    """
    pkg, namespace, name = _split_type_name(type_name)
    for prefix in _candidate_prefixes(pkg):
        candidate = prefix / 'share' / pkg / namespace / (name + extension)
        if candidate.is_file():
            return candidate
    raise SchemaNotFoundError(
        f'no {extension} definition found for {type_name!r} '
        f'(looked in <prefix>/share/{pkg}/{namespace}/ for the ament prefixes, '
        f'the installed Python package {pkg!r} and sys.prefix)'
    )


@functools.lru_cache(maxsize=None)
def _read_definition(type_name: str) -> str:
    return find_interface_file(type_name).read_text(encoding='utf-8')


def _dependencies(text: str, package: str) -> list[str]:
    deps = set()
    for match in _FIELD_TYPE_RE.finditer(text):
        field_type = match.group(1)
        if field_type in _PRIMITIVES:
            continue
        deps.add(field_type if '/' in field_type else f'{package}/{field_type}')
    return sorted(deps)


@functools.lru_cache(maxsize=None)
def schema_text(type_name: str) -> str:
    r"""Return the complete ros2msg definition of a type, as rosbag2 writes it.

    Parameters
    ----------
    type_name : str
        ``pkg/msg/Name`` (or ``pkg/Name``), e.g. ``"std_msgs/msg/Float64MultiArray"``.

    Returns
    -------
    str
        The root ``.msg`` text followed by each dependency's text under a
        ``MSG:`` header (see the module docstring for the exact format).

    Raises
    ------
    SchemaNotFoundError
        If the definition of the type or of one of its dependencies is missing.
    ValueError
        If the type name is malformed.

    Examples
    --------
    >>> text = schema_text('std_msgs/msg/Float64MultiArray')
    >>> '\nMSG: std_msgs/MultiArrayLayout\n' in text
    True
    """
    _split_type_name(type_name)
    seen: set[str] = set()

    def expand(name: str, depth: int) -> str:
        if depth <= 0:
            raise RecursionError(f'definition of {type_name!r} nests too deeply')
        text = _read_definition(name)
        pkg = _split_type_name(name)[0]
        out = [text]
        for dep in _dependencies(text, pkg):
            if dep not in seen:
                seen.add(dep)
                out.append(f'\n{SEPARATOR}\nMSG: {dep}\n')
                out.append(expand(dep, depth - 1))
        return ''.join(out)

    return expand(type_name, _MAX_DEPTH)


@functools.lru_cache(maxsize=None)
def type_hash(type_name: str) -> str:
    """Return the RIHS01 type hash of a type, or ``""`` if it is not installed.

    The hash is read from the ``<Name>.json`` type description that rosidl
    installs next to the ``.msg`` file (Iron and later).

    Parameters
    ----------
    type_name : str
        ``pkg/msg/Name``.

    Returns
    -------
    str
        For example ``"RIHS01_1025dd..."``, or ``""`` when unavailable.
    """
    try:
        path = find_interface_file(type_name, '.json')
        data = json.loads(path.read_text(encoding='utf-8'))
        pkg, namespace, name = _split_type_name(type_name)
        full = f'{pkg}/{namespace}/{name}'
        for entry in data.get('type_hashes', []):
            if entry.get('type_name') == full:
                return str(entry.get('hash_string', ''))
    except (SchemaNotFoundError, ValueError, OSError, AttributeError, TypeError):
        pass
    return ''


def type_name_of(msg_class_or_instance) -> str:
    """Return the ``pkg/msg/Name`` of a generated ROS message class or instance.

    Parameters
    ----------
    msg_class_or_instance : type or object
        For example ``std_msgs.msg.Float64MultiArray`` or an instance of it.

    Returns
    -------
    str
        For example ``"std_msgs/msg/Float64MultiArray"``.

    Raises
    ------
    TypeError
        If the argument is not a rosidl-generated message class or instance.
    """
    cls = (
        msg_class_or_instance
        if isinstance(msg_class_or_instance, type)
        else type(msg_class_or_instance)
    )
    module = getattr(cls, '__module__', '') or ''
    parts = module.split('.')
    # rosidl puts Name in the private module pkg.msg._name and re-exports it
    if (
        len(parts) >= 3
        and parts[1] in ('msg', 'srv', 'action')
        and hasattr(cls, 'get_fields_and_field_types')
    ):
        return f'{parts[0]}/{parts[1]}/{cls.__name__}'
    raise TypeError(f'{cls!r} is not a generated ROS 2 message type')
