"""The time-layered product: layer sizes, tables that follow the automaton, adversarial partial cells."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from nnsynth_spec import formula as L
from nnsynth_spec import holds, load_model, load_spec, model_from_text, spec_from_text, to_automaton
from nnsynth_spec.abstraction import UniformGrid, label_cells
from nnsynth_spec.product import Product

from .conftest import MODELS
from .strategies import formulas_of_depth


@pytest.mark.parametrize("model_path, spec_path, horizon", [
    ("robot2d/robot2d.nnm", "robot2d/reach-avoid.ltl", 16),
    ("room5d/room5d.nnm", "room5d/safety.ltl", 8),
    ("traffic5d/traffic5d.nnm", "traffic5d/safety.ltl", 7),
])
def test_reach_avoid_and_safety_have_one_live_state_per_layer(model_path, spec_path, horizon):
    model = load_model(MODELS / model_path)
    spec = load_spec(MODELS / spec_path, model)
    lab = label_cells(UniformGrid.of(model), spec)
    product = Product.build(to_automaton(spec), spec.horizon, lab)
    assert product.live_counts == (1,) * horizon + (0,)
    assert product.terminal_values().tolist() == [1.0, 0.0]


def test_robot_tables():
    model = load_model(MODELS / "robot2d" / "robot2d.nnm")
    spec = load_spec(MODELS / "robot2d" / "reach-avoid.ltl", model)
    grid = UniformGrid.of(model)
    lab = label_cells(grid, spec)
    p = Product.build(to_automaton(spec), spec.horizon, lab)
    init = p.initial_table(lab)
    assert init.shape == (1600, 1)
    goal = grid.locate(np.array([[6.0, 6.0]]))[0]
    obst = grid.locate(np.array([[0.1, 0.1]]))[0]
    free = grid.locate(np.array([[-8.0, 3.0]]))[0]
    assert init[goal, 0] == p.row(0, p.automaton.accept_sink) == 1
    assert init[obst, 0] == p.row(0, p.automaton.reject_sink) == 2
    assert init[free, 0] == 0
    succ = p.successor_table(lab, 3, p.layers[3][0])
    assert (succ[goal, 0], succ[obst, 0], succ[free, 0]) == (1, 2, 0)


LINE = """model line
state x in [0, 4] step 1
input u in [0, 1] step 1
dynamics { x' = x + u }
noise gaussian std 1
"""

SQUARE = """model sq
state x1 in [0, 2] step 1
state x2 in [0, 2] step 1
input u in [0, 1] step 1
dynamics { x1' = x1 + u  x2' = x2 }
noise gaussian std 1
"""


@settings(max_examples=200)
@given(st.integers(2, 4).flatmap(lambda d: formulas_of_depth(d, atoms=("a", "b"), max_bound=2)),
       st.lists(st.integers(0, 3), min_size=1, max_size=6))
def test_tables_follow_the_reference_semantics_on_cell_traces(formula, cells):
    """The four cells of a 2 x 2 grid carry the four letters over {a, b}; running a cell trace
    through the product's tables ends in an accepting row exactly when the formula holds."""
    horizon = len(cells) - 1
    if L.required_horizon(formula) > horizon:  # the spec language refuses it (E313)
        return
    model = model_from_text(SQUARE)
    spec = spec_from_text(f"region a = x1 in [1, 2]\nregion b = x2 in [1, 2]\nhorizon {horizon}\n"
                          f"require {L.to_source(formula)}\nprobability >= 0.5\n", model)
    lab = label_cells(UniformGrid.of(model), spec)
    letters = [lab.letters(q) for q in range(4)]
    assert sorted(sorted(x[0]) for x in letters) == [[], ["a"], ["a", "b"], ["b"]]
    product = Product.build(to_automaton(spec), horizon, lab)
    row = int(product.initial_table(lab)[cells[0], 0])
    t = 0
    while t < horizon and row < len(product.layers[t]):
        row = int(product.successor_table(lab, t, product.layers[t][row])[cells[t + 1], 0])
        t += 1
    if row < len(product.layers[t]):
        accepted = bool(product.terminal_values()[row])
    else:
        accepted = row == len(product.layers[t])  # the accepting sink's row
    assert accepted == holds(spec.formula, [letters[q][0] for q in cells])


def test_partial_cells_list_every_possible_successor():
    model = model_from_text(LINE)
    spec = spec_from_text("region a = x in [0.5, 2]\nrequire F[0,2] a\nprobability >= 0.5\n", model)
    lab = label_cells(UniformGrid.of(model), spec)
    assert lab.counts("a") == (1, 1, 2)
    p = Product.build(to_automaton(spec), spec.horizon, lab)
    table = p.initial_table(lab)
    assert table.shape == (4, 2)
    accept, live = p.row(0, p.automaton.accept_sink), 0
    assert sorted(table[0].tolist()) == sorted([accept, live])  # cell [0,1] may or may not be in a
    assert table[1].tolist() == [accept, accept]                # padded by repetition
    assert table[2].tolist() == [live, live]
