"""The learner's epochs: ask the core learner, collect the rollouts' feedback, tell, evaluate.

:class:`EpochBook` keeps, per epoch, the per-step feedback and costs of its rollouts as they
come (in any order), tells the core learner once they are all in, and finalizes epochs in
order once their noiseless evaluation is in.  Plain Python on a core
:class:`~cpi2_ros.core.experiment.Session`; no ROS imports.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Iterator

import numpy as np

from ..core.engine import Trajectory
from ..core.tasks import Task
from .recorder import EpochTexts
from .run_files import CheckpointText, epoch_checkpoint, epoch_line
from .scheduler import Job


@dataclass
class Epoch:
    """Bookkeeping of one update: feedback and costs of its rollouts, snapshot, evaluation."""

    index: int
    n: int
    values: list = field(default_factory=list)
    costs: list = field(default_factory=list)
    snapshot: dict | None = None  # learner state right after this epoch's tell()
    eval_traj: Trajectory | None = None
    eval_values: np.ndarray | None = None  # its feedback (Session.feedback)
    missing: int = -1  # rollouts not in yet (n until the first comes)

    def __post_init__(self):
        if self.missing < 0:
            self.missing = self.n


class EpochBook:
    """Epochs of a Session between ask and finalization (see the module docstring)."""

    def __init__(self, session, schedules: bool = True):
        self.session = session
        self.schedules = schedules  # give each job its schedules (else checks use its theta)
        self.epochs: dict[int, Epoch] = {}
        self.next_epoch = 0
        self.next_finalize = 0
        self._sums: bool | None = None  # see _costs_are_sums

    def next_jobs(self, verifier) -> list[Job]:
        """Ask for the next epoch's rollouts if the learner was told the last one; else [].

        Their schedules (``job.schedules``, when the book gives them) come from one batched
        call of ``verifier.schedules``.
        """
        s = self.session
        if s.learner.has_pending or s.done():  # most calls: the epoch asked for is not in yet
            return []
        e, thetas = self.next_epoch, s.learner.ask()[0]
        n = len(thetas)
        self.epochs[e] = Epoch(e, n, [None] * n, [None] * n)
        self.next_epoch += 1
        jobs = [Job(e, k, thetas[k]) for k in range(n)]
        if self.schedules:
            sch = verifier.schedules(thetas)
            for k, job in enumerate(jobs):
                job.schedules = sch[k : k + 1]
        return jobs

    def expect(self, jobs: list[Job], verifier) -> None:
        """Give the jobs without one their core rollout (``job.core``), in one kernel call.

        Only when the book gives no schedules: a report is then checked against its job's
        parameters, and one equal to ``job.core`` needs no other work.  The rollouts' feedback
        (:meth:`Session.feedback_ahead`) is computed for the batch at once too.
        """
        if self.schedules or not jobs:
            return
        jobs = [job for job in jobs if job.core is None]
        if not jobs:
            return
        found = verifier.expect_batch(np.array([job.theta for job in jobs]))
        if found is None:
            return
        batch, cores = found
        self.session.feedback_ahead(batch, [core.trajectory for core in cores])
        for job, core in zip(jobs, cores):
            job.core = core

    def take(self, job: Job, values: np.ndarray, traj: Trajectory, verifier) -> Job | None:
        """Record an accepted rollout; return the evaluation job if it completed its epoch.

        ``values`` are ``Session.feedback(traj)[0]``.
        """
        ep, k = self.epochs[job.epoch], job.index
        if k < 0:
            ep.eval_traj, ep.eval_values = traj, values
            return None
        if ep.values[k] is None:
            ep.missing -= 1
        ep.values[k] = values
        sums = self._costs_are_sums()
        if not sums:
            ep.costs[k] = self.rollout_cost(values, traj)
        if ep.missing:
            return None
        told = np.array(ep.values)
        if sums:  # every row's sum at once: the same additions as one row's (rollout_cost)
            ep.costs = np.add.reduce(told, axis=-1).tolist()
        learner = self.session.learner
        learner.tell(told[None])
        ep.snapshot = learner.state_dict()
        mean = learner.mean[0].copy()
        evaluation = Job(ep.index, -1, mean)
        if self.schedules:
            evaluation.schedules = verifier.schedules(mean[None])
        return evaluation

    def _costs_are_sums(self) -> bool:
        """Whether a rollout's cost is the sum of its feedback (a learner told per-step costs)."""
        sums = self._sums
        if sums is None:  # the session's learner and task stay: decided once
            s = self.session
            sums = self._sums = (
                s.learner.objective == "cost" and type(s.task).total_cost is Task.total_cost
            )
        return sums

    def rollout_cost(self, values: np.ndarray, traj: Trajectory) -> float:
        r"""Return the rollout's cost :math:`\sum_t r_t` (``Task.total_cost``).

        A learner told per-step costs was given them as ``values`` (``Session.feedback``): their
        sum is the same number, without computing them again.
        """
        if self._costs_are_sums():
            return float(np.asarray(values, float)[None].sum(axis=-1)[0])
        return float(self.session.task.total_cost(traj)[0])

    def finalizable(self) -> Iterator[Epoch]:
        """Yield, in order, the epochs whose evaluation is in, each once, with it added."""
        while (
            self.next_finalize in self.epochs
            and self.epochs[self.next_finalize].eval_traj is not None
        ):
            ep = self.epochs.pop(self.next_finalize)
            s = self.session
            sums = ep.eval_values is not None and self._costs_are_sums()
            costs = np.asarray(ep.eval_values, float)[None] if sums else None
            s.evaluations.add(ep.snapshot["rollouts_used"], s.task, ep.eval_traj, costs)
            s.mean_history.append(np.array(ep.snapshot["mean"]))
            self.next_finalize += 1
            yield ep

    def all_finalized(self) -> bool:
        """Whether every epoch asked for has been finalized."""
        return self.next_finalize == self.next_epoch

    def files(self, ep: Epoch, extra: dict) -> tuple[str, CheckpointText]:
        """Return the history line and checkpoint of a finalized epoch (run_files.epoch_files).

        The checkpoint's text is made when it is first asked for (run_files.CheckpointText: on
        the writer thread, and only for a checkpoint that is written); the settings' text is
        kept from one epoch to the next (recorder.EpochTexts).
        """
        texts = getattr(self, "_texts", None)
        if texts is None:
            texts = self._texts = EpochTexts()
        s = self.session
        return epoch_line(s, ep.index), epoch_checkpoint(s, ep.index, ep.snapshot, extra, texts)

    def result(self, ep: Epoch) -> tuple[float, bool, np.ndarray]:
        """Return noiseless cost, success and mean of the epoch just finalized."""
        ev = self.session.evaluations
        return (
            float(ev.noiseless_cost[-1][0]),
            bool(ev.success[-1][0]),
            self.session.mean_history[-1],
        )
