"""The centre expectation as a contraction (nnsynth_spec/contraction.py) equals the engine's
pair-gather path (CentreStage) to 1e-12 on every pair, for shipped and hand-made models."""

from __future__ import annotations

import pytest
import torch

from nnsynth_spec import load_model, load_spec, model_from_text, spec_from_text
from nnsynth_spec.bellman import CentreStage, Problem
from nnsynth_spec.contraction import expected_values, maximise, pair_masses

from .conftest import MODELS

THREE = ("model three\nstate x in [0, 4] cells 5\nstate y in [0, 4] cells 4\nstate z in [0, 3] cells 3\n"
         "input u in [-1, 1] points 3\ninput v in [-1, 1] points 4\n"
         "dynamics {{ x' = x + 0.3*u*y\n y' = {y}\n z' = {z} }}\nnoise gaussian std [0.5, 0.4, 0.3]\n"
         "cutoff probability 1e-4\n")


def _gathered(p: Problem, values: torch.Tensor) -> torch.Tensor:
    N, A = p.n_cells, p.n_actions
    cells, actions = torch.arange(N).repeat_interleave(A), torch.arange(A).repeat(N)
    stage = CentreStage(p, values, 1 << 22)
    out = torch.empty((values.shape[0], N * A), dtype=torch.float64)
    for lo in range(0, N * A, 1 << 18):
        k, _, _ = p.u_kernel(cells[lo:lo + (1 << 18)], actions[lo:lo + (1 << 18)])
        out[:, lo:lo + (1 << 18)] = stage.values(p, cells[lo:lo + (1 << 18)], k)
    return out.reshape(values.shape[0], N, A)


def _problems():
    for name, spec in (("robot2d", "reach-avoid.ltl"), ("double-integrator", "reach-avoid.ltl"),
                       ("duffing", "stay.ltl")):
        model = load_model(MODELS / name / f"{name}.nnm")
        yield name, model, load_spec(MODELS / name / spec, model)
    # a state-only dimension (y), shared inputs, and a state no dynamics read (z, in the second)
    for label, y, z in (("coupled", "0.9*y + 0.1*x", "z + v"), ("z-unread", "0.9*y + 0.1*x", "0.5*x + v")):
        model = model_from_text(THREE.format(y=y, z=z))
        yield label, model, spec_from_text("region g = x in [3, 4]\nrequire F[0,2] g\nprobability >= 0.5\n", model)


@pytest.mark.parametrize("name, model, spec", list(_problems()), ids=lambda v: v if isinstance(v, str) else "")
def test_the_contraction_equals_the_pair_gathers(name, model, spec):
    p = Problem(model, spec, "cpu")
    values = torch.rand((3, p.n_cells), dtype=torch.float64, generator=torch.Generator().manual_seed(1))
    contracted = expected_values(p, values)
    assert contracted is not None and contracted.shape == (3, p.n_cells, p.n_actions)
    assert float((contracted - _gathered(p, values)).abs().max()) <= 1e-12


@pytest.mark.parametrize("name, model, spec", list(_problems()), ids=lambda v: v if isinstance(v, str) else "")
def test_the_masses_broadcast_over_the_grid_are_the_gathered_masses(name, model, spec):
    """pair_masses, whole or in chunks of the first input, reports the largest dropped and outside
    mass of the pair-by-pair kernels, bit for bit."""
    p = Problem(model, spec, "cpu")
    N, A = p.n_cells, p.n_actions
    cells, actions = torch.arange(N).repeat_interleave(A), torch.arange(A).repeat(N)
    _, inside_u, kept_u = p.u_kernel(cells, actions)
    _, in_x, kept_x = p.x_kernel()
    inside, kept = in_x[cells] * inside_u, kept_x[cells] * kept_u
    gathered = (float((inside - kept).max()), float((1 - inside).max()))
    assert pair_masses(p) == gathered
    first = p.input_counts[0]
    parts = [pair_masses(p, (lo, min(first, lo + 2))) for lo in range(0, first, 2)]
    assert (max(d for d, _ in parts), max(o for _, o in parts)) == gathered


def test_the_contraction_refuses_what_it_cannot_express():
    model = load_model(MODELS / "robot2d-gp" / "robot2d-gp.nnm")
    from nnsynth_spec.gp import fitted

    model = fitted(model)
    spec = load_spec(MODELS / "robot2d-gp" / "reach-avoid.ltl", model)
    assert expected_values(Problem(model, spec, "cpu"), torch.zeros((1, model.n_cells))) is None  # per-pair σ
    robot = load_model(MODELS / "robot2d" / "robot2d.nnm")
    p = Problem(robot, load_spec(MODELS / "robot2d" / "reach-avoid.ltl", robot), "cpu")
    assert expected_values(p, torch.zeros((1, robot.n_cells)), max_elements=1000) is None  # over the budget


@pytest.mark.parametrize("name, spec", [("robot2d", "reach-avoid.ltl"), ("robot2d-paper", "reach-avoid.ltl")])
def test_the_exhaustive_dp_by_contraction_equals_the_gather_path(name, spec, monkeypatch):
    """The engine picks the contraction where it costs fewer multiply-adds than the gathers read;
    its values equal the gather path's to 1e-12, and so do the masses it reports."""
    from nnsynth_spec.engine import _Run, synthesize

    model = load_model(MODELS / name / f"{name}.nnm")
    spec_ = load_spec(MODELS / name / spec, model)
    contracted = synthesize(model, spec_)
    assert contracted.kernel_path == "contraction"
    monkeypatch.setattr(_Run, "_contraction_fits", lambda self: False)
    gathered = synthesize(model, spec_)
    assert gathered.kernel_path == "gather"
    assert max(float(abs(a - b).max()) for a, b in zip(contracted.values, gathered.values)) <= 1e-12
    assert abs(contracted.v_avg - gathered.v_avg) <= 1e-12
    assert contracted.max_dropped_mass == pytest.approx(gathered.max_dropped_mass, abs=1e-15)
    assert contracted.max_outside_mass == pytest.approx(gathered.max_outside_mass, abs=1e-15)
    # the controllers may differ only where actions tie: each takes a best action of the other's values
    from nnsynth_spec.engine import evaluate_policy

    _, v = evaluate_policy(Problem(model, spec_, "cpu"), contracted.controller)
    assert float(abs(v - gathered.v_init).max()) <= 1e-12


def test_the_engine_keeps_the_gathers_where_the_contraction_costs_more():
    from nnsynth_spec.engine import synthesize

    model = load_model(MODELS / "double-integrator" / "double-integrator.nnm")  # 1.85x the gathers' reads
    assert synthesize(model, load_spec(MODELS / "double-integrator" / "reach-avoid.ltl", model)).kernel_path == "gather"


def test_chunks_of_the_first_input_are_slices_of_the_whole(monkeypatch):
    """A contraction over some points of the first input is that slice of the whole (C order), and
    the DP run chunk by chunk keeps the values and the lowest-index tie rule."""
    from nnsynth_spec.engine import _Run, synthesize

    model = load_model(MODELS / "robot2d" / "robot2d.nnm")
    spec = load_spec(MODELS / "robot2d" / "reach-avoid.ltl", model)
    p = Problem(model, spec, "cpu")
    values = torch.rand((2, p.n_cells), dtype=torch.float64, generator=torch.Generator().manual_seed(3))
    whole = expected_values(p, values).reshape(2, p.n_cells, 21, 21)
    part = expected_values(p, values, first=(5, 9)).reshape(2, p.n_cells, 4, 21)
    assert torch.equal(part, whole[:, :, 5:9, :])
    one_go = synthesize(model, spec)
    monkeypatch.setattr(_Run, "_contraction_chunk", lambda self: 4)  # 21 points in chunks of 4
    chunked = synthesize(model, spec)
    assert chunked.kernel_path == "contraction"
    assert all(torch.equal(torch.as_tensor(a), torch.as_tensor(b)) for a, b in zip(chunked.values, one_go.values))
    assert all((a == b).all() for a, b in zip(chunked.controller, one_go.controller))


@pytest.mark.parametrize("name, model, spec", list(_problems()), ids=lambda v: v if isinstance(v, str) else "")
def test_the_fused_maximum_is_the_maximum_of_the_whole_contraction(name, model, spec):
    """maximise's last product, piece by piece and reduced at once, gives the maximum of
    expected_values over the actions and the lowest index reaching it, whole and per chunk of the
    first input; with pieces of a few elements too (many pieces, a cell's actions across rows)."""
    p = Problem(model, spec, "cpu")
    values = torch.rand((p.n_cells,), dtype=torch.float64, generator=torch.Generator().manual_seed(2))
    whole = expected_values(p, values[None])[0]
    m, i = whole.max(dim=1)
    fused = maximise(p, values)
    assert fused is not None, "every test model has a layout"
    assert float((fused[0] - m).abs().max()) <= 1e-12
    assert torch.equal(whole.gather(1, fused[1][:, None])[:, 0], fused[0]) or \
        float((whole.gather(1, fused[1][:, None])[:, 0] - m).abs().max()) <= 1e-12
    assert torch.equal(fused[1], i)  # random values: no ties
    first = p.input_counts[0]
    part = maximise(p, values, (1, min(first, 3)))
    mp, ip = whole.reshape(p.n_cells, first, -1)[:, 1:min(first, 3)].reshape(p.n_cells, -1).max(dim=1)
    assert float((part[0] - mp).abs().max()) <= 1e-12 and torch.equal(part[1], ip)


def test_ties_take_the_lowest_action_index(monkeypatch):
    """Values equal over every action (a value function constant in the landing cell): the fused
    maximum takes action 0 in every cell, in pieces that split a cell's actions across rows."""
    import nnsynth_spec.contraction as contraction

    for name, model, spec in list(_problems()):
        p = Problem(model, spec, "cpu")
        for elements in (1 << 18, 7):
            monkeypatch.setattr(contraction, "FUSED_ELEMENTS", elements)
            best, arg = maximise(p, torch.zeros(p.n_cells, dtype=torch.float64))
            assert int(arg.max()) == 0, (name, elements)
