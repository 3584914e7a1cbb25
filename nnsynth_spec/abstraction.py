"""The grid abstraction: cells of the state space and their region labels.

:class:`UniformGrid` numbers the cells of a model's state box (C order: the first state varies
slowest) and gives their bounds and centres. :func:`label_cells` decides, for every cell and every
region of a spec, whether the cell is inside, outside or partial:

- inside: the whole cell lies in the region (its closure);
- outside: the cell meets the region at most on a set of measure zero (a shared face);
- partial: otherwise. Partial cells are adversarial downstream (docs/semantics.md, "Labels").

Boundaries carry no probability under Gaussian noise and uniform initial states, so a cell that only
touches a region is outside it. Grid edges and region bounds written in decimal are compared with a
tolerance of 1e-9 of the cell width (the grid's own tolerance), so ``x in [5, 7]`` on a grid of step
0.5 starting at -10 is exactly aligned. Boxes and single half-spaces are decided by the cell's
extreme vertices; a polytope with several general half-spaces is decided exactly by a linear program
for the cells the vertex test leaves open.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np

from . import formula as L
from .diagnostics import DiagnosticWarning, ResourceError, SpecError
from .limits import MAX_PARTIAL_REGIONS, check_refine
from .model import Model
from .spec import Region, Spec

ALIGN_TOLERANCE = 1e-9  # relative to the cell width, as the grid's (hi - lo) / step check
MAX_REGIONS = 62  # region valuations are int64 bitmasks


def unravel(flat: np.ndarray, counts) -> np.ndarray:
    """(..., n) per-dimension indices of flat C-order indices of any shape. (numpy 2.4's
    ``unravel_index`` returns zeros past its first 8 192 elements for some shapes with a trailing
    axis of length 1 — tests/test_abstraction.py — so the indices go through it flat.)"""
    flat = np.asarray(flat)
    counts = tuple(int(c) for c in counts)
    return np.stack(np.unravel_index(flat.reshape(-1), counts), axis=-1).reshape(flat.shape + (len(counts),))


@dataclass(frozen=True)
class UniformGrid:
    """The cells of the state box ``[lo, hi]`` with ``counts[i]`` cells along dimension i."""

    lo: tuple[float, ...]
    hi: tuple[float, ...]
    counts: tuple[int, ...]

    @classmethod
    def of(cls, model: Model) -> "UniformGrid":
        return cls(tuple(s.lo for s in model.states), tuple(s.hi for s in model.states),
                   model.cell_counts)

    def __post_init__(self) -> None:
        if not (len(self.lo) == len(self.hi) == len(self.counts)):
            raise ValueError("UniformGrid: lo, hi and counts must have one entry per dimension")
        if any(n < 1 for n in self.counts) or any(a >= b for a, b in zip(self.lo, self.hi)):
            raise ValueError("UniformGrid: counts must be >= 1 and lo < hi in every dimension")

    @property
    def dim(self) -> int:
        return len(self.counts)

    @property
    def n_cells(self) -> int:
        return math.prod(self.counts)

    @property
    def steps(self) -> np.ndarray:
        return (np.asarray(self.hi) - np.asarray(self.lo)) / np.asarray(self.counts)

    def edges(self, i: int) -> np.ndarray:
        """The counts[i] + 1 cell boundaries of dimension i (both ends exact)."""
        return np.linspace(self.lo[i], self.hi[i], self.counts[i] + 1)

    def multi_index(self, cells: np.ndarray | None = None) -> np.ndarray:
        """(N, dim) per-dimension indices of the given flat cell numbers (all cells by default)."""
        cells = np.arange(self.n_cells) if cells is None else np.asarray(cells)
        return unravel(cells, self.counts)

    def flat_index(self, multi: np.ndarray) -> np.ndarray:
        return np.ravel_multi_index(tuple(np.moveaxis(np.asarray(multi), -1, 0)), self.counts)

    def bounds(self, cells: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Lower and upper corners, each (N, dim), of the given cells (all by default)."""
        idx = self.multi_index(cells)
        lo = np.empty(idx.shape, dtype=np.float64)
        hi = np.empty(idx.shape, dtype=np.float64)
        for i in range(self.dim):
            e = self.edges(i)
            lo[:, i], hi[:, i] = e[idx[:, i]], e[idx[:, i] + 1]
        return lo, hi

    def centres(self, cells: np.ndarray | None = None) -> np.ndarray:
        lo, hi = self.bounds(cells)
        return (lo + hi) / 2

    def locate(self, x: np.ndarray) -> np.ndarray:
        """The flat cell number of each point of x (..., dim); -1 outside the box. Upper faces
        belong to the upper cell, except the box's own upper face."""
        x = np.asarray(x, dtype=np.float64)
        lo, hi, n = np.asarray(self.lo), np.asarray(self.hi), np.asarray(self.counts)
        inside = np.all((x >= lo) & (x <= hi), axis=-1)
        idx = np.floor((x - lo) / (hi - lo) * n).astype(np.int64)
        idx = np.clip(idx, 0, n - 1)
        flat = np.ravel_multi_index(tuple(np.moveaxis(idx, -1, 0)), self.counts)
        return np.where(inside, flat, -1)


@dataclass(frozen=True)
class Labelling:
    """Per cell, bitmasks over ``regions`` (bit i: regions[i]): where the cell is surely inside, and
    where it is partial. A cell's possible letters are ``inside | any subset of partial``."""

    regions: tuple[str, ...]
    inside: np.ndarray
    partial: np.ndarray
    warnings: tuple[DiagnosticWarning, ...] = field(default=(), compare=False)

    @property
    def n_cells(self) -> int:
        return int(self.inside.size)

    def bit(self, region: str) -> int:
        return self.regions.index(region)

    def status(self, region: str) -> np.ndarray:
        """Per cell: 1 inside, 0 outside, -1 partial."""
        b = self.bit(region)
        ins = (self.inside >> b) & 1
        par = (self.partial >> b) & 1
        return np.where(par == 1, -1, ins)

    def counts(self, region: str) -> tuple[int, int, int]:
        """(inside, partial, outside) cell counts of a region."""
        st = self.status(region)
        return int(np.sum(st == 1)), int(np.sum(st == -1)), int(np.sum(st == 0))

    def letters(self, cell: int) -> list[frozenset[str]]:
        """Every letter (set of regions) the points of a cell may have."""
        out = []
        for m in expand_masks(int(self.inside[cell]), int(self.partial[cell])):
            out.append(frozenset(r for i, r in enumerate(self.regions) if m >> i & 1))
        return out

    def groups(self, relevant: int = -1) -> tuple[np.ndarray, list[list[int]]]:
        """Cells grouped by their possible letters restricted to the ``relevant`` bits:
        ``(group of each cell, [possible masks of each group])`` — few groups, so callers can work
        per group instead of per cell."""
        keys = np.stack([self.inside & relevant, self.partial & relevant], axis=-1)
        uniq, inverse = np.unique(keys, axis=0, return_inverse=True)
        masks = [expand_masks(int(i), int(p)) for i, p in uniq]
        return inverse.reshape(-1), masks


def expand_masks(inside: int, partial: int) -> list[int]:
    """``inside`` combined with every subset of the ``partial`` bits."""
    bits = [b for b in range(MAX_REGIONS + 1) if partial >> b & 1]
    if len(bits) > MAX_PARTIAL_REGIONS:  # 2^bits letters: refused before they are listed
        raise ResourceError(f"a cell lies partly inside {len(bits)} regions: its {2 ** len(bits):,} possible "
                            f"letters are more than the 2^{MAX_PARTIAL_REGIONS} nnsynth follows", None,
                            code="E604", hint="align the regions with the grid (W303 names the unaligned ones)",
                            needed=len(bits), limit=MAX_PARTIAL_REGIONS, unit="regions partly over one cell",
                            knob="the regions' bounds (align them with the grid)")
    out = []
    for k in range(1 << len(bits)):
        m = inside
        for j, b in enumerate(bits):
            if k >> j & 1:
                m |= 1 << b
        out.append(m)
    return out


def _halfspace_extremes(a: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """min and max of a . x over each box [lo, hi] (rows)."""
    p, q = lo * a, hi * a
    return np.minimum(p, q).sum(axis=1), np.maximum(p, q).sum(axis=1)


def _label_region(region: Region, lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(inside, outside) booleans per cell for one region."""
    width = hi - lo
    inside = np.ones(lo.shape[0], dtype=bool)
    outside = np.zeros(lo.shape[0], dtype=bool)
    for h in region.halfspaces:
        a = np.asarray(h.coefficients)
        mn, mx = _halfspace_extremes(a, lo, hi)
        tol = ALIGN_TOLERANCE * (np.abs(a) * width).sum(axis=1)
        inside &= mx <= h.bound + tol      # the whole cell satisfies a.x <= b (boundary: measure 0)
        outside |= mn >= h.bound - tol     # the cell meets a.x < b nowhere
    axis_aligned = all(np.count_nonzero(h.coefficients) == 1 for h in region.halfspaces)
    if not axis_aligned and len(region.halfspaces) > 1:
        open_cells = np.flatnonzero(~inside & ~outside)
        if open_cells.size:
            outside[open_cells] = ~_interiors_meet(region, lo[open_cells], hi[open_cells])
    return inside, outside & ~inside


def _interiors_meet(region: Region, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Whether each cell's interior meets the polytope's interior, by a linear program per cell:
    maximise the margin s with a_j . x + |a_j| s <= b_j and lo + s <= x <= hi - s."""
    from scipy.optimize import linprog

    n = lo.shape[1]
    a = np.array([h.coefficients for h in region.halfspaces], dtype=np.float64)
    b = np.array([h.bound for h in region.halfspaces], dtype=np.float64)
    norms = np.linalg.norm(a, axis=1)
    a_ub = np.vstack([np.hstack([a, norms[:, None]]),
                      np.hstack([-np.eye(n), np.ones((n, 1))]),
                      np.hstack([np.eye(n), np.ones((n, 1))])])
    cost = np.zeros(n + 1)
    cost[-1] = -1.0
    out = np.zeros(lo.shape[0], dtype=bool)
    for k in range(lo.shape[0]):
        b_ub = np.concatenate([b, -lo[k], hi[k]])
        scale = float(np.max(hi[k] - lo[k]))
        res = linprog(cost, A_ub=a_ub, b_ub=b_ub, bounds=[(None, None)] * n + [(None, scale)], method="highs")
        out[k] = res.status == 0 and -res.fun > ALIGN_TOLERANCE * scale
    return out


def _whole_cell_hint(region: Region, grid: UniformGrid) -> str:
    """What grid would hold a whole cell of ``region``: per axis-aligned side, cells at most half as
    wide as the region (then one fits wherever the edges fall)."""
    lo, hi = np.array(grid.lo, dtype=np.float64), np.array(grid.hi, dtype=np.float64)
    for h in region.halfspaces:
        nonzero = [i for i, a in enumerate(h.coefficients) if a != 0]
        if len(nonzero) != 1:
            return "refine the grid (--refine auto or a smaller step) or enlarge the region"
        i = nonzero[0]
        where = h.bound / h.coefficients[i]
        if h.coefficients[i] > 0:
            hi[i] = min(hi[i], where)
        else:
            lo[i] = max(lo[i], where)
    width = (np.array(grid.hi) - np.array(grid.lo)) / np.array(grid.counts)
    extent = np.maximum(hi - lo, 1e-300)
    factor = int(max(1, math.ceil(float(np.max(2 * width / extent)))))
    return (f"cells at most half as wide as the region hold one whole: --refine {factor} (or a step that "
            f"small), or align the region's bounds with cell edges")


def label_cells(grid: UniformGrid, spec: Spec) -> Labelling:
    """Label every cell of ``grid`` for every region of ``spec``; warn about unaligned regions."""
    if len(spec.regions) > MAX_REGIONS:
        raise ValueError(f"label_cells: at most {MAX_REGIONS} regions are supported, got {len(spec.regions)}")
    lo, hi = grid.bounds()
    inside_bits = np.zeros(grid.n_cells, dtype=np.int64)
    partial_bits = np.zeros(grid.n_cells, dtype=np.int64)
    warnings = []
    for b, region in enumerate(spec.regions):
        inside, outside = _label_region(region, lo, hi)
        partial = ~inside & ~outside
        inside_bits |= inside.astype(np.int64) << b
        partial_bits |= partial.astype(np.int64) << b
        n_partial = int(partial.sum())
        if n_partial and not inside.any():
            warnings.append(DiagnosticWarning(
                f"region '{region.name}' contains no whole cell of the grid: its {n_partial} partial cells are "
                "treated adversarially, so a formula that must reach it never counts it as reached (V is 0 "
                "where it needs it)", region.span, code="W305",
                hint=_whole_cell_hint(region, grid)))
        elif n_partial:
            warnings.append(DiagnosticWarning(
                f"region '{region.name}' is not aligned with the grid: {n_partial} of {grid.n_cells} cells "
                "are partly inside; they are treated adversarially", region.span, code="W303",
                hint="align the region's bounds with cell edges to label every cell exactly"))
        elif not inside.any():
            warnings.append(DiagnosticWarning(
                f"region '{region.name}' contains no cell of the grid and meets none", region.span,
                code="W304", hint="it is false everywhere on this grid"))
    return Labelling(tuple(spec.region_names), inside_bits, partial_bits, tuple(warnings))


def init_cells(spec: Spec, labelling: Labelling) -> np.ndarray:
    """The cells that meet the init set: some letter the cell may have satisfies init (all cells
    when the spec has no init). V_avg is the mean over these cells."""
    if spec.init is None:
        return np.ones(labelling.n_cells, dtype=bool)
    group, masks = labelling.groups()
    ok = np.array([any(_holds_now(spec.init, m, labelling.regions) for m in ms) for ms in masks], dtype=bool)
    mask = ok[group]
    if not mask.any():  # V_avg would be the mean of nothing
        raise SpecError("init selects no cell of the grid", spec.init.span, code="E319",
                        hint="init is a Boolean combination of regions that some cell must meet; check the "
                             "regions it names against the grid")
    return mask


def _holds_now(f: L.Formula, mask: int, regions: Sequence[str]) -> bool:
    """A propositional formula on one letter given as a bitmask."""
    if isinstance(f, L.Const):
        return f.value
    if isinstance(f, L.Atom):
        return bool(mask >> regions.index(f.name) & 1)
    if isinstance(f, L.Not):
        return not _holds_now(f.arg, mask, regions)
    if isinstance(f, L.And):
        return _holds_now(f.left, mask, regions) and _holds_now(f.right, mask, regions)
    if isinstance(f, L.Or):
        return _holds_now(f.left, mask, regions) or _holds_now(f.right, mask, regions)
    if isinstance(f, L.Implies):
        return (not _holds_now(f.left, mask, regions)) or _holds_now(f.right, mask, regions)
    if isinstance(f, L.Iff):
        return _holds_now(f.left, mask, regions) == _holds_now(f.right, mask, regions)
    raise ValueError(f"init must be propositional: {L.to_source(f)}")


def refined(model: Model, spec: Spec, factor: int) -> tuple[Model, Spec]:
    """The model with every state dimension's cells split ``factor`` ways (the synthesis and
    certificate grid of ``--refine factor``)."""
    if factor < 1:
        raise ValueError("refined: the factor is a whole number >= 1")
    check_refine(model, factor)  # E607 before the refined grid exists
    if factor == 1:
        return model, spec
    return regridded(model, spec, [c * factor for c in model.cell_counts])


def regridded(model: Model, spec: Spec, cells: Sequence[int]) -> tuple[Model, Spec]:
    """The model with ``cells[i]`` cells along state i (:meth:`Model.with_cells`), and its spec: a
    spec's checks read the states' names and boxes, never their grids, so it holds unchanged."""
    return model.with_cells(cells), spec
