"""The Bellman core: one backward induction over the time-layered product, two expectation operators.

    V_H(q, s) = 1 if s accepts at the end of the trace, else 0
    V_t(q, s) = opt_u  E_{q' ~ T(· | q, u)}  min over letters v of q'  V_{t+1}(q', δ(s, v))

:meth:`Recursion.backward` runs it from t = H - 1 down to 0 and reads x_0's letter at the end; a
*step* gives the values (and actions) of layer t's live states from the next layer's landing values
W. Synthesis (:mod:`nnsynth_spec.engine`) passes a step that maximises over candidate actions; policy
evaluation (:meth:`Recursion.evaluate`, used by the certificate's bound) one that reads a fixed
controller. The expectation is one of two operators (docs/objectives.md):

- ``centre``: the abstraction's kernel, the exact truncated normal-CDF windows of the mean
  ``f(ct(q), u)`` (:mod:`nnsynth_spec.kernel`), contracted per dimension (:class:`CentreStage`).
- ``interval``: the pessimistic value over every distribution the interval kernel allows for any
  x in q (:func:`pessimistic`, the ordering algorithm): ``V_lo(q) <= Pr(x_0 ⊨ φ)`` for every x_0 in
  q. ``plain`` (``Σ P_lo · W``) is its cross-check, which must never exceed it.

How the centre operator is fast: per (cell, action) pair the kernel is a short window of
probabilities per dimension, computed once and cached across t (the paper's U_buffer) within the
memory budget. Dimensions whose dynamics do not read any input ("state-only" dimensions) are
contracted once per cell and time step, before the actions are looked at; the input-dependent
dimensions are then contracted per pair, by gathering whole rows of the last dimension's windows.
The interval operator encloses each pair's image once (cached per chunk of cells across t) and sorts
only the windows whose landing values are not all equal. Everything is batched torch in float64,
chunked to the memory budget; nothing loops over cells or actions in Python.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Any, Callable, Mapping, Protocol, Sequence

import numpy as np
import torch
import torch.nn.functional as F

from . import expr as E
from . import limits
from .diagnostics import DomainError, ModelError
from .functions import derivative
from .interval import Interval, enclose
from .kernel import (
    IntervalKernel,
    PairKernel,
    Window,
    interval_window_probabilities,
    mass_accounting,
    pair_bytes,
    window_probabilities,
    window_size,
)
from .limits import default_memory_budget
from .model import Model
from .product_abstraction import ProductAbstraction, build_abstraction
from .spec import Spec

Progress = Callable[[str, int, int], None]
OPERATORS = ("centre", "interval", "plain")

# Subtracted from every layer of an interval value: float64 sums of a few thousand products carry
# errors near 1e-14; this keeps the bound below the exact value of its own arithmetic.
ROUNDING_SLACK = 1e-12
PARTIAL_ORDER = 16  # the ordering algorithm orders this many least values first (pessimistic)


@dataclass(frozen=True)
class CostRule:
    """How a synthesis weighs the model's cost c(x, u) against the satisfaction probability V
    (docs/objectives.md, "Cost"). ``weight`` 0: lexicographic, V first, then among the actions within
    ``tolerance / H`` of the best V at a step the least expected cost-to-go J (so V stays within
    ``tolerance`` of the optimum in every cell); ``weight`` w > 0: the Lagrangian step, the action
    of the largest V - w·J (the constrained sweep's probes)."""

    tolerance: float = 0.0
    weight: float = 0.0

    def step_tolerance(self, horizon: int) -> float:
        return self.tolerance / max(1, horizon)


class NonFiniteDynamics(ModelError):
    """f(x, u) is NaN or infinite at some cell centre and input: the model is not usable there (E403,
    at the equation)."""




# ---------------------------------------------------------------------------------------------
# The problem: everything the DP needs, built once per (model, spec)


class Problem:
    """A product abstraction made ready for the DP on a device: its tables as tensors, the kernel's
    pieces (per-dimension tables, the state-only dimensions' windows) and the transition cache that
    survives across calls."""

    def __init__(self, model: Model, spec: Spec, device: str = "cpu",
                 abstraction: ProductAbstraction | None = None) -> None:
        self.model, self.spec = model, spec
        limits.check_sizes(model, spec)  # the documented caps, before anything is allocated
        self.device = torch.device(device)
        ab = self.abstraction = abstraction if abstraction is not None else build_abstraction(model, spec)
        self.grid, self.labelling, self.automaton, self.product = ab.grid, ab.labelling, ab.automaton, ab.product
        # the sources a controller acts on: the grid's cells, or the leaves of a non-uniform grid over it
        self.owner = torch.as_tensor(ab.owner, device=self.device)
        self.weights = ab.source_weights()  # init cells of the grid per source: V_avg's weights
        self.init_mask = ab.init_mask if ab.leaves is None else self.weights > 0
        # a learned error g(x, u): its posterior mean joins f, its variance the noise (gp.py)
        self.gp = ab.gp
        self.window = ab.window
        self.n_cells = ab.n_sources
        self.input_counts = tuple(model.input_counts)
        self.n_actions = model.n_inputs
        dtype = torch.float64
        self.centres = torch.as_tensor(ab.source_centres(), dtype=dtype, device=self.device)
        self.actions = torch.as_tensor(ab.actions, dtype=dtype, device=self.device)  # (A, m), C order
        self.f = model.dynamics_torch()
        self.cost = model.cost_torch() if model.cost is not None else None  # c(x, u), docs/objectives.md "Cost"
        inputs = set(model.input_names)
        reads_input = [self.gp is not None or bool(E.names(eq.expr) & inputs) for eq in model.dynamics]
        self.u_dims = tuple(i for i, r in enumerate(reads_input) if r)
        self.x_dims = tuple(i for i, r in enumerate(reads_input) if not r)
        self.cell_index = torch.as_tensor(self.grid.multi_index(), device=self.device)  # (N, n) of the grid
        self.action_index = torch.as_tensor(
            np.stack(np.unravel_index(np.arange(self.n_actions), self.input_counts), axis=1), device=self.device)
        # the tables key on a source's grid cell: not for leaves that span several
        self.dim_tables = None if self.gp is not None or ab.leaves is not None else self._dimension_tables(model)
        self.tables = {key: torch.as_tensor(table, device=self.device) for key, table in ab.tables.items()}
        self.initial_table = torch.as_tensor(ab.initial_table, device=self.device)
        self.cache = TransitionCache(self)
        self._x_kernel: tuple[PairKernel, torch.Tensor, torch.Tensor] | None = None
        self.images = CellImages(ab)

    # --- kernel pieces -----------------------------------------------------------------------
    def means(self, cells: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        return self.moments(cells, actions)[0]

    def moments(self, cells: torch.Tensor, actions: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        """The next state's mean f(ct(q), u) (+ μ_g) per pair, and with a GP error the standard
        deviations sqrt(σ² + σ_g²) (None without one: the declared σ)."""
        x, u = self.centres[cells], self.actions[actions]
        mean = self.checked(self.f(x, u), x, u)
        if self.gp is None:
            return mean, None
        mu, var = self.gp.predict(torch.cat([x, u], dim=1))
        base = torch.as_tensor(self.window.base_sigma, dtype=mean.dtype, device=mean.device)
        return mean + mu, torch.sqrt(base ** 2 + var)

    def step_costs(self, cells: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """c(ct(q), u) per pair: the cost of a step from the cell's centre (the model must declare one)."""
        assert self.cost is not None, "step_costs: the model declares no cost"
        x, u = self.centres[cells], self.actions[actions]
        c: torch.Tensor = self.cost(x, u)
        if not bool(torch.isfinite(c).all()):
            self.checked(c[:, None], x, u, cost=True)
        return c

    def checked(self, mean: torch.Tensor, x: torch.Tensor, u: torch.Tensor, cost: bool = False) -> torch.Tensor:
        """``mean`` unchanged, or a clear error where the dynamics (or the cost) are not a finite number."""
        bad = ~torch.isfinite(mean)
        if bool(bad.any()):
            row, dim = (int(i) for i in torch.nonzero(bad)[0])
            names = self.model.state_names
            point = ", ".join(f"{n} = {float(v):.6g}" for n, v in zip(names, x[row]))
            action = ", ".join(f"{n} = {float(v):.6g}" for n, v in zip(self.model.input_names, u[row]))
            what = "the cost gives" if cost else f"the dynamics of {names[dim]}' give"
            raise NonFiniteDynamics(
                f"{what} {float(mean[row, dim])} at the cell centre ({point}) "
                f"under the input ({action})", self.model.cost_span if cost else self.model.dynamics[dim].span,
                code="E403",
                hint="every f(x, u) must be a finite number at every cell centre and input grid point: "
                     "guard the expression (clip, max) or shrink the grid")
        return mean

    def x_kernel(self) -> tuple[PairKernel, torch.Tensor, torch.Tensor]:
        """Per cell: the state-only dimensions' windows, and their in-box and kept masses."""
        if self._x_kernel is None:
            cells = torch.arange(self.n_cells, device=self.device)
            zero = torch.zeros(self.n_cells, dtype=torch.int64, device=self.device)
            mean = self.means(cells, zero)
            k = window_probabilities(mean, self.window, self.x_dims)
            inside, kept = _masses(mean, self.window, k)
            self._x_kernel = (k, inside, kept)
        return self._x_kernel

    def u_kernel(self, cells: torch.Tensor, actions: torch.Tensor) -> tuple[PairKernel, torch.Tensor, torch.Tensor]:
        """The input-dependent dimensions' windows of pairs, and their in-box and kept masses."""
        if self.dim_tables is not None:
            starts, probs = [], []
            inside = torch.ones(cells.shape[0], dtype=torch.float64, device=self.device)
            kept = torch.ones_like(inside)
            for table in self.dim_tables:
                key = table.key(self.cell_index[cells], self.action_index[actions])
                starts.append(table.start[key])
                probs.append(table.prob[key])
                inside = inside * table.inside[key]
                kept = kept * table.kept[key]
            start = torch.stack(starts, dim=1) if starts else torch.zeros((cells.shape[0], 0), dtype=torch.int64,
                                                                           device=self.device)
            return PairKernel(self.u_dims, start, probs), inside, kept
        mean, sigma = self.moments(cells, actions)
        k = window_probabilities(mean, self.window, self.u_dims, sigma)
        inside, kept = _masses(mean, self.window, k, sigma)
        return k, inside, kept

    def _dimension_tables(self, model: Model, max_keys: int = 1 << 22) -> list["DimensionTable"] | None:
        """Per input-dependent dimension i, the kernel over every combination of the states and
        inputs that f_i reads — usually far fewer than the pairs (the robot's x1' reads x1, u1, u2:
        40 x 441 keys for 705 600 pairs). None when some dimension reads too much to tabulate."""
        tables = []
        states, inputs = list(model.state_names), list(model.input_names)
        for i in self.u_dims:
            read = E.names(model.dynamics[i].expr)
            sdims = tuple(j for j, n in enumerate(states) if n in read)
            idims = tuple(k for k, n in enumerate(inputs) if n in read)
            shape = [int(self.window.counts[j]) for j in sdims] + [self.input_counts[k] for k in idims]
            if math.prod(shape) > max_keys:
                return None
            tables.append(DimensionTable.build(self, model, i, sdims, idims, shape))
        return tables


def _masses(mean: torch.Tensor, win: Window, k: PairKernel, sigma: torch.Tensor | None = None
            ) -> tuple[torch.Tensor, torch.Tensor]:
    """(in-box mass, kept mass) over the kernel's dimensions (1 for no dimension)."""
    if not k.dims:
        one = torch.ones(mean.shape[0], dtype=mean.dtype, device=mean.device)
        return one, one
    outside, dropped = mass_accounting(mean, win, k, sigma)
    inside = 1 - outside
    return inside, inside - dropped


@dataclass
class DimensionTable:
    """The kernel of one dimension over the states and inputs its dynamics read (C-order keys)."""

    dim: int
    state_dims: tuple[int, ...]
    input_dims: tuple[int, ...]
    strides: torch.Tensor
    start: torch.Tensor
    prob: torch.Tensor
    inside: torch.Tensor
    kept: torch.Tensor

    @classmethod
    def build(cls, problem: "Problem", model: Model, i: int, sdims: tuple[int, ...], idims: tuple[int, ...],
              shape: list[int]) -> "DimensionTable":
        dev = problem.device
        keys = (np.stack(np.unravel_index(np.arange(math.prod(shape)), shape), axis=1) if shape
                else np.zeros((1, 0), int))
        x = problem.centres[torch.zeros(keys.shape[0], dtype=torch.int64, device=dev)].clone()
        u = problem.actions[torch.zeros(keys.shape[0], dtype=torch.int64, device=dev)].clone()
        win = problem.window
        for c, j in enumerate(sdims):  # centre coordinates of the key's cells
            x[:, j] = torch.as_tensor(win.lo[j] + (keys[:, c] + 0.5) * win.step[j], device=dev)
        for c, k in enumerate(idims):
            x_col = c + len(sdims)
            u[:, k] = torch.as_tensor(model.input_points(k)[keys[:, x_col]], device=dev)
        mean = torch.zeros_like(x)
        mean[:, i] = problem.checked(problem.f(x, u), x, u)[:, i]
        kernel = window_probabilities(mean, win, (i,))
        outside, dropped = mass_accounting(mean, win, kernel)
        strides = torch.as_tensor(_strides(shape) if shape else [], dtype=torch.int64, device=dev)
        return cls(i, sdims, idims, strides, kernel.start[:, 0], kernel.prob[0], 1 - outside, 1 - outside - dropped)

    def key(self, cell_index: torch.Tensor, action_index: torch.Tensor) -> torch.Tensor:
        coords = torch.cat([cell_index[:, list(self.state_dims)], action_index[:, list(self.input_dims)]], dim=1)
        return (coords * self.strides).sum(1)


class TransitionCache:
    """Kernel data of (cell, action) pairs, kept across time steps and across calls (U_buffer).

    Pairs are identified by ``cell * |U| + action``; the cache holds them sorted by id. It only grows
    while the memory budget allows; past that the engine computes kernels on the fly."""

    def __init__(self, problem: Problem) -> None:
        self.problem = problem
        self.ids = torch.empty(0, dtype=torch.int64, device=problem.device)
        self.kernel: PairKernel | None = None
        self.inside = torch.empty(0, dtype=torch.float64, device=problem.device)
        self.kept = torch.empty(0, dtype=torch.float64, device=problem.device)

    @property
    def bytes_per_pair(self) -> int:
        return pair_bytes(self.problem.window, self.problem.u_dims) + 24

    @property
    def nbytes(self) -> int:
        return int(self.ids.numel()) * self.bytes_per_pair

    def missing(self, ids: torch.Tensor) -> torch.Tensor:
        """Sorted unique ids among ``ids`` that the cache lacks."""
        uniq: torch.Tensor = torch.unique(ids)
        if self.ids.numel() == 0:
            return uniq
        pos = torch.searchsorted(self.ids, uniq).clamp(max=self.ids.numel() - 1)
        missing: torch.Tensor = uniq[self.ids[pos] != uniq]
        return missing

    def add(self, ids: torch.Tensor, chunk: int) -> None:
        """Compute and store the kernels of the (sorted, new) ``ids``."""
        if ids.numel() == 0:
            return
        p = self.problem
        parts = []
        for lo in range(0, ids.numel(), chunk):
            sub = ids[lo:lo + chunk]
            parts.append(p.u_kernel(sub // p.n_actions, sub % p.n_actions))
        k = PairKernel(p.u_dims, torch.cat([x[0].start for x in parts]),
                       [torch.cat([x[0].prob[d] for x in parts]) for d in range(len(p.u_dims))])
        inside = torch.cat([x[1] for x in parts])
        kept = torch.cat([x[2] for x in parts])
        if self.kernel is None:
            self.ids, self.kernel, self.inside, self.kept = ids.clone(), k, inside, kept
            return
        all_ids = torch.cat([self.ids, ids])
        order = torch.argsort(all_ids)
        self.ids = all_ids[order]
        self.kernel = PairKernel(p.u_dims, torch.cat([self.kernel.start, k.start])[order],
                                 [torch.cat([a, b])[order] for a, b in zip(self.kernel.prob, k.prob)])
        self.inside = torch.cat([self.inside, inside])[order]
        self.kept = torch.cat([self.kept, kept])[order]

    def get(self, ids: torch.Tensor) -> tuple[PairKernel, torch.Tensor, torch.Tensor]:
        pos = torch.searchsorted(self.ids, ids)
        return self._kernel().index(pos), self.inside[pos], self.kept[pos]

    def _kernel(self) -> PairKernel:
        assert self.kernel is not None, "read from an empty TransitionCache"
        return self.kernel

    def get_range(self, first: int, count: int) -> tuple[PairKernel, torch.Tensor, torch.Tensor]:
        """The pairs first .. first + count - 1 (all cached): a slice when they are stored together."""
        pos = int(torch.searchsorted(self.ids, torch.tensor([first], device=self.ids.device)))
        end = pos + count
        if end <= self.ids.numel() and int(self.ids[end - 1]) == first + count - 1:
            sl = slice(pos, end)
            held = self._kernel()
            k = PairKernel(held.dims, held.start[sl], [q[sl] for q in held.prob])
            return k, self.inside[sl], self.kept[sl]
        return self.get(torch.arange(first, first + count, device=self.ids.device))


# ---------------------------------------------------------------------------------------------
# The contraction


def _padded_shape(win: Window, dims: Sequence[int]) -> list[int]:
    return [int(win.counts[i] + 2 * win.width[i]) for i in dims]


def _padded(values: torch.Tensor, win: Window, dims: Sequence[int], lead: int) -> torch.Tensor:
    """``values`` (``lead`` axes, then one axis per dimension of ``dims``) padded by the window's width
    on both sides of each: zeros (a window cell past the grid's end is worth nothing), or along a
    periodic dimension the values wrapped around (padded cell k is cell (k - width) mod n)."""
    out = values
    for a, i in enumerate(dims):
        axis, n, w = lead + a, int(win.counts[i]), int(win.width[i])
        if win.wraps(i):
            out = out.index_select(axis, torch.remainder(torch.arange(-w, n + w, device=out.device), n))
        else:
            shape = list(out.shape)
            shape[axis] = w
            zeros = torch.zeros(shape, dtype=out.dtype, device=out.device)
            out = torch.cat([zeros, out, zeros], dim=axis)
    return out


def _flat_offsets(widths: Sequence[int], strides: Sequence[int], device: torch.device) -> torch.Tensor:
    """Flat offsets of every cell of a window box (row-major over ``widths``)."""
    off = torch.zeros(1, dtype=torch.int64, device=device)
    for w, s in zip(widths, strides):
        off = (off[:, None] + torch.arange(w, device=device)[None, :] * s).reshape(-1)
    return off


def _outer(probs: Sequence[torch.Tensor], batch: int, device: torch.device) -> torch.Tensor:
    """(B, ΠW) products of per-dimension probabilities (row-major); (B, 1) ones for none."""
    out = torch.ones((batch, 1), dtype=torch.float64, device=device)
    for p in probs:
        out = (out[:, :, None] * p[:, None, :]).reshape(out.shape[0], -1)
    return out


class Stage(Protocol):
    """What a step of the recursion needs of one time step's prepared landing values: their number
    of automaton states S, and the values of pairs under the stage's operator (:class:`CentreStage`
    with a :class:`PairKernel`, :class:`IntervalStage` with :class:`IntervalPairs`)."""

    S: int

    def values(self, problem: Problem, cells: torch.Tensor, k: Any,
               rows: torch.Tensor | None = None) -> torch.Tensor: ...


class CentreStage:
    """The values W (S, n_1, ..., n_n) of one time step, prepared for gathering input-dependent
    windows: state-only dimensions contracted per cell, then the last input dimension unfolded."""

    def __init__(self, problem: Problem, values: torch.Tensor, chunk_elems: int, *, lazy: bool = False) -> None:
        p, win = problem, problem.window
        S = values.shape[0]
        self.W = values  # the landing values themselves (the contraction path reads them)
        self.S = S
        if lazy:  # the engine contracts W itself (nnsynth_spec.contraction): nothing to prepare
            return
        counts = [int(c) for c in win.counts]
        u, x = p.u_dims, p.x_dims
        grid = values.reshape([S] + counts)
        if x:
            # R[s, q, j_U] = Σ_{j_X in window(q)} Π P_X(q) · W[s, j_U, j_X]
            xk, _, _ = p.x_kernel()
            xw = [int(win.width[i]) for i in x]
            xpad = _padded_shape(win, x)
            perm = grid.permute([0] + [1 + i for i in u] + [1 + i for i in x])
            nu = math.prod(counts[i] for i in u) if u else 1
            padded = _padded(perm.reshape([S, nu] + [counts[i] for i in x]), win, x, 2)
            flat = padded.reshape(S, nu, -1)
            strides = _strides(xpad)
            offsets = _flat_offsets(xw, strides, values.device)
            base = ((xk.start + torch.as_tensor(xw, device=values.device)) *
                    torch.as_tensor(strides, device=values.device)).sum(1)
            weights = _outer(xk.prob, problem.n_cells, values.device)
            n = problem.n_cells
            reduced = torch.empty((S, n, nu), dtype=values.dtype, device=values.device)
            step = max(1, chunk_elems // max(1, nu * offsets.numel()))
            for s in range(S):
                rows = flat[s].T.contiguous()  # (PX, nu): one row per padded X cell
                for lo in range(0, n, step):
                    idx = base[lo:lo + step, None] + offsets[None, :]
                    # a fused gather and weighted sum over each cell's X window
                    reduced[s, lo:lo + step, :] = F.embedding_bag(
                        idx, rows, per_sample_weights=weights[lo:lo + step], mode="sum")
            ucounts = [counts[i] for i in u]
            self.per_cell = True
            self.grid = reduced.reshape([S, n] + ucounts)
        else:
            self.per_cell = False
            self.grid = grid.reshape([S, 1] + counts)
        self.S = S
        self._unfold(problem)

    def _unfold(self, problem: Problem) -> None:
        win = problem.window
        u = problem.u_dims
        S, ncell = self.grid.shape[0], self.grid.shape[1]
        if not u:  # no input reaches the dynamics: every action has the same value
            self.rows = self.grid.reshape(S, ncell, 1)
            return
        widths = [int(win.width[i]) for i in u]
        upad = _padded_shape(win, u)
        padded = _padded(self.grid, win, u, 2)
        last = widths[-1]
        unfolded = padded.unfold(-1, last, 1)  # (..., PU_k - w_k + 1, w_k)
        self.upad, self.widths = upad, widths
        self.lead_strides = _strides(upad[:-1] + [upad[-1] - last + 1])
        self.rows = unfolded.reshape(S, -1, last).contiguous()
        self.cell_rows = int(math.prod(upad[:-1]) * (upad[-1] - last + 1))
        self.lead_offsets = _flat_offsets(widths[:-1], self.lead_strides[:-1], self.grid.device)

    def values(self, problem: Problem, cells: torch.Tensor, k: PairKernel,
               rows: torch.Tensor | None = None) -> torch.Tensor:
        """(S, B) expected values of W for the pairs (cells, kernel k); ``rows`` restricts S."""
        table = self.rows if rows is None else self.rows[rows]
        if not problem.u_dims:
            return table[:, cells if self.per_cell else torch.zeros_like(cells), 0]
        widths = torch.as_tensor(self.widths, device=cells.device)
        start = k.start + widths  # padded coordinates
        lead = (start * torch.as_tensor(self.lead_strides, device=cells.device)).sum(1)
        cell_base = cells * self.cell_rows if self.per_cell else torch.zeros_like(cells)
        idx = (cell_base + lead)[:, None] + self.lead_offsets[None, :]  # (B, ΠW_lead)
        w_lead = _outer(k.prob[:-1], cells.shape[0], cells.device)
        out = torch.empty((table.shape[0], cells.shape[0]), dtype=table.dtype, device=table.device)
        for s in range(table.shape[0]):
            # fused gather of the lead windows' rows, weighted by their probabilities: (B, w_last)
            rows = F.embedding_bag(idx, table[s], per_sample_weights=w_lead, mode="sum")
            out[s] = (rows * k.prob[-1]).sum(1)
        return out


def _strides(shape: Sequence[int]) -> list[int]:
    out, acc = [], 1
    for n in reversed(list(shape)):
        out.append(acc)
        acc *= n
    return list(reversed(out))


def _resident_bytes(p: Problem) -> int:
    """Bytes the problem holds besides its transition cache: labels, centres, tables."""
    arrays = [p.labelling.inside, p.labelling.partial, p.init_mask, p.centres, p.actions, p.cell_index,
              p.action_index, p.initial_table, *p.tables.values()]
    for table in p.dim_tables or ():
        arrays += [table.start, table.prob, table.inside, table.kept]
    if p._x_kernel is not None:
        k, inside, kept = p._x_kernel
        arrays += [k.start, *k.prob, inside, kept]
    return limits.nbytes(arrays)


def _adversarial(v_next: torch.Tensor, table: torch.Tensor, owner: torch.Tensor) -> torch.Tensor:
    """min over the letters a grid cell may have of the next layer's value of its source: (N,) from
    rows ``table`` (N, letters) and the values (rows, sources)."""
    return v_next[table, owner[:, None]].min(dim=1).values


def _costliest(j_next: torch.Tensor, table: torch.Tensor, owner: torch.Tensor) -> torch.Tensor:
    """max over the letters a grid cell may have of the next layer's cost-to-go of its source: a cost
    is as adversarial as a value (docs/objectives.md, "Cost")."""
    return j_next[table, owner[:, None]].max(dim=1).values


def _per_source(p: "Problem", values: torch.Tensor, reduce: str = "amin") -> torch.Tensor:
    """The least (``amax``: the largest) of each source's grid cells' values: (sources,) from (N,)."""
    if p.abstraction.leaves is None:
        return values
    fill = math.inf if reduce == "amin" else -math.inf
    out = torch.full((p.n_cells,), fill, dtype=values.dtype, device=values.device)
    return out.scatter_reduce_(0, p.owner, values, reduce=reduce)


# ---------------------------------------------------------------------------------------------
# The interval operator


class CellImages:
    """Sound enclosures of ``f(x, u)`` over whole cells (x anywhere in q, u a grid point), the
    tighter of two forms per dimension: the natural interval extension, and the mean-value form
    ``f(c, u) + Σ_j ∂f/∂x_j(q, u) · (q_j - c_j)`` where the derivatives can be enclosed (exact for
    affine dynamics up to rounding; far tighter than the natural extension where a state is read
    twice, as in ``x - dt·x^3``). docs/objectives.md measures both."""

    def __init__(self, ab: ProductAbstraction) -> None:
        self.ab = ab
        m = ab.model
        self.lo, self.hi = ab.source_bounds()
        self.centre = (self.lo + self.hi) / 2
        self.states = [s.name for s in m.states]
        self.gradients: list[list[E.Expr | None]] = []
        for eq in m.dynamics:
            read = E.names(eq.expr)
            self.gradients.append([E.simplify(derivative(eq.expr, s)) if s in read else None for s in self.states])
        self.use_mean_value = True

    def enclose(self, cells: np.ndarray, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(B, n) lower and upper ends of the image of each (cell, action) pair."""
        m = self.ab.model
        u = self.ab.actions[actions]
        lo, hi, c = self.lo[cells], self.hi[cells], self.centre[cells]
        box = {s: Interval(lo[:, i], hi[:, i]) for i, s in enumerate(self.states)}
        point = {s: Interval.point(c[:, i]) for i, s in enumerate(self.states)}
        for j, v in enumerate(m.inputs):
            box[v.name] = point[v.name] = Interval.point(u[:, j])
        out_lo = np.empty(lo.shape)
        out_hi = np.empty(lo.shape)
        for i, eq in enumerate(m.dynamics):
            iv = enclose(eq.expr, box, m.constant_values)
            a = np.broadcast_to(iv.lo, cells.shape).astype(np.float64)
            b = np.broadcast_to(iv.hi, cells.shape).astype(np.float64)
            if self.use_mean_value:
                mv = self._mean_value(eq.expr, self.gradients[i], box, point, lo, hi, c, m.constant_values)
                if mv is not None:
                    a, b = np.maximum(a, mv[0]), np.minimum(b, mv[1])
            out_lo[:, i], out_hi[:, i] = a, b
        return out_lo, out_hi

    @staticmethod
    def _mean_value(expr: E.Expr, grads: list[E.Expr | None], box: dict[str, Interval], point: dict[str, Interval],
                    lo: np.ndarray, hi: np.ndarray, c: np.ndarray, constants: Mapping[str, float]
                    ) -> tuple[np.ndarray, np.ndarray] | None:
        try:
            at = enclose(expr, point, constants)
            s_lo, s_hi = np.asarray(at.lo, dtype=np.float64), np.asarray(at.hi, dtype=np.float64)
            for j, g in enumerate(grads):
                if g is None:
                    continue
                d = enclose(g, box, constants)
                # d · (x_j - c_j) over x_j in [lo_j, hi_j]: the interval product, rounded outward
                term = _interval_product(np.asarray(d.lo), np.asarray(d.hi), lo[:, j] - c[:, j], hi[:, j] - c[:, j])
                s_lo, s_hi = np.nextafter(s_lo + term[0], -np.inf), np.nextafter(s_hi + term[1], np.inf)
        except (DomainError, RecursionError, FloatingPointError):
            return None  # a derivative leaves its domain over the cell: the natural extension alone
        if not (np.all(np.isfinite(s_lo)) and np.all(np.isfinite(s_hi))):
            return None
        return s_lo, s_hi


def _interval_product(a_lo: np.ndarray, a_hi: np.ndarray, b_lo: np.ndarray, b_hi: np.ndarray
                      ) -> tuple[np.ndarray, np.ndarray]:
    with np.errstate(invalid="ignore", over="ignore"):
        p = np.stack(np.broadcast_arrays(a_lo * b_lo, a_lo * b_hi, a_hi * b_lo, a_hi * b_hi))
    p = np.where(np.isnan(p), 0.0, p)
    return np.nextafter(p.min(axis=0), -np.inf), np.nextafter(p.max(axis=0), np.inf)


@dataclass
class IntervalPairs:
    """The interval kernel of B pairs: per dimension the window's start, its cells' least and
    greatest probabilities, and the bounds of the failure mass (leaving the box, or beyond the
    truncation)."""

    start: torch.Tensor  # (B, n)
    lo: list[torch.Tensor]  # (B, W_i)
    hi: list[torch.Tensor]
    fail_lo: torch.Tensor  # (B,)
    fail_hi: torch.Tensor

    @property
    def size(self) -> int:
        return int(self.start.shape[0])

    @property
    def successors(self) -> int:
        return int(math.prod(p.shape[1] for p in self.lo))

    @classmethod
    def of(cls, k: IntervalKernel) -> "IntervalPairs":
        fail_lo = (1 - k.inside_hi.prod(1)).clamp(min=0.0)
        fail_hi = ((1 - k.inside_lo.prod(1)) + (1 - (1 - k.tail).prod())).clamp(max=1.0)
        return cls(k.start, k.lo, k.hi, fail_lo, fail_hi)


def interval_pairs(problem: "Problem", cells: torch.Tensor, actions: torch.Tensor) -> IntervalPairs:
    """The interval kernel of (cell, action) pairs: the image of the whole cell, then
    :func:`kernel.interval_window_probabilities` (with a GP error, μ_g and σ_g enclosed too)."""
    ab = problem.abstraction
    c, a = cells.cpu().numpy(), actions.cpu().numpy()
    lo, hi = problem.images.enclose(c, a)
    s_lo = s_hi = None
    if ab.gp is not None:
        u = ab.actions[a]
        base = np.asarray(ab.model.std, dtype=np.float64)
        # μ_g and σ_g enclosed over the cell (the input a point): gp.GPError.enclose
        g_lo, g_hi, sd_lo, sd_hi = ab.gp.enclose(np.concatenate([problem.images.lo[c], u], axis=1),
                                                 np.concatenate([problem.images.hi[c], u], axis=1))
        lo, hi = np.nextafter(lo + g_lo, -np.inf), np.nextafter(hi + g_hi, np.inf)
        s_lo = torch.as_tensor(np.nextafter(np.sqrt(base ** 2 + sd_lo ** 2), 0.0))
        s_hi = torch.as_tensor(np.nextafter(np.sqrt(base ** 2 + sd_hi ** 2), np.inf))
    k = interval_window_probabilities(torch.as_tensor(lo, dtype=torch.float64),
                                      torch.as_tensor(hi, dtype=torch.float64), ab.window, s_lo, s_hi)
    pairs = IntervalPairs.of(k)
    if problem.device.type != "cpu":
        pairs = IntervalPairs(pairs.start.to(problem.device), [x.to(problem.device) for x in pairs.lo],
                              [x.to(problem.device) for x in pairs.hi], pairs.fail_lo.to(problem.device),
                              pairs.fail_hi.to(problem.device))
    return pairs


class IntervalCache:
    """Interval kernels of a fixed set of pairs (ids ``cell * |U| + action``, sorted), computed once
    per synthesis and read at every time step: enclosing and bounding a pair costs far more than its
    use in one step. Windows are padded to the widest chunk's (zero probabilities beyond a pair's own)."""

    def __init__(self, problem: "Problem", ids: torch.Tensor, chunk: int) -> None:
        p = self.problem = problem
        self.ids = ids
        parts = [interval_pairs(p, ids[lo:lo + chunk] // p.n_actions, ids[lo:lo + chunk] % p.n_actions)
                 for lo in range(0, ids.numel(), chunk)]
        n = p.window.dim
        widths = [max(part.lo[i].shape[1] for part in parts) for i in range(n)]

        def padded(xs: list[torch.Tensor], w: int) -> torch.Tensor:
            return torch.cat([F.pad(x, (0, w - x.shape[1])) for x in xs])

        self.pairs = IntervalPairs(torch.cat([part.start for part in parts]),
                                   [padded([part.lo[i] for part in parts], widths[i]) for i in range(n)],
                                   [padded([part.hi[i] for part in parts], widths[i]) for i in range(n)],
                                   torch.cat([part.fail_lo for part in parts]),
                                   torch.cat([part.fail_hi for part in parts]))

    @staticmethod
    def bytes_for(problem: "Problem", pairs: int) -> int:
        """About what :class:`IntervalCache` holds for ``pairs`` pairs (windows with room for the image)."""
        win = problem.window
        per_pair = 8 * (win.dim + 3) + sum(16 * int(min(w + 3, c)) for w, c in zip(win.width, win.counts))
        return pairs * per_pair

    def get(self, ids: torch.Tensor) -> IntervalPairs:
        pos = torch.searchsorted(self.ids, ids)
        k = self.pairs
        return IntervalPairs(k.start[pos], [x[pos] for x in k.lo], [x[pos] for x in k.hi], k.fail_lo[pos],
                             k.fail_hi[pos])

    def get_range(self, first: int, count: int) -> IntervalPairs:
        """Pairs first .. first + count - 1 of an exhaustive cache (every id present): a slice."""
        sl = slice(first, first + count)
        k = self.pairs
        return IntervalPairs(k.start[sl], [x[sl] for x in k.lo], [x[sl] for x in k.hi], k.fail_lo[sl], k.fail_hi[sl])


class IntervalMemo:
    """Interval kernels of the pairs asked for, each computed on first use and kept: a maximisation
    that prunes (engine) reads few pairs' kernels, different ones at each step. A pair's row is
    found through a slot table over every (cell, action); windows are padded to the widest stored
    (zero probabilities beyond a pair's own). Past ``max_pairs`` it starts afresh."""

    def __init__(self, problem: "Problem", chunk: int, max_pairs: int) -> None:
        self.problem = problem
        self.chunk = max(1, chunk)
        self.max_pairs = max(1, max_pairs)
        self.slot = torch.full((problem.n_cells * problem.n_actions,), -1, dtype=torch.int32, device=problem.device)
        self.size = 0
        self.pairs: IntervalPairs | None = None  # the first ``size`` rows hold kernels
        self.computed = 0  # pairs whose kernel was computed (a pair dropped by a fresh start counts again)

    def get(self, ids: torch.Tensor) -> IntervalPairs:
        p = self.problem
        missing = torch.unique(ids[self.slot[ids] < 0])
        if missing.numel():
            if self.size + missing.numel() > self.max_pairs:
                self.slot.fill_(-1)
                self.size, self.pairs = 0, None
                missing = torch.unique(ids)  # the batch's other pairs were dropped too
            for lo in range(0, missing.numel(), self.chunk):
                part = missing[lo:lo + self.chunk]
                self._store(part, interval_pairs(p, part // p.n_actions, part % p.n_actions))
            self.computed += int(missing.numel())
        rows = self.slot[ids].long()
        k = self.pairs
        assert k is not None
        return IntervalPairs(k.start[rows], [x[rows] for x in k.lo], [x[rows] for x in k.hi], k.fail_lo[rows],
                             k.fail_hi[rows])

    def _store(self, ids: torch.Tensor, k: IntervalPairs) -> None:
        n = ids.numel()
        if self.pairs is None:
            self.pairs = _empty_pairs(k, max(n, 1024))
        held = self.pairs
        widths = [max(a.shape[1], b.shape[1]) for a, b in zip(held.lo, k.lo)]
        cap = held.size
        if self.size + n > cap:
            cap = max(2 * cap, self.size + n)
        if cap != held.size or widths != [x.shape[1] for x in held.lo]:
            grown = _empty_pairs(held, cap, widths)
            _write(grown, 0, _slice(held, self.size))
            held = self.pairs = grown
        _write(held, self.size, k)
        self.slot[ids] = torch.arange(self.size, self.size + n, dtype=torch.int32, device=ids.device)
        self.size += n

    @staticmethod
    def slot_bytes(problem: "Problem") -> int:
        return 4 * problem.n_cells * problem.n_actions


def _empty_pairs(like: IntervalPairs, rows: int, widths: Sequence[int] | None = None) -> IntervalPairs:
    widths = widths if widths is not None else [x.shape[1] for x in like.lo]

    def z(w: int) -> torch.Tensor:
        return torch.zeros((rows, w), dtype=like.lo[0].dtype, device=like.start.device)

    return IntervalPairs(torch.zeros((rows, like.start.shape[1]), dtype=like.start.dtype, device=like.start.device),
                         [z(w) for w in widths], [z(w) for w in widths],
                         torch.zeros(rows, dtype=like.fail_lo.dtype, device=like.start.device),
                         torch.zeros(rows, dtype=like.fail_hi.dtype, device=like.start.device))


def _slice(k: IntervalPairs, n: int) -> IntervalPairs:
    return IntervalPairs(k.start[:n], [x[:n] for x in k.lo], [x[:n] for x in k.hi], k.fail_lo[:n], k.fail_hi[:n])


def _write(into: IntervalPairs, at: int, k: IntervalPairs) -> None:
    """Rows at .. at + |k| of ``into`` := ``k`` (its windows no wider than ``into``'s)."""
    n = k.size
    into.start[at:at + n] = k.start
    for dst, src in zip(into.lo + into.hi, k.lo + k.hi):
        dst[at:at + n, :src.shape[1]] = src
        dst[at:at + n, src.shape[1]:] = 0.0
    into.fail_lo[at:at + n] = k.fail_lo
    into.fail_hi[at:at + n] = k.fail_hi


def successor_cells(start: torch.Tensor, widths: Sequence[int], counts: Sequence[int],
                    periodic: Sequence[bool] = ()) -> tuple[torch.Tensor, torch.Tensor]:
    """Flat cell numbers (B, Π W) of every window cell and whether it lies in the grid (along a
    ``periodic`` dimension window cell j is cell j mod n, always in the grid)."""
    B = start.shape[0]
    dev = start.device
    flat = torch.zeros((B, 1), dtype=torch.int64, device=dev)
    ok = torch.ones((B, 1), dtype=torch.bool, device=dev)
    for i, (w, n) in enumerate(zip(widths, counts)):
        j = start[:, i:i + 1] + torch.arange(w, device=dev)[None, :]
        wraps = bool(periodic) and periodic[i]
        flat = (flat[:, :, None] * n + (torch.remainder(j, n) if wraps else j.clamp(max=n - 1))[:, None, :]
                ).reshape(B, -1)
        inside = torch.ones_like(j, dtype=torch.bool) if wraps else j < n
        ok = (ok[:, :, None] & inside[:, None, :]).reshape(B, -1)
    return flat, ok


def pessimistic(lo: torch.Tensor, hi: torch.Tensor, w: torch.Tensor, fail_lo: torch.Tensor,
                fail_hi: torch.Tensor) -> torch.Tensor:
    """min Σ_j p_j w_j over every distribution with lo_j <= p_j <= hi_j on the successors and a
    failure mass (value 0) in [fail_lo, fail_hi], for rows (B, M) with lo <= hi: the ordering
    algorithm. The least masses first; what remains goes to failure, then to the successors of least
    value first, each up to its upper bound. Exact for a non-empty feasible set (tests/test_bellman.py
    checks it against a linear program); where rounding leaves the set empty the unplaced mass counts
    as failure."""
    free = (1 - fail_lo - lo.sum(1)).clamp(min=0.0)
    free = free - torch.minimum(free, (fail_hi - fail_lo).clamp(min=0.0))
    base = (lo * w).sum(1)
    extra = hi - lo
    out = torch.empty_like(base)
    rest = torch.arange(w.shape[0], device=w.device)
    if w.shape[1] > 2 * PARTIAL_ORDER:
        # the free mass usually lands on a few of the least values: order only those, and sort in
        # full the rows where it does not fit (ties: equal values, so the sum is the same)
        ws, order = torch.topk(w, PARTIAL_ORDER, dim=1, largest=False, sorted=True)
        ex = extra.gather(1, order)
        cum = torch.cumsum(ex, dim=1)
        give = torch.minimum((free[:, None] - (cum - ex)).clamp(min=0.0), ex)
        fits = cum[:, -1] >= free
        out[fits] = base[fits] + (give[fits] * ws[fits]).sum(1)
        rest = torch.nonzero(~fits).reshape(-1)
    if rest.numel():
        ws, order = torch.sort(w[rest], dim=1, stable=True)
        ex = extra[rest].gather(1, order)
        before = torch.cumsum(ex, dim=1) - ex
        give = torch.minimum((free[rest, None] - before).clamp(min=0.0), ex)
        out[rest] = base[rest] + (give * ws).sum(1)
    return out


class IntervalStage:
    """The landing values W (S, N) of one time step, for the interval (or plain) operator."""

    def __init__(self, problem: "Problem", values: torch.Tensor, kind: str) -> None:
        self.W, self.kind, self.S = values, kind, values.shape[0]
        self.counts = [int(c) for c in problem.window.counts]

    def values(self, problem: "Problem", cells: torch.Tensor, k: IntervalPairs, rows: torch.Tensor | None = None
               ) -> torch.Tensor:
        """(S, B) pessimistic expected values of W for the pairs of ``k``; ``rows`` restricts S.

        A window cell past the grid's end has probability bounds 0, so its (clamped) successor's
        value never counts; the sums of the bounds are products of the per-dimension sums. Rows with
        no free mass, or whose window values are all equal, need no order (:func:`pessimistic`'s own
        first case); only the others are sorted."""
        flat, _ = successor_cells(k.start, [p.shape[1] for p in k.lo], self.counts, problem.window.periodic)
        lo = _outer(k.lo, k.size, flat.device)
        W = self.W if rows is None else self.W[rows]
        out = torch.empty((W.shape[0], k.size), dtype=W.dtype, device=W.device)
        if self.kind != "plain":
            lo_sum = torch.stack([x.sum(1) for x in k.lo]).prod(0)
            hi_sum = torch.stack([x.sum(1) for x in k.hi]).prod(0)
            free = (1 - k.fail_lo - lo_sum).clamp(min=0.0)
            free = free - torch.minimum(free, (k.fail_hi - k.fail_lo).clamp(min=0.0))
            room = torch.minimum(free, (hi_sum - lo_sum).clamp(min=0.0))
        for s in range(W.shape[0]):
            w = W[s][flat]
            base = (lo * w).sum(1)
            if self.kind == "plain":
                out[s] = base
                continue
            w_min, w_max = torch.aminmax(w, dim=1)
            out[s] = base + room * w_min
            need = torch.nonzero((w_min != w_max) & (free > 0)).reshape(-1)
            if need.numel():
                hi = _outer([x[need] for x in k.hi], need.numel(), flat.device)
                out[s, need] = pessimistic(lo[need], hi, w[need], k.fail_lo[need], k.fail_hi[need])
        return out


# ---------------------------------------------------------------------------------------------
# The recursion


class Recursion:
    """One backward induction on a :class:`Problem` within a memory budget; :mod:`nnsynth_spec.engine`
    adds the maximisation (synthesis) on top of it."""

    def __init__(self, problem: Problem, max_memory: int | None, progress: Progress | None) -> None:
        self.p = problem
        self.budget = max_memory if max_memory is not None else default_memory_budget()
        self.progress = progress or (lambda what, done, total: None)
        self.max_dropped = 0.0
        self.max_outside = 0.0
        self.timings = {"kernel": 0.0, "dp": 0.0}
        # elements of the largest temporary (a gather) per chunk: small enough to stay in cache-friendly
        # sizes, and an eighth of the budget at most
        self.chunk_elems = limits.chunk_elements(self.budget)
        self.resident = _resident_bytes(problem)

    def _pair_chunk(self, operator: str = "centre") -> int:
        if operator == "centre":
            w = window_size(self.p.window, self.p.u_dims)
        else:
            w = interval_width_guess(self.p.window)
        smax = max([len(layer) for layer in self.p.product.layers] + [1])
        return max(1, self.chunk_elems // (w * (smax if operator == "centre" else 4)))

    def _note_mass(self, cells: torch.Tensor, inside_u: torch.Tensor, kept_u: torch.Tensor) -> None:
        _, in_x, kept_x = self.p.x_kernel()
        inside = in_x[cells] * inside_u
        kept = kept_x[cells] * kept_u
        self.max_dropped = max(self.max_dropped, float((inside - kept).max()))
        self.max_outside = max(self.max_outside, float((1 - inside).max()))

    contract = False  # the engine sets it when its centre steps are contractions (no gathers to prepare)

    def stage(self, values: torch.Tensor, operator: str) -> "CentreStage | IntervalStage":
        if operator == "centre":
            return CentreStage(self.p, values, self.chunk_elems, lazy=self.contract)
        return IntervalStage(self.p, values, operator)

    def backward(self, step: Callable[[int, "CentreStage | IntervalStage"], tuple[torch.Tensor, ...]],
                 operator: str = "centre", *, costs: bool = False
                 ) -> tuple[tuple[np.ndarray, ...], tuple[np.ndarray, ...], np.ndarray]:
        """The recursion from t = H - 1 down to 0; ``step(t, stage)`` gives (values, actions) of
        layer t's live states. Returns the values and actions per layer and v_init per cell.

        With ``costs`` the stage's landing values are two blocks, V's (the least over a cell's
        letters) and then the cost-to-go J's (the largest), and the step gives (values, actions,
        costs-to-go) with J_t = c + E J_{t+1}, 0 at the sinks and at t = H (docs/objectives.md,
        "Cost"); the costs-to-go per layer and j_init per cell are left in ``cost_values`` and
        ``j_init``. Long: one loop over the layers, whose V and J rows are built side by side."""
        if operator not in OPERATORS:
            raise ValueError(f"backward: the operator is one of {', '.join(OPERATORS)}, not {operator!r}")
        p = self.p
        H, N = p.spec.horizon, p.n_cells
        v_next = torch.zeros((len(p.product.layers[H]) + 2, N), dtype=torch.float64, device=p.device)
        v_next[:] = torch.as_tensor(p.product.terminal_values(), device=p.device)[:, None]
        j_next = torch.zeros_like(v_next)
        values: list[np.ndarray] = [v_next.cpu().numpy()]
        cost_values: list[np.ndarray] = [j_next.cpu().numpy()]
        actions: list[np.ndarray] = []
        slack = 0.0 if operator == "centre" else ROUNDING_SLACK
        for t in range(H - 1, -1, -1):
            layer = p.product.layers[t]
            S = len(layer)
            v_t = torch.zeros((S + 2, N), dtype=torch.float64, device=p.device)
            v_t[S] = 1.0  # the accepting sink; the rejecting sink's row stays 0
            j_t = torch.zeros_like(v_t)  # the run is decided at a sink: nothing more is spent
            psi = torch.zeros((S, N), dtype=torch.int64, device=p.device)
            if S:
                w = torch.stack([_adversarial(v_next, p.tables[(t, s)], p.owner) for s in layer])
                if costs:
                    w = torch.cat([w, torch.stack([_costliest(j_next, p.tables[(t, s)], p.owner) for s in layer])])
                out = step(t, self.stage(w, operator))
                best, arg = out[0], out[1]
                # sums of probabilities can exceed 1 by rounding: a probability is at most 1
                v_t[:S], psi[:] = (best - slack).clamp_(0.0, 1.0), arg
                if costs:
                    j_t[:S] = out[2]
            values.append(v_t.cpu().numpy())
            cost_values.append(j_t.cpu().numpy())
            actions.append(psi.cpu().numpy())
            v_next, j_next = v_t, j_t
            self.progress("time step", H - t, H)
        v_init = _per_source(p, _adversarial(v_next, p.initial_table, p.owner)).cpu().numpy()
        if costs:
            self.cost_values = tuple(reversed(cost_values))
            self.j_init = _per_source(p, _costliest(j_next, p.initial_table, p.owner), "amax").cpu().numpy()
        return tuple(reversed(values)), tuple(reversed(actions)), v_init

    def kernels(self, cells: torch.Tensor, actions: torch.Tensor, operator: str) -> PairKernel | IntervalPairs:
        """The operator's kernel of pairs: a :class:`PairKernel` (centre, with its in-box and kept
        masses noted) or :class:`IntervalPairs`."""
        t0 = time.perf_counter()
        k: PairKernel | IntervalPairs
        if operator == "centre":
            k, inside_u, kept_u = self.p.u_kernel(cells, actions)
            self._note_mass(cells, inside_u, kept_u)
        else:
            k = interval_pairs(self.p, cells, actions)
        self.timings["kernel"] += time.perf_counter() - t0
        return k

    def evaluate(self, controller: Sequence[np.ndarray], operator: str = "centre",
                 memo: dict[tuple[str, int, int, bytes], PairKernel | IntervalPairs] | None = None
                 ) -> tuple[tuple[np.ndarray, ...], np.ndarray]:
        """Values of a fixed controller Ψ(t, s, q): the same recursion with Ψ's action instead of the max.
        ``memo`` keeps kernels of chunks across calls (the interval and plain operators share theirs)."""
        H = self.p.spec.horizon
        if len(controller) != H:
            raise ValueError(f"evaluate: the controller has {len(controller)} layers, the horizon is {H}")
        chunk = self._pair_chunk(operator)
        memo = {} if memo is None else memo

        def fixed(t: int, stage: Stage) -> tuple[torch.Tensor, torch.Tensor]:
            psi = self.fixed_layer(controller, t, stage.S)
            return self.fixed_values(stage, psi, operator, chunk, memo, (0, self.p.n_cells)), psi

        values, _, v_init = self.backward(fixed, operator)
        return values, v_init

    def fixed_layer(self, controller: Sequence[np.ndarray], t: int, S: int) -> torch.Tensor:
        """Layer t of a fixed controller as a tensor, checked: (S, N) indices of inputs."""
        p = self.p
        psi = torch.as_tensor(np.asarray(controller[t]), dtype=torch.int64, device=p.device)
        if psi.shape != (S, p.n_cells):
            raise ValueError(f"evaluate: the controller of layer {t} has shape {tuple(psi.shape)}, "
                             f"expected ({S}, {p.n_cells})")
        if psi.numel() and (int(psi.min()) < 0 or int(psi.max()) >= p.n_actions):
            raise ValueError(f"evaluate: the controller of layer {t} takes inputs outside 0 .. {p.n_actions - 1}")
        return psi

    def fixed_values(self, stage: Stage, psi: torch.Tensor, operator: str, chunk: int,
                     memo: dict[tuple[str, int, int, bytes], PairKernel | IntervalPairs],
                     cells: tuple[int, int]) -> torch.Tensor:
        """(S, hi - lo) values of the cells lo .. hi - 1 (``cells``, lo a multiple of ``chunk``) under
        the fixed actions ``psi`` (S, N): chunk by chunk of ``chunk`` cells, as every shard of a
        cluster computes them (the same chunks, so the same figures)."""
        p = self.p
        kind = "centre" if operator == "centre" else "interval"  # plain reads the interval kernel
        first, last = cells
        out = torch.empty((stage.S, last - first), dtype=torch.float64, device=p.device)
        t0 = time.perf_counter()
        for r in range(stage.S):
            for lo in range(first, last, chunk):
                hi = min(last, lo + chunk)
                idx = torch.arange(lo, hi, device=p.device)
                acts = psi[r, lo:hi]
                # a controller often repeats its actions across t: the kernel of a chunk is kept
                key = (kind, lo, idx.numel(), acts.cpu().numpy().tobytes())
                k = memo.get(key)
                if k is None:
                    if len(memo) > 64:
                        memo.clear()
                    k = memo[key] = self.kernels(idx, acts, operator)
                row = torch.tensor([r], device=p.device)
                out[r, lo - first:hi - first] = stage.values(p, idx, k, rows=row)[0]
        self.timings["dp"] += time.perf_counter() - t0
        return out


def interval_width_guess(win: Window) -> int:
    """Successors per pair of the interval operator, roughly: the window with room for the cell's image."""
    return int(np.prod(np.minimum(win.width + 3, win.counts)))


def evaluate_policy(problem: Problem, controller: Sequence[np.ndarray], max_memory: int | None = None,
                    operator: str = "centre", progress: Progress | None = None
                    ) -> tuple[tuple[np.ndarray, ...], np.ndarray]:
    """Values (per layer, and v_init per cell) of a fixed controller Ψ(t, s, q) under ``operator``."""
    return Recursion(problem, max_memory, progress).evaluate(controller, operator)
