"""Per-step messages of a checked rollout, rebuilt from its report for the epoch bags.

A worker's ``rollout/done`` report carries every step's state and command; the learner checks
it against the policy's schedules (``K_t``, ``x_d``) and the plant.  From that checked rollout
this module rebuilds, byte for byte, the ``state``, ``command``, ``stiffness`` and ``desired``
messages the worker published, so that an epoch bag replays step by step (``ros2 bag play``,
Foxglove, PlotJuggler) without the learner subscribing to the per-step topics.

Each message type has a constant serialized layout for a given D, so a rollout's N messages
are one ``(N, L)`` byte array: the template's bytes in every row and each step's numbers
written into their columns at once (:func:`step_rows`; :func:`step_messages` gives the rows
as bytes).  :class:`SlotTemplate` finds those columns by serializing
a template whose slots hold distinct sentinels; :func:`step_messages` is checked against
``rclpy.serialization.serialize_message`` message by message in the tests (the alignment
padding, which CDR readers skip, is zero here).
"""

from __future__ import annotations

import numpy as np
from rclpy.serialization import serialize_message

from msg_helpers.raw import cdr_padding
from msg_helpers import (
    fill_command,
    fill_point,
    fill_state,
    fill_stiffness,
    make_command_msg,
    make_point_msg,
    make_state_msg,
    make_stiffness_msg,
)

NS = 1_000_000_000
STEP_KEYS = ("state", "command", "stiffness", "desired")


class SlotTemplate:
    """One message type's serialized bytes with the columns of its variable fields.

    Parameters
    ----------
    fill : callable
        ``fill(stamp_ns, values) -> message``: the message of one step.
    n_values : int
        Number of float64 values per message.
    stamped : bool
        Whether the message carries a ``builtin_interfaces/Time`` stamp.
    """

    def __init__(self, fill, n_values: int, stamped: bool):
        # Sentinels no real field holds: distinct doubles and an odd sec/nanosec pair.
        marks = 1.0 + np.arange(n_values) * 2.0**-40 + np.pi * 1e-3
        sec, nsec = 0x5A3C_E1F7, 0x3B9A_C9F1 - 1_000_000_000 // 7
        msg = fill(sec * NS + nsec if stamped else 0, marks.tolist())
        data = bytes(serialize_message(msg))
        # CDR alignment padding is whatever the serializer's buffer held: zeros here.
        self.template = np.frombuffer(data, np.uint8).copy()
        self.template[cdr_padding(msg)[1]] = 0
        self.columns = [self._find(data, np.float64(m).tobytes()) for m in marks]
        self.stamp = (
            (
                self._find(data, np.int32(sec).tobytes()),
                self._find(data, np.uint32(nsec).tobytes()),
            )
            if stamped
            else None
        )
        # the variable fields as a structured view of one message's bytes: each value its own
        # (a column of N rows is written at once, however the values lie in the message)
        names = [f"v{i}" for i in range(n_values)]
        formats, offsets = ["<f8"] * n_values, list(self.columns)
        if self.stamp is not None:
            names, formats = names + ["sec", "nsec"], formats + ["<i4", "<u4"]
            offsets += self.stamp
        self.fields = np.dtype(
            {"names": names, "formats": formats, "offsets": offsets, "itemsize": len(data)}
        )

    @staticmethod
    def _find(data: bytes, pattern: bytes) -> int:
        at = data.find(pattern)
        if at < 0 or data.find(pattern, at + 1) >= 0:
            raise ValueError("a template slot is not unique in its serialized message")
        return at

    def many(self, values: np.ndarray, stamps_ns: np.ndarray | None = None) -> list[bytes]:
        """Serialize the messages of ``values`` (N, n_values) and ``stamps_ns`` (N,)."""
        return [r.tobytes() for r in self.rows(values, stamps_ns)]

    def rows(self, values: np.ndarray, stamps_ns: np.ndarray | None = None) -> np.ndarray:
        """Return the messages of :meth:`many` as the rows of one (N, L) uint8 array."""
        out = np.empty((values.shape[0], len(self.template)), np.uint8)
        self.write_into(out, values, stamps_ns)
        return out

    def write_into(self, out: np.ndarray, values: np.ndarray, stamps_ns=None) -> None:
        """Write the messages of :meth:`rows` into ``out`` (N, L), a view of a larger buffer."""
        out[:] = self.template
        self.write_values(out, (values,), stamps_ns)

    def write_values(self, out: np.ndarray, parts: tuple, stamps_ns=None) -> None:
        """Write the values and stamps of :meth:`rows` into ``out``, which holds the template.

        ``parts`` are the values' columns, one after the other: numbers (the same in every
        row), (N,) or (N, k) arrays.  ``out`` (N, L) may be a view of a larger buffer whose
        rows are L bytes apart or more.
        """
        rec, at = out.view(self.fields)[:, 0], 0
        for part in parts:
            if np.ndim(part) < 2:
                rec[f"v{at}"] = part
                at += 1
                continue
            for j in range(part.shape[1]):
                rec[f"v{at + j}"] = part[:, j]
            at += part.shape[1]
        if self.stamp is not None:
            rec["sec"], rec["nsec"] = np.divmod(np.asarray(stamps_ns, np.int64), NS)


def _column(part, n: int):
    """Return a column part for ``n`` rows: a number repeated, an array as it is."""
    return np.broadcast_to(part, (n,)) if np.ndim(part) == 0 else part


class TemplateRows:
    """One key's messages of :func:`step_rows`, written where they are needed.

    ``values`` is the (N, n_values) array, or a tuple of its columns' parts (a number for
    every row, (N,) or (N, k) arrays), put together only when the messages are written.
    ``shape`` is that of the (N, L) array; :meth:`write_into` writes them into a view,
    ``np.asarray`` gives them as an array, and :meth:`stack` takes rows of several at once.
    """

    __slots__ = ("template", "parts", "stamps_ns", "shape")

    def __init__(self, template: SlotTemplate, values, stamps_ns=None, n: int | None = None):
        self.template, self.stamps_ns = template, stamps_ns
        self.parts = values if isinstance(values, tuple) else (values,)
        n = len(values) if n is None else n
        self.shape = (n, len(template.template))

    @property
    def values(self) -> np.ndarray:
        """The (N, n_values) values."""
        n, parts = self.shape[0], self.parts
        if len(parts) == 1 and np.ndim(parts[0]) == 2:
            return parts[0]
        return np.column_stack([_column(p, n) for p in parts])

    def write_into(self, out: np.ndarray) -> None:
        """Write the messages into ``out`` (N, L)."""
        self.template.write_into(out, self.values, self.stamps_ns)

    @property
    def row_template(self) -> np.ndarray:
        """Every message's bytes but for the values and stamps: (L,) uint8."""
        return self.template.template

    def write_values(self, out: np.ndarray) -> None:
        """Write the messages into ``out`` (N, L), which holds :attr:`row_template` already."""
        self.template.write_values(out, self.parts, self.stamps_ns)

    def __array__(self, dtype=None, copy=None) -> np.ndarray:
        return self.template.rows(self.values, self.stamps_ns)

    @staticmethod
    def stack(sources: list[TemplateRows], index: np.ndarray) -> TemplateRows:
        """Return rows ``index`` of the sources' rows one after the other (one template)."""
        ns, cols = [s.shape[0] for s in sources], []
        # np.take: a fancy index of rows costs several times more
        for parts in zip(*(s.parts for s in sources)):
            if all(np.ndim(p) == 0 for p in parts):
                cols.append(np.repeat(np.array(parts, np.float64), ns).take(index))
            else:
                col = np.concatenate([_column(p, n) for p, n in zip(parts, ns)])
                cols.append(col.take(index, axis=0))
        stamps = None
        if sources[0].stamps_ns is not None:
            stamps = np.concatenate([s.stamps_ns for s in sources]).take(index)
        return TemplateRows(sources[0].template, tuple(cols), stamps, len(index))


def _templates(n_dof: int) -> dict[str, SlotTemplate]:
    D = n_dof
    state, command, stiffness, point = (
        make_state_msg(n_dof),
        make_command_msg(),
        make_stiffness_msg(n_dof),
        make_point_msg(),
    )
    return {
        "state": SlotTemplate(
            lambda _t, v: fill_state(state, v[0], v[1], v[2], v[3 : 3 + D], v[3 + D :]),
            3 + 2 * D,
            False,
        ),
        "command": SlotTemplate(lambda t, v: fill_command(command, t, v), D, True),
        "stiffness": SlotTemplate(
            lambda _t, v: fill_stiffness(stiffness, np.reshape(v, (D, D))), D * D, False
        ),
        "desired": SlotTemplate(lambda t, v: fill_point(point, t, v), D, True),
    }


_CACHE: dict[int, dict[str, SlotTemplate]] = {}


def step_messages(
    rollout_id: int,
    t: np.ndarray,
    t_ns: np.ndarray,
    x: np.ndarray,
    v: np.ndarray,
    a: np.ndarray,
    K: np.ndarray,
    x_ref: np.ndarray,
    keys=STEP_KEYS,
) -> dict[str, list[bytes]]:
    """Rebuild each step's messages of one checked rollout, as its worker serialized them.

    Parameters
    ----------
    rollout_id : int
        The rollout's id (the state's first value).
    t : ndarray, shape (N,)
        Sim time of each step's state in seconds, as the state and the report carry it.
    t_ns : ndarray, shape (N,)
        The same times in nanoseconds: the commands' and desired positions' stamps.
    x, v : ndarray, shape (N, D) or (N + 1, D)
        Positions and velocities of the states the commands answer (a final row is ignored).
    a : ndarray, shape (N, D)
        The commands: ``a_t = K_t (x_d,t - x_t) - kappa^V xdot_t``.
    K : ndarray, shape (N, D, D)
        The stiffness ``K_t`` each command used.
    x_ref : ndarray, shape (N, D)
        The desired position ``x_d,t`` each command used.
    keys : iterable of str
        Which of ``state``, ``command``, ``stiffness``, ``desired`` to build.

    Returns
    -------
    dict of str to list of bytes
        For each key, N serialized messages in step order.
    """
    rows = step_rows(rollout_id, t, t_ns, x, v, a, K, x_ref, keys)
    return {key: [r.tobytes() for r in r_k] for key, r_k in rows.items()}


def step_rows(
    rollout_id, t, t_ns, x, v, a, K, x_ref, keys=STEP_KEYS, lazy: bool = False
) -> dict[str, np.ndarray]:
    """Return :func:`step_messages` as one (N, L) uint8 array per key: message i is row i.

    With ``lazy``, as :class:`TemplateRows` that write them where they are wanted; they hold
    the arrays given (views, not copies) until then.
    """
    t_ns = np.asarray(t_ns, np.int64)
    N, D = a.shape
    tpl = _CACHE.get(D) or _CACHE.setdefault(D, _templates(D))
    out = {}
    for key in keys:
        if key == "state":
            vals = (float(rollout_id), np.arange(N, dtype=np.float64), t, x[:N], v[:N])
            rows = TemplateRows(tpl[key], vals, n=N)
        elif key == "command":
            rows = TemplateRows(tpl[key], a, t_ns)
        elif key == "stiffness":
            rows = TemplateRows(tpl[key], K.reshape(N, D * D))
        elif key == "desired":
            rows = TemplateRows(tpl[key], x_ref, t_ns)
        else:
            raise ValueError(f"unknown per-step key {key!r}; expected one of {STEP_KEYS}")
        out[key] = rows if lazy else np.asarray(rows)
    return out


def message_rows(msgs, n: int) -> np.ndarray | None:
    """Return ``n`` serialized messages as an (n, L) uint8 array; None if their sizes differ.

    An array (or :class:`TemplateRows`) is returned as it is.
    """
    if isinstance(msgs, (np.ndarray, TemplateRows)):
        return msgs
    if len(msgs) != n or len({len(m) for m in msgs}) != 1:
        return None
    return np.frombuffer(b"".join(msgs), np.uint8).reshape(n, -1)
