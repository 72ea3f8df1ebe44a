"""The in-process figures.

The numba compile, whole and kernel-only rollouts in D = 2, 3, 6, a whole ``reproduce``.

A *whole* rollout is what a learner pays for one: parameters in, the schedules (:math:`x_{t,d}`,
:math:`K_t` over the N steps), the plant under eq. (1), the trajectory and the task's per-step
cost out (``Session.run`` into the learning loop's reused buffers, then ``task.step_costs``).
The *kernel-only* figure runs given schedules (``engine.rollout``), leaving their computation out.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time

import numpy as np

DIMENSIONS = (2, 3, 6)
_COMPILE = """
import json, time
t0 = time.perf_counter()
from cpi2_ros.bench.inprocess import warm_up
warm_up((2,))
print(json.dumps(time.perf_counter() - t0))
"""


def dimension_settings(D: int, engine: str = "auto"):
    """Return the via-points task in D dimensions: the defaults for D = 2.

    For other D, from the origin to the ones, through the plane's via-points extended by a third
    coordinate pattern (the 3-D preset's for D = 3).
    """
    from ..core.settings import load_settings

    ov: dict = {"experiment": {"engine": engine}}
    if D != 2:
        zeros = [0.0] * D
        ov.update(
            demo={"start": zeros, "goal": [1.0] * D, "jitter": ([0.05, 0.02, 0.03] * D)[:D]},
            plant={"x0": zeros, "v0": zeros},
            task={"via_points": [([0.4, 0.2, 0.5] * D)[:D], ([0.6, 0.8, 0.7] * D)[:D]]},
        )
    return load_settings("via-points", overrides=ov)


def warm_up(dimensions=DIMENSIONS) -> None:
    """Compile (or load from numba's cache) every kernel a run in these dimensions uses."""
    from ..core.experiment import Session

    for D in dimensions:
        s = dimension_settings(D)
        for algorithm in ("cpi2", "pi2"):
            sess = Session(s, algorithm, [0])
            sess.run(sess.theta0[None])
            sess.run_held(sess.theta0[None])


def measure_numba_compile() -> dict | None:
    """Return the seconds to compile the kernels of D = 2 and to load them from numba's cache.

    Each is measured in a fresh process with an empty cache folder; then this process is warmed
    up.  None without numba.
    """
    from ..core.engine import numba_available

    if not numba_available():
        return None
    with tempfile.TemporaryDirectory(prefix="cpi2_kernels_") as cache:
        env = dict(os.environ, CPI2_KERNEL_CACHE=cache)
        runs = [
            json.loads(
                subprocess.run(
                    [sys.executable, "-c", _COMPILE],
                    env=env,
                    check=True,
                    capture_output=True,
                    text=True,
                    timeout=600,
                ).stdout
            )
            for _ in range(2)
        ]
    t0 = time.perf_counter()
    warm_up()
    return {"compile_s": runs[0], "cache_load_s": runs[1], "warm_up_s": time.perf_counter() - t0}


def _median_rate(fn, batch: int, repeats: int) -> tuple[float, list[float]]:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return batch / float(np.median(times)), times


def measure_inprocess_rollouts(
    D: int = 2, seeds: int = 10, per_seed: int = 60, repeats: int = 10, engine: str = "auto"
) -> dict:
    """Return the rollouts/s of ``seeds x per_seed`` C-DMP rollouts in D dimensions.

    Medians of ``repeats`` calls: ``rollouts_per_s`` whole (parameters to cost),
    ``kernel_rollouts_per_s`` of given schedules, and ``fresh_rollouts_per_s`` whole with new
    output arrays every call (no reused buffers; the first touch of fresh memory costs about as
    much as the rollouts).
    """
    from ..core.engine import rollout
    from ..core.experiment import Session

    s = Session(dimension_settings(D, engine), "cpi2", list(range(seeds)))
    rng = np.random.default_rng(0)
    b = seeds * per_seed
    thetas = (
        s.theta0[None] + rng.standard_normal((b, s.theta0.size)) * np.abs(s.theta0).mean() * 0.1
    )

    def whole(reuse="bench"):
        return s.task.step_costs(s.run(thetas, reuse=reuse))

    whole()
    rate, times = _median_rate(whole, b, repeats)
    fresh, _ = _median_rate(lambda: whole(None), b, max(1, repeats // 2))
    t0 = time.perf_counter()
    sch = s.policy.schedules(thetas)
    sched_s = time.perf_counter() - t0
    buf = rollout(
        sch, s.policy.kappa, s.plant, s.x0, s.v0, engine
    )  # the same reused outputs as above
    kernel, ktimes = _median_rate(
        lambda: rollout(sch, s.policy.kappa, s.plant, s.x0, s.v0, engine, buf), b, repeats
    )
    return {
        "rollouts_per_s": rate,
        "kernel_rollouts_per_s": kernel,
        "fresh_rollouts_per_s": fresh,
        "D": D,
        "batch": b,
        "repeats": repeats,
        "call_s_median": float(np.median(times)),
        "call_s_min": float(min(times)),
        "kernel_call_s_median": float(np.median(ktimes)),
        "numpy_schedules_s": sched_s,
    }


def measure_reproduce(engine: str = "auto", quick: bool = False) -> dict:
    """Wall time of the full ``reproduce(load_settings("via-points"))`` (smaller when quick)."""
    from ..core.experiment import reproduce
    from ..core.settings import load_settings

    ov = {"experiment": {"engine": engine}}
    if quick:
        ov["experiment"].update(seeds=2, rollouts=200)
    settings = load_settings("via-points", overrides=ov)
    ex = settings["experiment"]
    t0 = time.perf_counter()
    reproduce(settings)
    wall = time.perf_counter() - t0
    return {
        "wall_s": wall,
        "algorithms": list(ex["algorithms"]),
        "seeds": ex["seeds"],
        "rollouts": ex["rollouts"],
        "engine": engine,
    }
