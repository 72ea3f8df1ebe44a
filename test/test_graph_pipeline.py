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


def learn_without_dds(settings, algorithm, seed, workers, schedules=True):
    """Drive the learner's and the workers' machines as the nodes do; return the session.

    ``schedules=False``: the jobs carry the core's rollouts (``EpochBook.expect``) and the
    reports are checked against them, as the learner node does with a rollout queue.
    """
    session = Session(settings, algorithm, [seed])
    N = session.policy.basis.n_steps
    dt_ns = int(round(settings["plant"]["dt"] * NS))
    verifier = ReportVerifier(
        session.policy, session.plant, session.x0, session.v0, N, dt_ns, Bounds().max_acceleration
    )
    book = EpochBook(session, schedules)
    sched = RolloutScheduler(workers, N, dt_ns, 10.0, pipeline=False)
    pairs = [machines(settings) for _ in range(workers)]

    def hand_out(jobs):
        book.expect(jobs, verifier)
        sched.add(jobs)

    hand_out(book.next_jobs(verifier))
    now, checked, costs = 0.0, 0, []
    while not (session.done() and book.all_finalized() and sched.idle()):
        sends = sched.dispatch(now, lambda i: True)
        assert sends, "nothing to run before the session is done"
        for send in sends:
            sim, ctl = pairs[send.worker]
            job = send.job
            assert (job.core is not None) == (not schedules and verifier.rerun)
            assert ctl.policy(*policy_record(session, job.theta, send.rollout_id)) == []
            final, rows = run_rollout(sim, ctl, send, N)
            (verdict,) = verifier.check(
                [rows], [final], [job.schedules], job.theta[None], [job.core]
            )
            assert verdict.ok, verdict.error
            checked += 1
            values = session.feedback(verdict.trajectory)[0]
            now += 0.01
            sched.raise_floor(int(verdict.stamps[-1]) + 2 * dt_ns)
            sched.finished(job, 0.01, now)
            evaluation = book.take(job, values, verdict.trajectory, verifier)
            if evaluation is not None:
                hand_out([*book.next_jobs(verifier), evaluation])
            for ep in book.finalizable():
                costs.append(ep.costs)
    return session, checked, costs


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
    session, checked, _ = learn_without_dds(settings, algorithm, seed, workers)
    ref = Session(settings, algorithm, [seed]).run_all().result()
    got = session.result()
    assert checked == rollouts + len(ref["eval_rollouts"])  # every rollout and evaluation
    assert got["eval_rollouts"] == ref["eval_rollouts"]
    assert np.array_equal(got["noiseless_cost"], ref["noiseless_cost"])
    assert np.array_equal(got["final_errors"], ref["final_errors"])
    assert n_dof(settings) == (3 if config else 2)


@pytest.mark.parametrize("algorithm", ["cpi2", "power"])
def test_learning_against_the_core_rollouts_equals_the_core(algorithm):
    """With the core's rollouts handed out per epoch, the results and costs are the core's."""
    rollouts, seed = 20, 5
    overrides = {"experiment": {"seeds": 1, "seed_offset": seed, "rollouts": rollouts}}
    settings = load_settings("via-points", None, overrides)
    session, checked, costs = learn_without_dds(settings, algorithm, seed, 2, schedules=False)
    ref_session = Session(settings, algorithm, [seed])
    ref = ref_session.run_all().result()
    got = session.result()
    assert checked == rollouts + len(ref["eval_rollouts"])
    assert np.array_equal(got["noiseless_cost"], ref["noiseless_cost"])
    assert np.array_equal(got["final_errors"], ref["final_errors"])
    assert got["final_mean"] == ref["final_mean"]
    # each epoch's rollout costs: the task's total cost of each rollout, run on its own
    replay = Session(settings, algorithm, [seed])
    for epoch_costs in costs:
        thetas = replay.learner.ask()[0]
        trajs = [replay.run(th[None]) for th in thetas]
        assert epoch_costs == [float(replay.task.total_cost(t)[0]) for t in trajs]
        replay.learner.tell(np.array([replay.feedback(t)[0] for t in trajs])[None])
    assert len(costs) == len(ref["eval_rollouts"])
