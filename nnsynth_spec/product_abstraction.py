"""The product abstraction of a model and a spec: the one object every later stage reads.

Synthesis (:mod:`nnsynth_spec.engine`), policy evaluation and the certificate's bound
(:mod:`nnsynth_spec.bellman`, :mod:`nnsynth_spec.bound`), the export and the report all start from a
:class:`ProductAbstraction` built by :func:`build_abstraction`: the grid, the cells' labels, the
formula's automaton, the time-layered product, its successor tables and initial table, the init
mask, the input grid and the kernel's window geometry. Nothing else builds these.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .abstraction import Labelling, UniformGrid, init_cells, label_cells
from .automaton import Automaton, to_automaton
from .gp import GPError, of_model as gp_of_model
from .kernel import Window
from .model import Model
from .product import Product
from .spec import Spec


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

    @classmethod
    def build(cls, model: Model, spec: Spec, gp: GPError | None = None) -> "ProductAbstraction":
        """:func:`build_abstraction`, the one way to make one."""
        return build_abstraction(model, spec, gp)

    @property
    def n_cells(self) -> int:
        return self.grid.n_cells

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


def build_abstraction(model: Model, spec: Spec, gp: GPError | None = None) -> ProductAbstraction:
    """The product abstraction. ``gp``: the model's learned error (default: fitted from its
    ``error gp`` file, if it has one)."""
    gp = gp if gp is not None else gp_of_model(model)
    grid = UniformGrid.of(model)
    labelling = label_cells(grid, spec)
    automaton = to_automaton(spec)
    product = Product.build(automaton, spec.horizon, labelling)
    tables = {(t, s): product.successor_table(labelling, t, s)
              for t in range(spec.horizon) for s in product.layers[t]}
    window = Window.of(model, None if gp is None else gp.max_variance)
    return ProductAbstraction(model, spec, grid, labelling, automaton, product, init_cells(spec, labelling),
                              window, tables, product.initial_table(labelling), input_grid(model), gp)
