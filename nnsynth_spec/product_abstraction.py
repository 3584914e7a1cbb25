"""The product abstraction of a model and a spec: the one object every later stage reads.

Synthesis (:mod:`nnsynth_spec.engine`), policy evaluation and the certificate's bound
(:mod:`nnsynth_spec.bellman`, :mod:`nnsynth_spec.bound`), the export and the report all start from a
:class:`ProductAbstraction` built by :func:`build_abstraction`: the grid, the cells' labels, the
formula's automaton, the time-layered product, its successor tables and initial table, the init
mask, the input grid and the kernel's window geometry. Nothing else builds these.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .abstraction import Labelling, UniformGrid, init_cells, label_cells
from .automaton import Automaton, to_automaton
from .gp import GPError
from .gp import of_model as gp_of_model
from .kernel import Window
from .model import Model
from .product import Product
from .spec import Spec


@dataclass(frozen=True)
class Leaves:
    """A non-uniform grid: the leaves of a tree of cells over a uniform *lattice* (the model's grid
    refined ``finest`` times per dimension, a power of two). A leaf of level l is a box of
    ``finest >> l`` lattice cells per dimension, aligned to its size; level 0 leaves are the model's
    own cells. Controllers act per leaf; the kernel's windows and the labels of landing points are
    the lattice's, so a leaf's landing mass is exact over its lattice cells (docs/objectives.md)."""

    finest: int  # lattice cells per model cell per dimension
    corner: np.ndarray  # (L, n) lattice index of each leaf's lowest cell
    size: np.ndarray  # (L,) lattice cells per dimension of each leaf
    owner: np.ndarray  # (N_lattice,) the leaf each lattice cell lies in

    @classmethod
    def coarsest(cls, lattice: UniformGrid, finest: int) -> "Leaves":
        """One leaf per model cell (the lattice's ``finest``-blocks)."""
        if finest < 1 or finest & (finest - 1):
            raise ValueError("Leaves: the finest refinement is a power of two")
        base = tuple(c // finest for c in lattice.counts)
        idx = np.stack(np.unravel_index(np.arange(math.prod(base)), base), axis=1) * finest
        return cls.of(lattice, finest, idx, np.full(idx.shape[0], finest, dtype=np.int64))

    @classmethod
    def of(cls, lattice: UniformGrid, finest: int, corner: np.ndarray, size: np.ndarray) -> "Leaves":
        owner = np.full(lattice.n_cells, -1, dtype=np.int64)
        multi = lattice.multi_index()
        for k in np.unique(size):  # leaves of one size at once
            sel = np.flatnonzero(size == k)
            key = np.ravel_multi_index(tuple((corner[sel] // k).T), tuple(c // k for c in lattice.counts))
            lookup = np.full(math.prod(c // k for c in lattice.counts), -1, dtype=np.int64)
            lookup[key] = sel
            mine = lookup[np.ravel_multi_index(tuple((multi // k).T), tuple(c // k for c in lattice.counts))]
            owner = np.where(mine >= 0, mine, owner)
        if np.any(owner < 0):
            raise ValueError("Leaves: the leaves do not cover the lattice")
        return cls(finest, np.asarray(corner, dtype=np.int64), np.asarray(size, dtype=np.int64), owner)

    @property
    def n_leaves(self) -> int:
        return int(self.size.size)

    def split(self, lattice: UniformGrid, which: np.ndarray) -> "Leaves":
        """Each leaf of ``which`` (indices) of size > 1 replaced by its 2^n halves."""
        which = np.unique(np.asarray(which, dtype=np.int64))
        which = which[self.size[which] > 1]
        keep = np.setdiff1d(np.arange(self.n_leaves), which)
        n = self.corner.shape[1]
        offsets = np.stack(np.unravel_index(np.arange(2 ** n), (2,) * n), axis=1)  # (2^n, n)
        half = self.size[which] // 2
        children = (self.corner[which][:, None, :] + offsets[None, :, :] * half[:, None, None]).reshape(-1, n)
        corner = np.concatenate([self.corner[keep], children])
        size = np.concatenate([self.size[keep], np.repeat(half, 2 ** n)])
        return Leaves.of(lattice, self.finest, corner, size)

    def bounds(self, lattice: UniformGrid) -> tuple[np.ndarray, np.ndarray]:
        """(L, n) lower and upper corners of the leaves."""
        steps = lattice.steps
        lo = np.asarray(lattice.lo) + self.corner * steps
        hi = np.asarray(lattice.lo) + (self.corner + self.size[:, None]) * steps
        # the box's own edges exactly (as the lattice's edges are)
        top = self.corner + self.size[:, None] == np.asarray(lattice.counts)
        hi = np.where(top, np.asarray(lattice.hi), hi)
        return lo, hi


@dataclass(frozen=True)
class ProductAbstraction:
    """The grid abstraction of ``model`` times the automaton of ``spec``'s formula."""

    model: Model
    spec: Spec
    grid: UniformGrid
    labelling: Labelling
    automaton: Automaton
    product: Product
    init_mask: np.ndarray  # (N,) the cells V_avg averages over
    window: Window
    tables: dict[tuple[int, int], np.ndarray]  # (t, live state) -> (N, letters) rows of layer t + 1
    initial_table: np.ndarray  # (N, letters) rows of layer 0 after reading x_0's letter
    actions: np.ndarray  # (A, m) the input grid points, C order (the first input varies slowest)
    gp: GPError | None = None
    leaves: Leaves | None = None  # a non-uniform grid of sources over this grid (None: its own cells)

    @classmethod
    def build(cls, model: Model, spec: Spec, gp: GPError | None = None,
              leaves: Leaves | None = None) -> "ProductAbstraction":
        """:func:`build_abstraction`, the one way to make one."""
        return build_abstraction(model, spec, gp, leaves)

    @property
    def n_cells(self) -> int:
        return self.grid.n_cells

    @property
    def n_sources(self) -> int:
        """The cells a controller acts on: the leaves, or the grid's cells."""
        return self.grid.n_cells if self.leaves is None else self.leaves.n_leaves

    def source_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        return self.grid.bounds() if self.leaves is None else self.leaves.bounds(self.grid)

    def source_centres(self) -> np.ndarray:
        lo, hi = self.source_bounds()
        return (lo + hi) / 2

    @property
    def owner(self) -> np.ndarray:
        """(N,) the source of each grid cell."""
        return np.arange(self.grid.n_cells) if self.leaves is None else self.leaves.owner

    def source_weights(self) -> np.ndarray:
        """(sources,) how many init cells of the grid each source holds: V_avg's weights."""
        return np.bincount(self.owner, weights=self.init_mask.astype(np.float64), minlength=self.n_sources)

    @property
    def n_actions(self) -> int:
        return int(self.actions.shape[0])

    @property
    def horizon(self) -> int:
        return self.spec.horizon


def input_grid(model: Model) -> np.ndarray:
    """Every input grid point, (A, m) in C order: the flat action index of the controller."""
    axes = [model.input_points(j) for j in range(len(model.inputs))]
    mesh = np.meshgrid(*axes, indexing="ij")
    return np.stack([g.reshape(-1) for g in mesh], axis=1)


def build_abstraction(model: Model, spec: Spec, gp: GPError | None = None,
                      leaves: Leaves | None = None) -> ProductAbstraction:
    """The product abstraction. ``gp``: the model's learned error (default: fitted from its
    ``error gp`` file, if it has one); ``leaves``: a non-uniform grid of sources over the model's grid."""
    gp = gp if gp is not None else gp_of_model(model)
    grid = UniformGrid.of(model)
    labelling = label_cells(grid, spec)
    automaton = to_automaton(spec)
    product = Product.build(automaton, spec.horizon, labelling)
    tables = {(t, s): product.successor_table(labelling, t, s)
              for t in range(spec.horizon) for s in product.layers[t]}
    window = Window.of(model, None if gp is None else gp.max_variance)
    return ProductAbstraction(model, spec, grid, labelling, automaton, product, init_cells(spec, labelling),
                              window, tables, product.initial_table(labelling), input_grid(model), gp, leaves)
