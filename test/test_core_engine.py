"""Batched rollout engine: numba == numpy, shared step functions, single-state loop equivalence."""

import numpy as np
import pytest

from cpi2_ros.core import engine
from cpi2_ros.core.dynamics import PointMass, impedance_command
from cpi2_ros.core.exploration import perturb
from cpi2_ros.core.policies import Schedules, make_policy
from cpi2_ros.core.settings import load_settings

needs_numba = pytest.mark.skipif(not engine.numba_available(), reason="numba not installed")
ENGINES = ["numpy"] + (["numba"] if engine.numba_available() else [])


def random_schedules(rng, B=6, N=120):
    A = rng.normal(0, 15, (B, N, 2, 2))
    K = A @ np.swapaxes(A, -1, -2) + np.eye(2)
    return Schedules(rng.normal(0, 1, (B, N, 2)), rng.normal(0, 1, (B, N, 2)), K)


@needs_numba
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_numba_equals_numpy_exactly(seed):
    """The compiled kernel and the numpy path give bit-identical x, v and a on random schedules."""
    rng = np.random.default_rng(seed)
    sch = random_schedules(rng)
    plant = PointMass(mass=rng.uniform(0.5, 2), damping=rng.uniform(0, 3), dt=0.002)
    x0, v0 = rng.normal(0, 1, 2), rng.normal(0, 1, 2)
    a = engine.rollout(sch, 7.3, plant, x0, v0, "numpy")
    b = engine.rollout(sch, 7.3, plant, x0, v0, "numba")
    assert np.array_equal(a.x, b.x) and np.array_equal(a.v, b.v) and np.array_equal(a.a, b.a)
    assert np.array_equal(a.K, sch.K) and np.array_equal(a.x_ref, sch.x_ref)
    assert a.x.shape == (6, 121, 2) and a.a.shape == (6, 120, 2)
    assert np.array_equal(a.x[:, 0], np.broadcast_to(x0, (6, 2)))


def _perturbed(s, policy, theta0, seed: int, n: int):
    """Return ``n`` explored parameter vectors around ``theta0`` (one seed's rng ``seed``)."""
    sd = policy.noise_scale(s["exploration"])
    return perturb(policy, theta0[None], sd, [np.random.default_rng(seed)], n)[0]


@needs_numba
def test_numba_equals_numpy_on_policy_rollouts():
    """Both engines agree exactly on perturbed C-DMP and DMP rollouts of the real task.

    Whole rollouts (run_policy) too, for batches of every size modulo a block.
    """
    s = load_settings("via-points")
    for kind in ("cdmp", "dmp"):
        policy, theta0 = make_policy(s, kind)
        th = _perturbed(s, policy, theta0, 0, 9)
        sch = policy.schedules(th)
        plant = engine.plant_from_settings(s)
        a = engine.rollout(sch, policy.kappa, plant, [0, 0], [0, 0], "numpy")
        b = engine.rollout(sch, policy.kappa, plant, [0, 0], [0, 0], "numba")
        assert np.array_equal(a.x, b.x) and np.array_equal(a.a, b.a)
        for B in range(1, 10):
            a = engine.run_policy(policy, th[:B], plant, [0, 0], [0, 0], "numpy")
            b = engine.run_policy(policy, th[:B], plant, [0, 0], [0, 0], "numba")
            for f in ("x", "v", "a", "K", "x_ref"):
                assert getattr(a, f).tobytes() == getattr(b, f).tobytes(), (kind, B, f)


def test_numpy_path_calls_shared_step_functions(monkeypatch):
    """The numpy engine calls dynamics.impedance_command and PointMass.step once per step."""
    calls = {"cmd": 0, "step": 0}
    orig_step = PointMass.step

    def cmd(*args, **kw):
        calls["cmd"] += 1
        return impedance_command(*args, **kw)

    def step(self, x, v, a):
        calls["step"] += 1
        return orig_step(self, x, v, a)

    monkeypatch.setattr(engine, "impedance_command", cmd)
    monkeypatch.setattr(PointMass, "step", step)
    sch = random_schedules(np.random.default_rng(0), B=3, N=17)
    ref = engine.rollout(sch, 5.0, PointMass(), [0, 0], [0, 0], "numpy")
    assert calls == {"cmd": 17, "step": 17}
    # and its output is what those functions make it: a zero command leaves the mass coasting
    monkeypatch.setattr(
        engine, "impedance_command", lambda K, xr, vr, kappa, x, v: np.zeros_like(x)
    )
    coast = engine.rollout(sch, 5.0, PointMass(dt=0.01), [0, 0], [1.0, -2.0], "numpy")
    np.testing.assert_allclose(coast.x[0, -1], [0.17, -0.34], rtol=1e-12)
    assert not np.allclose(ref.x, 0)


def test_single_state_loop_equals_batched_engine():
    """Looping impedance_command + PointMass.step on (2,) arrays, as the nodes do, = the engine."""
    s = load_settings("via-points")
    plant = engine.plant_from_settings(s)
    for kind in ("cdmp", "dmp"):
        policy, theta0 = make_policy(s, kind)
        th = _perturbed(s, policy, theta0, 4, 3)
        sch = policy.schedules(th)
        for eng in ENGINES:
            batch = engine.rollout(sch, policy.kappa, plant, [0.0, 0.0], [0.0, 0.0], eng)
            for b in range(3):
                x, v = np.zeros(2), np.zeros(2)
                xs, us = [x], []
                for i in range(sch.K.shape[1]):
                    a = impedance_command(
                        sch.K[b, i], sch.x_ref[b, i], sch.v_ref[b, i], policy.kappa, x, v
                    )
                    assert a.shape == (2,)
                    x, v = plant.step(x, v, a)
                    xs.append(x)
                    us.append(a)
                xs, us = np.array(xs), np.array(us)
                assert np.abs(xs - batch.x[b]).max() <= 1e-12 * np.abs(batch.x[b]).max()
                assert np.abs(us - batch.a[b]).max() <= 1e-12 * np.abs(batch.a[b]).max()


def test_impedance_command_formula():
    """A = K (x_ref - x) + kappa (v_ref - v) with a full (coupled) K."""
    K = np.array([[200.0, -30.0], [-30.0, 120.0]])
    x_ref, v_ref, x, v = (
        np.array([1.0, 2.0]),
        np.array([0.5, -0.5]),
        np.array([0.2, 0.1]),
        np.array([1.0, 1.0]),
    )
    np.testing.assert_allclose(
        impedance_command(K, x_ref, v_ref, 10.0, x, v),
        K @ (x_ref - x) + 10.0 * (v_ref - v),
        rtol=1e-14,
    )


def test_point_mass_step_is_semi_implicit_euler():
    """U = m a + d v cancels the damping, so v' = v + dt a and x' = x + dt v'."""
    p = PointMass(mass=2.0, damping=3.0, dt=0.01)
    x, v, a = np.array([0.1, 0.2]), np.array([1.0, -1.0]), np.array([5.0, 7.0])
    x1, v1 = p.step(x, v, a)
    np.testing.assert_allclose(v1, v + 0.01 * a, rtol=1e-14)
    np.testing.assert_allclose(x1, x + 0.01 * v1, rtol=1e-14)


def test_unknown_engine_raises():
    """An unknown engine name raises ValueError."""
    sch = random_schedules(np.random.default_rng(0), B=1, N=3)
    with pytest.raises(ValueError):
        engine.rollout(sch, 1.0, PointMass(), [0, 0], [0, 0], "cuda")


@pytest.mark.parametrize("eng", ENGINES)
def test_command_deviation_is_zero_for_the_law_and_sees_any_other(eng):
    """Commands of a rollout under its own schedules deviate by exactly 0.

    A changed gain or command shows.
    """
    rng = np.random.default_rng(5)
    sch = random_schedules(rng, B=3, N=50)
    plant = PointMass()
    tr = engine.rollout(sch, 10.0, plant, [0.0, 0.0], [0.0, 0.0], eng)
    assert np.array_equal(engine.command_deviation(sch, 10.0, tr.x, tr.v, tr.a), np.zeros(3))
    a = tr.a.copy()
    a[1, 17, 0] *= 1 + 1e-6
    dev = engine.command_deviation(sch, 10.0, tr.x, tr.v, a)
    assert dev[0] == dev[2] == 0.0 and 1e-9 < dev[1] < 1e-5
    K = sch.K.copy()
    K[2, 3] += 1.0  # another stiffness at one step
    dev = engine.command_deviation(Schedules(sch.x_ref, sch.v_ref, K), 10.0, tr.x, tr.v, tr.a)
    assert dev[2] > 1e-6 and dev[0] == dev[1] == 0.0
    assert engine.command_deviation(sch, 10.5, tr.x, tr.v, tr.a).min() > 0  # another damping


@pytest.mark.parametrize("eng", ENGINES)
def test_plant_deviation_is_zero_for_the_plant_and_sees_any_other(eng):
    """A rollout's states follow the plant under its commands exactly.

    Another plant, start, command or state shows.
    """
    rng = np.random.default_rng(6)
    sch = random_schedules(rng, B=3, N=40)
    plant = PointMass(mass=1.5, damping=0.5, dt=0.002)
    x0, v0 = np.array([0.1, -0.2]), np.array([0.0, 0.3])
    tr = engine.rollout(sch, 10.0, plant, x0, v0, eng)
    assert np.array_equal(engine.plant_deviation(plant, x0, v0, tr.x, tr.v, tr.a), np.zeros(3))
    assert (
        engine.plant_deviation(
            PointMass(mass=1.6, damping=0.5, dt=0.002), x0, v0, tr.x, tr.v, tr.a
        ).min()
        > 0
    )
    assert (
        engine.plant_deviation(plant, x0 + 1e-6, v0, tr.x, tr.v, tr.a).min() > 1e-9
    )  # another start
    a = tr.a.copy()
    a[0, 10, 1] += 1e-3  # a command the states did not see
    x = tr.x.copy()
    x[2, 25, 0] += 1e-6  # a state off the trajectory
    dev = engine.plant_deviation(plant, x0, v0, x, tr.v, a)
    assert dev[0] > 1e-9 and dev[1] == 0.0 and dev[2] > 1e-9
