"""The expression layer: printing round trip, simplification, symbolic derivatives vs autograd."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from nnsynth_spec.expr import BinOp, Call, Name, Neg, Num, names, simplify, substitute, to_source, walk
from nnsynth_spec.functions import derivative
from nnsynth_spec.numeric import to_numpy, to_torch
from nnsynth_spec.syntax import parse_expression

from .strategies import expressions


@given(expressions())
def test_print_then_parse_gives_the_same_tree(e):
    assert parse_expression(to_source(e)) == e


@pytest.mark.parametrize("text, tree", [
    ("-x^2", Neg(BinOp("^", Name("x"), Num(2)))),
    ("2^3^2", BinOp("^", Num(2), BinOp("^", Num(3), Num(2)))),
    ("2^-1", BinOp("^", Num(2), Neg(Num(1)))),
    ("a - b - c", BinOp("-", BinOp("-", Name("a"), Name("b")), Name("c"))),
    ("a / b * c", BinOp("*", BinOp("/", Name("a"), Name("b")), Name("c"))),
    ("a + b * c", BinOp("+", Name("a"), BinOp("*", Name("b"), Name("c")))),
    ("(-x)^2", BinOp("^", Neg(Name("x")), Num(2))),
    ("clip(x, 0, 1)", Call("clip", (Name("x"), Num(0), Num(1)))),
    ("2.5E+2 * 1e-3", BinOp("*", Num(250.0), Num(0.001))),
])
def test_precedence_and_associativity(text, tree):
    assert parse_expression(text) == tree
    assert parse_expression(to_source(tree)) == tree


def test_printing_uses_few_parentheses():
    assert to_source(parse_expression("((x + (y)))*(2)")) == "(x + y) * 2"
    assert to_source(parse_expression("x - (y - z)")) == "x - (y - z)"
    assert to_source(parse_expression("(x^y)^z")) == "(x^y)^z"


def test_spans_point_at_the_source():
    e = parse_expression("x + sin(y)")
    call = e.right
    assert (call.span.line, call.span.column, call.span.end_column) == (1, 5, 11)


def test_simplify_folds_constants_and_neutral_elements():
    assert simplify(parse_expression("0 * x + 1 * y - 0")) == Name("y")
    assert simplify(parse_expression("2 * 3 + x^1")) == BinOp("+", Num(6), Name("x"))
    assert simplify(parse_expression("--x")) == Name("x")


def test_simplify_never_folds_a_guard_away():
    """0 * nocut(...) is not 0 where atan2 jumps (and 0 / nojump(...), nocut(...)^0 alike): the
    guard is what keeps a mean-value form or a Lipschitz bound from spanning a jump."""
    guard = Call("nocut", (Num(0.0), Name("x")))
    for e in (BinOp("*", Num(0.0), guard), BinOp("*", guard, Num(0.0)), BinOp("/", Num(0.0), guard),
              BinOp("^", guard, Num(0.0))):
        assert simplify(e) == e
    assert simplify(BinOp("*", Num(0.0), Call("sin", (Name("x"),)))) == Num(0.0)


def test_names_and_substitute():
    e = parse_expression("a * x + sin(b)")
    assert names(e) == {"a", "x", "b"}
    assert substitute(e, {"a": Num(2)}) == parse_expression("2 * x + sin(b)")


def test_derivative_rules_by_hand():
    d = derivative(parse_expression("x^3 + 2*x"), "x")
    f = to_numpy(d, ["x"])
    assert f(2.0) == pytest.approx(3 * 4 + 2)
    assert (to_numpy(derivative(parse_expression("sin(x) * y"), "y"), ["x", "y"])(0.3, 5.0)
            == pytest.approx(math.sin(0.3)))
    assert derivative(parse_expression("u^2"), "x") == Num(0)


VARS = ("x", "y", "u")


@settings(max_examples=300)
@given(expressions(VARS, max_leaves=10), st.lists(st.floats(-3, 3), min_size=3, max_size=3))
def test_derivative_matches_torch_autograd(e, point):
    # distinct odd offsets keep the points off the kinks of abs/min/max/clip, where torch averages
    values = np.array(point) + np.array([1.2345678e-7, 2.7182818e-7, 3.1415926e-7])
    f_torch = to_torch(e, VARS)
    args = [torch.tensor(v, dtype=torch.float64, requires_grad=True) for v in values]
    out = f_torch(*args)
    assume(torch.isfinite(out).item())
    grads = torch.autograd.grad(out, args, allow_unused=True) if out.requires_grad else (None,) * 3
    for name, g in zip(VARS, grads):
        expected = 0.0 if g is None else g.item()
        assume(math.isfinite(expected) and abs(expected) < 1e8)
        d = derivative(e, name)
        got = float(to_numpy(d, VARS)(*values))
        # 0/0 where a singular function (sqrt at 0) meets a constant argument: not a smooth point
        assume(math.isfinite(got))
        # the symbolic derivative is not simplified: near a pole its terms are huge and cancel
        # (d/dx x*(9/x) = 9/x - 9/x at x = 1e-7), so rounding is relative to its largest term
        terms: list[float] = []
        walk(d, lambda sub: terms.append(abs(float(to_numpy(sub, VARS)(*values)))))
        scale = max([t for t in terms if math.isfinite(t)] + [0.0])
        assert got == pytest.approx(expected, rel=1e-8, abs=1e-8 + 1e-13 * scale), (to_source(e), name)
