"""Scaling on finer grids (issue 18, point 5): the robot and the room at finer grids, the exhaustive
synthesis and the interval bound, in process and sharded over a local Ray cluster of 1 and 2 workers.

    python benchmarks/scaling.py                          # robot 40..320 per side, room 6..10 per side
    python benchmarks/scaling.py --robot 40,80 --room 6   # some grids only
    python benchmarks/scaling.py --one robot 160 2        # one run (what the table's rows are): JSON

Each row runs in a fresh process (so that its peak memory is its own): the grid is the shipped
model's with ``cells K`` per state dimension. The seconds are the synthesis's and the bound's once
the workers run (starting Ray and the workers is reported apart: it is paid once per run, not per
grid); the peak memory is the driver's and the largest worker's resident set. A row whose run
passes ``--timeout`` seconds is reported as such and the larger grids of that benchmark are skipped.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import re
import resource
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from shipped import BENCHMARKS, ROOT  # noqa: E402

# shipped puts this checkout's package first on sys.path, before nnsynth_spec loads
# isort: split
from nnsynth_spec import model_from_text, spec_from_text  # noqa: E402

SOURCES = {"robot": "robot2d", "room": "room5d"}
STATE = re.compile(r"^(state\s+\w+\s+in\s+\[[^\]]*\])\s+(step\s+\S+|cells\s+\d+)", re.MULTILINE)


def grid(kind: str, per_side: int):
    """(model, spec) of the shipped benchmark with ``per_side`` cells per state dimension."""
    model_file, spec_file = (ROOT / f for f in BENCHMARKS[SOURCES[kind]])
    text = STATE.sub(lambda m: f"{m.group(1)} cells {per_side}", model_file.read_text(encoding="utf-8"))
    model = model_from_text(text, str(model_file))
    return model, spec_from_text(spec_file.read_text(encoding="utf-8"), model, str(spec_file))


def peak_rss() -> int:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024


def one(kind: str, per_side: int, workers: int) -> dict:
    """One row: the exhaustive synthesis and the interval bound on the grid, in process (0 workers)
    or on a local cluster of ``workers``."""
    import torch

    from nnsynth_spec.bound import interval_bound
    from nnsynth_spec.engine import Problem, synthesize

    model, spec = grid(kind, per_side)
    row: dict = {"benchmark": kind, "per_side": per_side, "cells": model.n_cells, "workers": workers,
                 "threads": torch.get_num_threads()}
    cluster = None
    if workers:
        from nnsynth_spec.cluster import Cluster

        t0 = time.perf_counter()
        cluster = Cluster(workers=workers).__enter__()
        row["ray_start_s"] = time.perf_counter() - t0
    try:
        t0 = time.perf_counter()
        problem = Problem(model, spec)
        row["problem_s"] = time.perf_counter() - t0
        if cluster is not None:  # the workers started and given the grid: paid once per run
            import ray

            t0 = time.perf_counter()
            ray.get([a.peak_memory.remote() for a in cluster.actors(problem)])
            row["workers_start_s"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        result = synthesize(model, spec, "exhaustive", problem=problem, cluster=cluster)
        row["synthesis_s"] = time.perf_counter() - t0
        row["path"], row["v_avg"] = result.kernel_path, float(result.v_avg)
        row["shards"] = int(result.timings.get("workers", 0))
        t0 = time.perf_counter()
        v_lo, _ = interval_bound(problem.abstraction, result.controller, cluster=cluster)
        row["bound_s"] = time.perf_counter() - t0
        row["v_lo_avg"] = float(v_lo[problem.abstraction.init_mask].mean())
        row["driver_peak"] = peak_rss()
        if cluster is not None:
            import ray

            row["worker_peak"] = max(ray.get([a.peak_memory.remote() for a in cluster._actors]))
    finally:
        if cluster is not None:
            cluster.close()
    return row


def run_row(kind: str, per_side: int, workers: int, timeout: float) -> dict | None:
    cmd = [sys.executable, __file__, "--one", kind, str(per_side), str(workers)]
    try:
        done = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, env=dict(os.environ))
    except subprocess.TimeoutExpired:
        return None
    if done.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed:\n{done.stderr[-3000:]}")
    return json.loads(done.stdout.strip().splitlines()[-1])


def mib(n: int | None) -> str:
    return "-" if n is None else f"{n / 2**20:.0f}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--robot", default="40,80,160,320", help="cells per side of the robot's grids")
    ap.add_argument("--room", default="6,8,10", help="cells per side of the room's grids")
    ap.add_argument("--workers", default="0,1,2", help="0: in process; k: a local Ray cluster of k workers")
    ap.add_argument("--timeout", type=float, default=900.0, help="seconds per row (default 900)")
    ap.add_argument("--one", nargs=3, metavar=("KIND", "PER_SIDE", "WORKERS"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.one:
        print(json.dumps(one(args.one[0], int(args.one[1]), int(args.one[2]))))
        return
    import torch

    print(f"# scaling: {platform.machine()}, {os.cpu_count()} CPUs, torch {torch.__version__} "
          f"({torch.get_num_threads()} threads), {time.strftime('%Y-%m-%d')}\n")
    print("| grid | cells | run | path (shards) | synthesis s | bound s | x in process | V_avg | V_lo avg "
          "| peak MiB driver | peak MiB worker | Ray + workers start s |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    plan = [(kind, int(k)) for kind, sizes in (("robot", args.robot), ("room", args.room))
            for k in sizes.split(",") if k]
    stopped: set[str] = set()
    for kind, per_side in plan:
        if kind in stopped:
            continue
        base = None
        for workers in [int(w) for w in args.workers.split(",")]:
            row = run_row(kind, per_side, workers, args.timeout)
            run = "in process" if workers == 0 else f"Ray, {workers} worker{'s' if workers > 1 else ''}"
            name = f"{kind} {per_side}^{2 if kind == 'robot' else 5}"
            if row is None:
                print(f"| {name} | | {run} | past {args.timeout:.0f} s | | | | | | | | |", flush=True)
                stopped.add(kind)
                break
            total = row["synthesis_s"] + row["bound_s"]
            base = total if workers == 0 else base
            ratio = "1" if workers == 0 else ("-" if base is None else f"{total / base:.2f}")
            start = "-" if workers == 0 else f"{row['ray_start_s']:.1f} + {row['workers_start_s']:.1f}"
            print(f"| {name} | {row['cells']} | {run} | {row['path']} ({row['shards'] or '-'}) | "
                  f"{row['synthesis_s']:.2f} | {row['bound_s']:.2f} | {ratio} | {row['v_avg']:.6f} | "
                  f"{row['v_lo_avg']:.6f} | {mib(row['driver_peak'])} | {mib(row.get('worker_peak'))} | {start} |",
                  flush=True)


if __name__ == "__main__":
    main()
