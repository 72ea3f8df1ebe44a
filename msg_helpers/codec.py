r"""The one codec of the graph's messages: layouts for :math:`D` = 1, 2, 3, bytes and objects.

Nodes, the learner, replay and the bag readers encode and decode the graph's messages through
this module.  Message objects are built and checked by the ``make_*`` / ``fill_*`` /
``parse_*`` functions (:mod:`msg_helpers.topics`, :mod:`msg_helpers.conversions`); bytes are
``rclpy.serialization.serialize_message`` / ``deserialize_message`` of those objects, which are
the reference (:func:`encode`, :func:`decode`).  The ``*_decoder`` codecs and
:class:`RecordEncoder` / :class:`RecordDecoder` / :class:`DoneDecoder` give the same numbers
and bytes faster, for the per-step path (below).

Layouts
-------
:math:`D \in \{1, 2, 3\}` is the number of Cartesian degrees of freedom (the settings'
``len(demo.start)``); coordinates are named ``x``, ``y``, ``z`` (the first D), velocities
``vx, vy, vz``, accelerations ``ax, ay, az``.  Any other D is refused with a ValueError naming
it (:func:`~msg_helpers.layouts.check_n_dof`).  D = 2 is byte for byte the two-dimensional
layout.  Functions that cannot see D in their arguments take ``n_dof`` (default 2); ``fill_*``
and ``make_done_msg`` take it from their arrays' lengths.

``state`` -- ``std_msgs/Float64MultiArray``
    One dim ``(label, 3 + 2D, 3 + 2D)``, ``data_offset`` 0, ``data = [rollout_id, step, t,
    x_1..x_D, v_1..v_D]`` (ids as integral float64, ``t`` in seconds of sim time).  The label
    lists the columns: D = 1 ``rollout_id,step,t,x,vx``; D = 2 ``rollout_id,step,t,x,y,vx,vy``;
    D = 3 ``rollout_id,step,t,x,y,z,vx,vy,vz``.
``command`` -- ``geometry_msgs/AccelStamped``
    ``header.stamp`` the sim time of the state it answers, ``header.frame_id`` ``world``,
    ``accel.linear`` (x, y, z) the commanded acceleration :math:`\ddot x_d` in its first D
    components and 0 in the others (a parser for D refuses a non-zero one);
    ``accel.angular`` is sent as 0 and ignored.
``desired`` -- ``geometry_msgs/PointStamped``
    ``header`` as for ``command``; ``point`` (x, y, z) the desired position :math:`x_d` in
    its first D components, 0 in the others (checked as for ``command``).
``stiffness`` -- ``std_msgs/Float64MultiArray``
    :math:`K_t` (D x D, row-major): dims ``("rows", D, D*D)`` and ``("cols", D, D)``,
    ``data_offset`` 0, ``D*D`` numbers.
``rollout/done`` -- ``std_msgs/Float64MultiArray``
    A rollout's outcome and whole trajectory.  ``data_offset = 3 + 2D``: the head
    ``[rollout_id, status, n, x_1..x_D, v_1..v_D]`` (the state after the last step), then
    ``n`` rows of ``1 + 3D`` numbers ``[t, x (D), v (D), a (D)]`` (the state at the step and
    the command applied).  Dims ``("step", n, n (1 + 3D))`` and ``(row label, 1 + 3D, 1 +
    3D)``, row label D = 1 ``t,x,vx,ax``; D = 2 ``t,x,y,vx,vy,ax,ay``; D = 3
    ``t,x,y,z,vx,vy,vz,ax,ay,az``.
policy and report records -- ``std_msgs/Float64MultiArray``
    :func:`pack_record` / :func:`unpack_record`: ``dim[0]`` the kind, then one dim per named
    array labelled ``name:AxB...`` with its shape (``mu:10x3``, ``K:10x3x3`` for D = 3), so
    they carry D in their shapes.
``rollout/start`` -- ``std_msgs/UInt64MultiArray``
    Six numbers, no layout (:mod:`cpi2_ros.graph.rollout_guard`); independent of D.
``/clock`` -- ``rosgraph_msgs/Clock``
    Sim time; independent of D.

Fast path
---------
Each fixed-layout topic always serializes to the same length with the same non-numeric bytes
(labels, frame id, the components D leaves at 0).  :class:`~msg_helpers._cdr.FixedLayout`
compares those bytes with a template's (skipping the CDR alignment padding, which the
serializer leaves uninitialised) and reads or writes the numbers with one ``struct`` call;
any other bytes take the reference path (``deserialize_message`` and the checked parser), so
the fast path accepts and returns exactly what the reference does (test/test_codec.py checks
it on random messages of every D).  ``scripts/codec_bench.py`` measures it, in microseconds
per message (D = 2, CPython 3.11, Kilted wheels, a shared 2-core machine under load; minima of
7 loops; D = 1 and 3 within the same spread):

=======================================  ===========  ===========
message                                   reference    fast path
=======================================  ===========  ===========
state encode                              7.6          0.36
state decode                              22.7         0.46
command encode                            9.7          0.60
command decode (stamp, a_1..a_D)          30.3         0.65
stiffness encode                          8.6          0.37
stiffness decode                          25.5         0.59
rollout/done decode (250 steps)           31.5         4.5
=======================================  ===========  ===========

A batch of 1000 states costs 0.33 us a message through :meth:`FixedLayout.decode_many` (one
numpy comparison of the template bytes) against 0.46 us through ``unpack`` one by one.  A
report of the expected length is written from its template too (:meth:`DoneDecoder.encode`,
a few us against about 75 the reference way).
"""

from __future__ import annotations

import array
import struct
import sys

import numpy as np

from ._cdr import FixedLayout, cdr_padding, serialization
from .conversions import (
    MessageError,
    array_to_multiarray,
    fill_clock,
    make_clock_msg,
    multiarray_to_array,
    ns_to_time,
    pack_record,
    parse_clock,
    set_stamp,
    time_to_ns,
    unpack_record,
)
from .layouts import (
    DONE_HEAD,
    DONE_ROW_LABEL,
    DONE_ROW_SIZE,
    FRAME_ID,
    STATE_LABEL,
    STATE_SIZE,
    STIFFNESS_LABELS,
    SUPPORTED_DOF,
    check_n_dof,
    done_head,
    done_row_label,
    done_row_size,
    state_label,
    state_size,
)
from .topics import (
    done_dof,
    done_from_values,
    fill_command,
    fill_point,
    fill_state,
    fill_stiffness,
    make_command_msg,
    make_done_msg,
    make_point_msg,
    make_state_msg,
    make_stiffness_msg,
    parse_command,
    parse_done,
    parse_point,
    parse_state,
    parse_stiffness,
    state_dof,
)

_F8 = np.dtype('<f8')  # a dtype object: no string to parse per message

__all__ = [
    'DONE_HEAD',
    'DONE_ROW_LABEL',
    'DONE_ROW_SIZE',
    'DoneDecoder',
    'FRAME_ID',
    'FixedLayout',
    'MessageError',
    'RecordDecoder',
    'RecordEncoder',
    'STATE_LABEL',
    'STATE_SIZE',
    'STIFFNESS_LABELS',
    'SUPPORTED_DOF',
    'array_to_multiarray',
    'cdr_padding',
    'check_n_dof',
    'clock_decoder',
    'command_decoder',
    'decode',
    'done_dof',
    'done_from_values',
    'done_head',
    'done_row_label',
    'done_row_size',
    'encode',
    'float64_array_cdr',
    'float64_cdr',
    'fill_clock',
    'fill_command',
    'fill_point',
    'fill_state',
    'fill_stiffness',
    'make_clock_msg',
    'make_command_msg',
    'make_done_msg',
    'make_point_msg',
    'make_state_msg',
    'make_stiffness_msg',
    'multiarray_to_array',
    'ns_to_time',
    'pack_record',
    'parse_clock',
    'parse_command',
    'parse_done',
    'parse_point',
    'parse_state',
    'parse_stiffness',
    'point_decoder',
    'set_stamp',
    'start_decoder',
    'state_decoder',
    'state_dof',
    'state_label',
    'state_size',
    'stiffness_decoder',
    'time_to_ns',
    'unpack_record',
]


def encode(msg) -> bytes:
    """Serialize a message object: the reference bytes (``serialize_message``)."""
    return serialization().serialize_message(msg)


_CDR_HEAD = b'\x00\x01\x00\x00'  # CDR, little endian
_ARRAY_HEAD = struct.Struct('<4sIII4x')  # header; no dims, data_offset 0; length; padding


def float64_cdr(value: float) -> bytes:
    """Return ``serialize_message(Float64(data=value))``, packed without the message object."""
    return _CDR_HEAD + struct.pack('<d', value)


def float64_array_cdr(values) -> bytes:
    """Return ``serialize_message(Float64MultiArray(data=values))`` (no layout dims), packed.

    The doubles start 8-aligned after the length: 4 bytes of padding before them, zeros here
    (the serializer leaves what its buffer held).  An empty array is the serializer's own.
    """
    if len(values) == 0:
        from std_msgs.msg import Float64MultiArray

        return encode(Float64MultiArray(data=[]))
    data = np.asarray(values, '<f8').tobytes()
    return _ARRAY_HEAD.pack(_CDR_HEAD, 0, 0, len(values)) + data


def decode(data: bytes, msg_type):
    """``deserialize_message(data, msg_type)``, raising :class:`MessageError` on garbage."""
    try:
        return serialization().deserialize_message(data, msg_type)
    except Exception as exc:  # noqa: BLE001 - any garbage must become a MessageError
        raise MessageError(
            f'undecodable {msg_type.__name__}: {type(exc).__name__}: {exc}'
        ) from None


# ------------------------------------------------------------ fixed-layout topics


def state_decoder(n_dof: int = 2) -> FixedLayout:
    """``state`` for D: values ``[rollout_id, step, t, x_1..x_D, v_1..v_D]``."""
    D = check_n_dof(n_dof)

    def row(msg):
        rid, step, t, x, v = parse_state(msg, D)
        return None, np.array([rid, step, t, *x, *v], dtype=np.float64)

    return FixedLayout(make_state_msg(D), state_size(D), False, row, integral=(0, 1))


def command_decoder(n_dof: int = 2) -> FixedLayout:
    """``command`` for D: stamp and ``[ax, ay, az, wx, wy, wz]`` (``accel.linear``, ``angular``).

    Linear components beyond the first D must be 0 (else :class:`MessageError`).
    """
    D = check_n_dof(n_dof)

    def row(msg):
        stamp, _ = parse_command(msg, D)
        lin, ang = msg.accel.linear, msg.accel.angular
        return stamp, np.array([lin.x, lin.y, lin.z, ang.x, ang.y, ang.z], dtype=np.float64)

    return FixedLayout(make_command_msg(), 6, True, row, zeros=range(D, 3))


def stiffness_decoder(n_dof: int = 2) -> FixedLayout:
    """``stiffness`` for D: :math:`K_t` row-major, D*D values."""
    D = check_n_dof(n_dof)
    return FixedLayout(
        make_stiffness_msg(D), D * D, False, lambda m: (None, parse_stiffness(m, D).ravel())
    )


def point_decoder(n_dof: int = 2) -> FixedLayout:
    """``desired`` for D: stamp and ``[x, y, z]`` (components beyond the first D must be 0)."""
    D = check_n_dof(n_dof)

    def row(msg):
        stamp, p = parse_point(msg, D)
        return stamp, np.concatenate([p, np.zeros(3 - D)])

    return FixedLayout(make_point_msg(), 3, True, row, zeros=range(D, 3))


def _start_values(m) -> tuple[None, np.ndarray]:
    if m.layout.dim or m.layout.data_offset:  # a start has no layout: any other is not one of ours
        raise MessageError(
            f'rollout/start must have no layout, got {len(m.layout.dim)} dims and '
            f'data_offset {m.layout.data_offset}'
        )
    return None, np.asarray(m.data, np.uint64)


def start_decoder(n: int = 6) -> FixedLayout:
    """``rollout/start``: a ``UInt64MultiArray`` of ``n`` numbers without layout, as uint64.

    Other lengths take the checked path; a layout is refused.
    """
    from std_msgs.msg import UInt64MultiArray

    return FixedLayout(UInt64MultiArray(data=[0] * n), n, False, _start_values, dtype='<u8')


def clock_decoder() -> FixedLayout:
    """``/clock``: the stamp only."""
    return FixedLayout(make_clock_msg(), 0, True, lambda m: (parse_clock(m), None))


# ------------------------------------------------------------ records and reports


class RecordDecoder:
    """Decoder of :func:`pack_record` messages whose layout repeats.

    The policy topic carries one record per rollout, always with the same kind, field names and
    shapes: only the numbers change.  The first message of a layout takes the checked path
    (:func:`decode` and :func:`unpack_record`); later ones whose non-numeric bytes equal it (a
    :class:`FixedLayout` on that message) are sliced straight from the bytes.  Anything else
    takes the checked path again and becomes the new layout.
    """

    def __init__(self):
        from std_msgs.msg import Float64MultiArray

        self._type = Float64MultiArray
        self._fixed: FixedLayout | None = None
        self._kind = ''
        self._segments: list[tuple[str, tuple[int, ...], int, int]] = []

    def decode(self, data: bytes) -> tuple[str, dict[str, np.ndarray]]:
        """Return ``(kind, fields)`` as :func:`unpack_record` does; MessageError if malformed."""
        fixed = self._fixed
        if fixed is not None and fixed._matches(data):
            flat = np.frombuffer(
                data, '<f8', fixed.n_values, fixed.size - 8 * fixed.n_values
            ).copy()
            return self._kind, {
                name: flat[lo : lo + n].reshape(shape) for name, shape, lo, n in self._segments
            }
        msg = decode(data, self._type)
        kind, fields = unpack_record(msg)
        segments, lo = [], 0
        for name, value in fields.items():
            segments.append((name, value.shape, lo, value.size))
            lo += value.size
        self._fixed, self._kind, self._segments = FixedLayout(msg, lo, False, None), kind, segments
        return kind, fields


class RecordEncoder:
    """Serializer of :func:`pack_record` messages whose layout repeats.

    The first record of a layout is packed the checked way (:func:`pack_record`) and becomes
    the template; every record of that layout is the template's constant bytes followed by the
    numbers.  The bytes deserialize to what :func:`pack_record` gives (alignment padding is
    zero, so equal records give equal bytes).
    """

    def __init__(self):
        self._key: tuple | None = None
        self._prefix = b''

    def encode(self, kind: str, fields: dict) -> bytes:
        """Return ``serialize_message(pack_record(kind, fields))``, cheaply for a known layout."""
        arrays = [np.asarray(v, dtype=np.float64) for v in fields.values()]
        prefix = self.prefix(kind, fields, arrays)
        values = np.concatenate([a.reshape(-1) for a in arrays]) if arrays else np.empty(0)
        return prefix + values.astype('<f8', copy=False).tobytes()

    def prefix(self, kind: str, fields: dict, arrays: list | None = None) -> bytes:
        """Return the constant bytes of the layout of ``fields``: a record is them + its numbers.

        The numbers are the fields' float64 values (little-endian), in order.
        """
        if arrays is None:
            arrays = [np.asarray(v, dtype=np.float64) for v in fields.values()]
        key = (kind, tuple(fields), tuple(a.shape for a in arrays))
        if key != self._key:
            msg = pack_record(kind, fields)  # checks the kind, the names and the size
            self._key, self._prefix = (
                key,
                FixedLayout(msg, len(msg.data), False, None)._write_const[0],
            )
        return self._prefix


class DoneDecoder:
    """Codec of ``rollout/done`` reports (:func:`make_done_msg`) of D = ``n_dof``.

    A complete rollout of ``steps`` steps always has the same layout, so its numbers are read
    straight from the bytes; a report of another length (an aborted rollout) or layout takes
    the checked path, :func:`parse_done`.
    """

    def __init__(self, steps: int, n_dof: int = 2):
        from std_msgs.msg import Float64MultiArray

        D = check_n_dof(n_dof)
        self._type, self.steps, self.n_dof = Float64MultiArray, steps, D
        row = done_row_size(D)
        template = make_done_msg(0, 0, (0.0,) * (2 * D), np.zeros((steps, row)))
        self._fixed = f = FixedLayout(template, done_head(D) + row * steps, False, None)
        self._values_at = f.size - 8 * f.n_values  # where the head's numbers begin
        self._head = struct.Struct('<3d').unpack_from  # rollout_id, status, steps
        self._shape = (steps, row)

    def encode(self, rollout_id: int, status: int, final, rows) -> bytes:
        """Return ``serialize_message(make_done_msg(rollout_id, status, final, rows))``.

        A report of ``steps`` rows (a float64 array, or a flat list of numbers as the simulator
        collects them) is the template's constant bytes (padding zero) followed by the numbers;
        any other takes the reference path, which checks it.
        """
        D = self.n_dof
        n = self.steps * done_row_size(D)
        if type(rows) is list and len(rows) == n:
            body = array.array('d', rows).tobytes()  # the reference's conversion of each number
        elif type(rows) is np.ndarray and rows.dtype == np.float64 and rows.size == n:
            body = rows.astype('<f8', copy=False).tobytes()
        else:
            body = None
        if body is None or len(final) != 2 * D or sys.byteorder != 'little':
            return encode(make_done_msg(rollout_id, status, final, rows))
        head = [float(rollout_id), float(status), float(self.steps), *(float(c) for c in final)]
        return self._fixed._write_const[0] + np.array(head, '<f8').tobytes() + body

    def decode(self, data: bytes) -> tuple[int, int, np.ndarray, np.ndarray]:
        """Return ``(rollout_id, status, final, rows)``; raise MessageError if malformed."""
        f, at = self._fixed, self._values_at
        if not f._matches(data):
            return parse_done(decode(data, self._type), self.n_dof)
        rid, status, n = self._head(data, at)
        if not (rid.is_integer() and status.is_integer() and n == self.steps):
            return done_from_values(
                np.frombuffer(data, _F8, f.n_values, at), self.steps, self.n_dof
            )
        # final state and rows: views of one copy of the numbers after the head
        values = np.frombuffer(data, _F8, f.n_values - 3, at + 24).copy()
        D2 = 2 * self.n_dof
        return int(rid), int(status), values[:D2], values[D2:].reshape(self._shape)
