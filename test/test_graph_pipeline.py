"""A whole learning run through the graph's machines, without DDS, equals the core's run.

The learner's machines (:class:`EpochBook`, :class:`RolloutScheduler`, :class:`ReportVerifier`)
hand each rollout to a worker's machines (:class:`ControllerMachine` and
:class:`SimulatorMachine`, stepping in lockstep); the reports they produce are checked and
told to the learner as the learner node does.  The noiseless costs and the final mean equal
``Session.run_all()`` bit for bit, with one worker and with two.
"""

import numpy as np
import pytest

from cpi2_ros.core.experiment import Session
from cpi2_ros.core.settings import load_settings, n_dof
from cpi2_ros.core.validation import Bounds
from cpi2_ros.graph.learner_epochs import EpochBook
from cpi2_ros.graph.protocol import DONE_OK, NS
from cpi2_ros.graph.scheduler import RolloutScheduler
from cpi2_ros.graph.verifier import ReportVerifier
from test_worker_machines import PRESETS, lockstep, machines, policy_record


def run_rollout(sim, ctl, send, n):
    """Run the rollout of ``send`` on one worker's machines; return (final, rows) of its report."""
    events = lockstep(sim, ctl, send.rollout_id, n, int(send.queued), send.t_floor)
    (_, rid, status, final, rows, steps), *_ = [e for e in events if e[0] == "done"]
    assert (rid, status, steps) == (send.rollout_id, DONE_OK, n)
    return np.array(final), np.array(rows).reshape(n, -1)


def learn_without_dds(settings, algorithm, seed, workers):
    """Drive the learner's and the workers' machines as the nodes do; return the session."""
    session = Session(settings, algorithm, [seed])
    N = session.policy.basis.n_steps
    dt_ns = int(round(settings["plant"]["dt"] * NS))
    verifier = ReportVerifier(
        session.policy, session.plant, session.x0, session.v0, N, dt_ns, Bounds().max_acceleration
    )
    book = EpochBook(session)
    sched = RolloutScheduler(workers, N, dt_ns, 10.0, pipeline=False)
    pairs = [machines(settings) for _ in range(workers)]
    sched.add(book.next_jobs(verifier))
    now, checked = 0.0, 0
    while not (session.done() and book.all_finalized() and sched.idle()):
        sends = sched.dispatch(now, lambda i: True)
        assert sends, "nothing to run before the session is done"
        for send in sends:
            sim, ctl = pairs[send.worker]
            assert ctl.policy(*policy_record(session, send.job.theta, send.rollout_id)) == []
            final, rows = run_rollout(sim, ctl, send, N)
            (verdict,) = verifier.check([rows], [final], [send.job.schedules])
            assert verdict.ok, verdict.error
            checked += 1
            values = session.feedback(verdict.trajectory)[0]
            now += 0.01
            sched.raise_floor(int(verdict.stamps[-1]) + 2 * dt_ns)
            sched.finished(send.job, 0.01, now)
            evaluation = book.take(send.job, values, verdict.trajectory, verifier)
            if evaluation is not None:
                sched.add([*book.next_jobs(verifier), evaluation])
            for _ep in book.finalizable():
                pass
    return session, checked


@pytest.mark.parametrize(
    "workers, algorithm, config",
    [
        (1, "cpi2", None),
        (2, "cpi2", None),
        (2, "power", None),
        (1, "pi2", None),
        (2, "cpi2", PRESETS / "via-points-3d.yaml"),
    ],
    ids=["cpi2-1w", "cpi2-2w", "power-2w", "pi2-1w", "cpi2-3d-2w"],
)
def test_learning_through_the_machines_equals_the_core(workers, algorithm, config):
    rollouts, seed = 20, 3
    overrides = {"experiment": {"seeds": 1, "seed_offset": seed, "rollouts": rollouts}}
    settings = load_settings("via-points", config, overrides)
    session, checked = learn_without_dds(settings, algorithm, seed, workers)
    ref = Session(settings, algorithm, [seed]).run_all().result()
    got = session.result()
    assert checked == rollouts + len(ref["eval_rollouts"])  # every rollout and evaluation
    assert got["eval_rollouts"] == ref["eval_rollouts"]
    assert np.array_equal(got["noiseless_cost"], ref["noiseless_cost"])
    assert np.array_equal(got["final_errors"], ref["final_errors"])
    assert n_dof(settings) == (3 if config else 2)
