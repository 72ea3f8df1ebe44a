"""Message objects of the graph's fixed-layout topics, for :math:`D` = 1, 2 or 3.

``make_*`` build a preallocated message, ``fill_*`` write one in place (allocation-light, for
the per-step path; they take D from the arrays they are given) and ``parse_*`` check one and
return numpy arrays, raising :class:`~msg_helpers.conversions.MessageError` for anything but
the layout :mod:`msg_helpers.codec` documents.  Parsers that cannot see D in the message take
``n_dof`` (default 2).

``fill_state`` stores into the message's existing ``array.array`` with one slice assignment
instead of assigning ``msg.data``: with rclpy's default ``ROS_PYTHON_CHECK_FIELDS`` unset, the
``data`` setter copies even an ``array.array``.

Float and time fields of geometry/builtin messages are coerced with ``float()``/``int()``:
rclpy's C converter reads them with ``PyFloat_AS_DOUBLE``/``PyLong_As*``, which misread Python
ints and numpy integers.  Finiteness of the payload numbers is left to the validator
(:mod:`cpi2_ros.core.validation`); ids, counts and the components a D leaves unused are
checked here.

The module is over 500 lines because it keeps each topic's make/fill/parse triple, with its
numpydoc docstrings, next to the others that share the helpers above them.
"""

from __future__ import annotations

import array
import math

import numpy as np

from geometry_msgs.msg import AccelStamped, PointStamped
from std_msgs.msg import Float64MultiArray, MultiArrayDimension

from cpi2_ros.graph.protocol import NS as _NS

from .conversions import MessageError, array_to_multiarray, checked_ns, multiarray_to_array
from .layouts import (
    AXES,
    FRAME_ID,
    STIFFNESS_LABELS,
    check_n_dof,
    dof_of_length,
    done_head,
    done_row_label,
    done_row_size,
    state_label,
    state_size,
)

__all__ = [
    'done_dof',
    'done_from_values',
    'fill_command',
    'fill_point',
    'fill_state',
    'fill_stiffness',
    'make_command_msg',
    'make_done_msg',
    'make_point_msg',
    'make_state_msg',
    'make_stiffness_msg',
    'parse_command',
    'parse_done',
    'parse_point',
    'parse_state',
    'parse_stiffness',
    'state_dof',
]

_ndarray = np.ndarray


def _as_list(a) -> list:
    # tolist() turns numpy elements into floats in one C call
    return a.tolist() if type(a) is _ndarray else list(a)


def _is_integer(value: float) -> bool:
    return math.isfinite(value) and value == int(value)


# ----------------------------------------------------------------- state


def make_state_msg(n_dof: int = 2) -> Float64MultiArray:
    """Return a preallocated ``state`` message (layout set, data zeros).

    Parameters
    ----------
    n_dof : int, optional
        :math:`D`.

    Returns
    -------
    std_msgs.msg.Float64MultiArray
        One dim ``(state_label(D), 3 + 2D, 3 + 2D)`` and ``3 + 2D`` zeros.
    """
    size = state_size(n_dof)
    msg = Float64MultiArray()
    msg.layout.dim = [MultiArrayDimension(label=state_label(n_dof), size=size, stride=size)]
    msg.layout.data_offset = 0
    msg.data = array.array('d', bytes(8 * size))
    return msg


def fill_state(
    msg: Float64MultiArray, rollout_id: int, step: int, t: float, x, v
) -> Float64MultiArray:
    """Fill a ``state`` message in place and return it.

    Parameters
    ----------
    msg : std_msgs.msg.Float64MultiArray
        A message from :func:`make_state_msg` (relaid out if it was made for another D).
    rollout_id, step : int
        Stored as float64 (exact up to 2**53).
    t : float
        Simulated time in seconds.
    x, v : array_like of length D
        Position and velocity (numpy arrays, lists or tuples).

    Returns
    -------
    std_msgs.msg.Float64MultiArray
        ``msg``.

    Raises
    ------
    ValueError
        If ``x`` and ``v`` differ in length or their length is not a supported D.
    """
    values = [rollout_id, step, t, *_as_list(x), *_as_list(v)]
    n = len(values)
    d = msg.data
    if n != len(d) or not isinstance(d, array.array) or len(x) != len(v):
        D = len(x)
        if len(v) != D:
            raise ValueError(f'state x and v must have the same length, got {D} and {len(v)}')
        fresh = make_state_msg(check_n_dof(D))
        msg.layout = fresh.layout
        msg.data = fresh.data
        d = msg.data  # the setter stores a copy: write into that one
    d[:] = array.array('d', values)
    return msg


def parse_state(msg, n_dof: int = 2) -> tuple[int, int, float, np.ndarray, np.ndarray]:
    """Parse a ``state`` message.

    Parameters
    ----------
    msg : std_msgs.msg.Float64MultiArray
        The message.
    n_dof : int, optional
        :math:`D` the message must carry.

    Returns
    -------
    rollout_id : int
    step : int
    t : float
    x : numpy.ndarray, shape (D,)
    v : numpy.ndarray, shape (D,)

    Raises
    ------
    MessageError
        If the layout is not one dim ``(state_label(D), 3 + 2D, 3 + 2D)`` with
        ``data_offset`` 0, data does not hold ``3 + 2D`` numbers, or rollout_id or step is
        not an integer.
    """
    D = check_n_dof(n_dof)
    size, label = state_size(D), state_label(D)
    try:
        layout = msg.layout
        dims = layout.dim
        d = msg.data
        if len(dims) != 1:
            raise MessageError(f'state must have exactly one dim, got {len(dims)}')
        d0 = dims[0]
        if d0.label != label or d0.size != size or d0.stride != size:
            raise MessageError(
                f'state dim for D = {D} must be ({label!r}, {size}, {size}), got '
                f'({d0.label!r}, {d0.size!r}, {d0.stride!r})'
            )
        if layout.data_offset != 0:
            raise MessageError(f'state data_offset must be 0, got {layout.data_offset!r}')
        if len(d) != size:
            raise MessageError(f'state data must have {size} elements, got {len(d)}')
        a = np.array(d, dtype=np.float64)
        r, s, t = a[:3].tolist()
        if not (_is_integer(r) and _is_integer(s)):
            raise MessageError(f'state rollout_id and step must be integers, got {r!r}, {s!r}')
        return int(r), int(s), t, a[3 : 3 + D], a[3 + D :]
    except MessageError:
        raise
    except Exception as exc:  # noqa: BLE001 - garbage in must give MessageError
        raise MessageError(f'malformed state message: {type(exc).__name__}: {exc}') from None


def _dof_from(get, per: int, what: str) -> int:
    try:
        n = get()
        if not isinstance(n, int):
            raise TypeError(f'{n!r} is not an int')
        return dof_of_length(n, per, 3, what)
    except ValueError as exc:
        raise MessageError(str(exc)) from None
    except Exception as exc:  # noqa: BLE001 - garbage in must give MessageError
        raise MessageError(f'malformed {what}: {type(exc).__name__}: {exc}') from None


def state_dof(msg) -> int:
    """Return the D a ``state`` message is laid out for (its size, 3 + 2D); parse it with it.

    Raises
    ------
    MessageError
        If the message has no single dim of a supported size.
    """
    return _dof_from(lambda: msg.layout.dim[0].size, 2, 'state dim size')


# ------------------------------------------------- command and desired (3-vectors)


def _fill_vector(vec, values) -> None:
    """Write D numbers into a geometry_msgs vector's x, y, z, the unused ones 0."""
    comps = [float(c) for c in _as_list(values)]
    n = len(comps)
    if n not in (1, 2, 3):
        check_n_dof(n)
    comps += [0.0] * (3 - n)
    # float(): the C converter reads these with PyFloat_AS_DOUBLE, wrong for ints
    vec.x, vec.y, vec.z = comps


def _parse_vector(vec, D: int, what: str) -> np.ndarray:
    comps = (vec.x, vec.y, vec.z)
    unused = comps[D:]
    if any(c != 0.0 for c in unused):
        names = ', '.join(f'{what}.{a}' for a in AXES[D:])
        raise MessageError(f'{names} must be 0 for D = {D}, got {list(unused)}')
    return np.array(comps[:D], dtype=np.float64)


def _fill_stamped(msg, stamp_ns: int, vec, values):
    """Stamp a message and write ``values`` into its vector ``vec``; return it."""
    t = msg.header.stamp
    t.sec, t.nanosec = divmod(int(stamp_ns), _NS)
    _fill_vector(vec, values)
    return msg


def _parse_stamped(msg, n_dof: int, vector: str, kind: str) -> tuple[int, np.ndarray]:
    """Return ``(stamp_ns, the first D of the vector at attribute path vector)`` of a message."""
    D = check_n_dof(n_dof)
    try:
        stamp = msg.header.stamp
        obj = msg
        for attr in vector.split('.'):
            obj = getattr(obj, attr)
        v = _parse_vector(obj, D, vector)
    except MessageError:
        raise
    except (AttributeError, TypeError, ValueError) as exc:
        raise MessageError(f'malformed {kind} message: {exc}') from None
    return checked_ns(stamp.sec, stamp.nanosec, f'{kind} header.stamp'), v


def make_command_msg() -> AccelStamped:
    """Return a new ``command`` message (geometry_msgs/AccelStamped, frame "world")."""
    msg = AccelStamped()
    msg.header.frame_id = FRAME_ID
    return msg


def fill_command(msg: AccelStamped, stamp_ns: int, a) -> AccelStamped:
    """Fill a ``command`` message in place and return it.

    Parameters
    ----------
    msg : geometry_msgs.msg.AccelStamped
        A message from :func:`make_command_msg`.
    stamp_ns : int
        Sim time of the state this command answers.
    a : array_like of length D
        Desired acceleration; goes to ``accel.linear`` x, y, z in order, the components D
        leaves unused set to 0 (``accel.angular`` is left at zero).

    Returns
    -------
    geometry_msgs.msg.AccelStamped
        ``msg``.
    """
    return _fill_stamped(msg, stamp_ns, msg.accel.linear, a)


def parse_command(msg, n_dof: int = 2) -> tuple[int, np.ndarray]:
    """Parse a ``command`` message.

    Returns
    -------
    stamp_ns : int
        ``header.stamp`` in nanoseconds.
    a : numpy.ndarray, shape (D,)
        The first D of ``accel.linear.x/y/z``.  ``accel.angular`` and the frame id are
        ignored; finiteness is not checked.

    Raises
    ------
    MessageError
        If the message is not an AccelStamped-like object with a valid stamp, or a component
        of ``accel.linear`` beyond the first D is not 0.
    """
    return _parse_stamped(msg, n_dof, 'accel.linear', 'command')


def make_point_msg() -> PointStamped:
    """Return a new ``desired`` message (geometry_msgs/PointStamped, frame "world")."""
    msg = PointStamped()
    msg.header.frame_id = FRAME_ID
    return msg


def fill_point(msg: PointStamped, stamp_ns: int, p) -> PointStamped:
    """Fill a ``desired`` message (:func:`make_point_msg`) at sim time ``stamp_ns``; return it.

    The desired position ``p`` (D numbers) goes to ``point`` x, y, z in order, the unused
    components 0, as :func:`fill_command` writes ``accel.linear``.
    """
    return _fill_stamped(msg, stamp_ns, msg.point, p)


def parse_point(msg, n_dof: int = 2) -> tuple[int, np.ndarray]:
    """Parse a ``desired`` message into (stamp_ns, array of shape (D,)).

    Raises
    ------
    MessageError
        If the message is not a PointStamped-like object with a valid stamp, or a component
        of ``point`` beyond the first D is not 0.
    """
    return _parse_stamped(msg, n_dof, 'point', 'point')


# ------------------------------------------------------------- stiffness


def make_stiffness_msg(n_dof: int = 2) -> Float64MultiArray:
    """Return a preallocated D x D ``stiffness`` message (zeros, labels rows/cols)."""
    D = check_n_dof(n_dof)
    return array_to_multiarray(np.zeros((D, D)), STIFFNESS_LABELS)


def fill_stiffness(msg: Float64MultiArray, K) -> Float64MultiArray:
    """Fill a ``stiffness`` message with a D x D matrix in place and return it.

    Parameters
    ----------
    msg : std_msgs.msg.Float64MultiArray
        A message from :func:`make_stiffness_msg` (relaid out if made for another D).
    K : array_like, shape (D, D)
        Stiffness matrix :math:`K_t`, stored row-major.

    Returns
    -------
    std_msgs.msg.Float64MultiArray
        ``msg``.

    Raises
    ------
    ValueError
        If ``K`` is not square of a supported D.
    """
    rows = _as_list(K)
    D = len(rows)
    flat = [c for r in rows for c in r]
    if len(flat) != D * D or any(len(r) != D for r in rows):
        raise ValueError(f'stiffness must be a square D x D matrix, got rows of {rows!r}')
    d = msg.data
    if len(d) != D * D or not isinstance(d, array.array):
        check_n_dof(D)
        return array_to_multiarray(
            np.reshape(np.asarray(flat, float), (D, D)), STIFFNESS_LABELS, msg
        )
    d[:] = array.array('d', flat)
    return msg


def parse_stiffness(msg, n_dof: int = 2) -> np.ndarray:
    """Parse a ``stiffness`` message into a (D, D) array.

    Raises
    ------
    MessageError
        If the layout is not D x D row-major labelled ``("rows", "cols")``.
    """
    D = check_n_dof(n_dof)
    return multiarray_to_array(msg, (D, D), STIFFNESS_LABELS)


# ------------------------------------------------------------ rollout/done


def make_done_msg(rollout_id: int, status: int, final, rows) -> Float64MultiArray:
    """Return a ``rollout/done`` message: the rollout's outcome and its whole trajectory.

    Parameters
    ----------
    rollout_id, status : int
        The rollout and how it ended (0: ok).
    final : array_like of length 2D
        The state after the last step, ``(x, v)``; D is taken from its length.
    rows : array_like, shape (steps, 1 + 3D) or flat of length (1 + 3D) * steps
        One row per step taken, :func:`~msg_helpers.layouts.done_row_label`: the state at
        step i (sim time in seconds, position, velocity) and the command applied at it.

    Returns
    -------
    std_msgs.msg.Float64MultiArray
        ``data_offset = 3 + 2D``: a head ``[rollout_id, status, steps, x, v]`` before the
        ``(steps, 1 + 3D)`` row-major array, whose dims are ``("step", steps, (1 + 3D) *
        steps)`` and ``(done_row_label(D), 1 + 3D, 1 + 3D)``.

    Raises
    ------
    ValueError
        If ``final`` does not hold 2D numbers of a supported D or ``rows`` not a multiple of
        1 + 3D.
    """
    head = [float(rollout_id), float(status), 0.0, *(float(f) for f in _as_list(final))]
    D = dof_of_length(len(head), 2, 3, 'final (x, v) with the 3 ids')
    row, n_head = done_row_size(D), done_head(D)
    flat = rows.ravel().tolist() if type(rows) is _ndarray else list(rows)
    if len(flat) % row:
        raise ValueError(
            f'rows must hold a multiple of {row} numbers for D = {D}, got {len(flat)}'
        )
    steps = len(flat) // row
    head[2] = float(steps)
    msg = Float64MultiArray()
    msg.layout.dim = [
        MultiArrayDimension(label='step', size=steps, stride=steps * row),
        MultiArrayDimension(label=done_row_label(D), size=row, stride=row),
    ]
    msg.layout.data_offset = n_head
    msg.data = array.array('d', head + flat)
    return msg


def parse_done(msg, n_dof: int = 2) -> tuple[int, int, np.ndarray, np.ndarray]:
    """Parse a ``rollout/done`` message from :func:`make_done_msg`.

    Returns
    -------
    rollout_id, status : int
    final : numpy.ndarray, shape (2D,)
    rows : numpy.ndarray, shape (steps, 1 + 3D)

    Raises
    ------
    MessageError
        If the layout is not the one :func:`make_done_msg` writes for D, the counts disagree,
        or the ids are not integers.  Finiteness of the rows is left to the caller.
    """
    D = check_n_dof(n_dof)
    n_head, row, label = done_head(D), done_row_size(D), done_row_label(D)
    try:
        dims, off, d = msg.layout.dim, msg.layout.data_offset, msg.data
        if len(dims) != 2 or off != n_head:
            raise MessageError(
                f'rollout/done for D = {D} must have 2 dims and data_offset {n_head}, got '
                f'{len(dims)} and {off!r}'
            )
        d0, d1 = dims
        steps = d0.size
        if (
            d0.label != 'step'
            or d0.stride != steps * row
            or (d1.label, d1.size, d1.stride) != (label, row, row)
        ):
            raise MessageError(
                f'rollout/done dims for D = {D} must be ("step", n, {row}n) and ({label!r}, '
                f'{row}, {row}), got ({d0.label!r}, {d0.size!r}, {d0.stride!r}) and '
                f'({d1.label!r}, {d1.size!r}, {d1.stride!r})'
            )
        if len(d) != n_head + steps * row:
            raise MessageError(
                f'rollout/done with {steps} steps must hold {n_head + steps * row} numbers, '
                f'got {len(d)}'
            )
        a = (
            np.frombuffer(d, np.float64)
            if isinstance(d, array.array)
            else np.asarray(d, np.float64)
        )
    except MessageError:
        raise
    except Exception as exc:  # noqa: BLE001 - garbage in must give MessageError
        raise MessageError(f'malformed rollout/done: {type(exc).__name__}: {exc}') from None
    return done_from_values(a, steps, D)


def done_dof(msg) -> int:
    """Return the D a ``rollout/done`` message is laid out for (its data_offset, 3 + 2D).

    Raises
    ------
    MessageError
        If the data_offset is not that of a supported D.
    """
    return _dof_from(lambda: msg.layout.data_offset, 2, 'rollout/done data_offset')


def done_from_values(
    a: np.ndarray, steps: int, n_dof: int = 2
) -> tuple[int, int, np.ndarray, np.ndarray]:
    """:func:`parse_done`'s result from the message's ``data`` (checked against ``steps``)."""
    n_head, row = done_head(n_dof), done_row_size(n_dof)
    r, s, n = a[:3].tolist()
    if not (_is_integer(r) and _is_integer(s) and n == steps):
        raise MessageError(
            f'rollout/done head [rollout_id, status, steps] must be integers matching the dims, '
            f'got {a[:3].tolist()}'
        )
    return int(r), int(s), a[3:n_head].copy(), a[n_head:].reshape(steps, row).copy()
