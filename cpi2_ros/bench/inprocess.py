"""The in-process figures: the numba compile, batched engine rollouts, a whole ``reproduce``."""

from __future__ import annotations

import time

import numpy as np


def measure_numba_compile() -> float | None:
    """Seconds of the engine's first (compiling) call; None without numba."""
    from ..core.dynamics import PointMass
    from ..core.engine import numba_available, rollout
    from ..core.policies import Schedules

    if not numba_available():
        return None
    z = np.zeros((1, 2, 2))
    sch = Schedules(x_ref=z, v_ref=z.copy(), K=np.zeros((1, 2, 2, 2)))
    t0 = time.perf_counter()
    rollout(sch, 1.0, PointMass(1.0, 1.0, 0.002), [0.0, 0.0], [0.0, 0.0], "numba")
    return time.perf_counter() - t0


def measure_inprocess_rollouts(seeds: int = 10, per_seed: int = 60, repeats: int = 10,
                               engine: str = "auto") -> dict:
    """Rollouts/s of one batched engine call (seeds x per_seed C-DMP rollouts), median of ``repeats``."""
    from ..core.engine import rollout
    from ..core.experiment import Session
    from ..core.settings import load_settings

    s = Session(load_settings("via-points"), "cpi2", list(range(seeds)))
    rng = np.random.default_rng(0)
    thetas = s.theta0[None] + rng.standard_normal((seeds * per_seed, s.theta0.size)) * np.abs(s.theta0).mean() * 0.1
    t0 = time.perf_counter()
    sch = s.policy.schedules(thetas)
    sched_s = time.perf_counter() - t0
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        rollout(sch, s.policy.kappa, s.plant, s.x0, s.v0, engine)
        times.append(time.perf_counter() - t0)
    b = thetas.shape[0]
    med = float(np.median(times))
    return {"rollouts_per_s": b / med, "batch": b, "repeats": repeats, "call_s_median": med,
            "call_s_min": float(min(times)), "schedules_s": sched_s}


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
    return {"wall_s": wall, "algorithms": list(ex["algorithms"]), "seeds": ex["seeds"], "rollouts": ex["rollouts"],
            "engine": engine}
