"""Speed of the synthesis, in one run (issue 17): per benchmark the exhaustive DP on the new path
(the contraction, where it applies) and on the old one (pair gathers), the guided loop end to end with
its phases, what --mode auto chose and took, V_avg of each, the speed-ups, and the contraction's
share of the machine's roofline (its achieved GFLOP/s against a float64 matmul peak measured in the
same run, before and after).

    python benchmarks/speed.py                        # the four benchmarks
    python benchmarks/speed.py robot2d room5d         # a subset
    python benchmarks/speed.py --gathers none         # skip the old path (traffic5d's takes minutes)

The old path on thruster3d gathers about 6 x 10^8 (pair, step) kernels (minutes here): it runs only
with ``--gathers all``; otherwise its row says "not run".
Every other figure is measured in this run, in this process, one configuration after another.
"""

from __future__ import annotations

import argparse
import platform
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from shipped import BENCHMARKS, load  # noqa: E402

# shipped puts this checkout's package first on sys.path, before nnsynth_spec loads
# isort: split
import nnsynth_spec.contraction as contraction  # noqa: E402
from nnsynth_spec.engine import Problem, _Run, synthesize  # noqa: E402
from nnsynth_spec.guide import guided_synthesis  # noqa: E402
from nnsynth_spec.synthesis import synthesize as run_mode  # noqa: E402

NAMES = ["robot2d", "room5d", "traffic5d", "thruster3d"]
SLOW_GATHERS = {"thruster3d"}


def matmul_peak(n: int = 2048, repeats: int = 5) -> float:
    """The best float64 GFLOP/s of an n x n matrix product on this machine."""
    a, b = torch.randn(n, n, dtype=torch.float64), torch.randn(n, n, dtype=torch.float64)
    a @ b
    best = 0.0
    for _ in range(repeats):
        t0 = time.perf_counter()
        a @ b
        best = max(best, 2 * n ** 3 / (time.perf_counter() - t0) / 1e9)
    return best


def exhaustive(name: str, gathers: bool = False) -> dict:
    """One exhaustive run; on the contraction path with the multiply-adds its products did."""
    model, spec = load(name)
    t0 = time.perf_counter()
    problem = Problem(model, spec)
    build = time.perf_counter() - t0
    macs = [0]
    original = contraction.maximise

    def counted(p, values, first=None, timings=None):
        path = contraction._path(p, None if first is None else first[1] - first[0])
        macs[0] += path.macs if path is not None else 0
        return original(p, values, first, timings)

    contraction.maximise = counted
    saved = _Run._contraction_fits
    if gathers:
        _Run._contraction_fits = lambda self: False
    try:
        result = synthesize(model, spec, "exhaustive", problem=problem)
    finally:
        contraction.maximise = original
        _Run._contraction_fits = saved
    return {"seconds": build + result.seconds, "v_avg": result.v_avg, "path": result.kernel_path,
            "timings": result.timings, "flop": 2 * macs[0]}


def guided(name: str) -> dict:
    model, spec = load(name)
    t0 = time.perf_counter()
    g = guided_synthesis(model, spec)
    return {"seconds": time.perf_counter() - t0, "v_avg": g.v_avg, "phases": g.phases(), "rounds": len(g.rounds)}


def auto(name: str) -> dict:
    model, spec = load(name)
    t0 = time.perf_counter()
    r = run_mode(model, spec, "auto")
    return {"seconds": time.perf_counter() - t0, "v_avg": r.v_avg, "choice": r.choice}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("names", nargs="*", default=NAMES, help=f"of {', '.join(BENCHMARKS)}")
    ap.add_argument("--gathers", choices=("default", "all", "none"), default="default",
                    help="run the old path: on all but thruster3d (default), on all, or on none")
    args = ap.parse_args()
    unknown = [n for n in args.names if n not in BENCHMARKS]
    if unknown:
        ap.error(f"no benchmark {', '.join(unknown)}: one of {', '.join(BENCHMARKS)}")
    print(f"# speed: {platform.machine()}, {torch.get_num_threads()} threads, torch {torch.__version__}, "
          f"{time.strftime('%Y-%m-%d')}\n")
    peak_before = matmul_peak()
    rows = []
    for name in args.names:
        model, _ = load(name)
        new = exhaustive(name)
        if args.gathers == "all" or (args.gathers == "default" and name not in SLOW_GATHERS):
            old = exhaustive(name, gathers=True)
        else:
            old = None
        g = guided(name)
        a = auto(name)
        rows.append((name, model, new, old, g, a))
        print(f"{name}: exhaustive {new['seconds']:.2f} s, guided {g['seconds']:.2f} s, auto {a['seconds']:.2f} s "
              f"({a['choice'].chosen})", file=sys.stderr, flush=True)
    peak_after = matmul_peak()
    peak = max(peak_before, peak_after)
    print(f"float64 matmul peak (2048 x 2048, best of 5): {peak_before:.1f} GFLOP/s before, "
          f"{peak_after:.1f} after; the share below is of {peak:.1f}\n")
    print("| benchmark | cells x actions | exhaustive s (contraction) | exhaustive s (gathers) | speed-up | "
          "V_avg exhaustive | guided s | guided split: imitation / lift / projection / local DP / other s | "
          "V_avg guided | exhaustive / guided | auto chose | auto s |")
    print("|" + "---|" * 12)
    for name, model, new, old, g, a in rows:
        ph = g["phases"]
        split = " / ".join(f"{ph[k]:.2f}" for k in ("imitation", "lift", "projection", "synthesis", "other"))
        old_s = "not run" if old is None else f"{old['seconds']:.2f}"
        speed = "-" if old is None else f"{old['seconds'] / new['seconds']:.0f}x"
        same = "" if old is None else f" (gathers {old['v_avg']:.6f})"
        print(f"| {name} | {model.n_cells} x {model.n_inputs} | {new['seconds']:.2f} ({new['path']}) | {old_s} | "
              f"{speed} | {new['v_avg']:.6f}{same} | {g['seconds']:.2f} ({g['rounds']} rounds) | {split} | "
              f"{g['v_avg']:.6f} | {new['seconds'] / g['seconds']:.2f} | {a['choice'].chosen} | {a['seconds']:.2f} |")
    print("\n| benchmark | contraction s (products) | maximum s | masses s | GFLOP | GFLOP/s | share of the peak |")
    print("|---|---|---|---|---|---|---|")
    for name, model, new, old, g, a in rows:
        t = new["timings"]
        if new["path"] != "contraction" or not t.get("contraction"):
            print(f"| {name} | - | - | - | - | - | - |")
            continue
        rate = new["flop"] / t["contraction"] / 1e9
        print(f"| {name} | {t['contraction']:.3f} | {t.get('maximum', 0):.3f} | {t.get('kernel', 0):.3f} | "
              f"{new['flop'] / 1e9:.2f} | {rate:.1f} | {100 * rate / peak:.0f} % |")
    print("\n(exhaustive s: the problem's build and the DP; guided s: the whole loop, training included; "
          "auto s: the estimate, the choice and the run it chose; the products are the contraction's "
          "matrix products, timed apart from the reductions to the maximum and the masses pass)")


if __name__ == "__main__":
    main()
