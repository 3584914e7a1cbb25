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

from nnsynth_spec.abstraction import refined  # noqa: E402
from nnsynth_spec.bound import evaluate, interval_bound  # noqa: E402
from nnsynth_spec.engine import Problem  # noqa: E402
from nnsynth_spec.montecarlo import simulate  # noqa: E402
from nnsynth_spec.synthesis import synthesize  # noqa: E402

SAMPLES = 10_000


def one(name: str, objective: str, mode: str, K: int, save: str | None = None) -> dict:
    model, spec = refined(*load(name), K)
    t0 = time.perf_counter()
    problem = Problem(model, spec)
    build_s = time.perf_counter() - t0
    t0 = time.perf_counter()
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
            "peak_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}


def run_one(name: str, objective: str, mode: str, K: int, save: str | None = None) -> dict:
    cmd = [sys.executable, __file__, "one", name, objective, mode, str(K)] + ([save] if save else [])
    out = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


HEAD = ("| benchmark | K (cells) | mode | objective | V_avg | V_lo avg / min | Monte Carlo 99% (10 000) | verdict "
        "| synthesis s | bound s | peak MiB |\n|---|---|---|---|---|---|---|---|---|---|---|")


def line(r: dict) -> str:
    return (f"| {r['name']} | {r['K']} ({r['cells']}) | {r['mode']} | {r['objective']} | {r['v_avg']:.4f} | "
            f"{r['v_lo_avg']:.4f} / {r['v_lo_min']:.4f} | [{r['mc_low']:.4f}, {r['mc_high']:.4f}] | "
            f"{'certified' if r['certified'] else 'not certified'} (p = {r['p']:g}) | {r['synthesis_s']:.2f} | "
            f"{r['bound_s']:.2f} | {r['peak_mib']:.0f} |")


def shipped(names: list[str], modes=("exhaustive", "guided"), K: int = 1) -> None:
    print(HEAD)
    for name in names:
        # traffic5d: 10 000 inputs x 12 500 cells is too many pairs to search exhaustively here
        for mode in (("guided",) if name == "traffic5d" else modes):
            saved = {}
            for objective in ("centre", "robust"):
                path = f"/tmp/nnsynth-vlo-{name}-{mode}-{objective}.npy"
                r = run_one(name, objective, mode, K, path)
                saved[objective] = np.load(path)
                print(line(r), flush=True)
            gap = float((saved["robust"] - saved["centre"]).min())
            print(f"| {name} | {K} | {mode} | robust - centre V_lo, least over cells | {gap:+.2e} | | | | | | |", flush=True)


def adaptive_one(name: str, objective: str) -> dict:
    from nnsynth_spec.refinement import adaptive_refine

    model, spec = load(name)
    t0 = time.perf_counter()
    chosen = adaptive_refine(model, spec, mode="exhaustive", objective=objective)
    seconds = time.perf_counter() - t0
    v_lo = chosen.bound[0]
    ab = chosen.abstraction
    best = chosen.result
    mc = simulate(chosen.model, chosen.spec, ab.automaton, ab.product.layers, best.controller, ab.init_mask,
                  samples=SAMPLES, seed=0, v_lo=v_lo)
    mask = ab.init_mask
    return {"name": name, "objective": objective, "leaves": [r["leaves"] for r in chosen.tried],
            "v_lo_per_round": [r["v_lo"] for r in chosen.tried], "cells": int(ab.n_cells),
            "v_avg": float(best.v_init[mask].mean()), "v_lo_avg": float(v_lo[mask].mean()),
            "mc_low": mc.ci_low, "mc_high": mc.ci_high, "stopped_by": chosen.stopped_by, "seconds": seconds,
            "peak_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}


def adaptive(name: str) -> None:
    print("| benchmark | objective | leaves per round | V_lo avg per round | final V_avg | final V_lo avg | "
          "Monte Carlo 99% | stopped by | seconds | peak MiB |\n|---|---|---|---|---|---|---|---|---|---|")
    for objective in ("centre", "robust"):
        cmd = [sys.executable, __file__, "adaptive-one", name, objective]
        r = json.loads(subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, check=True).stdout.splitlines()[-1])
        print(f"| {name} | {objective} | {', '.join(map(str, r['leaves']))} | "
              f"{', '.join(f'{v:.4f}' for v in r['v_lo_per_round'])} | {r['v_avg']:.4f} | {r['v_lo_avg']:.4f} | "
              f"[{r['mc_low']:.4f}, {r['mc_high']:.4f}] | {r['stopped_by']} | {r['seconds']:.1f} | {r['peak_mib']:.0f} |",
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
    elif what == "adaptive":
        adaptive(rest[0] if rest else "double-integrator")
    else:
        sys.exit(f"objectives.py: shipped, levels or one, not {what!r}")
