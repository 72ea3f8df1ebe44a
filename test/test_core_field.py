"""The force field of the plant: its formula, and the same bits everywhere.

The engine, the numpy path and the simulator's step agree.
"""

import math

import numpy as np
import pytest
from hypothesis import given, settings as hyp_settings, strategies as st

from cpi2_ros.core import engine
from cpi2_ros.core.dynamics import ForceField, PointMass, field_force_xy, point_mass_step_xy
from cpi2_ros.core.engine import plant_from_settings
from cpi2_ros.core.settings import load_settings
from cpi2_ros.core.validation import Bounds
from cpi2_ros.graph.rollout_guard import start_record
from cpi2_ros.graph.simulator import SimulatorMachine

F = st.floats(-3.0, 3.0)


def _field(start, angle, length, divergence, width, push, stretch):
    end = (start[0] + length * math.cos(angle), start[1] + length * math.sin(angle))
    return ForceField(start, end, divergence, width, push, stretch)


FIELD = st.builds(
    _field,
    st.tuples(F, F),
    st.floats(0.0, 2 * math.pi),
    st.floats(0.01, 3.0),
    st.floats(0.0, 2000.0),
    st.floats(0.001, 1.0),
    st.tuples(st.floats(-50, 50), st.floats(-50, 50)),
    st.tuples(st.floats(-1.0, 0.5), st.floats(0.5, 4.0)),
)


@given(FIELD, F, F)
def test_field_force_is_the_documented_formula(field, x0, x1):
    """F(x) = f_e e + (beta y / (1 + (y/w)^2) + f_n) n inside the stretch, zero outside."""
    a, b = np.array(field.start), np.array(field.end)
    e = (b - a) / np.linalg.norm(b - a)
    n = np.array([-e[1], e[0]])
    r = np.array([x0, x1]) - a
    s, y = r @ e, r @ n
    inside = field.stretch[0] <= s < field.stretch[1]
    want = (
        field.push[0] * e
        + (field.divergence * y / (1 + (y / field.width) ** 2) + field.push[1]) * n
    ) * inside
    got = np.array(field_force_xy(field.params, x0, x1))
    np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-9 * (1 + np.abs(want).max()))


@hyp_settings(max_examples=200)
@given(
    FIELD,
    st.floats(0.1, 10.0),
    st.floats(0.0, 10.0),
    F,
    F,
    F,
    F,
    st.floats(-1e3, 1e3),
    st.floats(-1e3, 1e3),
)
def test_simulator_step_with_field_is_the_core_step_bit_for_bit(
    field, m, d, x0, x1, v0, v1, a0, a1
):
    """The simulator's step = point_mass_step_xy with field_force_xy = PointMass.step."""
    dt = 0.002
    f0, f1 = field_force_xy(field.params, x0, x1)
    want = point_mass_step_xy(m, d, dt, x0, x1, v0, v1, a0, a1, f0, f1)
    sim = SimulatorMachine(
        PointMass(m, d, dt, field),
        [0.0, 0.0],
        [0.0, 0.0],
        Bounds(max_position=1e9, max_velocity=1e9),
    )
    sim.start(start_record(0, 1, 2, 0, 0))
    sim.xv = (x0, x1, v0, v1)
    got = sim.command(sim.t_ns, [a0, a1])
    assert got == want
    xn, vn = PointMass(m, d, dt, field).step(
        np.array([x0, x1]), np.array([v0, v1]), np.array([a0, a1])
    )
    assert (xn.tolist(), vn.tolist()) == ([want[0], want[1]], [want[2], want[3]])


def test_no_field_is_the_paper_plant_bit_for_bit():
    """Without a field (the default), the plant step is the force-free one exactly."""
    rng = np.random.default_rng(0)
    x, v, a = rng.normal(size=(3, 50, 2))
    plant = plant_from_settings(load_settings("via-points"))
    assert plant.field is None
    xn, vn = plant.step(x, v, a)
    want = point_mass_step_xy(
        1.0, 1.0, 0.002, x[:, 0], x[:, 1], v[:, 0], v[:, 1], a[:, 0], a[:, 1]
    )
    assert np.array_equal(xn, np.stack(want[:2], -1)) and np.array_equal(
        vn, np.stack(want[2:], -1)
    )


@pytest.mark.skipif(not engine.numba_available(), reason="numba not installed")
def test_engines_agree_exactly_with_the_coupling_field():
    """Check the numba kernel against the numpy path on coupling-task rollouts (field on)."""
    from cpi2_ros.core.experiment import Session

    s = load_settings("coupling", overrides={"experiment": {"rollouts": 20}})
    sess = Session(s, "cpi2", [0])
    th = sess.learner.ask()[0]
    sch = sess.policy.schedules(th)
    a = engine.rollout(sch, sess.policy.kappa, sess.plant, [0, 0], [0, 0], "numpy")
    b = engine.rollout(sch, sess.policy.kappa, sess.plant, [0, 0], [0, 0], "numba")
    assert sess.plant.field is not None
    assert np.array_equal(a.x, b.x) and np.array_equal(a.v, b.v)
    # and the field acts: without it the same commands lead elsewhere
    free = engine.plant_deviation(PointMass(1.0, 1.0, 0.002), [0, 0], [0, 0], a.x, a.v, a.a)
    assert np.all(free > 1e-6)
    assert np.all(engine.plant_deviation(sess.plant, [0, 0], [0, 0], a.x, a.v, a.a) == 0)


def test_coupling_field_pushes_across_on_its_stretch_only():
    """Check the coupling preset: 4 N across the 45-degree axis from 1.2 m along it on."""
    field = plant_from_settings(load_settings("coupling")).field
    n = np.array([-1.0, 1.0]) / np.sqrt(2)
    before, after = np.array([0.5, 0.5]), np.array([0.95, 0.95])
    assert field.force(before).tolist() == [0.0, 0.0]
    np.testing.assert_allclose(field.force(after), 4.0 * n, rtol=1e-12)


@pytest.mark.parametrize(
    "kw, word",
    [
        ({"width": 0.0}, "width"),
        ({"divergence": -1.0}, "divergence"),
        ({"end": (0.0, 0.0)}, "differ"),
        ({"stretch": (2.0, 1.0)}, "stretch"),
        ({"push": (math.nan, 0.0)}, "finite"),
    ],
)
def test_bad_field_is_refused(kw, word):
    with pytest.raises(ValueError, match=word):
        ForceField(**kw)
