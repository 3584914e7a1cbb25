"""Specifications: benchmark specs, regions as half-spaces, horizon resolution, round trip."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given

from nnsynth_spec import format_spec, load_model, load_spec, spec_from_text
from nnsynth_spec import formula as L
from nnsynth_spec.spec import HalfSpace

from .conftest import DATA, MODELS
from .strategies import formulas

SPECS = {
    "robot2d/reach-avoid.ltl": ("robot2d/robot2d.nnm", 16, "!obst U[0,16] goal", 0.9),
    "robot2d-paper/reach-avoid.ltl": ("robot2d-paper/robot2d-paper.nnm", 16, "!obst U[0,16] goal", 0.9),
    "room5d/safety.ltl": ("room5d/room5d.nnm", 8, "G[0,8] safe", 0.9),
    "traffic5d/safety.ltl": ("traffic5d/traffic5d.nnm", 7, "G[0,7] safe", 0.75),
}


@pytest.fixture(scope="module")
def plant():
    return load_model(DATA / "plant.nnm")


@pytest.mark.parametrize("path", sorted(SPECS))
def test_benchmark_specs(path):
    model_path, horizon, formula, p = SPECS[path]
    model = load_model(MODELS / model_path)
    spec = load_spec(MODELS / path, model)
    assert spec.horizon == horizon and spec.depth == horizon
    assert L.to_source(spec.formula) == formula
    assert spec.threshold.p == p and not spec.threshold.everywhere
    assert spec.warnings == ()
    again = spec_from_text(format_spec(spec), model)
    assert again == spec


def test_robot_spec_regions_and_init():
    model = load_model(MODELS / "robot2d" / "robot2d.nnm")
    spec = load_spec(MODELS / "robot2d" / "reach-avoid.ltl", model)
    assert L.to_source(spec.init) == "!goal & !obst"
    goal = spec.region("goal")
    assert goal.is_box
    pts = np.array([[6.0, 6.0], [5.0, 7.0], [7.01, 6.0], [0.0, 0.0]])
    assert goal.contains(pts).tolist() == [True, True, False, False]
    assert spec.region("obst").contains(pts).tolist() == [False, False, False, True]


def test_affine_regions_become_half_spaces(plant):
    spec = spec_from_text("""region wall = 2*x1 + x2 <= 3
region band = x1 - 1 > (x2 + 4) / 2 & x2 in [0, 5]
require G[0,4] (wall | band)
probability >= 0.5 everywhere
""", plant)
    wall, band = spec.regions
    assert wall.halfspaces == (HalfSpace((2.0, 1.0), 3.0),)
    # x1 - 1 > x2/2 + 2  <=>  -x1 + 0.5 x2 < -3
    assert band.halfspaces[0] == HalfSpace((-1.0, 0.5), -3.0, strict=True)
    assert band.contains(np.array([[10.0, 1.0], [3.0, 1.0]])).tolist() == [True, False]
    assert spec.threshold.everywhere and spec.horizon == 4 and not spec.horizon_declared
    assert spec_from_text(format_spec(spec), plant) == spec


def test_constant_subexpressions_are_folded(plant):
    spec = spec_from_text("region a = sqrt(4) * x1 + 2^3 <= cos(0)\nrequire G[0,1] a\nprobability >= 0.1\n", plant)
    assert spec.regions[0].halfspaces == (HalfSpace((2.0, 0.0), -7.0),)


def test_horizon_longer_than_depth_and_unbounded_operators(plant):
    spec = spec_from_text("region a = x1 in [0, 1]\nhorizon 12\nrequire F a & G[0,3] !a\nprobability >= 0.2\n",
                          plant)
    assert spec.horizon == 12 and spec.depth is None


def test_unused_region_warns(plant):
    spec = spec_from_text("region a = x1 in [0, 1]\nregion b = x2 in [20, 30]\nrequire F[0,2] a\n"
                          "probability >= 0.2\n", plant)
    assert sorted(w.code for w in spec.warnings) == ["W301", "W302"]


@given(formulas(("a", "b", "c"), max_leaves=10))
def test_specs_with_random_formulas_round_trip(f):
    model = load_model(DATA / "plant.nnm")
    text = ("region a = x1 in [0, 1]\nregion b = x2 <= 0\nregion c = x1 + x2 >= 1\nhorizon 30\n"
            f"require {L.to_source(f)}\nprobability >= 0.5\n")
    depth = L.bounded_depth(f)
    if depth is not None and depth > 30:
        return
    spec = spec_from_text(text, model)
    assert spec.formula == f
    assert spec_from_text(format_spec(spec), model) == spec
