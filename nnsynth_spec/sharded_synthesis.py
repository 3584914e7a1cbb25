"""The synthesis DP sharded over a Ray cluster (:mod:`nnsynth_spec.cluster`; docs/cluster.md).

Each step the driver puts the landing values into the object store once; every worker maximises
over its shard and returns its part of the step's values and actions. The shards are the cells on
the pair-gather path (local searches, GP errors), and the points of the first input on the
contraction path (every cell, some actions: the driver keeps the first maximum across shards, in
order, as the in-process engine does across its chunks).
"""

from __future__ import annotations

import math
import time
from typing import Any

import numpy as np
import torch

from .bellman import Problem, Progress
from .cluster import Cluster, Values
from .diagnostics import UsageError
from .engine import SynthesisResult, _Run


class ShardRun:
    """A worker's part of one synthesis: its shard's (best, arg) each step."""

    def __init__(self, problem: Problem, contract: bool, first_chunk: int, shard: tuple[int, int],
                 max_memory: int | None, candidates: np.ndarray | None, preferred: np.ndarray | None) -> None:
        self.problem, self.shard = problem, shard
        run = self.run = _Run(problem, max_memory, None)
        run.contract, run._first_chunk, run.use_cache = contract, first_chunk, False
        if contract:
            run.first = shard
        else:
            run.cells = shard
        dev = problem.device
        self.candidates = None if candidates is None else torch.as_tensor(np.array(candidates), device=dev)
        self.preferred = None if preferred is None else torch.as_tensor(np.array(preferred), device=dev)
        self.K = problem.n_actions if candidates is None else int(candidates.shape[-1])
        if not contract and (candidates is None or problem.dim_tables is None):
            self._cache_pairs()

    def _cache_pairs(self) -> None:
        """The shard's pairs' kernels once, read at every step (as the in-process run caches them)."""
        p, run, (lo, hi), A = self.problem, self.run, self.shard, self.problem.n_actions
        if self.candidates is None:
            ids = torch.arange(lo * A, hi * A, device=p.device)
        else:
            base = torch.arange(lo, hi, device=p.device)[None, :, None] * A
            ids = torch.unique((base + self.candidates[:, lo:hi]).reshape(-1))
        if run._estimate(int(ids.numel()), int(ids.numel())) <= run.budget:
            p.cache.add(p.cache.missing(ids), run._pair_chunk())
            run.use_cache = True

    def step(self, t: int, values: np.ndarray) -> tuple[np.ndarray, np.ndarray, float, float]:
        W = torch.as_tensor(np.array(values), device=self.problem.device)
        stage = self.run.stage(W, "centre")
        best, arg = self.run._maximise(stage, self.candidates, t, self.K, self.preferred, "centre")
        if not self.run.contract:
            lo, hi = self.shard
            best, arg = best[:, lo:hi], arg[:, lo:hi]
        return best.cpu().numpy(), arg.cpu().numpy(), self.run.max_dropped, self.run.max_outside

    def finish(self) -> tuple[float, float, dict[str, float]]:
        return self.run.max_dropped, self.run.max_outside, dict(self.run.timings)


def prepare_shard(problem: Problem, contract: bool, first_chunk: int, shard: tuple[int, int],
                  max_memory: int | None, candidates: np.ndarray | None, preferred: np.ndarray | None) -> ShardRun:
    """A worker's part of the synthesis to come (:meth:`nnsynth_spec.cluster.ShardWorker.prepare`)."""
    return ShardRun(problem, contract, first_chunk, shard, max_memory, candidates, preferred)


class ShardedRun(_Run):
    """The centre-objective synthesis DP with each step's maximisation sharded over a cluster."""

    def __init__(self, problem: Problem, max_memory: int | None, progress: Progress | None, cluster: Cluster) -> None:
        super().__init__(problem, max_memory, progress)
        self.cluster = cluster

    def stage(self, values: torch.Tensor, operator: str) -> Any:
        return Values(values)

    def shards(self, n: int) -> tuple[list[tuple[int, int]], int]:
        """Contiguous shards in order, and the points of the first input per contraction: on the
        contraction path whole chunks of the in-process engine's (the same products, so the same
        values to the last bit and the same actions among ties: a product split otherwise rounds
        otherwise), so at most as many shards as it has chunks — one on a small grid; on the gather
        path ``n`` ranges of cells."""
        p = self.p
        if self.contract:
            total = p.input_counts[0] if p.input_counts else 1
            chunk = self._first_chunk
            chunks = -(-total // chunk)
            per = -(-chunks // n)
            bounds = [(i * per * chunk, min(total, (i + 1) * per * chunk)) for i in range(n)]
            return [b for b in bounds if b[0] < b[1]], chunk
        N = p.n_cells
        per = -(-N // n)
        return [(i * per, min(N, (i + 1) * per)) for i in range(n) if i * per < N], self._first_chunk

    def solve(self, candidates: torch.Tensor | None, mode: str, preferred: torch.Tensor | None = None,
              objective: str = "centre") -> SynthesisResult:
        """Long: the workers prepared, the recursion with a step that asks them, then the result as
        the in-process engine reports it."""
        import ray

        if objective != "centre":
            raise UsageError("the robust objective does not run on a cluster yet",
                             hint="drop --workers/--ray, or use --objective centre")
        p = self.p
        H, A, N = p.spec.horizon, p.n_actions, p.n_cells
        K = A if candidates is None else int(candidates.shape[-1])
        t_start = time.perf_counter()
        restarts_before = self.cluster.restarts
        self.contract = candidates is None and preferred is None and self._contraction_fits()
        actors = self.cluster.actors(p)
        shards, chunk = self.shards(len(actors))
        actors = actors[:len(shards)]
        cand = None if candidates is None else ray.put(candidates.cpu().numpy())
        pref = None if preferred is None else ray.put(preferred.cpu().numpy())
        settings = [(self.contract, chunk, s, self.budget, cand, pref) for s in shards]

        def prepare(i: int) -> Any:
            return actors[i].prepare.remote(*settings[i])

        self.cluster.collect([prepare(i) for i in range(len(actors))], lambda i: ray.get(prepare(i)),
                             "preparing the synthesis")

        def step(t: int, stage: Any) -> tuple[torch.Tensor, torch.Tensor]:
            ref = ray.put(stage.W.cpu().numpy())

            def redo(i: int) -> Any:  # a restarted worker: its shard again, then this step
                ray.get(prepare(i))
                return ray.get(actors[i].step.remote(t, ref))

            parts = []
            for part in self.cluster.collect([a.step.remote(t, ref) for a in actors], redo, f"at time step {t}"):
                self.max_dropped, self.max_outside = max(self.max_dropped, part[2]), max(self.max_outside, part[3])
                parts.append(part[:2])
            if not self.contract:
                return (torch.tensor(np.concatenate([b for b, _ in parts], axis=1), device=p.device),
                        torch.tensor(np.concatenate([i for _, i in parts], axis=1), device=p.device))
            best = torch.full((stage.S, N), -math.inf, dtype=torch.float64, device=p.device)
            arg = torch.zeros((stage.S, N), dtype=torch.int64, device=p.device)
            for b, i in parts:  # in shard order: an earlier shard's (lower) index keeps a tie
                # copies: the arrays Ray returns are read-only
                b_t, i_t = torch.tensor(b, device=p.device), torch.tensor(i, device=p.device)
                better = b_t > best
                best, arg = torch.where(better, b_t, best), torch.where(better, i_t, arg)
            return best, arg

        t_dp = time.perf_counter()
        values, controller, v_init = self.backward(step, "centre")
        self.timings["dp"] = time.perf_counter() - t_dp
        for dropped, outside, timings in ray.get([a.finish.remote() for a in actors]):
            self.max_dropped, self.max_outside = max(self.max_dropped, dropped), max(self.max_outside, outside)
            for key, value in timings.items():
                if key != "dp":
                    self.timings[f"workers_{key}"] = self.timings.get(f"workers_{key}", 0.0) + value
        self.timings["workers"] = float(len(actors))
        if self.cluster.restarts > restarts_before:
            self.timings["restarts"] = float(self.cluster.restarts - restarts_before)
        return SynthesisResult(
            mode=mode, cells=N, actions=A, actions_per_cell=K, horizon=H, v_init=v_init,
            init_mask=p.init_mask, values=values, controller=controller, layers=p.product.layers,
            max_dropped_mass=self.max_dropped, max_outside_mass=self.max_outside,
            seconds=time.perf_counter() - t_start, timings=dict(self.timings),
            memory_estimate=self._estimate(N * K, 0) + self._contraction_bytes(), device=str(p.device),
            objective=objective, weights=None if p.abstraction.leaves is None else p.weights,
            kernel_path="contraction" if self.contract else "gather")
