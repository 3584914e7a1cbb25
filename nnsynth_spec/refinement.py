"""Synthesis on the grid the certificate needs (docs/objectives.md): uniformly, the model's grid
refined K times per dimension (one action per fine cell), for K = 1, 2, 4, ... until the sound bound
meets the threshold or the next grid would pass the cell budget or the memory budget; adaptively,
leaves over the finest such grid, split where the bound falls short of the abstraction's value.

:func:`refine_until_certified` runs the synthesis and the interval bound per level and returns the
last level's result with the bound already computed, so that the certificate does not derive it
twice. The Monte Carlo run and the margin belong to the certificate (:mod:`nnsynth_spec.certificate`).
"""

from __future__ import annotations

import contextlib
import dataclasses
import time
from typing import Any, Callable, ContextManager, Sequence

import numpy as np

from .abstraction import refined
from .bellman import Problem
from .bound import interval_bound
from .diagnostics import ResourceError
from .document import RefinementLevel
from .guide import GuidedResult
from .limits import DEFAULT_MAX_CELLS, auto_levels, cells_span, plan_run
from .model import Model
from .product_abstraction import Leaves, build_abstraction
from .spec import Spec
from .synthesis import IntervalBound, Outcome, best_of, synthesize


def refine_until_certified(model: Model, spec: Spec, levels: Sequence[int], *, mode: str = "guided",
                           objective: str = "centre", device: str = "cpu", max_memory: int | None = None,
                           budget: int | None = None, plan: dict | None = None,
                           progress: Callable[[str, int, int], None] | None = None,
                           phase: Callable[[str], ContextManager] | None = None,
                           on_problem: Callable[[Problem], None] | None = None, **options: Any) -> Outcome:
    """Synthesise on ``refined(model, spec, K)`` for each K of ``levels`` in turn, stopping at the
    first whose V_lo (avg, or min for ``everywhere``) meets p. ``mode`` is guided, exhaustive or
    local; ``options`` go to the synthesis. With ``budget`` (bytes) each refined level is planned
    first (``plan``: plan_run's keyword arguments): a refusal of the first level is the run's error
    (with the model file's position), of a later one the end of the refinement."""
    phase = phase or (lambda name: contextlib.nullcontext())
    p, everywhere = spec.threshold.p, spec.threshold.everywhere
    tried: list[RefinementLevel] = []
    chosen: Outcome | None = None
    stopped_by = ("--refine" if len(levels) == 1
                  else f"the cell budget ({model.n_cells * levels[-1] ** len(model.states)} cells at K = {levels[-1]})")
    for level, K in enumerate(levels):
        fine_model, fine_spec = refined(model, spec, K)
        if K > 1 and budget is not None:
            try:  # the refined grid's synthesis and bound must fit the budget too
                plan_run(fine_model, fine_spec, budget, **(plan or {}))
            except ResourceError as exc:
                if level == 0:  # the grid asked for (--refine K) does not fit: before any work, and
                    # pointing at the model file's grid (the refined model's spans are of its own text)
                    raise type(exc)(exc.message + f" (on the grid refined {K}x)", cells_span(model), code=exc.code,
                                    hint=exc.hint) from None
                stopped_by = f"the memory budget at K = {K} ({exc.message})"
                break
        where = "" if K == 1 else f" (grid refined {K}x: {fine_model.n_cells} cells)"
        with phase("abstraction and automaton" + where):
            problem = Problem(fine_model, fine_spec, device)
            if on_problem is not None:
                on_problem(problem)
        with phase("synthesis" + where):
            result = synthesize(fine_model, fine_spec, mode, device=device, max_memory=max_memory,
                                progress=progress, problem=problem, objective=objective, **options)
        with phase("interval bound" + where):
            t0 = time.perf_counter()
            ab = problem.abstraction
            v_lo, plain = interval_bound(ab, best_of(result).controller, progress, max_memory, device=device,
                                         cluster=options.get("cluster"))
            seconds = time.perf_counter() - t0
        del problem  # its tables and transition cache before the next level (limits.plan_run)
        mask = ab.init_mask
        measured = float(v_lo[mask].min() if everywhere else v_lo[mask].mean())
        tried.append(RefinementLevel(refine=K, cells=int(fine_model.n_cells), v_lo=measured,
                                     seconds=float(result.seconds) + seconds, leaves=None))
        chosen = Outcome(fine_model, fine_spec, result, K, ab, IntervalBound(v_lo, plain, seconds))
        if measured >= p:
            stopped_by = "certified" if len(levels) > 1 else stopped_by
            break
    assert chosen is not None
    return dataclasses.replace(chosen, tried=tuple(tried), stopped_by=stopped_by)


# ---------------------------------------------------------------------------------------------
# Adaptive refinement: a non-uniform grid of leaves over the finest lattice


SPLIT_SHARE = 0.5  # each round splits the leaves that hold this share of the gap, largest first


def finest_level(model: Model, max_cells: int = DEFAULT_MAX_CELLS) -> int:
    """The finest lattice adaptive refinement may reach: the last level of :func:`auto_levels`."""
    return auto_levels(model, max_cells)[-1]


def expand(controller: Sequence[np.ndarray], owner: np.ndarray) -> tuple[np.ndarray, ...]:
    """A controller of leaves as one of the lattice's cells: each cell acts as its leaf."""
    return tuple(np.asarray(psi)[:, owner] for psi in controller)


def choose_splits(leaves: Leaves, gap: np.ndarray, room: int, n: int) -> np.ndarray:
    """The leaves to split: largest gap first, until they hold SPLIT_SHARE of the whole gap, within
    ``room`` more leaves (a split adds 2^n - 1); only leaves larger than one lattice cell."""
    order = np.argsort(-gap, kind="stable")
    order = order[(leaves.size[order] > 1) & (gap[order] > 0)]
    if order.size == 0 or room < 2 ** n - 1:
        return order[:0]
    most = room // (2 ** n - 1)
    total = float(gap[order].sum())
    reach = int(np.searchsorted(np.cumsum(gap[order]), SPLIT_SHARE * total) + 1)
    return order[:max(1, min(most, reach))]


def adaptive_refine(model: Model, spec: Spec, *, max_cells: int = DEFAULT_MAX_CELLS, mode: str = "guided",
                    objective: str = "centre", device: str = "cpu", max_memory: int | None = None,
                    progress: Callable[[str, int, int], None] | None = None,
                    phase: Callable[[str], ContextManager] | None = None,
                    on_problem: Callable[[Problem], None] | None = None, criterion: str = "spread",
                    **options: Any) -> Outcome:
    """Synthesise on leaves over the finest lattice (:func:`finest_level`), starting from the
    model's own cells and splitting, round by round, the leaves whose lattice cells' bounds fall
    furthest below the best of their leaf (``criterion="spread"``, the default: one action serves
    the leaf's cells unequally; summed over the leaf's init cells, its share of V_lo avg), or where
    the abstraction's value V exceeds V_lo most (``"gap"``), until V_lo meets p, no leaf can split,
    or the leaves would pass ``max_cells``. The certificate's grid is the lattice: the controller acts
    per leaf, and its bound is the lattice's, which is what the returned
    :class:`~nnsynth_spec.synthesis.Outcome` carries. Long: one loop whose round state (leaves,
    bounds, the best result) carries from round to round."""
    from .bound import evaluate  # the centre V of a controller, per leaf
    from .engine import SynthesisResult

    phase = phase or (lambda name: contextlib.nullcontext())
    finest = finest_level(model, max_cells)
    lattice_model, lattice_spec = refined(model, spec, finest)
    with phase(f"lattice (grid refined {finest}x: {lattice_model.n_cells} cells)"):
        lattice = build_abstraction(lattice_model, lattice_spec)
    leaves = Leaves.coarsest(lattice.grid, finest)
    p, everywhere = spec.threshold.p, spec.threshold.everywhere
    mask = lattice.init_mask
    n = lattice.grid.dim
    tried: list[RefinementLevel] = []
    stopped_by = ""
    while True:
        t_level = time.perf_counter()
        where = f" ({leaves.n_leaves} leaves)"
        ab = dataclasses.replace(lattice, leaves=leaves)
        with phase("abstraction" + where):
            problem = Problem(lattice_model, lattice_spec, device, abstraction=ab)
            if on_problem is not None:
                on_problem(problem)
        with phase("synthesis" + where):
            result = synthesize(lattice_model, lattice_spec, mode, device=device, max_memory=max_memory,
                                progress=progress, problem=problem, objective=objective, **options)
        best = best_of(result)
        with phase("interval bound" + where):
            t0 = time.perf_counter()
            controller = expand(best.controller, leaves.owner)
            cluster = options.get("cluster")
            v_lo, plain = interval_bound(lattice, controller, progress, max_memory, device=device, cluster=cluster)
            # V on the certificate's grid
            v_lattice = evaluate(lattice, controller, "centre", device=device, cluster=cluster).v_init
            bound_s = time.perf_counter() - t0
        measured = float(v_lo[mask].min() if everywhere else v_lo[mask].mean())
        tried.append(RefinementLevel(refine=finest, cells=int(lattice.n_cells), v_lo=measured,
                                     seconds=time.perf_counter() - t_level, leaves=leaves.n_leaves))
        v_leaf = best.v_init if objective == "centre" else evaluate(ab, best.controller, "centre").v_init
        del problem
        if measured >= p:
            stopped_by = "certified"
            break
        if criterion == "spread":
            # how far each lattice cell's bound falls below the best of its leaf: one action fits
            # the leaf's cells unequally
            best_in_leaf = np.full(leaves.n_leaves, -np.inf)
            np.maximum.at(best_in_leaf, leaves.owner, np.where(mask, v_lo, -np.inf))
            short = np.where(mask, best_in_leaf[leaves.owner] - v_lo, 0.0)
        else:
            # the gap of each lattice cell, V of its leaf less its bound, summed per leaf over init
            short = np.where(mask, np.clip(v_leaf[leaves.owner] - v_lo, 0, None), 0.0)
        gap = np.bincount(leaves.owner, weights=short, minlength=leaves.n_leaves)
        chosen = choose_splits(leaves, gap, max_cells - leaves.n_leaves, n)
        if chosen.size == 0:
            stopped_by = ("the finest lattice (every leaf with a gap is one lattice cell)"
                          if leaves.n_leaves + 2 ** n - 1 <= max_cells
                          else f"the cell budget (--max-cells {max_cells})")
            break
        leaves = leaves.split(lattice.grid, chosen)
    # the result on the certificate's grid: the controller per lattice cell, V there
    cand = getattr(best, "candidates", None)
    on_lattice = dataclasses.replace(
        best, cells=int(lattice.n_cells), v_init=v_lattice, init_mask=mask, controller=controller,
        candidates=None if cand is None else np.asarray(cand)[:, leaves.owner], weights=None)
    if isinstance(result, GuidedResult):  # the same history, the best round on the lattice
        result = dataclasses.replace(result, result=on_lattice)
    else:
        result = on_lattice
    assert isinstance(on_lattice, SynthesisResult)
    return Outcome(lattice_model, lattice_spec, result, finest, lattice, IntervalBound(v_lo, plain, bound_s),
                   tuple(tried), stopped_by)
