"""The synthesis engine: the dynamic program of the paper's Algorithm 2 on the time-layered product,
as a maximisation over candidate actions on top of the Bellman core (:mod:`nnsynth_spec.bellman`).

    V_t(q, s) = max_u  E_{q' ~ T(· | q, u)}  min over letters v of q'  V_{t+1}(q', δ(s, v))

over every input grid point (``exhaustive``: the AMYTISS-equivalent baseline) or over candidate
action sets per (cell, t) (``local``: what Project-by-Synth searches). Two objectives
(docs/objectives.md): ``centre`` maximises the abstraction's value V under the centre kernel (the
paper's method); ``robust`` maximises the sound lower bound V_lo under the interval operator, the
optimal Markov policy of the interval-MDP game against the adversarial distribution. The argmax
controller Ψ(t, s, q) takes the lowest action index among ties.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any, Sequence

import numpy as np
import torch

from . import limits
from .abstraction import unravel
from .bellman import (  # noqa: F401 - re-exported
    CentreStage,
    CostRule,
    IntervalCache,
    IntervalMemo,
    IntervalPairs,
    IntervalStage,
    NonFiniteDynamics,
    Problem,
    Progress,
    Recursion,
    Stage,
    evaluate_policy,
    interval_pairs,
)
from .diagnostics import ResourceError
from .kernel import PairKernel
from .limits import default_memory_budget  # noqa: F401 - re-exported: the budget's one definition
from .model import Model
from .spec import Spec

MODES = ("exhaustive", "local")
OBJECTIVES = ("centre", "robust")
# A local run keeps its preferred action (the NN's proposal) unless another candidate is better by more
# than this: differences below it are rounding in the kernel sums, and following them would make the
# controller jump between near-equal actions that no network can reproduce. The loss is <= H * TIE_TOLERANCE.
TIE_TOLERANCE = 1e-9


class ProblemTooLarge(ResourceError):
    """The problem cannot run within the memory budget (E605); the message says what it needs, the
    budget and what to change. The plan of :mod:`nnsynth_spec.limits` refuses such problems before
    they are built; this is the engine's own check, on the product it actually has."""


def _gib(n: float) -> str:
    return limits.format_bytes(n)


# ---------------------------------------------------------------------------------------------
# Results


@dataclass
class SynthesisResult:
    """What a synthesis run found. Values are probabilities of satisfying the spec (docs/semantics.md,
    "Semantics"): ``v_init[q]`` from cell q at x_0 (adversarial over q's letters); ``v_avg`` its mean
    over the init cells; ``values[t]`` rows per live state of layer t, then the two sinks. With the
    robust objective these are the values of the interval operator (V_lo of the controller)."""

    mode: str
    cells: int
    actions: int
    actions_per_cell: int
    horizon: int
    v_init: np.ndarray
    init_mask: np.ndarray
    values: tuple[np.ndarray, ...]
    controller: tuple[np.ndarray, ...]
    layers: tuple[tuple[int, ...], ...]
    max_dropped_mass: float
    max_outside_mass: float
    seconds: float
    timings: dict[str, float] = field(default_factory=dict)
    memory_estimate: int = 0
    device: str = "cpu"
    candidates: np.ndarray | None = None  # a local run's (H, cells, K) searched actions
    objective: str = "centre"
    weights: np.ndarray | None = None  # init grid cells per source on a non-uniform grid (V_avg's weights)
    kernel_path: str = "gather"  # how the centre expectations were computed: pair gathers or a contraction
    choice: Any = None  # --mode auto: the choice.Choice that picked this run
    # with a cost (docs/objectives.md, "Cost"): how it was weighed, the expected cost-to-go J per init cell
    # (the largest over its letters) and per layer (rows as ``values``)
    cost_rule: CostRule | None = None
    j_init: np.ndarray | None = None
    cost_values: tuple[np.ndarray, ...] | None = None
    cost_sweep: Any = None  # the constrained sweep that chose this controller (constrained.Sweep)

    @property
    def v_avg(self) -> float:
        if not self.init_mask.any():
            return float("nan")
        if self.weights is not None:  # leaves of several sizes: the mean over the grid's init cells
            return float(np.dot(self.weights, self.v_init) / self.weights.sum())
        return float(self.v_init[self.init_mask].mean())

    @property
    def v_min(self) -> float:
        return float(self.v_init[self.init_mask].min()) if self.init_mask.any() else float("nan")

    @property
    def j_avg(self) -> float | None:
        """The expected cost J of the controller in the abstraction: the mean of j_init over init (as V_avg)."""
        if self.j_init is None or not self.init_mask.any():
            return None
        if self.weights is not None:
            return float(np.dot(self.weights, self.j_init) / self.weights.sum())
        return float(self.j_init[self.init_mask].mean())

    @property
    def v_max(self) -> float:
        return float(self.v_init[self.init_mask].max()) if self.init_mask.any() else float("nan")

    def summary(self) -> dict[str, Any]:
        """The JSON summary of docs/cli.md."""
        return {
            "mode": self.mode, "objective": self.objective, "cells": self.cells, "actions": self.actions,
            "actions_per_cell": self.actions_per_cell, "horizon": self.horizon,
            "init_cells": int(self.init_mask.sum()),
            "live_states_per_layer": [len(layer) for layer in self.layers],
            "v_avg": self.v_avg, "v_min": self.v_min, "v_max": self.v_max,
            "max_dropped_mass": self.max_dropped_mass, "max_outside_mass": self.max_outside_mass,
            "seconds": self.seconds, "timings": self.timings, "memory_estimate_bytes": self.memory_estimate,
            "device": self.device, "kernel_path": self.kernel_path,
            **({} if self.choice is None else {"mode_choice": self.choice.summary()}),
            **({} if self.cost_rule is None else {"j_avg": self.j_avg, "cost_tolerance": self.cost_rule.tolerance,
                                                  "cost_weight": self.cost_rule.weight}),
            **({} if self.cost_sweep is None else {"cost_sweep": self.cost_sweep.summary()}),
        }


# ---------------------------------------------------------------------------------------------
# The DP


CONTRACTION_BYTES = 512 << 20  # the most the contraction path's intermediates hold
COST_TABLE_BYTES = 64 << 20  # the most the table of every pair's cost holds


class _Run(Recursion):
    def __init__(self, problem: Problem, max_memory: int | None, progress: Progress | None) -> None:
        super().__init__(problem, max_memory, progress)
        self.use_cache = False
        self.prune = True  # the robust maximisation by branch and bound (False: every pair exactly)
        self._first_chunk = 0  # the contraction path: points of the first input per contraction
        # the shard this run computes (nnsynth_spec.cluster): its cells on the gather path, its points
        # of the first input on the contraction path; None: all of them
        self.cells: tuple[int, int] | None = None
        self.first: tuple[int, int] | None = None
        self.pruned_evaluated = 0  # pairs the pruned maximisation evaluated exactly, of
        self.pruned_total = 0

    def _estimate(self, pairs: int, cached_pairs: int) -> int:
        """What the problem holds and the DP adds (limits.run_bytes: the one formula the plan uses)."""
        p = self.p
        w = p.window
        return self.resident + limits.run_bytes(
            [len(layer) for layer in p.product.layers], p.n_cells, [int(c) for c in w.counts],
            [int(x) for x in w.width], p.u_dims, p.x_dims, self.chunk_elems, cached_pairs, p.cache.bytes_per_pair)

    def _centre_kernels(self, ids: torch.Tensor, use_cache: bool) -> tuple[PairKernel, torch.Tensor, torch.Tensor]:
        t0 = time.perf_counter()
        p = self.p
        if use_cache:
            k, inside, kept = p.cache.get(ids)
        else:
            k, inside, kept = p.u_kernel(ids // p.n_actions, ids % p.n_actions)
        self.timings["kernel"] += time.perf_counter() - t0
        return k, inside, kept

    cost: CostRule | None = None  # the cost's rule (docs/objectives.md, "Cost"); None: V alone

    def solve(self, candidates: torch.Tensor | None, mode: str, preferred: torch.Tensor | None = None,
              objective: str = "centre") -> SynthesisResult:
        """The synthesis DP: the caches for the candidate pairs, then the backward recursion with the
        objective's maximisation at every step, then the result and its timings. Long: the caches it
        builds first are what the step function closes over."""
        p = self.p
        H = p.spec.horizon
        A, N = p.n_actions, p.n_cells
        K = A if candidates is None else candidates.shape[-1]
        t_start = time.perf_counter()
        if candidates is None:
            all_ids = None
            distinct = N * A
        else:
            base = torch.arange(N, device=p.device)[None, :, None] * A
            all_ids = (base + candidates).reshape(-1)
            distinct = int(torch.unique(all_ids).numel())
        fits = self._estimate(distinct, distinct) <= self.budget
        if not fits and self._estimate(distinct, 0) > self.budget:
            need = self._estimate(distinct, 0)
            raise ProblemTooLarge(
                f"the synthesis needs about {_gib(need)} but the memory budget is {_gib(self.budget)}",
                limits.cells_span(p.model), code="E605",
                hint=f"use fewer cells or input points, or fewer local actions, or {limits.MEMORY_HINT}")
        # Exhaustive runs cache every pair's kernel when it fits (fastest over many steps). Local runs
        # read the per-dimension tables, themselves a cache across steps and calls: cheaper than
        # caching pairs that change with every round. Without tables, local pairs are cached too.
        # the pruned robust maximisation reads the centre kernel of every pair too (its upper bound)
        reads_centre = objective == "centre" or self.prune
        use_cache = reads_centre and fits and (candidates is None or p.dim_tables is None)
        # an exhaustive centre step as one contraction over all pairs, where it costs fewer
        # multiply-adds than the gathers read elements and fits the budget (docs/engine.md)
        self.contract = (objective == "centre" and candidates is None and preferred is None
                         and self._contraction_fits())
        if self.contract:
            use_cache = False
        room = 0
        if objective == "robust" and self.prune:
            # the memo's slot table over every pair, and its kernels, beside the rest (else no cache first)
            room = self.budget - self._estimate(distinct, distinct if use_cache else 0) - IntervalMemo.slot_bytes(p)
            if room <= 0 and use_cache:
                use_cache = False
                room = self.budget - self._estimate(distinct, 0) - IntervalMemo.slot_bytes(p)
            if room <= 0:
                self.prune = use_cache = False  # no room for the memo: every pair exactly, as before
        self.use_cache = use_cache
        if use_cache:
            t0 = time.perf_counter()
            ids = torch.arange(N * A, device=p.device) if all_ids is None else all_ids
            p.cache.add(p.cache.missing(ids), self._pair_chunk())
            self.timings["kernel"] += time.perf_counter() - t0
        self.interval_cache: IntervalCache | None = None
        self.interval_memo: IntervalMemo | None = None
        if objective == "robust" and self.prune:
            # only the pairs the pruning cannot rule out need an interval kernel: each once, on demand
            per_pair = max(1, IntervalCache.bytes_for(p, 1))
            self.interval_memo = IntervalMemo(p, self._pair_chunk("interval"), max(1, room // (2 * per_pair)))
        elif objective == "robust":
            # every pair's interval kernel once, read at every step, when it fits beside the rest
            need = IntervalCache.bytes_for(p, distinct)
            if self._estimate(distinct, 0) + need <= self.budget:
                t0 = time.perf_counter()
                ids = torch.arange(N * A, device=p.device) if all_ids is None else torch.unique(all_ids)
                self.interval_cache = IntervalCache(p, ids, self._pair_chunk("interval"))
                self.timings["kernel"] += time.perf_counter() - t0

        operator = "centre" if objective == "centre" else "interval"
        t_dp = time.perf_counter()
        values, controller, v_init = self.backward(
            lambda t, stage: self._maximise(stage, candidates, t, K, preferred, objective), operator,
            costs=self.cost is not None)
        self.timings["dp"] = time.perf_counter() - t_dp
        seconds = time.perf_counter() - t_start
        return SynthesisResult(
            mode=mode, cells=N, actions=A, actions_per_cell=K, horizon=H, v_init=v_init,
            init_mask=p.init_mask, values=values, controller=controller,
            layers=p.product.layers, max_dropped_mass=self.max_dropped, max_outside_mass=self.max_outside,
            seconds=seconds, timings=dict(self.timings),
            memory_estimate=self._estimate(distinct, distinct if use_cache else 0) + self._contraction_bytes(),
            device=str(p.device), objective=objective,
            weights=None if p.abstraction.leaves is None else p.weights,
            kernel_path="contraction" if self.contract else "gather",
            cost_rule=self.cost, j_init=getattr(self, "j_init", None) if self.cost is not None else None,
            cost_values=getattr(self, "cost_values", None) if self.cost is not None else None,
        )

    def _pair_values(self, stage: Stage, lo: int, hi: int, acts: torch.Tensor, pair_cells: torch.Tensor,
                     candidates: torch.Tensor | None, t: int, first_live: int, objective: str) -> torch.Tensor:
        """(S, pairs) values of the chunk's pairs under the objective's operator."""
        p = self.p
        A = p.n_actions
        if objective == "centre":
            ids = pair_cells * A + acts
            if candidates is None and self.use_cache:
                t0 = time.perf_counter()
                k, inside_u, kept_u = p.cache.get_range(lo * A, (hi - lo) * A)
                self.timings["kernel"] += time.perf_counter() - t0
            else:
                k, inside_u, kept_u = self._centre_kernels(ids, self.use_cache)
            # exhaustive pairs repeat at every step with live states: the first such step sees them all
            if candidates is not None or t == first_live:
                self._note_mass(pair_cells, inside_u, kept_u)
            return stage.values(p, pair_cells, k)
        cache = self.interval_cache
        if cache is None:
            ik = self.kernels(pair_cells, acts, "interval")
        elif candidates is None:
            ik = cache.get_range(lo * A, (hi - lo) * A)
        else:
            ik = cache.get(pair_cells * A + acts)
        if t == first_live or candidates is not None:
            _, inside_u, kept_u = p.u_kernel(pair_cells, acts)
            self._note_mass(pair_cells, inside_u, kept_u)
        return stage.values(p, pair_cells, ik)

    def _contraction_fits(self) -> bool:
        """The contraction path: it applies, costs fewer multiply-adds than the pair gathers read
        elements, and its largest intermediate (three float64 tensors of it, per automaton state)
        fits beside the rest."""
        from .contraction import pays

        if not pays(self.p):
            return False  # dearer than the gathers, or dense kernels too large (a banded window on a long axis)
        self._first_chunk = self._contraction_chunk()
        return self._first_chunk > 0

    def _contraction_bytes(self) -> int:
        """What the contraction path's intermediates hold at most (0 on the gather path)."""
        if not self.contract:
            return 0
        from .contraction import kernel_elements, largest_intermediate, mass_bytes, mass_chunk

        p = self.p
        masses = mass_bytes(p, mass_chunk(p, CONTRACTION_BYTES))  # the masses pass, before the step's contraction
        return max(3 * 8 * largest_intermediate(p, self._first_chunk), masses) + 8 * kernel_elements(p)

    def _contraction_chunk(self) -> int:
        """The most points of the first input one contraction takes (0: not even one fits)."""
        from .contraction import largest_intermediate

        p = self.p
        # beside the step's best and arg rows, and never more than CONTRACTION_BYTES: past that the
        # contraction runs no faster (measured on traffic5d) and only holds more memory
        room = min(self.budget - self.resident - p.n_cells * 8 * 4, CONTRACTION_BYTES)
        total = p.input_counts[0] if p.input_counts else 1
        if 3 * 8 * largest_intermediate(p, 1) > room:
            return 0
        lo, hi = 1, total  # the largest chunk whose intermediates fit: the sizes grow with it
        while lo < hi:
            mid = (lo + hi + 1) // 2
            if 3 * 8 * largest_intermediate(p, mid) <= room:
                lo = mid
            else:
                hi = mid - 1
        return lo

    def _maximise_contracted(self, stage: Stage, t: int) -> tuple[torch.Tensor, ...]:
        """The exhaustive centre step by contraction: every pair's expectation for one automaton
        state at a time, then the first maximum over the actions (the lowest index among ties)."""
        from .contraction import expected_values, mass_chunk, maximise, pair_masses

        p = self.p
        assert isinstance(stage, CentreStage)
        N, A, S = p.n_cells, p.n_actions, stage.S
        best = torch.empty((S, N), dtype=torch.float64, device=p.device)
        arg = torch.empty((S, N), dtype=torch.int64, device=p.device)
        first_live = max(t for t in range(p.spec.horizon) if p.product.layers[t])
        total = p.input_counts[0] if p.input_counts else 1
        start, stop = self.first if self.first is not None else (0, total)
        if t == first_live:  # the masses the truncation drops and the box loses, of every pair once
            t0 = time.perf_counter()
            step = mass_chunk(p, CONTRACTION_BYTES)
            for lo in range(start, stop, step):
                dropped, outside = pair_masses(p, (lo, min(stop, lo + step)))
                self.max_dropped = max(self.max_dropped, dropped)
                self.max_outside = max(self.max_outside, outside)
            self.timings["kernel"] += time.perf_counter() - t0
        rest = A // total  # actions per point of the first input (C order: the first input varies slowest)
        if self.cost is not None:
            return self._choose_contracted(stage, (start, stop), rest)
        for s in range(S):
            best[s] = -math.inf
            for lo in range(start, stop, self._first_chunk):
                hi = min(stop, lo + self._first_chunk)
                fused = maximise(p, stage.W[s], (lo, hi), self.timings)  # the first maximum within the chunk
                if fused is None:  # no layout keeps a cell's actions together: the values whole
                    t1 = time.perf_counter()
                    values = expected_values(p, stage.W[s:s + 1], max_elements=1 << 62, first=(lo, hi))
                    assert values is not None, "the contraction path was chosen for a problem it applies to"
                    self.timings["contraction"] = self.timings.get("contraction", 0.0) + time.perf_counter() - t1
                    fused = values[0].max(dim=1)
                t1 = time.perf_counter()
                m, i = fused
                better = m > best[s]  # strictly: an earlier chunk's (lower) index keeps a tie
                best[s] = torch.where(better, m, best[s])
                arg[s] = torch.where(better, lo * rest + i, arg[s])
                self.timings["maximum"] = self.timings.get("maximum", 0.0) + time.perf_counter() - t1
        return best, arg

    def _choose_contracted(self, stage: Stage, first: tuple[int, int], rest: int
                           ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The exhaustive centre step with a cost, by contraction: every pair's E V and E J for one
        automaton state at a time (the stage's V rows, then its J rows), then :func:`choose_with_cost`
        chunk by chunk of the first input. Lexicographic over several chunks: their best V first (a
        pass of E V alone), so that every chunk admits by the step's best; the least J then wins, the
        earliest chunk among equal J. Long: the two passes share their chunk loop's bookkeeping."""
        from .contraction import expected_values

        p = self.p
        assert isinstance(stage, CentreStage) and self.cost is not None
        N, S = p.n_cells, stage.S // 2
        best = torch.empty((S, N), dtype=torch.float64, device=p.device)
        arg = torch.empty((S, N), dtype=torch.int64, device=p.device)
        j_best = torch.empty((S, N), dtype=torch.float64, device=p.device)
        start, stop = first
        chunks = [(lo, min(stop, lo + self._first_chunk)) for lo in range(start, stop, self._first_chunk)]
        cells = torch.arange(N, device=p.device)
        lagrangian = self.cost.weight > 0
        for s in range(S):
            top = None
            if not lagrangian and len(chunks) > 1:  # the step's best V over every chunk
                top = torch.full((N,), -math.inf, dtype=torch.float64, device=p.device)
                for lo, hi in chunks:
                    v = expected_values(p, stage.W[[s]], max_elements=1 << 62, first=(lo, hi))
                    assert v is not None, "the contraction path was chosen for a problem it applies to"
                    top = torch.maximum(top, v[0].max(dim=1).values)
            for n, (lo, hi) in enumerate(chunks):
                t1 = time.perf_counter()
                both = expected_values(p, stage.W[[s, S + s]], max_elements=1 << 62, first=(lo, hi))
                assert both is not None, "the contraction path was chosen for a problem it applies to"
                acts = torch.arange(lo * rest, hi * rest, device=p.device)
                c = self._costs(cells.repeat_interleave(acts.numel()), acts.repeat(N)).reshape(1, N, -1)
                self.timings["contraction"] = self.timings.get("contraction", 0.0) + time.perf_counter() - t1
                m, i, jm = choose_with_cost(both[:1], both[1:] + c, self.cost, p.spec.horizon,
                                            best=None if top is None else top[None])
                m, i, jm = m[0], lo * rest + i[0], jm[0]
                if n == 0:
                    best[s], arg[s], j_best[s] = m, i, jm
                    continue
                w = self.cost.weight
                better = (m - w * jm > best[s] - w * j_best[s]) if lagrangian else (jm < j_best[s])
                best[s] = torch.where(better, m, best[s])
                j_best[s] = torch.where(better, jm, j_best[s])
                arg[s] = torch.where(better, i, arg[s])
        return best, arg, j_best

    def _costs(self, cells: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """c(ct(q), u) of pairs: read from a table of every pair, built at the first step, where it
        fits COST_TABLE_BYTES (the same at every step: evaluating it again was most of a lexicographic
        DP's extra time on robot2d); else evaluated."""
        p = self.p
        if p.n_cells * p.n_actions * 8 > COST_TABLE_BYTES:
            return p.step_costs(cells, actions)
        if getattr(self, "_cost_table", None) is None:
            every = torch.arange(p.n_cells, device=p.device)
            self._cost_table = p.step_costs(every.repeat_interleave(p.n_actions),
                                            torch.arange(p.n_actions, device=p.device).repeat(p.n_cells))
        return self._cost_table[cells * p.n_actions + actions]

    def _maximise(self, stage: Stage, candidates: torch.Tensor | None, t: int, K: int,
                  preferred: torch.Tensor | None = None,
                  objective: str = "centre") -> tuple[torch.Tensor, ...]:
        if self.contract:
            return self._maximise_contracted(stage, t)
        if objective == "robust" and self.prune:
            assert isinstance(stage, IntervalStage), "the robust objective's stages are interval stages"
            return self._maximise_pruned(stage, candidates, t, K, preferred)
        p = self.p
        N, A = p.n_cells, p.n_actions
        S = stage.S if self.cost is None else stage.S // 2  # with a cost: V's rows, then J's
        best = torch.empty((S, N), dtype=torch.float64, device=p.device)
        arg = torch.empty((S, N), dtype=torch.int64, device=p.device)
        j_best = torch.empty((S, N), dtype=torch.float64, device=p.device) if self.cost is not None else None
        cells_per_chunk = max(1, self._pair_chunk("centre" if objective == "centre" else "interval") // K)
        # the recursion runs backwards: the last layer with a live state comes first
        first_live = max(t for t in range(p.spec.horizon) if p.product.layers[t])
        c_lo, c_hi = self.cells if self.cells is not None else (0, N)
        for lo in range(c_lo, c_hi, cells_per_chunk):
            hi = min(c_hi, lo + cells_per_chunk)
            cells = torch.arange(lo, hi, device=p.device)
            if candidates is None:
                acts = torch.arange(A, device=p.device).repeat(hi - lo)
            else:
                acts = candidates[t, lo:hi].reshape(-1)
            pair_cells = cells.repeat_interleave(K)
            vals = self._pair_values(stage, lo, hi, acts, pair_cells, candidates, t, first_live,
                                     objective).reshape(stage.S, hi - lo, K)
            block = acts.reshape(hi - lo, K)
            if self.cost is not None:
                at_pref = None
                if preferred is not None:
                    pref = preferred[t, :S, lo:hi]
                    at_pref = (block[None, :, :] == pref[:, :, None]).to(torch.int8).argmax(dim=2)
                j = vals[S:] + self._costs(pair_cells, acts).reshape(1, hi - lo, K)
                m, i, jm = choose_with_cost(vals[:S], j, self.cost, p.spec.horizon, at_pref)
                assert j_best is not None
                best[:, lo:hi], j_best[:, lo:hi] = m, jm
                arg[:, lo:hi] = block[torch.arange(hi - lo, device=p.device)[None, :], i]
                continue
            m, i = vals.max(dim=2)  # the first maximum: the lowest candidate index among ties
            if preferred is not None:
                pref = preferred[t, :S, lo:hi]  # (S, cells): each among its cell's candidates
                at = (block[None, :, :] == pref[:, :, None]).to(torch.int8).argmax(dim=2)
                v_pref = vals.gather(2, at[:, :, None])[:, :, 0]
                keep = v_pref >= m - TIE_TOLERANCE
                i = torch.where(keep, at, i)
                m = torch.where(keep, v_pref, m)
            best[:, lo:hi] = m
            arg[:, lo:hi] = block[torch.arange(hi - lo, device=p.device)[None, :], i]
        if j_best is not None:
            return best, arg, j_best
        return best, arg

    def _maximise_pruned(self, stage: IntervalStage, candidates: torch.Tensor | None, t: int, K: int,
                         preferred: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor]:
        """The robust maximisation by branch and bound. The centre kernel's expectation C(a) of the
        same landing values bounds each pair's pessimistic value from above (the centre's
        distribution is one the adversary may pick: docs/objectives.md, "Pruning"), and costs what a
        centre step costs. Per (state, cell) the candidates are evaluated exactly in the order of
        C, in rounds of 1, 2, 4, ..., until no candidate left has C above the best exact value m:
        none of those can exceed m by more than rounding (1e-14). The values are the unpruned
        maximum's. Where actions tie, the lowest candidate index among the evaluated ones is taken
        (C's order decides which are evaluated), and the preferred action (always evaluated) is kept
        within TIE_TOLERANCE as before. Long: one branch-and-bound loop per chunk whose arrays (bounds,
        exact values, the open set) are its state."""
        p = self.p
        N, A = p.n_cells, p.n_actions
        S = stage.S
        dev = p.device
        best = torch.empty((S, N), dtype=torch.float64, device=dev)
        arg = torch.empty((S, N), dtype=torch.int64, device=dev)
        centre = CentreStage(p, stage.W, self.chunk_elems)
        exact_chunk = max(1, self._pair_chunk("interval"))
        cells_per_chunk = max(1, self._pair_chunk("centre") // K)
        first_live = max(t for t in range(p.spec.horizon) if p.product.layers[t])
        minus_inf = torch.tensor(-math.inf, dtype=torch.float64, device=dev)
        for lo in range(0, N, cells_per_chunk):
            hi = min(N, lo + cells_per_chunk)
            C = hi - lo
            cells = torch.arange(lo, hi, device=dev)
            acts = torch.arange(A, device=dev).repeat(C) if candidates is None else candidates[t, lo:hi].reshape(-1)
            pair_cells = cells.repeat_interleave(K)
            if candidates is None and self.use_cache:
                t0 = time.perf_counter()
                k, inside_u, kept_u = p.cache.get_range(lo * A, C * A)
                self.timings["kernel"] += time.perf_counter() - t0
            else:
                k, inside_u, kept_u = self._centre_kernels(pair_cells * A + acts, self.use_cache)
            if candidates is not None or t == first_live:
                self._note_mass(pair_cells, inside_u, kept_u)
            t0 = time.perf_counter()
            upper = centre.values(p, pair_cells, k).reshape(S, C, K)
            self.timings["upper_bound"] = self.timings.get("upper_bound", 0.0) + time.perf_counter() - t0
            exact = torch.full((S, C, K), -math.inf, dtype=torch.float64, device=dev)
            block = acts.reshape(C, K)
            # candidates come sorted; a repeat (overlapping windows) is the same pair: evaluate it once
            done = torch.zeros((C, K), dtype=torch.bool, device=dev)
            done[:, 1:] = block[:, 1:] == block[:, :-1]
            if preferred is not None:
                pref = preferred[t, :S, lo:hi]
                at = (block[None, :, :] == pref[:, :, None]).to(torch.int8).argmax(dim=2)  # (S, C)
                first = torch.zeros((S, C, K), dtype=torch.bool, device=dev)
                first.scatter_(2, at[:, :, None], True)
                want = first.any(dim=0)
            else:
                want = torch.zeros((C, K), dtype=torch.bool, device=dev)
            take = 1
            while True:
                # per (state, cell), the `take` largest upper bounds among the candidates still open
                m = exact.max(dim=2).values  # (S, C)
                open_ = (~done)[None, :, :] & (upper > m[:, :, None])
                if not bool(open_.any()):
                    break
                ranked = torch.where(open_, upper, minus_inf)
                pick = torch.zeros_like(open_)
                if take == 1:  # the first maximum: among equal bounds the lowest candidate index
                    pick.scatter_(2, ranked.argmax(dim=2, keepdim=True), True)
                else:
                    pick.scatter_(2, torch.topk(ranked, min(take, K), dim=2).indices, True)
                want = want | (pick & open_).any(dim=0)
                idx = torch.nonzero((want & ~done).reshape(-1)).reshape(-1)  # flat c * K + k
                for a in range(0, idx.numel(), exact_chunk):
                    part = idx[a:a + exact_chunk]
                    pc, pa = lo + part // K, block.reshape(-1)[part]
                    exact.view(S, -1)[:, part] = stage.values(p, pc, self._interval_kernels(pc, pa))
                done.view(-1)[idx] = True
                self.pruned_evaluated += int(idx.numel())
                want = torch.zeros_like(want)
                take *= 2
            self.pruned_total += C * K
            m, i = exact.max(dim=2)  # the first maximum: the lowest candidate index among ties
            if preferred is not None:
                v_pref = exact.gather(2, at[:, :, None])[:, :, 0]
                keep = v_pref >= m - TIE_TOLERANCE
                i = torch.where(keep, at, i)
                m = torch.where(keep, v_pref, m)
            best[:, lo:hi] = m
            arg[:, lo:hi] = block[torch.arange(C, device=dev)[None, :], i]
        return best, arg

    def _interval_kernels(self, cells: torch.Tensor, acts: torch.Tensor) -> IntervalPairs:
        t0 = time.perf_counter()
        assert self.interval_memo is not None
        k = self.interval_memo.get(cells * self.p.n_actions + acts)
        self.timings["kernel"] += time.perf_counter() - t0
        return k


# ---------------------------------------------------------------------------------------------
# Public entry points


def choose_with_cost(v: torch.Tensor, j: torch.Tensor, rule: CostRule, horizon: int,
                     preferred_at: torch.Tensor | None = None, best: torch.Tensor | None = None
                     ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """One step's choice with a cost, over candidates (last axis) of V and J (each (S, cells, K)):
    (V, index, J) of the chosen candidate. Lexicographic (``rule.weight`` 0): among the candidates
    whose V is within the step's tolerance of the best (``best`` (S, cells) where the candidates are
    a part of the step's: J is inf where none of them is admitted), the least J (the lowest index
    among equal J). Lagrangian (weight w > 0): the largest V - w·J. A preferred candidate (the
    network's proposal) is kept where it is as good as the choice up to TIE_TOLERANCE."""
    if rule.weight > 0:
        score = v - rule.weight * j
        top, i = score.max(dim=2)
        if preferred_at is not None:
            keep = score.gather(2, preferred_at[:, :, None])[:, :, 0] >= top - TIE_TOLERANCE
            i = torch.where(keep, preferred_at, i)
    else:
        top = v.max(dim=2).values if best is None else best
        ok = v >= (top - rule.step_tolerance(horizon))[:, :, None]
        least, i = torch.where(ok, j, torch.full_like(j, math.inf)).min(dim=2)
        if preferred_at is not None:
            j_pref = j.gather(2, preferred_at[:, :, None])[:, :, 0]
            keep = ok.gather(2, preferred_at[:, :, None])[:, :, 0] & (
                j_pref <= least + TIE_TOLERANCE * (1 + least.abs()))
            i = torch.where(keep, preferred_at, i)
    chosen_j = j.gather(2, i[:, :, None])[:, :, 0]
    if rule.weight == 0 and best is not None:  # none of these candidates admitted: none may win a later merge
        chosen_j = torch.where(ok.any(dim=2), chosen_j, torch.full_like(chosen_j, math.inf))
    return v.gather(2, i[:, :, None])[:, :, 0], i, chosen_j


def synthesize(model: Model, spec: Spec, mode: str = "exhaustive", *, candidates: np.ndarray | None = None,
               preferred: np.ndarray | None = None, device: str = "cpu", max_memory: int | None = None,
               progress: Progress | None = None, problem: Problem | None = None,
               objective: str = "centre", cluster: Any = None, cost: CostRule | None = None) -> SynthesisResult:
    """Synthesize a controller by the DP on the product.

    ``mode="exhaustive"`` searches every input grid point; ``mode="local"`` searches ``candidates``,
    an integer array (H, cells, K) of flat input-grid indices per (t, cell). ``preferred`` (optional,
    local only), an integer array (H, S, cells) with S at least the widest layer's live states, names
    one candidate per (t, state, cell) that is kept unless another is better by more than
    ``TIE_TOLERANCE`` (the NN's proposal, so that the controller stays learnable). ``objective``:
    ``"centre"`` maximises V (the paper's method), ``"robust"`` the sound bound V_lo
    (docs/objectives.md). ``max_memory`` is the budget in bytes (default: half of the available
    memory). Pass a ``problem`` (from :class:`Problem`) to reuse its transition cache across calls,
    and a ``cluster`` (an open :class:`~nnsynth_spec.cluster.Cluster`) to shard each step over Ray.
    ``cost`` (a :class:`CostRule`, for a model with a cost) weighs the expected cost-to-go J too
    (docs/objectives.md, "Cost"); the result carries J.
    """
    if mode not in MODES:
        raise ValueError(f"synthesize: mode must be one of {', '.join(MODES)}, not {mode!r}")
    if objective not in OBJECTIVES:
        raise ValueError(f"synthesize: objective must be one of {', '.join(OBJECTIVES)}, not {objective!r}")
    problem = problem or Problem(model, spec, device)
    cand = None
    if mode == "local":
        if candidates is None:
            raise ValueError("synthesize: mode='local' needs candidates (H, cells, K)")
        cand = torch.as_tensor(np.sort(np.asarray(candidates), axis=-1), dtype=torch.int64, device=problem.device)
        expected = (spec.horizon, problem.n_cells)
        if cand.ndim != 3 or tuple(cand.shape[:2]) != expected:
            raise ValueError(f"synthesize: candidates must have shape (H={expected[0]}, cells={expected[1]}, K)")
        if cand.numel() and (int(cand.min()) < 0 or int(cand.max()) >= problem.n_actions):  # none when H = 0
            raise ValueError(f"synthesize: candidate indices must lie in 0 .. {problem.n_actions - 1}")
    pref = None
    if preferred is not None:
        if cand is None:
            raise ValueError("synthesize: preferred actions need mode='local' and candidates")
        pref = torch.as_tensor(np.asarray(preferred), dtype=torch.int64, device=problem.device)
        widest = max([len(layer) for layer in problem.product.layers[:spec.horizon]] + [1])
        if (pref.ndim != 3 or pref.shape[0] != spec.horizon or pref.shape[1] < widest
                or pref.shape[2] != problem.n_cells):
            raise ValueError(f"synthesize: preferred must have shape (H={spec.horizon}, S>={widest}, "
                             f"cells={problem.n_cells})")
        if not bool((cand[:, None, :, :] == pref[:, :, :, None]).any(dim=3).all()):
            raise ValueError("synthesize: every preferred action must be among its cell's candidates")
    _check_cost_rule(model, cost, objective, cluster)
    if cluster is not None:  # each step's maximisation sharded over a Ray cluster (nnsynth_spec.cluster)
        from .sharded_synthesis import ShardedRun

        result = ShardedRun(problem, max_memory, progress, cluster).solve(cand, mode, pref, objective)
    else:
        run = _Run(problem, max_memory, progress)
        run.cost = cost
        result = run.solve(cand, mode, pref, objective)
    if cand is not None:
        result.candidates = cand.cpu().numpy()
    return result


def _check_cost_rule(model: Model, cost: CostRule | None, objective: str, cluster: Any) -> None:
    if cost is None:
        return
    if model.cost is None:
        raise ValueError("synthesize: a cost rule needs a model with a cost")
    if objective != "centre":
        raise ValueError("synthesize: a cost is weighed by the centre objective's DP only")
    if cluster is not None:
        raise ValueError("synthesize: a cost is not yet weighed on a cluster")


def window_candidates(input_counts: Sequence[int], centre: np.ndarray, size: int | Sequence[int]) -> np.ndarray:
    """Candidate sets of ``size`` grid points per input dimension around flat action indices
    ``centre`` (any shape), shifted to lie inside U: shape ``centre.shape + (Π size,)``, sorted.
    This is Project-by-Synth's I x I window (the paper's 4, 16, 49, 100 local actions)."""
    counts = np.asarray(input_counts)
    sizes = np.broadcast_to(np.asarray(size), counts.shape)
    if np.any(sizes < 1) or np.any(sizes > counts):
        raise ValueError(f"window_candidates: sizes must lie in 1 .. {counts.tolist()}, got {sizes.tolist()}")
    idx = unravel(np.asarray(centre), counts)  # (..., m)
    start = np.clip(idx - (sizes - 1) // 2, 0, counts - sizes)
    offsets = np.stack(np.unravel_index(np.arange(int(np.prod(sizes))), tuple(sizes)), axis=-1)  # (K, m)
    points = start[..., None, :] + offsets  # (..., K, m)
    flat = np.ravel_multi_index(tuple(np.moveaxis(points, -1, 0)), tuple(counts))
    return np.sort(flat, axis=-1)
