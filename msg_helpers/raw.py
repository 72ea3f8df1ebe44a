"""Fast decoding of the CDR bytes that raw subscriptions deliver, for fixed-layout messages.

The per-step messages of the graph (state, stiffness, command, desired, clock) always
serialize to the same length with the same non-numeric bytes (labels, frame ids); only the
stamp and the trailing float64 values change.  :class:`FixedLayout` checks those constant
bytes against a template and reads the numbers with ``numpy.frombuffer``; anything else falls
back to full deserialization and the checked parsers, so a malformed message is still
rejected with :class:`~msg_helpers.conversions.MessageError`.

CDR alignment padding is left uninitialised by the serializer (it holds whatever the buffer
held before), so the comparison skips it: :func:`cdr_padding` finds those bytes by walking the
message definition.
"""

from __future__ import annotations

import array
import functools
import re
import struct
import sys
from typing import Callable

import numpy as np
from rclpy.serialization import deserialize_message, serialize_message

from cpi2_ros.graph.protocol import NS

from .conversions import (
    DONE_HEAD,
    DONE_ROW_SIZE,
    MessageError,
    done_from_values,
    make_clock_msg,
    make_done_msg,
    make_command_msg,
    make_point_msg,
    make_state_msg,
    make_stiffness_msg,
    parse_clock,
    parse_command,
    parse_done,
    parse_point,
    parse_state,
    parse_stiffness,
)

_STAMP = struct.Struct("<iI")
_PRIMITIVE_SIZE = {
    "boolean": 1,
    "byte": 1,
    "char": 1,
    "octet": 1,
    "int8": 1,
    "uint8": 1,
    "int16": 2,
    "uint16": 2,
    "int32": 4,
    "uint32": 4,
    "float": 4,
    "int64": 8,
    "uint64": 8,
    "double": 8,
}
_SEQUENCE = re.compile(r"^sequence<([^,>]+)(?:, ?\d+)?>$")
_ARRAY = re.compile(r"^(.+)\[(\d+)\]$")


def cdr_padding(msg) -> tuple[int, list[int]]:
    """Serialized length and alignment-padding byte offsets of ``msg`` in plain CDR (XCDR1).

    Offsets count from the start of the serialized bytes, including the 4-byte encapsulation
    header; alignment is relative to the end of that header, at most 8.
    """
    pads: list[int] = []

    def align(pos: int, n: int) -> int:
        k = (-pos) % n
        pads.extend(range(pos + 4, pos + 4 + k))
        return pos + k

    def value(typ: str, v, pos: int) -> int:
        if typ in _PRIMITIVE_SIZE:
            n = _PRIMITIVE_SIZE[typ]
            return align(pos, n) + n
        if typ.startswith(("string", "wstring")):
            unit = 4 if typ.startswith("wstring") else 1
            pos = align(pos, 4) + 4
            return pos + (len(v) + 1) * unit if unit == 1 else pos + len(v) * unit
        m = _SEQUENCE.match(typ) or _ARRAY.match(typ)
        if m:
            if m.re is _SEQUENCE:
                pos = align(pos, 4) + 4
            inner = m.group(1)
            if inner in _PRIMITIVE_SIZE:
                n = _PRIMITIVE_SIZE[inner]
                return align(pos, n) + n * len(v)
            for item in v:
                pos = value(inner, item, pos)
            return pos
        return message(v, pos)  # a nested message type

    def message(m, pos: int) -> int:
        for name, typ in m.get_fields_and_field_types().items():
            pos = value(typ, getattr(m, name), pos)
        return pos

    return message(msg, 0) + 4, pads


class FixedLayout:
    """Decoder for one message type with a constant serialized layout.

    Parameters
    ----------
    template : message
        A filled message (e.g. from ``make_state_msg()``) of the layout to expect.
    n_values : int
        Number of trailing float64 values to return.
    stamped : bool
        Whether the message starts with a ``builtin_interfaces/Time`` (a Header's stamp or a
        Clock), returned in nanoseconds.
    fallback : callable
        ``fallback(msg) -> (stamp_ns or None, values)``, used when the bytes differ from the
        template's layout; it must raise :class:`MessageError` for a malformed message.
    dtype : str
        The trailing values' little-endian type, 8 bytes each (``"<f8"``, or ``"<u8"`` for a
        ``UInt64MultiArray``).
    """

    def __init__(
        self, template, n_values: int, stamped: bool, fallback: Callable, dtype: str = "<f8"
    ):
        self.msg_type = type(template)
        b = serialize_message(template)
        self.size, self.n_values, self.stamped, self.dtype = len(b), n_values, stamped, dtype
        self._head = b[:4]  # CDR encapsulation (endianness)
        size, pads = cdr_padding(template)
        if size != len(b):
            raise ValueError(
                f"CDR walk of {self.msg_type.__name__} gives {size} bytes, serialization {len(b)}"
            )
        start, end = (12 if stamped else 4), len(b) - 8 * n_values
        # the constant bytes as contiguous segments, padding left out
        keep = np.ones(len(b), bool)
        keep[pads] = False
        keep[:start] = keep[end:] = False
        self._const_idx = np.flatnonzero(keep)
        self._const_arr = np.frombuffer(b, np.uint8)[self._const_idx]
        edges = np.flatnonzero(np.diff(np.concatenate([[0], keep.view(np.int8), [0]])))
        self._segments = [(int(lo), int(hi), b[lo:hi]) for lo, hi in zip(edges[::2], edges[1::2])]
        self._fallback = fallback
        # The per-step path (unpack, pack): one precompiled struct each way, numbers as Python
        # numbers; the padding goes out as zeros.
        code = "Q" if dtype == "<u8" else "d"
        zeroed = bytearray(b)
        for i in pads:
            zeroed[i] = 0
        self._starts = [(lo, const) for lo, _hi, const in self._segments]
        if stamped:
            self._read = struct.Struct(f"<iI{end - 12}x{n_values}{code}")
            self._write = struct.Struct(f"<4siI{end - 12}s{n_values}{code}")
            self._write_const = (bytes(zeroed[:4]), bytes(zeroed[12:end]))
        else:
            self._read = struct.Struct(f"<{n_values}{code}")
            self._write = struct.Struct(f"<{end}s{n_values}{code}")
            self._write_const = (bytes(zeroed[:end]),)
        # The per-step path as closures over this layout's constants (instance attributes shadow
        # the documented methods below, which remain the reference and the checked path).
        self.unpack = self._specialised_unpack()
        if stamped:
            head, mid = self._write_const
            write = self._write.pack

            def pack(stamp_ns, *values) -> bytes:
                sec, nsec = divmod(stamp_ns, NS)
                return write(head, sec, nsec, mid, *values)

            pack.__doc__ = FixedLayout.pack.__doc__
            self.pack = pack
        else:
            self.pack = functools.partial(self._write.pack, self._write_const[0])

    def unpacker(self, count: int) -> Callable:
        """An :meth:`unpack` that returns only the stamp (if stamped) and the first ``count`` values."""
        return self._specialised_unpack(count)

    def _specialised_unpack(self, count: int | None = None) -> Callable:
        """:meth:`unpack` for this layout as a closure: the constant byte runs (the encapsulation
        header merged with any run that follows it) checked with at most two ``startswith``, the
        numbers read with one ``struct`` call; anything else goes to the checked method.
        """
        runs: list[tuple[int, bytes]] = [(0, self._head)]
        for lo, const in self._starts:
            if runs[-1][0] + len(runs[-1][1]) == lo:
                runs[-1] = (runs[-1][0], runs[-1][1] + const)
            else:
                runs.append((lo, const))
        checked, size, read = type(self).unpack.__get__(self), self.size, self._read.unpack_from
        if count is not None:
            if not 0 <= count <= self.n_values:
                raise ValueError(f"count {count} outside [0, {self.n_values}]")
            whole, k = checked, count + (1 if self.stamped else 0)

            def checked(data: bytes) -> tuple:
                return whole(data)[:k]

            code = "Q" if self.dtype == "<u8" else "d"
            end = self.size - 8 * self.n_values
            read = struct.Struct(
                f"<iI{end - 12}x{count}{code}" if self.stamped else f"<{count}{code}"
            ).unpack_from
        if len(runs) > 2:
            return checked
        (lo0, c0), (lo1, c1) = runs[0], (runs[1] if len(runs) == 2 else (0, b""))
        if self.stamped and count == 2:  # the simulator's (stamp, ax, ay): named, no slicing

            def unpack(data: bytes) -> tuple:
                if len(data) == size and data.startswith(c0, lo0) and data.startswith(c1, lo1):
                    sec, nsec, a, b = read(data, 4)
                    if nsec < NS:
                        return sec * NS + nsec, a, b
                return checked(data)
        elif self.stamped:

            def unpack(data: bytes) -> tuple:
                if len(data) == size and data.startswith(c0, lo0) and data.startswith(c1, lo1):
                    got = read(data, 4)
                    if got[1] < NS:
                        return (got[0] * NS + got[1], *got[2:])
                return checked(data)
        else:
            off = self.size - 8 * self.n_values

            def unpack(data: bytes) -> tuple:
                if len(data) == size and data.startswith(c0, lo0) and data.startswith(c1, lo1):
                    return read(data, off)
                return checked(data)

        unpack.__doc__ = checked.__doc__
        return unpack

    def _matches(self, data: bytes) -> bool:
        if len(data) != self.size or data[:4] != self._head:
            return False
        for lo, hi, const in self._segments:
            if data[lo:hi] != const:
                return False
        return True

    def decode(self, data: bytes) -> tuple[int | None, np.ndarray]:
        """Return ``(stamp_ns or None, values)``; raise :class:`MessageError` if malformed."""
        if self._matches(data):
            stamp = None
            if self.stamped:
                sec, nsec = _STAMP.unpack_from(data, 4)
                if nsec >= NS:
                    raise MessageError(
                        f"{self.msg_type.__name__} stamp nanosec {nsec} is not below 1e9"
                    )
                stamp = sec * NS + nsec
            values = (
                np.frombuffer(data, self.dtype, self.n_values, self.size - 8 * self.n_values)
                if self.n_values
                else None
            )
            return stamp, values
        try:
            msg = deserialize_message(data, self.msg_type)
        except Exception as exc:  # noqa: BLE001 - any garbage must become a MessageError
            raise MessageError(
                f"undecodable {self.msg_type.__name__}: {type(exc).__name__}: {exc}"
            ) from None
        return self._fallback(msg)

    def unpack(self, data: bytes) -> tuple:
        """:meth:`decode` as one flat tuple of Python numbers: ``(stamp_ns, *values)`` for a stamped
        layout, else ``values``; raise :class:`MessageError` if malformed.

        The lockstep loop's path: a matching message costs a length check, a few prefix
        comparisons and one ``struct`` read, with no numpy and no intermediate objects.
        """
        if len(data) == self.size and data.startswith(self._head):
            for lo, const in self._starts:
                if not data.startswith(const, lo):
                    break
            else:
                if not self.stamped:
                    return self._read.unpack_from(data, self.size - 8 * self.n_values)
                got = self._read.unpack_from(data, 4)
                if got[1] >= NS:
                    raise MessageError(
                        f"{self.msg_type.__name__} stamp nanosec {got[1]} is not below 1e9"
                    )
                return (got[0] * NS + got[1], *got[2:])
        stamp, values = self.decode(data)
        vals = () if values is None else tuple(values.tolist())
        return (stamp, *vals) if self.stamped else vals

    def pack(self, *numbers) -> bytes:
        """The serialized message (``bytes``, for ``Publisher.publish``) holding ``numbers``, laid
        out as :meth:`unpack` returns them: ``(stamp_ns, *values)`` if stamped, else ``values``.

        The bytes equal ``serialize_message`` of the filled template, except that alignment
        padding is zero.  Raises ``struct.error`` for a wrong count or a value its field cannot hold.
        """
        if self.stamped:
            sec, nsec = divmod(numbers[0], NS)
            head, mid = self._write_const
            return self._write.pack(head, sec, nsec, mid, *numbers[1:])
        return self._write.pack(self._write_const[0], *numbers)

    def decode_many(self, datas) -> tuple[np.ndarray, np.ndarray, list[tuple[int, MessageError]]]:
        """Decode a sequence of messages at once: the lockstep learner's batch path.

        Returns
        -------
        stamps : ndarray of int64, shape (n,)
            Stamps in nanoseconds (-1 where unstamped or malformed).
        values : ndarray, shape (n, n_values)
            The values (NaN where malformed).
        errors : list of (index, MessageError)
            The malformed messages.
        """
        n, k = len(datas), self.n_values
        stamps, values, errors = np.full(n, -1, np.int64), np.full((n, k), np.nan), []
        fast = np.fromiter((len(d) == self.size for d in datas), bool, n)
        idx = np.flatnonzero(fast)
        if idx.size:
            arr = np.frombuffer(b"".join(datas[i] for i in idx), np.uint8).reshape(
                idx.size, self.size
            )
            ok = (arr[:, :4] == np.frombuffer(self._head, np.uint8)).all(1) & (
                arr[:, self._const_idx] == self._const_arr
            ).all(1)
            good = idx[ok]
            if k:
                values[good] = arr[ok, self.size - 8 * k :].copy().view(self.dtype)
            if self.stamped:
                sec = arr[ok, 4:8].copy().view("<i4")[:, 0].astype(np.int64)
                nsec = arr[ok, 8:12].copy().view("<u4")[:, 0].astype(np.int64)
                stamps[good] = np.where(nsec < NS, sec * NS + nsec, -1)
                for i in good[nsec >= NS]:
                    errors.append(
                        (
                            int(i),
                            MessageError(
                                f"{self.msg_type.__name__} stamp nanosec is not below 1e9"
                            ),
                        )
                    )
            fast[idx[~ok]] = False
        for i in np.flatnonzero(~fast):  # other layouts: the checked, per-message path
            try:
                st, vals = self.decode(datas[i])
            except MessageError as exc:
                errors.append((int(i), exc))
                continue
            stamps[i] = -1 if st is None else st
            if k:
                values[i] = vals[:k]
        return stamps, values, errors


def deserialize(data: bytes, msg_type):
    """``rclpy.serialization.deserialize_message`` that raises :class:`MessageError` on garbage."""
    try:
        return deserialize_message(data, msg_type)
    except Exception as exc:  # noqa: BLE001
        raise MessageError(
            f"undecodable {msg_type.__name__}: {type(exc).__name__}: {exc}"
        ) from None


def _state_row(msg):
    rid, step, t, x, v = parse_state(msg)
    return None, np.array([rid, step, t, *x, *v], dtype=np.float64)


def _command_row(msg):
    stamp, a = parse_command(msg)
    return stamp, np.array([a[0], a[1], 0.0, 0.0, 0.0, 0.0])


def _point_row(msg):
    stamp, p = parse_point(msg)
    return stamp, np.array([p[0], p[1], 0.0])


def state_decoder() -> FixedLayout:
    """``state``: values [rollout_id, step, t, x, y, vx, vy]."""
    return FixedLayout(make_state_msg(), 7, False, _state_row)


def command_decoder() -> FixedLayout:
    """``command``: stamp and [ax, ay, az, wx, wy, wz]."""
    return FixedLayout(make_command_msg(), 6, True, _command_row)


def stiffness_decoder() -> FixedLayout:
    """``stiffness``: the 2x2 K_t row-major."""
    return FixedLayout(
        make_stiffness_msg(), 4, False, lambda m: (None, parse_stiffness(m).ravel())
    )


def point_decoder() -> FixedLayout:
    """``desired``: stamp and [x, y, z]."""
    return FixedLayout(make_point_msg(), 3, True, _point_row)


def _start_values(m) -> tuple[None, np.ndarray]:
    if m.layout.dim or m.layout.data_offset:  # a start has no layout: any other is not one of ours
        raise MessageError(
            f"rollout/start must have no layout, got {len(m.layout.dim)} dims and "
            f"data_offset {m.layout.data_offset}"
        )
    return None, np.asarray(m.data, np.uint64)


def start_decoder(n: int = 6) -> FixedLayout:
    """``rollout/start``: a ``UInt64MultiArray`` of ``n`` numbers without layout, as uint64 (other lengths
    take the checked path; a layout is refused).
    """
    from std_msgs.msg import UInt64MultiArray

    return FixedLayout(UInt64MultiArray(data=[0] * n), n, False, _start_values, dtype="<u8")


def clock_decoder() -> FixedLayout:
    """``/clock``: the stamp only."""
    return FixedLayout(make_clock_msg(), 0, True, lambda m: (parse_clock(m), None))


class RecordDecoder:
    """Decoder of :func:`~msg_helpers.conversions.pack_record` messages whose layout repeats.

    The policy topic carries one record per rollout, always with the same kind, field names and
    shapes: only the numbers change.  The first message of a layout takes the checked path
    (deserialization and :func:`~msg_helpers.conversions.unpack_record`); later ones whose
    non-numeric bytes equal it (a :class:`FixedLayout` on that message) are sliced straight
    from the bytes.  Anything else takes the checked path again and becomes the new layout.
    """

    def __init__(self):
        from std_msgs.msg import Float64MultiArray

        self._type = Float64MultiArray
        self._fixed: FixedLayout | None = None
        self._kind = ""
        self._segments: list[tuple[str, tuple[int, ...], int, int]] = []

    def decode(self, data: bytes) -> tuple[str, dict[str, np.ndarray]]:
        """Return ``(kind, fields)`` as :func:`unpack_record` does; raise :class:`MessageError` if malformed."""
        fixed = self._fixed
        if fixed is not None and fixed._matches(data):
            flat = np.frombuffer(
                data, "<f8", fixed.n_values, fixed.size - 8 * fixed.n_values
            ).copy()
            return self._kind, {
                name: flat[lo : lo + n].reshape(shape) for name, shape, lo, n in self._segments
            }
        from .conversions import unpack_record

        msg = deserialize(data, self._type)
        kind, fields = unpack_record(msg)
        segments, lo = [], 0
        for name, value in fields.items():
            segments.append((name, value.shape, lo, value.size))
            lo += value.size
        self._fixed, self._kind, self._segments = FixedLayout(msg, lo, False, None), kind, segments
        return kind, fields


class RecordEncoder:
    """Serializer of :func:`~msg_helpers.conversions.pack_record` messages whose layout repeats.

    The learner sends one policy record per rollout, always of the same kind, names and shapes.
    The first record of a layout is packed the checked way (:func:`pack_record`) and becomes the
    template; every record of that layout is the template's constant bytes followed by the
    numbers.  The bytes deserialize to what :func:`pack_record` gives (alignment padding is zero,
    so equal records give equal bytes).
    """

    def __init__(self):
        self._key: tuple | None = None
        self._prefix = b""

    def encode(self, kind: str, fields: dict) -> bytes:
        """``serialize_message(pack_record(kind, fields))``, cheaply for a layout seen before."""
        arrays = [np.asarray(v, dtype=np.float64) for v in fields.values()]
        key = (kind, tuple(fields), tuple(a.shape for a in arrays))
        if key != self._key:
            from .conversions import pack_record

            msg = pack_record(kind, fields)  # checks the kind, the names and the size
            self._key, self._prefix = (
                key,
                FixedLayout(msg, len(msg.data), False, None)._write_const[0],
            )
        values = np.concatenate([a.reshape(-1) for a in arrays]) if arrays else np.empty(0)
        return self._prefix + values.astype("<f8", copy=False).tobytes()


class DoneDecoder:
    """Decoder of ``rollout/done`` reports (:func:`~msg_helpers.conversions.make_done_msg`).

    A complete rollout of ``steps`` steps always has the same layout, so its numbers are read
    straight from the bytes; a report of another length (an aborted rollout) or layout takes
    the checked path, :func:`~msg_helpers.conversions.parse_done`.
    """

    def __init__(self, steps: int):
        from std_msgs.msg import Float64MultiArray

        self._type, self.steps = Float64MultiArray, steps
        template = make_done_msg(0, 0, (0.0,) * 4, np.zeros((steps, DONE_ROW_SIZE)))
        self._fixed = FixedLayout(template, DONE_HEAD + DONE_ROW_SIZE * steps, False, None)
        self._head = struct.Struct(f"<{len(self._fixed._write_const[0])}s{DONE_HEAD}d")

    def encode(self, rollout_id: int, status: int, final, rows: list) -> bytes:
        """``serialize_message(make_done_msg(rollout_id, status, final, rows))`` for a flat list of
        rows; a report of ``steps`` rows skips the message (the simulator's end-of-rollout path).
        """
        if len(rows) != DONE_ROW_SIZE * self.steps:
            return serialize_message(make_done_msg(rollout_id, status, final, rows))
        x0, x1, v0, v1 = final
        values = array.array("d", rows)
        if sys.byteorder != "little":  # pragma: no cover - CDR here is little-endian
            values.byteswap()
        return (
            self._head.pack(
                self._fixed._write_const[0], rollout_id, status, self.steps, x0, x1, v0, v1
            )
            + values.tobytes()
        )

    def decode(self, data: bytes) -> tuple[int, int, np.ndarray, np.ndarray]:
        """Return ``(rollout_id, status, final, rows)``; raise :class:`MessageError` if malformed."""
        f = self._fixed
        if f._matches(data):
            return done_from_values(
                np.frombuffer(data, "<f8", f.n_values, f.size - 8 * f.n_values), self.steps
            )
        return parse_done(deserialize(data, self._type))
