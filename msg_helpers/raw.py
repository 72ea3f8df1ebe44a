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

import re
import struct
from typing import Callable

import numpy as np
from rclpy.serialization import deserialize_message, serialize_message

from .conversions import (MessageError, make_clock_msg, make_command_msg, make_point_msg, make_state_msg,
                          make_stiffness_msg, parse_clock, parse_command, parse_point, parse_state, parse_stiffness)

_STAMP = struct.Struct("<iI")
NS = 1_000_000_000
_PRIMITIVE_SIZE = {"boolean": 1, "byte": 1, "char": 1, "octet": 1, "int8": 1, "uint8": 1, "int16": 2, "uint16": 2,
                   "int32": 4, "uint32": 4, "float": 4, "int64": 8, "uint64": 8, "double": 8}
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
    """

    def __init__(self, template, n_values: int, stamped: bool, fallback: Callable):
        self.msg_type = type(template)
        b = serialize_message(template)
        self.size, self.n_values, self.stamped = len(b), n_values, stamped
        self._head = b[:4]  # CDR encapsulation (endianness)
        size, pads = cdr_padding(template)
        if size != len(b):
            raise ValueError(f"CDR walk of {self.msg_type.__name__} gives {size} bytes, serialization {len(b)}")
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
                    raise MessageError(f"{self.msg_type.__name__} stamp nanosec {nsec} is not below 1e9")
                stamp = sec * NS + nsec
            values = np.frombuffer(data, "<f8", self.n_values, self.size - 8 * self.n_values) if self.n_values else None
            return stamp, values
        try:
            msg = deserialize_message(data, self.msg_type)
        except Exception as exc:  # noqa: BLE001 - any garbage must become a MessageError
            raise MessageError(f"undecodable {self.msg_type.__name__}: {type(exc).__name__}: {exc}") from None
        return self._fallback(msg)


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
            arr = np.frombuffer(b"".join(datas[i] for i in idx), np.uint8).reshape(idx.size, self.size)
            ok = (arr[:, :4] == np.frombuffer(self._head, np.uint8)).all(1) & \
                (arr[:, self._const_idx] == self._const_arr).all(1)
            good = idx[ok]
            if k:
                values[good] = arr[ok, self.size - 8 * k:].copy().view("<f8")
            if self.stamped:
                sec = arr[ok, 4:8].copy().view("<i4")[:, 0].astype(np.int64)
                nsec = arr[ok, 8:12].copy().view("<u4")[:, 0].astype(np.int64)
                stamps[good] = np.where(nsec < NS, sec * NS + nsec, -1)
                for i in good[nsec >= NS]:
                    errors.append((int(i), MessageError(f"{self.msg_type.__name__} stamp nanosec is not below 1e9")))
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
        raise MessageError(f"undecodable {msg_type.__name__}: {type(exc).__name__}: {exc}") from None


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
    return FixedLayout(make_stiffness_msg(), 4, False, lambda m: (None, parse_stiffness(m).ravel()))


def point_decoder() -> FixedLayout:
    """``desired``: stamp and [x, y, z]."""
    return FixedLayout(make_point_msg(), 3, True, _point_row)


def clock_decoder() -> FixedLayout:
    """``/clock``: the stamp only."""
    return FixedLayout(make_clock_msg(), 0, True, lambda m: (parse_clock(m), None))
