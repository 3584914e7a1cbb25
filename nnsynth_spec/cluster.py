"""A Ray cluster for the DP, the interval bound and the Monte Carlo run (issue 18; docs/cluster.md).

Each Ray actor (:class:`ShardWorker`) is given a product abstraction once and builds its
:class:`~nnsynth_spec.bellman.Problem` from it — its kernel tables, dense contraction kernels and
scratch — and keeps it across time steps, guided rounds and the bound. At every step the driver puts
the next layer's landing values into the object store once; each actor computes its shard and
returns its part of the step; the driver assembles them. The shards:

- the synthesis (:mod:`nnsynth_spec.sharded_synthesis`): the points of the first input on the
  contraction path, cells on the pair-gather path;
- the evaluation of a fixed controller, the interval bound among them (:class:`ShardedEvaluation`):
  ranges of whole chunks of cells, the chunks of the in-process recursion, so the same figures;
- the Monte Carlo run: its batches (:func:`nnsynth_spec.montecarlo.simulate_batch`), each on its
  own random stream, so the same figures as in process.

The network and the product's bookkeeping stay on the driver. A worker that dies is restarted by
Ray; the driver gives it its problem again and recomputes its part of the step. This module is the
certificate's side of the cluster: it imports no synthesis code (the checker may use it).

Ray is imported only when a :class:`Cluster` is opened: ``nnsynth[ray]`` is an optional extra.
"""

from __future__ import annotations

import threading
import time
from typing import Any, Callable, Sequence

import numpy as np
import torch

from .bellman import Problem, Progress, Recursion
from .diagnostics import ResourceError, UsageError
from .limits import check_workers, usable_cpus
from .montecarlo import Batch, simulate_batch

RESTARTS = 3  # how often Ray restarts a worker that died, and the run retries its step
RESTART_WAIT = 60.0  # seconds a step waits for its restarted worker before E609
SHUTDOWN_WAIT = 1.0  # on Ctrl-C, the seconds a driver of a cluster at an address is given to disconnect


def _ray_errors() -> tuple[type[BaseException], ...]:
    import ray

    return (ray.exceptions.RayActorError,)


class Cluster:
    """A Ray cluster to shard the work over: ``workers`` local worker processes (Ray started here and
    shut down on exit), or an existing cluster at ``address`` (``"auto"``: the one ``ray start``
    started on this machine), with ``workers`` actors (default: one per CPU it has). With a CUDA
    ``device`` each actor takes one GPU of the cluster (Ray makes it the actor's ``cuda``)."""

    def __init__(self, workers: int | None = None, address: str | None = None, device: str = "cpu") -> None:
        if workers is not None and workers < 1:
            raise ValueError("Cluster: workers must be at least 1")
        self.workers, self.address = workers, address
        self.gpus = torch.device(device).type == "cuda"
        self.started = False
        self.restarts = 0  # workers restarted and their part recomputed, over the cluster's life
        self._actors: list[Any] = []
        self._abstraction: Any = None
        self.loaded: tuple[Any, str] | None = None  # the abstraction's object ref and the workers' device

    def __enter__(self) -> "Cluster":
        try:
            import ray
        except ImportError:
            raise UsageError("--workers and --ray need Ray: it is not installed",
                             hint="pip install 'nnsynth[ray]'") from None
        if not ray.is_initialized():
            if self.address is None:  # E609 before Ray starts a process per worker
                check_workers(self.workers or 1, usable_cpus())
            kwargs: dict[str, Any] = {"include_dashboard": False, "log_to_driver": False, "configure_logging": False}
            self.started = True  # from its first process on
            try:
                if self.address is not None:
                    ray.init(address=self.address, **kwargs)
                else:
                    ray.init(num_cpus=self.workers, **kwargs)
            except BaseException:  # Ctrl-C while Ray starts: what it started so far goes down now
                self._abort(own=self.address is None)
                raise
        try:
            have = ray.cluster_resources()
            if self.workers is None:
                self.workers = max(1, int(have.get("GPU" if self.gpus else "CPU", 1)))
            where = "the run's Ray cluster has" if self.address is None else f"the Ray cluster at {self.address} has"
            check_workers(self.workers, int(have.get("CPU", 0)), where)  # each actor takes one CPU
        except BaseException as exc:
            self.__exit__(type(exc), exc, exc.__traceback__)
            raise
        return self

    def __exit__(self, exc_type: type[BaseException] | None = None, *exc: object) -> None:
        self.close(abort=exc_type is not None and issubclass(exc_type, KeyboardInterrupt))

    def close(self, abort: bool = False) -> None:
        """Shut down what the cluster started: its actors, and Ray where it started Ray. With ``abort``
        (Ctrl-C) at once: :meth:`_abort`."""
        import ray

        if abort and self.started:
            self._abort(own=self.address is None)
            return
        self._release()
        if self.started and ray.is_initialized():
            ray.shutdown()
        self.started = False

    def _abort(self, own: bool) -> None:
        """Ctrl-C: kill this run's Ray processes (``own``: the cluster it started, not one at an
        address) at once — the raylet, the GCS, the workers and the agents (processes.py) — and shut
        the driver's side down in the background, waiting for that only on a cluster at an address
        (SHUTDOWN_WAIT; once its processes are gone, Ray's shutdown waits for them for a minute). A
        second Ctrl-C waits until this is done. Ray is not usable in this process afterwards."""
        import os

        import ray

        from .entry import deferred_interrupts
        from .processes import end_processes

        with deferred_interrupts():
            if own:
                end_processes(os.path.dirname(os.path.abspath(ray.__file__)), _session_dir())
            tidy = threading.Thread(target=_shutdown_quietly, daemon=True)
            tidy.start()
            tidy.join(0.0 if own else SHUTDOWN_WAIT)
        self._actors, self._abstraction, self.loaded = [], None, None
        self.started = False

    def _release(self) -> None:
        import ray

        for actor in self._actors:
            ray.kill(actor)
        self._actors, self._abstraction, self.loaded = [], None, None

    def _start(self) -> list[Any]:
        """The workers, started once per cluster (their imports take seconds)."""
        import ray

        if not self._actors:
            wanted = int(self.workers or 1)
            free = ray.available_resources()
            what, have = ("GPUs", free.get("GPU", 0.0)) if self.gpus else ("CPUs", free.get("CPU", 0.0))
            if float(have) < wanted:  # an actor without its CPU (GPU) would wait for one forever
                raise ResourceError(f"the Ray cluster has {float(have):g} free {what} for {wanted} workers",
                                    code="E609", hint=f"ask for fewer --workers, or free the cluster's {what}")
            # an actor that dies is restarted by Ray (empty): the run gives it its problem and shard again
            worker = ray.remote(num_cpus=1, num_gpus=1 if self.gpus else 0, max_restarts=RESTARTS)(ShardWorker)
            self._actors = [worker.remote() for _ in range(wanted)]
        return self._actors

    def actors(self, problem: Problem) -> list[Any]:
        """The workers, holding ``problem``'s abstraction: given each new one once (a refined grid,
        the next call) and keeping it across steps, calls and the bound on the same grid."""
        import ray

        if (problem.device.type == "cuda") != self.gpus:
            raise UsageError(f"the cluster's workers run on {'cuda' if self.gpus else 'cpu'}, "
                             f"the problem on {problem.device}", hint="open the Cluster with the run's --device")
        actors = self._start()
        if self._abstraction is not problem.abstraction:
            self.loaded = (ray.put(problem.abstraction), "cuda" if self.gpus else "cpu")
            ray.get([a.load.remote(*self.loaded) for a in actors])
            self._abstraction = problem.abstraction
        return actors

    def collect(self, futures: Sequence[Any], redo: Callable[[int], Any], what: str, reload: bool = True) -> list[Any]:
        """The answers of ``futures`` (one per actor, in order); an actor that died is restarted by
        Ray, given its problem again (``reload``) and asked once more by ``redo(i)``."""
        import ray

        out = []
        for i, future in enumerate(futures):
            try:
                out.append(ray.get(future))
            except _ray_errors():
                out.append(self._retry(i, redo, what, reload))
        return out

    def _retry(self, i: int, redo: Callable[[int], Any], what: str, reload: bool) -> Any:
        import ray

        # a restart is a new process that imports torch: on a loaded machine it can take tens of seconds
        deadline = time.monotonic() + RESTART_WAIT
        attempt = 0
        while True:
            try:
                if reload:
                    assert self.loaded is not None, "actors() loads the problem first"
                    ray.get(self._actors[i].load.remote(*self.loaded))
                part = redo(i)
                self.restarts += 1
                return part
            except _ray_errors():
                attempt += 1
                if time.monotonic() >= deadline:
                    break
                time.sleep(min(2.0, 0.5 * attempt))  # while Ray restarts it
        raise ResourceError(f"a Ray worker died {what} and could not be restarted ({attempt} tries in "
                            f"{RESTART_WAIT:.0f} s)", code="E609", hint="check the cluster's nodes (ray status)")

    def simulate(self, args: tuple, sizes: Sequence[int], *, seed: int, v_lo: np.ndarray | None,
                 gp: Any, progress: Progress | None = None, j_bounds: Any = None) -> list[Batch]:
        """The Monte Carlo run's batches (``args``: simulate_batch's positional arguments) shared out
        among the workers in turn; the answers in batch order."""
        import ray

        actors = self._start()
        shared = ray.put((args, v_lo, gp, j_bounds))

        device = "cuda" if self.gpus else "cpu"

        def submit(b: int) -> Any:
            return actors[b % len(actors)].simulate.remote(shared, sizes[b], seed, b, device)

        def again(b: int) -> Callable[[int], Any]:
            return lambda i: ray.get(submit(b))

        futures = [submit(b) for b in range(len(sizes))]
        out = []
        for b, future in enumerate(futures):
            try:
                out.append(ray.get(future))
            except _ray_errors():
                out.append(self._retry(b % len(actors), again(b), f"in Monte Carlo batch {b}", reload=False))
            if progress is not None:
                progress("Monte Carlo batch", b + 1, len(sizes))
        return out


class ShardWorker:
    """One worker of a :class:`Cluster` (a Ray actor, wrapped by :meth:`Cluster._start`)."""

    def __init__(self) -> None:
        self.problem: Problem | None = None
        self.run: Any = None
        self.evaluation: tuple[Recursion, Any, str, int, tuple[int, int], dict] | None = None

    def peak_memory(self) -> int:
        """The worker process's peak resident memory in bytes (benchmarks/scaling.py)."""
        import resource
        import sys

        peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        return int(peak if sys.platform == "darwin" else peak * 1024)

    def load(self, abstraction: Any, device: str) -> None:
        """The problem every later call computes a shard of (its tables built here, once)."""
        self.problem = Problem(abstraction.model, abstraction.spec, device, abstraction=abstraction)
        self.run = self.evaluation = None

    # --- the synthesis (nnsynth_spec.sharded_synthesis) ---------------------------------------

    def prepare(self, contract: bool, first_chunk: int, shard: tuple[int, int], max_memory: int | None,
                candidates: np.ndarray | None, preferred: np.ndarray | None) -> None:
        from .sharded_synthesis import prepare_shard  # the synthesis side, imported where it runs

        assert self.problem is not None, "load comes first"
        self.run = prepare_shard(self.problem, contract, first_chunk, shard, max_memory, candidates, preferred)

    def step(self, t: int, values: np.ndarray) -> tuple[np.ndarray, np.ndarray, float, float]:
        """The shard's (best, arg) of step t for the landing values ``values`` (S, N), and the
        largest dropped and outside masses it has seen (the driver keeps them: a restarted worker
        starts from none)."""
        assert self.run is not None, "prepare comes first"
        return self.run.step(t, values)

    def finish(self) -> tuple[float, float, dict[str, float]]:
        assert self.run is not None, "prepare comes first"
        return self.run.finish()

    # --- the evaluation of a fixed controller (the interval bound) -----------------------------

    def prepare_evaluation(self, controller: Sequence[np.ndarray], operator: str, chunk: int,
                           shard: tuple[int, int], max_memory: int | None) -> None:
        """The shard's cells and the controller of the evaluation to come; the chunk kernels are kept
        from an earlier evaluation of the same controller (the plain cross-check reads the interval
        bound's)."""
        assert self.problem is not None, "load comes first"
        memo: dict = {}
        if self.evaluation is not None:
            _, before, _, before_chunk, before_shard, before_memo = self.evaluation
            if before_shard == shard and before_chunk == chunk and _same(before, controller):
                memo = before_memo
        self.evaluation = (Recursion(self.problem, max_memory, None), controller, operator, chunk, shard, memo)

    def evaluate_step(self, t: int, values: np.ndarray) -> np.ndarray:
        """(S, shard) values of step t's live states on the shard's cells, for landing values ``values``."""
        assert self.evaluation is not None and self.problem is not None, "prepare_evaluation comes first"
        run, controller, operator, chunk, shard, memo = self.evaluation
        W = torch.as_tensor(np.array(values), device=self.problem.device)
        stage = run.stage(W, operator)
        psi = run.fixed_layer(controller, t, stage.S)
        return run.fixed_values(stage, psi, operator, chunk, memo, shard).cpu().numpy()

    # --- the Monte Carlo run -------------------------------------------------------------------

    def simulate(self, shared: tuple, samples: int, seed: int, b: int, device: str) -> Batch:
        """Batch b of the Monte Carlo run (its own random stream: montecarlo.batch_rng)."""
        (model, spec, automaton, layers, controller, mask), v_lo, gp, j_bounds = shared
        return simulate_batch(model, spec, automaton, layers, controller, mask, samples=samples, seed=seed, b=b,
                              v_lo=v_lo, gp=gp, device=device, j_bounds=j_bounds)


def _session_dir() -> str | None:
    """The folder of the Ray session this process started (None before ray.init has made one)."""
    try:
        import ray

        node = ray._private.worker._global_node
        return None if node is None else str(node.get_session_dir_path())
    except Exception:  # noqa: BLE001 - Ray's private API: without it the process tree alone is searched
        return None


def _shutdown_quietly() -> None:
    import ray

    try:
        ray.shutdown()
    except BaseException:  # noqa: BLE001 - its processes are gone already; nothing left to report
        pass


def _same(a: Sequence[np.ndarray], b: Sequence[np.ndarray]) -> bool:
    return len(a) == len(b) and all(np.array_equal(x, y) for x, y in zip(a, b))


class Values:
    """A step's landing values on the driver (the workers build the stage)."""

    def __init__(self, W: torch.Tensor) -> None:
        self.W, self.S = W, W.shape[0]


def cell_shards(n_cells: int, chunk: int, n: int) -> list[tuple[int, int]]:
    """At most ``n`` contiguous ranges of whole chunks of ``chunk`` cells, in order."""
    chunks = -(-n_cells // chunk)
    per = -(-chunks // n)
    bounds = [(i * per * chunk, min(n_cells, (i + 1) * per * chunk)) for i in range(n)]
    return [b for b in bounds if b[0] < b[1]]


class ShardedEvaluation(Recursion):
    """The values of a fixed controller (:meth:`Recursion.evaluate`: centre, interval or plain) with
    each step's cells shared among a cluster's workers: ranges of the in-process recursion's chunks,
    so every cell's value is the one the in-process recursion computes."""

    def __init__(self, problem: Problem, max_memory: int | None, progress: Progress | None, cluster: Cluster) -> None:
        super().__init__(problem, max_memory, progress)
        self.cluster = cluster

    def stage(self, values: torch.Tensor, operator: str) -> Any:
        return Values(values)

    def evaluate(self, controller: Sequence[np.ndarray], operator: str = "centre",
                 memo: dict | None = None) -> tuple[tuple[np.ndarray, ...], np.ndarray]:
        import ray

        p = self.p
        if len(controller) != p.spec.horizon:
            raise ValueError(f"evaluate: the controller has {len(controller)} layers, the horizon is {p.spec.horizon}")
        chunk = self._pair_chunk(operator)
        actors = self.cluster.actors(p)
        shards = cell_shards(p.n_cells, chunk, len(actors))
        actors = actors[:len(shards)]
        ctrl = ray.put([np.asarray(c) for c in controller])
        settings = [(ctrl, operator, chunk, s, self.budget) for s in shards]

        def prepare(i: int) -> Any:
            return actors[i].prepare_evaluation.remote(*settings[i])

        self.cluster.collect([prepare(i) for i in range(len(actors))], lambda i: ray.get(prepare(i)),
                             "preparing the evaluation")

        def fixed(t: int, stage: Any) -> tuple[torch.Tensor, torch.Tensor]:
            psi = self.fixed_layer(controller, t, stage.S)
            ref = ray.put(stage.W.cpu().numpy())

            def redo(i: int) -> Any:
                ray.get(prepare(i))
                return ray.get(actors[i].evaluate_step.remote(t, ref))

            parts = self.cluster.collect([a.evaluate_step.remote(t, ref) for a in actors], redo,
                                         f"at time step {t} of the evaluation")
            return torch.tensor(np.concatenate(parts, axis=1), device=p.device), psi

        t0 = time.perf_counter()
        values, _, v_init = self.backward(fixed, operator)
        self.timings["dp"] += time.perf_counter() - t0
        return values, v_init
