"""The synthesis, the interval bound and the Monte Carlo run on the CPU and on a GPU, side by side
(issue 18, point 4): per benchmark each one's seconds and figures on each device, and the largest
difference of the DP's values between the first two devices.

    python benchmarks/gpu.py                       # robot2d, room5d, traffic5d on cpu and cuda
    python benchmarks/gpu.py --devices cpu         # the CPU rows only (what runs where no GPU is)
    python benchmarks/gpu.py robot2d --workers 2   # also sharded over 2 Ray workers, one GPU each

One short script, ready for a machine with a GPU: where torch sees none, the cuda rows say so and
the script still prints the CPU rows. Each figure is measured in this run; the first run on a device
includes its start-up (CUDA context, kernels), so the synthesis runs twice and the second is
reported. traffic5d's interval bound takes about two minutes on this project's 2-core CPU machine:
``--no-bound`` leaves the bound out.
"""

from __future__ import annotations

import argparse
import platform
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from shipped import load  # noqa: E402

# shipped puts this checkout's package first on sys.path, before nnsynth_spec loads
# isort: split
from nnsynth_spec.bound import interval_bound  # noqa: E402
from nnsynth_spec.engine import Problem, synthesize  # noqa: E402
from nnsynth_spec.montecarlo import simulate  # noqa: E402

NAMES = ["robot2d", "room5d", "traffic5d"]
SAMPLES = 10_000


def sync(device: str) -> None:
    if device.startswith("cuda"):
        torch.cuda.synchronize()


def run(name: str, device: str, bound: bool, cluster=None) -> dict:
    """Seconds and figures of the exhaustive DP (its second run), the bound and the Monte Carlo run."""
    model, spec = load(name)
    out: dict = {}
    for _ in range(2):
        t0 = time.perf_counter()
        problem = Problem(model, spec, device)
        result = synthesize(model, spec, "exhaustive", problem=problem, cluster=cluster)
        sync(device)
        out["dp_s"] = time.perf_counter() - t0
    out.update(v_avg=result.v_avg, values=list(result.values), path=result.kernel_path)
    ab = problem.abstraction
    v_lo = None
    if bound:
        t0 = time.perf_counter()
        v_lo, _ = interval_bound(ab, result.controller, device=device, cluster=cluster)
        sync(device)
        out["bound_s"], out["v_lo_avg"] = time.perf_counter() - t0, float(v_lo[ab.init_mask].mean())
    t0 = time.perf_counter()
    mc = simulate(model, spec, ab.automaton, ab.product.layers, result.controller, ab.init_mask, samples=SAMPLES,
                  seed=0, v_lo=v_lo, gp=ab.gp, device=device, cluster=cluster)
    out["mc_s"], out["mc"] = time.perf_counter() - t0, mc.successes
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("names", nargs="*", default=NAMES)
    ap.add_argument("--devices", default="cpu,cuda", help="comma-separated torch devices (default cpu,cuda)")
    ap.add_argument("--workers", type=int, default=0, help="also run sharded over a local Ray cluster of this "
                    "many workers, one GPU each on cuda (default 0: not)")
    ap.add_argument("--no-bound", action="store_true", help="leave the interval bound out")
    args = ap.parse_args()
    devices = [d for d in args.devices.split(",") if d]
    gpu = torch.cuda.get_device_name(0) if torch.cuda.is_available() else "none"
    print(f"# gpu: {platform.machine()}, {torch.get_num_threads()} CPU threads, GPU {gpu}, torch {torch.__version__}, "
          f"{time.strftime('%Y-%m-%d')}\n")
    print("| benchmark | device | workers | DP s (path) | V_avg | bound s | V_lo avg | Monte Carlo s | successes "
          f"of {SAMPLES} | largest DP value difference to the first row |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for name in args.names:
        first = None
        for device in devices:
            for workers in [0] + ([args.workers] if args.workers else []):
                if device.startswith("cuda") and not torch.cuda.is_available():
                    print(f"| {name} | {device} | {workers or '-'} | no GPU here | | | | | | |", flush=True)
                    continue
                if workers:
                    from nnsynth_spec.cluster import Cluster

                    with Cluster(workers=workers, device=device) as cluster:
                        r = run(name, device, not args.no_bound, cluster)
                else:
                    r = run(name, device, not args.no_bound)
                first = first or r
                diff = max(float(np.abs(a - b).max()) for a, b in zip(first["values"], r["values"]))
                bound = ("-", "-") if args.no_bound else (f"{r['bound_s']:.2f}", f"{r['v_lo_avg']:.6f}")
                print(f"| {name} | {device} | {workers or '-'} | {r['dp_s']:.2f} ({r['path']}) | {r['v_avg']:.6f} | "
                      f"{bound[0]} | {bound[1]} | {r['mc_s']:.2f} | {r['mc']} | {diff:.1e} |", flush=True)


if __name__ == "__main__":
    main()
