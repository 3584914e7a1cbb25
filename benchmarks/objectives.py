"""The two objectives against each other, measured on this machine (docs/objectives.md).

For each configuration, in its own process (so that the peak memory is its own): the controller
synthesised with the centre objective (V, the paper's method) or the robust one (V_lo), exhaustively or
NN-guided, on the model's grid refined K times per dimension; then V_avg (the abstraction's value of
that controller), the sound bound V_lo avg / min, the Monte Carlo 99% interval of the continuous
closed loop (10 000 runs), the verdict of the bound, the seconds of the synthesis and of the bound, and
the peak resident memory.

    python benchmarks/objectives.py shipped                  # robot2d, room5d (K = 1), both objectives and modes
    python benchmarks/objectives.py shipped traffic5d        # one benchmark by name
    python benchmarks/objectives.py levels double-integrator # K = 1, 2, 4, 8, both objectives, exhaustive
    python benchmarks/objectives.py adaptive double-integrator  # --refine adaptive, both objectives
    python benchmarks/objectives.py one NAME OBJECTIVE MODE K   # one row, as JSON
    python benchmarks/objectives.py pruning traffic5d        # how tight the pruning's bound is there

MODE ``sample`` (traffic5d's robust row): the guided centre controller, then the robust DP with the
I x I window around its action in a random SAMPLE_SHARE of the cells (seed 0, the same cells at every
step) and its action alone elsewhere. Searching every cell's windows robustly is out of reach on this
machine for traffic5d (docs/objectives.md, "traffic5d"); the sample keeps the baseline's actions, so
its V_lo is at least the centre controller's in every cell.
"""

from __future__ import annotations

import json
import platform
import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from shipped import ROOT, load  # noqa: E402

# shipped puts this checkout's package first on sys.path, before nnsynth_spec loads
# isort: split
from nnsynth_spec.abstraction import refined  # noqa: E402
from nnsynth_spec.bound import evaluate, interval_bound  # noqa: E402
from nnsynth_spec.engine import Problem  # noqa: E402
from nnsynth_spec.montecarlo import simulate  # noqa: E402
from nnsynth_spec.synthesis import synthesize  # noqa: E402

SAMPLES = 10_000
SAMPLE_SHARE = 0.05  # mode "sample": the share of cells searched robustly
SAMPLE_SEED = 0


def sampled_robust(model, spec, problem: Problem):
    """Mode ``sample``: the guided centre controller, re-optimised robustly in a random share of cells."""
    from nnsynth_spec.guide import DEFAULTS, _rows_as_candidates, _windows_around

    baseline = synthesize(model, spec, "guided", problem=problem).result.controller
    rows = _rows_as_candidates(baseline, problem)  # (H, cells, widest)
    windows = _windows_around(baseline, problem,
                              int(model.guide_settings.get("local_actions", DEFAULTS["local_actions"])))
    picked = np.random.default_rng(SAMPLE_SEED).random(problem.n_cells) < SAMPLE_SHARE
    # elsewhere the baseline's actions alone, repeated to the same width (a repeat is evaluated once)
    reps = -(-windows.shape[2] // rows.shape[2])
    fill = np.tile(rows, (1, 1, reps))[:, :, :windows.shape[2]]
    cand = np.concatenate([np.where(picked[None, :, None], windows, fill), rows], axis=2)
    result = synthesize(model, spec, "local", candidates=cand, preferred=rows.transpose(0, 2, 1), problem=problem,
                        objective="robust")
    result.sample = {"share": SAMPLE_SHARE, "cells": int(picked.sum()), "seed": SAMPLE_SEED}
    return result


def one(name: str, objective: str, mode: str, K: int, save: str | None = None) -> dict:
    model, spec = refined(*load(name), K)
    t0 = time.perf_counter()
    problem = Problem(model, spec)
    build_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    if mode == "sample":
        assert objective == "robust", "mode sample is the robust objective's"
        result = sampled_robust(model, spec, problem)
    else:
        result = synthesize(model, spec, mode, problem=problem, objective=objective)
    synth_s = time.perf_counter() - t0
    best = getattr(result, "result", result)
    ab = problem.abstraction
    del problem
    t0 = time.perf_counter()
    v_lo, plain = interval_bound(ab, best.controller)
    bound_s = time.perf_counter() - t0
    v = best.v_init if objective == "centre" else evaluate(ab, best.controller, "centre").v_init
    mask = ab.init_mask
    t0 = time.perf_counter()
    mc = simulate(model, spec, ab.automaton, ab.product.layers, best.controller, mask, samples=SAMPLES, seed=0,
                  v_lo=v_lo)
    mc_s = time.perf_counter() - t0
    p = spec.threshold.p
    measured = float(v_lo[mask].min() if spec.threshold.everywhere else v_lo[mask].mean())
    if save:
        np.save(save, v_lo)
    return {"name": name, "objective": objective, "mode": mode, "K": K, "cells": int(model.n_cells),
            "v_avg": float(v[mask].mean()), "v_lo_avg": float(v_lo[mask].mean()), "v_lo_min": float(v_lo[mask].min()),
            "mc_low": mc.ci_low, "mc_high": mc.ci_high, "certified": bool(measured >= p), "p": p,
            "build_s": build_s, "synthesis_s": synth_s, "bound_s": bound_s, "mc_s": mc_s,
            "peak_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
            "sample": getattr(best, "sample", None)}


def run_one(name: str, objective: str, mode: str, K: int, save: str | None = None) -> dict:
    cmd = [sys.executable, __file__, "one", name, objective, mode, str(K)] + ([save] if save else [])
    out = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


HEAD = ("| benchmark | K (cells) | mode | objective | V_avg | V_lo avg / min | Monte Carlo 99% (10 000) | verdict "
        "| synthesis s | bound s | peak MiB |\n|---|---|---|---|---|---|---|---|---|---|---|")


def line(r: dict) -> str:
    mode = r["mode"]
    if r.get("sample"):
        mode = f"guided, robust in {r['sample']['share']:.0%} of cells ({r['sample']['cells']})"
    return (f"| {r['name']} | {r['K']} ({r['cells']}) | {mode} | {r['objective']} | {r['v_avg']:.4f} | "
            f"{r['v_lo_avg']:.4f} / {r['v_lo_min']:.4f} | [{r['mc_low']:.4f}, {r['mc_high']:.4f}] | "
            f"{'certified' if r['certified'] else 'not certified'} (p = {r['p']:g}) | {r['synthesis_s']:.2f} | "
            f"{r['bound_s']:.2f} | {r['peak_mib']:.0f} |")


def shipped(names: list[str], modes=("exhaustive", "guided"), K: int = 1) -> None:
    print(HEAD)
    for name in names:
        # traffic5d: 10 000 inputs x 12 500 cells is too many pairs to search exhaustively here, and
        # every cell's windows too many to search robustly: the robust row is mode "sample"
        for mode in (("guided",) if name == "traffic5d" else modes):
            saved = {}
            for objective in ("centre", "robust"):
                path = f"/tmp/nnsynth-vlo-{name}-{mode}-{objective}.npy"
                how = "sample" if name == "traffic5d" and objective == "robust" else mode
                r = run_one(name, objective, how, K, path)
                saved[objective] = np.load(path)
                print(line(r), flush=True)
            gap = float((saved["robust"] - saved["centre"]).min())
            print(f"| {name} | {K} | {mode} | robust - centre V_lo, least over cells | {gap:+.2e} | | | | | | |",
                  flush=True)


def adaptive_one(name: str, objective: str) -> dict:
    from nnsynth_spec.refinement import adaptive_refine

    model, spec = load(name)
    t0 = time.perf_counter()
    chosen = adaptive_refine(model, spec, mode="exhaustive", objective=objective)
    seconds = time.perf_counter() - t0
    v_lo = chosen.bound.v_lo
    ab = chosen.abstraction
    best = chosen.result
    mc = simulate(chosen.model, chosen.spec, ab.automaton, ab.product.layers, best.controller, ab.init_mask,
                  samples=SAMPLES, seed=0, v_lo=v_lo)
    mask = ab.init_mask
    return {"name": name, "objective": objective, "leaves": [r.leaves for r in chosen.tried],
            "v_lo_per_round": [r.v_lo for r in chosen.tried], "cells": int(ab.n_cells),
            "v_avg": float(best.v_init[mask].mean()), "v_lo_avg": float(v_lo[mask].mean()),
            "mc_low": mc.ci_low, "mc_high": mc.ci_high, "stopped_by": chosen.stopped_by, "seconds": seconds,
            "peak_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}


def adaptive(name: str) -> None:
    print("| benchmark | objective | leaves per round | V_lo avg per round | final V_avg | final V_lo avg | "
          "Monte Carlo 99% | stopped by | seconds | peak MiB |\n|---|---|---|---|---|---|---|---|---|---|")
    for objective in ("centre", "robust"):
        cmd = [sys.executable, __file__, "adaptive-one", name, objective]
        r = json.loads(subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT,
                                      check=True).stdout.splitlines()[-1])
        print(f"| {name} | {objective} | {', '.join(map(str, r['leaves']))} | "
              f"{', '.join(f'{v:.4f}' for v in r['v_lo_per_round'])} | {r['v_avg']:.4f} | {r['v_lo_avg']:.4f} | "
              f"[{r['mc_low']:.4f}, {r['mc_high']:.4f}] | {r['stopped_by']} | "
              f"{r['seconds']:.1f} | {r['peak_mib']:.0f} |",
              flush=True)


def pruning(name: str, steps=(3, 5), cells: int = 150) -> None:
    """How tight the pruning's upper bound is where it matters: for a random sample of cells, every
    candidate of the I x I window around the guided centre controller's action at step t, against
    the landing values V_lo of that controller: the exact pessimistic value E(a), the centre bound
    C(a) the engine prunes with, and the least over the 2^n corners of the image box of the
    expectation under the Gaussian at that corner (also a feasible distribution, so also a bound).
    A candidate needs an exact evaluation iff its bound exceeds its cell's best E."""
    import itertools

    from nnsynth_spec.bellman import IntervalStage, _outer, evaluate_policy, interval_pairs, successor_cells
    from nnsynth_spec.engine import window_candidates
    from nnsynth_spec.guide import DEFAULTS
    from nnsynth_spec.kernel import window_probabilities

    model, spec = load(name)
    p = Problem(model, spec)
    t0 = time.perf_counter()
    ctrl = synthesize(model, spec, "guided", iterations=1, problem=p).result.controller
    vals, _ = evaluate_policy(p, ctrl, operator="interval")
    print(f"guided centre controller (1 round) and its V_lo: {time.perf_counter() - t0:.1f} s\n")
    I = int(model.guide_settings.get("local_actions", DEFAULTS["local_actions"]))
    counts = [int(c) for c in p.window.counts]
    print("| t | cells | candidates | mean C - E | mean corners - E | mean spread of E in a cell | "
          "exact evaluations needed, bound C | bound min(C, corners) |\n|---|---|---|---|---|---|---|---|")
    for t in steps:
        W = torch.as_tensor(vals[t + 1][:1])
        sample = np.random.default_rng(t).choice(p.n_cells, cells, replace=False)
        cand = window_candidates(p.input_counts, ctrl[t][0][sample], I)
        K = cand.shape[1]
        pc, pa = torch.as_tensor(np.repeat(sample, K)), torch.as_tensor(cand.reshape(-1))
        E = torch.cat([IntervalStage(p, W, "interval").values(p, pc[i:i + 2000], interval_pairs(p, pc[i:i + 2000],
                       pa[i:i + 2000]))[0] for i in range(0, pc.numel(), 2000)]).numpy().reshape(-1, K)

        def expect(mean: torch.Tensor) -> np.ndarray:
            k = window_probabilities(mean, p.window, range(len(counts)))
            flat, ok = successor_cells(k.start, [x.shape[1] for x in k.prob], counts)
            return ((_outer(k.prob, mean.shape[0], flat.device) * ok) * W[0][flat]).sum(1).numpy().reshape(-1, K)

        C = np.concatenate([expect(p.means(pc[i:i + 2000], pa[i:i + 2000])).reshape(-1) for i in
                            range(0, pc.numel(), 2000)]).reshape(-1, K)
        lo, hi = p.images.enclose(pc.numpy(), pa.numpy())
        U = C.copy()
        for corner in itertools.product((False, True), repeat=len(counts)):
            U = np.minimum(U, expect(torch.as_tensor(np.where(np.array(corner)[None, :], hi, lo))))
        assert (C >= E - 1e-12).all() and (U >= E - 1e-12).all(), "a bound below the exact value"
        best = E.max(axis=1, keepdims=True)
        print(f"| {t} | {cells} | {K} | {(C - E).mean():.4f} | {(U - E).mean():.4f} | "
              f"{(E.max(1) - E.min(1)).mean():.4f} | {(C > best).sum(1).mean():.1f} | {(U > best).sum(1).mean():.1f} |",
              flush=True)


def levels(name: str, ks=(1, 2, 4, 8)) -> None:
    print(HEAD)
    for K in ks:
        for objective in ("centre", "robust"):
            print(line(run_one(name, objective, "exhaustive", K)), flush=True)


if __name__ == "__main__":
    what, rest = (sys.argv[1], sys.argv[2:]) if len(sys.argv) > 1 else ("shipped", [])
    if what == "one":
        name, objective, mode, K = rest[:4]
        print(json.dumps(one(name, objective, mode, int(K), rest[4] if len(rest) > 4 else None)))
        sys.exit(0)
    if what == "adaptive-one":
        print(json.dumps(adaptive_one(rest[0], rest[1])))
        sys.exit(0)
    print(f"# {what} on {platform.node()}: {platform.machine()}, {torch.get_num_threads()} torch threads, "
          f"torch {torch.__version__}\n")
    if what == "shipped":
        shipped(rest or ["robot2d", "room5d"])
    elif what == "levels":
        levels(rest[0] if rest else "double-integrator")
    elif what == "pruning":
        pruning(rest[0] if rest else "traffic5d")
    elif what == "adaptive":
        adaptive(rest[0] if rest else "double-integrator")
    else:
        sys.exit(f"objectives.py: shipped, levels, adaptive, pruning or one, not {what!r}")
