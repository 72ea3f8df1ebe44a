"""End-to-end tests of the ROS 2 graph: equality with the in-process engine, bags, the graph."""

from __future__ import annotations

import json
import re
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

from graph_util import (
    BIN,
    STALL_S,
    Output,
    cpi2,
    cpi2_run,
    fresh_domain_id,
    inprocess_result,
    rclpy_context,
    reap,
    ros_env,
    run_args,
)

pytestmark = pytest.mark.graph  # every test here starts ROS 2 nodes
ROOT = Path(__file__).resolve().parents[1]
ROLLOUTS, SEED, N = 20, 3, 250


def readme_table(marker: str) -> list[list[str]]:
    """Return the rows of the README table between ``<!-- marker -->`` and its end, unquoted.

    The end is ``<!-- /marker -->``; backticks are stripped.
    """
    text = (ROOT / "README.md").read_text()
    block = text.split(f"<!-- {marker} -->")[1].split(f"<!-- /{marker} -->")[0]
    rows = [
        [c.strip().strip("`") for c in line.strip().strip("|").split("|")]
        for line in block.strip().splitlines()
        if line.startswith("|")
    ]
    return [r for r in rows[2:]]  # skip header and rule


@pytest.fixture(scope="module")
def graph_run(tmp_path_factory):
    """One `cpi2 run` (20 rollouts, seed 3), to its end."""
    out = tmp_path_factory.mktemp("graph") / "run"
    code, stdout = cpi2_run("--rollouts", str(ROLLOUTS), "--seed", str(SEED), "--out", str(out))
    assert code == 0, stdout
    return {"out": out, "stdout": stdout}


@pytest.fixture(scope="module")
def graph_snapshot(tmp_path_factory):
    """Return what a probe node sees of a running graph.

    The run (long enough: a few seconds of discovery on a loaded machine) is stopped once discovery
    has converged, or after STALL_S.
    """
    out = tmp_path_factory.mktemp("graph") / "snapshot"
    domain = fresh_domain_id()
    snapshot = {}
    with rclpy_context(domain) as node:  # the probe first, so that its own discovery has begun
        proc = cpi2(
            "run",
            "--rollouts",
            "2005",
            "--out",
            str(out),
            "--domain-id",
            str(domain),
            "--quiet",
            domain_id=domain,
        )
        try:
            expected = {row[0]: row[1] for row in readme_table("topics")}
            end = time.monotonic() + STALL_S
            while time.monotonic() < end and proc.poll() is None:
                names = {
                    n.lstrip("/") if ns == "/" else f"{ns}/{n}"
                    for n, ns in node.get_node_names_and_namespaces()
                }
                topics = {t: tuple(ty) for t, ty in node.get_topic_names_and_types()}
                if {
                    "simulator",
                    "impedance_controller",
                    "learner",
                } <= names and "/learning/noiseless_cost" in topics:
                    # discovery converges endpoint by endpoint: keep the latest full view, and
                    # stop once it shows the README's topics
                    snapshot = {"nodes": names - {node.get_name()}, "topics": topics}
                    if {t: ty[0] for t, ty in topics.items()} == expected:
                        break
                time.sleep(0.05)
        finally:
            reap(proc)
    return snapshot


def test_graph_equals_inprocess(graph_run):
    """Noiseless costs through the graph equal the in-process engine's to 1e-9 at every epoch."""
    from cpi2_ros.core.experiment import Session
    from cpi2_ros.core.settings import load_settings

    res = json.loads((graph_run["out"] / "results.json").read_text())
    r = res["algorithms"]["cpi2"]
    s = load_settings(
        "via-points",
        overrides={
            "experiment": {
                "seeds": 1,
                "seed_offset": SEED,
                "rollouts": ROLLOUTS,
                "algorithms": ["cpi2"],
            }
        },
    )
    ref = Session(s, "cpi2", [SEED]).run_all().result()
    assert r["eval_rollouts"] == ref["eval_rollouts"] == [10, 15, 20]
    np.testing.assert_allclose(r["noiseless_cost"], ref["noiseless_cost"], rtol=1e-9, atol=0)
    assert res["settings"] == json.loads(json.dumps(s))
    assert "wrote" in graph_run["stdout"]


def test_one_bag_per_epoch_readable_by_rosbags(graph_run):
    """Every epoch bag opens with rosbags: one policy, start and report per rollout."""
    from rosbags.rosbag2 import Reader

    bags = sorted((graph_run["out"] / "bags").glob("*.mcap"))
    assert [b.name for b in bags] == ["epoch_0000.mcap", "epoch_0001.mcap", "epoch_0002.mcap"]
    assert not list((graph_run["out"] / "bags").glob("*.partial"))
    for e, bag in enumerate(bags):
        rollouts = (10 if e == 0 else 5) + 1  # exploration rollouts + the noiseless evaluation
        with Reader(bag) as reader:
            counts = {c.topic: c.msgcount for c in reader.connections}
        assert counts["/rollout/done"] == counts["/policy"] == counts["/rollout/start"] == rollouts
        assert counts["/learning/noiseless_cost"] == 1
        # the default recording: each step's messages rebuilt from the reports; no /clock
        for topic in ("/state", "/command", "/stiffness", "/desired"):
            assert counts[topic] == rollouts * 250, (topic, counts)
        assert "/clock" not in counts


def test_bag_numbers_are_what_the_learner_used(graph_run):
    """Decoding the last bag's evaluation rollout with rosbags gives back its noiseless cost."""
    from rosbags.highlevel import AnyReader

    from cpi2_ros.core.engine import Trajectory, command_deviation
    from cpi2_ros.core.policies import build_policy
    from cpi2_ros.core.settings import load_settings
    from cpi2_ros.core.tasks import make_task
    from cpi2_ros.core.validation import validate_policy
    from msg_helpers import unpack_record

    bag = graph_run["out"] / "bags" / "epoch_0002.mcap"
    with AnyReader([bag]) as reader:
        msgs = {}
        for conn, _, raw in reader.messages():
            msgs.setdefault(conn.topic, []).append(reader.deserialize(raw, conn.msgtype))
    done = msgs["/rollout/done"][-1]  # the evaluation runs last in its epoch
    # read with rosbags alone: the head before data_offset, then the labelled (steps, 7) rows
    assert done.layout.data_offset == 7
    assert [(d.label, d.size, d.stride) for d in done.layout.dim] == [
        ("step", N, 7 * N),
        ("t,x,y,vx,vy,ax,ay", 7, 7),
    ]
    final = np.asarray(done.data[:7])
    rows = np.asarray(done.data[7:]).reshape(N, 7)
    assert final[1] == 0 and final[2] == N  # status ok, N steps
    assert np.all(np.diff(np.rint(rows[:, 0] * 1e9)) == 2_000_000)  # one dt apart
    x = np.concatenate([rows[:, 1:3], final[None, 3:5]])[None]
    a = rows[None, :, 5:7]
    # K_t and x_d of the evaluation rollout's own policy message; the commands must follow from
    # them
    kind, fields = unpack_record(msgs["/policy"][-1])
    assert int(fields["rollout_id"][0]) == int(final[0])
    checked = validate_policy(
        kind, {k: v for k, v in fields.items() if k not in ("token", "check")}
    )
    policy = build_policy(kind, checked["structure"])
    sch = policy.schedules(policy.join(checked["params"])[None])
    v = np.concatenate([rows[:, 3:5], final[None, 5:7]])[None]
    assert command_deviation(sch, policy.kappa, x, v, a)[0] == 0.0
    task = make_task(load_settings("via-points"))
    cost = task.total_cost(Trajectory(x=x, v=v, a=a, K=sch.K, x_ref=sch.x_ref))[0]
    recorded = msgs["/learning/noiseless_cost"][0].data
    res = json.loads((graph_run["out"] / "results.json").read_text())
    assert recorded == res["algorithms"]["cpi2"]["noiseless_cost"][0][-1]
    assert cost == pytest.approx(recorded, rel=1e-12)


def test_graph_matches_readme_tables(graph_snapshot):
    """Rclpy's graph API shows exactly the nodes, topics and types of the README's tables."""
    snap = graph_snapshot
    assert snap, "the graph was never fully discovered"
    topics = {row[0]: row[1] for row in readme_table("topics")}
    nodes = {row[0].lstrip("/") for row in readme_table("nodes")}
    assert snap["nodes"] == nodes
    assert {t: ty[0] for t, ty in snap["topics"].items()} == topics


@pytest.mark.parametrize(
    "node", ["simulator_node", "impedance_controller_node", "learner_node", "worker"]
)
def test_node_runs_alone_with_parameters(node, tmp_path):
    """Check that each console script starts alone with -p overrides and stops on SIGINT.

    ``worker``: both nodes in one process, each taking the parameters it declares.
    """
    param = {
        "simulator_node": "mass:=2.5",
        "impedance_controller_node": "max_stiffness:=900.0",
        "learner_node": f"out_dir:={tmp_path / 'alone'}",
        "worker": "mass:=2.5",
    }[node]
    expect = {
        "simulator_node": ["m=2.5"],
        "impedance_controller_node": ["waiting for a policy"],
        "learner_node": [str(tmp_path / "alone")],
        "worker": [
            "[worker_7.simulator]: point mass m=2.5",
            "[worker_7.impedance_controller]: waiting for a policy on /worker_7/policy",
        ],
    }[node]
    ns = ["-r", "__ns:=/worker_7"] if node == "worker" else []
    p = subprocess.Popen(
        [str(BIN / node), "--ros-args", *ns, "-p", param],
        env=ros_env(fresh_domain_id()),
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    output = Output(p)
    try:  # until it has said what it runs with (a loaded machine takes longer to start it)
        while (
            not all(e in "".join(output.lines) for e in expect)
            and time.monotonic() - output.last < STALL_S
        ):
            time.sleep(0.05)
        time.sleep(0.5)
        assert p.poll() is None
    finally:
        reap(p)
    out = output.wait()
    assert all(e in out for e in expect), out
    assert p.returncode == 0, out
    assert "Traceback" not in out


@pytest.mark.parametrize(
    "node,param,reason",
    [
        ("simulator_node", "dt:=-1.0", "dt"),
        ("simulator_node", "x0:=[0.0]", "x0"),
        ("simulator_node", "field_width:=0.0", "field"),
        ("simulator_node", "field_push:=[1.0]", "field_push"),
        ("learner_node", "algorithm:=sgd", "algorithm"),
        ("learner_node", "seed:=-4", "seed"),
        ("learner_node", "record:=['odometry']", "record"),
        ("learner_node", "record:=['state','command','odometry']", "record"),
        ("simulator_node", "step_reliability:=sometimes", "step_reliability"),
        ("impedance_controller_node", "step_reliability:=RELIABLE", "step_reliability"),
        ("worker", "dt:=-1.0", "dt"),
        ("worker", "step_reliability:=sometimes", "step_reliability"),
    ],
)
def test_bad_node_parameter_is_one_clear_line(node, param, reason):
    """A bad parameter stops the node with a one-line reason and status 2, no traceback."""
    p = subprocess.run(
        [str(BIN / node), "--ros-args", "-p", param],
        env=ros_env(fresh_domain_id()),
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert p.returncode == 2, p.stdout + p.stderr
    assert "Traceback" not in p.stderr
    fatal = [line for line in p.stderr.splitlines() if "FATAL" in line]
    assert len(fatal) == 1 and re.search(reason, fatal[0]), p.stderr


EVERYTHING = ["state", "command", "clock", "stiffness", "desired"]


@pytest.mark.slow
@pytest.mark.parametrize(
    "task,algorithm,rollouts,record",
    [
        ("via-points", "pi2", 15, None),
        ("via-points", "power", 8, None),
        ("via-gains", "cpi2", 15, EVERYTHING),
    ],
)
def test_every_algorithm_and_task_through_the_graph(task, algorithm, rollouts, record, tmp_path):
    """PI² (per-DoF DMP), PoWER (an epoch per rollout) and via-gains give the in-process numbers.

    The via-gains run records every per-step topic, and its cost then uses the recorded K_t.
    """
    from rosbags.rosbag2 import Reader

    out = tmp_path / "run"
    options = ["--task", task, "--algorithm", algorithm, "--rollouts", str(rollouts)]
    record_options = ["--record", *record] if record else []
    code, stdout = cpi2_run(*options, "--seed", "2", "--out", str(out), *record_options)
    assert code == 0, stdout
    # the workers offered the per-step topics reliably only when the learner recorded them
    offer = json.loads((out / "run.json").read_text())["step_reliability"]
    assert offer == ("reliable" if record else "best_effort")
    r = json.loads((out / "results.json").read_text())["algorithms"][algorithm]
    ref = inprocess_result(rollouts, 2, algorithm, task)
    assert r["eval_rollouts"] == ref["eval_rollouts"]
    np.testing.assert_allclose(r["noiseless_cost"], ref["noiseless_cost"], rtol=1e-9, atol=0)
    bags = sorted((out / "bags").glob("*.mcap"))
    assert len(bags) == len(ref["eval_rollouts"])
    with Reader(bags[-1]) as reader:
        counts = {c.topic: c.msgcount for c in reader.connections}
    steps = counts["/rollout/done"] * N
    if record:
        assert (
            counts["/state"]
            == counts["/command"]
            == counts["/stiffness"]
            == counts["/desired"]
            == steps
        )
        assert (
            counts["/clock"] == steps + counts["/rollout/done"]
        )  # one per state, one at each rollout's end
    else:  # rebuilt from the reports: one of each per step, no /clock
        assert counts["/state"] == counts["/command"] == counts["/desired"] == steps
        assert counts["/stiffness"] == steps and "/clock" not in counts


def test_simulator_node_field_is_the_core_plant(tmp_path):
    """Check that the simulator steps exactly like the core plant, force field included.

    It is started with the launcher's parameters for the coupling task.
    """
    import rclpy
    from rclpy.context import Context
    from rclpy.parameter import Parameter

    from cpi2_ros.core.engine import plant_from_settings
    from cpi2_ros.core.settings import load_settings
    from cpi2_ros.graph.rollout_guard import start_record
    from cpi2_ros.ros.launcher import worker_commands
    from cpi2_ros.ros.simulator_node import SimulatorNode

    s = load_settings("coupling")
    argv = dict(worker_commands(s, "", False))["worker_simulator"]
    params = [a.split(":=", 1) for a in argv if ":=" in a and not a.startswith("__")]
    overrides = [Parameter(k, value=yaml.safe_load(v)) for k, v in params]
    ctx = Context()
    rclpy.init(context=ctx, domain_id=fresh_domain_id())
    try:
        node = SimulatorNode(context=ctx, parameter_overrides=overrides)
        core = plant_from_settings(s)
        assert node.field is not None and node.field.params == core.field.params
        rng = np.random.default_rng(0)
        x, v = np.array([0.9, 0.93]), np.zeros(2)
        token = node.get_parameter("run_token").value
        assert node.machine.start(start_record(token, 1, 1000, 0, 0))[-1][0] == "state"
        for a in rng.normal(0, 20, (200, 2)):
            node.machine.xv = (*x, *v)
            got = node.machine.command(node.machine.t_ns, list(a))
            xn, vn = core.step(x, v, a)
            assert list(got) == [*xn, *vn]
            x, v = xn, vn
        node.destroy_node()
    finally:
        rclpy.shutdown(context=ctx)


def test_coupling_task_through_the_graph_equals_reproduce(tmp_path):
    """Check `cpi2 run --task coupling --rollouts 60 --seed 3` against `cpi2 reproduce`.

    The noiseless costs agree: the force field acts in the simulator node as in the engine, and the
    learner checks every report against it.
    """
    out, domain = tmp_path / "run", fresh_domain_id()
    proc = cpi2(*run_args(60, 3, out, domain, "--task", "coupling"), domain_id=domain)
    try:
        stdout, _ = proc.communicate(timeout=240)
    finally:
        reap(proc)
    assert proc.returncode == 0, stdout
    ref = subprocess.run(
        [
            str(BIN / "cpi2"),
            "reproduce",
            "--task",
            "coupling",
            "--algorithms",
            "cpi2",
            "--seeds",
            "1",
            "--seed-offset",
            "3",
            "--rollouts",
            "60",
            "--out",
            str(tmp_path / "ref"),
            "--quiet",
        ],
        capture_output=True,
        text=True,
        timeout=240,
    )
    assert ref.returncode == 0, ref.stderr
    got = json.loads((out / "results.json").read_text())
    want = json.loads((tmp_path / "ref" / "results.json").read_text())
    g, w = got["algorithms"]["cpi2"], want["algorithms"]["cpi2"]
    assert g["eval_rollouts"] == w["eval_rollouts"] and len(g["eval_rollouts"]) == 11
    np.testing.assert_allclose(g["noiseless_cost"], w["noiseless_cost"], rtol=1e-9, atol=0)
    assert got["settings"] == want["settings"] and got["settings"]["plant"]["field"]["push"] == [
        0.0,
        4.0,
    ]
    assert (tmp_path / "ref" / "fig2_coupling.png").is_file()
