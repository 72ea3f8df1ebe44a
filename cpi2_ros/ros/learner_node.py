"""``learner_node``: run a core learning :class:`~cpi2_ros.core.experiment.Session` in the graph.

For each rollout it publishes the policy and a start event to a worker (which and when:
:class:`~cpi2_ros.graph.scheduler.RolloutScheduler`).  The simulator's ``rollout/done``
reports the whole trajectory; the learner checks it
(:class:`~cpi2_ros.graph.verifier.ReportVerifier`: the core's rollout of the policy sent, in
agreement with any recorded per-step topics), scores it and tells the core learner
(:class:`~cpi2_ros.graph.learner_epochs.EpochBook`).  After every update the noiseless
evaluation runs through the graph too; the epoch's bag, history line and checkpoint follow
(:class:`~cpi2_ros.graph.recorder.EpochRecorder`).  Epoch e+1's rollouts start while epoch
e's evaluation runs; results do not depend on the number of workers.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np
from rclpy.clock import Clock as RosClock, ClockType
from rclpy.node import Node

from msg_helpers import MessageError
from msg_helpers.raw import DoneDecoder, RecordEncoder, start_decoder

from ..core.experiment import Session
from ..core.settings import n_dof, n_steps
from ..core.validation import Bounds
from ..graph import protocol as P
from ..graph.learner_epochs import EpochBook
from ..graph.recorder import EpochRecorder
from ..graph.run_files import PER_STEP
from ..graph.scheduler import Job, RolloutScheduler
from ..graph.verifier import ReportRejected
from .diagnostics import Diagnostics
from .learner_files import (
    LEARNER_PUBLISHERS,
    bag_topics,
    decode_report,
    finalize_epoch,
    finish_run,
    log_ended,
    log_stall,
    make_verifier,
    prepare_records,
    rollout_bag_records,
    rollout_messages,
    start_run,
    workers_discovered,
)
from .learner_params import declare_learner, learner_settings
from .learner_steps import RecordedSteps
from .learner_worker import Worker
from .spin import run_node
from .watch import bytes_publisher


class LearnerNode(Node):
    """The learner; see the module docstring and the README's parameter table."""

    def executor_kind(self) -> str:
        """Name the executor: checking senders needs message info (no EventsExecutor then)."""
        return "single" if self.p.trust_peers else "events"

    def __init__(self, **kwargs):
        super().__init__("learner", **kwargs)
        p = self.p = declare_learner(self)
        self.settings, crash_after = learner_settings(p)
        self.out = Path(p.out_dir).expanduser().resolve()
        s = self.session = Session(self.settings, p.algorithm, [p.seed])
        self.algorithm, self.record, self.n_steps = p.algorithm, p.record, n_steps(self.settings)
        self.dt_ns = int(round(self.settings["plant"]["dt"] * P.NS))
        self.diag = Diagnostics(self)
        self.bounds = Bounds(max_stiffness=self.settings["policy"]["max_stiffness"])
        self.verifier = make_verifier(self)  # its kernels loaded before any report
        meta = {"algorithm": p.algorithm, "task": self.settings["task"]["name"], "seed": p.seed}
        self.rec = EpochRecorder(self.out, meta, crash_after)
        self.stats = {"rollouts": 0, "reruns": 0, "steps": 0, "busy_s": 0.0}
        queue = not any(k in PER_STEP for k in p.record)  # queued starts unless subscribed
        self.book = EpochBook(s, schedules=not queue)  # else the checks rerun the policies
        self.sched = RolloutScheduler(
            len(p.workers), self.n_steps, self.dt_ns, p.rollout_timeout, pipeline=queue
        )
        start_run(self, p.resume)
        D = n_dof(self.settings)
        self._done_decoder, self._policy_enc = DoneDecoder(self.n_steps, D), RecordEncoder()
        self._start_enc = start_decoder()
        self.steps = RecordedSteps(self.n_steps, self.dt_ns, self.bounds, self.diag, D)
        self.pubs = {t: bytes_publisher(self, *spec) for t, *spec in LEARNER_PUBLISHERS}
        self.workers = [Worker(self, i, ns) for i, ns in enumerate(p.workers)]
        self._pending: list[Job] = []  # reports needing no per-step messages, to check
        self._t_begin, self._started = time.monotonic(), False
        self.exit_code: int | None = None  # set when the node should stop (run_node checks it)
        self.create_timer(0.05, self._tick, clock=RosClock(clock_type=ClockType.STEADY_TIME))
        self.get_logger().info(
            f"{p.algorithm} on {p.task}, seed {p.seed}, {p.rollouts} rollouts, workers "
            f"{[w.ns or '/' for w in self.workers]}; output {self.out}"
        )

    def _tick(self) -> None:
        now = time.monotonic()
        if not self._started:
            if workers_discovered(self, now):
                self._advance()
            return
        for w in self.workers:
            job = self.sched.current(w.index)
            if job is not None and "report" in job.data:
                self.complete(job)
        for st in self.sched.stalls(now, skip=lambda job: "report" in job.data):
            log_stall(self, st)
        self._dispatch()

    def _advance(self, evaluation: Job | None = None) -> None:
        """Ask for the next epoch once the learner was told the last; finish at the end.

        ``evaluation`` queues behind the next epoch's rollouts: no update needs its cost, so a
        worker runs it while the learner waits for the last of those, and no worker waits.
        """
        jobs = self.book.next_jobs(self.verifier)
        if jobs or evaluation is not None:  # most calls: nothing new (the caller dispatched)
            new = [*jobs, *([evaluation] if evaluation is not None else [])]
            self.book.expect(new, self.verifier)  # the reruns of the checks, in one call
            prepare_records(self, new)  # their policy records, in one call
            self.sched.add(new)
            self._dispatch()
        if jobs and self.p.record_bags:  # after the dispatch: no rollout of it finishes before
            self.rec.open(jobs[0].epoch, bag_topics(self))
        if self.session.done() and self.book.all_finalized() and self.sched.idle():
            finish_run(self)

    def _dispatch(self) -> None:
        for send in self.sched.dispatch(time.monotonic(), lambda i: self.workers[i].ready()):
            w, job = self.workers[send.worker], send.job
            job.data.clear()
            w.clear()
            job.data["sent"] = policy, start = rollout_messages(self, send)
            w.pub_policy.publish(policy)  # the bytes the bag keeps
            w.pub_start.publish(start)

    def on_done(self, w: Worker, data: bytes) -> None:
        """Take a ``rollout/done`` report of worker ``w``."""
        job, now = self.sched.current(w.index), time.monotonic()
        report = decode_report(self, w, job, data)
        if report is None:
            return
        rid, status, final, rows = report
        if status != P.DONE_OK:
            log_ended(self, rid, status)
            if status == P.DONE_ABORTED:  # another start interrupted it; the queued one dropped
                self.sched.abandon(w.index)
            else:  # the simulator has started the queued rollout, if any
                self.sched.release(job, now, rerun=True)
            self._dispatch()
            return
        job.data.update(report=(final, rows), done=data, done_at=now)
        job.data["deadline"] = now + self.p.done_grace
        t_end = float(rows[-1, 0]) if rows.size else -1.0  # a Python float rounds faster
        if 0.0 <= t_end < 2.0**31:  # sim time has got this far
            self.sched.raise_floor(round(t_end * P.NS) + 2 * self.dt_ns)
        if not w.recorded:
            # The report is all there is: free the worker before checking it, so that the next
            # rollout runs meanwhile (a refused report re-queues the job).  It is checked at
            # once: an epoch's last report holds up the next epoch (a one-shot timer re-armed
            # per report fires late or not at all under the EventsExecutor).
            self.sched.release(job, now)
            self._dispatch()
            self._pending.append(job)
            self._check_pending()
        elif w.complete(self.n_steps):
            self.complete(job)

    def _check_pending(self) -> None:
        """Check the reports that arrived since the last call, in one batch, and score them."""
        jobs, self._pending = self._pending, []
        reports = [job.data["report"] for job in jobs]
        verdicts = self.verifier.check(
            [r for _, r in reports],
            [f for f, _ in reports],
            [j.schedules for j in jobs],
            [j.theta for j in jobs],  # stacked only for the reports the cores do not match
            [j.core for j in jobs],
        )
        for job, v in zip(jobs, verdicts):
            if v.ok:
                self._score(job, v.trajectory, {"t": v.stamps.tolist()})
            else:
                self._refuse(job, v.error.category, v.error)

    def complete(self, job: Job) -> bool:
        """Check and score a report with per-step messages; False while they may still come."""
        w, now = self.workers[job.worker], time.monotonic()
        last_try = self.sched.current(w.index) is not job or now >= job.data["deadline"]
        try:
            traj, records = self.steps.assemble(self.verifier, w, job, report=last_try)
        except MessageError as exc:
            if not last_try:
                return False  # retried on the next message or tick
            self._refuse(job, "rollout_incomplete", exc)
        except ReportRejected as exc:
            self._refuse(job, exc.category, exc)
        else:
            self._score(job, traj, records)
        return True

    def _refuse(self, job: Job, category: str, why: Exception) -> None:
        self.diag.reject(category, f"rollout {job.rollout_id}: {why}; re-running it")
        self.sched.release(job, time.monotonic(), rerun=True)
        self._dispatch()

    def _score(self, job: Job, traj, records: dict) -> None:
        """Score an accepted rollout, tell the learner when its epoch is in, record it."""
        values = self.session.feedback(traj)[0]
        if not np.isfinite(values).all():
            return self._refuse(job, "rollout_cost", "non-finite cost")
        self.sched.raise_floor(records["t"][-1] + 2 * self.dt_ns)
        # Free the worker first: the next rollout runs while this one is written and scored.
        self.sched.finished(job, job.data["done_at"] - job.started, time.monotonic())
        self._dispatch()
        self.stats["rollouts"] += 1
        self.stats["steps"] += self.n_steps
        told = self.book.take(job, values, traj, self.verifier)
        if told is not None:  # hand out the next rollouts before the bag work
            self._advance(evaluation=told)
        if self.p.record_bags:
            w = self.workers[job.worker]
            self.rec.write(job.epoch, rollout_bag_records(self, w, job, traj, records))
        if job.index < 0:
            for ep in self.book.finalizable():
                finalize_epoch(self, ep)
        if job.index < 0 or self.session.done():  # else no epoch to ask for, no end to see
            self._advance()

    def destroy_node(self):
        self.close_files()
        return super().destroy_node()

    def close_files(self) -> None:
        """Wait for the epoch commits on their way (a stopped run keeps its finished epochs)."""
        if getattr(self, "rec", None) is not None:
            self.rec.close()


def main(args=None) -> int:
    return run_node(LearnerNode, args if args is not None else sys.argv)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
