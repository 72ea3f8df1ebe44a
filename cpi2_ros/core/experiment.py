"""Learning sessions: seeds x algorithms in-process, and the ``results.json`` they produce.

:class:`Session` is the one learning loop (ask, run, tell, evaluate the noiseless mean).  The
in-process path runs it with the batched engine; the ROS learner node runs the same learner
and task with rollouts that come back through topics, and records its evaluations in the same
:class:`Evaluations` so both give identical ``results.json`` fields.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable, Mapping, Sequence

import numpy as np

from .engine import Trajectory, plant_from_settings, rollout, run_policy
from .learners import ALGORITHM_POLICY, Learner, make_learner
from .policies import Policy, Schedules, make_policy
from .settings import ALGORITHMS, load_settings
from .tasks import Task, make_task


# how long the final reference and stiffness are held to see where the motion comes to rest [s]
SETTLE_S = 1.0
# rollouts whose feedback Session.feedback_ahead keeps at most: a few epochs' worth
FEEDBACK_KEPT = 256


@dataclass
class Evaluations:
    """Noiseless evaluations of one algorithm over S seeds, appended after every update."""

    eval_rollouts: list[int] = field(default_factory=list)
    noiseless_cost: list[np.ndarray] = field(default_factory=list)  # each (S,)
    success: list[np.ndarray] = field(default_factory=list)  # each (S,) bool
    errors: list[np.ndarray] = field(default_factory=list)  # each (S, V)
    goal_errors: list[np.ndarray] = field(default_factory=list)  # each (S,): ||g - x_T|| [m]

    def add(
        self,
        rollouts: int,
        task: Task,
        traj: Trajectory,
        costs: np.ndarray | None = None,
        rows: int | None = None,
    ) -> None:
        """Record the noiseless rollouts ``traj``.

        ``costs``: their step costs, if at hand.  ``rows``: only the first ``rows`` rollouts are
        the evaluations (every figure is per rollout: those of the others are not computed).
        """
        if rows is not None:
            traj, costs = traj[:rows], None if costs is None else costs[:rows]
        cost, success, errors, goal_errors = task.evaluate(traj, costs)
        self.eval_rollouts.append(int(rollouts))
        self.noiseless_cost.append(cost)
        self.success.append(success)
        self.errors.append(errors)
        self.goal_errors.append(goal_errors)

    def add_rows(
        self, rollouts: int, task: Task, traj: Trajectory, costs: np.ndarray | None, seeds
    ) -> None:
        """Record the evaluations of ``seeds`` (the first rollouts of ``traj``; ``costs`` theirs).

        The other seeds' are their last ones again (their means are the same).
        """
        n = len(seeds)
        figures = [
            f.copy()
            for f in (self.noiseless_cost[-1], self.success[-1], self.errors[-1])
            + (self.goal_errors[-1],)
        ]
        if n:
            found = task.evaluate(traj[:n], None if costs is None else costs[:n])
            for f, new in zip(figures, found):
                f[seeds] = new
        self.eval_rollouts.append(int(rollouts))
        for seq, f in zip(
            (self.noiseless_cost, self.success, self.errors, self.goal_errors), figures
        ):
            seq.append(f)

    def rollouts_to_task(self) -> list[int | None]:
        """Per seed: the first ``eval_rollouts`` value from which every later evaluation passes."""
        if not self.success:
            return []
        ok = np.array(self.success)  # (E, S)
        out: list[int | None] = []
        for s in range(ok.shape[1]):
            fails = np.flatnonzero(~ok[:, s])
            first = 0 if fails.size == 0 else fails[-1] + 1
            out.append(self.eval_rollouts[first] if first < ok.shape[0] else None)
        return out

    def to_json(self) -> dict:
        cost = np.array(self.noiseless_cost).T  # (S, E)
        return {
            "eval_rollouts": self.eval_rollouts,
            "noiseless_cost": cost.tolist(),
            "rollouts_to_task": self.rollouts_to_task(),
            "final_noiseless_cost": cost[:, -1].tolist() if cost.size else [],
            "final_errors": np.asarray(self.errors[-1]).tolist() if self.errors else [],
            "final_goal_error": np.asarray(self.goal_errors[-1]).tolist()
            if self.goal_errors
            else [],
        }


class Session:
    """One algorithm on a task for S seeds: the policy, the learner and the evaluations.

    Parameters
    ----------
    settings : mapping
        Validated settings (see :mod:`cpi2_ros.core.settings`).
    algorithm : str
        ``"cpi2"``, ``"pi2"`` or ``"power"``.
    seeds : sequence of int
        Seed s drives ``np.random.default_rng(s)``.
    """

    def __init__(self, settings: Mapping, algorithm: str, seeds: Sequence[int]):
        if algorithm not in ALGORITHMS:
            raise ValueError(f"unknown algorithm {algorithm!r}")
        self.settings, self.algorithm, self.seeds = settings, algorithm, list(seeds)
        self.task: Task = make_task(settings)
        self.policy: Policy
        self.policy, self.theta0 = make_policy(settings, ALGORITHM_POLICY[algorithm])
        self.learner: Learner = make_learner(
            algorithm, self.policy, self.theta0, settings, self.seeds
        )
        self.plant = plant_from_settings(settings)
        self.x0, self.v0 = (np.asarray(settings["plant"][k], float) for k in ("x0", "v0"))
        self.engine = settings["experiment"]["engine"]
        self.evaluations = Evaluations()
        self.mean_history: list[np.ndarray] = []  # (S, D) after each update, for the figures
        self.budget = int(settings["experiment"]["rollouts"])
        self._buffers: dict[str, Trajectory] = {}  # see run(reuse=...)
        self._known_feedback: dict[int, tuple[Trajectory, np.ndarray]] = {}  # feedback_ahead

    def run(self, thetas: np.ndarray, reuse: str | None = None) -> Trajectory:
        """Execute parameters of shape (..., dim) in-process.

        ``reuse`` names a buffer the trajectory is written into, overwriting that of the previous
        call with the same name, and fills only what the task reads (:attr:`Task.fields`): for a
        learning loop that consumes each batch at once.
        """
        flat = thetas.reshape(-1, thetas.shape[-1])
        out = self._buffers.get(reuse) if reuse is not None else None
        keep = self.task.fields if reuse is not None else None
        traj = run_policy(self.policy, flat, self.plant, self.x0, self.v0, self.engine, out, keep)
        if reuse is not None and (out is None or traj.x is not out.x and traj.x.base is not out.x):
            self._buffers[reuse] = traj  # new arrays; a smaller batch wrote the first rows of out
        return traj

    def feedback(self, traj: Trajectory) -> np.ndarray:
        """Per-step costs or rewards, whichever the learner asks for, shape (B, N).

        A rollout of a batch given to :meth:`feedback_ahead` gets its row of that batch's.
        """
        known = self._known_feedback.pop(id(traj), None)
        if known is not None and known[0] is traj:
            return known[1]
        return (
            self.task.step_costs(traj)
            if self.learner.objective == "cost"
            else self.task.step_rewards(traj)
        )

    def feedback_ahead(self, batch: Trajectory, rollouts: Sequence[Trajectory]) -> np.ndarray:
        """Return :meth:`feedback` of ``batch`` (B, N); ``feedback(rollouts[b])`` gives row b.

        ``rollouts[b]`` is ``batch[b : b + 1]``: the figures are per rollout, so its row is the
        same numbers as its own, computed once for a whole epoch.  The latest
        ``FEEDBACK_KEPT`` rollouts are remembered (each until its feedback is asked for).
        """
        values = self.feedback(batch)
        known = self._known_feedback
        for b, traj in enumerate(rollouts):
            known[id(traj)] = (traj, values[b : b + 1])  # traj kept: its id stays its own
        while len(known) > FEEDBACK_KEPT:
            del known[next(iter(known))]
        return values

    def done(self) -> bool:
        return self.learner.rollouts_used + self.learner.batch_size() > self.budget

    def step(self) -> None:
        """One update: ask, run, tell, then evaluate the new mean without exploration."""
        thetas = self.learner.ask()
        S, n, D = thetas.shape
        values = self.feedback(self.run(thetas, reuse="explore")).reshape(S, n, -1)
        self.learner.tell(values)
        self._evaluated(self.run(self.learner.mean, reuse="evaluate"))

    def run_all(self, progress: Callable[[int], None] | None = None) -> "Session":
        """Update until the budget is spent, evaluating every new mean.

        :meth:`step` until :meth:`done`.

        Each engine call runs the evaluation of the last update's mean together with the next
        update's exploration rollouts, which the learner draws after that update as :meth:`step`
        does: the same numbers in half the engine calls.  A seed whose mean an update left bit for
        bit as it was (PoWER's, when the new rollout is not among the best) is not run again: its
        evaluation is the same rollout, so its figures are those of the last one.
        """
        evaluate = False
        while True:
            more = not self.done()
            thetas = self.learner.ask() if more else None
            fresh = self._changed_seeds() if evaluate else None
            batch = ([self.learner.mean[fresh]] if evaluate else []) + (
                [thetas.reshape(-1, thetas.shape[-1])] if more else []
            )
            if not batch:
                return self
            flat = np.concatenate(batch)  # no rows: the last evaluation, of unchanged means
            traj = self.run(flat, reuse="fused") if flat.shape[0] else None
            values = self._fused_feedback(traj, fresh, more)
            if not more:
                return self
            before = self.learner.rollouts_used
            self.learner.tell(values.reshape(thetas.shape[:2] + (-1,)))
            evaluate = True
            if progress is not None:
                progress(self.learner.rollouts_used - before)

    def _changed_seeds(self) -> np.ndarray:
        """Return the seeds whose mean differs in any bit from the last one evaluated."""
        mean = self.learner.mean
        last = self.mean_history[-1] if self.mean_history else None
        if last is None or last.shape != mean.shape:
            return np.arange(mean.shape[0])
        # the ufuncs called directly (any(), flatnonzero wrap them): this runs every update
        differs = np.logical_or.reduce(np.not_equal(mean.view(np.uint64), last.view(np.uint64)), 1)
        return differs.nonzero()[0]

    def _fused_feedback(
        self, traj: Trajectory | None, fresh: np.ndarray | None, more: bool
    ) -> np.ndarray | None:
        """Record the first ``len(fresh)`` rollouts of ``traj`` as the evaluations of those seeds.

        The other seeds keep the figures of their last evaluation (``fresh`` None: no evaluation).
        Return the feedback of the other rollouts (None without ``more``).  Feedback and
        evaluation are computed for the whole batch at once: a learner told costs gives the
        evaluations theirs.
        """
        n_eval = 0 if fresh is None else fresh.size
        values = self.feedback(traj) if more else None  # every rollout's: they are per rollout
        if fresh is not None:
            costs = values if self.learner.objective == "cost" else None
            if n_eval == self.learner.n_seeds:
                self._evaluated(traj, costs, n_eval)
            else:
                self.evaluations.add_rows(
                    self.learner.rollouts_used, self.task, traj, costs, fresh
                )
                self.mean_history.append(self.learner.mean.copy())
        return None if values is None else values[n_eval:]

    def _evaluated(
        self, traj: Trajectory, costs: np.ndarray | None = None, rows: int | None = None
    ) -> None:
        """Record the noiseless rollouts ``traj`` of the current mean (:meth:`Evaluations.add`)."""
        self.evaluations.add(self.learner.rollouts_used, self.task, traj, costs, rows)
        self.mean_history.append(self.learner.mean.copy())

    def run_held(self, thetas: np.ndarray, seconds: float = SETTLE_S) -> Trajectory:
        r"""Execute parameters (..., D), then hold the last step's :math:`x_{t,d}` and :math:`K_t`.

        They are held (with :math:`\dot x_{t,d} = 0`) for ``seconds`` more: where the motion comes
        to rest.
        """
        sch = self.policy.schedules(thetas.reshape(-1, thetas.shape[-1]))
        n = int(round(seconds / self.plant.dt))
        held = Schedules(
            *(
                np.concatenate([a, np.repeat(a[:, -1:], n, axis=1)], axis=1)
                for a in (sch.x_ref, np.zeros_like(sch.v_ref), sch.K)
            )
        )
        return rollout(held, self.policy.kappa, self.plant, self.x0, self.v0, self.engine)

    def result(self) -> dict:
        out = self.evaluations.to_json()
        init = self.run(self.theta0[None])
        out["seeds"] = self.seeds
        out["initial_noiseless_cost"] = float(self.task.total_cost(init)[0])
        out["initial_errors"] = self.task.errors(init)[0].tolist()
        out["initial_goal_error"] = float(self.task.goal_error(init)[0])
        out["settled_goal_error"] = self.task.goal_error(self.run_held(self.learner.mean)).tolist()
        out["final_mean"] = [
            {k: v.tolist() for k, v in self.policy.split(m).items()} for m in self.learner.mean
        ]
        return out


def reproduce(
    settings: Mapping, progress: Callable[[int], None] | None = None
) -> tuple[dict, dict[str, Session]]:
    """Run every algorithm of ``settings['experiment']`` over all seeds.

    Return (results, sessions).
    """
    ex = settings["experiment"]
    seeds = list(range(ex["seed_offset"], ex["seed_offset"] + ex["seeds"]))
    sessions = {a: Session(settings, a, seeds).run_all(progress) for a in ex["algorithms"]}
    results = {
        "task": settings["task"]["name"],
        "settings": settings,
        "algorithms": {a: s.result() for a, s in sessions.items()},
    }
    return results, sessions


def one_seed(task: str, algorithm: str, rollouts: int, seed: int, config=None) -> dict:
    """Return the in-process result of one seed of one algorithm (:meth:`Session.result`).

    What ``cpi2 run`` with the same task, config, algorithm, rollouts and seed must reproduce.
    """
    experiment = {"seeds": 1, "seed_offset": seed, "rollouts": rollouts, "algorithms": [algorithm]}
    s = load_settings(task, config, {"experiment": experiment})
    return Session(s, algorithm, [seed]).run_all().result()


def summarise(results: Mapping) -> list[dict]:
    """Median and quartiles of ``rollouts_to_task`` and the final cost per algorithm."""
    rows = []
    for name, r in results["algorithms"].items():
        rt = np.array([np.inf if v is None else v for v in r["rollouts_to_task"]], float)
        # "nearest" keeps a never-reached seed (inf) from turning a quartile into nan
        q = np.percentile(
            rt, [25, 50, 75], method="linear" if np.all(np.isfinite(rt)) else "nearest"
        )
        fc = np.percentile(r["final_noiseless_cost"], [25, 50, 75])
        rows.append(
            {
                "algorithm": name,
                "rollouts_to_task_median": float(q[1]),
                "rollouts_to_task_q25": float(q[0]),
                "rollouts_to_task_q75": float(q[2]),
                "reached": int(sum(v is not None for v in r["rollouts_to_task"])),
                "seeds": len(rt),
                "final_cost_median": float(fc[1]),
                "final_cost_q25": float(fc[0]),
                "final_cost_q75": float(fc[2]),
            }
        )
    return rows
