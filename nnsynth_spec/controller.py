"""A certificate's controller in Python: the input it applies at a continuous state, and simulation.

The controller of a certificate is Ψ(t, q, cell): per time step t, live automaton state q (the state
after reading the labels of x_0 .. x_t) and cell of the synthesis grid, an input grid point. Applied
to the continuous system it is ``u_t = Ψ(t, q_t, cell(x_t))`` (docs/semantics.md)::

    from nnsynth_spec import load_certificate, Controller, simulate
    c = Controller.of(load_certificate("nnsynth-out/robot2d-reach-avoid/certificate.json"))
    q = c.initial_state(x0)               # the automaton after reading x_0
    u = c.action(0, x0)                   # the input at t = 0 (the state is read from x0)
    q = c.next_state(q, x1); u = c.action(1, x1, q)
    runs = simulate(c.model, c.spec, c, x0=[[1.0, 2.0]], seed=0)   # closed-loop trajectories
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

from .abstraction import UniformGrid
from .automaton import Automaton, to_automaton
from .bundle import LoadedCertificate
from .model import Model
from .montecarlo import region_masks, rollout, wrapped
from .spec import Spec


@dataclass(frozen=True)
class Controller:
    """Ψ on the grid it was synthesised on (``model``, ``spec``: the certificate's synthesis grid)."""

    model: Model
    spec: Spec
    automaton: Automaton
    psi: tuple[np.ndarray, ...]  # per t: (live states of layer t, cells) input indices
    layers: tuple[tuple[int, ...], ...]  # the live automaton states of each layer

    @classmethod
    def of(cls, loaded: LoadedCertificate) -> "Controller":
        return cls(loaded.model, loaded.spec, to_automaton(loaded.spec), loaded.controller, loaded.layers)

    @property
    def horizon(self) -> int:
        return len(self.psi)

    def _point(self, x: Sequence[float] | np.ndarray) -> np.ndarray:
        point = np.asarray(x, dtype=np.float64).reshape(-1)
        if point.shape != (len(self.model.states),):
            raise ValueError(f"a state of {self.model.name} has {len(self.model.states)} coordinates "
                             f"({', '.join(self.model.state_names)}), not {point.size}")
        return wrapped(self.model, point[None, :])[0]  # a periodic angle in its period

    def cell_of(self, x: Sequence[float] | np.ndarray) -> int:
        """The cell of the synthesis grid that holds the state ``x`` (C order over the states);
        a ValueError outside the state box."""
        cell = int(UniformGrid.of(self.model).locate(self._point(x)[None, :])[0])
        if cell < 0:
            box = ", ".join(f"{s.name} in [{s.lo:g}, {s.hi:g}]" for s in self.model.states)
            raise ValueError(f"the state {list(self._point(x))} lies outside the state box ({box})")
        return cell

    def _mask(self, x: Sequence[float] | np.ndarray) -> np.ndarray:
        return region_masks(self.spec, self._point(x)[None, :])

    def initial_state(self, x0: Sequence[float] | np.ndarray) -> int:
        """The automaton state after reading the labels of x_0."""
        return int(self.automaton.step_masks(self.automaton.initial, self._mask(x0))[0])

    def next_state(self, state: int, x: Sequence[float] | np.ndarray) -> int:
        """The automaton state after reading the labels of ``x`` in ``state``."""
        return int(self.automaton.step_masks(int(state), self._mask(x))[0])

    def action(self, t: int, x: Sequence[float] | np.ndarray, state: int | None = None) -> np.ndarray | None:
        """The input (one value per input dimension) the controller applies at time ``t`` in the
        continuous state ``x``. ``state`` is the automaton state after reading x_0 .. x_t; at t = 0 it
        may be left out (it is read from ``x``). None when the spec is already decided in that state
        (accepted or rejected for good): no input changes the outcome."""
        if not 0 <= t < self.horizon:
            raise ValueError(f"t = {t} is not a time step of the controller (0 .. {self.horizon - 1})")
        if state is None:
            if t != 0:
                raise ValueError("the automaton state is needed after t = 0: it depends on x_0 .. x_t "
                                 "(initial_state, then next_state)")
            state = self.initial_state(x)
        cell = self.cell_of(x)
        if state not in self.layers[t]:
            return None
        index = int(self.psi[t][self.layers[t].index(state), cell])
        counts = self.model.input_counts
        grid_index = np.unravel_index(index, counts)  # C order over the inputs (docs/certificate.md)
        return np.array([self.model.input_points(j)[k] for j, k in enumerate(grid_index)])


@dataclass(frozen=True)
class Trajectories:
    """Closed-loop runs: ``x`` (runs, H + 1, states), frozen once a run left the box; ``inputs`` (runs,
    H, inputs), NaN once outside; ``left_at`` the step a run left the box (-1: never); ``satisfied``
    whether it satisfies the spec (the certificate's Monte Carlo semantics, docs/semantics.md)."""

    x: np.ndarray
    inputs: np.ndarray
    left_at: np.ndarray
    satisfied: np.ndarray


def simulate(model: Model, spec: Spec, controller: Controller, x0: Sequence[Sequence[float]] | np.ndarray,
             seed: int = 0) -> Trajectories:
    """Run ``controller`` on the continuous system from each initial state of ``x0`` (one per row, in
    the state box), with the model's noise (and its GP error, if any) seeded by ``seed``: the
    certificate's Monte Carlo loop from chosen states. ``model`` and ``spec`` are the controller's."""
    if model != controller.model or spec != controller.spec:
        raise ValueError("simulate: the model and spec are not the controller's (Controller.model, .spec)")
    start = np.atleast_2d(np.asarray(x0, dtype=np.float64))
    for point in start:
        controller.cell_of(point)  # a ValueError outside the box
    runs = rollout(model, spec, controller.automaton, controller.layers, controller.psi, None,
                   samples=start.shape[0], rng=np.random.default_rng(seed), x0=start, record_inputs=True)
    assert runs.inputs is not None
    return Trajectories(runs.x, runs.inputs, runs.left_at, runs.satisfied(controller.automaton))
