"""Synthesis on the grid the certificate needs: uniform levels, the leaves of a non-uniform grid, and
adaptive refinement, against the uniform grids they must agree with."""

from __future__ import annotations

import dataclasses
import io
import json

import numpy as np
import pytest

from nnsynth_spec import model_from_text, spec_from_text
from nnsynth_spec.abstraction import UniformGrid, refined
from nnsynth_spec.bellman import Problem
from nnsynth_spec.bound import interval_bound
from nnsynth_spec.cli import main
from nnsynth_spec.engine import synthesize
from nnsynth_spec.product_abstraction import Leaves, build_abstraction
from nnsynth_spec.refinement import auto_levels, choose_splits, expand, refine_until_certified
from nnsynth_spec.verify import verify

from .test_engine import LINE, PLANE

SPEC = "region goal = x1 in [2, 3] & x2 in [1, 3]\nrequire F[0,3] goal\nprobability >= {p}\n"


def _plane(p=0.5):
    model = model_from_text(PLANE.format(cutoff="cutoff probability 0.01"))
    return model, spec_from_text(SPEC.format(p=p), model)


def test_leaves_cover_the_lattice_and_split_in_halves():
    lattice = UniformGrid((0.0, 0.0), (2.0, 1.0), (8, 4))
    leaves = Leaves.coarsest(lattice, 4)
    assert leaves.n_leaves == 2 and np.array_equal(np.bincount(leaves.owner), [16, 16])
    split = leaves.split(lattice, [0])
    assert split.n_leaves == 5 and sorted(np.bincount(split.owner).tolist()) == [4, 4, 4, 4, 16]
    lo, hi = split.bounds(lattice)
    # every lattice cell's centre lies in the box of its leaf
    centres = lattice.centres()
    assert np.all((centres >= lo[split.owner]) & (centres <= hi[split.owner]))
    # a leaf of one lattice cell does not split
    single = Leaves.coarsest(lattice, 1)
    assert single.split(lattice, [0, 1]).n_leaves == single.n_leaves
    with pytest.raises(ValueError):
        Leaves.coarsest(lattice, 3)


@pytest.mark.parametrize("objective", ["centre", "robust"])
def test_leaves_of_one_lattice_cell_are_the_uniform_grid(objective):
    model, spec = _plane()
    fm, fs = refined(model, spec, 2)
    uniform = synthesize(fm, fs, objective=objective)
    lattice = build_abstraction(fm, fs)
    leaves = Leaves.coarsest(lattice.grid, 2)
    leaves = leaves.split(lattice.grid, np.arange(leaves.n_leaves))  # every leaf one lattice cell
    ab = dataclasses.replace(lattice, leaves=leaves)
    result = synthesize(fm, fs, problem=Problem(fm, fs, abstraction=ab), objective=objective)
    order = leaves.owner  # lattice cell -> its leaf
    np.testing.assert_allclose(result.v_init[order], uniform.v_init, rtol=0, atol=1e-12)
    assert result.v_avg == pytest.approx(uniform.v_avg, abs=1e-12)


def test_coarse_leaves_bound_the_lattice_from_below():
    # a controller of leaves, expanded to the lattice: its bound there is at least its bound per leaf
    model, spec = _plane()
    fm, fs = refined(model, spec, 2)
    lattice = build_abstraction(fm, fs)
    leaves = Leaves.coarsest(lattice.grid, 2)
    ab = dataclasses.replace(lattice, leaves=leaves)
    result = synthesize(fm, fs, problem=Problem(fm, fs, abstraction=ab), objective="robust")
    v_lattice, _ = interval_bound(lattice, expand(result.controller, leaves.owner))
    assert np.all(v_lattice >= result.v_init[leaves.owner] - 1e-12)


def test_auto_levels_and_the_first_certified_level():
    # measured: V_lo avg 0.246, 0.318, 0.424, 0.495 at K = 1, 2, 4, 8
    model, spec = _plane(p=0.4)
    assert auto_levels(model, 10_000) == [1, 2, 4, 8, 16, 32] and auto_levels(model, 100) == [1, 2]
    chosen = refine_until_certified(model, spec, [1, 2, 4, 8], mode="exhaustive")
    measured = [r.v_lo for r in chosen.tried]
    assert chosen.stopped_by == "certified" and [r.refine for r in chosen.tried] == [1, 2, 4]
    assert measured[-1] >= 0.4 and all(v < 0.4 for v in measured[:-1]) and measured == sorted(measured)
    assert chosen.refine == 4 and chosen.model.n_cells == chosen.tried[-1].cells == 144
    stopped = refine_until_certified(model, spec, [1, 2], mode="exhaustive")
    assert stopped.refine == 2 and stopped.stopped_by.startswith("the cell budget")


def test_choose_splits_takes_the_largest_gaps_within_the_room():
    lattice = UniformGrid((0.0,), (4.0,), (16,))
    leaves = Leaves.coarsest(lattice, 4)
    gap = np.array([0.1, 3.0, 0.0, 1.0])
    assert choose_splits(leaves, gap, room=10, n=1).tolist() == [1]  # half of the gap in one leaf
    assert choose_splits(leaves, np.array([1.0, 1.0, 1.0, 1.0]), room=1, n=1).tolist() == [0]
    assert choose_splits(leaves, gap, room=0, n=1).size == 0


def test_adaptive_run_certifies_and_verifies(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "line.nnm").write_text(LINE.format(cutoff="cutoff probability 1e-6"))
    (tmp_path / "reach.ltl").write_text("region a = x in [3, 4]\nrequire F[0,3] a\nprobability >= 0.62\n")
    out = io.StringIO()
    code = main(["line.nnm", "reach.ltl", "--exhaustive", "--refine", "adaptive", "--max-cells", "64", "--mc", "500",
                 "--no-report", "--json", "--out", "c"], out=out, err=io.StringIO())
    s = json.loads(out.getvalue())
    tried = s["refinement"]["tried"]
    assert code == 0 and s["certified"] and all(r["leaves"] is not None for r in tried)
    assert tried[0]["leaves"] == 4 and tried[-1]["leaves"] < s["cells"]  # fewer leaves than lattice cells
    result = verify(tmp_path / "c" / "certificate.json")
    assert result.ok and result.certified, [c.detail for c in result.failures]
