"""The per-step validators: every value the fast path accepts is finite and in range, and every
refusal names its category."""

import math

import pytest
from hypothesis import given
from hypothesis import strategies as st

from cpi2_ros.core.validation import Bounds, ValidationError, validate_command, validate_state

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
    assert _outcome(validate_command, a0, a1, Bounds(max_acceleration=m)) == _reference_command(a0, a1, m)


@given(VALUES, VALUES, VALUES, VALUES, BOUNDS, BOUNDS)
def test_validate_state_decides_like_the_definition(x0, x1, v0, v1, p, v):
    got = _outcome(validate_state, x0, x1, v0, v1, Bounds(max_position=p, max_velocity=v))
    assert got == _reference_state(x0, x1, v0, v1, p, v)


@pytest.mark.parametrize("a, category", [((math.nan, 0.0), "command_nonfinite"), ((math.inf, 0.0), "command_nonfinite"),
                                         ((0.0, -2e5), "command_range"), ((1e5, -1e5), None)])
def test_validate_command_cases(a, category):
    assert _outcome(validate_command, *a, Bounds(max_acceleration=1e5)) == category
