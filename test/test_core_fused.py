"""The compiled loops of core.fused give the bits of the numpy code they replace."""

import numpy as np
import pytest

from cpi2_ros.core import fused
from cpi2_ros.core.engine import Trajectory, numba_available
from cpi2_ros.core.settings import load_settings
from cpi2_ros.core.tasks import ViaPoints, _norms, _squares

needs_numba = pytest.mark.skipif(not numba_available(), reason="numba not installed")


@needs_numba
@pytest.mark.parametrize("shape", [(1, 10, 250), (10, 10, 250), (3, 2, 7), (2, 6, 1)])
def test_cost_to_go_and_exponents_match_numpy(shape):
    rng = np.random.default_rng(sum(shape))
    S, K, N = shape
    costs = np.abs(rng.standard_normal((S, K - K // 2, N))) * 10.0 ** rng.integers(-3, 4)
    reused = rng.standard_normal((S, K // 2, N))
    a, b = np.empty(shape), np.empty(shape)
    fused.cost_to_go(reused, costs, a)
    fused.cost_to_go_numpy(reused, costs, b)
    assert a.tobytes() == b.tobytes()
    a[:, :, : N // 2] = a[:, :1, : N // 2]  # steps where every rollout agrees: span 0
    x, y = np.empty(shape), np.empty(shape)
    got, want = fused.exponents(a, 10.0, x), fused.exponents_numpy(a, 10.0, y)
    assert got.tobytes() == want.tobytes()
    assert np.all(got <= 0) and np.isfinite(got).all()


@needs_numba
def test_via_costs_match_numpy():
    task = ViaPoints(load_settings("via-points"))
    rng = np.random.default_rng(3)
    x, a = rng.standard_normal((7, 251, 2)), rng.standard_normal((7, 250, 2)) * 50
    r, sq = fused.via_costs(task, x, a)
    d = x[:, task.via_steps] - task.points
    want = 0.5 * task.control_weight * _squares(a)
    want[:, task.via_steps] += task.weight * _squares(d)
    assert r.tobytes() == want.tobytes()
    assert np.sqrt(sq).tobytes() == _norms(d).tobytes()
    traj = Trajectory(x, None, a, None, None)
    cost, _, errors, _ = task.evaluate(traj)
    assert cost.tobytes() == want.sum(axis=-1).tobytes()
    assert fused.via_costs(task, x[:, :, :1].copy(), None) is None  # not the plane
