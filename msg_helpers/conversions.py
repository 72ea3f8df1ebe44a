"""numpy <-> std_msgs / geometry_msgs conversions for the cpi2_ros topics.

Multi-dimensional arrays
------------------------
:func:`array_to_multiarray` writes the standard nested row-major
``MultiArrayLayout`` that ``std_msgs/msg/MultiArrayLayout.msg`` describes:
for an array of shape ``(n0, ..., nk)``, ``dim[i].size = ni`` and
``dim[i].stride = ni * ... * nk`` (so ``dim[0].stride`` is the element count
and the last stride equals the last size), ``data_offset = 0``.
:func:`multiarray_to_array` accepts exactly that layout and raises
:class:`MessageError` for anything else. A message without dims is read as a
flat vector of ``len(data)`` elements.

Records
-------
A *record* carries several named arrays in one ``Float64MultiArray``:

* ``dim[0].label`` is the record kind (for example ``"policy"``), and
  ``dim[0].size == dim[0].stride ==`` the total number of elements,
  ``len(data)``;
* ``dim[1:]`` are contiguous segments of ``data``, in order, each labelled
  ``"name:AxBx..."`` with the segment's shape (``"mu:10x2"``, ``"K:10x2x2"``;
  a scalar is ``"rollout_id:1"``) and ``size == stride ==`` the segment's
  element count, ``A*B*...``;
* ``data_offset`` is 0.

Names match ``[A-Za-z_][A-Za-z0-9_]*`` and are unique; the kind is a
non-empty string without ``:``. :func:`unpack_record` validates all of it
and returns shape-``(1,)`` arrays for scalars.

Time
----
:func:`ns_to_time`, :func:`time_to_ns`, :func:`set_stamp` and the ``/clock`` message
(:func:`make_clock_msg`, :func:`fill_clock`, :func:`parse_clock`) in integer nanoseconds.

The fixed-layout topics of the graph (state, command, desired, stiffness, rollout/done) are in
:mod:`msg_helpers.topics`; the byte-level interface over all of them is :mod:`msg_helpers.codec`.
Finiteness is not checked here (a separate validator does that).  The module is over 500
lines because arrays, records and time share its layout checks and error conversion.
"""

from __future__ import annotations

import array
import math
import re
from collections.abc import Mapping, Sequence

import numpy as np

from builtin_interfaces.msg import Time
from rosgraph_msgs.msg import Clock
from std_msgs.msg import Float64MultiArray, MultiArrayDimension

from cpi2_ros.graph.protocol import NS as _NS

__all__ = [
    'MessageError',
    'array_to_multiarray',
    'checked_ns',
    'fill_clock',
    'make_clock_msg',
    'multiarray_to_array',
    'ns_to_time',
    'pack_record',
    'parse_clock',
    'set_stamp',
    'time_to_ns',
    'unpack_record',
]

_UINT32_MAX = 2**32 - 1
_INT32_MIN, _INT32_MAX = -(2**31), 2**31 - 1
_NAME_RE = re.compile(r'[A-Za-z_][A-Za-z0-9_]*\Z')
_SHAPE_RE = re.compile(r'(0|[1-9][0-9]*)(x(0|[1-9][0-9]*))*\Z')
_ndarray = np.ndarray


class MessageError(ValueError):
    """A received message does not have the expected type, layout or content.

    The message text says what is wrong, for a human.
    """


# ---------------------------------------------------------------- helpers


def _is_uint(value) -> bool:
    return isinstance(value, int) and not isinstance(value, bool) and value >= 0


def _get_layout(msg):
    try:
        layout = msg.layout
        dims = list(layout.dim)
        offset = layout.data_offset
        data = msg.data
    except (AttributeError, TypeError) as exc:
        raise MessageError(
            f'expected a std_msgs/Float64MultiArray, got {type(msg).__name__} ({exc})'
        ) from None
    if not _is_uint(offset):
        raise MessageError(f'layout.data_offset must be a non-negative int, got {offset!r}')
    if offset != 0:
        raise MessageError(f'layout.data_offset must be 0, got {offset}')
    triples = []
    for i, d in enumerate(dims):
        try:
            label, size, stride = d.label, d.size, d.stride
        except AttributeError:
            raise MessageError(f'layout.dim[{i}] is not a MultiArrayDimension') from None
        if not isinstance(label, str):
            raise MessageError(f'layout.dim[{i}].label must be a str, got {type(label).__name__}')
        if not _is_uint(size) or not _is_uint(stride):
            raise MessageError(
                f'layout.dim[{i}] ({label!r}) size and stride must be non-negative ints, '
                f'got size={size!r} stride={stride!r}'
            )
        triples.append((label, size, stride))
    try:
        n = len(data)
    except TypeError:
        raise MessageError(
            f'data must be a sequence of float64, got {type(data).__name__}'
        ) from None
    return triples, data, n


def _data_to_array(data, n: int) -> np.ndarray:
    if isinstance(data, array.array) and data.typecode == 'd':
        return np.frombuffer(data, dtype=np.float64, count=n).copy()
    try:
        out = np.array(data, dtype=np.float64)
    except (TypeError, ValueError, OverflowError) as exc:
        raise MessageError(f'data is not a sequence of float64: {exc}') from None
    if out.shape != (n,):
        raise MessageError(f'data must be one-dimensional, got shape {out.shape}')
    return out


def _fill_dims(layout, triples) -> None:
    """Set layout.dim to (label, size, stride) triples, reusing dim objects."""
    dims = layout.dim
    if len(dims) != len(triples):
        dims = [MultiArrayDimension() for _ in triples]
    for d, (label, size, stride) in zip(dims, triples):
        d.label = label
        d.size = size
        d.stride = stride
    layout.dim = dims
    layout.data_offset = 0


def _fill_data(msg, flat: np.ndarray) -> None:
    """Copy a float64 vector into msg.data, in place when the length matches."""
    data = msg.data
    if isinstance(data, array.array) and data.typecode == 'd' and len(data) == flat.size:
        if flat.size:
            np.frombuffer(data, dtype=np.float64)[:] = flat
    else:
        msg.data = array.array('d', flat.tobytes())


def _check_label(label) -> str:
    # CDR strings are NUL-terminated UTF-8: anything else would not survive the wire
    if not isinstance(label, str):
        raise ValueError(f'labels must be str, got {type(label).__name__}')
    if '\x00' in label:
        raise ValueError(f'label {label!r} contains a NUL character')
    try:
        label.encode('utf-8')
    except UnicodeEncodeError:
        raise ValueError(f'label {label!r} is not encodable as UTF-8') from None
    return label


def _row_major_triples(shape, labels) -> list[tuple[str, int, int]]:
    strides = []
    acc = 1
    for size in reversed(shape):
        acc *= size
        strides.append(acc)
    strides.reverse()
    return [(_check_label(lab), int(s), int(st)) for lab, s, st in zip(labels, shape, strides)]


# ------------------------------------------------------- generic arrays


def array_to_multiarray(
    a, labels: Sequence[str], msg: Float64MultiArray | None = None
) -> Float64MultiArray:
    """Encode an array as a Float64MultiArray with a row-major labelled layout.

    Parameters
    ----------
    a : array_like
        Array of at least one dimension, converted to float64 (C order).
    labels : sequence of str
        One label per dimension, outermost first.
    msg : std_msgs.msg.Float64MultiArray, optional
        Message to fill in place (its dims and data buffer are reused when the
        shape matches); a new one is created if omitted.

    Returns
    -------
    std_msgs.msg.Float64MultiArray
        ``msg`` (or the new message), with ``dim[i] = (labels[i], shape[i],
        prod(shape[i:]))`` and ``data_offset = 0``.

    Raises
    ------
    ValueError
        If ``a`` is 0-dimensional, a size exceeds uint32, the number of
        labels differs from ``a.ndim``, or a label is not a str that CDR can
        carry (no NUL, valid UTF-8).
    """
    arr = np.asarray(a, dtype=np.float64)
    labels = tuple(labels)
    if arr.ndim == 0:
        raise ValueError('array_to_multiarray needs an array of at least one dimension')
    arr = np.ascontiguousarray(arr)
    if len(labels) != arr.ndim:
        raise ValueError(f'{len(labels)} labels given for an array of {arr.ndim} dimensions')
    if arr.size > _UINT32_MAX:
        raise ValueError(f'array of {arr.size} elements does not fit a uint32 stride')
    if msg is None:
        msg = Float64MultiArray()
    _fill_dims(msg.layout, _row_major_triples(arr.shape, labels))
    _fill_data(msg, arr.reshape(-1))
    return msg


def multiarray_to_array(
    msg,
    expected_shape: Sequence[int | None] | None = None,
    expected_labels: Sequence[str] | None = None,
) -> np.ndarray:
    """Decode a Float64MultiArray with a row-major layout into a new array.

    Parameters
    ----------
    msg : std_msgs.msg.Float64MultiArray
        The message. A message with no dims is read as a flat vector.
    expected_shape : sequence of int or None, optional
        Required shape; ``None`` entries match any size.
    expected_labels : sequence of str, optional
        Required dim labels.

    Returns
    -------
    numpy.ndarray
        A float64 array (a copy, not a view of the message).

    Raises
    ------
    MessageError
        If the layout is not the standard contiguous row-major one
        (``dim[i].stride == dim[i].size * dim[i+1].stride``, last stride ==
        last size, ``data_offset == 0``), the product of the sizes differs
        from ``len(data)``, or the shape or labels differ from the expected
        ones. Never raises anything else, whatever the message holds.
    """
    try:
        return _multiarray_to_array(msg, expected_shape, expected_labels)
    except MessageError:
        raise
    except Exception as exc:  # noqa: BLE001 - garbage in must give MessageError
        raise MessageError(f'malformed Float64MultiArray: {type(exc).__name__}: {exc}') from None


def _multiarray_to_array(msg, expected_shape, expected_labels) -> np.ndarray:
    triples, data, n = _get_layout(msg)
    if not triples:
        shape: tuple[int, ...] = (n,)
    else:
        shape = tuple(size for _, size, _ in triples)
        inner = 1
        for i in range(len(triples) - 1, -1, -1):
            label, size, stride = triples[i]
            want = size * inner
            if stride != want:
                raise MessageError(
                    f'layout.dim[{i}] ({label!r}) has stride {stride}, expected {want} for a '
                    f'contiguous row-major layout of shape {shape}'
                )
            inner = want
        if inner != n:
            raise MessageError(
                f'layout of shape {shape} describes {inner} elements but data has {n}'
            )
    if expected_shape is not None:
        expected = tuple(expected_shape)
        if len(expected) != len(shape) or any(
            e is not None and e != s for e, s in zip(expected, shape)
        ):
            raise MessageError(f'expected shape {expected}, got {shape}')
    if expected_labels is not None:
        labels = tuple(label for label, _, _ in triples)
        if labels != tuple(expected_labels):
            raise MessageError(f'expected dim labels {tuple(expected_labels)}, got {labels}')
    return _data_to_array(data, n).reshape(shape)


# ---------------------------------------------------------------- records


def pack_record(
    kind: str, fields: Mapping[str, object], msg: Float64MultiArray | None = None
) -> Float64MultiArray:
    """Pack named arrays into one Float64MultiArray (see the module docstring).

    Parameters
    ----------
    kind : str
        Record kind, stored as ``dim[0].label``; non-empty, no ``:``.
    fields : mapping of str to array_like
        Segments in order. Scalars are stored with shape ``(1,)``.
    msg : std_msgs.msg.Float64MultiArray, optional
        Message to fill in place; a new one is created if omitted.

    Returns
    -------
    std_msgs.msg.Float64MultiArray
        The filled message.

    Raises
    ------
    ValueError
        For an invalid kind (including NUL or non-UTF-8 characters) or field
        name, or a record larger than uint32.
    """
    if not isinstance(kind, str) or not kind or ':' in kind:
        raise ValueError(f'record kind must be a non-empty str without ":", got {kind!r}')
    _check_label(kind)
    triples = [(kind, 0, 0)]
    parts = []
    total = 0
    for name, value in fields.items():
        if not isinstance(name, str) or not _NAME_RE.match(name):
            raise ValueError(f'field name must match [A-Za-z_][A-Za-z0-9_]*, got {name!r}')
        arr = np.asarray(value, dtype=np.float64)
        shape = arr.shape if arr.ndim else (1,)
        count = int(arr.size)
        triples.append((f'{name}:{"x".join(str(s) for s in shape)}', count, count))
        parts.append(arr.reshape(-1))
        total += count
    if total > _UINT32_MAX:
        raise ValueError(f'record of {total} elements does not fit a uint32 size')
    triples[0] = (kind, total, total)
    if msg is None:
        msg = Float64MultiArray()
    _fill_dims(msg.layout, triples)
    flat = np.concatenate(parts) if parts else np.empty(0, dtype=np.float64)
    _fill_data(msg, flat)
    return msg


def unpack_record(msg) -> tuple[str, dict[str, np.ndarray]]:
    """Unpack a record message into its kind and named arrays.

    Parameters
    ----------
    msg : std_msgs.msg.Float64MultiArray
        A message built with :func:`pack_record` (or following its convention).

    Returns
    -------
    kind : str
        ``dim[0].label``.
    fields : dict of str to numpy.ndarray
        Fresh float64 arrays of the labelled shapes, in segment order.

    Raises
    ------
    MessageError
        If there is no dim, ``dim[0]`` size/stride differ from ``len(data)``,
        a segment label is not ``name:AxB...``, a segment's size or stride
        differs from its shape's element count, names repeat, the segments do
        not add up to ``len(data)``, or ``data_offset`` is not 0. Never raises
        anything else.
    """
    try:
        return _unpack_record(msg)
    except MessageError:
        raise
    except Exception as exc:  # noqa: BLE001 - garbage in must give MessageError
        raise MessageError(f'malformed record: {type(exc).__name__}: {exc}') from None


def _unpack_record(msg) -> tuple[str, dict[str, np.ndarray]]:
    triples, data, n = _get_layout(msg)
    if not triples:
        raise MessageError('record has no dims (dim[0] must carry the record kind)')
    kind, total, total_stride = triples[0]
    if not kind or ':' in kind:
        raise MessageError(
            f'record kind (dim[0].label) must be non-empty without ":", got {kind!r}'
        )
    if total != n or total_stride != n:
        raise MessageError(
            f'record {kind!r}: dim[0] size/stride ({total}/{total_stride}) must equal '
            f'len(data) = {n}'
        )
    segments = []
    names = set()
    used = 0
    for i, (label, size, stride) in enumerate(triples[1:], start=1):
        name, sep, shape_text = label.partition(':')
        if not sep or not _NAME_RE.match(name) or not _SHAPE_RE.match(shape_text):
            raise MessageError(
                f'record {kind!r}: dim[{i}] label {label!r} is not "name:AxB..." '
                f'(name [A-Za-z_][A-Za-z0-9_]*, shape of non-negative ints joined by "x")'
            )
        if name in names:
            raise MessageError(f'record {kind!r}: duplicate field name {name!r}')
        names.add(name)
        shape = tuple(int(s) for s in shape_text.split('x'))
        count = math.prod(shape)
        if size != count or stride != count:
            raise MessageError(
                f'record {kind!r}: field {name!r} of shape {shape} has {count} elements '
                f'but dim[{i}] says size={size} stride={stride}'
            )
        segments.append((name, shape, used, count))
        used += count
        if used > n:
            break
    if used != n:
        raise MessageError(f'record {kind!r}: segments hold {used} elements but data has {n}')
    flat = _data_to_array(data, n)
    return kind, {
        name: flat[start : start + count].reshape(shape) for name, shape, start, count in segments
    }


# ------------------------------------------------------------------ time


def ns_to_time(ns: int) -> Time:
    """Convert integer nanoseconds to a new builtin_interfaces/Time.

    Parameters
    ----------
    ns : int
        Nanoseconds; negative values give a negative ``sec`` and a
        ``nanosec`` in ``[0, 1e9)``.

    Returns
    -------
    builtin_interfaces.msg.Time

    Raises
    ------
    ValueError
        If the seconds do not fit an int32.
    """
    sec, nanosec = divmod(int(ns), _NS)
    if not _INT32_MIN <= sec <= _INT32_MAX:
        raise ValueError(f'{ns} ns is outside the int32 seconds range of builtin_interfaces/Time')
    return Time(sec=sec, nanosec=nanosec)


def time_to_ns(t) -> int:
    """Convert a builtin_interfaces/Time (or anything with sec/nanosec) to int ns.

    Parameters
    ----------
    t : builtin_interfaces.msg.Time
        The time.

    Returns
    -------
    int
        ``sec * 1e9 + nanosec``.
    """
    return t.sec * _NS + t.nanosec


def set_stamp(header_or_time, ns: int) -> None:
    """Set a Header's stamp, or a Time, to integer nanoseconds, in place.

    Parameters
    ----------
    header_or_time : std_msgs.msg.Header or builtin_interfaces.msg.Time
        Anything with a ``stamp`` attribute, or a Time itself.
    ns : int
        Nanoseconds (not range-checked, for speed; see :func:`ns_to_time`).
    """
    t = getattr(header_or_time, 'stamp', header_or_time)
    # int(): the C converter reads sec/nanosec with PyLong_* and rejects numpy ints
    sec, nanosec = divmod(int(ns), _NS)
    t.sec = sec
    t.nanosec = nanosec


def make_clock_msg() -> Clock:
    """Return a new rosgraph_msgs/Clock at time 0."""
    return Clock()


def fill_clock(msg: Clock, ns: int) -> Clock:
    """Set a Clock message to integer nanoseconds, in place, and return it."""
    sec, nanosec = divmod(int(ns), _NS)
    c = msg.clock
    c.sec = sec
    c.nanosec = nanosec
    return msg


def parse_clock(msg) -> int:
    """Return the time of a rosgraph_msgs/Clock in integer nanoseconds.

    Raises
    ------
    MessageError
        If the message has no valid ``clock`` time.
    """
    try:
        c = msg.clock
        sec, nanosec = c.sec, c.nanosec
    except AttributeError:
        raise MessageError(f'expected a rosgraph_msgs/Clock, got {type(msg).__name__}') from None
    return checked_ns(sec, nanosec, 'clock')


def checked_ns(sec, nanosec, what: str) -> int:
    if not isinstance(sec, int) or not isinstance(nanosec, int) or not 0 <= nanosec < _NS:
        raise MessageError(f'{what} is not a valid time (sec={sec!r}, nanosec={nanosec!r})')
    return sec * _NS + nanosec
