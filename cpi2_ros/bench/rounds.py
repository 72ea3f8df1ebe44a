"""The ROS 2 comparisons, in rounds, each measurement between two ping-pongs.

The machine is shared and drifts from second to second (one ping-pong against the next varies
by up to 30 % here): every ratio is taken within a round, against the ping-pongs measured right
before and right after what it compares, and the figures are medians over the rounds.  A round:
ping-pong, graph A, ping-pong, graph B, ping-pong, the lockstep loop, ping-pong, two ping-pongs
at once, ping-pong, where (A, B) is (1, 2) or (2, 1) workers in turn, so that a drift favours
neither; then the ping-pong that publishes rclpy messages.
"""

from __future__ import annotations

import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from .graph import measure_graph
from .lockstep import measure_lockstep
from .pingpong import measure_pingpong, measure_pingpong_pairs
from .processes import log


@dataclass(frozen=True)
class Workload:
    """How much the ROS 2 part runs: full, or ``quick`` (a smoke test)."""

    quick: bool
    rounds: int
    domain_base: int = 60
    #: what the rounds' graph runs record (``cpi2 run --record``; None: its default)
    record: Sequence[str] | None = None

    @property
    def roundtrips(self) -> int:
        """Timed round trips of one ping-pong."""
        return 500 if self.quick else 20000

    @property
    def warmup(self) -> int:
        """Untimed round trips before them."""
        return 100 if self.quick else 1000

    @property
    def rollouts(self) -> int:
        """Rollout budget of one graph run."""
        return 10 if self.quick else 150


class Rounds:
    """Runs the rounds and keeps every measurement, and which ping-pongs surround each.

    Parameters
    ----------
    load : Workload
    error : callable
        Called with the message of a measurement that failed (the rest goes on).
    """

    def __init__(self, load: Workload, error: Callable[[str], None]):
        self.load, self.error = load, error
        self.pingpongs: list[list[dict]] = []  # each round's ping-pongs, in order
        self.pingpongs_messages: list[
            dict
        ] = []  # each round's last one, publishing rclpy messages
        self.graphs: dict[int, list[dict]] = {1: [], 2: []}
        self.locksteps: list[dict] = []
        self.pairs: list[dict] = []
        self.around: dict[
            int, dict[str, tuple[int, int]]
        ] = {}  # round -> what -> its ping-pongs (indices)

    def run(self) -> None:
        with tempfile.TemporaryDirectory(prefix="cpi2_bench_") as tmp:
            for k in range(self.load.rounds):
                self.run_round(k, Path(tmp))

    def run_round(self, k: int, tmp: Path) -> None:
        load, base = self.load, self.load.domain_base
        self.pingpongs.append([self.pingpong(k, "first")])
        self.around[k] = {}
        for workers in (1, 2) if k % 2 == 0 else (2, 1):
            self.graph(k, workers, tmp / f"r{k}w{workers}")
        self.between_pingpongs(
            k,
            "lockstep",
            self.locksteps,
            "after the lockstep loop",
            lambda: measure_lockstep(
                2000 if load.quick else 20000, 1 if load.quick else 3, base + 10
            ),
            lambda m: f"lockstep loop alone: {m['steps_per_s']:.0f} steps/s",
        )
        log(
            f"round {k + 1}/{load.rounds}: two ping-pongs at once, one per worker CPU (domains "
            f"{base + 11}, "
            f"{base + 12})"
        )
        self.between_pingpongs(
            k,
            "pairs",
            self.pairs,
            "after the two ping-pongs",
            lambda: measure_pingpong_pairs(2, load.roundtrips, load.warmup, base + 11),
            lambda m: (
                f"two ping-pongs at once: {m['roundtrips_per_s_sum']:.0f} round trips/s in all"
            ),
        )
        self.pingpongs_messages.append(self.pingpong(k, "last", messages=True))

    def pingpong(self, k: int, when: str, messages: bool = False) -> dict:
        what = "publishing rclpy messages " if messages else ""
        load = self.load
        log(
            f"round {k + 1}/{load.rounds}: rclpy ping-pong {what}{when}, {load.roundtrips} round "
            "trips "
            f"(domain {load.domain_base})"
        )
        pp = measure_pingpong(
            load.roundtrips, load.warmup, domain_id=load.domain_base, messages=messages
        )
        log(
            f"ping-pong {pp['roundtrips_per_s']:.0f} round trips/s ({pp['executor']}, "
            f"{pp['publish']})"
        )
        return pp

    def _pingpong_after(self, k: int, what: str, after: str) -> None:
        """Run a ping-pong after ``what``, which then lies between the round's last two."""
        self.around[k][what] = (len(self.pingpongs[k]) - 1, len(self.pingpongs[k]))
        self.pingpongs[k].append(self.pingpong(k, after))

    def graph(self, k: int, workers: int, out: Path) -> None:
        """Run the ``workers``-worker graph of round ``k``, then a ping-pong."""
        load = self.load
        log(
            f"round {k + 1}/{load.rounds}: graph run, {workers} worker(s), {load.rollouts} "
            "rollouts "
            f"(domain {load.domain_base + workers})"
        )
        try:
            g = measure_graph(
                load.rollouts, workers, load.domain_base + workers, out, record=load.record
            )
        except RuntimeError as exc:  # report what was measured, and why the rest is missing
            self.error(str(exc))
            log(f"graph {workers} worker(s) failed: {exc}")
        else:
            g["round"] = k
            self.graphs[workers].append(g)
            log(
                f"graph {workers} worker(s), record {' '.join(g['record'] or ())}: "
                f"{g['steps_per_s']:.0f} steps/s, "
                f"{g['s_per_rollout']:.3f} "
                f"s/rollout, {g['wall_s']:.1f} s learning + {g['startup_and_shutdown_s']:.1f} s "
                "start/stop"
            )
        self._pingpong_after(k, f"workers_{workers}", f"after the {workers}-worker graph")

    def between_pingpongs(self, k: int, what: str, into: list, after: str, measure, done) -> None:
        """Run ``measure()`` in round ``k``, then a ping-pong.

        The measurement is kept in ``into`` (or its error reported).
        """
        try:
            m = measure()
            m["round"] = k
            into.append(m)
            log(done(m))
        except RuntimeError as exc:  # report what was measured, and why the rest is missing
            self.error(str(exc))
        self._pingpong_after(k, what, after)

    def near(self, k: int, what: str) -> float:
        """Return the ping-pong rate at the time of ``what`` in round ``k``.

        The mean of the two around it.
        """
        i, j = self.around[k][what]
        return float(
            np.mean(
                [
                    self.pingpongs[k][i]["roundtrips_per_s"],
                    self.pingpongs[k][j]["roundtrips_per_s"],
                ]
            )
        )
