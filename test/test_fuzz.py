"""Fuzzing the running graph: bad messages on every topic must change nothing.

A ``cpi2 run`` (160 rollouts, seed 3) runs in its own domain.  Once the learner has printed its
first epoch (or 2 s after the start), ``test/fuzz_graph.py`` publishes 300 generated bad
messages over 4 s from a process of its own (its token-carrying policies once it has seen the
learner's third policy, later if need be), and a monitor node in this process records every
message on ``/command``, ``/state`` and ``/diagnostics`` with its publisher's GID, mapped to a
node name through the graph API (a SingleThreadedExecutor: the EventsExecutor cannot deliver
message info).  Then:

* the run exits 0, no node process crashed, and the noiseless costs equal the in-process
  reference to 1e-9;
* every command the controller published is finite and within ``max_acceleration``, and answers
  a state the simulator published;
* every state the simulator published is finite and within bounds, and each step follows from
  the previous state and the *controller's* command for it (so the simulator never stepped on a
  fuzzer's command);
* the nodes' diagnostics counted rejections in many categories (with ``--verify-senders``, the
  learner's ``untrusted_publisher`` among them).

It runs three times: as ``cpi2 run`` does by default, with ``--verify-senders``, and with
``--record state command``.

``CPI2_FUZZ_SKIP=cat1,cat2`` leaves fuzzer categories out (``python test/fuzz_graph.py --list``),
to check the rest while a known fault is open.

Over 500 lines: the monitor node and the checks of a fuzzed run's every message, used by both
modes, and the offline check of the fuzzer's rules.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from cpi2_ros.graph.protocol import NS
from graph_util import (
    STALL_S,
    Output,
    communicate,
    cpi2,
    fresh_domain_id,
    inprocess_result,
    rclpy_context,
    reap,
    ros_env,
    run_args,
)

pytestmark = pytest.mark.graph  # every test here starts ROS 2 nodes
ROOT = Path(__file__).resolve().parents[1]
FUZZER = ROOT / "test" / "fuzz_graph.py"
ROLLOUTS, SEED, N = 160, 3, 250  # long enough (several seconds) to overlap the fuzzer
MAX_ACCEL, MAX_POS, MAX_VEL = 1.0e5, 100.0, 1000.0
OWNERS = {"/command": "impedance_controller", "/state": "simulator"}
GRAPH_NODES = {"simulator", "impedance_controller", "learner"}


class Monitor:
    """Return raw subscriptions keeping (publisher gid, bytes) of each message, and gid -> node."""

    def __init__(self, node):
        from geometry_msgs.msg import AccelStamped
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
        from std_msgs.msg import Float64MultiArray, String

        self.node = node
        self.executor = SingleThreadedExecutor(context=node.context)
        self.executor.add_node(node)

        # deep enough for a whole run: the graph outpaces this Python monitor, whose queue must not
        # drop; the per-step topics best effort, which matches their offer either way
        # (step_reliability),
        # /diagnostics reliable as it is offered (each message counts)
        def qos(reliability):
            return QoSProfile(
                history=HistoryPolicy.KEEP_LAST,
                depth=50000,
                reliability=reliability,
                durability=DurabilityPolicy.VOLATILE,
            )

        self.types = {
            "/command": AccelStamped,
            "/state": Float64MultiArray,
            "/diagnostics": String,
        }
        offers = {
            "/command": ReliabilityPolicy.BEST_EFFORT,
            "/state": ReliabilityPolicy.BEST_EFFORT,
            "/diagnostics": ReliabilityPolicy.RELIABLE,
        }
        self.msgs: dict[str, list[tuple[bytes, bytes]]] = {t: [] for t in self.types}
        self.gid_node: dict[bytes, str] = {}
        # Polled, not executor-dispatched: taking a message straight off the handle is several
        # times cheaper, and this monitor must keep up with the lockstep loop's two messages per
        # step.
        self.subs = []
        for topic, typ in self.types.items():
            sub = node.create_subscription(
                typ, topic, lambda *_: None, qos(offers[topic]), raw=True
            )
            node._subscriptions.remove(sub)  # hidden from the executor: drain() takes its messages
            self.subs.append((sub, self.msgs[topic]))
        self._last_refresh = 0.0

    def close(self) -> None:
        """Destroy the hidden subscriptions (``destroy_node`` only destroys those in its list)."""
        for sub, _ in self.subs:
            sub.destroy()
        self.executor.shutdown()

    def drain(self) -> None:
        for sub, out in self.subs:
            with sub.handle:
                while (got := sub.handle.take_message(sub.msg_type, True)) is not None:
                    data, info = got
                    gid = info.get("publisher_gid") if info else None
                    out.append((bytes(gid["data"]) if gid else b"", data))

    def refresh(self) -> None:
        self._last_refresh = time.monotonic()
        for topic in self.types:
            for i in self.node.get_publishers_info_by_topic(topic):
                if i.node_name != "_NODE_NAME_UNKNOWN_":
                    self.gid_node[bytes(i.endpoint_gid)] = i.node_name

    def spin(self, seconds: float) -> None:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self.drain()
            self.executor.spin_once(timeout_sec=0.001)
            if time.monotonic() - self._last_refresh > 0.5:
                self.refresh()

    def decoded(self, topic: str):
        """[(node name or '?', message)] of ``topic``."""
        from rclpy.serialization import deserialize_message

        typ = self.types[topic]
        out = []
        for g, b in self.msgs[topic]:
            try:
                out.append((self.gid_node.get(g, "?"), deserialize_message(b, typ)))
            except Exception:  # noqa: BLE001 - the fuzzer's undecodable bytes
                if self.gid_node.get(g) is not None and self.gid_node[g] != "fuzzer":
                    raise
        return out


def _crash_report(out: Path, lines: list[str]) -> str:
    tb = []
    for log in sorted((out / "logs").glob("*.log")):
        text = log.read_text(errors="replace")
        if "Traceback" in text:
            tb.append(f"--- {log.name}\n" + text[text.index("Traceback") :][:3000])
    return "\n".join(lines[-40:]) + "\n" + "\n".join(tb)


@dataclass
class FuzzedRun:
    """What a ``cpi2 run`` under fuzzing left: its process and output, the fuzzer, the monitor."""

    out: Path
    proc: subprocess.Popen
    lines: list[str]
    finished: bool
    fuzzer: subprocess.Popen
    fuzz_err: str
    mon: Monitor
    runtime: float


def _fuzzer_argv(domain: int, skip: str, summary: Path) -> list[str]:
    """Return the fuzzer's command line: 300 bad messages over 4 s, its summary in ``summary``."""
    return [
        sys.executable,
        str(FUZZER),
        "--domain-id",
        str(domain),
        "--count",
        "300",
        "--seed",
        "0",
        "--duration",
        "4",
        "--skip",
        skip,
        "--out",
        str(summary),
    ]


def _run_under_fuzzing(tmp_path: Path, extra: list[str]) -> FuzzedRun:
    """Run ``cpi2 run ... extra`` with the fuzzer and the monitor; reap every process."""
    domain = fresh_domain_id()
    out = tmp_path / "run"
    skip = os.environ.get("CPI2_FUZZ_SKIP", "")
    fuzzer = proc = None
    try:
        with rclpy_context(domain) as node:
            # the monitor and the fuzzer first: the run takes a few seconds, and the fuzzer, which
            # waits for the graph's first state and policy, needs about as long to start
            mon = Monitor(node)
            t0 = time.monotonic()
            fuzzer = subprocess.Popen(
                _fuzzer_argv(domain, skip, tmp_path / "fuzz.json"),
                env=ros_env(domain),
                stdout=subprocess.DEVNULL,
                stderr=subprocess.PIPE,
                text=True,
            )
            proc = cpi2(*run_args(ROLLOUTS, SEED, out, domain, *extra), domain_id=domain)
            output = Output(proc)
            try:  # as long as the run makes progress (prints its epochs)
                while proc.poll() is None and time.monotonic() - output.last < STALL_S:
                    mon.spin(0.1)
                mon.spin(0.3)
            finally:
                mon.close()
        finished = proc.poll() is not None
        fuzz_err = fuzzer.communicate(timeout=STALL_S)[1]
    finally:
        reap(*(p for p in (fuzzer, proc) if p is not None))
    if finished:
        output.wait()  # the last lines
    lines = [ln.rstrip("\n") for ln in output.lines]
    runtime = time.monotonic() - t0
    return FuzzedRun(out, proc, lines, finished, fuzzer, fuzz_err, mon, runtime)


def _check_the_fuzzer_did_its_part(run: FuzzedRun, summary: Path) -> dict:
    """Assert the fuzzer sent every category while the graph ran; return its summary."""
    assert run.finished, f"cpi2 run printed nothing for {STALL_S:g} s under fuzzing\n" + "\n".join(
        run.lines[-40:]
    )
    assert run.fuzzer.returncode == 0, run.fuzz_err
    fz = json.loads(summary.read_text())
    assert fz["sent"] >= 200 and not fz["categories_missing"], fz
    assert fz["graph_seen"]["states"] > 0 and fz["graph_seen"]["token_known"], fz
    # each reader the rejections are counted at took the fuzzer's messages before the timed ones
    unconfirmed = [t for t, s in fz["readers_confirmed_s"].items() if s is None]
    assert not unconfirmed, f"no graph node rejected a probe on {unconfirmed}: {fz}"
    # the policies that reach the controller's validators and rollout-id check carry the token
    assert not fz["tokened_missing"], (
        f"policies never sent with the run's token: {fz['tokened_missing']} "
        f"(usable after {fz['token_usable_after_s']} s; graph seen {fz['graph_seen']})"
    )
    return fz


def _check_the_run_is_clean(run: FuzzedRun) -> dict:
    """Assert the run exited 0, no node crashed, and the reference costs; return results.json."""
    report = _crash_report(run.out, run.lines)
    assert run.proc.returncode == 0, (
        f"cpi2 run exited with {run.proc.returncode} under fuzzing\n{report}"
    )
    restarts = [ln for ln in run.lines if "restarting it" in ln]
    assert not restarts, f"node processes crashed under fuzzing: {restarts}\n{report}"
    res = json.loads((run.out / "results.json").read_text())
    np.testing.assert_allclose(
        res["algorithms"]["cpi2"]["noiseless_cost"],
        inprocess_result(ROLLOUTS, SEED)["noiseless_cost"],
        rtol=1e-9,
        atol=0,
    )
    return res


def _controller_commands(mon: Monitor) -> tuple[dict, np.ndarray]:
    """Return the controller's commands by stamp, and all of them; assert they are sane."""
    commands = defaultdict(list)  # stamp -> [(ax, ay)] from the controller
    foreign_commands = 0
    for who, m in mon.decoded("/command"):
        if who == OWNERS["/command"]:
            commands[m.header.stamp.sec * NS + m.header.stamp.nanosec].append(
                (m.accel.linear.x, m.accel.linear.y)
            )
        else:
            foreign_commands += 1
    ctl = np.array([a for v in commands.values() for a in v])
    assert len(ctl) >= 4 * N, f"the monitor (a sample) saw only {len(ctl)} controller commands"
    assert np.all(np.isfinite(ctl)) and np.abs(ctl).max() <= MAX_ACCEL
    assert foreign_commands > 0, (
        "the monitor did not see the fuzzer's commands (is the GID mapping working?)"
    )
    return commands, ctl


def _simulator_states(mon: Monitor) -> np.ndarray:
    """Return the simulator's states (rows of the state message); assert they are sane."""
    states = np.array(
        [list(m.data) for who, m in mon.decoded("/state") if who == OWNERS["/state"]]
    )
    assert len(states) >= 4 * N, f"the monitor (a sample) saw only {len(states)} simulator states"
    assert np.all(np.isfinite(states))
    assert np.abs(states[:, 3:5]).max() <= MAX_POS and np.abs(states[:, 5:7]).max() <= MAX_VEL
    return states


def _reported_stamps(out: Path) -> set[int]:
    """Return the stamps of every step the bags' ``rollout/done`` reports hold."""
    from cpi2_ros.bags import read_raw
    from msg_helpers.raw import DoneDecoder

    reports, reported = DoneDecoder(N), set()
    for bag in sorted((out / "bags").glob("*.mcap")):
        for topic, _type, _t, data in read_raw(bag):
            if topic == "/rollout/done":
                reported.update(int(round(t * NS)) for t in reports.decode(data)[3][:, 0])
    return reported


def _check_commands_answer_states(
    commands: dict, states: np.ndarray, out: Path, dt_ns: int
) -> int:
    """Assert the controller answered only the simulator's steps; return the steps judged.

    The monitor joins after the first rollouts, and on a saturated machine even its deep queue
    can miss a burst of states (the publishers keep 1000): judge the commands it could have
    judged, against the step grid of every simulator rollout it saw.  A rollout whose states the
    monitor missed altogether is on the grid by its rollout/done report in the bags (an attempt
    aborted by the fuzzing has no report, but states the monitor saw).
    """
    stamps = {int(round(t * NS)) for t in states[:, 2]}
    grid = set()
    for row in states:
        t0 = int(round(row[2] * NS)) - int(row[1]) * dt_ns
        grid.update(range(t0, t0 + N * dt_ns, dt_ns))
    reported = _reported_stamps(out)
    grid |= reported
    # The monitor is a sample: it judges the part of the run after it joined. Discovering the
    # graph's endpoints can take seconds on a loaded machine, most of a run this fast (in CI its
    # first state once came with 5,254 of the run's 30,000 steps left). That part must hold at
    # least 10 rollouts' steps, and at least half of them must be checked below.
    joined = min(stamps)
    window = sum(1 for st in reported if st >= joined)
    assert window >= 10 * N, (
        f"the monitor joined too late: {window} reported steps after its first state"
    )
    answered = {st for st in commands if st >= joined}
    off = sorted(answered - grid)
    assert not off, (
        f"the controller answered states off every simulator rollout's steps: {off[:10]}"
    )
    assert len(answered & stamps) >= 0.9 * len(answered), "the monitor missed most states"
    return window


def _steps_checked(commands: dict, states: np.ndarray, plant: dict) -> tuple[int, int]:
    """Return how many steps the monitor could check, and how many did not follow a command.

    A step follows when it is the plant's step from the previous state under one of the
    controller's commands for that state.
    """
    from cpi2_ros.core.dynamics import point_mass_step_xy

    checked = mismatched = 0
    by_rollout = defaultdict(dict)
    for row in states:
        by_rollout[int(row[0])][int(row[1])] = row
    for steps in by_rollout.values():
        for k, row in steps.items():
            prev = steps.get(k - 1)
            if prev is None:
                continue
            answers = commands.get(int(round(prev[2] * NS)), [])
            if not answers:
                continue  # the monitor missed that command
            checked += 1
            ok = any(
                np.allclose(
                    point_mass_step_xy(
                        plant["mass"], plant["damping"], plant["dt"], *prev[3:7], a0, a1
                    ),
                    row[3:7],
                    rtol=1e-12,
                    atol=1e-15,
                )
                for a0, a1 in answers
            )
            mismatched += not ok
    return checked, mismatched


def _diagnostic_counts(mon: Monitor) -> dict:
    """Return node -> category -> the highest rejection count its diagnostics reported."""
    counts = defaultdict(dict)
    for who, m in mon.decoded("/diagnostics"):
        if who in GRAPH_NODES:
            d = json.loads(m.data)
            for cat, n in d["counts"].items():
                counts[d["node"]][cat] = max(counts[d["node"]].get(cat, 0), n)
    return counts


def _check_rejections(counts: dict, senders: str, out: Path) -> None:
    """Assert the nodes rejected (and counted) what the fuzzer sent, in many categories."""
    categories = {c for per in counts.values() for c in per}
    assert {"/simulator", "/impedance_controller", "/learner"} <= set(counts), dict(counts)
    assert {
        "policy_token",
        "policy_layout",
        "policy_stiffness",
        "policy_stale",
        "start_token",
        "start_layout",
        "command_stale",
        "state_layout",
    } <= categories, dict(counts)
    # state_order (a forged state of the current rollout with a wrong step) is not required: with
    # rollouts of about 60 ms, such a forgery often arrives after its rollout ended, and is then
    # refused as state_stale; 2 of about 5 runs here saw no state_order at all.
    if (
        senders == "recorded"
    ):  # the bags hold, per step, exactly the messages the reports agree with
        from cpi2_ros.bags import bag_summary

        in_bag = bag_summary(sorted((out / "bags").glob("*.mcap"))[-1])["counts"]
        assert in_bag["/state"] == in_bag["/command"] == in_bag["/rollout/done"] * N, in_bag
    if senders == "verified":
        assert counts["/learner"].get("untrusted_publisher", 0) > 0, dict(counts)
    assert len(categories) >= 12, dict(counts)


@pytest.mark.slow
@pytest.mark.parametrize("senders", ["any", "verified", "recorded"])
def test_graph_under_fuzzing_gives_the_reference_results(tmp_path, senders):
    """``any``: the default run; ``verified``: ``--verify-senders`` (the learner's GID check).

    ``recorded``: ``--record state command`` (the learner also takes the per-step topics, where the
    fuzzer's states and commands reach it, and cross-checks them with the reports).
    """
    extra = {
        "any": [],
        "verified": ["--verify-senders"],
        "recorded": ["--record", "state", "command"],
    }[senders]
    run = _run_under_fuzzing(tmp_path, extra)
    fz = _check_the_fuzzer_did_its_part(run, tmp_path / "fuzz.json")
    res = _check_the_run_is_clean(run)
    # what the controller commanded and what the simulator did
    commands, ctl = _controller_commands(run.mon)
    states = _simulator_states(run.mon)
    dt_ns = int(round(res["settings"]["plant"]["dt"] * NS))
    window = _check_commands_answer_states(commands, states, run.out, dt_ns)
    checked, mismatched = _steps_checked(commands, states, res["settings"]["plant"])
    print(
        f"monitor: {len(states)} states, {len(ctl)} commands, {checked} of {window} steps checked"
    )
    assert checked >= window // 2, (
        f"only {checked} of {window} steps could be checked (the monitor kept "
        f"{len(states)} states, {len(ctl)} commands)"
    )
    assert mismatched == 0, (
        f"{mismatched} of {checked} simulator steps did not follow the controller's command"
    )
    counts = _diagnostic_counts(run.mon)
    _check_rejections(counts, senders, run.out)
    summary = {
        "runtime_s": round(run.runtime, 1),
        "fuzz_sent": fz["sent"],
        "diagnostics": counts,
        "graph": res["graph"],
        "controller_commands_seen": len(ctl),
        "states_seen": len(states),
        "steps_checked": checked,
    }
    print(json.dumps(summary, indent=1))


def _load_fuzzer():
    """Import ``test/fuzz_graph.py`` as a module."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("fuzz_graph", FUZZER)
    fg = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(fg)
    return fg


def _mid_rollout(fz, token: int, rid: int, step: int, t: float) -> None:
    """Put the fuzzer where a run would be: the token known, rollout ``rid`` at ``step``."""
    from msg_helpers import make_state_msg

    fz.token, fz.policy_rid = token, rid
    kind, fields = fz.template()
    fz.policy_kind, fz.policy_fields = kind, fields
    fz.state = (rid, step, t, 0.3, 0.4, 1.0, -1.0)
    real = make_state_msg()
    for k in range(step + 1):
        m = make_state_msg()
        m.data = type(real.data)("d", [rid, k, t - (step - k) * 0.002, 0.3, 0.4, 1.0, -1.0])
        fz.history[rid].append(m)


def _policy_could_pass(msg, category: str, token: int, rid: int) -> None:
    """Assert a policy with the run's token is invalid, or for a rollout already passed."""
    from msg_helpers import MessageError, unpack_record

    from cpi2_ros.core.validation import Bounds, ValidationError, validate_policy

    try:
        kind_m, f = unpack_record(msg)
    except MessageError:
        return
    tok = f.pop("token", None)
    f.pop("check", None)
    if tok is None or tok.tolist() != [float(token)]:
        return
    try:
        checked = validate_policy(kind_m, f, Bounds())
    except ValidationError:
        return
    assert checked["rollout_id"] <= rid - 2, (category, checked["rollout_id"])


def _start_checked(msg, category: str, token: int) -> bool:
    """Assert a start passing the token and the check has n_steps out of range and no floor.

    True when it was such a start (it reached the range check).
    """
    from cpi2_ros.core.validation import Bounds
    from cpi2_ros.graph.rollout_guard import start_check

    d = list(msg.data)
    if not (
        len(d) == 6 and d[3] == token and d[4] <= 1 and d[5] == start_check(*d[3:4], *d[:3], d[4])
    ):
        return False
    assert not 1 <= d[1] <= Bounds().max_steps and d[2] == 0, (category, d)
    return True


def _command_could_pass(msg, category: str, awaited: int) -> None:
    """Assert a command stamped at (or just after) the awaited stamp is not finite and bounded."""
    from cpi2_ros.core.validation import Bounds, ValidationError, validate_command

    stamp = msg.header.stamp.sec * NS + msg.header.stamp.nanosec
    if awaited <= stamp <= awaited + 40 * 2_000_000:
        a = (msg.accel.linear.x, msg.accel.linear.y)
        try:
            validate_command(a, Bounds())
        except ValidationError:
            return
        raise AssertionError(f"{category}: a valid command {a} for the awaited stamp")


def _state_could_pass(msg, category: str, rid: int, step: int) -> None:
    """Assert a state of the current rollout at or after the awaited step is invalid."""
    import math

    from msg_helpers import MessageError, parse_state

    from cpi2_ros.core.validation import Bounds, ValidationError, validate_state

    try:
        parse_state(msg)
    except MessageError:
        return
    d = list(msg.data)
    r, k = int(d[0]), int(d[1])
    if (r == rid and step < k < N) or (rid < r < rid + 10**6 and 0 <= k < N):
        if not math.isfinite(d[2]) or abs(d[2]) > 1e12:
            return
        try:
            validate_state(d[3:5], d[5:7], Bounds())
        except ValidationError:
            return
        raise AssertionError(f"{category}: an acceptable state {d}")


def test_fuzzer_never_sends_a_message_a_correct_graph_could_accept():
    """Check the fuzzer's own guarantee offline against the real validators, on 6000 messages.

    With the run's token known and a rollout in progress: token-carrying policies are invalid or
    for a rollout already passed; token-carrying starts have an n_steps out of range and no time
    floor; commands stamped at (or just after) the awaited stamp are non-finite or too large;
    states of the current rollout at or after the awaited step are invalid (or carry no usable
    t).
    """
    import random

    fg = _load_fuzzer()
    fz = fg.Fuzzer(fresh_domain_id(), seed=1)
    try:
        token, rid, step, t = 123456789, 40, 117, 13.5
        _mid_rollout(fz, token, rid, step, t)
        awaited = int(round(t * NS))
        rng = random.Random(0)
        seen = set()
        checked_starts = 0
        for _ in range(6000):
            topic, category, _, _ = rng.choice(fg.CASES)
            msg = fg._maker(fz, topic, category)()
            seen.add(category)
            if isinstance(msg, bytes):
                continue
            if topic == "/policy":
                _policy_could_pass(msg, category, token, rid)
            elif topic == "/rollout/start":
                checked_starts += _start_checked(msg, category, token)
            elif topic == "/command" and category != "command_random":
                _command_could_pass(msg, category, awaited)
            elif topic == "/state" and category != "state_random":
                _state_could_pass(msg, category, rid, step)
        assert seen == set(fg.CATEGORIES)
        assert checked_starts > 0  # starts that pass the token and the check reach the range check
    finally:
        fz.close()


FLOOD_ROLLOUTS = 100


def test_graph_under_a_flood_of_mutated_copies_gives_the_reference_results(tmp_path):
    """``fuzz_graph.py --flood``.

    For 20 s, about 160 a second, copies of the graph's own messages on every topic with one field
    changed.  A 100-rollout run gives the in-process results; the copies of starts and policies are
    refused by their check values or rollout ids, and no rollout is aborted by one (its wall time
    against an undisturbed run: scripts/flood_bench.py).
    """
    domain, out = fresh_domain_id(), tmp_path / "run"
    summary = tmp_path / "flood.json"
    flood = subprocess.Popen(
        [
            sys.executable,
            str(FUZZER),
            "--domain-id",
            str(domain),
            "--flood",
            "20",
            "--rate",
            "160",
            "--seed",
            "1",
            "--out",
            str(summary),
        ],
        env=ros_env(domain),
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    proc = cpi2(*run_args(FLOOD_ROLLOUTS, SEED, out, domain), domain_id=domain)
    try:
        stdout = communicate(proc)
        _, flood_err = flood.communicate(timeout=STALL_S)
    finally:
        reap(flood, proc)
    assert proc.returncode == 0, _crash_report(out, stdout.splitlines())
    assert flood.returncode == 0, flood_err
    ref = inprocess_result(FLOOD_ROLLOUTS, SEED)["noiseless_cost"]
    res = json.loads((out / "results.json").read_text())
    np.testing.assert_allclose(res["algorithms"]["cpi2"]["noiseless_cost"], ref, rtol=1e-9, atol=0)

    fl = json.loads(summary.read_text())
    print(
        json.dumps(
            {"flood": {k: fl[k] for k in ("sent", "rate_sent", "by_topic")}, "graph": res["graph"]}
        )
    )
    assert {
        "/policy",
        "/rollout/start",
        "/rollout/done",
        "/state",
        "/command",
        "/learning/costs",
    } <= set(fl["by_topic"])
    assert all(fl["by_topic"][t] > 0 for t in ("/policy", "/rollout/start", "/rollout/done")), fl[
        "by_topic"
    ]
    logs = {p.stem: p.read_text() for p in (out / "logs").glob("*.log")}
    assert "rejected (start_" in logs["worker_simulator"], logs["worker_simulator"][-2000:]
    assert "rejected (policy_check" in logs["worker_controller"], logs["worker_controller"][-2000:]
    assert "ended: aborted" not in stdout, stdout
    assert "restarting it" not in stdout, stdout
