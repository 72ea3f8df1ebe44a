"""Workers on another host, for real: two network namespaces joined by a veth pair.

The learner runs in one namespace, two hand-started workers (a simulator and a controller
each) in the other, with ``ROS_AUTOMATIC_DISCOVERY_RANGE=SUBNET`` and Fast DDS restricted to
UDPv4 (``scripts/two_hosts.py``): every policy, start and report crosses the veth, none goes
through shared memory.  The run must give the in-process results.  Creating namespaces needs
root; elsewhere the test is skipped and says why.
"""

from __future__ import annotations

import importlib.util
import subprocess
from pathlib import Path

import numpy as np
import pytest

from graph_util import fresh_domain_id

pytestmark = pytest.mark.slow  # network namespaces and processes

ROOT = Path(__file__).resolve().parents[1]
ROLLOUTS, SEED, N = 20, 3, 250


def _two_hosts():
    spec = importlib.util.spec_from_file_location("two_hosts", ROOT / "scripts" / "two_hosts.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def th():
    mod = _two_hosts()
    try:
        with mod.two_namespaces():
            pass
    except mod.NamespaceError as exc:
        pytest.skip(f"network namespaces cannot be created here: {exc}")
    return mod


def test_learner_and_two_workers_in_two_network_namespaces(th, tmp_path):
    from cpi2_ros.core.experiment import one_seed

    r = th.run_two_hosts(
        tmp_path, workers=2, rollouts=ROLLOUTS, seed=SEED, domain=fresh_domain_id()
    )
    assert r["status"] == 0, "\n".join(r["tail"])
    ref = one_seed("via-points", "cpi2", ROLLOUTS, SEED)["noiseless_cost"][0]
    np.testing.assert_allclose(r["noiseless_cost"], ref, rtol=1e-9, atol=0)
    # both remote workers ran rollouts; their reports came over the veth (one report is N x 7
    # doubles)
    assert all(n > 0 for n in r["rollouts_per_worker"].values()), r["rollouts_per_worker"]
    reports = sum(r["rollouts_per_worker"].values())
    assert reports >= ROLLOUTS
    assert r["veth_bytes_into_learner_ns"] >= reports * N * 7 * 8, r
    print(
        {
            k: r[k]
            for k in ("steps_per_s", "netem", "veth_bytes_into_learner_ns", "rollouts_per_worker")
        }
    )
    assert not subprocess.run(
        ["ip", "netns", "list"], capture_output=True, text=True
    ).stdout.count(r["learner_ns"])
