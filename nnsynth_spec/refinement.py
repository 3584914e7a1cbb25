"""Synthesis on the grid the certificate needs: the model's grid refined K times per dimension
(one action per fine cell), for K = 1, 2, 4, ... until the sound bound meets the threshold or the
next grid would pass the cell budget or the memory budget (docs/objectives.md).

:func:`refine_until_certified` runs the synthesis and the interval bound per level and returns the
last level's result with the bound already computed, so that the certificate does not derive it
twice. The Monte Carlo run and the margin belong to the certificate (:mod:`nnsynth_spec.certificate`).
"""

from __future__ import annotations

import contextlib
import time
from dataclasses import dataclass, field
from typing import Any, Callable, ContextManager, Sequence

import numpy as np

from .abstraction import refined
from .bound import interval_bound
from .diagnostics import ResourceError
from .engine import Problem
from .limits import MAX_REFINE, plan_run
from .model import Model
from .product_abstraction import ProductAbstraction
from .spec import Spec
from .synthesis import synthesize

DEFAULT_MAX_CELLS = 10_000  # --refine auto refines no further than this many cells (--max-cells)


def auto_levels(model: Model, max_cells: int = DEFAULT_MAX_CELLS) -> list[int]:
    """The refinements ``--refine auto`` tries in turn: 1, 2, 4, ... while the grid keeps within
    ``max_cells`` cells (1 always)."""
    n = len(model.states)
    levels = [1]
    while levels[-1] * 2 <= MAX_REFINE and model.n_cells * (levels[-1] * 2) ** n <= max_cells:
        levels.append(levels[-1] * 2)
    return levels


@dataclass
class Refined:
    """The chosen level: its result, grid, abstraction and bound, and what every level measured."""

    result: Any
    refine: int
    model: Model
    spec: Spec
    abstraction: ProductAbstraction
    bound: tuple[np.ndarray, np.ndarray, float]  # (V_lo, plain, seconds)
    tried: list[dict] = field(default_factory=list)
    stopped_by: str = ""

    @property
    def summary(self) -> dict:
        return {"tried": self.tried, "stopped_by": self.stopped_by}


def refine_until_certified(model: Model, spec: Spec, levels: Sequence[int], *, mode: str = "guided",
                           objective: str = "centre", device: str = "cpu", max_memory: int | None = None,
                           budget: int | None = None, plan: dict | None = None,
                           progress: Callable[[str, int, int], None] | None = None,
                           phase: Callable[[str], ContextManager] | None = None,
                           on_problem: Callable[[Problem], None] | None = None, **options: Any) -> Refined:
    """Synthesise on ``refined(model, spec, K)`` for each K of ``levels`` in turn, stopping at the
    first whose V_lo (avg, or min for ``everywhere``) meets p. ``mode`` is guided, exhaustive or
    local; ``options`` go to the synthesis. With ``budget`` (bytes) each level after the first is
    planned first (``plan``: plan_run's keyword arguments) and a refusal ends the refinement."""
    phase = phase or (lambda name: contextlib.nullcontext())
    p, everywhere = spec.threshold.p, spec.threshold.everywhere
    tried: list[dict] = []
    chosen: Refined | None = None
    stopped_by = "--refine" if len(levels) == 1 else f"the cell budget ({model.n_cells * levels[-1] ** len(model.states)} cells at K = {levels[-1]})"
    for level, K in enumerate(levels):
        fine_model, fine_spec = refined(model, spec, K)
        if level > 0 and budget is not None:
            try:
                plan_run(fine_model, fine_spec, budget, **(plan or {}))
            except ResourceError as exc:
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
            v_lo, plain = interval_bound(ab, getattr(result, "result", result).controller, progress, max_memory)
            seconds = time.perf_counter() - t0
        del problem  # its tables and transition cache before the next level (limits.plan_run)
        mask = ab.init_mask
        measured = float(v_lo[mask].min() if everywhere else v_lo[mask].mean())
        tried.append({"refine": K, "cells": int(fine_model.n_cells), "v_lo": measured,
                      "seconds": float(getattr(result, "seconds", 0.0)) + seconds})
        chosen = Refined(result, K, fine_model, fine_spec, ab, (v_lo, plain, seconds))
        if measured >= p:
            stopped_by = "certified" if len(levels) > 1 else stopped_by
            break
    assert chosen is not None
    chosen.tried, chosen.stopped_by = tried, stopped_by
    return chosen
