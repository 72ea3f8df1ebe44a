"""The graph in D = 1 and D = 3: the in-process numbers, and bags sized and labelled by D.

``cpi2 run`` with the via-points presets of one and three dimensions equals the in-process run
of the same seed to 1e-9; every message of its bags decodes with rosbags, with D coordinates
(the unused vector components 0).  A D the messages cannot carry is refused in one line.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from graph_util import communicate, cpi2, fresh_domain_id, reap

pytestmark = pytest.mark.graph
ROOT = Path(__file__).resolve().parents[1]
PRESETS = {
    1: ROOT / "config/presets/via-points-1d.yaml",
    3: ROOT / "config/presets/via-points-3d.yaml",
}
ROLLOUTS, SEED, N = 20, 2, 250
LABELS = {1: "rollout_id,step,t,x,vx", 3: "rollout_id,step,t,x,y,z,vx,vy,vz"}


def _run(tmp_path, D, *extra) -> tuple[Path, str, int]:
    out = tmp_path / f"run{D}"
    domain = fresh_domain_id()
    proc = cpi2(
        "run", "--task", "via-points", "--algorithm", "cpi2", "--rollouts", str(ROLLOUTS),
        "--seed", str(SEED), "--config", str(PRESETS[D]), "--out", str(out),
        "--domain-id", str(domain), *extra, domain_id=domain,
    )  # fmt: skip
    try:
        stdout = communicate(proc)
    finally:
        reap(proc)
    return out, stdout, proc.returncode


def _reference(D):
    from cpi2_ros.core.experiment import Session
    from cpi2_ros.core.settings import load_settings

    s = load_settings(
        "via-points",
        config=PRESETS[D],
        overrides={"experiment": {"seeds": 1, "seed_offset": SEED, "rollouts": ROLLOUTS}},
    )
    return Session(s, "cpi2", [SEED]).run_all().result()


def _messages(out: Path):
    from rosbags.highlevel import AnyReader

    bags = sorted((out / "bags").glob("*.mcap"))
    assert bags and not list((out / "bags").glob("*.partial"))
    with AnyReader(bags) as reader:
        for con, _t, raw in reader.messages():
            yield con.topic, reader.deserialize(raw, con.msgtype)


@pytest.mark.parametrize(
    "D, record",
    [
        (1, ()),
        (3, ()),
        (3, ("--record", "rollout", "state", "command", "stiffness", "desired")),
        (3, ("--worker-kind", "engine")),
    ],
    ids=["1d", "3d", "3d-subscribed", "3d-engine"],
)
def test_graph_in_d_dimensions_equals_inprocess(tmp_path, D, record):
    out, stdout, code = _run(tmp_path, D, *record)
    assert code == 0, stdout
    r = json.loads((out / "results.json").read_text())["algorithms"]["cpi2"]
    ref = _reference(D)
    assert r["eval_rollouts"] == ref["eval_rollouts"]
    np.testing.assert_allclose(r["noiseless_cost"], ref["noiseless_cost"], rtol=1e-9, atol=0)
    np.testing.assert_allclose(r["final_errors"], ref["final_errors"], rtol=1e-9, atol=0)

    counts: dict[str, int] = {}
    for topic, m in _messages(out):
        counts[topic] = counts.get(topic, 0) + 1
        if topic == "/state":
            assert m.layout.dim[0].label == LABELS[D] and len(m.data) == 3 + 2 * D
        elif topic == "/stiffness":
            assert [d.size for d in m.layout.dim] == [D, D]
            K = np.asarray(m.data).reshape(D, D)
            assert np.array_equal(K, K.T) and np.all(np.linalg.eigvalsh(K) >= 0)
        elif topic in ("/command", "/desired"):
            v = m.accel.linear if topic == "/command" else m.point
            xyz = np.array([v.x, v.y, v.z])
            assert np.all(np.isfinite(xyz)) and np.all(xyz[D:] == 0)
    reports = counts["/rollout/done"]
    for topic in ("/state", "/command", "/stiffness", "/desired"):
        assert counts[topic] == reports * N, (topic, counts)


def test_a_dimension_the_messages_cannot_carry_is_refused(tmp_path):
    cfg = tmp_path / "four.yaml"
    cfg.write_text(
        "demo: {start: [0, 0, 0, 0], goal: [1, 1, 1, 1], jitter: [0.05, 0.02, 0.03, 0.01]}\n"
        "plant: {x0: [0, 0, 0, 0], v0: [0, 0, 0, 0]}\n"
        "task: {via_points: [[0.4, 0.2, 0.5, 0.1], [0.6, 0.8, 0.7, 0.9]]}\n"
    )
    from cpi2_ros.core.settings import load_settings

    assert len(load_settings("via-points", config=cfg)["demo"]["start"]) == 4  # the core takes it
    domain = fresh_domain_id()
    proc = cpi2(
        "run", "--rollouts", "10", "--config", str(cfg), "--out", str(tmp_path / "r"),
        "--domain-id", str(domain), domain_id=domain,
    )  # fmt: skip
    try:
        stdout = communicate(proc)
    finally:
        reap(proc)
    assert proc.returncode == 2, stdout
    lines = [ln for ln in stdout.splitlines() if ln.strip()]
    assert len(lines) == 1 and "D = 4" in lines[0] and "1, 2, 3" in lines[0], stdout
    assert not (tmp_path / "r" / "bags").exists()
