"""The core in D dimensions.

The laws, the engines, the settings' D, policies, tasks and the force field.
"""

import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings as hyp_settings, strategies as st

from cpi2_ros.core import engine
from cpi2_ros.core.dynamics import (
    ForceField,
    PointMass,
    field_force_xy,
    impedance_command,
    impedance_command_xy,
    point_mass_step_xy,
)
from cpi2_ros.core.engine import rollout, run_policy
from cpi2_ros.core.experiment import Session
from cpi2_ros.core.laws import laws
from cpi2_ros.core.policies import build_policy, make_policy, policy_fields
from cpi2_ros.core.settings import SettingsError, load_settings, n_dof
from cpi2_ros.core.tasks import make_task
from cpi2_ros.core.validation import ValidationError, validate_policy

F = st.floats(-1e3, 1e3)
PRESETS = Path(__file__).resolve().parents[1] / "config" / "presets"
PRESET = {1: PRESETS / "via-points-1d.yaml", 3: PRESETS / "via-points-3d.yaml"}
COUPLING_3D = PRESETS / "coupling-3d.yaml"
needs_numba = pytest.mark.skipif(not engine.numba_available(), reason="numba not installed")


@given(st.lists(F, min_size=13, max_size=13), st.lists(F, min_size=9, max_size=9))
def test_plane_laws_are_the_planar_expressions(c, s):
    """The generated laws for D = 2 are, bit for bit, the expressions the graph's nodes run."""
    K00, K01, K10, K11, xr0, xr1, vr0, vr1, kappa, x0, x1, v0, v1 = c
    e0, e1 = xr0 - x0, xr1 - x1
    assert impedance_command_xy(*c) == (
        (K00 * e0 + K01 * e1) + kappa * (vr0 - v0),
        (K10 * e0 + K11 * e1) + kappa * (vr1 - v1),
    )
    m, d = abs(s[0]) + 0.1, abs(s[1])
    dt, (x0, x1, v0, v1, a0, a1, f0) = 0.002, s[2:]
    w0, w1 = (
        v0 + dt * ((m * a0 + d * v0 - d * v0 + f0) / m),
        v1 + dt * ((m * a1 + d * v1 - d * v1 + 0.0) / m),
    )
    assert point_mass_step_xy(m, d, dt, x0, x1, v0, v1, a0, a1, f0) == (
        x0 + dt * w0,
        x1 + dt * w1,
        w0,
        w1,
    )
    assert laws(2).command is impedance_command_xy and laws(2).step is point_mass_step_xy


@hyp_settings(max_examples=60, deadline=None)
@given(st.integers(1, 5), st.integers(0, 2**31))
def test_float_and_array_laws_agree_in_any_dimension(D, seed):
    """The node path (Python floats, one step) and the numpy path give the same bits in every D."""
    rng = np.random.default_rng(seed)
    K, xr, vr, x, v = rng.normal(size=(D, D)) * 100, *rng.normal(size=(4, D))
    a = impedance_command(K[None], xr[None], vr[None], 10.0, x[None], v[None])[0]
    want = laws(D).command(
        *K.ravel().tolist(), *xr.tolist(), *vr.tolist(), 10.0, *x.tolist(), *v.tolist()
    )
    assert a.tolist() == list(want)
    xn, vn = PointMass(1.3, 0.7, 0.002).step(x[None], v[None], a[None])
    assert [*xn[0].tolist(), *vn[0].tolist()] == list(laws(D).step(1.3, 0.7, 0.002, *x, *v, *a))


def _axis_field(D, rng, divergence=300.0):
    start, end = rng.normal(size=D), rng.normal(size=D)
    e = (end - start) / np.linalg.norm(end - start)
    p = rng.normal(size=D)
    p = 3.0 * (p - (p @ e) * e)  # a push across: perpendicular to the axis
    return ForceField(tuple(start), tuple(end), divergence, 0.1, (0.7, *p), (-1.0, 2.0)), e, p


@pytest.mark.parametrize("D", [1, 3, 4])
def test_force_field_is_the_documented_formula_in_any_dimension(D):
    """F(x) = f_e e + (beta r_perp / (1 + |r_perp|^2 / w^2) + p_across) in the stretch, else 0."""
    rng = np.random.default_rng(D)
    field, e, p = _axis_field(D, rng)
    a = np.asarray(field.start)
    x = a + rng.normal(size=(200, D)) * 0.5
    r = x - a
    s = r @ e
    rp = r - s[:, None] * e
    inside = ((s >= -1.0) & (s < 2.0))[:, None]
    want = inside * (0.7 * e + 300.0 * rp / (1 + (rp**2).sum(-1, keepdims=True) / 0.01) + p)
    np.testing.assert_allclose(field.force(x), want, rtol=1e-9, atol=1e-9)
    assert np.allclose(field.across @ e, 0) and np.allclose(
        field.across @ field.across.T, np.eye(D - 1)
    )


def test_planar_push_forms_agree():
    """In the plane [f_e, f_n] and [f_e, the across push as a 2-vector] are one field.

    Wrong pushes are refused.
    """
    a = ForceField((0.0, 0.0), (3.0, 4.0), 50.0, 0.1, (1.0, 2.0), (0.0, 9.0))
    b = ForceField((0.0, 0.0), (3.0, 4.0), 50.0, 0.1, (1.0, -1.6, 1.2), (0.0, 9.0))
    x = np.random.default_rng(0).normal(size=(50, 2))
    np.testing.assert_allclose(a.force(x), b.force(x), rtol=1e-12, atol=1e-12)
    assert field_force_xy(a.params, 0.3, 0.4) == tuple(a.force(np.array([0.3, 0.4])).tolist())
    with pytest.raises(ValueError, match="not perpendicular"):
        ForceField((0.0, 0.0, 0.0), (1.0, 0.0, 0.0), push=(0.0, 1.0, 1.0, 0.0), stretch=(0.0, 1.0))
    with pytest.raises(ValueError, match="vector of D = 3"):
        ForceField((0.0, 0.0, 0.0), (1.0, 0.0, 0.0), push=(0.0, 1.0), stretch=(0.0, 1.0))


@needs_numba
@pytest.mark.parametrize("D", [1, 3, 5])
@pytest.mark.parametrize("kind", ["cdmp", "dmp"])
def test_engines_agree_in_any_dimension(D, kind):
    """Whole rollouts (numba kernel with the schedules inside), numpy, and schedules + kernel.

    The same bits, with a force field too; the DMP with feed-forward.
    """
    rng = np.random.default_rng(D)
    start, goal = np.zeros(D), np.ones(D)
    st = {
        "n_steps": 60,
        "dt": 0.002,
        "n_basis": 6,
        "width": 0.5,
        "kappa_v": 10.0,
        "min_eigenvalue": 1.0,
    }
    if kind == "dmp":
        st.update(
            alpha_z=25.0,
            beta_z=6.25,
            nu_end=0.01,
            start=start.tolist(),
            goal=goal.tolist(),
            feedforward=1.0,
        )
    policy = build_policy(kind, st, D)
    th = rng.normal(size=(7, policy.dim))
    k = th[:, D * 6 :]
    k += 150.0 * (
        np.tile(np.eye(D)[np.triu_indices(D)], 6) if kind == "cdmp" else 1.0
    )  # SPS stiffness
    for field in (None, _axis_field(D, rng)[0]):
        plant = PointMass(1.0, 1.0, 0.002, field)
        got = [run_policy(policy, th, plant, start, goal * 0.1, e) for e in ("numba", "numpy")]
        got.append(rollout(policy.schedules(th), policy.kappa, plant, start, goal * 0.1, "numba"))
        for name in ("x", "v", "a", "K", "x_ref"):
            assert all(np.array_equal(getattr(got[0], name), getattr(g, name)) for g in got[1:]), (
                name
            )


@pytest.mark.parametrize(
    "key, value",
    [
        ("plant.x0", [0.0, 0.0]),
        ("plant.v0", [0.0]),
        ("demo.goal", [1.0, 1.0]),
        ("demo.jitter", [0.1, 0.1, 0.1, 0.1]),
        ("task.via_points", [[0.4, 0.2, 0.5], [0.6, 0.8]]),
    ],
)
def test_every_dimension_sized_setting_is_checked_against_demo_start(key, value):
    section, name = key.split(".")
    with pytest.raises(SettingsError, match=rf"'{key}'.*D = 3 is the length of demo.start"):
        load_settings("via-points", PRESET[3], {section: {name: value}})


def test_task_and_field_settings_are_checked_where_used():
    with pytest.raises(SettingsError, match=r"'task\.via_gains' must hold 3 x 3"):
        load_settings("via-gains", PRESET[3])
    with pytest.raises(
        SettingsError, match=r"'task\.corridor' must hold two different points of 3"
    ):
        load_settings("coupling", COUPLING_3D, {"task": {"corridor": [[0.0, 0.0], [1.0, 1.0]]}})
    with pytest.raises(
        SettingsError, match=r"'plant\.field\.start' must hold 3 numbers while the field acts"
    ):
        load_settings("coupling", PRESET[3])
    with pytest.raises(SettingsError, match=r"'plant\.field\.start'"):
        load_settings(
            "via-points",
            PRESET[3],
            {"plant": {"field": {"divergence": 10.0, "stretch": [0.0, 1.0]}}},
        )
    with pytest.raises(SettingsError, match=r"'plant\.field\.push'.*perpendicular"):
        load_settings(
            "coupling", COUPLING_3D, {"plant": {"field": {"push": [0.0, 1.0, 0.0, 0.0]}}}
        )
    with pytest.raises(SettingsError, match=r"'plant\.field\.push'.*vector of D = 3"):
        load_settings("coupling", COUPLING_3D, {"plant": {"field": {"push": [0.0, 4.0]}}})
    s = load_settings(
        "via-gains", PRESET[3], {"task": {"via_gains": [np.diag([200.0, 100, 150]).tolist()] * 2}}
    )
    assert n_dof(s) == 3 and n_dof(load_settings("via-points", PRESET[1])) == 1


@pytest.mark.parametrize("D", [1, 3])
@pytest.mark.parametrize("kind", ["cdmp", "dmp"])
def test_policy_messages_in_any_dimension(D, kind):
    """Check a D-dimensional policy's fields against validate_policy for that D.

    They pass, rebuild the same theta, and are refused as another D or with a non-SPS or asymmetric
    K_j.
    """
    policy, theta = make_policy(load_settings("via-points", PRESET[D]), kind)
    fields = policy_fields(policy, theta, 7)
    checked = validate_policy(kind, fields, n_dof=None)
    assert checked["n_dof"] == D and validate_policy(kind, fields, n_dof=D)["rollout_id"] == 7
    again = build_policy(kind, checked["structure"], checked["n_dof"])
    assert np.array_equal(again.join(checked["params"]), theta)
    with pytest.raises(ValidationError, match=f"{D}-dimensional, expected D = 2"):
        validate_policy(kind, fields)
    if kind == "cdmp" and D == 3:
        bad = dict(fields, K=fields["K"].copy())
        bad["K"][2] = np.diag([100.0, -5.0, 100.0])
        with pytest.raises(ValidationError, match="basis 2 is not positive semi-definite") as err:
            validate_policy(kind, bad, n_dof=3)
        assert err.value.category == "policy_stiffness"
        bad["K"][2] = [[100.0, 5.0, 0.0], [0.0, 100.0, 0.0], [0.0, 0.0, 100.0]]
        with pytest.raises(ValidationError, match="K_2 is not symmetric"):
            validate_policy(kind, bad, n_dof=3)


def test_coupling_cost_in_three_dimensions_is_the_documented_equation():
    """Check the coupling cost in D dimensions.

    r_t = w_c (|r_perp(x_{t+1})|^2 + |r_perp(x_{t,d})|^2) + w_K tr K_t + 1/2 r |a|^2, and the
    terminal cost at the end.
    """
    s = load_settings("coupling", COUPLING_3D)
    task, sess = make_task(s), Session(s, "cpi2", [0])
    tr = sess.run(sess.learner.ask()[0])
    c, g = np.zeros(3), np.array([1.0, 0.6, 0.8])
    e = g / np.linalg.norm(g)

    def perp2(x):
        r = x - c
        return ((r - (r @ e)[..., None] * e) ** 2).sum(-1)

    want = (
        1e7 * (perp2(tr.x[:, 1:]) + perp2(tr.x_ref))
        + np.trace(tr.K, axis1=-2, axis2=-1)
        + 0.5e-3 * (tr.a**2).sum(-1)
    )
    want[:, -1] += 1e6 * (((tr.x[:, -1] - g) ** 2).sum(-1) + ((tr.x_ref[:, -1] - g) ** 2).sum(-1))
    np.testing.assert_allclose(task.step_costs(tr), want, rtol=1e-9)
    np.testing.assert_allclose(
        task.errors(tr)[:, 0], np.sqrt(perp2(tr.x[:, 1:])).max(-1), rtol=1e-9
    )
    assert sess.plant.field is not None and sess.plant.field.n_dof == 3


@pytest.mark.parametrize("D", [1, 3])
def test_cdmp_reproduces_the_demonstration_in_any_dimension(D):
    """The fitted C-DMP's closed loop follows the D-dimensional min-jerk demo to a few mm."""
    s = load_settings("via-points", PRESET[D])
    sess = Session(s, "cpi2", [0])
    x = sess.run(sess.theta0[None]).x[0, :-1]
    from cpi2_ros.core.policies import demonstrations

    demo = demonstrations(s, sess.policy.basis.t)[0][0]
    assert x.shape == demo.shape == (250, D)
    assert np.abs(x - demo).max() < 5e-3


def test_three_dimensional_learning_uses_the_coupling_terms():
    """C-PI² in D = 3.

    300 rollouts bring both via-points closer, and the learned K_t have coupling terms (every K_t
    SPS, none at the start).
    """
    s = load_settings("via-points", PRESET[3], {"experiment": {"rollouts": 300}})
    sess = Session(s, "cpi2", [0, 1]).run_all()
    K = sess.policy.schedules(sess.learner.mean).K
    rows, cols = np.triu_indices(3, 1)
    assert np.all(sess.policy.schedules(sess.theta0[None]).K[..., rows, cols] == 0)
    assert np.all(np.abs(K[..., rows, cols]).max(axis=(1, 2)) > 10.0)
    assert np.all(np.linalg.eigvalsh(K)[..., 0] > 0)
    init = sess.task.errors(sess.run(sess.theta0[None]))[0]
    assert np.all(sess.task.errors(sess.run(sess.learner.mean)) < 0.5 * init)


def test_one_dimensional_skill_is_learned():
    """D = 1: C-PI² reaches the 1 cm task on both seeds within 400 rollouts."""
    s = load_settings("via-points", PRESET[1], {"experiment": {"rollouts": 400}})
    sess = Session(s, "cpi2", [0, 1]).run_all()
    assert all(r is not None for r in sess.evaluations.rollouts_to_task())
    assert math.isclose(
        sess.result()["initial_errors"][0], abs(0.4 - sess.run(sess.theta0[None]).x[0, 100, 0])
    )


def test_an_idle_field_is_checked_too():
    """A field that exerts no force is still checked (its numbers are simulator parameters)."""
    with pytest.raises(ValueError, match="width > 0"):
        ForceField.from_settings(
            {
                "start": [0.0, 0.0],
                "end": [1.0, 1.0],
                "divergence": 0.0,
                "width": 0.0,
                "push": [0.0, 0.0],
                "stretch": [0.0, 0.0],
            }
        )
    assert (
        ForceField.from_settings(load_settings("via-points", PRESET[3])["plant"]["field"]) is None
    )
