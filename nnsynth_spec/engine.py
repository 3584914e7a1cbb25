"""The synthesis engine: the dynamic program of the paper's Algorithm 2 on the time-layered product.

    V_H(q, s) = 1 if s accepts at the end of the trace, else 0
    V_t(q, s) = max_u  Σ_q'  T(q' | q, u) · min over letters v of q'  V_{t+1}(q', δ(s, v))

over every input grid point (``exhaustive``: the AMYTISS-equivalent baseline) or over candidate
action sets per (cell, t) (``local``: what Project-by-Synth searches). The argmax controller
Ψ(t, s, q) takes the lowest action index among ties. Policy evaluation of a fixed controller runs the
same recursion without the max.

How it is fast: per (cell, action) pair the kernel (:mod:`nnsynth_spec.kernel`) is a short window of
probabilities per dimension, computed once and cached across t (the paper's U_buffer) within the
memory budget. Dimensions whose dynamics do not read any input ("state-only" dimensions) are
contracted once per cell and time step, before the actions are looked at; the input-dependent
dimensions are then contracted per pair, by gathering whole rows of the last dimension's windows.
Everything is batched torch in float64, chunked to the memory budget; nothing loops over cells or
actions in Python.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Callable, Sequence

import numpy as np
import torch
import torch.nn.functional as F

from . import expr as E
from . import limits
from .abstraction import Labelling, UniformGrid, init_cells, label_cells
from .automaton import Automaton, to_automaton
from .gp import of_model as gp_of_model
from .diagnostics import ModelError, ResourceError
from .kernel import PairKernel, Window, mass_accounting, pair_bytes, window_probabilities, window_size
from .limits import default_memory_budget  # noqa: F401 - re-exported: the budget's one definition
from .model import Model
from .product import Product
from .spec import Spec

Progress = Callable[[str, int, int], None]
MODES = ("exhaustive", "local")
# A local run keeps its preferred action (the NN's proposal) unless another candidate is better by more
# than this: differences below it are rounding in the kernel sums, and following them would make the
# controller jump between near-equal actions that no network can reproduce. The loss is <= H * TIE_TOLERANCE.
TIE_TOLERANCE = 1e-9


class ProblemTooLarge(ResourceError):
    """The problem cannot run within the memory budget (E605); the message says what it needs, the
    budget and what to change. The plan of :mod:`nnsynth_spec.limits` refuses such problems before
    they are built; this is the engine's own check, on the product it actually has."""


class NonFiniteDynamics(ModelError):
    """f(x, u) is NaN or infinite at some cell centre and input: the model is not usable there (E403,
    at the equation)."""


def _gib(n: float) -> str:
    return limits.format_bytes(n)


# ---------------------------------------------------------------------------------------------
# The problem: everything the DP needs, built once per (model, spec)


class Problem:
    """A model and a spec made ready for the DP: grid, labels, automaton, product, kernel geometry,
    and the transition cache that survives across calls."""

    def __init__(self, model: Model, spec: Spec, device: str = "cpu") -> None:
        self.model, self.spec = model, spec
        limits.check_sizes(model, spec)  # the documented caps, before anything is allocated
        self.device = torch.device(device)
        self.grid = UniformGrid.of(model)
        self.labelling: Labelling = label_cells(self.grid, spec)
        self.automaton: Automaton = to_automaton(spec)
        self.product = Product.build(self.automaton, spec.horizon, self.labelling)
        self.init_mask = init_cells(spec, self.labelling)
        # a learned error g(x, u): its posterior mean joins f, its variance the noise (gp.py)
        self.gp = gp_of_model(model)
        self.window = Window.of(model, None if self.gp is None else self.gp.max_variance)
        self.n_cells = self.grid.n_cells
        self.input_counts = tuple(model.input_counts)
        self.n_actions = model.n_inputs
        dtype = torch.float64
        self.centres = torch.as_tensor(self.grid.centres(), dtype=dtype, device=self.device)
        axes = [torch.as_tensor(model.input_points(j), dtype=dtype, device=self.device)
                for j in range(len(model.inputs))]
        mesh = torch.meshgrid(*axes, indexing="ij")
        self.actions = torch.stack([g.reshape(-1) for g in mesh], dim=1)  # (A, m), C order
        self.f = model.dynamics_torch()
        inputs = set(model.input_names)
        reads_input = [self.gp is not None or bool(E.names(eq.expr) & inputs) for eq in model.dynamics]
        self.u_dims = tuple(i for i, r in enumerate(reads_input) if r)
        self.x_dims = tuple(i for i, r in enumerate(reads_input) if not r)
        self.cell_index = torch.as_tensor(self.grid.multi_index(), device=self.device)  # (N, n)
        self.action_index = torch.as_tensor(
            np.stack(np.unravel_index(np.arange(self.n_actions), self.input_counts), axis=1), device=self.device)
        self.dim_tables = None if self.gp is not None else self._dimension_tables(model)
        self.tables = {(t, s): torch.as_tensor(self.product.successor_table(self.labelling, t, s), device=self.device)
                       for t in range(spec.horizon) for s in self.product.layers[t]}
        self.initial_table = torch.as_tensor(self.product.initial_table(self.labelling), device=self.device)
        self.cache = TransitionCache(self)
        self._x_kernel: tuple[PairKernel, torch.Tensor, torch.Tensor] | None = None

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

    def checked(self, mean: torch.Tensor, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """``mean`` unchanged, or a clear error where the dynamics are not a finite number."""
        bad = ~torch.isfinite(mean)
        if bool(bad.any()):
            row, dim = (int(i) for i in torch.nonzero(bad)[0])
            names = self.model.state_names
            point = ", ".join(f"{n} = {float(v):.6g}" for n, v in zip(names, x[row]))
            action = ", ".join(f"{n} = {float(v):.6g}" for n, v in zip(self.model.input_names, u[row]))
            raise NonFiniteDynamics(
                f"the dynamics of {names[dim]}' give {float(mean[row, dim])} at the cell centre ({point}) "
                f"under the input ({action})", self.model.dynamics[dim].span, code="E403",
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
        keys = np.stack(np.unravel_index(np.arange(math.prod(shape)), shape), axis=1) if shape else np.zeros((1, 0), int)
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
        uniq = torch.unique(ids)
        if self.ids.numel() == 0:
            return uniq
        pos = torch.searchsorted(self.ids, uniq).clamp(max=self.ids.numel() - 1)
        return uniq[self.ids[pos] != uniq]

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
        return self.kernel.index(pos), self.inside[pos], self.kept[pos]

    def get_range(self, first: int, count: int) -> tuple[PairKernel, torch.Tensor, torch.Tensor]:
        """The pairs first .. first + count - 1 (all cached): a slice when they are stored together."""
        pos = int(torch.searchsorted(self.ids, torch.tensor([first], device=self.ids.device)))
        end = pos + count
        if end <= self.ids.numel() and int(self.ids[end - 1]) == first + count - 1:
            sl = slice(pos, end)
            k = PairKernel(self.kernel.dims, self.kernel.start[sl], [q[sl] for q in self.kernel.prob])
            return k, self.inside[sl], self.kept[sl]
        return self.get(torch.arange(first, first + count, device=self.ids.device))


# ---------------------------------------------------------------------------------------------
# The contraction


def _padded_shape(win: Window, dims: Sequence[int]) -> list[int]:
    return [int(win.counts[i] + 2 * win.width[i]) for i in dims]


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


class _Stage:
    """The values W (S, n_1, ..., n_n) of one time step, prepared for gathering input-dependent
    windows: state-only dimensions contracted per cell, then the last input dimension unfolded."""

    def __init__(self, problem: Problem, values: torch.Tensor, chunk_elems: int) -> None:
        p, win = problem, problem.window
        S = values.shape[0]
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
            padded = torch.zeros([S, nu] + xpad, dtype=values.dtype, device=values.device)
            inner = tuple(slice(int(win.width[i]), int(win.width[i] + win.counts[i])) for i in x)
            padded[(slice(None), slice(None)) + inner] = perm.reshape([S, nu] + [counts[i] for i in x])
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
        padded = torch.zeros([S, ncell] + upad, dtype=self.grid.dtype, device=self.grid.device)
        inner = tuple(slice(int(win.width[i]), int(win.width[i] + win.counts[i])) for i in u)
        padded[(slice(None), slice(None)) + inner] = self.grid
        last = widths[-1]
        unfolded = padded.unfold(-1, last, 1)  # (..., PU_k - w_k + 1, w_k)
        self.upad, self.widths = upad, widths
        self.lead_strides = _strides(upad[:-1] + [upad[-1] - last + 1])
        self.rows = unfolded.reshape(S, -1, last).contiguous()
        self.cell_rows = int(math.prod(upad[:-1]) * (upad[-1] - last + 1))
        self.lead_offsets = _flat_offsets(widths[:-1], self.lead_strides[:-1], self.grid.device)

    def values(self, problem: Problem, cells: torch.Tensor, k: PairKernel, rows: torch.Tensor | None = None) -> torch.Tensor:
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


# ---------------------------------------------------------------------------------------------
# Results


@dataclass
class SynthesisResult:
    """What a synthesis run found. Values are probabilities of satisfying the spec (docs/semantics.md,
    "Semantics"): ``v_init[q]`` from cell q at x_0 (adversarial over q's letters); ``v_avg`` its mean
    over the init cells; ``values[t]`` rows per live state of layer t, then the two sinks."""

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

    @property
    def v_avg(self) -> float:
        return float(self.v_init[self.init_mask].mean()) if self.init_mask.any() else float("nan")

    @property
    def v_min(self) -> float:
        return float(self.v_init[self.init_mask].min()) if self.init_mask.any() else float("nan")

    @property
    def v_max(self) -> float:
        return float(self.v_init[self.init_mask].max()) if self.init_mask.any() else float("nan")

    def summary(self) -> dict:
        """The JSON summary of docs/cli.md."""
        return {
            "mode": self.mode, "cells": self.cells, "actions": self.actions,
            "actions_per_cell": self.actions_per_cell, "horizon": self.horizon,
            "init_cells": int(self.init_mask.sum()),
            "live_states_per_layer": [len(layer) for layer in self.layers],
            "v_avg": self.v_avg, "v_min": self.v_min, "v_max": self.v_max,
            "max_dropped_mass": self.max_dropped_mass, "max_outside_mass": self.max_outside_mass,
            "seconds": self.seconds, "timings": self.timings, "memory_estimate_bytes": self.memory_estimate,
            "device": self.device,
        }


# ---------------------------------------------------------------------------------------------
# The DP


class _Run:
    def __init__(self, problem: Problem, max_memory: int | None, progress: Progress | None) -> None:
        self.p = problem
        self.budget = max_memory if max_memory is not None else default_memory_budget()
        self.progress = progress or (lambda what, done, total: None)
        self.max_dropped = 0.0
        self.max_outside = 0.0
        self.timings = {"kernel": 0.0, "dp": 0.0}
        self.use_cache = False
        # elements of the largest temporary (a gather) per chunk: small enough to stay in cache-friendly
        # sizes, and an eighth of the budget at most
        self.chunk_elems = limits.chunk_elements(self.budget)
        self.resident = _resident_bytes(problem)

    def _estimate(self, pairs: int, cached_pairs: int) -> int:
        """What the problem holds and the DP adds (limits.run_bytes: the one formula the plan uses)."""
        p = self.p
        w = p.window
        return self.resident + limits.run_bytes(
            [len(layer) for layer in p.product.layers], p.n_cells, [int(c) for c in w.counts],
            [int(x) for x in w.width], p.u_dims, p.x_dims, self.chunk_elems, cached_pairs, p.cache.bytes_per_pair)

    def _pair_chunk(self) -> int:
        w = window_size(self.p.window, self.p.u_dims)
        smax = max([len(layer) for layer in self.p.product.layers] + [1])
        return max(1, self.chunk_elems // (w * smax))

    def _kernels(self, ids: torch.Tensor, use_cache: bool) -> tuple[PairKernel, torch.Tensor, torch.Tensor]:
        t0 = time.perf_counter()
        p = self.p
        if use_cache:
            k, inside, kept = p.cache.get(ids)
        else:
            k, inside, kept = p.u_kernel(ids // p.n_actions, ids % p.n_actions)
        self.timings["kernel"] += time.perf_counter() - t0
        return k, inside, kept

    def _note_mass(self, cells: torch.Tensor, inside_u: torch.Tensor, kept_u: torch.Tensor) -> None:
        _, in_x, kept_x = self.p.x_kernel()
        inside = in_x[cells] * inside_u
        kept = kept_x[cells] * kept_u
        self.max_dropped = max(self.max_dropped, float((inside - kept).max()))
        self.max_outside = max(self.max_outside, float((1 - inside).max()))

    def solve(self, candidates: torch.Tensor | None, mode: str, preferred: torch.Tensor | None = None
              ) -> SynthesisResult:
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
        use_cache = self.use_cache = fits and (candidates is None or p.dim_tables is None)
        if use_cache:
            t0 = time.perf_counter()
            ids = torch.arange(N * A, device=p.device) if all_ids is None else all_ids
            p.cache.add(p.cache.missing(ids), self._pair_chunk())
            self.timings["kernel"] += time.perf_counter() - t0

        t_dp = time.perf_counter()
        values, controller, v_init = self._backward(lambda t, stage: self._maximise(stage, candidates, t, K, preferred))
        self.timings["dp"] = time.perf_counter() - t_dp
        seconds = time.perf_counter() - t_start
        return SynthesisResult(
            mode=mode, cells=N, actions=A, actions_per_cell=K, horizon=H, v_init=v_init,
            init_mask=p.init_mask, values=values, controller=controller,
            layers=p.product.layers, max_dropped_mass=self.max_dropped, max_outside_mass=self.max_outside,
            seconds=seconds, timings=dict(self.timings), memory_estimate=self._estimate(distinct, distinct if use_cache else 0),
            device=str(p.device),
        )

    def _maximise(self, stage: _Stage, candidates: torch.Tensor | None, t: int, K: int,
                  preferred: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        p = self.p
        N, A = p.n_cells, p.n_actions
        S = stage.S
        best = torch.empty((S, N), dtype=torch.float64, device=p.device)
        arg = torch.empty((S, N), dtype=torch.int64, device=p.device)
        cells_per_chunk = max(1, self._pair_chunk() // K)
        # the recursion runs backwards: the last layer with a live state comes first
        first_live = max(t for t in range(p.spec.horizon) if p.product.layers[t])
        for lo in range(0, N, cells_per_chunk):
            hi = min(N, lo + cells_per_chunk)
            cells = torch.arange(lo, hi, device=p.device)
            if candidates is None:
                acts = torch.arange(A, device=p.device).repeat(hi - lo)
            else:
                acts = candidates[t, lo:hi].reshape(-1)
            pair_cells = cells.repeat_interleave(K)
            ids = pair_cells * A + acts
            if candidates is None and self.use_cache:
                t0 = time.perf_counter()
                k, inside_u, kept_u = p.cache.get_range(lo * A, (hi - lo) * A)
                self.timings["kernel"] += time.perf_counter() - t0
            else:
                k, inside_u, kept_u = self._kernels(ids, self.use_cache)
            # exhaustive pairs repeat at every step with live states: the first such step sees them all
            if candidates is not None or t == first_live:
                self._note_mass(pair_cells, inside_u, kept_u)
            vals = stage.values(p, pair_cells, k).reshape(S, hi - lo, K)
            m, i = vals.max(dim=2)  # the first maximum: the lowest candidate index among ties
            block = acts.reshape(hi - lo, K)
            if preferred is not None:
                pref = preferred[t, :S, lo:hi]  # (S, cells): each among its cell's candidates
                at = (block[None, :, :] == pref[:, :, None]).to(torch.int8).argmax(dim=2)
                v_pref = vals.gather(2, at[:, :, None])[:, :, 0]
                keep = v_pref >= m - TIE_TOLERANCE
                i = torch.where(keep, at, i)
                m = torch.where(keep, v_pref, m)
            best[:, lo:hi] = m
            arg[:, lo:hi] = block[torch.arange(hi - lo, device=p.device)[None, :], i]
        return best, arg

    def _backward(self, step: Callable[[int, _Stage], tuple[torch.Tensor, torch.Tensor]]
                  ) -> tuple[tuple[np.ndarray, ...], tuple[np.ndarray, ...], np.ndarray]:
        """The recursion from t = H - 1 down to 0; ``step(t, stage)`` gives (values, actions) of
        layer t's live states. Returns the values and actions per layer and v_init per cell."""
        p = self.p
        H, N = p.spec.horizon, p.n_cells
        v_next = torch.zeros((len(p.product.layers[H]) + 2, N), dtype=torch.float64, device=p.device)
        v_next[:] = torch.as_tensor(p.product.terminal_values(), device=p.device)[:, None]
        values: list[np.ndarray] = [v_next.cpu().numpy()]
        actions: list[np.ndarray] = []
        for t in range(H - 1, -1, -1):
            layer = p.product.layers[t]
            S = len(layer)
            v_t = torch.zeros((S + 2, N), dtype=torch.float64, device=p.device)
            v_t[S] = 1.0  # the accepting sink; the rejecting sink's row stays 0
            psi = torch.zeros((S, N), dtype=torch.int64, device=p.device)
            if S:
                w = torch.stack([_adversarial(v_next, p.tables[(t, s)]) for s in layer])
                best, arg = step(t, _Stage(p, w, self.chunk_elems))
                # sums of probabilities can exceed 1 by rounding: a probability is at most 1
                v_t[:S], psi[:] = best.clamp_(0.0, 1.0), arg
            values.append(v_t.cpu().numpy())
            actions.append(psi.cpu().numpy())
            v_next = v_t
            self.progress("time step", H - t, H)
        v_init = _adversarial(v_next, p.initial_table).cpu().numpy()
        return tuple(reversed(values)), tuple(reversed(actions)), v_init

    def evaluate(self, controller: Sequence[np.ndarray]) -> tuple[tuple[np.ndarray, ...], np.ndarray]:
        """Values of a fixed controller: the same recursion with Ψ's action instead of the max."""
        p = self.p
        N = p.n_cells
        chunk = self._pair_chunk()

        def fixed(t: int, stage: _Stage) -> tuple[torch.Tensor, torch.Tensor]:
            psi = torch.as_tensor(np.asarray(controller[t]), dtype=torch.int64, device=p.device)
            if psi.shape != (stage.S, N):
                raise ValueError(f"evaluate: the controller of layer {t} has shape {tuple(psi.shape)}, "
                                 f"expected ({stage.S}, {N})")
            out = torch.empty((stage.S, N), dtype=torch.float64, device=p.device)
            for r in range(stage.S):
                for lo in range(0, N, chunk):
                    cells = torch.arange(lo, min(N, lo + chunk), device=p.device)
                    k, inside_u, kept_u = p.u_kernel(cells, psi[r, lo:lo + chunk])
                    self._note_mass(cells, inside_u, kept_u)
                    out[r, lo:lo + chunk] = stage.values(p, cells, k, rows=torch.tensor([r], device=p.device))[0]
            return out, psi

        values, _, v_init = self._backward(fixed)
        return values, v_init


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


def _adversarial(v_next: torch.Tensor, table: torch.Tensor) -> torch.Tensor:
    """min over the letters a cell may have of the next layer's value: (N,) from rows ``table``."""
    cells = torch.arange(table.shape[0], device=table.device)[:, None]
    return v_next[table, cells].min(dim=1).values


# ---------------------------------------------------------------------------------------------
# Public entry points


def synthesize(model: Model, spec: Spec, mode: str = "exhaustive", *, candidates: np.ndarray | None = None,
               preferred: np.ndarray | None = None, device: str = "cpu", max_memory: int | None = None, progress: Progress | None = None,
               problem: Problem | None = None) -> SynthesisResult:
    """Synthesize a controller by the DP on the product.

    ``mode="exhaustive"`` searches every input grid point; ``mode="local"`` searches ``candidates``,
    an integer array (H, cells, K) of flat input-grid indices per (t, cell). ``preferred`` (optional,
    local only), an integer array (H, S, cells) with S at least the widest layer's live states, names
    one candidate per (t, state, cell) that is kept unless another is better by more than
    ``TIE_TOLERANCE`` (the NN's proposal, so that the controller stays learnable). ``max_memory`` is the
    budget in bytes (default: half of the available memory). Pass a ``problem`` (from
    :class:`Problem`) to reuse its transition cache across calls.
    """
    if mode not in MODES:
        raise ValueError(f"synthesize: mode must be one of {', '.join(MODES)}, not {mode!r}")
    problem = problem or Problem(model, spec, device)
    cand = None
    if mode == "local":
        if candidates is None:
            raise ValueError("synthesize: mode='local' needs candidates (H, cells, K)")
        cand = torch.as_tensor(np.sort(np.asarray(candidates), axis=-1), dtype=torch.int64, device=problem.device)
        expected = (spec.horizon, problem.n_cells)
        if cand.ndim != 3 or tuple(cand.shape[:2]) != expected:
            raise ValueError(f"synthesize: candidates must have shape (H={expected[0]}, cells={expected[1]}, K)")
        if int(cand.min()) < 0 or int(cand.max()) >= problem.n_actions:
            raise ValueError(f"synthesize: candidate indices must lie in 0 .. {problem.n_actions - 1}")
    pref = None
    if preferred is not None:
        if cand is None:
            raise ValueError("synthesize: preferred actions need mode='local' and candidates")
        pref = torch.as_tensor(np.asarray(preferred), dtype=torch.int64, device=problem.device)
        widest = max([len(layer) for layer in problem.product.layers[:spec.horizon]] + [1])
        if pref.ndim != 3 or pref.shape[0] != spec.horizon or pref.shape[1] < widest or pref.shape[2] != problem.n_cells:
            raise ValueError(f"synthesize: preferred must have shape (H={spec.horizon}, S>={widest}, "
                             f"cells={problem.n_cells})")
        if not bool((cand[:, None, :, :] == pref[:, :, :, None]).any(dim=3).all()):
            raise ValueError("synthesize: every preferred action must be among its cell's candidates")
    result = _Run(problem, max_memory, progress).solve(cand, mode, pref)
    if cand is not None:
        result.candidates = cand.cpu().numpy()
    return result


def window_candidates(input_counts: Sequence[int], centre: np.ndarray, size: int | Sequence[int]) -> np.ndarray:
    """Candidate sets of ``size`` grid points per input dimension around flat action indices
    ``centre`` (any shape), shifted to lie inside U: shape ``centre.shape + (Π size,)``, sorted.
    This is Project-by-Synth's I x I window (the paper's 4, 16, 49, 100 local actions)."""
    counts = np.asarray(input_counts)
    sizes = np.broadcast_to(np.asarray(size), counts.shape)
    if np.any(sizes < 1) or np.any(sizes > counts):
        raise ValueError(f"window_candidates: sizes must lie in 1 .. {counts.tolist()}, got {sizes.tolist()}")
    idx = np.stack(np.unravel_index(np.asarray(centre), tuple(counts)), axis=-1)  # (..., m)
    start = np.clip(idx - (sizes - 1) // 2, 0, counts - sizes)
    offsets = np.stack(np.unravel_index(np.arange(int(np.prod(sizes))), tuple(sizes)), axis=-1)  # (K, m)
    points = start[..., None, :] + offsets  # (..., K, m)
    flat = np.ravel_multi_index(tuple(np.moveaxis(points, -1, 0)), tuple(counts))
    return np.sort(flat, axis=-1)


def evaluate_policy(problem: Problem, controller: Sequence[np.ndarray], max_memory: int | None = None
                    ) -> tuple[tuple[np.ndarray, ...], np.ndarray]:
    """Values (per layer, and v_init per cell) of a fixed controller Ψ(t, s, q)."""
    return _Run(problem, max_memory, None).evaluate(controller)
