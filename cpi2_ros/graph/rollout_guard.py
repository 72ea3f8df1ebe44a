"""Plain-Python guards of the rollout protocol.

Which ``rollout/start`` and policy a worker obeys, and how long the learner waits for a rollout.
No ROS imports: the nodes call these.

**Check values.**  A start is the record ``[rollout_id, n_steps, t_floor_ns, token, queue,
check]``; ``check`` is a 64-bit BLAKE2b MAC of the other five, keyed by the token.  A policy
record carries ``check``, a 48-bit one over every other field (name, shape and float64
bytes), so that it fits a float64 exactly.  A copy of a real message with any field changed
(token kept or not) fails its check; a changed ``check`` fails too.  This is protection against
corrupted, replayed and stray messages, not authentication: the token travels in clear, and
whoever reads it can compute checks (DDS security, SROS2, is the tool for that).

**Rollout ids that increase.**  A start may end (abort) or replace (queue) what a simulator
holds only with a rollout id above every id it holds: an unchanged copy of an earlier start
aborts nothing.  An idle simulator takes any start whose check holds (a restarted or resumed
learner counts ids from its checkpoint), and so does one whose rollout has stalled (its state
went unanswered and was sent again), for any id but the ones it holds: a start with a high id
whose rollout cannot run (no policy for it) must not wedge the worker.

**Stall timeout.**  :class:`StallTimeout` derives the learner's wait for a silent rollout from
the rollout durations it has measured in this run.
"""

from __future__ import annotations

import hashlib
import struct
from bisect import insort
from collections import deque
from functools import lru_cache
from typing import Mapping

import numpy as np

from ..core.validation import Bounds, ValidationError, validate_policy

START_FIELDS = 6  # rollout_id, n_steps, t_floor_ns, token, queue, check
_START = struct.Struct("<5Q")
_F8 = struct.Struct("<d")
POLICY_CHECK_BITS = 48  # an integer below 2**53 is exact in a float64


def _key(token: int) -> bytes:
    return int(token).to_bytes(8, "little")


@lru_cache(maxsize=256)
def _field_header(name: str, shape: tuple) -> bytes:
    return f"\0{name}:{shape}\0".encode()


@lru_cache(maxsize=64)
def _keyed(token: int):
    return hashlib.blake2b(digest_size=8, key=_key(token))


def start_check(token: int, rollout_id: int, n_steps: int, t_floor_ns: int, queue: int) -> int:
    """Return the check value of a start's five fields (``token`` is the key and a field)."""
    h = _keyed(int(token)).copy()
    h.update(_START.pack(rollout_id, n_steps, t_floor_ns, token, queue))
    return int.from_bytes(h.digest(), "little")


def start_record(
    token: int, rollout_id: int, n_steps: int, t_floor_ns: int, queue: int
) -> tuple[int, ...]:
    """Return the six numbers of a ``rollout/start`` the learner sends."""
    return (
        rollout_id,
        n_steps,
        t_floor_ns,
        token,
        queue,
        start_check(token, rollout_id, n_steps, t_floor_ns, queue),
    )


def policy_check(token: int, fields: Mapping[str, np.ndarray], kind: str = "") -> float:
    r"""Return the check value of a policy record's fields (all but ``check``) as a float64.

    The MAC of ``kind``, then per field in name order ``\0name:shape\0`` and its float64
    bytes: one update of their concatenation (the same digest as one update each).
    """
    parts = [kind.encode()]
    for name in sorted(fields):
        if name == "check":
            continue
        a = np.ascontiguousarray(fields[name], dtype="<f8")
        parts += (_field_header(name, a.shape), a.tobytes())
    h = _keyed(int(token)).copy()
    h.update(b"".join(parts))
    return float(int.from_bytes(h.digest(), "little") >> (64 - POLICY_CHECK_BITS))


def policy_check_holds(token: int, fields: Mapping[str, np.ndarray], kind: str = "") -> bool:
    """Whether ``fields["check"]`` is the check value of the other fields."""
    got = fields.get("check")
    return (
        got is not None
        and np.shape(got) == (1,)
        and float(got[0]) == policy_check(token, fields, kind)
    )


class PolicyRecords:
    r"""The numbers of a run's policy records, made for a batch of parameter rows at once.

    A record's fields are ``rollout_id``, the policy's structure (``structure_fields``), the
    parts of :math:`\theta` (``Policy.split``), ``token`` and ``check``.  Only the rollout id
    and so the check are unknown until a job is handed out: :meth:`prepare` splits the rows in
    one call and lays out, per row, the record's other numbers and the check's input either
    side of the id; :meth:`finish` puts the id in.  The numbers and the check are those of
    ``policy_fields`` and :func:`policy_check`, bit for bit.

    Parameters
    ----------
    policy : Policy
        The run's policy (its ``kind``, ``split`` and ``structure``).
    token : int
        The run's token (a field, and the check's key).
    structure : dict of str to ndarray
        The structure's fields, in record order.
    """

    def __init__(self, policy, token: int, structure: Mapping[str, np.ndarray]):
        self.policy, self.token, self.structure = policy, int(token), dict(structure)
        self.kind = policy.kind
        self.fields: dict[str, np.ndarray] | None = None  # a record's, for its layout

    def _layout(self, parts: Mapping[str, np.ndarray]) -> None:
        """Lay out the record of ``parts`` (one row's) and the input of its check."""
        fields = {"rollout_id": np.zeros(1), **self.structure}
        fields.update((k, np.asarray(v, "<f8")) for k, v in parts.items())
        fields.update(token=np.array([float(self.token)]), check=np.zeros(1))
        self.fields, offsets, lo = fields, {}, 0
        for name, a in fields.items():
            offsets[name], lo = (lo, a.size), lo + a.size
        self._offsets = offsets
        self._row = np.concatenate([np.asarray(a, "<f8").ravel() for a in fields.values()])
        mac, self._mac_columns, pos = [self.kind.encode()], [], len(self.kind.encode())
        for name in sorted(fields):
            if name == "check":
                continue
            a, (off, n) = fields[name], offsets[name]
            head = _field_header(name, a.shape)
            pos += len(head)
            mac += (head, a.astype("<f8").tobytes())
            if name in parts:  # the others are the same in every record
                self._mac_columns.append((pos, 8 * off, 8 * n))
            if name == "rollout_id":
                self._rid_at = pos
            pos += 8 * n
        self._mac = np.frombuffer(b"".join(mac), np.uint8)

    def prepare(self, thetas: np.ndarray) -> list[tuple]:
        """Return, per row of ``thetas``, what :meth:`finish` completes with a rollout id.

        That is the check's hash fed with its input up to the id, the input after it, and the
        record's numbers between the id and the check.
        """
        thetas = np.asarray(thetas, float)
        if not len(thetas):
            return []
        parts = self.policy.split(thetas)  # indexing and copies: each row as split alone gives
        known = self.fields or {}
        if any(k not in known or known[k].shape != v.shape[1:] for k, v in parts.items()):
            self._layout({k: v[0] for k, v in parts.items()})
        n = len(thetas)
        values = np.empty((n, len(self._row)), "<f8")
        values[:] = self._row
        for name, v in parts.items():
            lo, size = self._offsets[name]
            values[:, lo : lo + size] = v.reshape(n, size)
        raw = values.view(np.uint8)
        mac = np.empty((n, len(self._mac)), np.uint8)
        mac[:] = self._mac
        for pos, lo, size in self._mac_columns:
            mac[:, pos : pos + size] = raw[:, lo : lo + size]
        at, keyed, out = self._rid_at, _keyed(self.token), []
        for m, v in zip(mac, values):
            h = keyed.copy()
            h.update(m[:at])
            out.append((h, m[at + 8 :].tobytes(), v[1:-1].tobytes()))
        return out

    def finish(self, prepared: tuple, rollout_id: int) -> bytes:
        """Return the record's numbers (float64 bytes, in field order) for ``rollout_id``."""
        head, tail, middle = prepared
        rid = _F8.pack(float(rollout_id))
        h = head.copy()
        h.update(rid)
        h.update(tail)
        check = float(int.from_bytes(h.digest(), "little") >> (64 - POLICY_CHECK_BITS))
        return b"".join((rid, middle, _F8.pack(check)))


def admit_policy(
    token: int, kind: str, fields: Mapping[str, np.ndarray], bounds: Bounds, n_dof: int
) -> dict:
    """Check a decoded policy record as a worker does; return its validated fields.

    It must carry the run's ``token`` (any token when ``token`` is 0) and a check value that
    holds for its fields, which :func:`~cpi2_ros.core.validation.validate_policy` then checks
    against ``bounds`` (without ``token`` and ``check``).

    Raises
    ------
    ValidationError
        ``policy_token``, ``policy_check`` or the validator's category.
    """
    got = np.asarray(fields.get("token", np.zeros(1)), float)
    if (
        (token and got.tolist() != [float(token)])
        or got.shape != (1,)
        or not 0.0 <= got[0] <= 2.0**48
        or got[0] != int(got[0])
    ):
        raise ValidationError(
            "policy_token", "policy without this run's token (not from this run's learner)"
        )
    if not policy_check_holds(int(got[0]), fields, kind):
        raise ValidationError("policy_check", "policy whose check value does not match its fields")
    rest = {k: v for k, v in fields.items() if k not in ("token", "check")}
    return validate_policy(kind, rest, bounds, n_dof=n_dof)


class StartGate:
    """The simulator's test of a ``rollout/start``: its check value and its rollout id.

    Parameters
    ----------
    token : int
        The simulator's ``run_token``; 0 accepts any learner's token (the check still holds
        with the token the start carries).
    """

    def __init__(self, token: int):
        self.token = int(token)

    def judge(
        self, d: list[int], held: tuple[int, ...], stalled: bool = False
    ) -> tuple[str, str] | None:
        """None if start ``d`` (its numbers) may act, else ``(category, reason)``.

        ``held``: the rollout ids the simulator holds (running, queued); empty when idle.
        ``stalled``: the running rollout has made no progress for a resend period.
        """
        if len(d) != START_FIELDS or d[4] > 1:
            return "start_layout", (
                f"rollout/start needs [rollout_id, n_steps, t_floor_ns, token, queue 0/1, check], "
                f"got {list(d)[:8]}"
            )
        if self.token and d[3] != self.token:
            return (
                "start_token",
                "rollout/start without this run's token (not from this run's learner)",
            )
        if d[5] != start_check(d[3], d[0], d[1], d[2], d[4]):
            return (
                "start_check",
                f"rollout/start for rollout {d[0]} whose check value does not match its fields",
            )
        if held and (d[0] in held or (not stalled and d[0] <= max(held))):
            return (
                "start_stale",
                f"rollout/start for rollout {d[0]} is not newer than rollout {max(held)}",
            )
        return None


class StallTimeout:
    """How long the learner lets a rollout go without its report before it re-runs it.

    ``min(cap, max(floor, factor * median))`` of the durations of the last ``window``
    completed rollouts (from the moment the learner counts a rollout as running to its
    report), and ``cap`` until ``warmup`` of them are measured.  Each re-run of the same
    rollout doubles its allowance (up to ``cap``): a machine that suddenly slows down costs a
    few re-runs, never a run that makes no progress.

    Parameters
    ----------
    cap : float
        The upper bound [s] (the learner's ``rollout_timeout``).
    factor, floor : float
        The median's multiple and the lower bound [s].
    """

    def __init__(
        self,
        cap: float,
        factor: float = 20.0,
        floor: float = 0.5,
        window: int = 51,
        warmup: int = 3,
    ):
        self.cap, self.factor, self.floor, self.warmup = (
            float(cap),
            float(factor),
            float(floor),
            int(warmup),
        )
        self._recent: deque[float] = deque(maxlen=int(window))
        self._sorted: list[float] = []

    def observe(self, duration: float) -> None:
        """Return a completed rollout took ``duration`` seconds."""
        if len(self._recent) == self._recent.maxlen:
            self._sorted.remove(self._recent[0])
        self._recent.append(float(duration))
        insort(self._sorted, float(duration))

    @property
    def median(self) -> float | None:
        s = self._sorted
        if not s:
            return None
        m = len(s) // 2
        return s[m] if len(s) % 2 else 0.5 * (s[m - 1] + s[m])

    def limit(self, attempts: int = 1) -> float:
        """Return the allowance [s] of a rollout on its ``attempts``-th attempt."""
        if len(self._sorted) < self.warmup:
            return self.cap
        base = max(self.floor, self.factor * self.median)
        return min(self.cap, base * 2.0 ** max(int(attempts) - 1, 0))
