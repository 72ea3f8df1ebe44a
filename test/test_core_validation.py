"""The per-step validators.

Every value the fast path accepts is finite and in range, and every refusal names its category.
"""

import math

import pytest
from hypothesis import example, given
from hypothesis import strategies as st

from cpi2_ros.core.dynamics import impedance_command_xy, point_mass_step_xy
from cpi2_ros.core.validation import (
    Bounds,
    ValidationError,
    checked_impedance_command,
    checked_point_mass_step,
    validate_command,
    validate_state,
)

SPECIAL = st.sampled_from([math.nan, math.inf, -math.inf, 0.0, -0.0, 1e308, -1e308, 5e-324])
VALUES = st.one_of(st.floats(allow_nan=True, allow_infinity=True), SPECIAL)
BOUNDS = st.one_of(st.floats(min_value=0.0, max_value=1e12), st.just(math.inf))


def _reference_command(a0, a1, m):
    if not (math.isfinite(a0) and math.isfinite(a1)):
        return "command_nonfinite"
    return "command_range" if max(abs(a0), abs(a1)) > m else None


def _reference_state(x0, x1, v0, v1, p, v):
    if not all(math.isfinite(c) for c in (x0, x1, v0, v1)):
        return "state_nonfinite"
    return "state_range" if max(abs(x0), abs(x1)) > p or max(abs(v0), abs(v1)) > v else None


def _outcome(fn, *args):
    try:
        fn(*args)
    except ValidationError as exc:
        return exc.category
    return None


@given(VALUES, VALUES, BOUNDS)
def test_validate_command_decides_like_the_definition(a0, a1, m):
    assert _outcome(validate_command, a0, a1, Bounds(max_acceleration=m)) == _reference_command(
        a0, a1, m
    )


@given(VALUES, VALUES, VALUES, VALUES, BOUNDS, BOUNDS)
def test_validate_state_decides_like_the_definition(x0, x1, v0, v1, p, v):
    got = _outcome(validate_state, x0, x1, v0, v1, Bounds(max_position=p, max_velocity=v))
    assert got == _reference_state(x0, x1, v0, v1, p, v)


@pytest.mark.parametrize(
    "a, category",
    [
        ((math.nan, 0.0), "command_nonfinite"),
        ((math.inf, 0.0), "command_nonfinite"),
        ((0.0, -2e5), "command_range"),
        ((1e5, -1e5), None),
    ],
)
def test_validate_command_cases(a, category):
    assert _outcome(validate_command, *a, Bounds(max_acceleration=1e5)) == category


# The nodes' one-call steps must decide, compute and word their refusals exactly as the three
# calls they stand for.
STATE_VALUES = st.one_of(st.floats(-200.0, 200.0), SPECIAL)
ROWS = st.lists(st.one_of(st.floats(-1e3, 1e3), SPECIAL), min_size=8, max_size=8)


def _result(fn, *args):
    try:
        return "ok", fn(*args)
    except ValidationError as exc:
        return exc.category, str(exc)


def _three_calls_controller(row, kappa, x0, x1, v0, v1, b):
    validate_state(x0, x1, v0, v1, b)
    a0, a1 = impedance_command_xy(*row, kappa, x0, x1, v0, v1)
    validate_command(a0, a1, b)
    return a0, a1


def _three_calls_simulator(mdt, x0, x1, v0, v1, a0, a1, b):
    validate_command(a0, a1, b)
    y = point_mass_step_xy(*mdt, x0, x1, v0, v1, a0, a1)
    validate_state(*y, b)
    return y


def _same(got, want):
    if got[0] != "ok" or want[0] != "ok":
        return got == want
    return all(g == w or (math.isnan(g) and math.isnan(w)) for g, w in zip(got[1], want[1]))


@given(
    ROWS,
    st.floats(0.0, 100.0),
    STATE_VALUES,
    STATE_VALUES,
    STATE_VALUES,
    STATE_VALUES,
    BOUNDS,
    BOUNDS,
    BOUNDS,
)
@example(
    [1.0] * 8, 1.0, math.inf, 0.0, 0.0, 0.0, math.inf, math.inf, math.inf
)  # unbounded: inf still refused
@example([math.inf] + [1.0] * 7, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 1.0, math.inf)
def test_checked_impedance_command_is_the_three_calls(row, kappa, x0, x1, v0, v1, p, v, m):
    b = Bounds(max_position=p, max_velocity=v, max_acceleration=m)
    got = _result(checked_impedance_command, row, kappa, x0, x1, v0, v1, b)
    assert _same(got, _result(_three_calls_controller, row, kappa, x0, x1, v0, v1, b))


@given(
    STATE_VALUES, STATE_VALUES, STATE_VALUES, STATE_VALUES, VALUES, VALUES, BOUNDS, BOUNDS, BOUNDS
)
@example(
    math.inf, 0.0, 0.0, 0.0, 0.0, 0.0, math.inf, math.inf, math.inf
)  # unbounded: inf still refused
@example(0.0, 0.0, 0.0, 0.0, math.inf, 0.0, 1.0, 1.0, math.inf)
def test_checked_point_mass_step_is_the_three_calls(x0, x1, v0, v1, a0, a1, p, v, m):
    b = Bounds(max_position=p, max_velocity=v, max_acceleration=m)
    mdt = (1.0, 1.0, 0.002)
    got = _result(checked_point_mass_step, mdt, x0, x1, v0, v1, a0, a1, b)
    assert _same(got, _result(_three_calls_simulator, mdt, x0, x1, v0, v1, a0, a1, b))


@pytest.mark.parametrize(
    "a, category",
    [
        ((math.nan, 0.0), "command_nonfinite"),
        ((0.0, 2e5), "command_range"),
        ((1e4, 0.0), "state_range"),
    ],
)
def test_checked_point_mass_step_names_what_failed(a, category):
    # 1e4 m/s^2 for one 2 ms step: 20 m/s, beyond a 10 m/s bound; the others never reach the plant
    b = Bounds(max_velocity=10.0)
    assert (
        _result(checked_point_mass_step, (1.0, 0.0, 0.002), 0.0, 0.0, 0.0, 0.0, *a, b)[0]
        == category
    )


FINITE = st.floats(-10.0, 10.0)


@given(
    st.lists(st.floats(-1e3, 1e3), min_size=8, max_size=8),
    st.floats(0.0, 100.0),
    FINITE,
    FINITE,
    FINITE,
    FINITE,
)
def test_checked_impedance_command_computes_eq_1_bit_for_bit(row, kappa, x0, x1, v0, v1):
    """In range, the written-out law must give impedance_command_xy's floats exactly."""
    got = checked_impedance_command(row, kappa, x0, x1, v0, v1, Bounds(max_acceleration=1e12))
    assert got == impedance_command_xy(*row, kappa, x0, x1, v0, v1)


@given(
    st.floats(0.01, 100.0),
    st.floats(0.0, 100.0),
    st.floats(1e-4, 0.01),
    FINITE,
    FINITE,
    FINITE,
    FINITE,
    st.floats(-1e3, 1e3),
    st.floats(-1e3, 1e3),
)
def test_checked_point_mass_step_integrates_bit_for_bit(m, d, dt, x0, x1, v0, v1, a0, a1):
    got = checked_point_mass_step((m, d, dt), x0, x1, v0, v1, a0, a1)
    assert got == point_mass_step_xy(m, d, dt, x0, x1, v0, v1, a0, a1)
