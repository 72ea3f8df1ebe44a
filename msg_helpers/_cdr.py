"""The fast path behind :mod:`msg_helpers.codec`: fixed CDR byte templates.

The per-step messages of the graph always serialize to the same length with the same
non-numeric bytes (labels, frame ids, the components a D leaves at 0); only the stamp and the
trailing 8-byte values change.  :class:`FixedLayout` checks those constant bytes against a
template and reads the numbers with ``struct``/``numpy.frombuffer``; anything else falls back
to ``rclpy.serialization.deserialize_message`` and the checked parsers, so a malformed message
is still rejected with :class:`~msg_helpers.conversions.MessageError`.

CDR alignment padding is left uninitialised by the serializer (it holds whatever the buffer
held before), so the comparison skips it: :func:`cdr_padding` finds those bytes by walking the
message definition.
"""

from __future__ import annotations

import functools
import re
import struct
from collections.abc import Sequence
from typing import Callable

import numpy as np

from cpi2_ros.graph.protocol import NS

from .conversions import MessageError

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


def serialization():
    """Return ``rclpy.serialization``, imported on first use (msg_helpers imports without it)."""
    from rclpy import serialization as s

    return s


def _integral(a: np.ndarray) -> np.ndarray:
    return np.isfinite(a) & (a == np.floor(a))


def cdr_padding(msg) -> tuple[int, list[int]]:
    """Return the serialized length and alignment-padding offsets of ``msg`` in CDR (XCDR1).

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


def _unpack_source(offsets: list[int], stamped: bool, ints: tuple, count: int, end: int) -> str:
    """Return the source of a :meth:`FixedLayout.unpacker`: every check in one condition.

    The constant runs ``c0, c1, ...`` start at ``offsets``; ``ints`` are the values that must be
    integers; ``end`` is where the values begin.  Anything that fails a check goes to
    ``checked``.
    """
    match = " and ".join(
        ["len(data) == size"]
        + [f"data.startswith(c{k}{f', {lo}' if lo else ''})" for k, lo in enumerate(offsets)]
    )
    lead = 2 if stamped else 0  # a stamped read begins with sec, nsec
    good = [f"got[{i + lead}].is_integer()" for i in ints]
    lines = ["def unpack(data):", f"    if {match}:"]
    if stamped:
        values = ", ".join(["got[0] * NS + got[1]"] + [f"got[{i + 2}]" for i in range(count)])
        lines += [
            "        got = read(data, 4)",
            f"        if {' and '.join(['got[1] < NS', *good])}:",
            f"            return ({values},)",
        ]
    else:
        lines += [f"        got = read(data, {end})"]
        lines += (
            [f"        if {' and '.join(good)}:", "            return got"]
            if good
            else ["        return got"]
        )
    lines.append("    return checked(data)")
    return "\n".join(lines) + "\n"


class FixedLayout:
    """Codec of one message type whose serialized layout is constant: the fast path.

    Parameters
    ----------
    template : message
        A filled message (e.g. from ``make_state_msg()``) of the layout to expect.
    n_values : int
        Number of trailing 8-byte values to return.
    stamped : bool
        Whether the message starts with a ``builtin_interfaces/Time`` (a Header's stamp or a
        Clock), returned in nanoseconds.
    fallback : callable
        ``fallback(msg) -> (stamp_ns or None, values)``, used when the bytes differ from the
        template's layout; it must raise :class:`MessageError` for a malformed message.
    dtype : str
        The trailing values' little-endian type, 8 bytes each (``"<f8"``, or ``"<u8"`` for a
        ``UInt64MultiArray``).
    zeros : sequence of int
        Indices of values that must be 0 (the vector components a D leaves unused): their
        bytes are part of the constant template, so anything else takes the fallback.
    integral : sequence of int
        Indices of values that must be integers (ids, steps): a value that is not takes the
        fallback, whose parser refuses it.

    Attributes
    ----------
    pack : callable
        ``pack(*numbers) -> bytes`` (for ``Publisher.publish``), ``numbers`` laid out as
        ``unpack`` returns them: ``(stamp_ns, *values)`` if stamped, else ``values``.  The
        bytes equal ``serialize_message`` of the filled template except that alignment padding
        is zero; ``struct.error`` for a wrong count or a value its field cannot hold.
    unpack : callable
        ``unpack(data) -> (stamp_ns, *values)`` if stamped, else ``values``, as Python numbers
        (:meth:`unpacker` with every value).
    """

    def __init__(
        self,
        template,
        n_values: int,
        stamped: bool,
        fallback: Callable | None,
        dtype: str = "<f8",
        zeros: Sequence[int] = (),
        integral: Sequence[int] = (),
    ):
        self.msg_type = type(template)
        b = serialization().serialize_message(template)
        self.size, self.n_values, self.stamped, self.dtype = len(b), n_values, stamped, dtype
        self._head = b[:4]  # CDR encapsulation (endianness)
        size, pads = cdr_padding(template)
        if size != len(b):
            raise ValueError(
                f"CDR walk of {self.msg_type.__name__} gives {size} bytes, serialization {len(b)}"
            )
        start, end = (12 if stamped else 4), len(b) - 8 * n_values
        self._end = end
        # the constant bytes as contiguous segments, padding left out
        keep = np.ones(len(b), bool)
        keep[pads] = False
        keep[:start] = keep[end:] = False
        for i in zeros:
            keep[end + 8 * i : end + 8 * i + 8] = True
        self._const_idx = np.flatnonzero(keep)
        self._const_arr = np.frombuffer(b, np.uint8)[self._const_idx]
        edges = np.flatnonzero(np.diff(np.concatenate([[0], keep.view(np.int8), [0]])))
        self._segments = [(int(lo), int(hi), b[lo:hi]) for lo, hi in zip(edges[::2], edges[1::2])]
        # the encapsulation and the constant segments as (offset, bytes) runs, adjacent ones joined
        self._runs: list[tuple[int, bytes]] = [(0, self._head)]
        for lo, _hi, const in self._segments:
            if self._runs[-1][0] + len(self._runs[-1][1]) == lo:
                self._runs[-1] = (self._runs[-1][0], self._runs[-1][1] + const)
            else:
                self._runs.append((lo, const))
        self._fallback = fallback
        self._integral = tuple(integral)
        # One precompiled struct each way, numbers as Python numbers; padding goes out as zeros.
        self._code = "Q" if dtype == "<u8" else "d"
        zeroed = bytearray(b)
        for i in pads:
            zeroed[i] = 0
        if stamped:
            self._write = struct.Struct(f"<4siI{end - 12}s{n_values}{self._code}")
            self._write_const = (bytes(zeroed[:4]), bytes(zeroed[12:end]))
            head, mid, write = *self._write_const, self._write.pack

            def pack(stamp_ns, *values) -> bytes:
                sec, nsec = divmod(stamp_ns, NS)
                return write(head, sec, nsec, mid, *values)

            self.pack = pack
        else:
            self._write = struct.Struct(f"<{end}s{n_values}{self._code}")
            self._write_const = (bytes(zeroed[:end]),)
            self.pack = functools.partial(self._write.pack, self._write_const[0])
        self.unpack = self.unpacker(n_values)

    def unpacker(self, count: int) -> Callable:
        """``unpack(data) -> (stamp_ns, *values[:count])`` (without the stamp if unstamped).

        A matching message costs a length check, one ``startswith`` per constant byte run and
        one ``struct`` read, unrolled into one generated function (:func:`_unpack_source`);
        anything else goes to :meth:`decode` (the template check, then deserialization and the
        checked parser), so it raises :class:`MessageError` exactly when :meth:`decode` does.
        """
        if not 0 <= count <= self.n_values:
            raise ValueError(f"count {count} outside [0, {self.n_values}]")
        runs = self._runs
        stamped, decode = self.stamped, self.decode
        if stamped:
            read = struct.Struct(f"<iI{self._end - 12}x{count}{self._code}").unpack_from
        else:
            read = struct.Struct(f"<{count}{self._code}").unpack_from

        def checked(data: bytes) -> tuple:
            stamp, values = decode(data)
            vals = () if values is None else tuple(values[:count].tolist())
            return (stamp, *vals) if stamped else vals

        ints = tuple(i for i in self._integral if i < count)
        namespace = {"size": self.size, "read": read, "checked": checked, "NS": NS}
        namespace.update({f"c{k}": const for k, (_, const) in enumerate(runs)})
        source = _unpack_source([lo for lo, _ in runs], stamped, ints, count, self._end)
        code = compile(source, f"<FixedLayout.unpacker {self.msg_type.__name__}>", "exec")
        exec(code, namespace)  # noqa: S102 - our own template
        return namespace["unpack"]

    def packer(self, count: int) -> Callable:
        """``pack(*numbers[:lead + count]) -> bytes``: :attr:`pack` with the other values 0.

        ``lead`` is the stamp if stamped.  The values beyond the first ``count`` go out as zero
        bytes, which is 0.0 (or 0 for ``"<u8"``): the bytes equal ``pack`` with those zeros.
        """
        if not 0 <= count <= self.n_values:
            raise ValueError(f"count {count} outside [0, {self.n_values}]")
        rest = f"{8 * (self.n_values - count)}x"
        if not self.stamped:
            write = struct.Struct(f"<{self._end}s{count}{self._code}{rest}").pack
            return functools.partial(write, self._write_const[0])
        write = struct.Struct(f"<4siI{self._end - 12}s{count}{self._code}{rest}").pack
        head, mid = self._write_const

        def pack(stamp_ns, *values) -> bytes:
            sec, nsec = divmod(stamp_ns, NS)
            return write(head, sec, nsec, mid, *values)

        return pack

    def _matches(self, data: bytes) -> bool:
        """Whether ``data`` has the template's length and constant bytes (no copies)."""
        if len(data) != self.size:
            return False
        for lo, const in self._runs:
            if not data.startswith(const, lo):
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
            if not self._integral or _integral(values[list(self._integral)]).all():
                return stamp, values
        try:
            msg = serialization().deserialize_message(data, self.msg_type)
        except Exception as exc:  # noqa: BLE001 - any garbage must become a MessageError
            raise MessageError(
                f"undecodable {self.msg_type.__name__}: {type(exc).__name__}: {exc}"
            ) from None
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
            arr = np.frombuffer(b"".join(datas[i] for i in idx), np.uint8).reshape(
                idx.size, self.size
            )
            ok = (arr[:, :4] == np.frombuffer(self._head, np.uint8)).all(1) & (
                arr[:, self._const_idx] == self._const_arr
            ).all(1)
            if self._integral:
                ints = arr[:, self.size - 8 * k :].copy().view(self.dtype)[:, list(self._integral)]
                ok &= _integral(ints).all(1)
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
