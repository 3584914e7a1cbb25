"""Grid cells and region labels: exact for boxes, half-spaces and polytopes; partial is adversarial."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from nnsynth_spec import load_model, load_spec, model_from_text, spec_from_text
from nnsynth_spec.abstraction import UniformGrid, init_cells, label_cells

from .conftest import MODELS

SQUARE = """model sq
state x1 in [-2, 2] step 1
state x2 in [-2, 2] step 1
input u in [0, 1] step 1
dynamics { x1' = x1 + u  x2' = x2 }
noise gaussian std 1
"""


@pytest.fixture(scope="module")
def square():
    return model_from_text(SQUARE)


def spec(model, regions: str, formula: str = "G[0,1] a"):
    return spec_from_text(f"{regions}\nrequire {formula}\nprobability >= 0.5\n", model)


def test_grid_numbering_bounds_and_locate(square):
    g = UniformGrid.of(square)
    assert (g.n_cells, g.counts) == (16, (4, 4))
    lo, hi = g.bounds()
    assert lo[0].tolist() == [-2, -2] and hi[0].tolist() == [-1, -1]
    assert lo[1].tolist() == [-2, -1]  # the last state varies fastest
    assert g.centres()[5].tolist() == [-0.5, -0.5]
    pts = np.array([[-1.5, -1.5], [1.99, 2.0], [2.0, 2.0], [0.0, 0.0], [2.5, 0.0]])
    assert g.locate(pts).tolist() == [0, 15, 15, 10, -1]
    assert g.flat_index(g.multi_index()).tolist() == list(range(16))


def test_aligned_box_is_exact(square):
    lab = label_cells(UniformGrid.of(square), spec(square, "region a = x1 in [0, 2] & x2 in [-1, 1]"))
    assert lab.counts("a") == (4, 0, 12)  # cells touching the box on a face are outside
    assert lab.warnings == ()


def test_unaligned_box_is_partial_and_warned(square):
    s = spec(square, "region a = x1 in [0.5, 2] & x2 in [-2, 2]")
    lab = label_cells(UniformGrid.of(square), s)
    assert lab.counts("a") == (4, 4, 8)
    assert [w.code for w in lab.warnings] == ["W303"]
    assert "4 of 16 cells" in lab.warnings[0].message


def test_diagonal_half_space(square):
    # x1 + x2 <= 0: cells whose interior the line crosses are the 4 on the anti-diagonal
    lab = label_cells(UniformGrid.of(square), spec(square, "region a = x1 + x2 <= 0"))
    inside, partial, outside = lab.counts("a")
    assert (inside, partial, outside) == (6, 4, 6)


def test_polytope_uses_exact_emptiness(square):
    # the triangle x1 >= 0, x2 >= 0, x1 + x2 <= 1: only cell [0,1]^2 meets it; the vertex test alone
    # would call cells like [1,2]x[0,1] partial (no single half-space excludes them)
    lab = label_cells(UniformGrid.of(square), spec(square, "region a = x1 >= 0 & x2 >= 0 & x1 + x2 <= 1"))
    assert lab.counts("a") == (0, 1, 15)
    assert lab.status("a")[10] == -1  # cell [0,1] x [0,1]


def test_robot_labels_and_init():
    model = load_model(MODELS / "robot2d" / "robot2d.nnm")
    s = load_spec(MODELS / "robot2d" / "reach-avoid.ltl", model)
    lab = label_cells(UniformGrid.of(model), s)
    assert lab.counts("goal") == (16, 0, 1584)  # [5,7]^2 with cells of 0.5: 4 x 4
    assert lab.counts("obst") == (64, 0, 1536)  # [-2,2]^2: 8 x 8
    assert lab.warnings == ()
    assert int(init_cells(s, lab).sum()) == 1600 - 16 - 64


def test_room_safe_set_is_the_whole_grid():
    model = load_model(MODELS / "room5d" / "room5d.nnm")
    s = load_spec(MODELS / "room5d" / "safety.ltl", model)
    assert label_cells(UniformGrid.of(model), s).counts("safe") == (7776, 0, 0)


def test_letters_of_partial_cells(square):
    s = spec(square, "region a = x1 in [0.5, 2]\nregion b = x2 in [0, 2]", "G[0,1] (a | b)")
    lab = label_cells(UniformGrid.of(square), s)
    cell = int(UniformGrid.of(square).locate(np.array([0.2, 1.5])))
    assert sorted(sorted(x) for x in lab.letters(cell)) == [["a", "b"], ["b"]]
    init = spec_from_text("region a = x1 in [0.5, 2]\ninit !a\nrequire G[0,1] a\nprobability >= 0.5\n", square)
    # cells meeting !a: all but the 4 fully inside a
    assert int(init_cells(init, label_cells(UniformGrid.of(square), init)).sum()) == 12


coefficients = st.integers(-3, 3).map(float)


@settings(max_examples=60)
@given(st.lists(st.tuples(coefficients, coefficients, st.integers(-4, 4).map(float)), min_size=1, max_size=3)
       .filter(lambda hs: all(a or b for a, b, _ in hs)), st.integers(0, 2**31 - 1))
def test_labels_are_sound_against_sampled_points(halfspaces, seed):
    model = model_from_text(SQUARE)
    region = " & ".join(f"{a}*x1 + {b}*x2 <= {c}" for a, b, c in halfspaces)
    s = spec(model, f"region a = {region}")
    grid = UniformGrid.of(model)
    status = label_cells(grid, s).status("a")
    lo, hi = grid.bounds()
    rng = np.random.default_rng(seed)
    pts = lo[:, None, :] + rng.uniform(size=(grid.n_cells, 400, 2)) * (hi - lo)[:, None, :]
    member = s.region("a").contains(pts)
    assert np.all(member[status == 1])
    assert not np.any(member[status == 0])
    # partial cells really straddle the boundary: sample densely and find both kinds
    for cell in np.flatnonzero(status == -1):
        u = np.linspace(0, 1, 41)
        grid_pts = lo[cell] + np.stack(np.meshgrid(u, u), -1).reshape(-1, 2) * (hi[cell] - lo[cell])
        inner = grid_pts[np.all((grid_pts > lo[cell]) & (grid_pts < hi[cell]), axis=1)]
        m = s.region("a").contains(inner)
        assert m.any() and not m.all(), (region, cell)


def test_unravel_of_any_shape():
    # numpy 2.4's unravel_index gives zeros past 8 192 elements for (n, 1)-shaped input; unravel not
    from nnsynth_spec.abstraction import unravel
    from nnsynth_spec.engine import window_candidates

    flat = np.zeros((17, 1600, 1), dtype=np.int64)
    flat[-1, -1, -1] = 423
    assert unravel(flat, (21, 21))[-1, -1, -1].tolist() == [20, 3]
    assert unravel(flat, (21, 21)).shape == (17, 1600, 1, 2)
    window = window_candidates((21, 21), flat, [10, 10])[-1, -1, -1]
    assert 423 in window and window[0] == 11 * 21  # rows 11..20, columns 0..9
