"""The engine against brute force: dense transition matrices by numerical integration (scipy), and a
plain-loop DP over the automaton, on tiny 1-d and 2-d models."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import integrate, stats

from nnsynth_spec import model_from_text, spec_from_text
from nnsynth_spec.abstraction import UniformGrid, label_cells
from nnsynth_spec.automaton import to_automaton
from nnsynth_spec.engine import Problem, evaluate_policy, synthesize
from nnsynth_spec.kernel import TRIM_SIGMAS
from nnsynth_spec.model import ProbabilityCutoff

LINE = """model line
state x in [0, 4] step 1
input u in [-1, 1] step 1
dynamics {{ x' = 0.8 * x + u + 0.3 }}
noise gaussian std 0.6
{cutoff}
"""

PLANE = """model plane
state x1 in [0, 3] step 1
state x2 in [0, 3] step 1
input u in [-1, 1] step 0.5
dynamics {{
  x1' = x1 + 0.7 * u * cos(x2) + 0.2
  x2' = 0.9 * x2 + 0.3 * x1
}}
noise gaussian std [0.5, 0.7]
{cutoff}
"""


def dense_transitions(model) -> np.ndarray:
    """T[q, a, q'] by numerical integration of the Gaussian density over each cell, per dimension,
    with the window rule of docs/semantics.md (cells whose interior meets (m - r, m + r)); mass elsewhere is
    lost."""
    grid = UniformGrid.of(model)
    centres = grid.centres()
    axes = [model.input_points(j) for j in range(len(model.inputs))]
    actions = np.array(list(itertools.product(*axes)))
    f = model.dynamics_numpy()
    sigma = np.array(model.std)
    cut = model.truncation
    radius = (sigma * stats.norm.ppf(1 - cut.probability / 2) if isinstance(cut, ProbabilityCutoff)
              else np.array(cut.radii))
    radius = np.minimum(radius, TRIM_SIGMAS * sigma)
    edges = [grid.edges(i) for i in range(grid.dim)]
    T = np.zeros((grid.n_cells, len(actions), grid.n_cells))
    for q, x in enumerate(centres):
        for a, u in enumerate(actions):
            m = f(x, u)
            per_dim = []
            for i in range(grid.dim):
                row = []
                for j in range(grid.counts[i]):
                    left, right = edges[i][j], edges[i][j + 1]
                    if right <= m[i] - radius[i] or left >= m[i] + radius[i]:
                        row.append(0.0)
                        continue
                    val, _ = integrate.quad(stats.norm(m[i], sigma[i]).pdf, left, right, epsabs=1e-14, epsrel=1e-13)
                    row.append(val)
                per_dim.append(np.array(row))
            prob = per_dim[0]
            for p in per_dim[1:]:
                prob = np.multiply.outer(prob, p)
            T[q, a] = prob.reshape(-1)
    return T


def brute_force(model, spec, T, policy=None):
    """V_t(q, s) for every automaton state by plain loops; ``policy[t][s][q]`` fixes the action."""
    grid = UniformGrid.of(model)
    lab = label_cells(grid, spec)
    aut = to_automaton(spec)
    letters = [lab.letters(q) for q in range(grid.n_cells)]
    H = spec.horizon
    n_states = len(aut)
    V = {H: np.array([[float(aut.accepting[s])] * grid.n_cells for s in range(n_states)])}
    for t in range(H - 1, -1, -1):
        nxt = V[t + 1]
        W = np.array([[min(nxt[aut.step(s, v), q2] for v in letters[q2]) for q2 in range(grid.n_cells)]
                      for s in range(n_states)])
        cur = np.zeros((n_states, grid.n_cells))
        for s in range(n_states):
            for q in range(grid.n_cells):
                vals = T[q] @ W[s]
                cur[s, q] = vals[policy[t][s][q]] if policy is not None else vals.max()
        # docs/semantics.md: the accepting sink has value 1 — once the formula is decided the trace counts
        # as satisfied, whatever the state does afterwards — and the rejecting sink 0
        if aut.accept_sink is not None:
            cur[aut.accept_sink] = 1.0
        if aut.reject_sink is not None:
            cur[aut.reject_sink] = 0.0
        V[t] = cur
    v_init = np.array([min(V[0][aut.step(aut.initial, v), q] for v in letters[q]) for q in range(grid.n_cells)])
    return V, v_init, aut


CASES = [
    ("reach-avoid, probability cutoff", LINE, "cutoff probability 0.05",
     "region a = x in [3, 4]\nregion b = x in [0, 1]\nrequire !b U[0,3] a\nprobability >= 0.5"),
    ("safety, radius cutoff, outside mass", LINE, "cutoff radius 0.9",
     "region safe = x in [1, 4]\nrequire G[0,3] safe\nprobability >= 0.5"),
    ("sequencing", LINE, "",
     "region a = x in [0, 1]\nregion b = x in [3, 4]\nrequire F[0,2] a & F[0,3] b\nprobability >= 0.5"),
    ("partial labels", LINE, "cutoff probability 0.01",
     "region a = x in [2.5, 4]\nregion b = x in [0, 0.7]\ninit !b\nrequire !b U[0,3] a\nprobability >= 0.5"),
    ("2-d reach-avoid with a state-only dimension", PLANE, "cutoff radius [1.2, 1.0]",
     "region goal = x1 in [2, 3] & x2 in [1, 3]\nregion obst = x1 in [1, 2] & x2 in [0, 1]\n"
     "require !obst U[0,3] goal\nprobability >= 0.5"),
    ("2-d sequencing, partial half-space", PLANE, "cutoff probability 0.02",
     "region a = x1 + x2 <= 1.5\nregion b = x2 in [2, 3]\nrequire F[0,2] a & G[0,3] !b | X b\nprobability >= 0.5"),
]


@pytest.fixture(scope="module", params=CASES, ids=[c[0] for c in CASES])
def case(request):
    _, template, cutoff, spec_text = request.param
    model = model_from_text(template.format(cutoff=cutoff))
    spec = spec_from_text(spec_text + "\n", model)
    return model, spec, dense_transitions(model)


def test_exhaustive_matches_brute_force(case):
    model, spec, T = case
    V, v_init, aut = brute_force(model, spec, T)
    result = synthesize(model, spec)
    np.testing.assert_allclose(result.v_init, v_init, rtol=0, atol=1e-9)
    for t, layer in enumerate(result.layers):
        for row, s in enumerate(layer):
            np.testing.assert_allclose(result.values[t][row], V[t][s], rtol=0, atol=1e-9)
        assert np.all(result.values[t][len(layer)] == 1.0) and np.all(result.values[t][len(layer) + 1] == 0.0)
    assert result.v_avg == pytest.approx(v_init[result.init_mask].mean(), abs=1e-9)


def test_controller_attains_the_optimum_and_random_policies_evaluate_exactly(case):
    model, spec, T = case
    problem = Problem(model, spec)
    result = synthesize(model, spec, problem=problem)
    values, v_init = evaluate_policy(problem, result.controller)
    np.testing.assert_allclose(v_init, result.v_init, rtol=0, atol=1e-12)
    # a random controller, evaluated by the engine and by brute force
    rng = np.random.default_rng(1)
    controller = [rng.integers(0, model.n_inputs, size=(len(layer), problem.n_cells)) for layer in result.layers[:-1]]
    aut = problem.automaton
    policy = {t: {s: (controller[t][result.layers[t].index(s)] if s in result.layers[t] else
                      np.zeros(problem.n_cells, dtype=int)) for s in range(len(aut))} for t in range(spec.horizon)}
    V, ref_init, _ = brute_force(model, spec, T, policy)
    _, v_init = evaluate_policy(problem, controller)
    np.testing.assert_allclose(v_init, ref_init, rtol=0, atol=1e-9)


def test_ties_go_to_the_lowest_action_index():
    # the input does not reach the dynamics: every action ties, so the controller is all zeros
    model = model_from_text("model flat\nstate x in [0, 3] step 1\ninput u in [0, 1] step 0.5\n"
                            "dynamics { x' = x }\nnoise gaussian std 0.5\n")
    spec = spec_from_text("region a = x in [0, 2]\nrequire G[0,2] a\nprobability >= 0.5\n", model)
    result = synthesize(model, spec)
    assert all(np.all(c == 0) for c in result.controller)


def _plane_reach_avoid():
    model = model_from_text(PLANE.format(cutoff="cutoff probability 0.01"))
    return model, spec_from_text("region goal = x1 in [2, 3] & x2 in [1, 3]\n"
                                 "region obst = x1 in [1, 2] & x2 in [0, 1]\n"
                                 "require !obst U[0,3] goal\nprobability >= 0.5\n", model)


def test_preferred_actions_are_kept_where_they_tie():
    model = model_from_text("model flat\nstate x in [0, 3] step 1\ninput u in [0, 1] step 0.5\n"
                            "dynamics { x' = x }\nnoise gaussian std 0.5\n")
    spec = spec_from_text("region a = x in [0, 2]\nrequire G[0,2] a\nprobability >= 0.5\n", model)
    problem = Problem(model, spec)
    cand = np.broadcast_to(np.arange(3), (spec.horizon, problem.n_cells, 3))
    preferred = np.random.default_rng(0).integers(0, 3, (spec.horizon, 1, problem.n_cells))
    result = synthesize(model, spec, "local", candidates=cand, preferred=preferred, problem=problem)
    assert all(np.array_equal(result.controller[t][0], preferred[t, 0]) for t in range(spec.horizon))


@settings(max_examples=25)
@given(st.integers(1, 4), st.integers(0, 2**31 - 1))
def test_preferred_actions_cost_at_most_the_tie_tolerance(k, seed):
    from nnsynth_spec.engine import TIE_TOLERANCE

    model, spec = _plane_reach_avoid()
    problem = Problem(model, spec)
    rng = np.random.default_rng(seed)
    cand = rng.integers(0, model.n_inputs, size=(spec.horizon, problem.n_cells, k))
    pick = rng.integers(0, k, size=(spec.horizon, 1, problem.n_cells))
    preferred = np.take_along_axis(cand, pick.transpose(0, 2, 1), axis=2).transpose(0, 2, 1)
    plain = synthesize(model, spec, "local", candidates=cand, problem=problem)
    kept = synthesize(model, spec, "local", candidates=cand, preferred=preferred, problem=problem)
    H = spec.horizon
    for t in range(H + 1):
        assert np.all(kept.values[t] >= plain.values[t] - (H - t) * TIE_TOLERANCE - 1e-15)
        assert np.all(kept.values[t] <= plain.values[t] + 1e-15)
    # where the kept controller leaves its preferred action, the action it took is better by more
    # than the tolerance: evaluating the preferred action there loses more than it
    for t in range(H):
        moved = kept.controller[t][0] != preferred[t, 0]
        trial = [c.copy() for c in kept.controller]
        trial[t][0][moved] = preferred[t, 0][moved]
        values, _ = evaluate_policy(problem, trial)
        assert np.all(values[t][0][moved] < kept.values[t][0][moved] - TIE_TOLERANCE)


def test_preferred_actions_are_checked():
    model = model_from_text(LINE.format(cutoff=""))
    spec = spec_from_text("region a = x in [3, 4]\nrequire F[0,3] a\nprobability >= 0.5\n", model)
    problem = Problem(model, spec)
    cand = np.zeros((spec.horizon, problem.n_cells, 2), dtype=np.int64)
    cand[..., 1] = 1
    with pytest.raises(ValueError, match="among its cell's candidates"):
        synthesize(model, spec, "local", candidates=cand, preferred=np.full((3, 1, 4), 2), problem=problem)
    with pytest.raises(ValueError, match="shape"):
        synthesize(model, spec, "local", candidates=cand, preferred=np.zeros((3, 4), dtype=int), problem=problem)
    with pytest.raises(ValueError, match="need mode='local'"):
        synthesize(model, spec, preferred=np.zeros((3, 1, 4), dtype=int), problem=problem)


@settings(max_examples=25)
@given(st.integers(1, 3), st.integers(0, 2**31 - 1))
def test_exhaustive_dominates_any_local_search(k, seed):
    model, spec = _plane_reach_avoid()
    problem = Problem(model, spec)
    full = synthesize(model, spec, problem=problem)
    rng = np.random.default_rng(seed)
    cand = rng.integers(0, model.n_inputs, size=(spec.horizon, problem.n_cells, k))
    local = synthesize(model, spec, "local", candidates=cand, problem=problem)
    assert np.all(local.v_init <= full.v_init + 1e-12)
    for v in (full, local):
        for layer in v.values:
            assert np.all((layer >= 0) & (layer <= 1))
    # the local controller only uses candidates
    for t in range(spec.horizon):
        for row in range(len(local.layers[t])):
            assert np.all((local.controller[t][row][:, None] == np.sort(cand[t], axis=1)).any(axis=1))


def test_local_with_every_action_equals_exhaustive():
    model = model_from_text(LINE.format(cutoff=""))
    spec = spec_from_text("region a = x in [3, 4]\nrequire F[0,3] a\nprobability >= 0.5\n", model)
    problem = Problem(model, spec)
    full = synthesize(model, spec, problem=problem)
    cand = np.broadcast_to(np.arange(model.n_inputs), (spec.horizon, problem.n_cells, model.n_inputs))
    local = synthesize(model, spec, "local", candidates=cand, problem=problem)
    np.testing.assert_allclose(local.v_init, full.v_init, atol=1e-15)
    assert all(np.array_equal(a, b) for a, b in zip(local.controller, full.controller))


def test_reported_masses():
    model = model_from_text(LINE.format(cutoff="cutoff probability 0.05"))
    spec = spec_from_text("region a = x in [3, 4]\nrequire F[0,3] a\nprobability >= 0.5\n", model)
    result = synthesize(model, spec)
    # every dimension drops at most the cutoff probability
    assert 0 < result.max_dropped_mass <= 0.05 + 1e-12
    assert 0 < result.max_outside_mass < 1


def test_kernel_tables_serve_every_call():
    model = model_from_text(PLANE.format(cutoff="cutoff probability 0.01"))
    spec = spec_from_text("region goal = x1 in [2, 3]\nrequire F[0,3] goal\nprobability >= 0.5\n", model)
    problem = Problem(model, spec)
    tables = problem.dim_tables
    assert [t.dim for t in tables] == [0]  # x1' reads x1, x2 and u: 3 x 3 x 5 keys
    assert tables[0].start.numel() == 3 * 3 * 5
    cand = np.zeros((spec.horizon, problem.n_cells, 2), dtype=int)
    cand[..., 1] = 3
    a = synthesize(model, spec, "local", candidates=cand, problem=problem)
    assert problem.dim_tables is tables and problem.cache.ids.numel() == 0
    # the same values with the kernels computed pair by pair, without tables
    problem.dim_tables = None
    b = synthesize(model, spec, "local", candidates=cand, problem=problem)
    np.testing.assert_allclose(a.v_init, b.v_init, rtol=0, atol=1e-15)


def test_transition_cache_is_reused_across_calls():
    model = model_from_text(PLANE.format(cutoff="cutoff probability 0.01"))
    spec = spec_from_text("region goal = x1 in [2, 3]\nrequire F[0,3] goal\nprobability >= 0.5\n", model)
    problem = Problem(model, spec)
    problem.dim_tables = None  # the per-pair cache serves local runs when there are no tables
    first = np.zeros((spec.horizon, problem.n_cells, 2), dtype=int)
    first[..., 1] = 1
    synthesize(model, spec, "local", candidates=first, problem=problem)
    assert problem.cache.ids.numel() == problem.n_cells * 2
    second = first + 1  # actions 1 and 2: action 1 is cached already, action 2 is new
    again = synthesize(model, spec, "local", candidates=second, problem=problem)
    assert problem.cache.ids.numel() == problem.n_cells * 3
    fresh = synthesize(model, spec, "local", candidates=second)
    np.testing.assert_array_equal(again.v_init, fresh.v_init)


def test_window_candidates_shift_inside_the_grid():
    from nnsynth_spec.engine import window_candidates

    counts = (5, 4)
    centre = np.ravel_multi_index(([0, 4, 2], [0, 3, 1]), counts)
    cand = window_candidates(counts, centre, 2)
    rows = [sorted(map(tuple, np.stack(np.unravel_index(c, counts), 1).tolist())) for c in cand]
    assert rows[0] == [(0, 0), (0, 1), (1, 0), (1, 1)]
    assert rows[1] == [(3, 2), (3, 3), (4, 2), (4, 3)]
    assert rows[2] == [(2, 1), (2, 2), (3, 1), (3, 2)]  # (I - 1) // 2 points below the centre
    assert sorted(window_candidates((10,), np.array([5]), 3)[0].tolist()) == [4, 5, 6]
    assert window_candidates(counts, centre, (5, 4)).shape == (3, 20)
