r"""The learner's checks of ``rollout/done`` reports, on whole-rollout arrays, several at once.

A report is a trajectory of N rows :math:`(t_i, x_i, \dot x_i, \ddot x_{t_i,d})` and the
final state :math:`(x_N, \dot x_N)`.  :class:`ReportVerifier` accepts it only if it can be the
rollout of the policy sent: N rows with finite values, sim times exactly ``dt`` apart (the
step order), commands within the bounds, every command the impedance law of eq. (1) applied
to its state (:func:`~cpi2_ros.core.engine.command_deviation`) and every state the plant's
step from the previous one under the previous command
(:func:`~cpi2_ros.core.engine.plant_deviation`), both to relative ``tolerance``.  Our
controller and simulator give 0 exactly; so an accepted report is the core's rollout bit for
bit, and the learner scores it as it is.

Given the parameters sent, a report that is the core's rollout of them bit for bit
(:func:`~cpi2_ros.core.engine.run_policy` with the compiled kernel, which gives the numpy path's
bits) is accepted as it is: both deviations are then 0 exactly, and the kernel's
:math:`K_t, x_{t,d}` are the schedules' bits.  Any other report takes the checks above.  The
core's rollouts of a whole epoch can be computed in one kernel call when its jobs are handed
out (:meth:`ReportVerifier.expect`, a :class:`CoreRollout` each): a report is then compared
with its rollout, rows, times and final state, in one compiled pass over its numbers (numba,
which the kernel needs too); a report it leaves undecided takes a few numpy operations.

Every check is one numpy operation over a batch of B reports, (B, N, 1 + 3D) rows: no Python
call per step.  :func:`match_steps` pairs recorded per-step messages with the steps of a
report alike.  No ROS imports.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

from ..core.engine import Trajectory, command_deviation, plant_deviation, run_policy
from ..core.kernels import numba_available, report_checks
from ..core.schedules import Schedules
from .protocol import NS

COMMAND_TOLERANCE = (
    1e-9  # relative; our controller gives 0 exactly, another implementation a few ulps
)
TIME_LIMIT_S = 2.0**31  # sim times at or past this [s] do not fit the stamps' seconds field
# Below this many ns, a stamp s survives s / NS * NS to within 0.25 ns: rint gives s back.
EXACT_NS = 2**50


class ReportRejected(ValueError):
    """A report that cannot be the rollout of the policy sent: no waiting helps.

    ``category`` is the diagnostics category it is counted under.
    """

    def __init__(self, text: str, category: str = "command_mismatch"):
        super().__init__(text)
        self.category = category


@dataclass(slots=True)  # made once per report: not frozen, whose __init__ costs more
class Verdict:
    """The outcome for one report: its trajectory (batch of 1) and stamps [ns], or why not."""

    trajectory: Trajectory | None = None
    stamps: np.ndarray | None = None
    error: ReportRejected | None = None

    @property
    def ok(self) -> bool:
        """Whether the report was accepted."""
        return self.error is None


@dataclass(slots=True)  # made once per rollout, as Verdict
class CoreRollout:
    """The core's rollout of one parameter vector, as a report of it holds it.

    ``trajectory`` is the rollout (batch of 1, with its ``K`` and ``x_ref``); ``admissible``
    whether a report equal to it passes :meth:`ReportVerifier.check_layout`'s value checks
    (finite values, commands within the bounds).
    """

    trajectory: Trajectory
    admissible: bool

    @property
    def body(self) -> np.ndarray:
        """The report's rows without the time column, (N, 3D)."""
        t = self.trajectory
        N = t.a.shape[1]
        return np.concatenate([t.x[0, :N], t.v[0, :N], t.a[0]], axis=1)

    @property
    def final(self) -> np.ndarray:
        """The final state (2D,)."""
        t = self.trajectory
        return np.concatenate([t.x[0, -1], t.v[0, -1]])


class ReportVerifier:
    r"""Check reports against the core's rollout of the policy (see the module docstring).

    Parameters
    ----------
    policy : Policy
        The core policy (:meth:`schedules` and :math:`\kappa`).
    plant : PointMass
        The plant of the settings.
    x0, v0 : array_like, shape (D,)
        Start state.
    n_steps : int
        Steps per rollout, N.
    dt_ns : int
        Control period [ns].
    max_acceleration : float
        Largest accepted command component.
    tolerance : float, optional
        Largest accepted relative deviation.
    """

    def __init__(
        self,
        policy,
        plant,
        x0,
        v0,
        n_steps: int,
        dt_ns: int,
        max_acceleration: float,
        tolerance: float = COMMAND_TOLERANCE,
    ):
        self.policy, self.plant = policy, plant
        self.x0, self.v0 = np.asarray(x0, float), np.asarray(v0, float)
        self.D = self.x0.shape[0]
        self.n_steps, self.dt_ns = int(n_steps), int(dt_ns)
        self.max_acceleration, self.tolerance = float(max_acceleration), float(tolerance)
        self.rerun = numba_available()  # the core's rollout is cheap to compare against
        self._compiled = report_checks() if self.rerun else None  # compiled before any report
        self._row_shape = (self.n_steps, 1 + 3 * self.D)  # a report's rows

    def warm_up(self) -> None:
        """Load the kernels of the core's rollout now, not while the first report waits."""
        if self.rerun:
            self.expect(np.zeros((1, self.policy.dim)))

    def rollouts(self, thetas: np.ndarray) -> Trajectory:
        """Return the core's rollouts of parameters ``thetas`` (B, dim), fresh arrays."""
        return run_policy(self.policy, thetas, self.plant, self.x0, self.v0, "numba")

    def expect(self, thetas: np.ndarray) -> list[CoreRollout] | None:
        """Return the core's rollouts of parameters ``thetas`` (B, dim) in one kernel call.

        None without the compiled kernel (the checks then take the deviations).
        """
        found = self.expect_batch(thetas)
        return None if found is None else found[1]

    def expect_batch(self, thetas: np.ndarray) -> tuple[Trajectory, list[CoreRollout]] | None:
        """:meth:`expect`, with the rollouts as one batch too (for per-epoch figures of them)."""
        if not self.rerun:
            return None
        core = self.rollouts(np.asarray(thetas, float))
        admissible = self._compiled.admissible(core.x, core.v, core.a, self.max_acceleration)
        return core, [CoreRollout(core[b : b + 1], ok) for b, ok in enumerate(admissible.tolist())]

    def match_core(self, rows, final, core: CoreRollout) -> Verdict | None:
        """Accept a report equal to ``core`` bit for bit with well-spaced times; else None.

        The verdict is the one :meth:`check` gives that report (its values are ``core``'s, and
        the layout checks hold for them); None leaves the report to :meth:`check`.
        """
        if not core.admissible:
            return None
        t, compiled = core.trajectory, self._compiled
        if compiled is not None:  # the values and the times in one pass
            try:
                stamps = compiled.core_stamps(rows, final, t.x, t.v, t.a, self.dt_ns, NS, EXACT_NS)
            except TypeError:  # not C-contiguous float64 arrays: no compiled version for them
                stamps = ()
            if len(stamps):
                return Verdict(t, stamps)
        rows, final = np.asarray(rows), np.asarray(final)
        if rows.shape != self._row_shape:
            return None
        if final.shape != (2 * self.D,) or not (final == core.final).all():
            return None
        if not (rows[:, 1:] == core.body).all():
            return None
        t = rows[:, 0]
        if not np.isfinite(t).all():
            return None
        ok, _, stamps = self._times(t)
        return Verdict(core.trajectory, stamps) if ok else None

    def _times(self, t: np.ndarray) -> tuple:
        """Check the finite sim times ``t`` (..., N) [s] of reports.

        Returns per report (over the leading axes; scalars for one report) whether its stamps
        are well spaced (first and last time in range, every stamp ``dt_ns`` after the one
        before), whether its times are in range, and its stamps [ns] (..., N) (0 for times out
        of range: they may not fit an int64).
        """
        in_range = (t[..., 0][()] >= 0.0) & (t[..., -1][()] < TIME_LIMIT_S)
        if not (in_range.all() if in_range.ndim else in_range):  # a scalar's all() is slow
            t = np.where(in_range[..., None], t, 0.0)
        stamps = np.rint(t * NS).astype(np.int64)
        ok = in_range & (stamps[..., 1:] - stamps[..., :-1] == self.dt_ns).all(axis=-1)
        return ok, in_range, stamps

    def schedules(self, thetas: np.ndarray) -> Schedules:
        r"""Return :math:`K_t, x_{t,d}, \dot x_{t,d}` of parameters (B, dim), a whole epoch.

        Row b equals the schedules of ``thetas[b:b+1]`` bit for bit (the basis sums run in the
        same order for any batch).
        """
        return self.policy.schedules(np.asarray(thetas, float).reshape(-1, thetas.shape[-1]))

    def check(
        self,
        rows: Sequence[np.ndarray],
        finals: Sequence[np.ndarray],
        schedules: Schedules | Sequence[Schedules] | None,
        thetas: np.ndarray | None = None,
        cores: Sequence[CoreRollout | None] | None = None,
    ) -> list[Verdict]:
        r"""Judge B reports against the policies sent, all at once.

        Parameters
        ----------
        rows : sequence of ndarray, each (N, 1 + 3D)
            The reported trajectories, rows :math:`(t_i, x_i, \dot x_i, \ddot x_{t_i,d})`.
        finals : sequence of ndarray, each (2D,)
            The final states :math:`(x_N, \dot x_N)`.
        schedules : Schedules, a sequence of B Schedules of batch 1, or None
            Report b must follow ``schedules[b]``; None (or a sequence holding None): the
            :meth:`schedules` of ``thetas``, computed for the reports that need them only.
        thetas : array_like, shape (B, dim), optional
            The parameters sent: a report that is their core rollout bit for bit is accepted
            without the deviation checks (see the module docstring).
        cores : sequence of CoreRollout or None, optional
            Per report, the core's rollout of the parameters sent (:meth:`expect`): a report
            equal to it is accepted with no more work (:meth:`match_core`).
        """
        if cores is not None:
            if len(cores) == 1 and cores[0] is not None:  # the learner checks a report at once
                found = self.match_core(rows[0], finals[0], cores[0])
                if found is not None:
                    return [found]
            fast, rest = [], []
            for b, (r, f, c) in enumerate(zip(rows, finals, cores)):
                fast.append(None if c is None else self.match_core(r, f, c))
                if fast[-1] is None:
                    rest.append(b)
            if rest:
                again = self.check(*self._subset(rest, rows, finals, schedules, thetas))
                for b, v in zip(rest, again):
                    fast[b] = v
            return fast
        if schedules is not None and not isinstance(schedules, Schedules):
            schedules = (
                None
                if any(s is None for s in schedules)
                else Schedules(
                    *(
                        np.concatenate([getattr(s, k) for s in schedules])
                        for k in ("x_ref", "v_ref", "K")
                    )
                )
            )
        N, D = self.n_steps, self.D
        sized = [
            b
            for b, (r, f) in enumerate(zip(rows, finals))
            if np.shape(r) == (N, 1 + 3 * D) and np.shape(f) == (2 * D,)
        ]
        verdicts = [None] * len(rows)
        if sized:
            R = np.stack([rows[b] for b in sized]).astype(float, copy=False)
            F = np.stack([finals[b] for b in sized]).astype(float, copy=False)
            ok, stamps = self._layout_many(R, F)
            good = np.flatnonzero(ok)
            x, v, a = self.states(R[good], F[good])
            refs = self._references(
                np.array(sized, dtype=np.int64)[good], schedules, thetas, x, v, a
            )
            for j, g in enumerate(good.tolist()):
                K, x_ref, error = refs[j]
                if error is not None:
                    verdicts[sized[g]] = Verdict(stamps=stamps[g], error=error)
                    continue
                traj = Trajectory(x=x[j : j + 1], v=v[j : j + 1], a=a[j : j + 1], K=K, x_ref=x_ref)
                verdicts[sized[g]] = Verdict(traj, stamps[g])
        # the refused ones again, one by one, for the reason
        return [v or self.check_layout(r, f) for v, r, f in zip(verdicts, rows, finals)]

    @staticmethod
    def _subset(pick: list[int], rows, finals, schedules, thetas) -> tuple:
        """Return :meth:`check`'s arguments for the reports ``pick`` only."""
        if schedules is not None and not isinstance(schedules, Schedules):
            schedules = [schedules[b] for b in pick]
        elif schedules is not None:
            schedules = schedules[np.asarray(pick)]
        thetas = None if thetas is None else np.asarray(thetas, float)[pick]
        return [rows[b] for b in pick], [finals[b] for b in pick], schedules, thetas

    def _references(self, idx, schedules, thetas, x, v, a) -> list[tuple]:
        """Per well-laid-out report ``idx[j]``: its ``K``, ``x_ref`` (batch of 1), or the error.

        Reports equal to the core's rollout of their ``thetas`` take the kernel's references;
        the others are checked against their schedules (:meth:`dynamics_errors`).
        """
        out: list = [None] * len(idx)
        rest = list(range(len(idx)))
        if thetas is not None and self.rerun and len(idx):
            core = self.rollouts(np.asarray(thetas, float)[idx])
            same = (
                (core.x == x).all(axis=(1, 2))
                & (core.v == v).all(axis=(1, 2))
                & (core.a == a).all(axis=(1, 2))
            )
            for j in np.flatnonzero(same).tolist():
                out[j] = (core.K[j : j + 1], core.x_ref[j : j + 1], None)
            rest = np.flatnonzero(~same).tolist()
        if rest:
            pick = idx[rest]
            sch = self.schedules(np.asarray(thetas, float)[pick]) if schedules is None else None
            sch = sch if sch is not None else schedules[pick]
            errors = self.dynamics_errors(sch, x[rest], v[rest], a[rest])
            for i, j in enumerate(rest):
                out[j] = (sch.K[i : i + 1], sch.x_ref[i : i + 1], errors[i])
        return out

    def _layout_many(self, R: np.ndarray, F: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Return which of B well-sized reports pass :meth:`check_layout`, and their stamps."""
        D = self.D
        finite = np.isfinite(R).all(axis=(1, 2)) & np.isfinite(F).all(axis=1)
        timed, _, stamps = self._times(np.where(finite[:, None], R[:, :, 0], 0.0))
        bounded = (np.abs(R[:, :, 1 + 2 * D :]) <= self.max_acceleration).all(axis=(1, 2))
        return finite & timed & bounded, stamps

    def check_layout(self, rows: np.ndarray, final: np.ndarray) -> Verdict:
        """Check what one report must hold whatever the policy: size, finite values, times, bounds.

        Returns a verdict with the stamps [ns] (and no trajectory), or the error.
        """
        N, D = self.n_steps, self.D
        rows, final = np.asarray(rows, float), np.asarray(final, float)
        if rows.ndim != 2 or rows.shape[0] != N or rows.shape[1] != 1 + 3 * D:
            return _refused(f"rollout/done reports {rows.shape[0]} of {N} steps")
        if final.shape != (2 * D,):
            return _refused(f"rollout/done reports a final state of {final.size} values")
        if not (np.all(np.isfinite(rows)) and np.all(np.isfinite(final))):
            return _refused("non-finite values in rollout/done")
        timed, in_range, stamps = self._times(rows[:, 0])
        if not in_range:
            return _refused(f"rollout/done sim times {rows[0, 0]} .. {rows[-1, 0]} s out of range")
        if not timed:
            return _refused(f"rollout/done sim times are not {self.dt_ns} ns apart")
        if np.any(np.abs(rows[:, 1 + 2 * D :]) > self.max_acceleration):
            return _refused("rollout/done reports commands beyond max_acceleration")
        return Verdict(stamps=stamps)

    def states(self, rows: np.ndarray, finals: np.ndarray):
        """Return ``x, v`` (B, N+1, D), final state included, and ``a`` (B, N, D) of B reports."""
        D = self.D
        x = np.concatenate([rows[:, :, 1 : 1 + D], finals[:, None, :D]], axis=1)
        v = np.concatenate([rows[:, :, 1 + D : 1 + 2 * D], finals[:, None, D:]], axis=1)
        return x, v, rows[:, :, 1 + 2 * D :].copy()

    def dynamics_errors(
        self, schedules: Schedules, x: np.ndarray, v: np.ndarray, a: np.ndarray
    ) -> list[ReportRejected | None]:
        """Return per rollout None if its commands follow eq. (1) and its states the plant.

        Both deviations are computed for the whole batch at once.
        """
        tol = self.tolerance
        cmd = command_deviation(schedules, self.policy.kappa, x, v, a)
        plant = plant_deviation(self.plant, self.x0, self.v0, x, v, a)
        out: list[ReportRejected | None] = []
        for c, p in zip(cmd.tolist(), plant.tolist()):
            if not c <= tol:
                out.append(
                    ReportRejected(
                        f"the commands deviate from the impedance law by {c:.3g} (relative; "
                        f"allowed {tol:g})"
                    )
                )
            elif not p <= tol:
                out.append(
                    ReportRejected(
                        "the states deviate from the plant of the settings (mass, damping, dt, "
                        f"x0, v0) under the commands by {p:.3g} (relative; allowed {tol:g})",
                        "plant_mismatch",
                    )
                )
            else:
                out.append(None)
        return out


def _refused(text: str) -> Verdict:
    return Verdict(error=ReportRejected(text, "done_report"))


def match_steps(
    values: np.ndarray, steps: np.ndarray, expect: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Pair recorded per-step messages with the steps of a report.

    Parameters
    ----------
    values : ndarray, shape (M, C)
        The decoded messages that belong to the rollout.
    steps : ndarray of int, shape (M,)
        The step each of them claims.
    expect : ndarray, shape (N, C)
        What each step's message must hold (from the report).

    Returns
    -------
    chosen : ndarray of int, shape (N,)
        Per step, the index of the first message that agrees with it; -1 where none does.
    conflicts : ndarray of int
        Indices of the messages that contradict their step.
    """
    N = expect.shape[0]
    agree = np.all(values == expect[steps], axis=1) if len(steps) else np.zeros(0, dtype=bool)
    chosen = np.full(N, -1, dtype=np.int64)
    ok = np.flatnonzero(agree)
    first_step, first = np.unique(steps[ok], return_index=True)  # the first message per step
    chosen[first_step] = ok[first]
    return chosen, np.flatnonzero(~agree)
