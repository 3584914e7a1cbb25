"""The cost J of Problem 1, measured on this machine (docs/objectives.md, "Cost").

    python benchmarks/cost.py robot       # robot2d with `cost u1^2`: cost-free, lexicographic, constrained, RL
    python benchmarks/cost.py unicycle    # the shipped unicycle: exhaustive and guided (update rl)

Each row: the controller's V_avg and J_avg (the abstraction's values, J of a cost-free controller by
policy evaluation), the sound bound V_lo avg, the Monte Carlo rate and mean cost (10 000 runs, seed
0), the synthesis seconds and their ratio to the cost-free exhaustive DP of the same grid, run in
the same process (the in-process baseline: absolute times here vary by 10-50 %).
"""

from __future__ import annotations

import platform
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from shipped import ROOT  # noqa: E402

# shipped puts this checkout's package first on sys.path, before nnsynth_spec loads
# isort: split
from nnsynth_spec import load_spec, model_from_text  # noqa: E402
from nnsynth_spec.bellman import CostRule, Problem  # noqa: E402
from nnsynth_spec.bound import interval_bound  # noqa: E402
from nnsynth_spec.constrained import Constrained  # noqa: E402
from nnsynth_spec.cost import average, cost_to_go  # noqa: E402
from nnsynth_spec.montecarlo import simulate  # noqa: E402
from nnsynth_spec.synthesis import best_of, synthesize  # noqa: E402

SAMPLES = 10_000


def _robot():
    text = (ROOT / "models/robot2d/robot2d.nnm").read_text()
    text = text.replace('  expert "expert.csv"', "").replace("guide {", "cost u1^2\n\nguide {")
    model = model_from_text(text, str(ROOT / "models/robot2d/robot2d-cost.nnm"))
    return model, load_spec(ROOT / "models/robot2d/reach-avoid.ltl", model)


def _unicycle():
    path = ROOT / "models/unicycle/unicycle.nnm"
    model = model_from_text(path.read_text(), str(path))
    return model, load_spec(ROOT / "models/unicycle/reach-avoid.ltl", model)


def _row(name: str, model, spec, problem: Problem, mode: str, baseline: float, **options) -> float:
    t0 = time.perf_counter()
    result = best_of(synthesize(model, spec, mode, problem=problem, **options))
    seconds = time.perf_counter() - t0
    ab = problem.abstraction
    j = result.j_avg if result.j_avg is not None else average(cost_to_go(ab, result.controller).values,
                                                              result.init_mask)
    v_lo, _ = interval_bound(ab, result.controller)
    enc = cost_to_go(ab, result.controller, "interval")
    mc = simulate(model, spec, ab.automaton, ab.product.layers, result.controller, result.init_mask,
                  samples=SAMPLES, seed=0, v_lo=v_lo, j_bounds=enc.bounds)
    assert mc.cost is not None
    extra = ""
    if result.cost_sweep is not None:
        extra = f" (w = {result.cost_sweep.weight:.4g}, {len(result.cost_sweep.probes)} probes)"
    ratio = seconds / baseline if baseline > 0 else 1.0
    print(f"| {name}{extra} | {result.v_avg:.4f} | {j:.3f} | {float(v_lo[result.init_mask].mean()):.4f} | "
          f"{mc.rate:.4f} | {mc.cost.mean:.3f} | {seconds:.1f} | {ratio:.1f}x |", flush=True)
    return seconds


def main(which: str) -> None:
    print(f"# {platform.machine()}, {torch.get_num_threads()} torch threads, torch {torch.__version__}")
    print("| controller | V_avg | J_avg | V_lo avg | Monte Carlo rate | MC mean cost | s | / cost-free DP |")
    print("|---|---|---|---|---|---|---|---|")
    model, spec = _robot() if which == "robot" else _unicycle()
    problem = Problem(model, spec)
    base = _row("exhaustive, cost-free (--cost off)", model, spec, problem, "exhaustive", 0.0)
    H = spec.horizon
    if which == "robot":
        for tol in (H * 1e-9, 1e-3, 1e-2):
            _row(f"exhaustive, lexicographic, tolerance {tol:g}", model, spec, problem, "exhaustive", base,
                 cost=CostRule(tol))
        _row(f"exhaustive, constrained, p = {spec.threshold.p:g}", model, spec, problem, "exhaustive", base,
             cost=Constrained(H * 1e-9))
        _row("guided, update rl, no expert, 3 rounds, tolerance 0.01", model, spec, problem, "guided", base,
             cost=CostRule(1e-2), update="rl", iterations=3)
    else:
        tol = float(model.cost_tolerance or H * 1e-9)
        _row(f"exhaustive, lexicographic, tolerance {tol:g}", model, spec, problem, "exhaustive", base,
             cost=CostRule(tol))
        _row(f"guided (the model's guide block: update rl), tolerance {tol:g}", model, spec, problem, "guided", base,
             cost=CostRule(tol))


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else "robot")
