"""The expected cost J of a fixed controller (docs/objectives.md, "Cost"): the abstraction's value and a
sound enclosure, with no synthesis code (the certificate and ``verify`` read it).

The cost-to-go of a controller Ψ on the product, for live states s of layer t:

    J_H = 0,   J_t(q, s) = c(q, Ψ(t, s, q)) + E_{q' ~ T(· | q, Ψ)}  max over letters v of q'  J_{t+1}(q', δ(s, v))

and 0 at both sinks: once the specification is decided (met for good, or failed, which leaving the
box and the truncated mass count as) the run is over and nothing more is spent. A cell whose
letters differ takes the costliest, as V takes the least.

- ``centre``: the abstraction's J, with c at the cell's centre and the centre kernel (what the
  lexicographic DP minimises).
- ``interval``: per cell an enclosure [J_lo, J_hi] of the expected cost from every x_0 in the cell:
  c enclosed over the cell by interval arithmetic, and the extreme expectation over every
  distribution the interval kernel allows (the ordering algorithm), where the failure mass — the
  box left (cost 0 from then on) or the truncated tail (which may land anywhere) — is given the
  costliest (for J_hi) or cheapest (for J_lo) the remaining steps can be: (H - 1 - t)·max(c_hi, 0)
  and (H - 1 - t)·min(c_lo, 0) over the box and the input grid.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np
import torch

from .bellman import IntervalStage, Problem, Recursion, _adversarial, _costliest, _per_source
from .interval import Interval, enclose
from .product_abstraction import ProductAbstraction

Progress = Callable[[str, int, int], None]
KINDS = ("centre", "interval")
COST_SLACK = 1e-12  # outward rounding of the enclosure, relative to its magnitude


@dataclass(frozen=True)
class CostEvaluation:
    """J per init cell of a fixed controller: ``j_init`` (centre), or ``j_lo``/``j_hi`` (interval)."""

    kind: str
    j_init: np.ndarray | None = None
    j_lo: np.ndarray | None = None
    j_hi: np.ndarray | None = None

    @property
    def values(self) -> np.ndarray:
        """The centre J per cell."""
        assert self.j_init is not None, "a centre evaluation has values"
        return self.j_init

    @property
    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """(J_lo, J_hi) per cell."""
        assert self.j_lo is not None and self.j_hi is not None, "an interval evaluation has bounds"
        return self.j_lo, self.j_hi


def average(values: np.ndarray, init_mask: np.ndarray, weights: np.ndarray | None = None) -> float:
    """The mean over the init cells, as V_avg takes it (a non-uniform grid: by its grid cells)."""
    if weights is not None:
        return float(np.dot(weights, values) / weights.sum())
    return float(np.asarray(values)[np.asarray(init_mask, dtype=bool)].mean())


def cost_enclosure(ab: ProductAbstraction, cells: np.ndarray, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(lo, hi) of c(x, u) over each source cell (x anywhere in it, u the action's grid point)."""
    m = ab.model
    assert m.cost is not None, "cost_enclosure: the model declares no cost"
    lo, hi = ab.source_bounds()
    u = ab.actions[actions]
    env = {s.name: Interval(lo[cells, i], hi[cells, i]) for i, s in enumerate(m.states)}
    for j, v in enumerate(m.inputs):
        env[v.name] = Interval.point(u[:, j])
    iv = enclose(m.cost, env, m.constant_values)
    return (np.broadcast_to(np.asarray(iv.lo, dtype=np.float64), cells.shape).copy(),
            np.broadcast_to(np.asarray(iv.hi, dtype=np.float64), cells.shape).copy())


def cost_range(ab: ProductAbstraction) -> tuple[float, float]:
    """The least and the largest c over the box and the input grid, enclosed (for the failure mass)."""
    m = ab.model
    assert m.cost is not None
    lo, hi = ab.source_bounds()
    env = {s.name: Interval.of(float(lo[:, i].min()), float(hi[:, i].max())) for i, s in enumerate(m.states)}
    for j, v in enumerate(m.inputs):
        env[v.name] = Interval.of(float(ab.actions[:, j].min()), float(ab.actions[:, j].max()))
    iv = enclose(m.cost, env, m.constant_values)
    return float(np.min(iv.lo)), float(np.max(iv.hi))


def cost_to_go(ab: ProductAbstraction, controller: Sequence[np.ndarray], kind: str = "centre", *,
               problem: Problem | None = None, max_memory: int | None = None, device: str = "cpu",
               progress: Progress | None = None, memo: dict | None = None) -> CostEvaluation:
    """J of the fixed controller (see the module docstring). Long: one backward loop whose rows are
    the centre J, or the enclosure's two ends side by side."""
    if kind not in KINDS:
        raise ValueError(f"cost_to_go: kind must be 'centre' or 'interval', not {kind!r}")
    if ab.model.cost is None:
        raise ValueError("cost_to_go: the model declares no cost")
    p = problem if problem is not None else Problem(ab.model, ab.spec, device, abstraction=ab)
    run = Recursion(p, max_memory, progress)
    H, N = ab.spec.horizon, p.n_cells
    operator = "centre" if kind == "centre" else "interval"
    chunk = run._pair_chunk(operator)
    memo = {} if memo is None else memo
    c_min, c_max = cost_range(ab) if kind == "interval" else (0.0, 0.0)
    rows = len(p.product.layers[H]) + 2
    hi_next = torch.zeros((rows, N), dtype=torch.float64, device=p.device)
    lo_next = torch.zeros_like(hi_next)
    cells = np.arange(N)
    for t in range(H - 1, -1, -1):
        layer = p.product.layers[t]
        S = len(layer)
        hi_t = torch.zeros((S + 2, N), dtype=torch.float64, device=p.device)
        lo_t = torch.zeros_like(hi_t)
        if S:
            psi = run.fixed_layer(controller, t, S)
            w_hi = torch.stack([_costliest(hi_next, p.tables[(t, s)], p.owner) for s in layer])
            if kind == "centre":
                e = run.fixed_values(run.stage(w_hi, "centre"), psi, "centre", chunk, memo, (0, N))
                c = torch.stack([p.step_costs(torch.arange(N, device=p.device), psi[r]) for r in range(S)])
                hi_t[:S] = c + e
            else:
                steps = H - 1 - t  # what the failure mass may still spend
                top, bottom = steps * max(c_max, 0.0), steps * min(c_min, 0.0)
                w_lo = torch.stack([_adversarial(lo_next, p.tables[(t, s)], p.owner) for s in layer])
                # the ordering algorithm minimises with failure worth 0: shift so that failure is the
                # extreme the bound needs (top for J_hi, bottom for J_lo)
                e_hi = top - run.fixed_values(IntervalStage(p, (top - w_hi).clamp(min=0.0), "interval"), psi,
                                              "interval", chunk, memo, (0, N))
                e_lo = bottom + run.fixed_values(IntervalStage(p, (w_lo - bottom).clamp(min=0.0), "interval"), psi,
                                                 "interval", chunk, memo, (0, N))
                psi_np = psi.cpu().numpy()
                for r in range(S):
                    c_lo, c_hi = cost_enclosure(ab, cells, psi_np[r])
                    j_hi = torch.as_tensor(c_hi, device=p.device) + e_hi[r]
                    j_lo = torch.as_tensor(c_lo, device=p.device) + e_lo[r]
                    hi_t[r] = j_hi + COST_SLACK * (1 + j_hi.abs())
                    lo_t[r] = j_lo - COST_SLACK * (1 + j_lo.abs())
        hi_next, lo_next = hi_t, lo_t
        run.progress("cost step", H - t, H)
    j_hi_init = _per_source(p, _costliest(hi_next, p.initial_table, p.owner), "amax").cpu().numpy()
    if kind == "centre":
        return CostEvaluation("centre", j_init=j_hi_init)
    j_lo_init = _per_source(p, _adversarial(lo_next, p.initial_table, p.owner)).cpu().numpy()
    return CostEvaluation("interval", j_lo=j_lo_init, j_hi=j_hi_init)
