"""The cost J of Problem 1 (docs/objectives.md, "Cost"): the cost-to-go against a brute force with
scipy's quadrature, the lexicographic DP against every policy of a tiny problem, the enclosure, the
contraction and gather paths, the constrained sweep, and the Monte Carlo accounting."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from scipy import integrate, stats

from nnsynth_spec import engine, model_from_text, spec_from_text
from nnsynth_spec.bellman import CostRule, Problem
from nnsynth_spec.constrained import sweep
from nnsynth_spec.cost import average, cost_to_go
from nnsynth_spec.engine import _Run, synthesize
from nnsynth_spec.montecarlo import MonteCarloInconsistent, rollout, simulate
from nnsynth_spec.product_abstraction import build_abstraction

# 4 cells of width 1 on [0, 4], the goal the last; three inputs; noise truncated at radius 1.5
TINY = """model tiny
state x in [0, 4] cells 4
input u in [-1, 1] points 3
dynamics {{ x' = x + {gain} * u }}
noise gaussian std {std}
cutoff radius 1.5
cost {cost}
"""
REACH = "region goal = x in [3, 4]\nhorizon {H}\ninit !goal\nrequire F[0,{H}] goal\nprobability >= {p}\n"


def _tiny(gain: float = 1.0, std: float = 0.6, cost: str = "u^2 + 0.1 * x", H: int = 3, p: float = 0.5):
    model = model_from_text(TINY.format(gain=gain, std=std, cost=cost))
    spec = spec_from_text(REACH.format(H=H, p=p), model)
    return model, spec, build_abstraction(model, spec)


def _kernel(model, centre: float, u: float) -> np.ndarray:
    """P(cell j | x = centre, u) by quadrature of the Gaussian over each cell whose interior meets the
    radius 1.5 around the mean (the truncation of docs/semantics.md: whole cells kept or dropped)."""
    mean, sd = float(model.dynamics_numpy()(np.array([[centre]]), np.array([[u]]))[0, 0]), model.std[0]
    r = min(1.5, 8.3 * sd)
    out = np.zeros(4)
    for j in range(4):
        if j < mean + r and j + 1 > mean - r:
            out[j] = integrate.quad(lambda y: stats.norm.pdf(y, mean, sd), j, j + 1, epsabs=1e-15, epsrel=1e-13)[0]
    return out


def _tables(model) -> tuple[np.ndarray, np.ndarray]:
    """P[q, a] (the kernel by quadrature) and c[q, a] (the cost at the centre) of the 3 cells outside the goal."""
    us = np.array([-1.0, 0.0, 1.0])
    c = model.cost_numpy()
    P = np.array([[_kernel(model, q + 0.5, u) for u in us] for q in range(3)])
    C = np.array([[float(c(np.array([[q + 0.5]]), np.array([[u]]))[0]) for u in us] for q in range(3)])
    return P, C


def _brute(model, policy: np.ndarray, H: int, tables=None) -> tuple[np.ndarray, np.ndarray]:
    """V_0 and J_0 per cell of a policy (H, 4) of input indices, by the recursion written out: the
    goal cell (3) accepts at once and costs nothing more; leaving the box or the truncated tail fails."""
    P, C = tables if tables is not None else _tables(model)
    V = np.array([0.0, 0.0, 0.0, 1.0])
    J = np.zeros(4)
    for t in range(H - 1, -1, -1):
        V_t, J_t = V.copy(), np.zeros(4)
        for q in range(3):
            a = policy[t, q]
            V_t[q] = P[q, a] @ V
            J_t[q] = C[q, a] + P[q, a] @ J
        V, J = V_t, J_t
    return V, J


def _policy(result) -> np.ndarray:
    return np.stack([np.asarray(c)[0] for c in result.controller])


def test_the_cost_to_go_is_the_brute_force_one():
    model, spec, ab = _tiny()
    rng = np.random.default_rng(3)
    for _ in range(5):
        policy = rng.integers(0, 3, size=(3, 4))
        controller = [policy[t][None, :] for t in range(3)]
        got = cost_to_go(ab, controller, "centre").j_init
        _, J = _brute(model, policy, 3)
        assert got[:3] == pytest.approx(J[:3], abs=1e-9)
        assert got[3] == 0.0  # x_0 in the goal: decided at once, nothing spent


def test_the_lexicographic_controller_is_the_least_cost_of_the_best_policies():
    # with tolerance 0: the best V in every cell, and of every policy that has it the least J
    model, spec, ab = _tiny(gain=0.5, std=0.25)
    result = synthesize(model, spec, "exhaustive", cost=CostRule(0.0))
    tables = _tables(model)
    best_v = np.zeros(4)
    runs = []
    for choice in itertools.product(range(3), repeat=9):  # every Markov policy of the 3 cells over 3 steps
        pol = np.zeros((3, 4), dtype=int)
        pol[:, :3] = np.reshape(choice, (3, 3))
        V, J = _brute(model, pol, 3, tables)
        runs.append((V, J))
        best_v = np.maximum(best_v, V)
    optimal = [J for V, J in runs if np.all(V[:3] >= best_v[:3] - 1e-12)]
    least_j = min(J[:3].mean() for J in optimal)
    assert result.v_init[:3] == pytest.approx(best_v[:3], abs=1e-9)
    assert result.j_avg == pytest.approx(least_j, abs=1e-9)
    assert any(np.all(np.abs(J[:3] - result.j_init[:3]) <= 1e-9) for J in optimal)


def test_a_tolerance_trades_at_most_itself_of_v_for_less_cost():
    model, spec, ab = _tiny(gain=0.5, std=0.25, H=4)
    free = synthesize(model, spec, "exhaustive")
    j_free = cost_to_go(ab, free.controller, "centre").j_init
    strict = synthesize(model, spec, "exhaustive", cost=CostRule(4 * 1e-12))
    assert np.all(strict.v_init >= free.v_init - 4e-12)
    assert np.all(strict.j_init <= j_free + 1e-9)
    for tol in (0.01, 0.1, 0.3):
        lex = synthesize(model, spec, "exhaustive", cost=CostRule(tol))
        assert np.all(lex.v_init >= free.v_init - tol - 1e-12)
        assert lex.j_avg <= strict.j_avg + 1e-12


def test_the_enclosure_holds_the_centre_cost_and_the_simulated_one():
    model, spec, ab = _tiny(std=0.4, cost="u^2 + 0.5 * x^2")
    result = synthesize(model, spec, "exhaustive", cost=CostRule(0.01))
    enc = cost_to_go(ab, result.controller, "interval")
    centre = cost_to_go(ab, result.controller, "centre")
    assert np.all(enc.j_lo <= centre.j_init + 1e-12) and np.all(centre.j_init <= enc.j_hi + 1e-12)
    assert np.all(enc.j_lo[:3] < enc.j_hi[:3]) and enc.j_hi[3] == 0.0  # the cost reads x; the goal costs nothing
    # from every point of a cell the expected cost lies in the cell's enclosure: many starts at its edges
    for q in range(3):
        for x0 in (q + 1e-9, q + 0.5, q + 1 - 1e-9):
            ro = rollout(model, spec, ab.automaton, ab.product.layers, result.controller, None, samples=20000,
                         rng=np.random.default_rng(q), x0=np.full((20000, 1), x0))
            assert ro.costs is not None
            mean, half = ro.costs.mean(), 5 * ro.costs.std() / math.sqrt(20000)
            assert enc.j_lo[q] - half <= mean <= enc.j_hi[q] + half


def test_monte_carlo_pays_until_the_spec_is_decided():
    # one cell a step to the right, almost no noise, cost 1 a step: from cell 0 the goal (cell 2 on)
    # is reached at t = 2, so 2 steps are paid; from cell 1 one step
    model = model_from_text("model walk\nstate x in [0, 4] cells 4\ninput u in [0, 1] points 2\n"
                            "dynamics { x' = x + u }\nnoise gaussian std 1e-6\ncost 1 + 0 * u\n")
    spec = spec_from_text("region goal = x in [2, 4]\nhorizon 3\ninit !goal\nrequire F[0,3] goal\n"
                          "probability >= 0.5\n", model)
    ab = build_abstraction(model, spec)
    result = synthesize(model, spec, "exhaustive", cost=CostRule(0.0))
    for q, paid in ((0, 2.0), (1, 1.0)):
        ro = rollout(model, spec, ab.automaton, ab.product.layers, result.controller, None, samples=200,
                     rng=np.random.default_rng(0), x0=np.full((200, 1), q + 0.5))
        assert ro.costs is not None and np.all(ro.costs == paid) and np.all(ro.satisfied(ab.automaton))
    assert result.j_init[:2] == pytest.approx([2.0, 1.0], abs=1e-9)
    # from uniform starts in init the estimate and its interval, inside the enclosure
    enc = cost_to_go(ab, result.controller, "interval")
    mc = simulate(model, spec, ab.automaton, ab.product.layers, result.controller, ab.init_mask, samples=400,
                  seed=1, j_bounds=(enc.j_lo, enc.j_hi))
    assert mc.cost is not None and mc.cost.ci_low <= mc.cost.mean <= mc.cost.ci_high
    assert 1.0 <= mc.cost.mean <= 2.0 and mc.cost.j_lo_sample_mean <= mc.cost.mean <= mc.cost.j_hi_sample_mean
    with pytest.raises(MonteCarloInconsistent, match="outside the sound enclosure"):
        simulate(model, spec, ab.automaton, ab.product.layers, result.controller, ab.init_mask, samples=400,
                 seed=1, j_bounds=(enc.j_lo + 5, enc.j_hi + 5))


# a 12 x 12 plane with a wall: the small reach-avoid problem of these tests (and test_guide's RL test)
PLANE = """model plane
state x1 in [0, 6] cells 12
state x2 in [0, 6] cells 12
input u1 in [-1, 1] points 5
input u2 in [-1, 1] points 5
dynamics { x1' = x1 + u1
  x2' = x2 + u2 }
noise gaussian std 0.3
"""
PLANE_SPEC = ("region goal = x1 in [4, 5] & x2 in [4, 5]\nregion obst = x1 in [2, 3] & x2 in [0, 3]\n"
              "horizon 6\ninit !goal & !obst\nrequire !obst U[0,6] goal\nprobability >= {p}\n")


def _plane(cost: str = "u1^2 + 0.2 * u2^2"):
    model = model_from_text(PLANE + f"cost {cost}\n")
    return model, spec_from_text(PLANE_SPEC.format(p=0.6), model)


@pytest.mark.parametrize("weight", [0.0, 0.05])
def test_the_contraction_and_the_gather_paths_choose_alike(monkeypatch, weight):
    model, spec = _plane()
    rule = CostRule(0.01 if weight == 0 else 0.0, weight)
    contracted = synthesize(model, spec, "exhaustive", cost=rule)
    assert contracted.kernel_path == "contraction"
    monkeypatch.setattr(_Run, "_contraction_chunk", lambda self: 2)  # several chunks of the first input
    chunked = synthesize(model, spec, "exhaustive", cost=rule)
    monkeypatch.setattr(_Run, "_contraction_fits", lambda self: False)
    monkeypatch.setattr(engine, "COST_TABLE_BYTES", 0)  # and the costs evaluated pair by pair, not tabled
    gathered = synthesize(model, spec, "exhaustive", cost=rule)
    assert gathered.kernel_path == "gather"
    for other in (chunked, gathered):
        assert other.v_init == pytest.approx(contracted.v_init, abs=1e-12)
        assert other.j_init == pytest.approx(contracted.j_init, abs=1e-9)


def test_the_local_dp_weighs_the_cost_over_its_candidates():
    model, spec = _plane()
    problem = Problem(model, spec)
    everything = np.broadcast_to(np.arange(25), (6, problem.n_cells, 25))
    local = synthesize(model, spec, "local", candidates=everything, problem=problem, cost=CostRule(0.01))
    exhaustive = synthesize(model, spec, "exhaustive", problem=problem, cost=CostRule(0.01))
    assert local.v_init == pytest.approx(exhaustive.v_init, abs=1e-12)
    assert local.j_avg == pytest.approx(exhaustive.j_avg, abs=1e-9)


def test_the_constrained_sweep_meets_p_with_the_least_cost_it_found():
    model, spec = _plane()
    problem = Problem(model, spec)
    lex = synthesize(model, spec, "exhaustive", problem=problem, cost=CostRule(1e-9))
    p = lex.v_avg - 0.1
    found = sweep(lambda rule: synthesize(model, spec, "exhaustive", problem=problem, cost=rule), p, 1e-9)
    assert found.met and found.weight > 0
    assert found.result.v_avg >= p and found.result.j_avg < lex.j_avg
    meeting = [x for x in found.probes if x.meets]
    assert min(x.j_avg for x in meeting) == found.result.j_avg
    assert any(not x.meets for x in found.probes)  # the bisection bracketed the constraint
    # a threshold no controller meets: the lexicographic controller, the most V there is
    hopeless = sweep(lambda rule: synthesize(model, spec, "exhaustive", problem=problem, cost=rule), 0.999999, 1e-9)
    assert not hopeless.met and hopeless.weight == 0.0 and len(hopeless.probes) == 1
    assert hopeless.result.v_avg == lex.v_avg


def test_averages_follow_v_avg():
    assert average(np.array([1.0, 2.0, 9.0]), np.array([True, True, False])) == 1.5
    assert math.isclose(average(np.array([1.0, 3.0]), np.array([True, True]), np.array([3.0, 1.0])), 1.5)


PLANE_COST = PLANE + "cost u1^2 + 0.2 * u2^2 tolerance 0.01\n"


def _run(tmp_path, *extra: str, p: float = 0.6) -> tuple[int, dict, str]:
    import io
    import json

    from nnsynth_spec.cli import main

    mp, sp = tmp_path / "plane.nnm", tmp_path / "reach.ltl"
    mp.write_text(PLANE_COST)
    sp.write_text(PLANE_SPEC.format(p=p))
    out, err = io.StringIO(), io.StringIO()
    code = main([str(mp), str(sp), "--exhaustive", "-r", "1", "--mc", "2000", "--json", "-o", str(tmp_path / "out"),
                 "--no-report", *extra], out=out, err=err)
    return code, json.loads(out.getvalue()), err.getvalue()


def test_the_run_certifies_the_cost_and_verify_re_derives_it(tmp_path):
    import json

    from nnsynth_spec.verify import verify

    code, s, _ = _run(tmp_path, "--cost", "constrained", p=0.5)
    c = s["expected_cost"]
    assert c["method"] == "constrained" and c["tolerance"] == 0.01 and c["weight"] > 0 and c["probes"]
    assert c["j_lo_avg"] <= c["j_avg"] <= c["j_hi_avg"] and c["consistent"]
    assert s["v_avg"] >= 0.5 and s["cost_sweep"]["met"]
    path = tmp_path / "out" / "certificate.json"
    assert verify(path).ok
    data = json.loads(path.read_text())
    for key, value in (("j_avg", c["j_avg"] * 0.9), ("mc_mean", c["mc_mean"] + 0.1), ("weight", c["weight"] * 2)):
        edited = json.loads(path.read_text())
        edited["expected_cost"][key] = value
        path.write_text(json.dumps(edited))
        failed = [x.name for x in verify(path).failures]
        assert failed and set(failed) <= {"expected_cost", "cost sweep"}, (key, failed)
    path.write_text(json.dumps(data))
    assert verify(path).ok


def test_the_default_is_lexicographic_with_the_models_tolerance_and_off_reports_j(tmp_path):
    _, lex, _ = _run(tmp_path)
    assert lex["expected_cost"]["method"] == "lexicographic" and lex["expected_cost"]["tolerance"] == 0.01
    _, off, _ = _run(tmp_path, "--cost", "off")
    assert off["expected_cost"]["method"] == "off" and off["expected_cost"]["tolerance"] is None
    assert off["v_avg"] >= lex["v_avg"] and off["v_avg"] - lex["v_avg"] <= 0.01 + 1e-12
    assert lex["expected_cost"]["j_avg"] < off["expected_cost"]["j_avg"]
    _, tight, _ = _run(tmp_path, "--cost-tolerance", "0")
    assert tight["expected_cost"]["tolerance"] == 0.0


@pytest.mark.parametrize("extra, says", [
    (("--objective", "robust"), "centre objective"),
    (("--workers", "2"), "cluster"),
])
def test_what_the_cost_cannot_run_with_is_a_usage_error(tmp_path, extra, says):
    code, s, _ = _run(tmp_path, *extra)
    assert code == 2 and s["code"] == "E011" and says in s["message"]


def test_a_cost_option_without_a_cost_is_a_usage_error(tmp_path):
    import io
    import json

    from nnsynth_spec.cli import main

    mp, sp = tmp_path / "plane.nnm", tmp_path / "reach.ltl"
    mp.write_text(PLANE_COST.replace("cost u1^2 + 0.2 * u2^2 tolerance 0.01\n", ""))
    sp.write_text(PLANE_SPEC.format(p=0.5))
    out = io.StringIO()
    code = main([str(mp), str(sp), "--cost", "constrained", "--json"], out=out, err=io.StringIO())
    d = json.loads(out.getvalue())
    assert code == 2 and d["code"] == "E011" and "declares no cost" in d["message"]


def test_the_tolerance_is_a_number_of_the_model_language():
    from nnsynth_spec.diagnostics import Diagnostic
    from nnsynth_spec.model import format_model

    model = model_from_text(PLANE_COST.replace("tolerance 0.01", "tolerance 1 / 50"))
    assert model.cost_tolerance == 0.02
    assert "cost u1^2 + 0.2 * u2^2 tolerance 0.02" in format_model(model)
    assert model_from_text(format_model(model)).cost_tolerance == 0.02
    with pytest.raises(Diagnostic) as info:
        model_from_text(PLANE_COST.replace("tolerance 0.01", "tolerance 1.5"))
    assert info.value.code == "E238" and info.value.line == 9
