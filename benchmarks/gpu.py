"""The synthesis on the CPU and on a GPU, side by side (issue 18, point 4, in part): per benchmark the
exhaustive DP's seconds and V_avg on each device, and the largest difference of their values.

    python benchmarks/gpu.py                   # robot2d, room5d, traffic5d on cpu and cuda
    python benchmarks/gpu.py --devices cpu     # the CPU rows only (what runs where no GPU is)

One short script, ready for a machine with a GPU: where torch sees none, the cuda rows say so and
the script still prints the CPU rows. The interval bound and the Monte Carlo run stay on the CPU
(their GPU path is the rest of issue 18). Each figure is measured in this run; the first run on a
device includes its start-up (CUDA context, kernels), so each configuration runs twice and the
second is reported.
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
from nnsynth_spec.engine import Problem, synthesize  # noqa: E402

NAMES = ["robot2d", "room5d", "traffic5d"]


def run(name: str, device: str) -> tuple[float, float, list[np.ndarray], str]:
    """(seconds of the second run, V_avg, the values per layer, the path) on ``device``."""
    model, spec = load(name)
    seconds = 0.0
    for _ in range(2):
        t0 = time.perf_counter()
        result = synthesize(model, spec, "exhaustive", problem=Problem(model, spec, device))
        if device.startswith("cuda"):
            torch.cuda.synchronize()
        seconds = time.perf_counter() - t0
    return seconds, result.v_avg, list(result.values), result.kernel_path


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("names", nargs="*", default=NAMES)
    ap.add_argument("--devices", default="cpu,cuda", help="comma-separated torch devices (default cpu,cuda)")
    args = ap.parse_args()
    devices = [d for d in args.devices.split(",") if d]
    gpu = torch.cuda.get_device_name(0) if torch.cuda.is_available() else "none"
    print(f"# gpu: {platform.machine()}, {torch.get_num_threads()} CPU threads, GPU {gpu}, torch {torch.__version__}, "
          f"{time.strftime('%Y-%m-%d')}\n")
    print("| benchmark | " + " | ".join(f"{d} s | {d} V_avg" for d in devices) + " | largest value difference |")
    print("|---|" + "---|---|" * len(devices) + "---|")
    for name in args.names:
        cells, values = [], []
        for device in devices:
            if device.startswith("cuda") and not torch.cuda.is_available():
                cells.append("no GPU here | -")
                continue
            seconds, v_avg, v, path = run(name, device)
            cells.append(f"{seconds:.2f} ({path}) | {v_avg:.6f}")
            values.append(v)
        diff = "-" if len(values) < 2 else f"{max(float(np.abs(a - b).max()) for a, b in zip(*values[:2])):.1e}"
        print(f"| {name} | " + " | ".join(cells) + f" | {diff} |", flush=True)


if __name__ == "__main__":
    main()
