"""The time-layered product of the grid abstraction and the specification's automaton.

Layer t (t = 0 .. H) holds the *live* automaton states that can be current after reading the labels
of x_0 .. x_t; the accepting and the rejecting sinks are kept apart (their values are 1 and 0 at every
layer). The dynamic program of the engine runs backward over these layers:

    V_H(q, s) = 1 if s accepts at the end of the trace, else 0
    V_t(q, s) = max_u  sum_q'  T(q' | q, u) · min_{letters v of q'} V_{t+1}(q', δ(s, v))

(the min makes partial cells adversarial). For ``!obst U[0,H] goal`` and ``G[0,H] safe`` every layer
has one live state (none at t = H), so the product costs what the paper's direct DP costs.

Value arrays of layer t have one row per live state of the layer, then a row for the accepting sink
and one for the rejecting sink; the tables below give, per cell, rows of the next layer.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Iterable

import numpy as np

from .abstraction import Labelling
from .automaton import Automaton


@dataclass(frozen=True)
class Product:
    automaton: Automaton
    horizon: int
    layers: tuple[tuple[int, ...], ...]

    @classmethod
    def build(cls, automaton: Automaton, horizon: int, labelling: Labelling | None = None) -> "Product":
        """Layers 0 .. horizon. With a labelling, only letters that some cell may have are followed."""
        if horizon < 0:
            raise ValueError("Product: the horizon is >= 0")
        if labelling is not None and labelling.regions != automaton.regions:
            raise ValueError("Product: the labelling and the automaton must use the same regions, in order")
        letters = _letters(automaton, labelling)
        frontier = {automaton.initial}
        layers = []
        for _ in range(horizon + 1):
            successors: set[int] = set()
            for s in frontier:
                successors.update(automaton.step_masks(s, letters).tolist())
            live = tuple(sorted(s for s in successors if not automaton.is_sink(s)))
            layers.append(live)
            frontier = set(live)
        return cls(automaton, horizon, tuple(layers))

    @property
    def live_counts(self) -> tuple[int, ...]:
        return tuple(len(layer) for layer in self.layers)

    def rows(self, t: int) -> int:
        """Rows of layer t's value array: its live states and the two sinks."""
        return len(self.layers[t]) + 2

    def row(self, t: int, s: int) -> int:
        """The row of automaton state s in layer t's value array."""
        a = self.automaton
        if s == a.accept_sink:
            return len(self.layers[t])
        if s == a.reject_sink:
            return len(self.layers[t]) + 1
        return self.layers[t].index(s)

    def terminal_values(self) -> np.ndarray:
        """V_H per row of the last layer: 1 where the state accepts at the end of the trace."""
        a = self.automaton
        live = [float(a.accepting[s]) for s in self.layers[self.horizon]]
        return np.array(live + [1.0, 0.0])

    def _table(self, labelling: Labelling, s: int, t_next: int) -> np.ndarray:
        """(cells, C) rows of layer t_next reached from state s, one column per letter a cell may
        have (padded by repeating the first): the engine takes the min over columns."""
        a = self.automaton
        relevant = 0
        for bit in a._bits[s]:
            relevant |= 1 << int(bit)
        group, masks = labelling.groups(relevant)
        rows = [sorted({self.row(t_next, int(n)) for n in a.step_masks(s, np.array(ms)).tolist()})
                for ms in masks]
        width = max(len(r) for r in rows)
        table = np.array([r + [r[0]] * (width - len(r)) for r in rows], dtype=np.int64)
        return np.asarray(table[group])

    def initial_table(self, labelling: Labelling) -> np.ndarray:
        """Rows of layer 0 that a trace starting in each cell can be in after reading x_0."""
        return self._table(labelling, self.automaton.initial, 0)

    def successor_table(self, labelling: Labelling, t: int, s: int) -> np.ndarray:
        """Rows of layer t+1 reached from live state s of layer t when x_{t+1} is in each cell."""
        if not 0 <= t < self.horizon:
            raise ValueError(f"successor_table: t must lie in 0 .. {self.horizon - 1}")
        if s not in self.layers[t]:
            raise ValueError(f"successor_table: state {s} is not live at layer {t}")
        return self._table(labelling, s, t + 1)


def _letters(automaton: Automaton, labelling: Labelling | None) -> np.ndarray:
    if labelling is None:
        masks: Iterable[int] = range(1 << len(automaton.regions))
    else:
        _, groups = labelling.groups()
        masks = sorted({m for ms in groups for m in ms})
    return np.array(list(masks), dtype=np.int64)

