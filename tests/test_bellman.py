"""The Bellman core's interval operator: the ordering algorithm against a linear program, and the
robust objective's optimality (no controller has a higher V_lo in any cell)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.optimize import linprog

from nnsynth_spec import model_from_text, spec_from_text
from nnsynth_spec.bellman import CellImages, Problem, pessimistic
from nnsynth_spec.bound import interval_bound
from nnsynth_spec.engine import synthesize
from nnsynth_spec.product_abstraction import build_abstraction

from .test_engine import LINE, PLANE


def _random_case(rng: np.random.Generator, M: int):
    """Bounds around a true distribution (so the feasible set is not empty), and values with ties."""
    true = rng.dirichlet(np.full(M + 1, 0.5))
    p, fail = true[:M], true[M]
    lo = p * rng.uniform(0, 1, M) * (rng.random(M) < 0.8)
    hi = np.minimum(1.0, p + rng.uniform(0, 0.3, M) * (rng.random(M) < 0.9))
    fail_lo, fail_hi = fail * rng.uniform(0, 1), min(1.0, fail + rng.uniform(0, 0.2))
    w = rng.uniform(0, 1, M)
    if rng.random() < 0.5:
        w = np.round(w * 4) / 4  # ties
    return lo, hi, w, fail_lo, fail_hi


def _linear_program(lo, hi, w, fail_lo, fail_hi) -> float:
    M = lo.size
    cost = np.concatenate([w, [0.0]])
    res = linprog(cost, A_eq=np.ones((1, M + 1)), b_eq=[1.0],
                  bounds=list(zip(lo, hi)) + [(fail_lo, fail_hi)], method="highs-ds",
                  options={"primal_feasibility_tolerance": 1e-10, "dual_feasibility_tolerance": 1e-10})
    assert res.status == 0, res.message
    return float(res.fun)


def test_ordering_algorithm_is_the_linear_programs_optimum():
    rng = np.random.default_rng(2026)
    worst = 0.0
    for case in range(400):
        M = int(rng.integers(1, 80))  # past 2 * PARTIAL_ORDER: the partial order and its fallback
        lo, hi, w, fail_lo, fail_hi = _random_case(rng, M)
        got = float(pessimistic(*(torch.as_tensor(x, dtype=torch.float64)[None, :] for x in (lo, hi, w)),
                                torch.tensor([fail_lo], dtype=torch.float64),
                                torch.tensor([fail_hi], dtype=torch.float64))[0])
        worst = max(worst, abs(got - _linear_program(lo, hi, w, fail_lo, fail_hi)))
    assert worst <= 1e-12, worst


def test_ordering_algorithm_on_a_case_by_hand():
    # successors of values 0.2, 0.9, 0.5 with masses in [0.1, 0.5], [0.2, 0.6], [0.1, 0.3], failure in
    # [0, 0.1]: the lower bounds take 0.4; of the free 0.6, failure takes 0.1, then 0.2 -> +0.4 (to
    # 0.5), then 0.5 -> +0.1: 0.5*0.2 + 0.2*0.9 + 0.2*0.5 = 0.38
    lo, hi, w = (torch.tensor([x], dtype=torch.float64) for x in ([0.1, 0.2, 0.1], [0.5, 0.6, 0.3], [0.2, 0.9, 0.5]))
    got = pessimistic(lo, hi, w, torch.tensor([0.0], dtype=torch.float64), torch.tensor([0.1], dtype=torch.float64))
    assert float(got[0]) == pytest.approx(0.38, abs=1e-15)


def _problem(template, spec_text):
    model = model_from_text(template.format(cutoff="cutoff probability 0.01"))
    return model, spec_from_text(spec_text, model)


SPECS = [
    (LINE, "region a = x in [3, 4]\nrequire F[0,3] a\nprobability >= 0.5\n"),
    (LINE, "region safe = x in [1, 4]\nrequire G[0,3] safe\nprobability >= 0.5\n"),
    (PLANE, "region goal = x1 in [2, 3] & x2 in [1, 3]\nregion obst = x1 in [1, 2] & x2 in [0, 1]\n"
            "require !obst U[0,3] goal\nprobability >= 0.5\n"),
]


@settings(max_examples=25, deadline=None)
@given(st.sampled_from(range(len(SPECS))), st.integers(0, 2**31 - 1))
def test_robust_optimum_bounds_every_controller_cell_by_cell(which, seed):
    model, spec = _problem(*SPECS[which])
    problem = Problem(model, spec)
    robust = synthesize(model, spec, problem=problem, objective="robust")
    ab = problem.abstraction
    v_robust, _ = interval_bound(ab, robust.controller)
    np.testing.assert_allclose(v_robust, robust.v_init, rtol=0, atol=1e-12)  # its values are its V_lo
    rng = np.random.default_rng(seed)
    random = tuple(rng.integers(0, problem.n_actions, size=(len(ab.product.layers[t]), ab.n_cells))
                   for t in range(spec.horizon))
    for controller in (random, synthesize(model, spec, problem=problem).controller):
        v_lo, _ = interval_bound(ab, controller)
        assert np.all(v_robust >= v_lo - 1e-12)


def test_local_robust_search_keeps_within_its_candidates():
    model, spec = _problem(*SPECS[2])
    problem = Problem(model, spec)
    cand = np.broadcast_to(np.array([0, 2, 4]), (spec.horizon, problem.n_cells, 3)).copy()
    local = synthesize(model, spec, "local", candidates=cand, problem=problem, objective="robust")
    full = synthesize(model, spec, problem=problem, objective="robust")
    assert all(np.isin(c, [0, 2, 4]).all() for c in local.controller)
    assert np.all(full.v_init >= local.v_init - 1e-12)


def _every_pair(model, region):
    """The abstraction of a one-region reach spec, its cell images and every (cell, action) pair."""
    spec = spec_from_text(f"region a = {region}\nrequire F[0,2] a\nprobability >= 0.5\n", model)
    ab = build_abstraction(model, spec)
    cells = np.repeat(np.arange(ab.n_cells), ab.n_actions)
    return ab, CellImages(ab), cells, np.tile(np.arange(ab.n_actions), ab.n_cells)


def test_mean_value_form_is_sound_and_tighter_where_a_state_repeats():
    # x' = x - 0.3 x^3: x is read twice, so the natural extension over a cell is wider than the image
    model = model_from_text("model cubic\nstate x in [-2, 2] step 0.5\ninput u in [-1, 1] step 1\n"
                            "dynamics { x' = x - 0.3 * x^3 + 0.2 * u }\nnoise gaussian std 0.2\n"
                            "cutoff probability 0.01\n")
    ab, images, cells, actions = _every_pair(model, "x in [-0.5, 0.5]")
    lo, hi = images.enclose(cells, actions)
    images.use_mean_value = False
    n_lo, n_hi = images.enclose(cells, actions)
    assert np.all(lo >= n_lo) and np.all(hi <= n_hi) and np.sum(hi - lo) < 0.8 * np.sum(n_hi - n_lo)
    # sound: every point of the cell maps inside
    f = model.dynamics_numpy()
    cl, ch = ab.grid.bounds()
    for k, (q, a) in enumerate(zip(cells, actions)):
        xs = np.linspace(cl[q, 0], ch[q, 0], 101)[:, None]
        y = f(xs, np.repeat(ab.actions[[a]], 101, axis=0))[:, 0]
        assert lo[k, 0] <= y.min() and y.max() <= hi[k, 0]


def test_cell_images_are_sound_across_the_jumps_of_mod_and_atan2():
    """A wrapped angle (mod) and a bearing (atan2) whose cells hold their jumps: the mean-value form
    is not formed across a jump (its derivative leaves its domain there), so every point of every
    cell maps inside its enclosure; cells clear of the jumps keep the tighter form."""
    model = model_from_text("model wrap\nstate th in [-pi, pi] cells 16\nstate y in [-2, 2] cells 8\n"
                            "input u in [-1, 1] points 3\n"
                            "dynamics { th' = mod(th + 0.4 * u + pi, 2 * pi) - pi\n y' = atan2(y, th - 0.3 * u) }\n"
                            "noise gaussian std 0.1\ncutoff probability 0.01\n")
    ab, images, cells, actions = _every_pair(model, "y in [-0.5, 0.5]")
    lo, hi = images.enclose(cells, actions)
    f = model.dynamics_numpy()
    cl, ch = ab.grid.bounds()
    rng = np.random.default_rng(0)
    for k, (q, a) in enumerate(zip(cells, actions)):
        grid = np.stack(np.meshgrid(np.linspace(cl[q, 0], ch[q, 0], 21), np.linspace(cl[q, 1], ch[q, 1], 21)),
                        axis=-1).reshape(-1, 2)
        xs = np.concatenate([grid, cl[q] + rng.random((200, 2)) * (ch[q] - cl[q])])
        y = f(xs, np.repeat(ab.actions[[a]], xs.shape[0], axis=0))
        assert np.all(lo[k] <= y.min(axis=0)) and np.all(y.max(axis=0) <= hi[k]), (q, a)
    # th' wraps: a cell whose image stays inside one period keeps a narrow enclosure
    width = hi[:, 0] - lo[:, 0]
    assert np.median(width) < 0.5 and width.max() >= 2 * np.pi - 1e-9


def test_guided_robust_bounds_the_guided_centre_controller_cell_by_cell():
    from nnsynth_spec.guide import guided_synthesis

    model, spec = _problem(*SPECS[2])
    problem = Problem(model, spec)
    settings = dict(iterations=2, hidden=(16, 16), lift_epochs=20, epochs=5, seed=1, local_actions=2)
    centre = guided_synthesis(model, spec, problem=problem, **settings)
    robust = guided_synthesis(model, spec, problem=problem, objective="robust", baseline=centre.result.controller,
                              **settings)
    ab = problem.abstraction
    v_centre, _ = interval_bound(ab, centre.result.controller)
    v_robust, _ = interval_bound(ab, robust.result.controller)
    assert np.all(v_robust >= v_centre - spec.horizon * 1e-9)
    # its windows hold the baseline's actions, and the certificate's windows say so
    cand = robust.result.candidates
    assert all(np.all((c[:, :, None] == cand[t][None]).any(axis=2)) for t, c in enumerate(centre.result.controller))


# --- the pruned robust maximisation (engine._Run._maximise_pruned) -----------------------------

CUBIC = ("model cubic\nstate x in [-2, 2] step 0.5\ninput u in [-1, 1] step 0.5\n"
         "dynamics { x' = x - 0.3 * x^3 + 0.4 * u }\nnoise gaussian std 0.2\ncutoff probability 0.01\n",
         "region a = x in [-0.5, 0.5]\nrequire F[0,3] a\nprobability >= 0.5\n")


def _pruning_problems():
    """Problems of every kind the pruning serves: 1-d and 2-d, a cubic map (mean-value enclosures),
    a GP error (per-pair σ), leaves of a non-uniform grid."""
    from nnsynth_spec import load_model, load_spec
    from nnsynth_spec.abstraction import refined
    from nnsynth_spec.guide import coarsened
    from nnsynth_spec.product_abstraction import Leaves

    from .conftest import MODELS

    out = [_problem(*case) for case in SPECS]
    cubic = model_from_text(CUBIC[0])
    out.append((cubic, spec_from_text(CUBIC[1], cubic)))
    gp_model = load_model(MODELS / "robot2d-gp" / "robot2d-gp.nnm")
    gp_spec = load_spec(MODELS / "robot2d-gp" / "reach-avoid.ltl", gp_model)
    out.append(coarsened(gp_model, gp_spec, 5))
    problems = [(m, s, Problem(m, s)) for m, s in out]
    fm, fs = refined(*_problem(*SPECS[2]), 2)
    lattice = build_abstraction(fm, fs)
    leaves = Leaves.coarsest(lattice.grid, 2).split(lattice.grid, [0, 3])
    problems.append((fm, fs, Problem(fm, fs, abstraction=dataclasses.replace(lattice, leaves=leaves))))
    return problems


@pytest.fixture(scope="module")
def pruning_problems():
    return _pruning_problems()


def test_centre_expectation_bounds_every_pessimistic_value(pruning_problems):
    # the premise of the pruning: the centre's distribution is one the adversary may pick, so for
    # any landing values the centre kernel's expectation is at least the pessimistic one
    from nnsynth_spec.bellman import CentreStage, IntervalStage, interval_pairs

    rng = np.random.default_rng(7)
    for model, spec, p in pruning_problems:
        cells = torch.arange(p.n_cells).repeat_interleave(p.n_actions)
        acts = torch.arange(p.n_actions).repeat(p.n_cells)
        k_centre = p.u_kernel(cells, acts)[0]
        k_interval = interval_pairs(p, cells, acts)
        for trial in range(5):
            W = rng.uniform(0, 1, (3, p.abstraction.grid.n_cells))
            if trial % 2:
                W = np.round(W * 3) / 3  # ties and plateaus
            W = torch.as_tensor(W)
            upper = CentreStage(p, W, 1 << 20).values(p, cells, k_centre)
            exact = IntervalStage(p, W, "interval").values(p, cells, k_interval)
            assert torch.all(upper >= exact - 1e-13), (model.name, float((exact - upper).max()))


def _both_ways(p, candidates=None, preferred=None):
    from nnsynth_spec.engine import _Run

    out = []
    for prune in (True, False):
        run = _Run(p, None, None)
        run.prune = prune
        cand = None if candidates is None else torch.as_tensor(np.sort(candidates, axis=-1))
        pref = None if preferred is None else torch.as_tensor(preferred)
        out.append((run.solve(cand, "exhaustive" if cand is None else "local", pref, "robust"), run))
    return out


def test_pruned_robust_maximisation_is_the_full_one(pruning_problems):
    rng = np.random.default_rng(11)
    shares = []
    for model, spec, p in pruning_problems:
        H = spec.horizon
        centre = rng.integers(0, p.n_actions, size=(H, p.n_cells, 2))
        local = np.concatenate([centre, rng.integers(0, p.n_actions, size=(H, p.n_cells, 3))], axis=2)
        widest = max([len(layer) for layer in p.product.layers] + [1])
        preferred = np.repeat(local[:, None, :, 0], widest, axis=1)  # (H, S, cells): among the candidates
        for cand, pref in ((None, None), (local, None), (local, preferred)):
            (pruned, run), (full, _) = _both_ways(p, cand, pref)
            for a, b in zip(pruned.values, full.values):
                np.testing.assert_allclose(a, b, rtol=0, atol=1e-12)
            np.testing.assert_allclose(pruned.v_init, full.v_init, rtol=0, atol=1e-12)
            # its controller's bound is its value (where actions tie it may take another of them)
            ab = p.abstraction
            v_lo, _ = interval_bound(ab, pruned.controller) if ab.leaves is None else (None, None)
            if v_lo is not None:
                np.testing.assert_allclose(v_lo, pruned.v_init, rtol=0, atol=1e-12)
            if pref is not None:  # the proposal is kept where it is within the tie tolerance
                for t in range(H):
                    for s in range(len(p.product.layers[t])):
                        kept = pruned.controller[t][s] == pref[t, s]
                        assert np.all(kept == (full.controller[t][s] == pref[t, s]))
            assert run.pruned_evaluated <= run.pruned_total
            shares.append(run.pruned_evaluated / run.pruned_total)
    assert min(shares) < 0.7  # the pruning did rule pairs out (so this compared something)


def test_interval_memo_returns_each_pairs_own_kernel_across_fresh_starts():
    from nnsynth_spec.bellman import IntervalMemo, interval_pairs

    model, spec = _problem(*SPECS[2])
    p = Problem(model, spec)
    memo = IntervalMemo(p, chunk=4, max_pairs=6)  # starts afresh when a batch would pass 6 pairs
    rng = np.random.default_rng(3)
    for _ in range(6):
        ids = torch.as_tensor(rng.integers(0, p.n_cells * p.n_actions, size=5))
        got = memo.get(ids)
        want = interval_pairs(p, ids // p.n_actions, ids % p.n_actions)
        assert torch.equal(got.start, want.start)
        for g, w in zip(got.lo + got.hi, want.lo + want.hi):
            assert torch.equal(g[:, :w.shape[1]], w) and not g[:, w.shape[1]:].any()
        assert torch.equal(got.fail_lo, want.fail_lo) and torch.equal(got.fail_hi, want.fail_hi)
    assert memo.computed >= memo.size
