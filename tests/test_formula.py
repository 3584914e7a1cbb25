"""Formula syntax: Spot's precedence, printing round trip, bounded depth."""

from __future__ import annotations

import pytest
from hypothesis import given

from nnsynth_spec import formula as L
from nnsynth_spec.diagnostics import SyntaxDiagnostic
from nnsynth_spec.syntax import parse_formula

from .strategies import formulas, formulas_of_depth

a, b, c = L.Atom("a"), L.Atom("b"), L.Atom("c")


@given(formulas())
def test_print_then_parse_gives_the_same_tree(f):
    assert parse_formula(L.to_source(f)) == f


@pytest.mark.parametrize("text, tree", [
    ("a U b U c", L.Until(a, L.Until(b, c))),
    ("!a U b", L.Until(L.Not(a), b)),
    ("F a U b", L.Until(L.Finally(a), b)),
    ("a & b | c", L.Or(L.And(a, b), c)),
    ("a | b & c", L.Or(a, L.And(b, c))),
    ("a -> b -> c", L.Implies(a, L.Implies(b, c))),
    ("a -> b <-> c", L.Implies(a, L.Iff(b, c))),
    ("a & b U c", L.And(a, L.Until(b, c))),
    ("a -> b | c", L.Implies(a, L.Or(b, c))),
    ("!F a", L.Not(L.Finally(a))),
    ("G !a", L.Globally(L.Not(a))),
    ("a R[1,4] b W c", L.Release(a, L.WeakUntil(b, c), L.Bounds(1, 4))),
    ("F[0:5] a", L.Finally(a, L.Bounds(0, 5))),
    ("F[0,5] a", L.Finally(a, L.Bounds(0, 5))),
    ("X[3] a", L.Next(L.Next(L.Next(a)))),
    ("X[0] a", a),
    ("G[0,20] (a -> F[0,3] b)", L.Globally(L.Implies(a, L.Finally(b, L.Bounds(0, 3))), L.Bounds(0, 20))),
    ("true & !false", L.And(L.Const(True), L.Not(L.Const(False)))),
    ("Fa", L.Atom("Fa")),
    ("F Ga", L.Finally(L.Atom("Ga"))),
])
def test_precedence_follows_spot(text, tree):
    assert parse_formula(text) == tree


def test_spans_cover_operators():
    f = parse_formula("!obst U[0,16] goal")
    assert (f.span.line, f.span.column, f.span.end_column) == (1, 1, 19)
    assert (f.bounds.span.column, f.bounds.span.end_column) == (8, 14)


@pytest.mark.parametrize("text, depth", [
    ("a", 0), ("X a", 1), ("X[3] a", 3), ("F[0,10] a & F[0,20] b", 20),
    ("G[0,20] (a -> F[0,3] b)", 23), ("!obst U[0,16] goal", 16), ("a U[2,5] X b", 6),
    ("F a", None), ("G[0,3] F b", None), ("a W[0,4] b", 4),
])
def test_bounded_depth(text, depth):
    assert L.bounded_depth(parse_formula(text)) == depth


@pytest.mark.parametrize("text, message", [
    ("F[3,1] a", r"empty interval \[3,1\]"),
    ("F[0.5,2] a", "whole steps"),
    ("X[1.5] a", "whole number of steps"),
])
def test_bad_bounds_are_syntax_errors(text, message):
    with pytest.raises(SyntaxDiagnostic, match=message):
        parse_formula(text)


def test_propositional():
    assert L.is_propositional(parse_formula("!a & (b | c)"))
    assert not L.is_propositional(parse_formula("a & X b"))


@pytest.mark.parametrize("text, needed", [
    ("G[0,10] safe & F goal", 10), ("F goal & G[0,10] safe", 10), ("F G[0,10] safe", 10), ("F a", 0),
    ("X G[0,9] s | g U g", 10), ("G[0,3] F b", 3), ("a U (X[2] b)", 2),
])
def test_required_horizon_counts_every_bounded_window(text, needed):
    assert L.required_horizon(parse_formula(text)) == needed


@given(formulas_of_depth(3, atoms=("a", "b"), max_bound=4))
def test_required_horizon_is_the_depth_of_a_bounded_formula(f):
    depth = L.bounded_depth(f)
    if depth is not None:
        assert L.required_horizon(f) == depth


@pytest.mark.parametrize("theirs, ours", [
    ("a && b || !c", "a & b | !c"), ("a => b", "a -> b"), ("a <=> b", "a <-> b"), ("~a & ~(b)", "!a & !b"),
    ("F<=5 a", "F[0,5] a"), ("G<=3 a", "G[0,3] a"), ("a U<=16 b", "a U[0,16] b"), ("a R<=2 b", "a R[0,2] b"),
    ("a W<=2 b", "a W[0,2] b"), ("X[!] a", "X a"), ("X[!] X[!] a", "X[2] a"),
    ("!obst U<=16 goal", "!obst U[0,16] goal"), ("G<=4 (a => X[!] b)", "G[0,4] (a -> X b)"),
])
def test_spot_and_prism_spellings_mean_the_same_formula(theirs, ours):
    """Spot's && || => <=> ~ X[!] and PRISM's bounded F<=k, U<=k read as nnsynth's operators."""
    assert parse_formula(theirs) == parse_formula(ours)


def test_a_region_may_join_its_constraints_with_double_ampersands():
    from nnsynth_spec import model_from_text, spec_from_text

    model = model_from_text("model m\nstate x in [0, 4] step 1\nstate y in [0, 4] step 1\ninput u in [-1, 1] step 1\n"
                            "dynamics { x' = x + u\n y' = y }\nnoise gaussian std 0.5\n")
    a = spec_from_text("region g = x in [3, 4] && y in [0, 1]\nrequire F<=3 g\nprobability >= 0.5\n", model)
    b = spec_from_text("region g = x in [3, 4] & y in [0, 1]\nrequire F[0,3] g\nprobability >= 0.5\n", model)
    assert a.regions == b.regions and a.formula == b.formula
