"""The per-step validators, in any dimension D.

Every value the fast path accepts is finite and in range, and every refusal names its category.
"""

import math

import numpy as np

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
    assert _outcome(validate_command, (a0, a1), Bounds(max_acceleration=m)) == _reference_command(
        a0, a1, m
    )


@given(VALUES, VALUES, VALUES, VALUES, BOUNDS, BOUNDS)
def test_validate_state_decides_like_the_definition(x0, x1, v0, v1, p, v):
    got = _outcome(validate_state, (x0, x1), (v0, v1), Bounds(max_position=p, max_velocity=v))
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
    assert _outcome(validate_command, a, Bounds(max_acceleration=1e5)) == category


# In D dimensions the validators decide component by component, as in the plane.
@given(st.integers(1, 4), st.data(), BOUNDS, BOUNDS)
def test_the_validators_decide_like_the_definition_in_any_dimension(D, data, p, v):
    x, w = (data.draw(st.lists(VALUES, min_size=D, max_size=D)) for _ in range(2))
    a = data.draw(st.lists(VALUES, min_size=D, max_size=D))
    b = Bounds(max_position=p, max_velocity=v, max_acceleration=p)
    comps = x + w
    want = (
        "state_nonfinite"
        if not all(math.isfinite(c) for c in comps)
        else "state_range"
        if max(map(abs, x)) > p or max(map(abs, w)) > v
        else None
    )
    assert _outcome(validate_state, x, w, b) == want
    want = (
        "command_nonfinite"
        if not all(math.isfinite(c) for c in a)
        else "command_range"
        if max(map(abs, a)) > p
        else None
    )
    assert _outcome(validate_command, a, b) == want


def _reason(fn, *args):
    try:
        fn(*args)
    except ValidationError as exc:
        return str(exc)
    return None


@pytest.mark.parametrize(
    "args, reason",
    [
        (((math.nan, 0.0), (0.0, 1.0)), "state holds NaN or Inf (x [nan, 0.0], v [0.0, 1.0])"),
        (((200.0, 0.0), (0.0, 1.0)), "state out of range (x [200.0, 0.0], v [0.0, 1.0])"),
        (((0.5,), (2e3,)), "state out of range (x [0.5], v [2000.0])"),
        (((0.0, 0.0, -1e3), (0.0, 0.0, 0.0)), "state out of range (x [0.0, 0.0, -1000.0], v"),
    ],
)
def test_state_refusals_say_what_the_state_was(args, reason):
    """The plane's wording, the same for any D; numpy scalars print as plain numbers."""
    assert _reason(validate_state, *args, Bounds()).startswith(reason)
    as_numpy = tuple(np.asarray(c, float) for c in args)
    assert _reason(validate_state, *as_numpy, Bounds()).startswith(reason)


@pytest.mark.parametrize(
    "a, reason",
    [
        ((math.inf, 0.0), "command [inf, 0.0] holds NaN or Inf"),
        ((0.0, -2e5), "command [0.0, -200000.0] exceeds 1e+05"),
        ((3e5,), "command [300000.0] exceeds 1e+05"),
    ],
)
def test_command_refusals_say_what_the_command_was(a, reason):
    assert _reason(validate_command, a, Bounds()) == reason
    assert _reason(validate_command, np.asarray(a), Bounds()) == reason


@pytest.mark.parametrize("D", [1, 2, 3])
def test_the_fused_steps_are_generated_from_the_laws(D):
    """Every statement and result of the core's laws stands in the fused per-step functions."""
    import ast

    from cpi2_ros.core.laws import command_source, step_source
    from cpi2_ros.core.validation import checked_laws, checked_step_source

    fused = checked_step_source(D)
    for law in (command_source(D), step_source(D)):
        fn = ast.parse(law).body[0]
        for stmt in fn.body[:-1]:
            assert f"    {ast.unparse(stmt)}\n" in fused
        for expr in fn.body[-1].value.elts:
            assert f" = {ast.unparse(expr)}\n" in fused
    command, step = checked_laws(D)
    with pytest.raises(ValidationError, match="state holds NaN"):
        command(*[1.0] * (D * D + 2 * D), 1.0, math.nan, *[0.0] * (2 * D - 1), Bounds())
    with pytest.raises(ValidationError) as exc:
        step(1.0, 1.0, 0.002, *[0.0] * (2 * D), *[2e5] * D, Bounds(), None)
    assert exc.value.category == "command_range"
