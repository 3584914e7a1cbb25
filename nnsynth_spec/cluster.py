"""The synthesis DP sharded over a Ray cluster (issue 18, in part; docs/cluster.md).

Each Ray actor (:class:`ShardWorker`) builds the problem once and keeps it — its kernel tables, its
dense contraction kernels and scratch — across time steps and guided rounds. At every step the driver
puts the next layer's landing values into the object store once; each actor computes its shard and
returns its part of the step's values and actions; the driver assembles them. The shards are the
cells on the pair-gather path (local searches, GP errors), and the points of the first input on the
contraction path (every cell, some actions: the driver keeps the first maximum across shards, in
order, as the in-process engine does across its chunks). The network and the product's bookkeeping
stay on the driver.

Ray is imported only when a :class:`Cluster` is opened: ``nnsynth[ray]`` is an optional extra.
"""

from __future__ import annotations

import math
import time
from typing import Any

import numpy as np
import torch

from .bellman import Problem, Progress
from .diagnostics import ResourceError, UsageError
from .engine import SynthesisResult, _Run

RESTARTS = 3  # how often Ray restarts a worker that died, and the run retries its step


class Cluster:
    """A Ray cluster to shard the DP over: ``workers`` local worker processes (Ray started here and
    shut down on exit), or an existing cluster at ``address`` (``"auto"``: the one ``ray start``
    started on this machine), with ``workers`` actors (default: one per CPU it has)."""

    def __init__(self, workers: int | None = None, address: str | None = None) -> None:
        if workers is not None and workers < 1:
            raise ValueError("Cluster: workers must be at least 1")
        self.workers, self.address = workers, address
        self.started = False
        self._actors: list[Any] = []
        self._problem: Problem | None = None
        self.loaded: tuple[Any, Any, str] | None = None  # the problem's object refs and device

    def __enter__(self) -> "Cluster":
        try:
            import ray
        except ImportError:
            raise UsageError("--workers and --ray need Ray: it is not installed",
                             hint="pip install 'nnsynth[ray]'") from None
        if not ray.is_initialized():
            kwargs: dict[str, Any] = {"include_dashboard": False, "log_to_driver": False, "configure_logging": False}
            if self.address is not None:
                ray.init(address=self.address, **kwargs)
            else:
                ray.init(num_cpus=self.workers, **kwargs)
            self.started = True
        if self.workers is None:
            self.workers = max(1, int(ray.cluster_resources().get("CPU", 1)))
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        import ray

        self._release()
        if self.started and ray.is_initialized():
            ray.shutdown()
        self.started = False

    def _release(self) -> None:
        import ray

        for actor in self._actors:
            ray.kill(actor)
        self._actors, self._problem = [], None

    def actors(self, problem: Problem) -> list[Any]:
        """The workers, holding ``problem``: started once per cluster (their imports take seconds),
        given each new problem once (a refined grid, the next call) and keeping it across steps and
        calls."""
        import ray

        if not self._actors:
            wanted = int(self.workers or 1)
            free = float(ray.available_resources().get("CPU", 0.0))
            if free < wanted:  # an actor without a CPU would wait for one forever
                raise ResourceError(f"the Ray cluster has {free:g} free CPUs for {wanted} workers",
                                    code="E609", hint="ask for fewer --workers, or free the cluster's CPUs")
            # an actor that dies is restarted by Ray (empty): the run gives it its problem and shard again
            worker = ray.remote(num_cpus=1, max_restarts=RESTARTS)(ShardWorker)
            self._actors = [worker.remote() for _ in range(wanted)]
        if self._problem is not problem:
            self.loaded = (ray.put(problem.model), ray.put(problem.spec), str(problem.device))
            ray.get([a.load.remote(*self.loaded) for a in self._actors])
            self._problem = problem
        return self._actors


class ShardWorker:
    """One shard of the DP, as a Ray actor (wrapped by :meth:`Cluster.actors`)."""

    def __init__(self) -> None:
        self.problem: Problem | None = None
        self.run: _Run | None = None

    def load(self, model: Any, spec: Any, device: str) -> None:
        """The problem every later call computes a shard of (its tables built here, once)."""
        self.problem, self.run = Problem(model, spec, device), None

    def prepare(self, contract: bool, first_chunk: int, shard: tuple[int, int], max_memory: int | None,
                candidates: np.ndarray | None, preferred: np.ndarray | None) -> None:
        assert self.problem is not None, "load comes first"
        run = _Run(self.problem, max_memory, None)
        run.contract, run._first_chunk, run.use_cache = contract, first_chunk, False
        if contract:
            run.first = shard
        else:
            run.cells = shard
        self.run, self.shard = run, shard
        dev = self.problem.device
        self.candidates = None if candidates is None else torch.as_tensor(np.array(candidates), device=dev)
        self.preferred = None if preferred is None else torch.as_tensor(np.array(preferred), device=dev)
        self.K = self.problem.n_actions if candidates is None else int(candidates.shape[-1])
        if not contract and (candidates is None or self.problem.dim_tables is None):
            # the shard's pairs' kernels once, read at every step (as the in-process run caches them)
            p, (lo, hi), A = self.problem, shard, self.problem.n_actions
            if self.candidates is None:
                ids = torch.arange(lo * A, hi * A, device=dev)
            else:
                base = torch.arange(lo, hi, device=dev)[None, :, None] * A
                ids = torch.unique((base + self.candidates[:, lo:hi]).reshape(-1))
            if run._estimate(int(ids.numel()), int(ids.numel())) <= run.budget:
                p.cache.add(p.cache.missing(ids), run._pair_chunk())
                run.use_cache = True

    def step(self, t: int, values: np.ndarray) -> tuple[np.ndarray, np.ndarray, float, float]:
        """The shard's (best, arg) of step t for the landing values ``values`` (S, N), and the
        largest dropped and outside masses it has seen (the driver keeps them: a restarted worker
        starts from none)."""
        assert self.run is not None and self.problem is not None, "prepare comes first"
        W = torch.as_tensor(np.array(values), device=self.problem.device)
        stage = self.run.stage(W, "centre")
        best, arg = self.run._maximise(stage, self.candidates, t, self.K, self.preferred, "centre")
        if not self.run.contract:
            lo, hi = self.shard
            best, arg = best[:, lo:hi], arg[:, lo:hi]
        return best.cpu().numpy(), arg.cpu().numpy(), self.run.max_dropped, self.run.max_outside

    def finish(self) -> tuple[float, float, dict[str, float]]:
        assert self.run is not None, "prepare comes first"
        return self.run.max_dropped, self.run.max_outside, dict(self.run.timings)


class _Values:
    """A step's landing values on the driver (the workers build the stage)."""

    def __init__(self, W: torch.Tensor) -> None:
        self.W, self.S = W, W.shape[0]


class ShardedRun(_Run):
    """The centre-objective synthesis DP with each step's maximisation sharded over a cluster."""

    def __init__(self, problem: Problem, max_memory: int | None, progress: Progress | None, cluster: Cluster) -> None:
        super().__init__(problem, max_memory, progress)
        self.cluster = cluster

    def stage(self, values: torch.Tensor, operator: str) -> Any:
        return _Values(values)

    def shards(self, n: int) -> tuple[list[tuple[int, int]], int]:
        """Contiguous shards in order, and the points of the first input per contraction: whole
        chunks of the in-process engine's where there are at least ``n`` of them (the same products
        as in process), else ``n`` equal parts."""
        p = self.p
        if self.contract:
            total = p.input_counts[0] if p.input_counts else 1
            chunk = self._first_chunk
            chunks = -(-total // chunk)
            if chunks < n:
                chunk, chunks = -(-total // min(n, total)), min(n, total)
            per = -(-chunks // n)
            bounds = [(i * per * chunk, min(total, (i + 1) * per * chunk)) for i in range(n)]
            return [b for b in bounds if b[0] < b[1]], chunk
        N = p.n_cells
        per = -(-N // n)
        return [(i * per, min(N, (i + 1) * per)) for i in range(n) if i * per < N], self._first_chunk

    def _recover(self, actor: Any, settings: tuple, t: int, values: Any) -> tuple:
        """Step t of a worker that died, on the worker Ray restarted in its place: its problem and
        shard again, then the step (the layers before it are the driver's: nothing else is lost)."""
        import ray

        for attempt in range(RESTARTS):
            try:
                assert self.cluster.loaded is not None, "actors() loads the problem first"
                ray.get(actor.load.remote(*self.cluster.loaded))
                ray.get(actor.prepare.remote(*settings))
                part = ray.get(actor.step.remote(t, values))
                self.timings["restarts"] = self.timings.get("restarts", 0.0) + 1
                return part
            except ray.exceptions.RayActorError:
                time.sleep(0.5 * (attempt + 1))  # while Ray restarts it
        raise ResourceError(f"a Ray worker died at time step {t} and could not be restarted "
                            f"({RESTARTS} tries)", code="E609", hint="check the cluster's nodes (ray status)")

    def solve(self, candidates: torch.Tensor | None, mode: str, preferred: torch.Tensor | None = None,
              objective: str = "centre") -> SynthesisResult:
        import ray

        if objective != "centre":
            raise UsageError("the robust objective does not run on a cluster yet",
                             hint="drop --workers/--ray, or use --objective centre")
        p = self.p
        H, A, N = p.spec.horizon, p.n_actions, p.n_cells
        K = A if candidates is None else int(candidates.shape[-1])
        t_start = time.perf_counter()
        self.contract = candidates is None and preferred is None and self._contraction_fits()
        actors = self.cluster.actors(p)
        shards, chunk = self.shards(len(actors))
        actors = actors[:len(shards)]
        cand = None if candidates is None else ray.put(candidates.cpu().numpy())
        pref = None if preferred is None else ray.put(preferred.cpu().numpy())
        settings = [(self.contract, chunk, s, self.budget, cand, pref) for s in shards]
        ray.get([a.prepare.remote(*x) for a, x in zip(actors, settings)])

        def step(t: int, stage: Any) -> tuple[torch.Tensor, torch.Tensor]:
            ref = ray.put(stage.W.cpu().numpy())
            futures = [a.step.remote(t, ref) for a in actors]
            parts = []
            for a, future, x in zip(actors, futures, settings):
                try:
                    part = ray.get(future)
                except ray.exceptions.RayActorError:  # it died: restarted, it computes this step again
                    part = self._recover(a, x, t, ref)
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
        return SynthesisResult(
            mode=mode, cells=N, actions=A, actions_per_cell=K, horizon=H, v_init=v_init,
            init_mask=p.init_mask, values=values, controller=controller, layers=p.product.layers,
            max_dropped_mass=self.max_dropped, max_outside_mass=self.max_outside,
            seconds=time.perf_counter() - t_start, timings=dict(self.timings),
            memory_estimate=self._estimate(N * K, 0) + self._contraction_bytes(), device=str(p.device),
            objective=objective, weights=None if p.abstraction.leaves is None else p.weights,
            kernel_path="contraction" if self.contract else "gather")
