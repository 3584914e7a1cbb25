"""Interval enclosures are sound: every sampled point's value lies in the enclosure."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import assume, event, given, settings
from hypothesis import strategies as st

from nnsynth_spec.diagnostics import DomainError
from nnsynth_spec.expr import to_source, walk
from nnsynth_spec.interval import Interval, enclose
from nnsynth_spec.numeric import to_numpy
from nnsynth_spec.syntax import parse_expression

from .strategies import expressions

VARS = ("x", "y", "u")

boxes = st.lists(
    st.tuples(st.floats(-6, 6), st.floats(0, 4)).map(lambda t: (t[0], t[0] + t[1])),
    min_size=3, max_size=3,
)


def _check(e, box, seed, samples=200):
    env = {n: Interval.of(lo, hi) for n, (lo, hi) in zip(VARS, box)}
    try:
        iv = enclose(e, env)
    except DomainError:
        event("domain error")
        return
    lo, hi = float(iv.lo), float(iv.hi)
    assume(np.isfinite(lo) and np.isfinite(hi))
    rng = np.random.default_rng(seed)
    pts = [rng.uniform(a, b, samples) for a, b in box]
    for k, (a, b) in enumerate(box):  # the corners matter most
        pts[k][:2] = (a, b)
    values = to_numpy(e, VARS)(*pts)
    if np.any(np.isnan(values)):
        # float overflow inside (1/x for a subnormal x, then sin(inf)) makes the point value NaN while
        # the real value is finite and enclosed; anything else is a bug
        subs: list = []
        walk(e, subs.append)
        overflow = any(not np.all(np.isfinite([enclose(s, env).lo, enclose(s, env).hi])) for s in subs)
        assert overflow, f"enclosure ok but NaN inside: {to_source(e)} over {box}"
        event("float overflow inside")
        return
    assert np.all((lo <= values) & (values <= hi)), (to_source(e), box, (lo, hi), values.min(), values.max())


@settings(max_examples=500)
@given(expressions(VARS, max_leaves=8), boxes, st.integers(0, 2**31 - 1))
def test_random_expressions_are_enclosed(e, box, seed):
    _check(e, box, seed)


OPERATORS = [
    "x + y", "x - y", "x * y", "x / y", "-x", "x^2", "x^3", "x^-1", "x^-2", "x^0", "x^0.5", "x^1.5",
    "x^-0.5", "x^y", "x^(3-1)", "sin(x)", "cos(x)", "tan(x)", "exp(x)", "log(x)", "sqrt(x)", "abs(x)",
    "tanh(x)", "min(x, y)", "max(x, y)", "clip(x, y, u)", "sin(10*x)", "cos(x*y)",
]


@pytest.mark.parametrize("text", OPERATORS)
@settings(max_examples=150)
@given(box=boxes, seed=st.integers(0, 2**31 - 1))
def test_every_operator_and_function_is_enclosed(text, box, seed):
    _check(parse_expression(text), box, seed)


def test_enclosure_is_vectorised_over_many_boxes():
    lo = np.array([-1.0, 0.0, 2.0])
    env = {"x": Interval.of(lo, lo + 0.5)}
    iv = enclose(parse_expression("x^2"), env)
    np.testing.assert_allclose(iv.lo, [0.25, 0.0, 4.0], rtol=1e-14)
    np.testing.assert_allclose(iv.hi, [1.0, 0.25, 6.25], rtol=1e-14)


def test_sin_reaches_its_extremes_inside_the_box():
    iv = enclose(parse_expression("sin(x)"), {"x": Interval.of(0.0, 3.0)})
    assert float(iv.hi) == 1.0 and float(iv.lo) <= np.sin(0.0)


def test_rounding_is_outward():
    iv = enclose(parse_expression("x + 0.1"), {"x": Interval.point(0.2)})
    assert float(iv.lo) < 0.2 + 0.1 < float(iv.hi)


@pytest.mark.parametrize("text, box, what, column", [
    ("1 + log(x)", (-1.0, 1.0), "log of a value that may be 0 or negative", 9),
    ("sqrt(x - 2)", (0.0, 3.0), "sqrt of a value that may be negative", 6),
    ("1 / x", (-1.0, 1.0), "division by a value that may be 0", 1),
    ("tan(x)", (0.0, 2.0), "tan has a pole", 5),
    ("x^0.5", (-1.0, 1.0), "non-integer power", 1),
    ("x^-1", (0.0, 1.0), "division by a value that may be 0", 1),
])
def test_domain_errors_say_what_and_where(text, box, what, column):
    e = parse_expression(text, path="f.nnm")
    with pytest.raises(DomainError) as info:
        enclose(e, {"x": Interval.of(*box)})
    err = info.value
    assert what in err.message
    assert err.span is not None and err.span.column == column
    assert "ranges over" in err.message
    assert str(err).startswith(f"f.nnm:1:{column}: error[E40")


def test_a_bad_interval_is_refused():
    with pytest.raises(ValueError, match="lo must not exceed hi"):
        Interval.of(1.0, 0.0)
