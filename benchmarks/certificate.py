"""Certificates of the shipped benchmarks, measured on this machine: for the guided controller of the
default run (and the exhaustive one, for comparison) V_avg, Theorem 1's ς and its verdict, the sound
interval bound V_lo on the synthesis grid and on the default verification grid (--refine auto), the
Monte Carlo interval of the continuous closed loop, and the time of each part.

    python benchmarks/certificate.py             # robot2d and room5d
    python benchmarks/certificate.py traffic5d   # any of the benchmarks by name
"""

from __future__ import annotations

import platform
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from shipped import load  # noqa: E402
from nnsynth_spec.bound import Abstraction, interval_bound  # noqa: E402
from nnsynth_spec.certificate import certify  # noqa: E402
from nnsynth_spec.cli import auto_refine  # noqa: E402
from nnsynth_spec.synthesis import synthesize  # noqa: E402

def row(name: str, mode: str) -> str:
    model, spec = load(name)
    t0 = time.perf_counter()
    result = synthesize(model, spec, mode)
    synth_s = time.perf_counter() - t0
    best = getattr(result, "result", result)
    ab = Abstraction.build(model, spec)
    t0 = time.perf_counter()
    v_lo1, _ = interval_bound(model, spec, best.controller, 1, ab)
    one_s = time.perf_counter() - t0
    k = auto_refine(model)
    cert = certify(model, spec, result, refine=k, samples=10_000, seed=0)
    d = cert.data
    m, iv, mc = d["margin"], d["interval"], d["monte_carlo"]
    return (f"| {name} | {mode} | {synth_s:.2f} | {d['v_avg']:.4f} | {m['value']:.4g} ({'holds' if m['verdict'] else 'fails'}) | "
            f"{m['seconds'] * 1000:.1f} ms | {v_lo1[ab.init_mask].mean():.4f} ({one_s:.2f} s) | "
            f"{k} | {iv['v_lo_avg']:.4f} / {iv['v_lo_min']:.4f} ({'holds' if iv['verdict'] else 'fails'}) | "
            f"{iv['seconds']:.2f} | [{mc['ci_low']:.4f}, {mc['ci_high']:.4f}] | {mc['seconds']:.2f} | {d['verdict']} |")


if __name__ == "__main__":
    names = sys.argv[1:] or ["robot2d", "room5d"]
    print(f"# certificates on {platform.node()}: {platform.machine()}, {torch.get_num_threads()} torch threads, "
          f"torch {torch.__version__}\n")
    print("| benchmark | controller | synthesis s | V_avg | ς (verdict) | margin time | V_lo avg, K = 1 (time) | "
          "K | V_lo avg / min at K (verdict) | bound s | Monte Carlo 99% (10 000) | MC s | verdict |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for name in names:
        for mode in ("guided", "exhaustive"):
            print(row(name, mode), flush=True)
