"""``python -m cpi2_ros.bench``.

The bench's own processes (ping-pong peers, the lockstep driver), or the whole bench (what ``cpi2
bench`` runs).
"""

from __future__ import annotations

import argparse
import json
import sys


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m cpi2_ros.bench")
    p.add_argument(
        "--pingpong-peer",
        choices=("echo", "drive", "record", "both"),
        default=None,
        help="run one end of the rclpy ping-pong (the bench starts both), or both ends in one "
        "process",
    )
    p.add_argument(
        "--messages", action="store_true", help="ping-pong peer: publish rclpy messages, not bytes"
    )
    p.add_argument(
        "--reliable", action="store_true", help="ping-pong peer: publish with reliable QoS"
    )
    p.add_argument(
        "--reliable-subscriptions",
        dest="reliable_subscriptions",
        action="store_true",
        help="ping-pong peer: subscribe with reliable QoS",
    )
    p.add_argument(
        "--start-at",
        dest="start_at",
        type=float,
        default=None,
        help="ping-pong driver: begin at this time.monotonic() (peers started together begin "
        "together)",
    )
    p.add_argument(
        "--lockstep-driver", action="store_true", help="run the lockstep measurement's driver"
    )
    p.add_argument("--steps", type=int, default=20000)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--roundtrips", type=int, default=20000)
    p.add_argument("--warmup", type=int, default=1000)
    p.add_argument("--inprocess", action="store_true")
    p.add_argument("--quick", action="store_true")
    p.add_argument("--rounds", type=int, default=None)
    p.add_argument("--only", choices=("inprocess", "learner"), default=None)
    p.add_argument("--record", nargs="+", default=None, metavar="TOPIC")
    a = p.parse_args(argv)
    if a.pingpong_peer:
        from .peers import PeerConfig, run_peer

        return run_peer(
            a.pingpong_peer,
            PeerConfig(
                a.roundtrips,
                a.warmup,
                messages=a.messages,
                reliable=a.reliable,
                reliable_subscriptions=a.reliable_subscriptions,
                start_at=a.start_at,
            ),
        )
    if a.lockstep_driver:
        from .lockstep import lockstep_driver

        return lockstep_driver(a.steps, a.repeats)
    from .report import run_bench

    print(
        json.dumps(
            run_bench(a.inprocess, a.quick, rounds=a.rounds, only=a.only, record=a.record),
            indent=1,
        )
    )
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
