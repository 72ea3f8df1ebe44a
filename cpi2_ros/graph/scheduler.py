"""Which rollout runs on which worker, when: the learner's scheduling as a plain state machine.

:class:`RolloutScheduler` holds the rollouts still to run (a queue), what each worker runs
and what it has been handed to run next, the rollout ids, the sim-time floor sent with every
start and the stall timeout.  It reads no clock (times are passed in, in seconds) and sends
nothing: :meth:`RolloutScheduler.dispatch` returns the :class:`Send` actions the caller
publishes.  No ROS imports.

A worker's simulator starts a job at the latest of its own time and the floor sent; it is at
most at the floor when idle, and a queued job starts where the running one ends.  So a job
cannot reach past its start's bound plus ``(n_steps + 2) dt``: after a re-run the floor moves
beyond every stamp the aborted attempt could have reached (plus one second for messages still
in flight), and a restarted simulator never stamps two rollouts alike.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field
from typing import Any, Callable, Iterable

import numpy as np

from .protocol import NS
from .rollout_guard import StallTimeout


@dataclass(eq=False)
class Job:
    """One rollout to run: exploration rollout ``index`` of ``epoch``, or its evaluation (-1).

    The scheduler sets the attempt's fields (``rollout_id`` .. ``reach``); ``data`` is the
    caller's, for what it keeps per attempt (the messages sent, the report).
    """

    epoch: int
    index: int
    theta: np.ndarray
    rollout_id: int = -1
    worker: int | None = None
    started: float = 0.0
    attempts: int = 0
    reach: int = 0  # sim time [ns] the attempt cannot pass
    schedules: Any = None  # the policy's references, for the caller's checks
    core: Any = None  # the core's rollout of theta (ReportVerifier.expect), for the checks
    record: Any = None  # the caller's, kept across attempts (the policy record but its id)
    data: dict = field(default_factory=dict)


@dataclass(frozen=True)
class Send:
    """Send ``job``'s policy and start (rollout ``rollout_id``, floor ``t_floor``) to ``worker``.

    ``queued``: handed over while the worker runs another rollout, which it starts after that one.
    """

    worker: int
    job: Job
    queued: bool
    rollout_id: int
    t_floor: int


@dataclass(frozen=True)
class Stall:
    """A rollout that stayed silent for longer than ``limit`` seconds; its worker was abandoned."""

    worker: int
    job: Job
    limit: float
    median: float | None


@dataclass
class _Slot:
    job: Job | None = None
    queued: Job | None = None
    last_activity: float = 0.0


class RolloutScheduler:
    """Jobs of the epochs, their assignment to workers, queueing, re-runs and stall timeouts.

    Parameters
    ----------
    n_workers : int
        Number of workers (indices 0 .. n_workers - 1).
    n_steps : int
        Steps per rollout, N.
    dt_ns : int
        Control period [ns].
    rollout_timeout : float
        Upper bound of the stall timeout [s] (:class:`~cpi2_ros.graph.rollout_guard.StallTimeout`).
    pipeline : bool
        Hand a worker its next rollout while it runs one (not when per-step messages must be
        told apart by rollout).
    next_rollout_id, t_floor : int
        Where the ids and the sim-time floor [ns] start (a resumed run continues them).
    """

    def __init__(
        self,
        n_workers: int,
        n_steps: int,
        dt_ns: int,
        rollout_timeout: float,
        pipeline: bool = True,
        next_rollout_id: int = 1,
        t_floor: int = 0,
    ):
        self.n_steps, self.dt_ns, self.pipeline = int(n_steps), int(dt_ns), bool(pipeline)
        self.stall = StallTimeout(rollout_timeout)
        self.next_rollout_id, self.t_floor = int(next_rollout_id), int(t_floor)
        self.reruns = 0
        self.queue: deque[Job] = deque()
        self._slots = [_Slot() for _ in range(n_workers)]

    # ------------------------------------------------------------------ state

    def current(self, worker: int) -> Job | None:
        """Return the rollout ``worker`` runs (None: idle)."""
        return self._slots[worker].job

    def queued(self, worker: int) -> Job | None:
        """Return the rollout handed to ``worker`` to start after its current one."""
        return self._slots[worker].queued

    def idle(self) -> bool:
        """Whether nothing is queued and no worker runs anything."""
        return not self.queue and all(s.job is None for s in self._slots)

    def add(self, jobs: Iterable[Job]) -> None:
        """Queue ``jobs`` behind those already queued."""
        self.queue.extend(jobs)

    def touch(self, worker: int, now: float) -> None:
        """Note a message of ``worker``'s current rollout at time ``now`` [s]: it is not silent."""
        self._slots[worker].last_activity = now

    def raise_floor(self, t_ns: int) -> None:
        """Sim time has reached ``t_ns`` [ns]: no later start may begin before it."""
        self.t_floor = max(self.t_floor, int(t_ns))

    # ------------------------------------------------------------------ transitions

    def dispatch(self, now: float, ready: Callable[[int], bool]) -> list[Send]:
        """Hand out queued jobs; return what to send, in order.

        Idle workers first (``ready(w)`` is asked only of idle ones): after an update every
        worker waits, and each send takes a while.  Then, with ``pipeline`` and while there is
        a queued job for every worker, a busy worker gets its next rollout before it ends, so
        that its simulator starts it without a round trip; the last jobs of an epoch go to
        whichever worker is free first rather than wait behind a running one.
        """
        queue, slots = self.queue, self._slots
        if not queue:  # the common call: a report came in, nothing is waiting
            return []
        out = []
        for w, slot in enumerate(slots):
            if slot.job is None and ready(w):
                out.append(self._send(w, now, queued=False))
                if not queue:
                    return out
        if not self.pipeline:
            return out
        for w, slot in enumerate(slots):
            if len(queue) < len(slots):
                break
            if slot.job is not None and slot.queued is None:
                out.append(self._send(w, now, queued=True))
        return out

    def _send(self, w: int, now: float, queued: bool) -> Send:
        slot, job = self._slots[w], self.queue.popleft()
        job.rollout_id, self.next_rollout_id = self.next_rollout_id, self.next_rollout_id + 1
        job.worker, job.started, job.attempts = w, now, job.attempts + 1
        base = slot.job.reach if queued else self.t_floor
        job.reach = base + (self.n_steps + 2) * self.dt_ns
        if queued:
            slot.queued = job
        else:
            slot.job, slot.last_activity = job, now
        return Send(w, job, queued, job.rollout_id, self.t_floor)

    def release(self, job: Job, now: float, rerun: bool = False) -> None:
        """Done with ``job`` (re-queue it at the front if ``rerun``).

        If it was its worker's current job, the queued one, which the simulator has started
        by now, becomes current (from ``now``).
        """
        slot = self._slots[job.worker]
        if slot.job is job:
            slot.job, slot.queued = slot.queued, None
            if slot.job is not None:
                slot.job.started = slot.last_activity = now
        if rerun:
            self._requeue(job)

    def finished(self, job: Job, duration: float, now: float) -> None:
        """Release ``job``, which ran well in ``duration`` s (measured for the stall timeout)."""
        self.stall.observe(duration)
        self.release(job, now)

    def abandon(self, worker: int) -> None:
        """Re-run ``worker``'s current and queued jobs; its next one starts afresh (not queued)."""
        slot = self._slots[worker]
        for job in (slot.queued, slot.job):
            if job is not None:
                self._requeue(job)
        slot.job = slot.queued = None

    def stalls(self, now: float, skip: Callable[[Job], bool] = lambda job: False) -> list[Stall]:
        """Abandon every worker whose current rollout has been silent too long; return them.

        Silent: no start and no message for ``StallTimeout.limit(attempts)`` seconds, a limit
        that doubles with each re-run of the same job.  Jobs for which ``skip(job)`` holds
        (reported, being checked) are left alone.
        """
        out = []
        for w, slot in enumerate(self._slots):
            job = slot.job
            if job is None or skip(job):
                continue
            limit = self.stall.limit(job.attempts)
            if now - max(job.started, slot.last_activity) > limit:
                out.append(Stall(w, job, limit, self.stall.median))
                self.abandon(w)
        return out

    def _requeue(self, job: Job) -> None:
        self.reruns += 1
        self.queue.appendleft(job)
        # beyond every stamp the aborted attempt reached; a second more for messages in flight
        self.t_floor = max(self.t_floor, job.reach) + NS
