"""Engine benchmark: exhaustive against local synthesis on the paper's three benchmarks.

For each benchmark: |X|, |U|, actions searched per cell, wall time and peak memory (RSS) of the
exhaustive run and of a local run whose candidate set is the I x I window around the exhaustive
optimum (the paper's Project-by-Synth window, here fed by the optimum instead of a network), V_avg
of both, and the speed-up. Every figure is measured in this run, each configuration in a fresh
process so that peak memory is its own.

    python benchmarks/engine.py                 # all three (traffic exhaustive takes minutes)
    python benchmarks/engine.py robot2d room5d  # a subset
"""

from __future__ import annotations

import json
import platform
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parent.parent
BENCHMARKS = {  # name: (model, spec, I)
    "robot2d": ("models/robot2d/robot2d.nnm", "models/robot2d/reach-avoid.ltl", 10),
    "room5d": ("models/room5d/room5d.nnm", "models/room5d/safety.ltl", 7),
    "traffic5d": ("models/traffic5d/traffic5d.nnm", "models/traffic5d/safety.ltl", 10),
}


def one(name: str, mode: str, controller_file: str) -> dict:
    """Run one configuration in this process and return its figures."""
    from nnsynth_spec import load_model, load_spec
    from nnsynth_spec.engine import Problem, synthesize, window_candidates

    model_path, spec_path, I = BENCHMARKS[name]
    model = load_model(ROOT / model_path)
    spec = load_spec(ROOT / spec_path, model)
    t0 = time.perf_counter()
    problem = Problem(model, spec)
    build = time.perf_counter() - t0
    if mode == "exhaustive":
        result = synthesize(model, spec, "exhaustive", problem=problem)
        # the optimum's actions of the (single) live state per layer feed the local run
        centre = np.stack([c[0] for c in result.controller])
        np.save(controller_file, centre)
    else:
        centre = np.load(controller_file)
        cand = window_candidates(model.input_counts, centre, I)
        result = synthesize(model, spec, "local", candidates=cand, problem=problem)
    return {"name": name, "mode": mode, "cells": result.cells, "actions": result.actions,
            "per_cell": result.actions_per_cell, "seconds": result.seconds, "build": build,
            "v_avg": result.v_avg, "dropped": result.max_dropped_mass,
            "peak_rss": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024}


def main(names: list[str]) -> None:
    print(f"# engine benchmark on {platform.node()}: {platform.processor() or platform.machine()}, "
          f"{torch.get_num_threads()} torch threads, torch {torch.__version__}, float64, CPU")
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for name in names:
            figures = {}
            for mode in ("exhaustive", "local"):
                out = subprocess.run([sys.executable, __file__, "--one", name, mode, f"{tmp}/{name}.npy"],
                                     capture_output=True, text=True, check=True)
                figures[mode] = json.loads(out.stdout.strip().splitlines()[-1])
            rows.append(figures)
            ex, lo = figures["exhaustive"], figures["local"]
            print(f"# {name}: done (exhaustive {ex['seconds']:.2f} s, local {lo['seconds']:.2f} s)", flush=True)
    head = ("| benchmark | cells | inputs | actions/cell (local) | exhaustive s | exhaustive peak | "
            "V_avg exhaustive | local s | local peak | V_avg local | speed-up |")
    print()
    print(head)
    print("|" + "---|" * 11)
    for f in rows:
        ex, lo = f["exhaustive"], f["local"]
        print(f"| {ex['name']} | {ex['cells']} | {ex['actions']} | {lo['per_cell']} | {ex['seconds']:.2f} | "
              f"{ex['peak_rss'] / 2**30:.2f} GiB | {ex['v_avg']:.4f} | {lo['seconds']:.2f} | "
              f"{lo['peak_rss'] / 2**30:.2f} GiB | {lo['v_avg']:.4f} | {ex['seconds'] / lo['seconds']:.1f}x |")
    print()
    print("Times are the synthesis wall time (kernels + DP), without parsing and the problem build "
          "(labels, automaton, product, kernel tables: "
          + ", ".join(f"{f['exhaustive']['name']} {f['exhaustive']['build']:.2f} s" for f in rows) + ").")


if __name__ == "__main__":
    if len(sys.argv) > 1 and sys.argv[1] == "--one":
        print(json.dumps(one(sys.argv[2], sys.argv[3], sys.argv[4])))
    else:
        main(sys.argv[1:] or list(BENCHMARKS))
