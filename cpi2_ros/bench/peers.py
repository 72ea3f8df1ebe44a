"""The ping-pong's ends as rclpy nodes, run as ``python -m cpi2_ros.bench --pingpong-peer ROLE``.

:class:`Echo` answers each state with a command; :class:`Drive` sends state k, waits for the
command stamped k seconds and sends k + 1, timing the last ``roundtrips``; :class:`Record`
takes both topics as the learner records them.  They use the graph's QoS, executor, spin loop,
raw subscriptions, per-step publishers and fixed-layout codecs, so that the ping-pong prices
what the graph's lockstep loop costs beyond its own work.
"""

from __future__ import annotations

import json
import sys
import time
from dataclasses import dataclass

import numpy as np
from geometry_msgs.msg import AccelStamped
from rclpy.node import Node
from std_msgs.msg import Float64MultiArray

from msg_helpers import fill_command, fill_state, make_command_msg, make_state_msg
from msg_helpers.raw import command_decoder, state_decoder

from ..graph.protocol import NS
from ..ros.qos import RECORD_QOS, RELIABLE_STEP_QOS, STEP_QOS
from ..ros.spin import executor_name, run_node, run_nodes
from ..ros.watch import bytes_publisher

PING, PONG = "bench/state", "bench/command"


@dataclass(frozen=True)
class PeerConfig:
    """What a ping-pong peer does: how many round trips, and how it publishes and subscribes."""

    roundtrips: int
    warmup: int
    discovery_timeout: float = 30.0
    messages: bool = False  # publish rclpy messages, not the bytes the codecs build
    reliable: bool = False  # publishers offer reliable
    reliable_subscriptions: bool = (
        False  # subscriptions ask for reliable (the graph's take best effort)
    )
    start_at: float | None = (
        None  # the driver's first state, not before this time.monotonic() (shared by processes)
    )

    @property
    def offer(self):
        return RELIABLE_STEP_QOS if self.reliable else STEP_QOS

    @property
    def take(self):
        return RELIABLE_STEP_QOS if self.reliable_subscriptions else STEP_QOS


class Echo(Node):
    """Answers each state with a command stamped with the state's time (no control law)."""

    def __init__(self, cfg: PeerConfig):
        super().__init__("bench_pingpong_echo")
        self.cfg = cfg
        self.decoder, self.encoder = state_decoder(), command_decoder()
        self.msg = make_command_msg() if cfg.messages else None
        self.pub = bytes_publisher(self, AccelStamped, PONG, cfg.offer)
        self.create_subscription(Float64MultiArray, PING, self.on_state, cfg.take, raw=True)

    def on_state(self, data: bytes) -> None:
        row = self.decoder.unpack(data)
        if self.cfg.messages:
            self.pub.publish(fill_command(self.msg, int(row[2]) * NS, (0.0, 0.0)))
        else:
            self.pub.publish(self.encoder.pack(int(row[2]) * NS, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0))


class Drive(Node):
    """Sends state k, waits for the command stamped k seconds, sends k + 1.

    Times the last ``roundtrips``.

    Prints one JSON line (rates, latency quantiles, its CPU time, the timed window) and sets
    ``exit_code``.
    """

    def __init__(self, cfg: PeerConfig):
        super().__init__("bench_pingpong_drive")
        self.cfg = cfg
        self.decoder, self.encoder = command_decoder(), state_decoder()
        self.msg = make_state_msg() if cfg.messages else None
        self.pub = bytes_publisher(self, Float64MultiArray, PING, cfg.offer)
        self.sub = self.create_subscription(
            AccelStamped, PONG, self.on_command, cfg.take, raw=True
        )
        self.seq, self.total = 0, cfg.warmup + cfg.roundtrips
        self.started, self.sent_at, self.resends = False, 0.0, 0
        self.t_begin = time.monotonic()
        self.lat = np.empty(cfg.roundtrips)
        self.exit_code = None
        self.create_timer(0.05 if cfg.start_at is None else 0.005, self.tick)

    def send(self) -> None:
        self.sent_at = time.perf_counter()
        if self.cfg.messages:
            self.pub.publish(
                fill_state(self.msg, 0, self.seq, float(self.seq), (0.0, 0.0), (0.0, 0.0))
            )
        else:
            self.pub.publish(self.encoder.pack(0.0, self.seq, float(self.seq), 0.0, 0.0, 0.0, 0.0))

    def tick(self) -> None:
        now = time.monotonic()
        if not self.started:
            if self.cfg.start_at is not None and now < self.cfg.start_at:
                return
            if self.pub.get_subscription_count() > 0 and self.sub.get_publisher_count() > 0:
                self.started = True
                self.send()
            elif now - self.t_begin > self.cfg.discovery_timeout:
                print(f"no ping-pong peer after {self.cfg.discovery_timeout} s", file=sys.stderr)
                self.exit_code = 3
        elif self.seq < self.cfg.warmup and time.perf_counter() - self.sent_at > 0.5:
            # the echo may not have matched our subscription yet when we saw its publisher
            self.resends += 1
            self.send()

    def on_command(self, data: bytes) -> None:
        if self.decoder.unpack(data)[0] != self.seq * NS or self.exit_code is not None:
            return  # an answer to a resent state
        now = time.perf_counter()
        k = self.seq - self.cfg.warmup
        if k >= 0:
            self.lat[k] = now - self.sent_at
        self.seq += 1
        if self.seq == self.cfg.warmup:
            self.t0, self.m0, self.c0 = now, time.monotonic(), time.process_time()
        if self.seq == self.total:
            self.report(now - self.t0)
            self.exit_code = 0
            return
        self.send()

    def report(self, wall: float) -> None:
        import rclpy.utilities

        n = self.cfg.roundtrips
        q = np.quantile(self.lat, [0.5, 0.9, 0.99]) * 1e6
        print(
            json.dumps(
                {
                    "roundtrips": n,
                    "warmup": self.cfg.warmup,
                    "wall_s": wall,
                    "roundtrips_per_s": n / wall,
                    "rtt_us_mean": 1e6 * wall / n,
                    "rtt_us_p50": q[0],
                    "rtt_us_p90": q[1],
                    "rtt_us_p99": q[2],
                    "resends": self.resends,
                    "executor": executor_name(),
                    "rmw": rclpy.utilities.get_rmw_implementation_identifier(),
                    "driver_cpu_us_per_roundtrip": 1e6 * (time.process_time() - self.c0) / n,
                    "t_timed_start": self.m0,
                    "t_timed_end": time.monotonic(),
                }
            ),
            flush=True,
        )


class Record(Node):
    """Takes both topics like the learner records them: raw subscriptions its executor spins."""

    def __init__(self, cfg: PeerConfig):
        super().__init__("bench_pingpong_record")
        self.taken = []
        self.subs = [
            self.create_subscription(t, topic, self.take, RECORD_QOS, raw=True)
            for t, topic in ((Float64MultiArray, PING), (AccelStamped, PONG))
        ]

    def take(self, data: bytes) -> None:
        self.taken.append(data)
        if len(self.taken) > 100000:
            self.taken.clear()


def run_peer(role: str, cfg: PeerConfig) -> int:
    """Run one end (``echo``, ``drive``, ``record``) or ``both`` ends in one process.

    Return the exit status.
    """
    if role == "both":
        return run_nodes((lambda: Echo(cfg), lambda: Drive(cfg)), [sys.argv[0]])
    cls = {"echo": Echo, "drive": Drive, "record": Record}[role]
    return run_node(lambda: cls(cfg), [sys.argv[0]])
