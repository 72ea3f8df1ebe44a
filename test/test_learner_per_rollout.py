"""The learner's per-rollout shortcuts give what the longer way gives, bit for bit.

No node and no DDS: the policy record and start of a rollout (``rollout_messages``, the
records of a batch of jobs made at once and completed with each attempt's rollout id), and a
rollout's cost taken from the per-step costs the learner was told (``EpochBook.rollout_cost``).
"""

from types import SimpleNamespace

import numpy as np
import pytest

from cpi2_ros.core.engine import Trajectory, run_policy
from cpi2_ros.core.experiment import Session
from cpi2_ros.core.policies import policy_fields
from cpi2_ros.core.settings import load_settings
from cpi2_ros.graph.learner_epochs import EpochBook
from cpi2_ros.graph.rollout_guard import policy_check, start_record
from cpi2_ros.graph.scheduler import Job
from cpi2_ros.ros.learner_files import prepare_records, rollout_messages
from msg_helpers import RecordDecoder, RecordEncoder, start_decoder
from msg_helpers.codec import encode, pack_record

TOKEN = 987654321


@pytest.mark.parametrize("algorithm", ["cpi2", "pi2"])  # a C-DMP and a DMP record
def test_rollout_messages_are_the_policy_fields_record(algorithm):
    s = Session(load_settings("via-points"), algorithm, [3])
    node = SimpleNamespace(
        session=s,
        p=SimpleNamespace(run_token=TOKEN),
        n_steps=s.policy.basis.n_steps,
        _policy_enc=RecordEncoder(),
        _start_enc=start_decoder(),
    )
    dec = RecordDecoder()
    thetas = s.learner.ask()[0]
    jobs = [Job(0, k, theta) for k, theta in enumerate(thetas)]
    prepare_records(node, jobs[1:])  # one batch; the first job's record is made when sent
    for k, theta in enumerate(thetas):
        rid = 40 + k
        send = SimpleNamespace(job=jobs[k], rollout_id=rid, t_floor=7 * k, queued=k % 2)
        policy, start = rollout_messages(node, send)
        want = policy_fields(s.policy, theta, rid)
        want["token"] = np.array([float(TOKEN)])
        want["check"] = np.array([policy_check(TOKEN, want, s.policy.kind)])
        assert policy == RecordEncoder().encode(s.policy.kind, want)
        again = SimpleNamespace(job=jobs[k], rollout_id=rid + 1000, t_floor=0, queued=0)
        rerun = policy_fields(s.policy, theta, rid + 1000)  # a re-run: the same job, a new id
        rerun["token"] = want["token"]
        rerun["check"] = np.array([policy_check(TOKEN, rerun, s.policy.kind)])
        assert rerun["check"] != want["check"]
        assert rollout_messages(node, again)[0] == RecordEncoder().encode(s.policy.kind, rerun)
        kind, got = dec.decode(policy)
        assert kind == s.policy.kind and list(got) == list(want)
        assert all(got[n].tobytes() == want[n].tobytes() for n in want)
        assert dec.decode(encode(pack_record(s.policy.kind, want)))[1].keys() == got.keys()
        numbers = start_decoder().decode(start)[1].tolist()
        assert numbers == list(start_record(TOKEN, rid, node.n_steps, 7 * k, k % 2))


@pytest.mark.parametrize(
    "preset,algorithm",
    [
        ("via-points", "cpi2"),
        ("via-points", "power"),  # rewards: the cost is computed from the trajectory
        ("coupling", "cpi2"),
        ("via-gains", "pi2"),
    ],
)
def test_rollout_cost_is_the_tasks_total_cost(preset, algorithm):
    s = Session(load_settings(preset), algorithm, [5])
    book = EpochBook(s)
    thetas = s.learner.ask()[0]
    traj = run_policy(s.policy, thetas, s.plant, s.x0, s.v0, s.engine)
    for b in range(len(thetas)):
        one = Trajectory(**{k: None if f is None else f[b : b + 1] for k, f in vars(traj).items()})
        values = s.feedback(one)[0]
        assert book.rollout_cost(values, one) == float(s.task.total_cost(one)[0])
