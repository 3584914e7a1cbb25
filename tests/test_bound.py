"""The certificate's evaluations: the centre values against the engine, the interval kernel's bounds
against exact probabilities, V_lo <= V, and the whole bound, on grids refined K times, against a fine
numerical integration of the continuous closed loop on a 1-d model."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import stats

from nnsynth_spec import load_model, load_spec, model_from_text, spec_from_text
from nnsynth_spec.abstraction import refined
from nnsynth_spec.bellman import _outer, interval_pairs, successor_cells
from nnsynth_spec.bound import evaluate, interval_bound
from nnsynth_spec.engine import Problem, evaluate_policy, synthesize
from nnsynth_spec.kernel import Window, interval_window_probabilities
from nnsynth_spec.montecarlo import simulate
from nnsynth_spec.product_abstraction import build_abstraction

from .conftest import MODELS
from .test_engine import CASES, LINE, PLANE


def _random_controller(problem, rng):
    return tuple(rng.integers(0, problem.n_actions, size=(len(problem.product.layers[t]), problem.n_cells))
                 for t in range(problem.spec.horizon))


def _case_model(case):
    _, template, cutoff, spec_text = case
    model = model_from_text(template.format(cutoff=cutoff))
    return model, spec_from_text(spec_text + "\n", model)


@pytest.mark.parametrize("case", CASES, ids=[c[0] for c in CASES])
def test_centre_evaluation_is_the_engines(case):
    model, spec = _case_model(case)
    problem = Problem(model, spec)
    ab = build_abstraction(model, spec)
    rng = np.random.default_rng(0)
    for controller in (synthesize(model, spec, problem=problem).controller, _random_controller(problem, rng)):
        _, v_engine = evaluate_policy(problem, controller)
        ev = evaluate(ab, controller, "centre")
        np.testing.assert_allclose(ev.v_init, v_engine, rtol=0, atol=1e-12)


@settings(max_examples=60)
@given(st.sampled_from([LINE, PLANE]), st.integers(0, 2**31 - 1))
def test_interval_kernel_holds_every_mean_of_the_cell(template, seed):
    # for points x of a cell, the exact probability of every window cell at f(x, u) lies in [lo, hi],
    # and the mass outside the window and the box stays within the failure bound
    model = model_from_text(template.format(cutoff="cutoff probability 0.01"))
    ab = build_abstraction(model, spec_from_text("region a = " + ("x in [3, 4]" if len(model.states) == 1 else
                                                                     "x1 in [2, 3]") + "\nrequire F[0,2] a\n"
                                                  "probability >= 0.5\n", model))
    rng = np.random.default_rng(seed)
    q = int(rng.integers(0, ab.n_cells))
    a = int(rng.integers(0, model.n_inputs))
    problem = Problem(model, ab.spec, abstraction=ab)
    k = interval_pairs(problem, torch.tensor([q]), torch.tensor([a]))
    counts = [int(c) for c in ab.window.counts]
    flat, ok = successor_cells(k.start, [p.shape[1] for p in k.lo], counts)
    lo, hi = (_outer(k.lo, 1, flat.device) * ok)[0].numpy(), (_outer(k.hi, 1, flat.device) * ok)[0].numpy()
    held = hi > 0  # the window's cells that some mean of the cell can reach
    fail_hi = float(k.fail_hi[0])
    f = model.dynamics_numpy()
    lo_q, hi_q = ab.grid.bounds()
    edges = [ab.grid.edges(i) for i in range(ab.grid.dim)]
    sigma = np.array(model.std)
    for _ in range(20):
        x = lo_q[q] + (hi_q[q] - lo_q[q]) * rng.random(ab.grid.dim)
        m = f(x[None, :], ab.actions[[a]])[0]
        per_dim = [np.diff(stats.norm.cdf(edges[i], m[i], sigma[i])) for i in range(ab.grid.dim)]
        exact = per_dim[0]
        for p in per_dim[1:]:
            exact = np.multiply.outer(exact, p)
        exact = exact.reshape(-1)
        seen = exact[flat[0].numpy()] * ok[0].numpy()
        assert np.all(seen >= lo - 1e-15) and np.all(seen[held] <= hi[held] + 1e-15)
        seen = seen * held
        # what leaves the box or the window goes to the failure successor, within its bound
        assert 1 - seen.sum() <= fail_hi + 1e-12


@pytest.mark.parametrize("case", CASES, ids=[c[0] for c in CASES])
def test_bound_lies_below_the_centre_value_and_above_the_plain_bound(case):
    model, spec = _case_model(case)
    problem = Problem(model, spec)
    controller = synthesize(model, spec, problem=problem).controller
    ab = build_abstraction(model, spec)
    v = evaluate(ab, controller, "centre").v_init
    v_lo, plain = interval_bound(ab, controller)
    assert np.all(v_lo <= v + 1e-12)  # on the same grid, by construction
    assert np.all(plain <= v_lo + 1e-15)
    assert np.all((v_lo >= 0) & (v_lo <= 1))


def test_robot_bound_below_v_and_consistent_with_monte_carlo():
    model = load_model(MODELS / "robot2d" / "robot2d.nnm")
    spec = load_spec(MODELS / "robot2d" / "reach-avoid.ltl", model)
    result = synthesize(model, spec)
    ab = build_abstraction(model, spec)
    v_lo, plain = interval_bound(ab, result.controller)
    assert np.all(v_lo <= result.v_init + 1e-12) and np.all(plain <= v_lo + 1e-15)
    mask = ab.init_mask
    assert 0.9 < v_lo[mask].mean() < result.v_avg  # measured 0.9165 against 0.9940
    mc = simulate(model, spec, ab.automaton, ab.product.layers, result.controller, mask, samples=4000, seed=3,
                  v_lo=v_lo)  # raises if the interval's upper end fell below the bound
    assert mc.ci_low <= mc.rate <= mc.ci_high and mc.ci_high >= mc.v_lo_sample_mean


def test_refined_grid_splits_every_cell():
    model = model_from_text(PLANE.format(cutoff="cutoff probability 0.01"))
    spec = spec_from_text("region goal = x1 in [2, 3] & x2 in [1, 3]\nrequire F[0,3] goal\nprobability >= 0.5\n",
                          model)
    fm, fs = refined(model, spec, 2)
    assert fm.cell_counts == (6, 6) and fm.input_counts == model.input_counts
    assert refined(model, spec, 1) == (model, spec)
    coarse, fine = build_abstraction(model, spec), build_abstraction(fm, fs)
    parent = coarse.grid.locate(fine.grid.centres())
    # every fine cell lies in one coarse cell and is labelled at least as exactly
    assert np.all(fine.labelling.inside & coarse.labelling.inside[parent] == coarse.labelling.inside[parent])


# ---------------------------------------------------------------------------------------------
# The 1-d model against fine numerical integration

ONE_D_SPEC = "region a = x in [3, 4]\nrequire F[0,3] a\nprobability >= 0.5\n"


def _exact_reach(model, controller, h=2.5e-3):
    """Pr(x_0 ⊨ F[0,3] a) of the continuous closed loop u = Ψ(t, cell(x)), on midpoints of bins of
    width h: P_t(y) = 1 in a, else ∫_X N(z; f(y, u), σ) P_{t+1}(z) dz (leaving X fails)."""
    grid_lo, grid_hi = model.states[0].lo, model.states[0].hi
    n = model.cell_counts[0]
    bins = np.arange(grid_lo, grid_hi + h / 2, h)
    mid = (bins[:-1] + bins[1:]) / 2
    in_a = (mid >= 3) & (mid <= 4)
    cell = np.minimum(((mid - grid_lo) / (grid_hi - grid_lo) * n).astype(int), n - 1)
    f = model.dynamics_numpy()
    u_points = model.input_points(0)
    sigma = model.std[0]
    P = in_a.astype(float)  # t = 3: the trace ends; a live state does not accept
    for t in (2, 1, 0):
        u = u_points[controller[t][0][cell]]
        m = f(mid[:, None], u[:, None])[:, 0]
        cdf = stats.norm.cdf((bins[None, :] - m[:, None]) / sigma)
        T = np.diff(cdf, axis=1)  # (y, z-bin)
        P = np.where(in_a, 1.0, T @ P)
    return mid, cell, P


def test_one_d_bound_and_monte_carlo_against_numerical_integration():
    model = model_from_text(LINE.format(cutoff="cutoff probability 1e-6"))
    spec = spec_from_text(ONE_D_SPEC, model)
    averages = {}
    for k in (1, 4, 8):  # the controller synthesised on the grid refined k times, one action per cell
        fm, fs = refined(model, spec, k)
        ab = build_abstraction(fm, fs)
        for objective in ("centre", "robust"):
            controller = synthesize(fm, fs, objective=objective).controller
            mid, cell, exact = _exact_reach(fm, controller)
            v_lo, _ = interval_bound(ab, controller)
            for q in range(fm.n_cells):
                # every x_0 of the cell: V_lo(q) <= Pr(x_0 ⊨ φ) (1e-4: the quadrature's own error)
                assert v_lo[q] <= exact[cell == q].min() + 1e-4
            averages[k, objective] = v_lo.mean()
        if k == 4:
            mc = simulate(fm, fs, ab.automaton, ab.product.layers, controller, ab.init_mask, samples=20000,
                          seed=11, v_lo=v_lo)
            assert mc.ci_low <= exact.mean() <= mc.ci_high  # uniform x_0 over X: the mean over the bins
    # the finer synthesis grid tightens the bound; the robust objective never loses
    assert averages[4, "centre"] > averages[1, "centre"] and averages[8, "robust"] >= averages[4, "robust"] - 1e-12
    for k in (1, 4, 8):
        assert averages[k, "robust"] >= averages[k, "centre"] - 1e-12


def test_interval_kernel_tail_is_the_truncation_mass():
    model = model_from_text(LINE.format(cutoff="cutoff probability 0.01"))
    win = Window.of(model)
    k = interval_window_probabilities(torch.tensor([[1.0]], dtype=torch.float64),
                                      torch.tensor([[1.5]], dtype=torch.float64), win)
    assert float(k.tail[0]) == pytest.approx(0.01, rel=1e-9)
