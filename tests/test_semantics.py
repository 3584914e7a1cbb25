"""Hand-computed edge cases of the finite-trace semantics (issue 3), checked on the reference
semantics and on the automaton."""

from __future__ import annotations

import pytest

from nnsynth_spec import SpecError, holds, load_model, spec_from_text, to_automaton
from nnsynth_spec.syntax import parse_formula

from .conftest import DATA

A, B, AB, NONE = {"a"}, {"b"}, {"a", "b"}, set()

CASES = [
    # strong X at the last position
    ("X a", [A], False),
    ("X a", [NONE, A], True),
    ("!X a", [A], True),
    ("X true", [NONE], False),
    ("X !a", [A], False),
    ("X[2] a", [NONE, NONE, A], True),
    ("X[2] a", [NONE, A], False),
    # intervals reaching past the end: F and X need an existing step, G constrains existing ones only
    ("F[2,5] a", [NONE, NONE, A], True),
    ("F[2,5] a", [A, A], False),
    ("G[2,5] a", [NONE, NONE], True),
    ("G[1,5] a", [NONE, A, A], True),
    ("G[1,5] a", [NONE, A, NONE], False),
    ("F a", [NONE, NONE, NONE], False),
    ("G a", [A, A, A], True),
    ("G X true", [NONE, NONE], False),  # X true fails at the last step
    # U with bounds: g at some k in [t+a, t+b], f on [t, k)
    ("a U[2,3] b", [A, A, B], True),
    ("a U[2,3] b", [A, B, NONE], False),      # b too early
    ("a U[2,3] b", [A, NONE, B], False),      # a missing at step 1
    ("a U[2,3] b", [A, A, A, A, B], False),   # b too late
    ("a U[0,0] b", [B], True),
    ("a U[0,0] b", [A, B], False),
    ("a U b", [A, A, A], False),              # b never comes
    ("a U b", [NONE, B], False),
    # R is the dual: b must hold up to and including the release, or throughout the window
    ("a R[0,2] b", [B, B, B], True),
    ("a R[0,2] b", [B, AB, NONE], True),      # released at step 1
    ("a R[0,2] b", [B, NONE], False),
    ("a R[0,2] b", [B, B], True),             # the window runs past the end: vacuous there
    ("a R b", [B, B], True),
    # W = (f U[a,b] g) | G[0,b] f
    ("a W[0,2] b", [A, A, A], True),
    ("a W[0,2] b", [A, NONE, B], False),
    ("a W[0,2] b", [A], True),
    ("a W[1,3] b", [A, A, NONE, NONE], False),
    ("a W[1,3] b", [B, NONE], False),         # b at 0 is before the window, a fails at 0
    ("a W b", [A, A], True),
    # implication, equivalence, constants
    ("a -> X b", [A, B], True),
    ("a -> X b", [A], False),
    ("a <-> b", [AB], True),
    ("a <-> b", [A], False),
    ("false | !true", [NONE], False),
]


@pytest.mark.parametrize("text, trace, expected", CASES)
def test_semantics_by_hand(text, trace, expected):
    f = parse_formula(text)
    assert holds(f, trace) is expected
    assert to_automaton(f, regions=("a", "b")).accepts(trace) is expected


def test_positions_and_empty_traces():
    f = parse_formula("a")
    assert holds(f, [NONE, A], position=1)
    with pytest.raises(ValueError, match="at least one position"):
        holds(f, [])
    with pytest.raises(ValueError, match="not in the trace"):
        holds(f, [A], position=3)


def test_horizon_shorter_than_the_formula_depth_is_an_error():
    model = load_model(DATA / "plant.nnm")
    with pytest.raises(SpecError, match="shorter than the formula's bounded depth 23"):
        spec_from_text("region a = x1 in [0, 1]\nregion b = x2 in [0, 1]\nhorizon 20\n"
                       "require G[0,20] (a -> F[0,3] b)\nprobability >= 0.5\n", model)
