"""Export to probabilistic model checkers: the product MDP, time-unrolled, in Storm's DRN format or
PRISM's explicit format (.tra/.lab). See docs/interop.md.

States: 0 ``accept`` (the automaton accepted for good, or at the end of the trace), 1 ``reject``
(the automaton rejected, or the mass that truncation dropped: both count as failure, docs/semantics.md),
2 ``outside`` (the state left X), then one state per (t, live automaton state, cell) for
t = 0 .. H-1; the sinks loop. From (t, s, q) each exported action u moves to the cells of q's
truncation window with the engine's exact probabilities; a successor cell q' with label v leads to
δ(s, v) at t + 1, which at t + 1 = H is ``accept`` or ``reject`` by whether δ(s, v) accepts. The
states of the init cells after reading x_0 are labelled ``init``; ``Pmax=? [F "accept"]`` (or
``P=?`` for a controller's Markov chain) from the state of cell q is then the engine's V_0 of q.

Only models whose regions are aligned with the grid can be exported: a partial cell's letter is
chosen adversarially by the DP (a game), which an MDP's Pmax would resolve in the controller's
favour instead.
"""

from __future__ import annotations

import io
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Sequence

import numpy as np
import torch

from .bellman import Problem, _outer, successor_cells
from .diagnostics import InputFileError, ResourceError
from .environment import writing
from .files import atomic_write
from .kernel import mass_accounting, window_probabilities
from .limits import MAX_EXPORT_TRANSITIONS, Geometry, ProductBound, export_sizes
from .model import Model
from .product_abstraction import ProductAbstraction, build_abstraction
from .spec import Spec

ACCEPT, REJECT, OUTSIDE = 0, 1, 2
SINKS = 3


@dataclass
class Explicit:
    """A time-unrolled product as sparse rows: choice ``c`` of state ``state[c]`` (states in order),
    with transitions ``rows[c]`` = (successor states, probabilities) and its action's name."""

    kind: str  # "mdp" or "dtmc"
    n_states: int
    choice_state: np.ndarray  # (C,) state of each choice, non-decreasing
    choice_action: list[str]
    starts: np.ndarray  # (C + 1,) offsets into dst/prob
    dst: np.ndarray
    prob: np.ndarray
    labels: dict[str, np.ndarray]  # label -> states
    cell_state: np.ndarray  # (N,) the state of each init cell after x_0 (-1 for a non-init cell)

    @property
    def n_choices(self) -> int:
        return int(self.choice_state.size)

    @property
    def n_transitions(self) -> int:
        return int(self.dst.size)

    # the last field, declared after the properties so that its name does not hide the builtin
    property: str


def _letter_masks(ab: ProductAbstraction) -> np.ndarray:
    """The one letter (bitmask) of every cell; refuse partial cells."""
    lab = ab.labelling
    if np.any(lab.partial != 0):
        cells = np.flatnonzero(lab.partial != 0)
        first = int(cells[0])
        lo, hi = ab.grid.bounds()
        box = " x ".join(f"[{a:g}, {b:g}]" for a, b in zip(lo[first], hi[first]))
        names = [ab.labelling.regions[b] for b in range(len(ab.labelling.regions)) if int(lab.partial[first]) >> b & 1]
        raise InputFileError(
            f"{cells.size} cells lie partly inside a region (the first: the cell {box}, partly in "
            f"{', '.join(names)}); the product "
            "of such a grid is a game, not an MDP, and cannot be exported", code="E007",
            hint="align the regions with the grid (W303 names the unaligned ones)")
    return np.asarray(lab.inside, dtype=np.int64)


def _check_actions(ab: ProductAbstraction, model: Model, actions: str | np.ndarray,
                   controller: Sequence[np.ndarray] | None, layers: Sequence[Sequence[int]] | None) -> None:
    """A certificate's controller or windows must fit this model's grid and this spec's product."""
    H, N, A = len(ab.product.layers) - 1, ab.n_cells, model.n_inputs
    hint = "export the model and spec the certificate was written for"
    if layers is not None and tuple(tuple(x) for x in layers) != tuple(ab.product.layers):
        raise InputFileError("the certificate's controller is for another product (its live automaton states "
                             "differ)", code="E004", hint=hint)
    if controller is not None and any(np.any((c < 0) | (c >= A)) for c in controller):
        raise InputFileError(f"the certificate's controller takes inputs outside 0 .. {A - 1}", code="E004", hint=hint)
    if not isinstance(actions, str) and (np.asarray(actions).shape[:2] != (H, N)
                                         or np.any((actions < 0) | (actions >= A))):
        raise InputFileError(f"the certificate's windows do not fit {H} steps x {N} cells x inputs 0 .. {A - 1}",
                             code="E004", hint=hint)


def build(model: Model, spec: Spec, actions: str | np.ndarray = "all",
          controller: Sequence[np.ndarray] | None = None,
          layers: Sequence[Sequence[int]] | None = None) -> Explicit:
    """The explicit product: ``actions="all"`` every input grid point, an array (H, cells, K) the
    candidate actions per (t, cell) (a guided run's windows), or ``controller`` (per layer, live
    states x cells) for the induced Markov chain; ``layers``, the live automaton states the
    controller's rows stand for (a certificate's), must be the product's. Long: one pass lays out the
    unrolled product's states and their transitions in the same order, sharing its offsets."""
    ab = build_abstraction(model, spec)
    _check_actions(ab, model, actions, controller, layers)
    K = 1 if controller is not None else model.n_inputs if isinstance(actions, str) else int(np.shape(actions)[-1])
    _, _, transitions = export_sizes(Geometry.of(model), ProductBound(
        tuple(len(layer) for layer in ab.product.layers), (), 1), K)
    if transitions > MAX_EXPORT_TRANSITIONS:  # the cap of limits.plan_export, on the actual product
        raise ResourceError(f"the export would have up to {transitions:,} transitions, more than the "
                            f"{MAX_EXPORT_TRANSITIONS:,} nnsynth writes", None, code="E608",
                            hint="export a controller's Markov chain or a guided run's windows",
                            needed=transitions, limit=MAX_EXPORT_TRANSITIONS, unit="transitions",
                            knob="export --actions / --controller")
    letters = _letter_masks(ab)
    aut, prod = ab.automaton, ab.product
    H, N, A = spec.horizon, ab.n_cells, model.n_inputs
    offset = np.zeros(H + 1, dtype=np.int64)
    for t in range(H):
        offset[t + 1] = offset[t] + len(prod.layers[t]) * N
    n_states = SINKS + int(offset[H])
    row_of = np.full((H + 1, len(aut)), -1, dtype=np.int64)  # automaton state -> row of layer t
    for t, layer in enumerate(prod.layers):
        row_of[t, list(layer)] = np.arange(len(layer))

    def state_of(t: int, s: np.ndarray, q: np.ndarray) -> np.ndarray:
        """The exported state of automaton states s in cells q at layer t (t = H: accept/reject)."""
        out = np.empty(s.shape, dtype=np.int64)
        acc, rej = s == aut.accept_sink, s == aut.reject_sink
        if t == H:
            good = np.asarray(aut.accepting, dtype=bool)[s]
            return np.where(good, ACCEPT, REJECT)
        out[acc], out[rej] = ACCEPT, REJECT
        live = ~(acc | rej)
        if np.any(live):
            out[live] = SINKS + offset[t] + row_of[t][s[live]] * N + q[live]
        return out

    problem = Problem(model, spec, abstraction=ab)
    counts = [int(c) for c in ab.window.counts]
    win = ab.window
    axes = [model.input_points(j) for j in range(len(model.inputs))]
    names = [",".join(f"{v.name}={axes[j][k]:g}" for j, (v, k) in
                      enumerate(zip(model.inputs, np.unravel_index(a, model.input_counts)))) for a in range(A)]
    choice_state: list[np.ndarray] = [np.arange(SINKS)]
    choice_action: list[np.ndarray] = [np.full(SINKS, -1)]
    parts_dst: list[np.ndarray] = [np.arange(SINKS)]
    parts_prob: list[np.ndarray] = [np.ones(SINKS)]
    parts_choice: list[np.ndarray] = [np.arange(SINKS)]
    n_choices = SINKS
    for t in range(H):
        for r, s in enumerate(prod.layers[t]):
            cells = np.arange(N)
            if controller is not None:
                acts = np.asarray(controller[t])[r][:, None]
            elif isinstance(actions, str):
                acts = np.broadcast_to(np.arange(A), (N, A))
            else:
                acts = np.sort(np.asarray(actions)[t], axis=1)
            K = acts.shape[1]
            pair_cells = np.repeat(cells, K)
            pair_acts = acts.reshape(-1)
            src = SINKS + offset[t] + r * N + pair_cells
            m, sd = problem.moments(torch.as_tensor(pair_cells), torch.as_tensor(pair_acts))
            k = window_probabilities(m, win, range(win.dim), sd)
            flat_t, ok = successor_cells(k.start, [p.shape[1] for p in k.prob], counts, win.periodic)
            p = (_outer(k.prob, pair_cells.size, flat_t.device) * ok).numpy()
            flat = flat_t.numpy()
            outside, _ = mass_accounting(m, win, k, sd)
            nxt = aut.step_masks(int(s), letters[flat.reshape(-1)]).reshape(flat.shape)
            dst = state_of(t + 1, nxt.reshape(-1), flat.reshape(-1)).reshape(flat.shape)
            choice = n_choices + np.arange(pair_cells.size)
            # successors, then the box's outside, then the rest (truncation) to reject
            out_mass = outside.numpy()
            kept = p.sum(1)
            rest = np.clip(1.0 - kept - out_mass, 0.0, None)
            keep = p > 0
            parts_choice += [np.repeat(choice, keep.sum(1)), choice[out_mass > 0], choice[rest > 0]]
            parts_dst += [dst[keep], np.full(int((out_mass > 0).sum()), OUTSIDE),
                          np.full(int((rest > 0).sum()), REJECT)]
            parts_prob += [p[keep], out_mass[out_mass > 0], rest[rest > 0]]
            choice_state.append(src)
            choice_action.append(pair_acts)
            n_choices += pair_cells.size
    c_all = np.concatenate(parts_choice)
    d_all = np.concatenate(parts_dst)
    p_all = np.concatenate(parts_prob)
    # merge transitions of a choice to the same state (several cells into a sink, say)
    key = c_all * n_states + d_all
    order = np.argsort(key, kind="stable")
    key, p_all = key[order], p_all[order]
    uniq, first = np.unique(key, return_index=True)
    prob = np.add.reduceat(p_all, first)
    choice_of = uniq // n_states
    dst = uniq % n_states
    prob = prob / np.bincount(choice_of, weights=prob, minlength=n_choices)[choice_of]  # sums of exactly 1
    starts = np.searchsorted(choice_of, np.arange(n_choices + 1))
    init_state = aut.step_masks(aut.initial, letters)
    cell_state = np.where(ab.init_mask, state_of(0, init_state, np.arange(N)) if H > 0 else
                          np.where(np.asarray(aut.accepting)[init_state], ACCEPT, REJECT), -1)
    labels = {"accept": np.array([ACCEPT]), "reject": np.array([REJECT]), "outside": np.array([OUTSIDE]),
              "init": np.unique(cell_state[cell_state >= 0])}
    kind = "dtmc" if controller is not None else "mdp"
    prop = 'P=? [F "accept"]' if kind == "dtmc" else 'Pmax=? [F "accept"]'
    actions_all = np.concatenate(choice_action)
    return Explicit(kind, n_states, np.concatenate(choice_state), [names[a] if a >= 0 else "stay" for a in actions_all],
                    starts, dst, prob, labels, cell_state, prop)


def write_drn(ex: Explicit, out: IO[str], comment: str = "") -> None:
    """Storm's explicit DRN format."""
    state_labels: dict[int, list[str]] = {}
    for name, states in ex.labels.items():
        for s in states.tolist():
            state_labels.setdefault(int(s), []).append(name)
    out.write(f"// {comment}\n" if comment else "")
    out.write(f"@type: {ex.kind.upper()}\n@parameters\n\n@reward_models\n\n@nr_states\n{ex.n_states}\n")
    out.write(f"@nr_choices\n{ex.n_choices}\n@model\n")
    c = 0
    fmt = "\t\t{} : {!r}\n"
    for state in range(ex.n_states):
        labels = " ".join(state_labels.get(state, []))
        out.write(f"state {state}{' ' + labels if labels else ''}\n")
        while c < ex.n_choices and ex.choice_state[c] == state:
            out.write(f"\taction {ex.choice_action[c] if ex.kind == 'mdp' else 0}\n")
            lo, hi = ex.starts[c], ex.starts[c + 1]
            out.write("".join(fmt.format(int(d), float(p)) for d, p in zip(ex.dst[lo:hi], ex.prob[lo:hi])))
            c += 1


def write_prism(ex: Explicit, tra: IO[str], lab: IO[str]) -> None:
    """PRISM's explicit format: the transitions (.tra) and the labels (.lab), as Storm reads them."""
    tra.write(f"{ex.kind}\n")
    local = np.zeros(ex.n_choices, dtype=np.int64)
    first = np.searchsorted(ex.choice_state, ex.choice_state)  # the first choice of each choice's state
    local[:] = np.arange(ex.n_choices) - first
    for c in range(ex.n_choices):
        lo, hi = ex.starts[c], ex.starts[c + 1]
        s = int(ex.choice_state[c])
        if ex.kind == "mdp":
            tra.write("".join(f"{s} {int(local[c])} {int(d)} {float(p)!r}\n"
                              for d, p in zip(ex.dst[lo:hi], ex.prob[lo:hi])))
        else:
            tra.write("".join(f"{s} {int(d)} {float(p)!r}\n" for d, p in zip(ex.dst[lo:hi], ex.prob[lo:hi])))
    names = list(ex.labels)
    lab.write("#DECLARATION\n" + " ".join(names) + "\n#END\n")
    per_state: dict[int, list[str]] = {}
    for name in names:
        for s in ex.labels[name].tolist():
            per_state.setdefault(int(s), []).append(name)
    for s in sorted(per_state):
        lab.write(f"{s} {' '.join(per_state[s])}\n")


def write(ex: Explicit, path: Path, fmt: str, comment: str = "") -> list[Path]:
    """Write ``ex`` to ``path`` (DRN) or to ``path`` with .tra and .lab (PRISM); the paths written."""
    path = Path(path)
    if fmt == "drn":
        with writing(path):  # a full disk, a read-only folder: E010 naming the file (environment.py)
            atomic_write(path, lambda fh: write_drn(ex, fh, comment), binary=False)
        return [path]
    if fmt == "prism":
        tra, lab = path.with_suffix(".tra"), path.with_suffix(".lab")
        labels = io.StringIO()
        # the labels are small: built in memory so that each file is renamed into place whole
        with writing(tra):
            atomic_write(tra, lambda fh: write_prism(ex, fh, labels), binary=False)
        with writing(lab):
            atomic_write(lab, lambda fh: fh.write(labels.getvalue()), binary=False)
        return [tra, lab]
    raise ValueError(f"export: format is drn or prism, not {fmt!r}")
