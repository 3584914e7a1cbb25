"""Policy evaluation for certificates: the centre values of a fixed controller and the sound interval
bound V_lo (docs/certificate.md, derivation 2), with no synthesis code.

Both read only the model, the spec, the labels, the product and the kernel. For a fixed controller Ψ
the centre evaluation is the abstraction's value V: the mean ``f(ct(q), Ψ)``, the exact truncated
normal-CDF windows of the kernel, the same recursion as the engine (a cross-check of the engine).

The interval bound encloses ``f(x, Ψ(t, s, q))`` over the whole cell q by interval arithmetic; per
dimension every cell's probability then lies in [lo, hi] (:func:`kernel.interval_window_probabilities`),
their products bound the joint probability, and a *failure* successor of value 0 takes the mass that
leaves the state box or lands outside the window (at most ``1 - Π inside_lo + 1 - Π (1 - tail)``).
The pessimistic value of the interval Markov chain is found by the ordering algorithm: from the lower
bounds, the remaining mass goes to the successors of least value first, each up to its upper bound.
``V_lo(q) <= Pr(x_0 ⊨ φ)`` for every x_0 in q; the feasible set holds the centre's truncated
distribution, so ``V_lo <= V`` as well. The plain bound ``Σ P_lo · V`` is kept as a cross-check that
must never exceed it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np
import torch

from .abstraction import Labelling, UniformGrid, init_cells, label_cells, regridded
from .automaton import Automaton, to_automaton
from .gp import GPError, of_model as gp_of_model
from .interval import Interval, enclose
from .kernel import Window, interval_window_probabilities, window_probabilities
from .limits import check_refine
from .model import Model, grid_count
from .product import Product
from .spec import Spec

Progress = Callable[[str, int, int], None]

# Subtracted from every layer of V_lo: float64 sums of a few thousand products carry errors near
# 1e-14; this keeps the bound below the exact value of its own arithmetic.
ROUNDING_SLACK = 1e-12
CHUNK_ELEMENTS = 1 << 22  # successors held at once (B x K): about 32 MiB per float64 array


@dataclass(frozen=True)
class Abstraction:
    """The grid, labels, automaton and product of a model and a spec, built without the engine."""

    model: Model
    spec: Spec
    grid: UniformGrid
    labelling: Labelling
    automaton: Automaton
    product: Product
    init_mask: np.ndarray
    window: Window
    tables: dict[tuple[int, int], np.ndarray]
    initial_table: np.ndarray
    gp: GPError | None = None

    @classmethod
    def build(cls, model: Model, spec: Spec, gp: GPError | None = None) -> "Abstraction":
        """``gp``: the model's error (default: fitted from its ``error gp`` file, if it has one)."""
        gp = gp if gp is not None else gp_of_model(model)
        grid = UniformGrid.of(model)
        labelling = label_cells(grid, spec)
        automaton = to_automaton(spec)
        product = Product.build(automaton, spec.horizon, labelling)
        tables = {(t, s): product.successor_table(labelling, t, s)
                  for t in range(spec.horizon) for s in product.layers[t]}
        window = Window.of(model, None if gp is None else gp.max_variance)
        return cls(model, spec, grid, labelling, automaton, product, init_cells(spec, labelling),
                   window, tables, product.initial_table(labelling), gp)

    @property
    def n_cells(self) -> int:
        return self.grid.n_cells


@dataclass(frozen=True)
class Evaluation:
    """Values of a fixed controller: ``values[t]`` (rows: live states of layer t, then the accepting
    and the rejecting sink), ``v_init`` per cell; for the interval bound also ``plain_init``, the
    Σ P_lo·V cross-check."""

    values: tuple[np.ndarray, ...]
    v_init: np.ndarray
    plain_init: np.ndarray | None = None


def _actions(model: Model) -> np.ndarray:
    axes = [model.input_points(j) for j in range(len(model.inputs))]
    mesh = np.meshgrid(*axes, indexing="ij")
    return np.stack([g.reshape(-1) for g in mesh], axis=1)  # (A, m), C order like the engine


def _successors(start: torch.Tensor, widths: Sequence[int], counts: Sequence[int]) -> tuple[torch.Tensor, torch.Tensor]:
    """Flat cell numbers (B, Π W) of every window cell and whether it lies in the grid."""
    B = start.shape[0]
    flat = torch.zeros((B, 1), dtype=torch.int64)
    ok = torch.ones((B, 1), dtype=torch.bool)
    for i, (w, n) in enumerate(zip(widths, counts)):
        j = start[:, i:i + 1] + torch.arange(w)[None, :]
        flat = (flat[:, :, None] * n + j.clamp(max=n - 1)[:, None, :]).reshape(B, -1)
        ok = (ok[:, :, None] & (j < n)[:, None, :]).reshape(B, -1)
    return flat, ok


def _outer(parts: Sequence[torch.Tensor]) -> torch.Tensor:
    out = torch.ones((parts[0].shape[0], 1), dtype=parts[0].dtype)
    for p in parts:
        out = (out[:, :, None] * p[:, None, :]).reshape(out.shape[0], -1)
    return out


def _adversarial(v_next: np.ndarray, table: np.ndarray) -> np.ndarray:
    """min over the letters a cell may have of the next layer's value (N,)."""
    return v_next[table, np.arange(table.shape[0])[:, None]].min(axis=1)


class _Evaluator:
    def __init__(self, ab: Abstraction, kind: str) -> None:
        self.ab, self.kind = ab, kind
        self.actions = _actions(ab.model)
        self.f = ab.model.dynamics_numpy()
        self.lo, self.hi = ab.grid.bounds()
        self.centres = ab.grid.centres()
        self.counts = [int(c) for c in ab.window.counts]

    def means(self, cells: np.ndarray, actions: np.ndarray
              ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None, torch.Tensor | None]:
        """The mean (point) or its enclosure over the cell (interval): (B, n) lower and upper ends;
        with a GP error also the standard deviations' lower and upper ends (else None)."""
        m, gp = self.ab.model, self.ab.gp
        u = self.actions[actions]
        base = np.asarray(m.std, dtype=np.float64)
        if self.kind == "centre":
            x = self.centres[cells]
            mean = self.f(x, u)
            sd = None
            if gp is not None:
                mu, var = gp.predict(torch.as_tensor(np.concatenate([x, u], axis=1), dtype=torch.float64))
                mean = mean + mu.numpy()
                sd = torch.sqrt(torch.as_tensor(base ** 2) + var)
            mean = torch.as_tensor(mean, dtype=torch.float64)
            return mean, mean, sd, sd
        env = {s.name: Interval(self.lo[cells, i], self.hi[cells, i]) for i, s in enumerate(m.states)}
        env.update({v.name: Interval.point(u[:, j]) for j, v in enumerate(m.inputs)})
        ivs = [enclose(eq.expr, env, m.constant_values) for eq in m.dynamics]
        lo = np.stack([np.broadcast_to(iv.lo, cells.shape) for iv in ivs], axis=1)
        hi = np.stack([np.broadcast_to(iv.hi, cells.shape) for iv in ivs], axis=1)
        s_lo = s_hi = None
        if gp is not None:
            # μ_g and σ_g enclosed over the cell (the input a point): gp.GPError.enclose
            g_lo, g_hi, sd_lo, sd_hi = gp.enclose(np.concatenate([self.lo[cells], u], axis=1),
                                                  np.concatenate([self.hi[cells], u], axis=1))
            lo, hi = np.nextafter(lo + g_lo, -np.inf), np.nextafter(hi + g_hi, np.inf)
            s_lo = torch.as_tensor(np.nextafter(np.sqrt(base ** 2 + sd_lo ** 2), 0.0))
            s_hi = torch.as_tensor(np.nextafter(np.sqrt(base ** 2 + sd_hi ** 2), np.inf))
        return torch.as_tensor(lo, dtype=torch.float64), torch.as_tensor(hi, dtype=torch.float64), s_lo, s_hi

    def step(self, w_next: np.ndarray, w_plain: np.ndarray, cells: np.ndarray, actions: np.ndarray
             ) -> tuple[np.ndarray, np.ndarray]:
        """(value, plain) of the pairs: the expected next value W (N,) under the pair's kernel; for
        the interval bound its pessimistic value, and Σ P_lo·W' of the cross-check's own W'."""
        win = self.ab.window
        m_lo, m_hi, s_lo, s_hi = self.means(cells, actions)
        W = torch.as_tensor(w_next, dtype=torch.float64)
        if self.kind == "centre":
            k = window_probabilities(m_lo, win, range(win.dim), s_lo)
            flat, ok = _successors(k.start, [p.shape[1] for p in k.prob], self.counts)
            prob = _outer(k.prob) * ok
            v = (prob * W[flat]).sum(1).numpy()
            return v, v
        k = interval_window_probabilities(m_lo, m_hi, win, s_lo, s_hi)
        flat, ok = _successors(k.start, [p.shape[1] for p in k.lo], self.counts)
        lo = _outer(k.lo) * ok
        hi = _outer(k.hi) * ok
        w = W[flat] * ok
        fail_lo = (1 - k.inside_hi.prod(1)).clamp(min=0.0)
        fail_hi = ((1 - k.inside_lo.prod(1)) + (1 - (1 - k.tail).prod())).clamp(max=1.0)
        plain = (lo * torch.as_tensor(w_plain, dtype=torch.float64)[flat]).sum(1)
        # the ordering algorithm: failure (value 0) first, then successors by increasing value
        free = (1 - fail_lo - lo.sum(1)).clamp(min=0.0)
        free = free - torch.minimum(free, (fail_hi - fail_lo).clamp(min=0.0))
        order = torch.argsort(w, dim=1, stable=True)
        lo_s, extra, w_s = lo.gather(1, order), (hi - lo).gather(1, order).clamp(min=0.0), w.gather(1, order)
        before = torch.cumsum(extra, dim=1) - extra
        give = torch.minimum((free[:, None] - before).clamp(min=0.0), extra)
        value = ((lo_s + give) * w_s).sum(1)
        return value.numpy(), plain.numpy()


def evaluate(ab: Abstraction, controller: Sequence[np.ndarray], kind: str = "centre",
             progress: Progress | None = None) -> Evaluation:
    """Values of the fixed controller ``controller[t]`` (live states of layer t, cells) of action
    indices: ``kind="centre"`` the abstraction's value V, ``kind="interval"`` the sound bound V_lo."""
    if kind not in ("centre", "interval"):
        raise ValueError(f"evaluate: kind must be 'centre' or 'interval', not {kind!r}")
    H, N = ab.spec.horizon, ab.n_cells
    if len(controller) != H:
        raise ValueError(f"evaluate: the controller has {len(controller)} layers, the horizon is {H}")
    ev = _Evaluator(ab, kind)
    progress = progress or (lambda what, done, total: None)
    v_next = np.repeat(ab.product.terminal_values()[:, None], N, axis=1)
    p_next = v_next.copy()
    values, plains = [v_next], [p_next]
    for t in range(H - 1, -1, -1):
        layer = ab.product.layers[t]
        S = len(layer)
        psi = np.asarray(controller[t])
        if psi.shape != (S, N):
            raise ValueError(f"evaluate: layer {t} of the controller has shape {psi.shape}, expected {(S, N)}")
        v_t = np.zeros((S + 2, N))
        v_t[S] = 1.0
        p_t = v_t.copy()
        for r, s in enumerate(layer):
            w = _adversarial(v_next, ab.tables[(t, s)])
            wp = _adversarial(p_next, ab.tables[(t, s)])
            chunk = max(1, CHUNK_ELEMENTS // max(1, _width_guess(ab)))
            for lo in range(0, N, chunk):
                cells = np.arange(lo, min(N, lo + chunk))
                val, plain = ev.step(w, wp, cells, psi[r, cells])
                if kind == "interval":
                    p_t[r, cells] = np.clip(plain - ROUNDING_SLACK, 0.0, 1.0)
                    val = val - ROUNDING_SLACK
                v_t[r, cells] = np.clip(val, 0.0, 1.0)
        if kind == "centre":
            p_t = v_t
        values.append(v_t)
        plains.append(p_t)
        v_next, p_next = v_t, p_t
        progress("time step", H - t, H)
    v_init = _adversarial(v_next, ab.initial_table)
    plain_init = _adversarial(p_next, ab.initial_table) if kind == "interval" else None
    return Evaluation(tuple(reversed(values)), v_init, plain_init)


def _width_guess(ab: Abstraction) -> int:
    """Successors per pair, roughly: the truncation window's cells with room for the cell's spread."""
    win = ab.window
    return int(np.prod(np.minimum(win.width + 3, win.counts)))


# ---------------------------------------------------------------------------------------------
# A finer verification grid


def refined(model: Model, spec: Spec, factor: int) -> tuple[Model, Spec]:
    """The model with every state dimension's cells split ``factor`` ways."""
    if factor < 1:
        raise ValueError("refined: the factor is a whole number >= 1")
    return regridded(model, spec, [grid_count(s) * factor for s in model.states])


def inherit(coarse: Abstraction, fine: Abstraction, controller: Sequence[np.ndarray], factor: int
            ) -> tuple[np.ndarray, ...]:
    """The coarse controller on the fine grid: each fine cell acts as its parent cell, in each live
    automaton state (the fine product's live states are among the coarse one's)."""
    parent = parents(coarse, fine, factor)
    out = []
    for t, psi in enumerate(controller):
        rows = [coarse.product.layers[t].index(s) for s in fine.product.layers[t]]
        out.append(np.asarray(psi)[rows][:, parent] if rows else np.zeros((0, fine.n_cells), dtype=np.int64))
    return tuple(out)


def parents(coarse: Abstraction, fine: Abstraction, factor: int) -> np.ndarray:
    return coarse.grid.flat_index(fine.grid.multi_index() // factor)


def interval_bound(model: Model, spec: Spec, controller: Sequence[np.ndarray], refine: int = 1,
                   abstraction: Abstraction | None = None, progress: Progress | None = None
                   ) -> tuple[np.ndarray, np.ndarray]:
    """(V_lo, plain) per cell of the synthesis grid: with ``refine`` > 1 each cell is split that many
    ways per dimension, the controller inherited, and a cell's bound is the least of its parts'."""
    check_refine(model, refine)  # E607 before the refined grid exists
    coarse = abstraction or Abstraction.build(model, spec)
    if refine == 1:
        ev = evaluate(coarse, controller, "interval", progress)
        return ev.v_init, ev.plain_init
    fm, fs = refined(model, spec, refine)
    fine = Abstraction.build(fm, fs, coarse.gp)
    ev = evaluate(fine, inherit(coarse, fine, controller, refine), "interval", progress)
    owner = parents(coarse, fine, refine)
    v_lo = np.full(coarse.n_cells, np.inf)
    plain = np.full(coarse.n_cells, np.inf)
    np.minimum.at(v_lo, owner, ev.v_init)
    np.minimum.at(plain, owner, ev.plain_init)
    return v_lo, plain
