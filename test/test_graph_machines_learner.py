"""The learner's state machines without ROS.

cpi2_ros.graph.scheduler, verifier, recorder and learner_epochs: an engine rollout is
accepted bit for bit, perturbed ones are refused; the scheduler queues, re-runs and times
out; the recorder commits bags, history and checkpoint.
"""

import json
import subprocess
import sys

import numpy as np
import pytest

from cpi2_ros.core.experiment import Session
from cpi2_ros.core.settings import load_settings, n_steps
from cpi2_ros.graph.learner_epochs import EpochBook
from cpi2_ros.graph.protocol import NS
from cpi2_ros.graph.recorder import EpochRecorder, RunFolderError, rollout_records
from cpi2_ros.graph.scheduler import Job, RolloutScheduler
from cpi2_ros.graph.verifier import ReportVerifier, match_steps

PURE = [
    "cpi2_ros.graph.scheduler",
    "cpi2_ros.graph.verifier",
    "cpi2_ros.graph.recorder",
    "cpi2_ros.graph.learner_epochs",
]


@pytest.mark.slow
def test_the_machines_import_no_rclpy():
    """In a fresh interpreter, importing the machines loads neither rclpy nor the ROS layer.

    (Message schemas do come in, through the bag writer: cpi2_ros.bags names its types.)
    """
    code = (
        "import sys\n"
        f"import {', '.join(PURE)}\n"
        "bad = [m for m in sys.modules\n"
        "       if m.split('.')[0] == 'rclpy' or m.startswith('cpi2_ros.ros')]\n"
        "assert 'rclpy' not in sys.modules and not bad, bad\n"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr


@pytest.fixture(scope="module")
def session():
    s = load_settings(
        "via-points",
        None,
        {"experiment": {"seeds": 1, "seed_offset": 0, "rollouts": 30, "algorithms": ["cpi2"]}},
    )
    return Session(s, "cpi2", [0])


def _verifier(session):
    s = session.settings
    dt_ns = int(round(s["plant"]["dt"] * NS))
    return ReportVerifier(
        session.policy, session.plant, session.x0, session.v0, n_steps(s), dt_ns, 1e5
    )


def _reports(session, thetas, t0_ns=0):
    """Engine rollouts of ``thetas`` as rollout/done rows and final states."""
    tr = session.run(thetas)
    N, dt = tr.a.shape[1], session.settings["plant"]["dt"]
    t = (t0_ns + np.arange(N) * int(round(dt * NS))) / NS
    rows = [np.column_stack([t, tr.x[b, :N], tr.v[b, :N], tr.a[b]]) for b in range(len(thetas))]
    finals = [np.concatenate([tr.x[b, -1], tr.v[b, -1]]) for b in range(len(thetas))]
    return tr, rows, finals


# the policies sent, given as schedules, as schedules and parameters (a report equal to their
# core rollout skips the deviation checks), or as parameters only (schedules made if needed)
HOW = ("schedules", "both", "thetas")


def _check(ver, rows, finals, thetas, how):
    schedules = None if how == "thetas" else ver.schedules(thetas)
    return ver.check(rows, finals, schedules, None if how == "schedules" else thetas)


@pytest.mark.parametrize("how", HOW)
def test_the_verifier_accepts_engine_rollouts_bit_for_bit(session, how):
    ver = _verifier(session)
    thetas = session.learner.mean[0] + 0.1 * np.random.default_rng(1).standard_normal((4, 50))
    tr, rows, finals = _reports(session, thetas, 5 * NS)
    verdicts = _check(ver, rows, finals, thetas, how)
    assert all(v.ok for v in verdicts)
    for b, v in enumerate(verdicts):
        for name in ("x", "v", "a", "K", "x_ref"):
            assert np.array_equal(getattr(v.trajectory, name)[0], getattr(tr, name)[b]), name
        assert v.stamps[0] == 5 * NS and np.all(np.diff(v.stamps) == ver.dt_ns)
    assert np.array_equal(
        session.task.step_costs(verdicts[2].trajectory)[0], session.task.step_costs(tr[2:3])[0]
    )


def test_batched_schedules_equal_single_ones(session):
    ver = _verifier(session)
    thetas = session.learner.mean[0] + np.random.default_rng(2).standard_normal((5, 50))
    batch = ver.schedules(thetas)
    for b in range(5):
        one = ver.schedules(thetas[b : b + 1])
        assert np.array_equal(batch.K[b], one.K[0]) and np.array_equal(
            batch.x_ref[b], one.x_ref[0]
        )


@pytest.mark.parametrize(
    "perturb, category",
    [
        (lambda r, f: r[100].__setitem__(5, r[100, 5] * (1 + 1e-6)), "command_mismatch"),
        (lambda r, f: r[100].__setitem__(1, r[100, 1] + 1e-6), "command_mismatch"),
        (lambda r, f: f.__setitem__(2, f[2] + 1e-6), "plant_mismatch"),
        (
            lambda r, f: r[[10, 11]].__class__ and r.__setitem__([10, 11], r[[11, 10]]),
            "done_report",
        ),
        (lambda r, f: r.__setitem__((50, 3), np.nan), "done_report"),
    ],
    ids=["command", "state", "final_state", "step_order", "nan"],
)
@pytest.mark.parametrize("how", HOW)
def test_the_verifier_refuses_a_perturbed_rollout(session, perturb, category, how):
    ver = _verifier(session)
    thetas = session.learner.mean[0][None].repeat(3, 0)
    _, rows, finals = _reports(session, thetas)
    perturb(rows[1], finals[1])
    verdicts = _check(ver, rows, finals, thetas, how)
    assert [v.ok for v in verdicts] == [True, False, True]
    assert verdicts[1].error.category == category


@pytest.mark.parametrize("how", HOW)
def test_the_verifier_refuses_the_rollout_of_another_policy(session, how):
    ver = _verifier(session)
    thetas = session.learner.mean[0][None].repeat(2, 0)
    _, rows, finals = _reports(session, thetas)
    other = thetas.copy()
    other[1, 3] += 1e-3
    verdicts = _check(ver, rows, finals, other, how)
    assert verdicts[0].ok and verdicts[1].error.category == "command_mismatch"


@pytest.mark.parametrize("how", HOW)
def test_the_verifier_accepts_a_report_a_few_ulps_off(session, how):
    """Another implementation's last bits: not the core's rollout, within the tolerance."""
    ver = _verifier(session)
    thetas = session.learner.mean[0][None].repeat(2, 0)
    tr, rows, finals = _reports(session, thetas)
    rows[1][40, 5] = np.nextafter(rows[1][40, 5], np.inf)
    verdicts = _check(ver, rows, finals, thetas, how)
    assert verdicts[0].ok and verdicts[1].ok
    assert verdicts[1].trajectory.a[0, 40, 0] == rows[1][40, 5] != tr.a[1, 40, 0]
    for name in ("K", "x_ref"):
        assert np.array_equal(getattr(verdicts[1].trajectory, name)[0], getattr(tr, name)[1])


def test_the_verifier_refuses_short_reports(session):
    ver = _verifier(session)
    _, rows, finals = _reports(session, session.learner.mean)
    v = ver.check([rows[0][:-1]], finals, ver.schedules(session.learner.mean))[0]
    assert not v.ok and v.error.category == "done_report" and "steps" in str(v.error)


def test_match_steps_takes_the_first_agreeing_message_per_step():
    expect = np.arange(8.0).reshape(4, 2)
    values = np.array([[0, 1], [9, 9], [2, 3], [2, 3], [6, 7]], float)
    steps = np.array([0, 1, 1, 1, 3])
    chosen, conflicts = match_steps(values, steps, expect)
    assert chosen.tolist() == [0, 2, -1, 4] and conflicts.tolist() == [1]


# ---------------------------------------------------------------- scheduler


def _jobs(n, epoch=0):
    return [Job(epoch, k, np.zeros(3)) for k in range(n)]


def test_the_scheduler_fills_idle_workers_then_queues_behind_running_ones():
    s = RolloutScheduler(2, n_steps=10, dt_ns=2, rollout_timeout=5.0)
    s.add(_jobs(5))
    sends = s.dispatch(0.0, lambda w: True)
    assert [(a.worker, a.job.index, a.queued, a.rollout_id) for a in sends] == [
        (0, 0, False, 1),
        (1, 1, False, 2),
        (0, 2, True, 3),
        (1, 3, True, 4),
    ]
    assert sends[2].job.reach == sends[0].job.reach + 12 * 2
    # one job left for two workers: it waits for whichever is free first
    assert s.dispatch(0.1, lambda w: True) == []
    s.finished(s.current(1), 1.0, 1.0)
    assert s.current(1).index == 3 and s.current(1).started == 1.0
    s.finished(s.current(1), 1.0, 2.0)
    (a,) = s.dispatch(2.0, lambda w: True)
    assert (a.worker, a.job.index, a.queued) == (1, 4, False)


def test_the_scheduler_sends_only_to_ready_workers_and_without_pipeline_never_queues():
    s = RolloutScheduler(3, 10, 2, 5.0, pipeline=False)
    s.add(_jobs(6))
    sends = s.dispatch(0.0, lambda w: w != 1)
    assert [(a.worker, a.queued) for a in sends] == [(0, False), (2, False)]
    assert len(s.queue) == 4 and s.current(1) is None


def test_the_scheduler_asks_no_worker_when_nothing_is_left_to_send():
    s = RolloutScheduler(3, 10, 2, 5.0, pipeline=False)
    asked = []

    def ready(w):
        asked.append(w)
        return True

    assert s.dispatch(0.0, ready) == [] and asked == []
    s.add(_jobs(1))
    (a,) = s.dispatch(0.0, ready)
    assert a.worker == 0 and asked == [0]  # the last job sent: workers 1 and 2 are not asked


def test_a_rerun_goes_first_with_a_new_id_and_moves_the_floor():
    s = RolloutScheduler(1, 10, 2, 5.0)
    s.add(_jobs(3))
    first, queued = s.dispatch(0.0, lambda w: True)
    s.release(first.job, 1.0, rerun=True)  # refused report: the queued one runs now
    assert s.current(0) is queued.job and s.reruns == 1
    assert s.t_floor == first.job.reach + NS
    s.finished(queued.job, 1.0, 2.0)
    (again, *_) = s.dispatch(2.0, lambda w: True)
    assert again.job is first.job and again.job.attempts == 2 and again.rollout_id == 3
    assert again.t_floor == s.t_floor


def test_a_silent_worker_is_abandoned_and_its_jobs_rerun():
    s = RolloutScheduler(2, 10, 2, rollout_timeout=10.0)
    for _ in range(3):
        s.stall.observe(0.04)  # measured: 20 x the median, 0.8 s, doubling per re-run
    s.add(_jobs(4))
    s.dispatch(0.0, lambda w: True)
    s.touch(1, 0.7)  # worker 1 is alive
    assert s.stalls(0.5) == []
    (st,) = s.stalls(0.9)
    assert (st.worker, st.job.index, st.limit) == (0, 0, 0.8)
    assert s.current(0) is None and s.queued(0) is None
    assert [j.index for j in s.queue] == [0, 2, 3] and s.reruns == 2
    assert s.stalls(1.4, skip=lambda job: True) == []
    sends = s.dispatch(2.0, lambda w: w == 0)
    assert sends[0].job.index == 0 and sends[0].job.attempts == 2 and not sends[0].queued
    s.touch(1, 3.4)
    assert s.stalls(3.5) == []  # 1.5 s of the re-run's 1.6 s
    assert [(x.worker, x.job.index, x.limit) for x in s.stalls(3.7)] == [(0, 0, 1.6)]


def test_abandon_requeues_queued_and_current_in_order():
    s = RolloutScheduler(1, 10, 2, 5.0)
    s.add(_jobs(3))
    s.dispatch(0.0, lambda w: True)
    s.abandon(0)
    assert [j.index for j in s.queue] == [0, 1, 2] and s.idle() is False
    assert s.current(0) is None


# ---------------------------------------------------------------- epochs and recorder


def test_epochs_tell_once_all_rollouts_are_in_any_order(session, tmp_path):
    s = Session(session.settings, "cpi2", [0])
    ver = _verifier(s)
    book = EpochBook(s)
    jobs = book.next_jobs(ver)
    assert len(jobs) == 10 and book.next_jobs(ver) == []  # pending until told
    ev, costs = None, {}
    for job in reversed(jobs):
        traj = s.run(job.theta[None])
        traj = type(traj)(traj.x, traj.v, traj.a, job.schedules.K, job.schedules.x_ref)
        costs[job.index] = float(s.task.total_cost(traj)[0])
        ev = book.take(job, s.feedback(traj)[0], traj, ver)
    assert ev is not None and ev.index == -1 and s.learner.rollouts_used == 10
    assert book.epochs[0].costs == [costs[k] for k in range(10)]  # each rollout's own cost
    assert list(book.finalizable()) == []  # the evaluation is not in
    book.take(ev, None, s.run(ev.theta[None]), ver)
    (ep,) = list(book.finalizable())
    cost, ok, mean = book.result(ep)
    assert np.isfinite(cost) and book.all_finalized()
    rec = EpochRecorder(tmp_path, {"algorithm": "cpi2"})
    rec.open(0, [("/rollout/done", "std_msgs/msg/Float64MultiArray", "reliable")])
    rec.write(0, [("/rollout/done", b"\x00\x01\x00\x00", 10)])
    line, ck = book.files(ep, {"next_rollout_id": 12, "t_floor": 7, "stats": {}, "settings": {}})
    rec.finish(0, [], {"noiseless_cost": cost}, line, ck)
    rec.wait()
    assert (tmp_path / "bags" / "epoch_0000.mcap").exists()
    assert json.loads((tmp_path / "history.jsonl").read_text())["noiseless_cost"] == [cost]
    saved = json.loads((tmp_path / "checkpoint.json").read_text())
    assert (saved["epoch"], saved["next_rollout_id"], saved["t_floor"]) == (0, 12, 7)
    with pytest.raises(RunFolderError):
        EpochRecorder(tmp_path, {}).refuse_old_run()
    loaded, lines = EpochRecorder(tmp_path, {}).load_checkpoint({})
    assert loaded["epoch"] == 0 and [ln["epoch"] for ln in lines] == [0]
    with pytest.raises(RunFolderError):
        EpochRecorder(tmp_path, {}).load_checkpoint({"other": 1})
    rec.close()


def test_rollout_records_interleave_steps_and_clocks_in_time_order():
    recs = rollout_records(
        [("/policy", b"p"), ("/start", b"s")],
        [10, 12],
        [("/state", [b"a", b"b"])],
        [(9, b"c0"), (12, b"c2"), (14, b"c4")],
        "/clock",
        ("/done", b"d"),
        2,
    )
    assert [(t, d) for _, d, t in recs] == [
        (10, b"p"),
        (10, b"s"),
        (9, b"c0"),
        (10, b"a"),
        (12, b"c2"),
        (12, b"b"),
        (14, b"c4"),
        (14, b"d"),
    ]


def test_the_recorder_writes_a_chunk_each_time_it_holds_flush_bytes(tmp_path):
    """Rollouts are flushed each FLUSH_BYTES; the finished bag has one chunk per flush.

    The default (unindexed) layout holds every message until the bag is finished, so that it
    can write them in log-time order; the flushes still mark where its chunks end.
    """
    from cpi2_ros.bags import bag_summary
    from cpi2_ros.graph.recorder import FLUSH_BYTES

    rec = EpochRecorder(tmp_path, {"algorithm": "cpi2"})
    rec.open(0, [("/rollout/done", "std_msgs/msg/Float64MultiArray", "reliable")])
    payload = b"\x00\x01\x00\x00" + bytes(FLUSH_BYTES // 3)  # three rollouts fill a chunk
    for i in range(7):
        rec.write(0, [("/rollout/done", payload, 10 + i)])
    partial = bag_summary(tmp_path / "bags" / "epoch_0000.mcap.partial")
    assert partial["message_count"] == 0  # held for the log-time sort
    rec.finish(0, [], {}, '{"epoch": 0}\n', "{}")
    rec.wait()
    done = bag_summary(tmp_path / "bags" / "epoch_0000.mcap")
    assert done["complete"] and done["chunk_count"] == 3 and done["message_count"] == 7
    rec.close()


def test_a_report_equal_to_the_core_rollout_skips_the_deviation_checks(session, monkeypatch):
    ver = _verifier(session)
    if not ver.rerun:
        pytest.skip("needs numba (the core's rollout is then the kernel's)")
    thetas = session.learner.mean[0] + 0.1 * np.random.default_rng(4).standard_normal((3, 50))
    _, rows, finals = _reports(session, thetas)
    monkeypatch.setattr(ver, "schedules", lambda th: pytest.fail("schedules computed"))
    monkeypatch.setattr(ver, "dynamics_errors", lambda *a: pytest.fail("deviations computed"))
    assert all(v.ok for v in ver.check(rows, finals, None, thetas))


def test_reports_checked_against_their_core_rollouts_get_the_same_verdicts(session):
    ver = _verifier(session)
    if not ver.rerun:
        pytest.skip("needs numba (the core's rollout is then the kernel's)")
    thetas = session.learner.mean[0] + 0.1 * np.random.default_rng(5).standard_normal((4, 50))
    _, rows, finals = _reports(session, thetas, 3 * NS)
    rows[1] = rows[1].copy()
    rows[1][7, -1] += 1e-3  # a command off the impedance law
    rows[2] = rows[2].copy()
    rows[2][9, 0] += 1e-6  # a step out of time
    cores = ver.expect(thetas)
    with_cores = ver.check(rows, finals, None, thetas, cores)
    without = ver.check(rows, finals, None, thetas)
    assert [v.ok for v in with_cores] == [True, False, False, True]
    for a, b in zip(with_cores, without):
        assert a.ok == b.ok and np.array_equal(a.stamps, b.stamps)
        if a.ok:
            for name in ("x", "v", "a", "K", "x_ref"):
                got, want = getattr(a.trajectory, name), getattr(b.trajectory, name)
                assert got.shape == want.shape and got.tobytes() == want.tobytes(), name
        else:
            assert a.error.category == b.error.category and str(a.error) == str(b.error)
    assert ver.match_core(rows[0], finals[0], cores[3]) is None  # another rollout's
