"""Models: the shipped benchmarks load with the paper's sizes; semantics of grids, noise, dynamics."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch
from hypothesis import given

from nnsynth_spec import ModelError, format_model, load_model, model_from_text, parse_expression, spec_from_text
from nnsynth_spec.expr import to_source
from nnsynth_spec.model import ProbabilityCutoff, RadiusCutoff

from .conftest import MODELS
from .strategies import expressions

BENCHMARKS = {
    "robot2d/robot2d.nnm": (1600, 441, (40, 40), (21, 21)),
    "robot2d-paper/robot2d-paper.nnm": (1600, 441, (40, 40), (21, 21)),
    "room5d/room5d.nnm": (7776, 441, (6,) * 5, (21, 21)),
    "traffic5d/traffic5d.nnm": (12500, 10000, (10, 10, 5, 5, 5), (100, 100)),
}


@pytest.mark.parametrize("path", sorted(BENCHMARKS))
def test_benchmark_sizes(path):
    m = load_model(MODELS / path)
    cells, inputs, cell_counts, input_counts = BENCHMARKS[path]
    assert (m.n_cells, m.n_inputs, m.cell_counts, m.input_counts) == (cells, inputs, cell_counts, input_counts)
    assert m.warnings == ()


@pytest.mark.parametrize("path", sorted(BENCHMARKS))
def test_benchmark_round_trip(path):
    m = load_model(MODELS / path)
    again = model_from_text(format_model(m, annotate=True), path=str(MODELS / path))
    assert again == m


def test_robot_dynamics_and_noise():
    m = load_model(MODELS / "robot2d" / "robot2d.nnm")
    f = m.dynamics_numpy()
    x, u = np.array([1.0, -2.0]), np.array([0.5, 0.3])
    np.testing.assert_allclose(f(x, u), [1 + 2 * 0.5 * math.cos(0.3), -2 + 2 * 0.5 * math.sin(0.3)], rtol=1e-15)
    ft = m.dynamics_torch()
    np.testing.assert_allclose(ft(torch.tensor(x), torch.tensor(u)).numpy(), f(x, u), rtol=1e-15)
    assert m.std == (0.75, 0.75)
    assert m.truncation == ProbabilityCutoff(1e-3)
    assert m.input_points(0)[[0, 10, 20]].tolist() == pytest.approx([-1.0, 0.0, 1.0])
    assert m.cell_edges(0)[:3].tolist() == [-10.0, -9.5, -9.0]
    assert m.guide_settings == {"expert": MODELS / "robot2d" / "expert.csv", "hidden": (128, 128), "epochs": 50,
                                "iterations": 2, "local_actions": 10}


def test_paper_robot_takes_variance():
    m = load_model(MODELS / "robot2d-paper" / "robot2d-paper.nnm")
    assert m.std == pytest.approx((math.sqrt(0.75),) * 2)


def test_room_constants_and_dynamics_by_hand():
    m = load_model(MODELS / "room5d" / "room5d.nnm")
    eta, beta, gamma, te, th = 0.3, 0.022, 0.05, -1.0, 50.0
    T = np.array([19.0, 19.5, 20.0, 20.5, 21.0])
    u = np.array([0.4, 0.9])
    expected = [
        (1 - 2 * eta - beta - gamma * u[0]) * T[0] + gamma * th * u[0] + eta * (T[4] + T[1]) + beta * te,
        (1 - 2 * eta - beta) * T[1] + eta * (T[0] + T[2]) + beta * te,
        (1 - 2 * eta - beta - gamma * u[1]) * T[2] + gamma * th * u[1] + eta * (T[1] + T[3]) + beta * te,
        (1 - 2 * eta - beta) * T[3] + eta * (T[2] + T[4]) + beta * te,
        (1 - 2 * eta - beta) * T[4] + eta * (T[3] + T[0]) + beta * te,
    ]
    np.testing.assert_allclose(m.dynamics_numpy()(T, u), expected, rtol=1e-14)
    assert m.truncation == RadiusCutoff((0.7,) * 5)
    assert m.std == (0.01,) * 5


def test_traffic_derived_constant():
    m = load_model(MODELS / "traffic5d" / "traffic5d.nnm")
    assert m.constant_values["r"] == pytest.approx(0.36)
    assert m.state_steps == (1, 1, 2, 2, 2)
    assert m.input_points(0)[-1] == pytest.approx(0.995)


def test_grid_forms_and_default_cutoff():
    m = model_from_text("""model m
state x in [0, 1] cells 4
input u in [-1, 1] points 5
dynamics { x' = x + u }
noise gaussian variance 0.04
""")
    assert m.cell_counts == (4,) and m.state_steps == (0.25,)
    assert m.input_counts == (5,) and m.input_steps == (0.5,)
    assert m.std == pytest.approx((0.2,))
    assert m.truncation == ProbabilityCutoff(1e-9)


def test_grid_tolerance_accepts_float_noise():
    m = model_from_text("""model m
state x in [18.8, 21.2] step 0.4
input u in [0, 1] step 0.05
dynamics { x' = x + u }
noise gaussian std 0.1
""")
    assert m.cell_counts == (6,) and m.input_counts == (21,)


def test_warnings_for_unused_names_and_possible_domain_errors():
    m = model_from_text("""model m
const k = 3
state x in [-1, 1] step 0.5
input u in [0, 1] step 0.5
input w in [0, 1] step 0.5
dynamics { x' = sqrt(x) + u }
noise gaussian std 0.1
""")
    codes = sorted(w.code for w in m.warnings)
    assert codes == ["W201", "W202", "W401"]
    w401 = next(w for w in m.warnings if w.code == "W401")
    assert "sqrt" in w401.message and w401.span.line == 6


TEMPLATE = """model m
const gain = 1.5
state x in [-2, 2] step 0.5
state y in [-2, 2] step 0.5
input u in [-1, 1] step 0.5
dynamics {{
  x' = {fx}
  y' = y
}}
noise gaussian std [0.3, 0.4]
"""


@given(expressions(("x", "y", "u", "gain"), max_leaves=8))
def test_models_with_random_dynamics_round_trip(e):
    m = model_from_text(TEMPLATE.format(fx=to_source(e)))
    assert model_from_text(format_model(m)) == m
    assert m.dynamics[0].expr == e


@pytest.mark.parametrize("path", ["robot2d/robot2d.nnm", "room5d/room5d.nnm", "traffic5d/traffic5d.nnm",
                                  "double-integrator/double-integrator.nnm", "duffing/duffing.nnm"])
def test_with_cells_equals_the_model_written_with_those_cells(path):
    """Regridding builds the model directly; it is the model whose file says ``cells N`` instead."""
    import re

    from nnsynth_spec.model import format_model, model_from_text

    m = load_model(MODELS / path)
    cells = [2 * c + 1 for c in m.cell_counts]
    got = m.with_cells(cells)
    text = format_model(m)
    for s, c in zip(m.states, cells):  # the file, with each state's grid written as cells N
        text, n = re.subn(rf"^(state {s.name} in \[[^\]]*\]) \w+ \S+", rf"\g<1> cells {c}", text, flags=re.M)
        assert n == 1
    assert got == model_from_text(text, path=str(MODELS / path))
    assert format_model(got) == text  # and prints as that file
    assert got.cell_counts == tuple(cells) and got.input_counts == m.input_counts
    assert got.source is m.source and got.states[0].span == m.states[0].span  # spans stay in the user's file
    assert [got.cell_edges(i)[[0, -1]].tolist() for i in range(len(cells))] == \
        [m.cell_edges(i)[[0, -1]].tolist() for i in range(len(cells))]
    with pytest.raises(ValueError):
        m.with_cells(cells[:-1])
    with pytest.raises(ValueError):
        m.with_cells([0] * len(cells))


def _plane_in_python(**changes):
    """The test plane of tests/test_engine.py, built in Python without any source text."""
    import dataclasses

    from nnsynth_spec import parse_expression
    from nnsynth_spec.model import InputAxis, Model, Noise, ProbabilityCutoff, StateAxis
    from nnsynth_spec.syntax import Equation

    model = Model(
        name="plane",
        states=(StateAxis.uniform("x1", 0, 3, 3), StateAxis.uniform("x2", 0, 3, 3)),
        inputs=(InputAxis.uniform("u", -1, 1, 5),),
        dynamics=(Equation("x1", parse_expression("x1 + 0.7 * u * cos(x2) + 0.2")),
                  Equation("x2", parse_expression("0.9 * x2 + 0.3 * x1"))),
        noise=Noise((0.5, 0.7)), cutoff=ProbabilityCutoff(0.01))
    return dataclasses.replace(model, **changes)


def test_a_model_built_in_python_is_the_model_its_file_declares():
    from .test_engine import PLANE

    built = _plane_in_python().checked()
    assert built == model_from_text(PLANE.format(cutoff="cutoff probability 0.01"))
    assert built.source is None and built.n_cells == 9 and built.n_inputs == 5 and built.std == (0.5, 0.7)
    # it prints as a model file that reads back as itself, and it synthesises like the file's
    assert model_from_text(format_model(built)) == built
    from nnsynth_spec.engine import synthesize

    from .test_certificate import SPEC

    spec_text = SPEC.format(p=0.2)
    from_file = model_from_text(PLANE.format(cutoff="cutoff probability 0.01"))
    assert synthesize(built, spec_from_text(spec_text, built)).v_avg == \
        synthesize(from_file, spec_from_text(spec_text, from_file)).v_avg


@pytest.mark.parametrize("changes, code", [
    (lambda m: {"states": ()}, "E208"),
    (lambda m: {"inputs": (dataclasses.replace(m.inputs[0], name="x1"),)}, "E202"),
    (lambda m: {"states": (dataclasses.replace(m.states[0], lo=5.0), m.states[1])}, "E203"),
    (lambda m: {"states": (dataclasses.replace(m.states[0], step=0.5), m.states[1])}, "E205"),
    (lambda m: {"inputs": (dataclasses.replace(m.inputs[0], points=1),)}, "E206"),
    (lambda m: {"dynamics": m.dynamics[:1]}, "E212"),
    (lambda m: {"dynamics": (m.dynamics[0], dataclasses.replace(m.dynamics[1],
                                                                expr=parse_expression("y + 1")))}, "E220"),
    (lambda m: {"noise": dataclasses.replace(m.noise, std=(0.5,))}, "E232"),
    (lambda m: {"noise": dataclasses.replace(m.noise, std=(0.5, -1.0))}, "E231"),
    (lambda m: {"cutoff": dataclasses.replace(m.cutoff, probability=2.0)}, "E233"),
])
def test_a_model_built_in_python_is_checked_by_the_files_rules(changes, code):
    model = _plane_in_python()
    with pytest.raises(ModelError) as info:
        dataclasses.replace(model, **changes(model)).checked()
    assert code in [info.value.code, *(d.code for d in info.value.also)], info.value.render()


CONSTANT_NUMBERS = """model wheel
const w = 2
state th in [-pi, pi] cells 2 * 18
state x in [0, 2 * w] step w / 4
input u in [-1, 1] points w + 1
dynamics {
  th' = th + 0.1 * u
  x' = x + 0.1 * cos(th) * sin(pi / 2)
}
noise gaussian std [0.05, pi / 100]
cutoff radius [3 * 0.05, sqrt(w)]
"""


def test_constant_expressions_wherever_a_number_is_taken():
    m = model_from_text(CONSTANT_NUMBERS)
    th, x = m.states
    assert (th.lo, th.hi, th.cells) == (-math.pi, math.pi, 36) and th.step == pytest.approx(math.pi / 18, abs=1e-15)
    assert (x.lo, x.hi, x.cells, x.step) == (0.0, 4.0, 8, 0.5)
    assert m.input_counts == (3,)
    assert m.noise.std == (0.05, math.pi / 100)
    assert m.cutoff.radii == pytest.approx((0.15, math.sqrt(2)), abs=1e-15)
    assert m.constant_values["pi"] == math.pi and m.warnings == ()  # pi is built in and needs no use
    f = m.dynamics_numpy()  # pi in the dynamics: sin(pi / 2) = 1
    assert f(np.array([[0.0, 1.0]]), np.array([[1.0]]))[0, 1] == pytest.approx(1.1, abs=1e-15)
    assert model_from_text(format_model(m)) == m


def test_a_model_may_declare_its_own_pi():
    m = model_from_text(CONSTANT_NUMBERS.replace("const w = 2", "const w = 2\nconst pi = 3"))
    assert (m.states[0].lo, m.states[0].hi) == (-3.0, 3.0) and m.constant_values["pi"] == 3.0
    named = CONSTANT_NUMBERS.replace("state x in", "state pi in").replace("x' = x +", "pi' = pi +")
    with pytest.raises(ModelError) as err:  # a state named pi: the bounds' pi is a state then
        model_from_text(named)
    assert err.value.code == "E220" and "not states or inputs" in (err.value.hint or "")


@pytest.mark.parametrize("text, code, where, says", [
    ("state th in [-pi, x] cells 36", "E220", "x]", "unknown name 'x' in the upper bound of state 'th'"),
    ("state th in [-pi, pi] cells sqrt(-1)", "E225", "sqrt(-1)", "the cells of state 'th' is not a finite number"),
    ("state th in [-pi, pi] cells v", "E220", "v\n", "unknown name 'v' in the cells of state 'th'"),
    ("state th in [-pi, pi] cells log(0)", "E225", "log(0)", "not a finite number"),
])
def test_a_bad_constant_expression_is_reported_at_it(text, code, where, says):
    src = CONSTANT_NUMBERS.replace("state th in [-pi, pi] cells 2 * 18", text)
    with pytest.raises(ModelError) as err:
        model_from_text(src)
    assert err.value.code == code and says in err.value.message
    offset = src.index(where)
    span = err.value.span
    assert (span.line, span.column) == (src.count("\n", 0, offset) + 1, offset - src.rfind("\n", 0, offset))


def test_a_constant_in_error_is_reported_once_not_at_every_number_that_reads_it():
    src = CONSTANT_NUMBERS.replace("const w = 2", "const w = log(-1)")
    with pytest.raises(ModelError) as err:
        model_from_text(src)
    assert err.value.code == "E225" and "constant 'w'" in err.value.message and not err.value.also
