"""The automaton accepts exactly the traces on which the reference semantics holds."""

from __future__ import annotations

import os

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from nnsynth_spec import formula as L
from nnsynth_spec import holds, load_model, load_spec, to_automaton
from nnsynth_spec.automaton import letters_of
from nnsynth_spec.syntax import parse_formula

from .conftest import MODELS
from .strategies import formulas, formulas_of_depth, traces

EXAMPLES = 2000 if os.environ.get("CI") else 400


@settings(max_examples=EXAMPLES)
@given(st.integers(4, 6).flatmap(formulas_of_depth), st.lists(traces(max_length=9), min_size=1, max_size=12))
def test_accepts_equals_reference_semantics(formula, trace_list):
    automaton = to_automaton(formula, regions=("a", "b", "c"))
    for trace in trace_list:
        assert automaton.accepts(trace) == holds(formula, trace), (L.to_source(formula), trace)


@settings(max_examples=300)
@given(formulas(max_leaves=10), traces(max_length=6))
def test_accepts_equals_reference_semantics_on_mixed_formulas(formula, trace):
    assert to_automaton(formula, regions=("a", "b", "c")).accepts(trace) == holds(formula, trace)


@pytest.mark.parametrize("text", [
    "X a", "!X a", "X[3] a", "F[2,5] a", "G[2,5] a", "a U[2,3] b", "a R[1,3] b", "a W[1,3] b",
    "F a", "G a", "a U b", "a R b", "a W b", "G (a -> X b)", "F[0,10] a & F[0,20] b",
])
def test_exhaustive_on_short_traces(text):
    """Every trace over {a, b} up to length 6: the automaton and the semantics agree."""
    f = parse_formula(text)
    automaton = to_automaton(f, regions=("a", "b"))
    letters = list(letters_of(("a", "b")))
    frontier = [[x] for x in letters]
    for _ in range(6):
        for trace in frontier:
            assert automaton.accepts(trace) == holds(f, trace), (text, trace)
        frontier = [t + [x] for t in frontier for x in letters]


BENCHMARK_SPECS = [
    ("robot2d/robot2d.nnm", "robot2d/reach-avoid.ltl"),
    ("room5d/room5d.nnm", "room5d/safety.ltl"),
    ("traffic5d/traffic5d.nnm", "traffic5d/safety.ltl"),
]


@pytest.mark.parametrize("model_path, spec_path", BENCHMARK_SPECS)
def test_benchmark_automata_are_small_with_sinks(model_path, spec_path):
    spec = load_spec(MODELS / spec_path, load_model(MODELS / model_path))
    a = to_automaton(spec)
    assert a.accept_sink is not None and a.reject_sink is not None
    assert a.accepting[a.accept_sink] and not a.accepting[a.reject_sink]
    assert len(a) == spec.horizon + 3  # the initial formula, H residuals, two sinks


def test_equal_residuals_merge():
    # both conjuncts lose a step per letter; the pending F obligations subsume each other
    a = to_automaton(parse_formula("G[0,20] (a -> F[0,3] b)"))
    texts = [a.text(s) for s in range(len(a))]
    assert len(texts) == len(set(texts))
    assert len(a) < 21 * 5 + 2


def test_graph_and_dot():
    a = to_automaton(parse_formula("!obst U[0,2] goal"), regions=("goal", "obst"))
    g = a.graph
    assert g.nodes[a.initial]["text"] == "!obst U[0,2] goal"
    assert g.nodes[a.accept_sink]["kind"] == "accept" and g.nodes[a.reject_sink]["kind"] == "reject"
    # from the initial state: goal -> accept; obst & !goal -> reject; neither -> the next residual
    assert a.step(a.initial, {"goal"}) == a.accept_sink
    assert a.step(a.initial, {"obst"}) == a.reject_sink
    nxt = a.step(a.initial, set())
    assert a.text(nxt) == "!obst U[0,1] goal"
    assert a.guard_text(a.initial, a.accept_sink) == "goal"
    dot = a.to_dot()
    assert dot.startswith('digraph "automaton" {') and "doublecircle" in dot and "start ->" in dot


def test_step_masks_matches_step():
    import numpy as np

    regions = ("a", "b", "c")
    a = to_automaton(parse_formula("a U[0,3] (b & !c)"), regions=regions)
    masks = np.arange(8)
    for s in range(len(a)):
        expected = [a.step(s, {r for i, r in enumerate(regions) if m >> i & 1}) for m in range(8)]
        assert a.step_masks(s, masks).tolist() == expected
