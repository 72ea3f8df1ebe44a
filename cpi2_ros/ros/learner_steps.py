"""Recorded per-step messages of a rollout, checked against its ``rollout/done`` report.

Each step's first message that agrees with the report goes to the bag; others are counted
(``{key}_conflict``, ``{key}_layout``, ...).  A step without one raises MessageError: the
learner waits for it a little, then re-runs the rollout.  Recorded stiffness and desired
positions replace the policy's :math:`K_t` and :math:`x_{t,d}` in the checks.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from msg_helpers import MessageError
from msg_helpers.raw import (
    clock_decoder,
    command_decoder,
    point_decoder,
    state_decoder,
    stiffness_decoder,
)

from ..core.engine import Trajectory
from ..graph.verifier import match_steps


class RecordedSteps:
    """Decode and check the per-step recordings of a worker (see the module docstring)."""

    def __init__(self, n_steps: int, dt_ns: int, bounds, diag, n_dof: int = 2):
        self.n_steps, self.dt_ns, self.bounds, self.diag = n_steps, dt_ns, bounds, diag
        self.D = n_dof
        self.dec = {
            "state": state_decoder(n_dof),
            "stiffness": stiffness_decoder(n_dof),
            "command": command_decoder(n_dof),
            "desired": point_decoder(n_dof),
            "clock": clock_decoder(),
        }

    def assemble(self, verifier, w, job, report: bool):
        """Return the checked trajectory of ``job``'s report and its per-step records.

        Raises ReportRejected if the report cannot be the rollout sent, MessageError while
        recorded messages are missing.
        """
        final, rows = job.data["report"]
        verdict = verifier.check_layout(rows, final)
        if not verdict.ok:
            raise verdict.error
        sch, records = job.schedules, {"t": verdict.stamps.tolist()}
        if w.recorded:
            records, sch = self.collect(w, job, rows, verdict.stamps, sch, report)
        x, v, a = verifier.states(rows[None], final[None])
        error = verifier.dynamics_errors(sch, x, v, a)[0]
        if error is not None:
            raise error
        return Trajectory(x=x, v=v, a=a, K=sch.K, x_ref=sch.x_ref), records

    def collect(self, w, job, rows: np.ndarray, stamps: np.ndarray, sch, report: bool):
        """Return the per-step records ({key: [bytes] * N, "t": stamps}) and schedules to check.

        ``report``: count what disagrees (once, on the last try).
        """
        N, D = self.n_steps, (rows.shape[1] - 1) // 3
        reject = self.diag.reject if report else (lambda category, reason: None)
        records = {"t": stamps.tolist()}
        step_of = {t: i for i, t in enumerate(records["t"])}
        if "state" in w.recorded:
            expect = np.column_stack(
                [
                    np.full(N, float(job.rollout_id)),
                    np.arange(N, dtype=float),
                    rows[:, : 1 + 2 * D],
                ]
            )
            records["state"] = self._matching(w, job, "state", expect, reject, None)
        if "command" in w.recorded:
            expect = np.column_stack([rows[:, 1 + 2 * D :], np.zeros((N, 6 - D))])
            records["command"] = self._matching(w, job, "command", expect, reject, step_of)
        if "stiffness" in w.recorded:
            K, records["stiffness"] = self._stiffness(w, reject)
            sch = replace(sch, K=K)
        if "desired" in w.recorded:
            x_ref, records["desired"] = self._desired(w, step_of, reject)
            sch = replace(sch, x_ref=x_ref)
        return records, sch

    def _matching(self, w, job, key: str, expect, reject, step_of) -> list[bytes]:
        """Return per step the first recorded ``key`` message equal to ``expect[step]``.

        ``step_of`` maps a stamp to its step; None: the message carries (rollout id, step).
        """
        N, raw = self.n_steps, w.raw[key]
        stamps, vals, errors = self.dec[key].decode_many(raw)
        for _i, exc in errors:
            reject(f"{key}_layout", str(exc))
        if step_of is None:
            mine = np.flatnonzero(vals[:, 0] == job.rollout_id)
            steps = vals[mine, 1]
            ok = (steps >= 0) & (steps < N) & (steps == np.floor(steps))
            mine, steps = mine[ok], steps[ok].astype(int)
        else:
            pairs = [(j, step_of[t]) for j, t in enumerate(stamps.tolist()) if t in step_of]
            mine = np.array([j for j, _ in pairs], int)
            steps = np.array([i for _, i in pairs], int)
        chosen, conflicts = match_steps(vals[mine], steps, expect)
        for i in steps[conflicts].tolist():
            reject(
                f"{key}_conflict",
                f"{w.topics[key]} message for step {i} of rollout {job.rollout_id} "
                "differs from its rollout/done",
            )
        missing = int(np.count_nonzero(chosen < 0))
        if missing:
            raise MessageError(f"{missing} of {N} {key} messages missing")
        return [raw[j] for j in mine[chosen].tolist()]

    def _desired(self, w, step_of: dict, reject):
        """Return x_d (1, N, D) and the messages of the recorded desired topic (by stamp)."""
        N, raw = self.n_steps, w.raw["desired"]
        stamps, vals, errors = self.dec["desired"].decode_many(raw)
        for _i, exc in errors:
            reject("desired_layout", str(exc))
        out: list = [None] * N
        in_range = np.all(np.isfinite(vals) & (np.abs(vals) <= self.bounds.max_position), axis=1)
        for j, (t, good) in enumerate(zip(stamps.tolist(), in_range.tolist())):
            i = step_of.get(t)
            if i is None:
                continue
            if not good:
                reject(
                    "desired_range",
                    f"desired at step {i} out of range: {vals[j, : self.D].tolist()}",
                )
            elif out[i] is None:
                out[i] = (vals[j], raw[j])
            elif not np.array_equal(out[i][0], vals[j]):
                # Our controller sends one per step: a second, different one is another publisher.
                raise MessageError(f"two different desired messages for step {i}")
        if any(c is None for c in out):
            raise MessageError(f"{sum(c is None for c in out)} desired messages missing")
        return np.array([c[0][: self.D] for c in out])[None], [c[1] for c in out]

    def _stiffness(self, w, reject):
        """Return K_t (1, N, D, D) and the messages of the recorded stiffness topic (in order)."""
        N, D, raw = self.n_steps, self.D, w.raw["stiffness"]
        _, k, errors = self.dec["stiffness"].decode_many(raw)
        for _i, exc in errors:
            reject("stiffness_layout", str(exc))
        bad = {i for i, _ in errors}
        square = k.reshape(-1, D, D)
        good = np.all(np.isfinite(k) & (np.abs(k) <= self.bounds.max_stiffness), axis=1) & np.all(
            square == square.transpose(0, 2, 1), axis=(1, 2)
        )
        for i in np.flatnonzero(~good):
            if int(i) not in bad:
                reject(
                    "stiffness_range",
                    f"stiffness {k[i].tolist()} is not a bounded symmetric matrix",
                )
        ok = np.flatnonzero(good)
        if ok.size != N:
            raise MessageError(f"{ok.size} of {N} stiffness messages recorded")
        return k[ok].reshape(1, N, D, D), [raw[i] for i in ok]

    def clocks(self, w, stamps: set[int], hi: int) -> list[tuple[int, bytes]]:
        """Return the worker's clock messages of this rollout (and the last of its previous one).

        The simulator publishes /clock exactly at the rollout's state stamps and at its end;
        any other time (a foreign publisher) is refused.  Later ones wait for the next rollout.
        """
        out, keep, lo = [], [], min(stamps)
        for b in w.clock_raw:
            try:
                ts = self.dec["clock"].decode(b)[0]
            except MessageError as exc:
                self.diag.reject("clock_layout", str(exc))
                continue
            if ts > hi:
                keep.append(b)
            elif ts in stamps or ts == w.prev_clock_end:
                out.append((ts, b))
            elif ts >= lo:  # inside this rollout but off its steps; older: an aborted attempt's
                self.diag.reject(
                    "clock_foreign",
                    f"{w.clock_topic} at {ts} ns is no step of rollout on {w.ns or '/'}",
                )
        w.clock_raw[:] = keep
        w.prev_clock_end = hi
        return sorted(out)
