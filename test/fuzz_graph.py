#!/usr/bin/env python3
"""Publish generated bad messages into a running cpi2 graph, from a node of its own.

    python test/fuzz_graph.py --domain-id N --count 300 --seed 0 [--duration S]

or, from Python, ``fuzz(domain_id, count, seed, duration) -> dict``.

The fuzzer is an ordinary rclpy node (``/fuzzer``) in the graph's domain.  It watches ``/state``
(from the simulator) and ``/policy`` (from the learner), accepting only those publishers (GID
check), so that it can aim messages at the rollout that is running: the current rollout id,
the step, the stamp the simulator waits for.  It then publishes ``count`` messages spread over
``duration`` seconds, covering every category of :data:`CASES` at least once (``--list``), on
every topic the graph subscribes to (and on ``learning/*`` and ``diagnostics``): policies,
states, commands, rollout/start, rollout/done, /clock, stiffness, desired, each with targeted
faults and with random content (random layouts, labels, data lengths, floats including
subnormals, NaN payloads, Inf and huge values, random stamps), plus ``raw_cdr``: serialized
bytes that cannot be decoded (random, or a message cut short).

Before the timed messages it sends one probe per graph reader it aims at (:data:`PROBES`) until
that reader's node reports rejecting it on ``diagnostics``: a publisher sees a reader as matched
before the reader has matched it back, and what it sends meanwhile is lost.

It never sends a message that a correct graph could accept, so a run under fuzzing must give the
same numbers as an undisturbed run: every message is rejected by a token, a validator, a
publisher check, a stamp or a rollout-id/step check.  The rules that guarantee this (checked
offline by ``test/test_fuzz.py``):

* policies carrying the run's token (read from the learner's own policy messages, which carry
  it) always have a rollout id at least two behind the learner's latest one, which the
  controller has passed; all of them but ``policy_stale_rid`` also have bad content.
  Well-formed policies for new rollouts go out with a wrong or missing token;
* ``rollout/start`` with the run's token always has an n_steps out of range and a zero time floor;
* messages carrying a token carry the check value of their fields keyed by it (``rollout_guard``),
  so that they reach the validators behind the check;
* commands stamped with the stamp the simulator waits for (or one of the next ones, or a
  non-canonical spelling of it) are always non-finite or beyond ``max_acceleration``: they end
  that rollout as invalid, and the learner re-runs it; finite commands are stamped in the past
  or far in the future;
* states of the current rollout either repeat a step the controller has answered already, or
  are invalid (non-finite or out-of-range x/v, a t that is NaN/Inf/1e300, a step beyond the
  rollout), so they never advance the controller's step; states of other rollouts are stale or
  far in the future.

It returns (and prints, as JSON) the number of messages per topic and category.

``--flood SECONDS`` (``flood()``) is the other mode: mutated copies of the graph's own messages.
It captures what the graph's nodes publish on every topic and republishes copies with one field
changed (one element of an array: a rollout id, a token, a check value, a stamp, a state, a
label), ``--rate`` a second.  Those copies are well formed and often plausible; nothing but the
nodes' own checks stands between them and the run.

    python test/fuzz_graph.py --domain-id N --flood 20 --rate 160

Over 500 lines: one script that a test starts as a process of its own, and the rules above hold
only together (each message maker next to the others it must not overlap), so the fuzzer's
generators, its node and the flood mode that shares its values stay in one file.
"""

from __future__ import annotations

import argparse
import array
import json
import math
import os
import random
import struct
import sys
import time
from collections import Counter, defaultdict
from typing import Callable

from cpi2_ros.graph.protocol import NS
from cpi2_ros.graph.rollout_guard import start_record  # the check values the graph verifies

N_STEPS = 250
DT_NS = 2_000_000
MAX_ACCEL = 1.0e5
MAX_POS, MAX_VEL = 100.0, 1000.0
MAX_STIFFNESS = 5000.0
STATE_LABEL = "rollout_id,step,t,x,y,vx,vy"
U32, U64 = 2**32 - 1, 2**64 - 1

# topic -> the graph node that legitimately publishes it (for the fuzzer's own observers)
OBSERVE = {"/state": "simulator", "/policy": "learner"}

# ---------------------------------------------------------------- random values

NAN = float("nan")
NEG_NAN = struct.unpack("<d", struct.pack("<Q", 0xFFF8000000000001))[0]
SNAN = struct.unpack("<d", struct.pack("<Q", 0x7FF0000000000001))[0]
SPECIAL = [
    NAN,
    NEG_NAN,
    SNAN,
    math.inf,
    -math.inf,
    5e-324,
    -5e-324,
    2.2250738585072009e-308,
    2.2250738585072014e-308,
    1.7976931348623157e308,
    -1.7976931348623157e308,
    0.0,
    -0.0,
    1e-300,
    1e300,
    2.0**53,
    2.0**53 + 2,
    2.0**63,
    2.0**64,
    -1.0,
    1e5,
    1e5 * (1 + 2**-52),
    1e15,
]


def rfloat(rng: random.Random) -> float:
    """Any float64.

    Specials, subnormals, raw bit patterns (NaN payloads), huge and ordinary values.
    """
    r = rng.random()
    if r < 0.25:
        return rng.choice(SPECIAL)
    if r < 0.40:  # subnormal
        return struct.unpack(
            "<d", struct.pack("<Q", rng.getrandbits(52) | (rng.getrandbits(1) << 63))
        )[0]
    if r < 0.60:  # any bit pattern, NaNs with payloads included
        return struct.unpack("<d", rng.getrandbits(64).to_bytes(8, "little"))[0]
    if r < 0.80:
        return math.ldexp(rng.random() - 0.5, rng.randint(-1074, 1024))
    return rng.uniform(-1e3, 1e3)


def rbad(rng: random.Random) -> float:
    """Return a value no validator may accept as a state/command component.

    NaN, +-Inf or beyond 1e300.
    """
    return rng.choice(
        [
            NAN,
            NEG_NAN,
            SNAN,
            math.inf,
            -math.inf,
            1.7976931348623157e308,
            -1e300,
            struct.unpack("<d", struct.pack("<Q", 0x7FF8000000000000 | rng.getrandbits(51)))[0],
        ]
    )


# The integers u32 and u64 fields are fuzzed with: the graph's sizes and the types' edges.
U32_EDGES = (0, 1, 2, 3, 7, 8, 10, 20, 40, 250, 2**31 - 1, 2**31, U32)
U64_EDGES = (0, 1, 2, 250, 251, 10**9, 2**32, 2**47, 2**48, 2**53, 2**63 - 1, 2**63, U64)


def ru32(rng: random.Random) -> int:
    return rng.choice([*U32_EDGES, rng.getrandbits(32), rng.randint(0, 100)])


def ru64(rng: random.Random) -> int:
    return rng.choice([*U64_EDGES, rng.getrandbits(64), rng.randint(0, 1000)])


def rstring(rng: random.Random) -> str:
    """Labels and frame ids: the graph's own labels, near misses, unicode, long strings."""
    r = rng.random()
    if r < 0.3:
        return rng.choice(
            [
                "",
                STATE_LABEL,
                STATE_LABEL + " ",
                "rows",
                "cols",
                "cdmp",
                "dmp",
                "policy",
                "world",
                "mu:10x2",
                "K:10x2x2",
                "rollout_id:1",
                "token:1",
                "kappa_v:1",
                ":",
                "a:",
                ":1",
                "a:1x",
                "a:01",
                "a:-1",
                "a:1x0",
                "K:4294967296",
                "mu:99999999999999999999x2",
                "n_steps:1:1",
                "1a:1",
                "a b:1",
                "é:1",
                "mu:10x2\n",
                "x" * 5000,
            ]
        )
    if r < 0.6:
        return "".join(chr(rng.randint(32, 126)) for _ in range(rng.randint(0, 40)))
    if r < 0.9:  # any code point but NUL and surrogates
        out = []
        for _ in range(rng.randint(1, 30)):
            c = rng.choice(
                [
                    rng.randint(1, 0x7F),
                    rng.randint(0x80, 0x7FF),
                    rng.randint(0x800, 0xD7FF),
                    rng.randint(0xE000, 0xFFFF),
                    rng.randint(0x10000, 0x10FFFF),
                ]
            )
            out.append(chr(c))
        return "".join(out)
    return rng.choice(["x", "ab:", "\u2603"]) * rng.randint(100, 20000)


def rlen(rng: random.Random) -> int:
    return rng.choice(
        [
            0,
            1,
            2,
            3,
            4,
            6,
            7,
            8,
            9,
            44,
            45,
            66,
            rng.randint(0, 100),
            rng.randint(0, 1000),
            rng.choice([5000, 20000]),
        ]
    )


def rstamp(rng: random.Random) -> tuple[int, int]:
    return (
        rng.choice(
            [0, -1, 1, -(2**31), 2**31 - 1, rng.randint(-(2**31), 2**31 - 1), rng.randint(0, 100)]
        ),
        rng.choice([0, 1, NS - 1, NS, U32, rng.getrandbits(32), rng.randint(0, NS - 1)]),
    )


# ---------------------------------------------------------------- the fuzzer


class Fuzzer:
    """The fuzzing node; see the module docstring."""

    def __init__(self, domain_id: int, seed: int, verbose: bool = False):
        import rclpy
        from rclpy.context import Context
        from rclpy.executors import SingleThreadedExecutor

        from cpi2_ros.ros.qos import EVENT_QOS, LATCHED_QOS

        os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
        self.rng = random.Random(seed)
        self.verbose = verbose
        self.ctx = Context()
        rclpy.init(context=self.ctx, domain_id=domain_id)
        self.node = rclpy.create_node("fuzzer", context=self.ctx)
        self.executor = SingleThreadedExecutor(context=self.ctx)
        self.executor.add_node(self.node)
        from geometry_msgs.msg import AccelStamped, PointStamped
        from rosgraph_msgs.msg import Clock
        from std_msgs.msg import Float64, Float64MultiArray, String, UInt64MultiArray

        self.types = {
            "/policy": Float64MultiArray,
            "/state": Float64MultiArray,
            "/command": AccelStamped,
            "/stiffness": Float64MultiArray,
            "/desired": PointStamped,
            "/rollout/start": UInt64MultiArray,
            "/rollout/done": Float64MultiArray,
            "/clock": Clock,
            "/learning/noiseless_cost": Float64,
            "/learning/policy": Float64MultiArray,
            "/learning/costs": Float64MultiArray,
            "/diagnostics": String,
        }
        latched_topics = {"/policy", "/learning/noiseless_cost", "/learning/policy"}
        self.pubs = {
            t: self.node.create_publisher(ty, t, LATCHED_QOS if t in latched_topics else EVENT_QOS)
            for t, ty in self.types.items()
        }
        # who is expected to listen (to wait for discovery before firing); by default the learner
        # subscribes to no per-step topic (its `record` parameter)
        self.listeners = {
            "/policy": 1,
            "/state": 1,
            "/command": 1,
            "/rollout/start": 1,
            "/rollout/done": 1,
        }
        self._gid_node: dict[bytes, str] = {}
        self._gid_refresh: dict[str, float] = {}
        # what the fuzzer knows of the running graph
        self.token: int | None = None
        self.policy_rid = 0  # highest rollout id seen in the learner's policies
        self.policy_kind = "cdmp"
        self.tokened: set[str] = set()  # policy categories sent with the run's token at least once
        self.policy_fields: dict | None = None  # the learner's last policy (without token)
        self.state: tuple | None = (
            None  # (rid, step, t, x, y, vx, vy) of the simulator's last state
        )
        self.history: dict[int, list] = defaultdict(list)  # rid -> real states seen
        self.observed = Counter()
        self.t_created = time.monotonic()
        # what -> [first s, last s (since this node's start), first rollout id, last rollout id]
        self.seen_span: dict[str, list] = {}
        self.armed: list[
            tuple[float, str, str, Callable]
        ] = []  # reactive cases, fired on the next state
        self.sent = Counter()
        self.by_topic = Counter()
        self.by_category = Counter()
        self.targeted = Counter()
        self.errors = Counter()
        self.heard: dict[str, set[str]] = defaultdict(set)  # node -> categories it rejected
        self._subscribe()

    def _subscribe(self) -> None:
        from std_msgs.msg import Float64MultiArray, String

        from cpi2_ros.ros.qos import EVENT_QOS, STEP_QOS, profile
        from msg_helpers.raw import state_decoder

        # Deep queues: the fuzzer's own messages arrive here too, and must not push the graph's
        # out. Best effort matches the simulator's offer either way (step_reliability).
        deep, deep_latched = STEP_QOS, profile(200, "reliable", "transient_local")
        # raw, read by the graph's own decoder: this observer must keep up with the lockstep loop
        self._state_decoder = state_decoder()
        self.node.create_subscription(Float64MultiArray, "/state", self._on_state, deep, raw=True)
        self.node.create_subscription(Float64MultiArray, "/policy", self._on_policy, deep_latched)
        # the graph's rejections: proof that its readers take this node's messages (PROBES)
        self.node.create_subscription(String, "/diagnostics", self._on_diagnostics, EVENT_QOS)

    # ------------------------------------------------------------ observation

    def _source(self, topic: str, info) -> str | None:
        gid = info.get("publisher_gid") if info else None
        gid = bytes(gid["data"]) if gid else None
        name = self._gid_node.get(gid)
        if name is None and time.monotonic() - self._gid_refresh.get(topic, -1e9) > 0.2:
            self._gid_refresh[topic] = time.monotonic()
            for i in self.node.get_publishers_info_by_topic(topic):
                if (
                    i.node_name != "_NODE_NAME_UNKNOWN_"
                ):  # its node info has not arrived yet: ask again later
                    self._gid_node[bytes(i.endpoint_gid)] = i.node_name
            name = self._gid_node.get(gid)
        return name

    def _on_state(self, data: bytes, info) -> None:
        from msg_helpers import MessageError

        if self._source("/state", info) != OBSERVE["/state"]:
            return
        try:
            d = self._state_decoder.unpack(data)
        except MessageError:
            return
        if not all(math.isfinite(v) for v in d):
            return
        self.state = (int(d[0]), int(d[1]), *d[2:])
        h = self.history[int(d[0])]
        h.append(data)  # the simulator's bytes: a duplicate goes out exactly as they came
        if len(self.history) > 4:
            del self.history[min(self.history)]
        self.observed["state"] += 1
        self._seen_at("state", int(d[0]))
        if self.armed:
            armed, self.armed = self.armed, []
            for _, topic, cat, make in armed:
                self._publish(topic, cat, make, targeted=True)

    def _on_policy(self, msg, info) -> None:
        if self._source("/policy", info) != OBSERVE["/policy"]:
            return
        from msg_helpers import MessageError, unpack_record

        try:
            kind, fields = unpack_record(msg)
        except MessageError:
            return
        tok = fields.pop("token", None)
        fields.pop("check", None)
        if tok is not None and tok.size == 1 and math.isfinite(tok[0]):
            self.token = int(tok[0])
        self.policy_kind, self.policy_fields = kind, fields
        self.policy_rid = max(self.policy_rid, int(fields["rollout_id"][0]))
        self.observed["policy"] += 1
        self._seen_at("policy", int(fields["rollout_id"][0]))

    def _on_diagnostics(self, msg, info) -> None:
        if self._source("/diagnostics", info) not in GRAPH_NODES:
            return
        try:
            d = json.loads(msg.data)
            self.heard[str(d["node"]).rsplit("/", 1)[-1]].add(str(d["category"]))
        except (ValueError, KeyError, TypeError):
            return

    def _seen_at(self, what: str, rid: int) -> None:
        t = round(time.monotonic() - self.t_created, 3)
        span = self.seen_span.setdefault(what, [t, t, rid, rid])
        span[1], span[3] = t, rid

    def spin(self, seconds: float) -> None:
        end = time.monotonic() + seconds
        while True:
            left = end - time.monotonic()
            if left <= 0:
                return
            self.executor.spin_once(timeout_sec=min(left, 0.01))

    def wait_for_graph(self, timeout: float) -> float:
        """Until the fuzzer sees a state and a policy and every topic has its listeners.

        Return the time taken.
        """
        t0 = time.monotonic()
        while time.monotonic() - t0 < timeout:
            self.spin(0.05)
            matched = all(
                self.pubs[t].get_subscription_count() >= n for t, n in self.listeners.items()
            )
            if matched and self.state is not None and self.policy_fields is not None:
                break
        return time.monotonic() - t0

    def confirm_readers(self, timeout: float, skip=()) -> dict[str, float | None]:
        """Send each of :data:`PROBES` until the node behind it reports rejecting one.

        A publisher counts a reader as matched before that reader has matched it back: until
        then, what this node sends is dropped (or, on ``/policy``, kept only as deep as its
        history).  A rejection on ``/diagnostics`` shows the reader takes this node's messages.
        Return the seconds each topic took (None: not confirmed within ``timeout``).
        """
        t0 = time.monotonic()
        took: dict[str, float | None] = {}
        waiting = [p for p in PROBES if p[3] not in set(skip)]
        last_sent = dict.fromkeys([p[0] for p in waiting], -1e9)
        while waiting and time.monotonic() - t0 < timeout:
            for topic, node, prefix, category in list(waiting):
                if any(c.startswith(prefix) for c in self.heard[node]):
                    took[topic] = round(time.monotonic() - t0, 3)
                    waiting.remove((topic, node, prefix, category))
                elif time.monotonic() - last_sent[topic] > 0.2:
                    last_sent[topic] = time.monotonic()
                    self._publish(topic, category, _maker(self, topic, category))
            self.spin(0.02)
        took.update({p[0]: None for p in waiting})
        return took

    def controller_listens(self) -> bool:
        return any(
            i.node_name == "impedance_controller"
            for i in self.node.get_subscriptions_info_by_topic("/policy")
        )

    def wait_for_token(self, timeout: float) -> float:
        """Until :attr:`token_usable`, at most ``timeout`` s and while the controller listens.

        Return the time taken.
        """
        t0 = time.monotonic()
        while not self.token_usable and time.monotonic() - t0 < timeout:
            self.pace_until(time.monotonic() + 0.1)
            if not self.controller_listens():
                break
        return time.monotonic() - t0

    # ------------------------------------------------------------ publishing

    def pace_until(self, due: float) -> None:
        """Spin until ``due``, firing the reactive cases that waited 0.2 s for a state in vain."""
        while True:
            now = time.monotonic()
            late = [a for a in self.armed if now - a[0] > 0.2]
            if late:
                self.armed = [a for a in self.armed if now - a[0] <= 0.2]
                for _, tp, cat, make in late:
                    self._publish(tp, cat, make)
            if now >= due:
                return
            self.executor.spin_once(timeout_sec=min(due - now, 0.005))

    def send(self, topic: str, category: str, reactive: bool) -> None:
        """Publish a case now, or arm it for the simulator's next state if it is reactive."""
        make = _maker(self, topic, category)
        if reactive and self.state is not None:
            self.armed.append((time.monotonic(), topic, category, make))
        else:
            self._publish(topic, category, make)

    def _publish(self, topic: str, category: str, make: Callable, targeted: bool = False) -> None:
        try:
            msg = make()
            self.pubs[topic].publish(msg)
        except Exception as exc:  # noqa: BLE001 - a message rclpy cannot send is counted, not fatal
            self.errors[f"{topic}:{category}:{type(exc).__name__}"] += 1
            if self.verbose:
                print(f"fuzzer: could not send {topic} {category}: {exc!r}", file=sys.stderr)
            return
        self.sent[(topic, category)] += 1
        self.by_topic[topic] += 1
        self.by_category[category] += 1
        if targeted:
            self.targeted[category] += 1

    def close(self) -> None:
        import rclpy

        self.executor.shutdown()
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.ctx)

    # ------------------------------------------------------------ context helpers

    @property
    def cur_rid(self) -> int:
        return self.state[0] if self.state else max(self.policy_rid, 1)

    @property
    def cur_step(self) -> int:
        return self.state[1] if self.state else 0

    @property
    def cur_stamp(self) -> int:
        return int(round(self.state[2] * NS)) if self.state else 0

    def stale_rid(self) -> int:
        """Return a rollout id the controller has certainly left behind.

        Two before the learner's last policy.

        (One before could still be ahead of the controller: a policy it never took, because a
        rollout was ended early and the next policy replaced it in the depth-1 queue.)
        """
        return self.rng.randint(0, max(self.policy_rid - 2, 0))

    @property
    def token_usable(self) -> bool:
        """Tell whether the token is known and the run far enough for :meth:`stale_rid`."""
        return self.token is not None and self.policy_rid >= 3

    def wrong_token(self) -> int:
        t = self.token or 0
        return self.rng.choice(
            [
                0,
                t + 1,
                t - 1 if t > 1 else 2,
                t ^ (1 << self.rng.randint(0, 46)),
                2**48 + 1,
                self.rng.getrandbits(47) + 1,
            ]
        )

    # ------------------------------------------------------------ message makers

    def _f64(self, data, dims=(), offset=0):
        from std_msgs.msg import Float64MultiArray, MultiArrayDimension

        m = Float64MultiArray()
        m.layout.dim = [MultiArrayDimension(label=lab, size=s, stride=st) for lab, s, st in dims]
        m.layout.data_offset = offset
        m.data = array.array("d", data)
        return m

    def random_f64(self):
        rng = self.rng
        dims = [
            (rstring(rng), ru32(rng), ru32(rng))
            for _ in range(rng.choice([0, 1, 1, 2, 3, 4, 7, 30]))
        ]
        return self._f64(
            [rfloat(rng) for _ in range(rlen(rng))], dims, ru32(rng) if rng.random() < 0.3 else 0
        )

    def template(self) -> tuple[str, dict]:
        """Return a copy of the learner's last policy (or a default C-DMP one), without token."""
        import numpy as np

        if self.policy_fields is None:
            P = 10
            f = {
                "rollout_id": np.array([1.0]),
                "n_steps": np.array([250.0]),
                "dt": np.array([0.002]),
                "n_basis": np.array([float(P)]),
                "width": np.array([0.0278]),
                "kappa_v": np.array([10.0]),
                "min_eigenvalue": np.array([1.0]),
                "mu": np.linspace(0, 1, 2 * P).reshape(P, 2),
                "K": np.repeat(150.0 * np.eye(2)[None], P, axis=0),
            }
            return "cdmp", f
        return self.policy_kind, {k: np.array(v, float) for k, v in self.policy_fields.items()}

    def policy(self, category: str):
        """Return a policy message of ``category`` (the module docstring says why it is safe)."""
        import numpy as np

        rng = self.rng
        kind, f = self.template()
        P = int(f["n_basis"][0]) if "n_basis" in f else 10
        # reach the validator behind the token check: always the first time, then 3 times in 4
        right = (
            category in TOKENED_POLICIES
            and self.token_usable
            and (category not in self.tokened or rng.random() < 0.75)
        )
        if right:
            self.tokened.add(category)
        token = float(self.token) if right else float(self.wrong_token())
        f["rollout_id"] = np.array(
            [float(self.stale_rid() if right else self.policy_rid + rng.randint(1, 10**6))]
        )
        stiff = "K" if kind == "cdmp" else "k"
        d = PolicyDraft(kind, f, stiff, rng.randrange(P), P, token)
        fault = POLICY_FAULTS.get(category)
        m = None if fault is None else fault(self, d)
        return self.random_f64() if m is None else m  # policy_random

    def state_msg(self, category: str):
        """Return a state message of ``category``; never one that could advance the controller."""
        from msg_helpers import make_state_msg

        rng = self.rng
        rid, s = self.cur_rid, self.cur_step
        t = self.state[2] if self.state else 0.0
        x = list(self.state[3:7]) if self.state else [0.0] * 4

        def st(r, k, tt, xv, layout=None):
            m = make_state_msg()
            m.data = array.array("d", [float(r), float(k), tt, *xv])
            return m

        def bad_xv():
            v = list(x)
            for i in rng.sample(range(4), rng.randint(1, 4)):
                v[i] = (
                    rbad(rng)
                    if category == "state_nonfinite"
                    else rng.choice([1, -1])
                    * ((MAX_POS if i < 2 else MAX_VEL) * rng.choice([1 + 1e-12, 1.5, 1e3]))
                )
            return v

        if category in ("state_nonfinite", "state_out_of_range"):
            # the current rollout at the step the controller waits for (or the next ones): caught
            # by the validator
            return st(rid, s + rng.choice([1, 1, 1, 2, 3]), t + DT_NS / NS, bad_xv())
        if (
            category == "state_nonfinite_time"
        ):  # the step the controller waits for, with t NaN / Inf / 1e300
            v = list(x)
            if (
                rng.random() < 0.5
            ):  # x, v fine: only t is wrong (the stamp of the answer cannot be computed)
                v = [min(max(c, -MAX_POS / 2), MAX_POS / 2) for c in v]
            else:
                v[rng.randrange(4)] = rbad(rng)
            return st(rid, s + 1, rng.choice([NAN, math.inf, -math.inf, 1e300]), v)
        if category == "state_wrong_rid":
            r = rng.randrange(4)
            if r == 0:
                return st(self.stale_rid() if rid > 1 else 0, rng.randint(0, N_STEPS - 1), t, x)
            if r == 1:
                return st(rng.choice([-1, -(2**40)]), s + 1, t, x)
            if r == 2:  # far in the future, and invalid, in case the controller keeps it for later
                return st(
                    rid + rng.choice([10**6, 10**9]), rng.randint(1, N_STEPS - 1), t, bad_xv()
                )
            return st(rng.choice([rid + 0.5, -0.5, 2.0**64, 1e300]), s + 1, t, x)
        if category == "state_wrong_step":
            k = rng.choice([N_STEPS, N_STEPS + 1, 10**6, 2**53, -1, -N_STEPS])
            if rng.random() < 0.3:
                k = rng.choice([s + 0.5, -0.5, 1e300])
            return st(rid, k, t, x)
        if (
            category == "state_nonfinite_ids"
        ):  # NaN / Inf as rollout id or step, the layout otherwise right
            if rng.random() < 0.5:
                return st(rng.choice([NAN, NEG_NAN, math.inf, -math.inf]), s + 1, t, x)
            return st(rid, rng.choice([NAN, NEG_NAN, math.inf, -math.inf]), t, x)
        if category == "state_out_of_order":  # ahead of the controller: only with invalid content
            return st(rid, s + rng.randint(2, 40), t + rng.randint(2, 40) * DT_NS / NS, bad_xv())
        if (
            category == "state_duplicate"
        ):  # an exact copy of a state the controller has answered already
            h = self.history.get(rid, [])
            if len(h) >= 2:
                return rng.choice(h[:-1])
            return st(self.stale_rid() if rid > 1 else 0, 0, 0.0, [0.0] * 4)
        if (
            category == "state_bad_layout"
        ):  # a step already answered, in a layout that is wrong in one respect
            return _break_state_layout(rng, st(rid, max(s - 1, 0), t - DT_NS / NS, x))
        return self.random_f64()  # state_random

    def command(self, category: str):
        from geometry_msgs.msg import AccelStamped

        rng = self.rng
        m = AccelStamped()
        m.header.frame_id = "world"

        def stamp(ns):
            sec, nsec = divmod(int(ns), NS)
            m.header.stamp.sec, m.header.stamp.nanosec = max(min(sec, 2**31 - 1), -(2**31)), nsec

        a = [rng.uniform(-50.0, 50.0), rng.uniform(-50.0, 50.0)]
        if (
            category == "command_nonfinite"
        ):  # the awaited stamp: ends the rollout as invalid, never steps
            stamp(self.cur_stamp)
            for i in rng.sample(range(2), rng.randint(1, 2)):
                a[i] = rng.choice([NAN, NEG_NAN, SNAN, math.inf, -math.inf])
        elif category == "command_huge":
            stamp(self.cur_stamp)
            for i in rng.sample(range(2), rng.randint(1, 2)):
                a[i] = rng.choice([1, -1]) * rng.choice(
                    [MAX_ACCEL * (1 + 1e-12), 2e5, 1e10, 1e300, 1.7976931348623157e308]
                )
        elif category == "command_stale_stamp":  # finite, sane, but for a state already answered
            stamp(
                max(self.cur_stamp - rng.randint(1, 3000) * DT_NS, 0)
                if self.cur_stamp
                else rng.randint(0, 10**6)
            )
        elif category == "command_future_stamp":
            if rng.random() < 0.5:  # far ahead: no rollout of a test run gets there
                stamp(self.cur_stamp + rng.choice([10**6, 10**9]) * NS)
            else:  # the next steps, but invalid
                stamp(self.cur_stamp + rng.randint(1, 5) * DT_NS)
                a[rng.randrange(2)] = rbad(rng)
        elif category == "command_bad_stamp":  # nanosec beyond 1e9 or negative times
            r = rng.random()
            if (
                r < 0.3
                # a non-canonical spelling of the awaited stamp (sec - 1, nanosec + 1e9): invalid
                # values
            ):
                m.header.stamp.sec = self.cur_stamp // NS - 1
                m.header.stamp.nanosec = NS + self.cur_stamp % NS
                a[rng.randrange(2)] = rbad(rng)
            elif r < 0.6:
                m.header.stamp.sec = self.cur_stamp // NS
                m.header.stamp.nanosec = rng.choice([NS, NS + (self.cur_stamp % NS), U32])
            else:
                m.header.stamp.sec, m.header.stamp.nanosec = (
                    rng.choice([-1, -(2**31)]),
                    self.cur_stamp % NS,
                )
        else:  # command_random: every field random
            m.header.stamp.sec, m.header.stamp.nanosec = rstamp(rng)
            m.header.frame_id = rstring(rng)
            for v in (m.accel.linear, m.accel.angular):
                v.x, v.y, v.z = rfloat(rng), rfloat(rng), rfloat(rng)
            return m
        m.accel.linear.x, m.accel.linear.y = float(a[0]), float(a[1])
        if rng.random() < 0.2:
            m.accel.angular.z = rfloat(rng)
        return m

    def start(self, category: str):
        from std_msgs.msg import MultiArrayDimension, UInt64MultiArray

        rng = self.rng
        rid = self.policy_rid + rng.randint(1, 10**6)
        if category == "start_bad_size":
            d = [ru64(rng) for _ in range(rng.choice([0, 1, 5, 7, 100, 1000]))]
        elif category == "start_no_token":
            d = [rid, N_STEPS] + ([ru64(rng)] if rng.random() < 0.5 else [])
        elif (
            category == "start_wrong_token"
        ):  # with the check value of its fields, so the token decides
            d = list(start_record(self.wrong_token() % 2**64, rid, N_STEPS, 0, 0))
        elif category == "start_huge_n_steps":
            # with the run's token when known and its check value (so the range check is reached),
            # never with a time floor
            tok = (
                self.token
                if self.token is not None and rng.random() < 0.75
                else self.wrong_token() % 2**64
            )
            d = list(start_record(tok, rid, rng.choice([0, 10**9 + 1, 2**32, 2**63, U64]), 0, 0))
        else:  # start_random
            m = UInt64MultiArray()
            m.layout.dim = [
                MultiArrayDimension(label=rstring(rng), size=ru32(rng), stride=ru32(rng))
                for _ in range(rng.randint(0, 3))
            ]
            m.layout.data_offset = ru32(rng) if rng.random() < 0.3 else 0
            m.data = array.array("Q", [ru64(rng) for _ in range(rlen(rng))])
            return m
        return UInt64MultiArray(data=array.array("Q", d))

    def raw_cdr(self, topic: str) -> bytes:
        """Return serialized bytes no subscriber can decode.

        Random, a CDR header and random bytes, or a well-formed fuzz message cut short (never a
        mutation, which could make a bad message valid).
        """
        from rclpy.serialization import serialize_message

        rng = self.rng
        r = rng.random()
        if r < 0.3:
            return bytes(
                rng.getrandbits(8) for _ in range(rng.choice([1, 3, 4, 7, 12, 40, 100, 1000]))
            )
        if r < 0.6:
            return rng.choice(
                [b"\x00\x01\x00\x00", b"\x00\x00\x00\x00", b"\x00\x03\x00\x00"]
            ) + bytes(rng.getrandbits(8) for _ in range(rng.choice([0, 1, 4, 8, 12, 16, 40, 100])))
        if topic == "/command":
            msg = self.command("command_random")
        elif topic == "/clock":
            msg = self.clock("clock_random")
        elif topic == "/desired":
            msg = self.point("desired_random")
        elif topic == "/rollout/start":
            msg = self.start("start_random")
        else:
            msg = self.random_f64()
        b = serialize_message(msg)
        return b[: rng.randint(1, max(len(b) - 1, 1))]  # rclpy refuses to publish 0 bytes

    def done(self, category: str):
        rng = self.rng
        if (
            category == "done_forged"
        ):  # a well-formed report for the current rollout, of another trajectory
            from msg_helpers import make_done_msg

            t0 = self.cur_stamp / NS
            rows = [
                [
                    t0 + i * 0.002,
                    rng.uniform(-1, 1),
                    rng.uniform(-1, 1),
                    0.0,
                    0.0,
                    rng.uniform(-9, 9),
                    rng.uniform(-9, 9),
                ]
                for i in range(N_STEPS)
            ]
            return make_done_msg(
                self.cur_rid, 0, (1.0, 1.0, 0.0, 0.0), [v for row in rows for v in row]
            )
        r = rng.randrange(4)
        if r == 0:
            return self._f64([rfloat(rng) for _ in range(rng.choice([0, 1, 6, 8, 100]))])
        if r == 1:
            return self._f64(
                [
                    float(self.cur_rid),
                    rng.choice([1.0, 2.0, 3.0, 99.0, NAN]),
                    NAN,
                    NAN,
                    NAN,
                    NAN,
                    NAN,
                ]
            )
        if r == 2:
            return self._f64([rbad(rng) for _ in range(7)])
        return self.random_f64()

    def clock(self, category: str):
        from rosgraph_msgs.msg import Clock

        m = Clock()
        if category == "clock_bad_nanosec":
            m.clock.sec, m.clock.nanosec = self.cur_stamp // NS, self.rng.choice([NS, U32])
        elif category == "clock_backwards":
            m.clock.sec, m.clock.nanosec = (
                self.rng.choice([0, -1, -(2**31)]),
                self.rng.randint(0, NS - 1),
            )
        else:
            m.clock.sec, m.clock.nanosec = rstamp(self.rng)
        return m

    def point(self, category: str):
        from geometry_msgs.msg import PointStamped

        m = PointStamped()
        m.header.stamp.sec, m.header.stamp.nanosec = rstamp(self.rng)
        m.header.frame_id = rstring(self.rng)
        m.point.x, m.point.y, m.point.z = rfloat(self.rng), rfloat(self.rng), rfloat(self.rng)
        return m

    def other(self, topic: str):
        from std_msgs.msg import Float64, String

        if topic == "/learning/noiseless_cost":
            return Float64(data=rfloat(self.rng))
        if topic == "/diagnostics":
            return String(
                data=self.rng.choice(
                    [
                        rstring(self.rng),
                        json.dumps({"node": "/simulator", "category": "x", "counts": {"x": -1}}),
                    ]
                )
            )
        return self.random_f64()


# (topic, category, weight, reactive): reactive cases fire on the simulator's next state, to race
# the controller
CASES = [
    ("/policy", "policy_bad_sizes", 3, False),
    ("/policy", "policy_bad_labels", 3, False),
    ("/policy", "policy_nonfinite", 3, False),
    ("/policy", "policy_K_asymmetric", 2, False),
    ("/policy", "policy_K_not_psd", 2, False),
    ("/policy", "policy_negative_damping", 2, False),
    ("/policy", "policy_stiffness_too_high", 2, False),
    ("/policy", "policy_bad_structure", 2, False),
    ("/policy", "policy_bad_rid", 1, False),
    ("/policy", "policy_stale_rid", 2, False),
    ("/policy", "policy_unknown_rid", 2, False),
    ("/policy", "policy_no_token", 2, False),
    ("/policy", "policy_wrong_token", 3, False),
    ("/policy", "policy_random", 3, False),
    ("/state", "state_nonfinite", 3, True),
    ("/state", "state_out_of_range", 3, True),
    ("/state", "state_nonfinite_time", 1, True),
    ("/state", "state_wrong_rid", 3, False),
    ("/state", "state_wrong_step", 2, False),
    ("/state", "state_nonfinite_ids", 1, False),
    ("/state", "state_out_of_order", 2, True),
    ("/state", "state_duplicate", 3, False),
    ("/state", "state_bad_layout", 3, False),
    ("/state", "state_random", 3, False),
    ("/command", "command_nonfinite", 2, True),
    ("/command", "command_huge", 2, True),
    ("/command", "command_stale_stamp", 3, False),
    ("/command", "command_future_stamp", 2, False),
    ("/command", "command_bad_stamp", 2, False),
    ("/command", "command_random", 4, False),
    ("/rollout/start", "start_bad_size", 2, False),
    ("/rollout/start", "start_no_token", 2, False),
    ("/rollout/start", "start_wrong_token", 2, False),
    ("/rollout/start", "start_huge_n_steps", 2, False),
    ("/rollout/start", "start_random", 2, False),
    ("/rollout/done", "done_forged", 2, False),
    ("/rollout/done", "done_garbage", 3, False),
    ("/clock", "clock_bad_nanosec", 1, False),
    ("/clock", "clock_backwards", 1, False),
    ("/clock", "clock_random", 2, False),
    ("/stiffness", "stiffness_random", 2, False),
    ("/desired", "desired_random", 2, False),
    ("/learning/noiseless_cost", "learning_random", 1, False),
    ("/learning/policy", "learning_random", 1, False),
    ("/learning/costs", "learning_random", 1, False),
    ("/diagnostics", "diagnostics_random", 1, False),
] + [
    (t, "raw_cdr", 1, False)
    for t in (
        "/policy",
        "/state",
        "/command",
        "/rollout/start",
        "/rollout/done",
        "/clock",
        "/stiffness",
        "/desired",
    )
]
CATEGORIES = sorted({c for _, c, _, _ in CASES})
# (topic, the node reading it, the prefix of its rejection categories, the case sent): one probe
# per reader whose rejections the test counts (Fuzzer.confirm_readers); any rejection of the
# learner's (with --verify-senders it refuses this node's reports as untrusted first)
PROBES = [
    ("/policy", "impedance_controller", "policy_", "policy_no_token"),
    ("/state", "impedance_controller", "state_", "state_bad_layout"),
    ("/command", "simulator", "command_", "command_stale_stamp"),
    ("/rollout/start", "simulator", "start_", "start_no_token"),
    ("/rollout/done", "learner", "", "done_garbage"),
]
# the policy categories that carry the run's token once it is usable (the others never do): only
# these reach the controller's validators and its rollout-id check
TOKENED_POLICIES = frozenset(
    {
        "policy_bad_sizes",
        "policy_bad_labels",
        "policy_nonfinite",
        "policy_K_asymmetric",
        "policy_K_not_psd",
        "policy_negative_damping",
        "policy_stiffness_too_high",
        "policy_bad_structure",
        "policy_bad_rid",
        "policy_stale_rid",
    }
)


def with_check(kind: str, fields: dict) -> dict:
    """Return ``fields`` with the check value of a record carrying them.

    The token must be a finite integer, else no check value can be computed: the fuzzer's policies
    reach the validators behind the check.
    """
    import numpy as np

    from cpi2_ros.graph.rollout_guard import policy_check

    tok = fields.get("token")
    if (
        tok is None
        or np.shape(tok) != (1,)
        or not (0 <= float(tok[0]) <= 2**48)
        or float(tok[0]) != int(tok[0])
    ):
        return fields
    return {**fields, "check": np.array([policy_check(int(tok[0]), fields, kind)])}


def _break_state_layout(rng: random.Random, m):
    """Return state message ``m`` with its layout wrong in one respect."""
    r = rng.randrange(7)
    d = m.layout.dim[0]
    if r == 0:
        label = STATE_LABEL
        while label == STATE_LABEL:
            label = rng.choice(
                [
                    "",
                    "rollout_id,step,t,x,y,vx",
                    STATE_LABEL.upper(),
                    "state",
                    rstring(rng),
                ]
            )
        d.label = label
    elif r == 1:
        d.size = rng.choice([6, 8, 0, U32])
    elif r == 2:
        d.stride = rng.choice([6, 8, 0, 1, U32])
    elif r == 3:
        from std_msgs.msg import MultiArrayDimension

        m.layout.dim = [d, MultiArrayDimension(label="extra", size=1, stride=1)]
    elif r == 4:
        m.data = (
            m.data[: rng.randint(0, 6)] if rng.random() < 0.5 else m.data + array.array("d", [0.0])
        )
    elif r == 5:
        m.layout.data_offset = rng.choice([1, 7, U32])
    else:
        m.layout.dim = []
    return m


# ---------------------------------------------------------------- policy faults


class PolicyDraft:
    """A policy being made: the template's ``kind`` and fields ``f`` (changed in place).

    ``stiff`` names its stiffness field, ``j`` is one of its ``P`` basis functions, ``token``
    the token it carries unless told otherwise.  (A plain class: the tests load this script
    by its path, as no module of ``sys.modules``, which a dataclass would need.)
    """

    def __init__(self, kind: str, f: dict, stiff: str, j: int, P: int, token: float | None):
        self.kind, self.f, self.stiff, self.j, self.P, self.token = kind, f, stiff, j, P, token

    def packed(self, tok=...):
        """Return the fields' record with token ``tok`` (default :attr:`token`; None: none)."""
        import numpy as np
        from msg_helpers import pack_record

        tok = self.token if tok is ... else tok
        fields = self.f if tok is None else {**self.f, "token": np.array([tok])}
        return pack_record(self.kind, with_check(self.kind, fields))


def _policy_nonfinite(fz: Fuzzer, d: PolicyDraft):
    rng, f = fz.rng, d.f
    key = rng.choice(list(f))
    a = f[key].copy().ravel()
    a[rng.randrange(a.size)] = rng.choice([NAN, NEG_NAN, SNAN, math.inf, -math.inf])
    f[key] = a.reshape(f[key].shape)
    return d.packed()


def _policy_k_asymmetric(fz: Fuzzer, d: PolicyDraft):
    import numpy as np

    if d.kind != "cdmp":
        return None
    K = d.f["K"].copy()
    K[d.j, 0, 1] += fz.rng.choice([1e-6, 1.0, 50.0, 1e4]) * max(1.0, np.abs(K[d.j]).max())
    d.f["K"] = K
    return d.packed()


def _policy_k_not_psd(fz: Fuzzer, d: PolicyDraft):
    rng = fz.rng
    K = d.f[d.stiff].copy()
    if d.kind == "cdmp":
        K[d.j] = rng.choice(
            [
                [[100.0, 500.0], [500.0, 100.0]],
                [[-1.0, 0.0], [0.0, 150.0]],
                [[-1e-3, 0.0], [0.0, -1e-3]],
                [[0.0, 1.0], [1.0, 0.0]],
            ]
        )
    else:
        K[d.j, rng.randrange(2)] = -rng.choice([1e-3, 1.0, 1e4])
    d.f[d.stiff] = K
    return d.packed()


def _policy_negative_damping(fz: Fuzzer, d: PolicyDraft):
    import numpy as np

    d.f["kappa_v"] = np.array([-fz.rng.choice([1e-300, 1e-9, 0.5, 10.0, 1e6])])
    return d.packed()


def _policy_stiffness_too_high(fz: Fuzzer, d: PolicyDraft):
    import numpy as np

    rng = fz.rng
    K = d.f[d.stiff].copy()
    big = rng.choice([MAX_STIFFNESS * (1 + 1e-9), 5001.0, 1e4, 1e8, 1e300])
    if d.kind == "cdmp":
        K[d.j] = (
            big * np.eye(2) if rng.random() < 0.5 else [[big / 2, big / 2], [big / 2, big / 2 + 1]]
        )
    else:
        K[d.j, 0] = big
    d.f[d.stiff] = K
    return d.packed()


def _policy_bad_structure(fz: Fuzzer, d: PolicyDraft):
    import numpy as np

    key, val = fz.rng.choice(
        [
            ("n_steps", 1.0),
            ("n_steps", 0.0),
            ("n_steps", 2.5),
            ("n_steps", 1e12),
            ("n_basis", 1.0),
            ("n_basis", 10.5),
            ("n_basis", 1e5),
            ("dt", 0.0),
            ("dt", -0.002),
            ("width", 0.0),
            ("width", -1.0),
            ("min_eigenvalue", 0.0),
            ("n_steps", -250.0),
        ]
    )
    d.f[key] = np.array([val])
    return d.packed()


def _policy_bad_sizes(fz: Fuzzer, d: PolicyDraft):
    import numpy as np

    rng, f = fz.rng, d.f
    r = rng.randrange(6)
    if r == 0:
        f["mu"] = f["mu"][:-1] if f["mu"].shape[0] > 1 else np.zeros((2, 2))
    elif r == 1:
        f[d.stiff] = np.zeros(f[d.stiff].shape[:-1] + (3,))
    elif r == 2:
        f["n_basis"] = np.array([float(d.P + rng.choice([-1, 1, 5]))])
    elif r == 3:
        f["rollout_id"] = np.array([1.0, 2.0])
    m = d.packed()
    if r == 4:  # drop or add data behind the layout's back
        data = m.data
        m.data = (
            data[: -rng.randint(1, 5)]
            if rng.random() < 0.5
            else data + array.array("d", [0.0] * 3)
        )
    elif r == 5:  # a segment whose size disagrees with its label
        dim = m.layout.dim[rng.randrange(1, len(m.layout.dim))]
        dim.size = max(dim.size + rng.choice([1, -1, 1000]), 0) if dim.size != 1 else 2
    return m


def _policy_bad_labels(fz: Fuzzer, d: PolicyDraft):
    import numpy as np

    rng, f = fz.rng, d.f
    r = rng.randrange(8)
    if r == 0:  # a missing field
        f.pop(rng.choice([k for k in f if k != "rollout_id"]))
    elif r == 1:  # an extra field
        f[rng.choice(["extra", "tokens", "K2", "mu_"])] = np.zeros(3)
    m = d.packed()
    dims = m.layout.dim
    i = rng.randrange(1, len(dims))
    if r == 2:
        dims[i].label = rng.choice(
            ["mu", "mu:10*2", "mu:", "1mu:10x2", "mu:10x2x", "mu:-10x2", "mu :10x2"]
        )
    elif r == 3:
        dims[i].label = dims[1 + (i % (len(dims) - 1))].label  # a duplicate name
    elif r == 4:
        dims[0].label = rng.choice(["", "cdmp:1", "policy", "DMP", "cdmp "])
    elif r == 5:
        m.layout.dim = []
    elif r == 6:
        m.layout.data_offset = rng.choice([1, 7, U32])
    elif r == 7:
        dims[i].label = rstring(rng)
    m.layout.dim = dims if r != 5 else []
    return m


def _policy_bad_rid(fz: Fuzzer, d: PolicyDraft):
    import numpy as np

    d.f["rollout_id"] = np.array(
        [fz.rng.choice([-1.0, -0.5, 1.5, 2.0**53 + 2, 2.0**60, 1e300, -1e300])]
    )
    return d.packed()


def _policy_stale_rid(fz: Fuzzer, d: PolicyDraft):
    """Make a well-formed policy with the right token, for a rollout already passed."""
    import numpy as np

    d.f["rollout_id"] = np.array([float(fz.stale_rid())])
    return d.packed()


def _policy_unknown_rid(fz: Fuzzer, d: PolicyDraft):
    """Make a well-formed policy for a rollout no one asked for, with a wrong token."""
    import numpy as np

    d.f["rollout_id"] = np.array(
        [float(fz.rng.choice([fz.policy_rid + 1, fz.policy_rid + 10**6, 2**52]))]
    )
    return d.packed(float(fz.wrong_token()))


def _policy_no_token(fz: Fuzzer, d: PolicyDraft):
    import numpy as np

    d.f["rollout_id"] = np.array([float(fz.policy_rid + fz.rng.randint(1, 3))])
    return d.packed(None)


def _policy_wrong_token(fz: Fuzzer, d: PolicyDraft):
    """Make a policy valid in every other respect, for the next rollout."""
    import numpy as np

    rng = fz.rng
    d.f["rollout_id"] = np.array([float(fz.policy_rid + 1)])
    r = rng.randrange(4)
    if r == 0:
        d.f["token"] = np.array([float(fz.wrong_token()), float(fz.token or 0)])
        return d.packed(None)
    if r == 1:
        return d.packed(rng.choice([NAN, -1.0, 0.5, float(fz.token or 0) + 0.5]))
    return d.packed(float(fz.wrong_token()))


# The maker of each policy category but policy_random (a None from one: a random message).
POLICY_FAULTS = {
    "policy_nonfinite": _policy_nonfinite,
    "policy_K_asymmetric": _policy_k_asymmetric,
    "policy_K_not_psd": _policy_k_not_psd,
    "policy_negative_damping": _policy_negative_damping,
    "policy_stiffness_too_high": _policy_stiffness_too_high,
    "policy_bad_structure": _policy_bad_structure,
    "policy_bad_sizes": _policy_bad_sizes,
    "policy_bad_labels": _policy_bad_labels,
    "policy_bad_rid": _policy_bad_rid,
    "policy_stale_rid": _policy_stale_rid,
    "policy_unknown_rid": _policy_unknown_rid,
    "policy_no_token": _policy_no_token,
    "policy_wrong_token": _policy_wrong_token,
}


# The Fuzzer's method that makes a topic's messages of a category.
MAKERS = {
    "/policy": "policy",
    "/state": "state_msg",
    "/command": "command",
    "/rollout/start": "start",
    "/rollout/done": "done",
    "/clock": "clock",
    "/desired": "point",
}


def _maker(fz: Fuzzer, topic: str, category: str) -> Callable:
    if category == "raw_cdr":
        return lambda: fz.raw_cdr(topic)
    if topic == "/stiffness":
        return fz.random_f64
    if topic in MAKERS:
        make = getattr(fz, MAKERS[topic])
        return lambda: make(category)
    return lambda: fz.other(topic)


def plan(count: int, rng: random.Random, skip=()) -> list[tuple[str, str, bool]]:
    """``count`` cases: every case once (in random order), then weighted draws.

    None of the ``skip`` categories.
    """
    cases = [c for c in CASES if c[1] not in set(skip)]
    first = list(cases)
    rng.shuffle(first)
    rest = rng.choices(cases, weights=[w for _, _, w, _ in cases], k=max(count - len(first), 0))
    out = (first + rest)[:count]
    rng.shuffle(out)
    return [(t, c, r) for t, c, _, r in out]


def _send_all(
    fz: Fuzzer, cases: list, duration: float, token_wait: float
) -> tuple[float, list, float]:
    """Send ``cases`` paced over ``duration`` s; the policies due before the token, once it is.

    Return when the sending began, the policies held for the token, and how long it took to be
    usable (0 if none was held).
    """
    t0 = time.monotonic()
    planned = len(cases)
    held = []  # policies due before the token was usable
    for i, (topic, category, reactive) in enumerate(cases):
        fz.pace_until(t0 + duration * (i + fz.rng.random()) / max(planned, 1))
        if topic == "/policy" and not fz.token_usable:
            # a policy needs the run's token to reach the validator: it waits for the token
            held.append((topic, category, reactive))
            continue
        fz.send(topic, category, reactive)
    usable_after = fz.wait_for_token(token_wait) if held else 0.0
    # paced like the rest: the controller's policy reader keeps only the latest few
    t1 = time.monotonic()
    for i, (topic, category, reactive) in enumerate(held):
        fz.pace_until(t1 + duration * (i + fz.rng.random()) / planned)
        fz.send(topic, category, reactive)
    end = time.monotonic() + 0.3
    while fz.armed and time.monotonic() < end:
        fz.executor.spin_once(timeout_sec=0.01)
    for _, tp, cat, make in fz.armed:
        fz._publish(tp, cat, make)
    fz.armed = []
    fz.spin(0.5)  # let reliable delivery finish before the publishers go away
    return t0, held, usable_after


def fuzz(
    domain_id: int,
    count: int = 300,
    seed: int = 0,
    duration: float = 4.0,
    *,
    wait_graph: float = 15.0,
    token_wait: float = 30.0,
    skip=(),
    verbose: bool = False,
) -> dict:
    """Publish ``count`` bad messages over ``duration`` s into the graph of ``domain_id``.

    Return a summary.

    Policies come due before the run's token is usable (:attr:`Fuzzer.token_usable`: the
    learner's third policy) when the graph is slow to begin, or stalls on its first rollouts
    (the learner waits a whole ``rollout_timeout`` for a rollout's report until it has measured
    three): they are held, and sent once the token is usable, for at most ``token_wait`` s
    longer and while the controller still listens (``tokened_missing`` in the summary lists the
    token-carrying categories that never went out with the token).

    ``skip`` names categories not to send (for isolating a fault; the default sends them all).
    """
    unknown = set(skip) - set(CATEGORIES)
    if unknown:
        raise ValueError(f"unknown categories {sorted(unknown)}; known: {CATEGORIES}")
    fz = Fuzzer(domain_id, seed, verbose)
    try:
        waited = fz.wait_for_graph(wait_graph)
        confirmed = fz.confirm_readers(wait_graph, skip)
        matched = {t: fz.pubs[t].get_subscription_count() for t in fz.listeners}
        cases = plan(count, fz.rng, skip)
        planned = len(cases)
        t0, held, usable_after = _send_all(fz, cases, duration, token_wait)
        elapsed = time.monotonic() - t0
        per_topic: dict[str, dict[str, int]] = defaultdict(dict)
        for (topic, category), n in sorted(fz.sent.items()):
            per_topic[topic][category] = n
        return {
            "domain_id": domain_id,
            "seed": seed,
            "planned": planned,
            "deferred": len(held),
            "token_usable_after_s": round(usable_after, 3) if fz.token_usable else None,
            "tokened": sorted(fz.tokened),
            "tokened_missing": sorted(TOKENED_POLICIES - set(skip) - fz.tokened),
            "sent": sum(fz.sent.values()),
            "duration_s": round(elapsed, 3),
            "waited_for_graph_s": round(waited, 3),
            "matched_subscribers": matched,
            "readers_confirmed_s": confirmed,
            "graph_seen": {
                "states": fz.observed["state"],
                "policies": fz.observed["policy"],
                "token_known": fz.token is not None,
                "last_policy_rollout_id": fz.policy_rid,
                "span": fz.seen_span,
                "fuzzing_from_s": round(t0 - fz.t_created, 3),
            },
            "by_topic": dict(sorted(fz.by_topic.items())),
            "by_category": dict(sorted(fz.by_category.items())),
            "per_topic": dict(per_topic),
            "reactive_fired_on_a_state": dict(sorted(fz.targeted.items())),
            "categories_missing": sorted(set(CATEGORIES) - set(skip) - set(fz.by_category)),
            "skipped": sorted(skip),
            "unsendable": dict(fz.errors),
        }
    finally:
        fz.close()


# ---------------------------------------------------------------- flood: mutated copies of the
# graph's own messages

GRAPH_NODES = {"simulator", "impedance_controller", "learner"}
SAMPLE_EVERY_S, SAMPLE_FOR_S = 5.0, 0.3  # capture windows of a topic no graph node subscribes to
_INT_RANGES = {
    "int8": (-(2**7), 2**7 - 1),
    "uint8": (0, 2**8 - 1),
    "int16": (-(2**15), 2**15 - 1),
    "uint16": (0, 2**16 - 1),
    "int32": (-(2**31), 2**31 - 1),
    "uint32": (0, 2**32 - 1),
    "int64": (-(2**63), 2**63 - 1),
    "uint64": (0, 2**64 - 1),
    "octet": (0, 255),
    "char": (0, 255),
}


def _message_classes() -> dict:
    from geometry_msgs.msg import AccelStamped, PointStamped
    from rosgraph_msgs.msg import Clock
    from std_msgs.msg import Float64, Float64MultiArray, String, UInt64MultiArray

    return {
        f"{c.__module__.split('.')[0]}/msg/{c.__name__}": c
        for c in (
            Float64MultiArray,
            UInt64MultiArray,
            Float64,
            String,
            AccelStamped,
            PointStamped,
            Clock,
        )
    }


def leaves(msg, path=()) -> list[tuple]:
    """Every field of ``msg`` that holds a value, as ``(path, type)``.

    Nested messages are walked, a sequence is one field whose elements are addressed by index
    (``(..., name, None)``).
    """
    out = []
    for name, typ in msg.get_fields_and_field_types().items():
        value = getattr(msg, name)
        if typ.startswith("sequence<") or typ.endswith("]"):
            inner = (
                typ[len("sequence<") : -1] if typ.startswith("sequence<") else typ.split("[")[0]
            )
            if "/" in inner:  # a sequence of messages: each element's fields
                for i, elem in enumerate(value):
                    out += leaves(elem, path + ((name, i),))
            elif len(value):
                out.append((path + ((name, None),), inner))
        elif "/" in typ:
            out += leaves(value, path + ((name, -1),))
        else:
            out.append((path + ((name, -1),), typ))
    return out


def _mutated_number(rng: random.Random, v, typ: str):
    if typ in ("double", "float", "float64", "float32"):
        ops = [
            lambda: math.nextafter(v, math.inf),
            lambda: math.nextafter(v, -math.inf),
            lambda: v * (1 + 1e-9),
            lambda: v + 1.0,
            lambda: v - 1.0,
            lambda: 0.0,
            lambda: -v,
            lambda: NAN,
            lambda: math.inf,
            lambda: -math.inf,
            lambda: 1e300,
            lambda: struct.unpack(
                "<d",
                (struct.unpack("<Q", struct.pack("<d", v))[0] ^ (1 << rng.randrange(64))).to_bytes(
                    8, "little"
                ),
            )[0],
            lambda: rfloat(rng),
        ]
    elif typ == "boolean":
        return not v
    else:
        lo, hi = _INT_RANGES[typ]
        span = hi - lo + 1
        ops = [
            lambda: v + 1,
            lambda: v - 1,
            lambda: v ^ (1 << rng.randrange(span.bit_length() - 1)),
            lambda: 0,
            lambda: hi,
            lambda: lo,
            lambda: rng.randint(lo, hi),
            lambda: v + rng.randint(2, 1000),
        ]
        for _ in range(20):
            new = (ops[rng.randrange(len(ops))]() - lo) % span + lo
            if new != v:
                return new
        return (v + 1 - lo) % span + lo
    for _ in range(20):
        new = ops[rng.randrange(len(ops))]()
        if not (new == v or (math.isnan(new) and math.isnan(v))) or struct.pack(
            "<d", new
        ) != struct.pack("<d", v):
            return new
    return NAN if not math.isnan(v) else 0.0


def _mutated_string(rng: random.Random, v: str) -> str:
    for _ in range(20):
        r = rng.randrange(4)
        new = (
            v[:-1]
            if r == 0
            else v + rng.choice("x:,1 ")
            if r == 1
            else (v[1:] + v[:1])
            if r == 2
            else "".join(chr(rng.randint(32, 126)) for _ in range(rng.randint(0, 12)))
        )
        if new != v:
            return new
    return v + "x"


def mutate(msg, rng: random.Random) -> str:
    """Change exactly one field of ``msg`` in place (one element, if a sequence); return its name.

    Half the time the field is an element of the message's numeric array (``data``), else any
    field.
    """
    fields = leaves(msg)
    payload = [f for f in fields if f[0][-1][1] is None]  # the numbers of an array message (data)
    # the payload half the time: a record's layout has dozens of size/stride/label fields, its data
    # one
    path, typ = rng.choice(payload) if payload and rng.random() < 0.5 else rng.choice(fields)
    holder = msg
    for name, idx in path[:-1]:
        holder = getattr(holder, name)
        if idx is not None and idx >= 0:
            holder = holder[idx]
    name, idx = path[-1]
    value = getattr(holder, name)
    label = ".".join(n if i is None or i < 0 else f"{n}[{i}]" for n, i in path)
    if (
        idx is None
    ):  # one element of a sequence; the records' ids and heads lead, so they get half the picks
        j = rng.randrange(min(len(value), 8)) if rng.random() < 0.5 else rng.randrange(len(value))
        seq = list(value)
        seq[j] = _mutated_number(rng, seq[j], typ)
        setattr(
            holder,
            name,
            type(value)(value.typecode, seq) if isinstance(value, array.array) else seq,
        )
        return f"{label}[{j}]"
    setattr(
        holder,
        name,
        _mutated_string(rng, value) if typ == "string" else _mutated_number(rng, value, typ),
    )
    return label


class Flood:
    """Capture the graph's own messages on every topic and publish copies with one field mutated.

    Each topic the graph has (``get_topic_names_and_types``, rechecked every 0.25 s) gets a
    polled subscription that keeps its last 16 messages in the DDS reader (no Python per
    message: the per-step topics carry thousands a second) and a publisher offering reliable,
    transient-local QoS, which matches every subscription of the graph.  A topic that no graph
    node subscribes to is captured in windows of ``SAMPLE_FOR_S`` (longer until a message came)
    every ``SAMPLE_EVERY_S``: the nodes publish /clock, stiffness and desired only while someone
    listens.  Only messages whose publisher is a graph node (``GRAPH_NODES``, by GID) are
    copied.  Unlike :class:`Fuzzer`, the copies carry no guarantee of being refused: a graph
    that obeyed one would show it in its results or its speed.
    """

    def __init__(self, domain_id: int, seed: int, node_name: str = "flood"):
        import rclpy
        from rclpy.context import Context

        from cpi2_ros.ros.qos import profile

        os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
        self.rng = random.Random(seed)
        self.ctx = Context()
        rclpy.init(context=self.ctx, domain_id=domain_id)
        self.node = rclpy.create_node(node_name, context=self.ctx)
        self.take_qos = profile(16, "best_effort")
        self.give_qos = profile(16, "reliable", "transient_local")
        self.classes = _message_classes()
        self.topics: dict[str, tuple] = {}  # topic -> (subscription or None, publisher, class)
        self.subscribed_at: dict[str, float] = {}
        self.listened: dict[str, bool] = {}
        self.mapped_at: dict[str, float] = {}
        self.captured: dict[str, list[bytes]] = defaultdict(list)
        self.graph_gids: dict[str, set[bytes]] = defaultdict(set)
        self.sent = Counter()
        self.fields = Counter()
        self.seen = Counter()
        self.errors = Counter()

    def discover(self) -> None:
        for topic, types in self.node.get_topic_names_and_types():
            cls = self.classes.get(types[0]) if len(types) == 1 else None
            if cls is None or topic in self.topics or topic in ("/rosout", "/parameter_events"):
                continue
            self.topics[topic] = (
                self._subscribe(topic, cls),
                self.node.create_publisher(cls, topic, self.give_qos),
                cls,
            )
        for topic in self.topics:
            self._map_publishers(topic)
            self.listened[topic] = any(
                i.node_name in GRAPH_NODES
                for i in self.node.get_subscriptions_info_by_topic(topic)
            )

    def _map_publishers(self, topic: str) -> None:
        self.mapped_at[topic] = time.monotonic()
        self.graph_gids[topic] = {
            bytes(i.endpoint_gid)
            for i in self.node.get_publishers_info_by_topic(topic)
            if i.node_name in GRAPH_NODES
        }

    def sample(self) -> None:
        """Open and close the capture windows of the topics no graph node listens to.

        Such a topic (/clock, stiffness, desired by default) is published only while someone
        subscribes: capturing it all the time would give the graph work it does not have.
        """
        now = time.monotonic()
        for topic, (sub, pub, cls) in list(self.topics.items()):
            listened = self.listened.get(topic, True)
            since = now - self.subscribed_at.get(topic, now)
            if sub is not None and not listened and since > SAMPLE_FOR_S and self.poll(topic):
                sub.destroy()
                self.topics[topic] = (None, pub, cls)
            elif sub is None and (listened or since > SAMPLE_EVERY_S):
                self.topics[topic] = (self._subscribe(topic, cls), pub, cls)

    def _subscribe(self, topic: str, cls):
        sub = self.node.create_subscription(cls, topic, lambda *_: None, self.take_qos, raw=True)
        self.node._subscriptions.remove(sub)  # polled below, never by an executor
        self.subscribed_at[topic] = time.monotonic()
        return sub

    def poll(self, topic: str) -> int:
        """Take what the reader holds for ``topic``; keep the graph's own messages (the latest 16).

        Returns how many are kept.
        """
        sub, _, cls = self.topics[topic]
        if sub is None:
            return len(self.captured[topic])
        keep = self.captured[topic]
        with sub.handle:
            taken = []
            while (got := sub.handle.take_message(cls, True)) is not None:
                data, info = got
                gid = info.get("publisher_gid") if info else None
                if gid is not None:
                    taken.append((bytes(gid["data"]), data))
        if (
            any(g not in self.graph_gids[topic] for g, _ in taken)
            and time.monotonic() - self.mapped_at[topic] > 0.1
        ):
            self._map_publishers(
                topic
            )  # a publisher not mapped yet: the graph's node info may have come since
        for g, data in taken:
            if g in self.graph_gids[topic]:
                keep.append(data)
                self.seen[topic] += 1
        del keep[:-16]
        return len(keep)

    def send_one(self) -> bool:
        """Return a mutated copy of a captured message, on a random topic among those with some."""
        from rclpy.serialization import deserialize_message

        ready = [t for t in self.topics if self.captured[t]]
        for t in self.topics:
            if len(self.captured[t]) < 4:
                self.poll(t)
        ready = [t for t in self.topics if self.captured[t]] or ready
        if not ready:
            return False
        topic = self.rng.choice(ready)
        self.poll(topic)
        _, pub, cls = self.topics[topic]
        msg = deserialize_message(self.rng.choice(self.captured[topic]), cls)
        field = mutate(msg, self.rng)
        try:
            pub.publish(msg)
        except Exception as exc:  # noqa: BLE001 - a value rclpy refuses to send is counted
            self.errors[f"{topic}:{field}:{type(exc).__name__}"] += 1
            return False
        self.sent[topic] += 1
        self.fields[f"{topic}:{field.split('[')[0]}"] += 1
        return True

    def run(self, seconds: float, rate: float) -> dict:
        t0 = last = time.monotonic()
        self.discover()
        i = 0
        while (now := time.monotonic()) - t0 < seconds:
            if now - last > 0.25:
                self.discover()
                last = now
            self.sample()
            due = t0 + i / rate
            if now < due:
                time.sleep(min(due - now, 0.01))
                continue
            i += 1
            self.send_one()
        time.sleep(0.5)  # reliable delivery of the last copies before the publishers go
        elapsed = time.monotonic() - t0
        total = sum(self.sent.values())
        return {
            "mode": "flood",
            "seconds": round(elapsed, 3),
            "rate_asked": rate,
            "sent": total,
            "rate_sent": round(total / max(elapsed, 1e-9), 1),
            "by_topic": dict(sorted(self.sent.items())),
            "captured": dict(sorted(self.seen.items())),
            "fields": dict(sorted(self.fields.items())),
            "unsendable": dict(self.errors),
        }

    def close(self) -> None:
        import rclpy

        for sub, pub, _ in self.topics.values():
            if sub is not None:
                sub.destroy()
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.ctx)


def flood(domain_id: int, seconds: float = 20.0, rate: float = 160.0, seed: int = 0) -> dict:
    """Publish mutated copies of the graph's own messages for ``seconds`` at ``rate`` per s."""
    fl = Flood(domain_id, seed)
    try:
        return fl.run(seconds, rate)
    finally:
        fl.close()


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--domain-id", type=int, default=int(os.environ.get("ROS_DOMAIN_ID", "0")))
    ap.add_argument("--count", type=int, default=300)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument(
        "--duration", type=float, default=4.0, help="spread the messages over this many seconds"
    )
    ap.add_argument(
        "--wait-graph", type=float, default=15.0, help="wait this long for the graph to show up"
    )
    ap.add_argument(
        "--token-wait",
        type=float,
        default=30.0,
        help="hold the policies due before the run's token is usable this long at most",
    )
    ap.add_argument("--skip", default="", help="comma-separated categories not to send")
    ap.add_argument("--list", action="store_true", help="print the categories and exit")
    ap.add_argument("--out", help="also write the summary JSON here")
    ap.add_argument("--verbose", action="store_true")
    ap.add_argument(
        "--flood",
        type=float,
        default=None,
        metavar="SECONDS",
        help="instead: publish mutated copies of the graph's own messages (one field changed) for "
        "this long",
    )
    ap.add_argument("--rate", type=float, default=160.0, help="--flood: copies per second")
    a = ap.parse_args(argv)
    if a.list:
        print("\n".join(f"{t} {c}" for t, c, _, _ in CASES))
        return 0
    skip = [c for c in a.skip.split(",") if c]
    if a.flood is not None:
        summary = flood(a.domain_id, a.flood, a.rate, a.seed)
    else:
        summary = fuzz(
            a.domain_id,
            a.count,
            a.seed,
            a.duration,
            wait_graph=a.wait_graph,
            token_wait=a.token_wait,
            skip=skip,
            verbose=a.verbose,
        )
    text = json.dumps(summary, indent=1)
    if a.out:
        with open(a.out, "w") as fh:
            fh.write(text + "\n")
    print(text, flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
