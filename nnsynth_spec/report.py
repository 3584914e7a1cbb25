"""The certificate report: a self-contained HTML page (plots embedded as PNG) or Markdown for CI logs.

``build(path)`` reads a certificate (schema-checked by :mod:`verify`'s reader), its controller file,
model and spec, and lays out: the inputs and parameters; each verdict with its derivation (the
margin's parts, the interval bound, Monte Carlo); the V_avg history over the loop's rounds; heat maps
of V and V_lo (the 2-d grid itself, or a 2-d slice of a higher-dimensional one); closed-loop
trajectories from sampled initial states, in the slice plane and over time (the paper's Figures 2
and 3); and the automaton. Nothing here synthesizes: trajectories come from :mod:`montecarlo`.
"""

from __future__ import annotations

import base64
import html
import io
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from .abstraction import UniformGrid
from .automaton import Automaton, to_automaton
from .bundle import load
from .diagnostics import InputFileError
from .document import MarginSection, Refinement, to_json
from .formula import to_source as format_formula
from .model import Model
from .montecarlo import rollout
from .spec import Spec
from .verdicts import monte_carlo_alarms

MAX_DRAWN_STATES = 30
# region outlines: none of them green or red, which mark satisfying and failing trajectories
REGION_COLOURS = ("tab:orange", "tab:blue", "tab:purple", "tab:brown", "tab:pink", "tab:olive", "tab:cyan", "black")


def _region_colour(k: int) -> str:
    return REGION_COLOURS[k % len(REGION_COLOURS)]


@dataclass
class Figure:
    title: str
    caption: str
    png: bytes


@dataclass
class Report:
    title: str
    verdict: str
    certified: bool
    summary: list[tuple[str, str]]  # (quantity, value) rows of the verdict table
    sections: list[tuple[str, list[tuple[str, str]]]]  # (heading, key/value rows)
    figures: list[Figure] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    alarms: list[str] = field(default_factory=list)  # shown as a red banner at the top


def _png(fig) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110, bbox_inches="tight")
    import matplotlib.pyplot as plt

    plt.close(fig)
    return buf.getvalue()


def _fmt_value(v: float | None, spec: str = ".6g") -> str:
    return "unavailable" if v is None else format(v, spec)


def _lipschitz_text(m: MarginSection) -> str:
    """Where the margin's L_f came from: derived, declared and checked, refuted or unchecked."""
    if m.lipschitz_f is None:
        return f"unavailable: {m.lipschitz_unavailable}"
    text = f"{m.lipschitz_f:.6g}"
    if m.lipschitz_declared is None:
        return text + " (interval bound of the Jacobian)"
    if m.lipschitz_derived is None:
        return text + f" (declared; cannot be checked: {m.lipschitz_unavailable})"
    if m.lipschitz_declared < m.lipschitz_derived:
        return text + f" (the sound bound; the declared {m.lipschitz_declared:.6g} is below it)"
    return text + f" (declared; at least the sound bound {m.lipschitz_derived:.6g})"


def _fmt(x: object) -> str:
    if isinstance(x, float):
        return f"{x:.6g}"
    if isinstance(x, (list, tuple)):
        return ", ".join(_fmt(v) for v in x)
    if isinstance(x, dict):
        return "; ".join(f"{k} {_fmt(v)}" for k, v in x.items())
    return "—" if x is None else str(x)


@dataclass(frozen=True)
class Slice:
    """The two state dimensions shown, and the cell index at which every other dimension is held."""

    dims: tuple[int, int] | tuple[int]
    held: dict[int, int]

    def text(self, model: Model, grid: UniformGrid) -> str:
        if not self.held:
            return ""
        parts = []
        for i, k in sorted(self.held.items()):
            e = grid.edges(i)
            parts.append(f"{model.states[i].name} in [{e[k]:g}, {e[k + 1]:g}]")
        return "slice at " + ", ".join(parts)


def choose_slice(model: Model, dims: Sequence[str] | None = None, at: dict[str, float] | None = None) -> Slice:
    """The shown dimensions (by name; default the first two) and the held cells of the others (the
    cell holding ``at[name]``, default the middle cell)."""
    names = list(model.state_names)
    if dims:
        unknown = [d for d in dims if d not in names]
        if unknown or len(dims) not in (1, 2) or len(set(dims)) != len(dims):
            raise InputFileError(f"--slice names {', '.join(dims)}; it takes one or two of the states "
                                 f"{', '.join(names)}", code="E006", hint="for example --slice "
                                 + ",".join(names[:2]))
        shown = tuple(names.index(d) for d in dims)
    else:
        shown = tuple(range(min(2, len(names))))
    grid = UniformGrid.of(model)
    held = {}
    for i, name in enumerate(names):
        if i in shown:
            continue
        counts = grid.counts[i]
        if at and name in at:
            e = grid.edges(i)
            k = int(np.clip(np.searchsorted(e, at[name], side="right") - 1, 0, counts - 1))
        else:
            k = counts // 2
        held[i] = k
    unknown = sorted(set(at or {}) - set(names))
    if unknown:
        raise InputFileError(f"--at names {', '.join(unknown)}, which is not a state", code="E006",
                             hint="states: " + ", ".join(names))
    return Slice(shown, held)  # type: ignore[arg-type]


def _refinement_text(ref: Refinement) -> str:
    steps = [f"K={r.refine} ({f'{r.leaves} leaves' if r.leaves is not None else f'{r.cells} cells'}): "
             f"V_lo {r.v_lo:.4f}" for r in ref.tried]
    return "; ".join(steps) + f" (stopped: {ref.stopped_by})"


def _sliced(values: np.ndarray, grid: UniformGrid, sl: Slice) -> np.ndarray:
    """The values (N,) on the shown dimensions, others held: shape (n_i,) or (n_i, n_j)."""
    cube = values.reshape(tuple(grid.counts))
    index = tuple(slice(None) if i in sl.dims else sl.held[i] for i in range(grid.dim))
    out = cube[index]
    if len(sl.dims) == 2 and sl.dims[0] > sl.dims[1]:
        out = out.T
    return out


def _region_masks(spec: Spec, model: Model, grid: UniformGrid, sl: Slice, resolution: int = 300):
    """Membership of each region on a fine mesh of the shown plane (others at the held cells' centres)."""
    assert len(sl.dims) == 2, "regions are drawn on a plane of two state dimensions"
    i, j = sl.dims
    centre = grid.centres(np.array([0]))[0].copy()
    for d, k in sl.held.items():
        e = grid.edges(d)
        centre[d] = (e[k] + e[k + 1]) / 2
    xs = np.linspace(model.states[i].lo, model.states[i].hi, resolution)
    ys = np.linspace(model.states[j].lo, model.states[j].hi, resolution)
    X, Y = np.meshgrid(xs, ys)
    pts = np.broadcast_to(centre, X.shape + (grid.dim,)).copy()
    pts[..., i], pts[..., j] = X, Y
    return X, Y, [(r.name, r.contains(pts)) for r in spec.regions]


_LABEL_BOX = {"boxstyle": "round,pad=0.15", "facecolor": "white", "edgecolor": "none", "alpha": 0.85}


def _draw_regions(ax, X, Y, regions, *, fill: bool = False) -> None:
    """Region outlines (and fills) with labels in a white box: readable on every colour of a map."""
    for k, (name, mask) in enumerate(regions):
        if not mask.any() or mask.all():
            continue
        if fill:
            ax.contourf(X, Y, mask.astype(float), levels=[0.5, 1.5], colors=[_region_colour(k)], alpha=0.2, zorder=1)
        ax.contour(X, Y, mask.astype(float), levels=[0.5], colors=[_region_colour(k)], linewidths=1.8, zorder=4)
        yx = np.argwhere(mask)[len(np.argwhere(mask)) // 2]
        ax.text(X[tuple(yx)], Y[tuple(yx)], name, color="black", fontsize=8, ha="center", va="center",
                bbox=_LABEL_BOX, zorder=5)


def _heatmaps(model: Model, spec: Spec, grid: UniformGrid, sl: Slice, v: np.ndarray, v_lo: np.ndarray,
              p: float) -> Figure:
    """V, V_lo and V - V_lo on the shown slice, with the level set at p of the first two."""
    import matplotlib.pyplot as plt

    where = sl.text(model, grid)
    if len(sl.dims) == 1:
        i = sl.dims[0]
        e = grid.edges(i)
        fig, ax = plt.subplots(figsize=(7, 3.2))
        ax.stairs(_sliced(v, grid, sl), e, label="V (abstraction, from the cell centre)")
        ax.stairs(_sliced(v_lo, grid, sl), e, label="V_lo (sound bound)")
        ax.axhline(p, color="tab:red", ls="--", lw=1, label=f"p = {p:g}")
        ax.set_xlabel(model.states[i].name)
        ax.set_ylabel("probability")
        ax.set_ylim(-0.02, 1.02)
        ax.legend(loc="lower right", fontsize=8)
        return Figure("Value functions", "V and V_lo per cell of the synthesis grid" + (f" ({where})" if where else ""),
                      _png(fig))
    i, j = sl.dims
    ex, ey = grid.edges(i), grid.edges(j)
    cx, cy = (ex[:-1] + ex[1:]) / 2, (ey[:-1] + ey[1:]) / 2
    X, Y, regions = _region_masks(spec, model, grid, sl)
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.6), constrained_layout=True)
    for ax, values, title in ((axes[0], v, "V: from the cell centre (abstraction)"),
                              (axes[1], v_lo, "V_lo: sound bound, every point of the cell")):
        plane = _sliced(values, grid, sl).T
        mesh = ax.pcolormesh(ex, ey, plane, vmin=0, vmax=1, cmap="viridis", shading="flat")
        if plane.min() < p <= plane.max() and min(plane.shape) > 1:
            ax.contour(cx, cy, plane, levels=[p], colors="white", linewidths=1.2, linestyles="--", zorder=3)
        _draw_regions(ax, X, Y, regions)
        ax.set_title(title + f" (dashed: = p {p:g})", fontsize=10)
    fig.colorbar(mesh, ax=axes[:2], shrink=0.85, label="probability of satisfying the spec")
    gap = np.clip(_sliced(v - v_lo, grid, sl).T, 0, 1)
    mesh_gap = axes[2].pcolormesh(ex, ey, gap, vmin=0, vmax=max(float(gap.max()), 1e-9), cmap="magma",
                                  shading="flat")
    _draw_regions(axes[2], X, Y, regions)
    axes[2].set_title("V - V_lo: where the abstraction overclaims", fontsize=10)
    fig.colorbar(mesh_gap, ax=axes[2], shrink=0.85, label="V - V_lo")
    for ax in axes:
        ax.set_xlabel(model.states[i].name)
        ax.set_ylabel(model.states[j].name)
    if where:
        fig.suptitle(where, fontsize=10)
    return Figure("Value functions", "Per cell of the synthesis grid" + (f", {where}" if where else "")
                  + "; region outlines in colour, the level set V = p dashed.", _png(fig))


def _action_maps(model: Model, spec: Spec, automaton: Automaton, grid: UniformGrid, sl: Slice,
                 controller: Sequence[np.ndarray], layers: Sequence[Sequence[int]]) -> Figure | None:
    """The controller's input at t = 0, per input dimension, in the input's units: in each cell, for
    the automaton state after reading the cell centre's label (grey: already decided there)."""
    import matplotlib.pyplot as plt

    from .montecarlo import region_masks

    if len(sl.dims) != 2 or not layers or not len(layers[0]) or not len(controller):
        return None  # (no step: a spec decided at x_0 applies no input)
    centres = grid.centres()
    q0 = automaton.step_masks(automaton.initial, region_masks(spec, centres))
    index = np.full(grid.n_cells, -1, dtype=np.int64)
    for row, q in enumerate(layers[0]):
        sel = q0 == q
        index[sel] = np.asarray(controller[0])[row, np.flatnonzero(sel)]
    decided = index < 0
    per_input = np.unravel_index(np.where(decided, 0, index), model.input_counts)
    i, j = sl.dims
    ex, ey = grid.edges(i), grid.edges(j)
    X, Y, regions = _region_masks(spec, model, grid, sl)
    m = len(model.inputs)
    fig, axes = plt.subplots(1, m, figsize=(5.2 * m, 4.4), squeeze=False, constrained_layout=True)
    for d, u in enumerate(model.inputs):
        ax = axes[0][d]
        values = np.where(decided, np.nan, model.input_points(d)[per_input[d]])
        cmap = plt.get_cmap("coolwarm").with_extremes(bad="lightgrey")
        mesh = ax.pcolormesh(ex, ey, _sliced(values, grid, sl).T, vmin=u.lo, vmax=u.hi, cmap=cmap, shading="flat")
        _draw_regions(ax, X, Y, regions)
        fig.colorbar(mesh, ax=ax, shrink=0.85, label=f"{u.name} in [{u.lo:g}, {u.hi:g}]")
        ax.set_title(f"input {u.name} at t = 0", fontsize=10)
        ax.set_xlabel(model.states[i].name)
        ax.set_ylabel(model.states[j].name)
    where = sl.text(model, grid)
    return Figure("The controller's actions", "The input the controller applies at t = 0 in each cell of the "
                  "synthesis grid (for the automaton state after reading the cell centre); grey: the "
                  "specification is decided there already" + (f"; {where}" if where else ""), _png(fig))


def decided_at(automaton: Automaton, masks: np.ndarray) -> np.ndarray:
    """Per trajectory (masks: (H + 1, n) region bitmasks), the first step at which the automaton is
    in a sink — accepted or rejected for good — or -1: where a drawn trajectory may stop."""
    sinks = [s for s in (automaton.accept_sink, automaton.reject_sink) if s is not None]
    n = masks.shape[1]
    out = np.full(n, -1)
    state = np.full(n, automaton.initial)
    for t in range(masks.shape[0]):
        nxt = state.copy()
        for q in np.unique(state).tolist():
            sel = state == q
            nxt[sel] = automaton.step_masks(int(q), masks[t][sel])
        state = nxt
        out[(out < 0) & np.isin(state, sinks)] = t
    return out


def _trajectory_figures(model: Model, spec: Spec, automaton: Automaton, grid: UniformGrid, sl: Slice, ro,
                        success: np.ndarray) -> list[Figure]:
    import matplotlib.pyplot as plt

    figs = []
    H = spec.horizon
    n = ro.x.shape[0]
    colour = np.where(success, "tab:green", "tab:red")
    decided = decided_at(automaton, ro.masks)

    def span(k: int) -> int:
        """Points drawn: up to where the spec was decided, or the box was left, or the horizon."""
        end = ro.left_at[k] + 1 if ro.left_at[k] >= 0 else H + 1
        return min(end, decided[k] + 1) if decided[k] >= 0 else end

    if len(sl.dims) == 2:
        i, j = sl.dims
        X, Y, regions = _region_masks(spec, model, grid, sl)
        fig, ax = plt.subplots(figsize=(6, 5.4))
        for k in range(n):
            m = span(k)
            ax.plot(ro.x[k, :m, i], ro.x[k, :m, j], "-", color=colour[k], lw=1, alpha=0.8, zorder=2)
            ax.plot(ro.x[k, 0, i], ro.x[k, 0, j], "o", color=colour[k], ms=3, zorder=2)
        _draw_regions(ax, X, Y, regions, fill=True)  # on top of the paths
        ax.set_xlim(model.states[i].lo, model.states[i].hi)
        ax.set_ylim(model.states[j].lo, model.states[j].hi)
        ax.set_xlabel(model.states[i].name)
        ax.set_ylabel(model.states[j].name)
        figs.append(Figure("Closed-loop trajectories", f"{n} trajectories of the continuous closed loop from "
                           "uniform initial states of init (dots), each drawn until the spec is decided or it "
                           "leaves the box: green satisfy the spec, red do not"
                           + (f"; projected onto {model.states[i].name}, {model.states[j].name}"
                              if grid.dim > 2 else ""),
                           _png(fig)))
    dims = grid.dim
    cols = min(dims, 3)
    rows = -(-dims // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4.2 * cols, 2.8 * rows), squeeze=False, constrained_layout=True)
    t = np.arange(H + 1)
    for d in range(dims):
        ax = axes[d // cols][d % cols]
        for k in range(n):
            m = span(k)
            ax.plot(t[:m], ro.x[k, :m, d], "-", color=colour[k], lw=0.9, alpha=0.8)
        ax.axhline(model.states[d].lo, color="grey", lw=0.8, ls="--")
        ax.axhline(model.states[d].hi, color="grey", lw=0.8, ls="--")
        ax.set_title(model.states[d].name, fontsize=10)
        ax.set_xlabel("t")
    for d in range(dims, rows * cols):
        axes[d // cols][d % cols].axis("off")
    figs.append(Figure("States over time", "The same trajectories per state dimension; dashed: the state box",
                       _png(fig)))
    return figs


def _history(rounds: Sequence[float], p: float, objective: str = "centre") -> Figure:
    import matplotlib.pyplot as plt

    name = "V_lo avg" if objective == "robust" else "V_avg"  # what the robust loop maximises
    fig, ax = plt.subplots(figsize=(6, 3))
    ax.plot(range(len(rounds)), rounds, "o-", label=f"{name} of the round")
    ax.axhline(p, color="tab:red", ls="--", lw=1, label=f"threshold p = {p:g}")
    ax.set_xlabel("round k")
    ax.set_ylabel(name)
    ax.set_xticks(range(len(rounds)))
    ax.legend(fontsize=8)
    return Figure(f"{name} over the rounds", "The NNSynth loop: each round's Project-by-Synth value", _png(fig))


def layered_layout(automaton: Automaton) -> dict[int, tuple[float, float]]:
    """Positions of the automaton's states: a column per breadth-first depth from the initial state,
    the states of a column spread evenly; the accepting sink top right, the rejecting sink bottom
    right, in a column of their own. No two states share a position."""
    g = automaton.graph
    sinks = [s for s in (automaton.accept_sink, automaton.reject_sink) if s is not None]
    depth = {automaton.initial: 0}
    frontier = [automaton.initial]
    while frontier:
        nxt = []
        for s in frontier:
            for t in sorted(g.successors(s)):
                if t not in depth and t not in sinks:
                    depth[t] = depth[s] + 1
                    nxt.append(t)
        frontier = nxt
    last = max(depth.values(), default=0) + 1
    for s in sorted(g.nodes):
        if s not in depth and s not in sinks:
            depth[s] = last  # unreachable from the initial state (never after minimisation)
    columns: dict[int, list[int]] = {}
    for s, d in depth.items():
        columns.setdefault(d, []).append(s)
    pos: dict[int, tuple[float, float]] = {}
    for d, states in columns.items():
        states.sort()
        for k, s in enumerate(states):
            pos[s] = (float(d), 0.0 if len(states) == 1 else 0.8 - 1.6 * k / (len(states) - 1))
    sink_column = float(max(columns, default=0) + 1)
    for sink, y in ((automaton.accept_sink, 1.0), (automaton.reject_sink, -1.0)):
        if sink is not None and sink in g.nodes:
            pos[sink] = (sink_column, y)
    return pos


def _automaton_figure(automaton: Automaton) -> Figure | None:
    import matplotlib.pyplot as plt
    import networkx as nx

    g = automaton.graph
    if g.number_of_nodes() > MAX_DRAWN_STATES:
        return None
    pos = layered_layout(automaton)
    fig, ax = plt.subplots(figsize=(8, 5.5))
    accepting = [s for s in g.nodes if automaton.accepting[s]]
    nx.draw_networkx_nodes(g, pos, ax=ax, node_color="white", edgecolors="black", node_size=520)
    nx.draw_networkx_nodes(g, pos, nodelist=accepting, ax=ax, node_color="white", edgecolors="black",
                           node_size=380)
    nx.draw_networkx_labels(g, pos, ax=ax, font_size=8)
    loops = [(s, t) for s, t in g.edges if s == t]
    nx.draw_networkx_edges(g, pos, edgelist=[e for e in g.edges if e not in loops], ax=ax, arrows=True,
                           node_size=520, connectionstyle="arc3,rad=0.08")
    labels = {(s, t): automaton.guard_text(s, t)[:28] for s, t in g.edges if s != t}
    nx.draw_networkx_edge_labels(g, pos, edge_labels=labels, ax=ax, font_size=6)
    x0, y0 = pos[automaton.initial]
    ax.annotate("start", xy=(x0, y0), xytext=(x0 - 0.35, y0 + 0.2), arrowprops={"arrowstyle": "->"}, fontsize=8)
    for sink, name, up in ((automaton.accept_sink, "accepts for good", 0.22),
                           (automaton.reject_sink, "rejects for good", -0.25)):
        if sink is not None and sink in pos:
            ax.annotate(name, xy=pos[sink], xytext=(pos[sink][0], pos[sink][1] + up), ha="center", fontsize=8)
    ax.margins(0.18)
    ax.axis("off")
    caption = ("States (double ring: accepts at the end of the trace); edges labelled by their guards, "
               "self-loops left out. " + "; ".join(f"{s}: {automaton.text(s)}" for s in g.nodes)[:600])
    return Figure("The specification's automaton", caption, _png(fig))


def _cost_rows(c: Any) -> list[tuple[str, str]]:
    """The expected_cost section as key/value rows (docs/objectives.md, "Cost")."""
    if c.method == "lexicographic":
        how = f"lexicographic: the best V within {c.tolerance:.3g}, then the least J"
    elif c.method == "constrained":
        how = f"constrained: the least J with V_avg >= p (Lagrangian weight {c.weight:.6g})"
    else:  # off: no tolerance, no weight (each formatted only where it exists)
        how = "not weighed by the synthesis (--cost off)"
    rows = [("cost c(x, u)", c.expression), ("method", how),
            ("J_avg (abstraction)", f"{c.j_avg:.6g}"),
            ("sound enclosure (avg over init)", f"[{c.j_lo_avg:.6g}, {c.j_hi_avg:.6g}]")]
    if c.mc_mean is not None:
        rows.append(("Monte Carlo mean", f"{c.mc_mean:.6g} [{c.mc_ci_low:.6g}, {c.mc_ci_high:.6g}] (99%), "
                                         f"enclosure over the sampled cells [{c.mc_j_lo_sample_mean:.6g}, "
                                         f"{c.mc_j_hi_sample_mean:.6g}]"))
    if c.probes:
        rows.append(("sweep probes (w: V_avg, J_avg)", "; ".join(
            f"{x.weight:.4g}: {x.v_avg:.4f}, {x.j_avg:.4g}{'' if x.meets else ' (below p)'}" for x in c.probes)))
    rows.append(("seconds", f"{c.seconds:.2f}"))
    return rows


def build(path: Path | str, *, slice_dims: Sequence[str] | None = None, at: dict[str, float] | None = None,
          trajectories: int = 30, seed: int = 0, figures: bool = True,
          roots: Sequence[Path] = ()) -> Report:
    """The report of the certificate at ``path``; ``roots``: folders its files may lie in besides the
    default ones (:func:`~nnsynth_spec.bundle.resolve_file`)."""
    path = Path(path)
    loaded = load(path, roots, strict=False, trajectories=trajectories if figures else 0)
    doc, model, spec, arrays = loaded.document, loaded.model, loaded.spec, loaded.arrays
    controller, layers = loaded.controller, loaded.layers
    warnings = [f"{changed} was changed since the certificate was written: run nnsynth-check verify"
                for changed in loaded.changed]
    grid = UniformGrid.of(model)
    automaton = to_automaton(spec)
    files = doc.files
    m, iv, mc = doc.margin, doc.interval, doc.monte_carlo
    p = doc.threshold.probability
    which = "everywhere" if doc.threshold.everywhere else "on the average over init"

    summary = [
        ("verdict", f"{doc.verdict}: {doc.reason}"),
        ("V_avg (abstraction)", f"{doc.v_avg:.6f} (min {doc.v_min:.6f}, max {doc.v_max:.6f})"),
        ("margin ς (Theorem 1)", ("" if m.value is None else f"{m.value:.4g}: ")
         + f"{'holds' if m.holds else 'fails'} — {m.reason}"),
        ("V_lo (sound bound)", f"avg {iv.v_lo_avg:.6f}, min {iv.v_lo_min:.6f}: "
                               f"{'holds' if iv.holds else 'fails'} — {iv.reason}"),
    ]
    if mc.samples:
        summary.append(("Monte Carlo", f"{mc.successes} of {mc.samples} trajectories: "
                                       f"[{mc.ci_low:.4f}, {mc.ci_high:.4f}] ({100 * mc.confidence:.0f}% "
                                       f"Clopper–Pearson), consistent with V_lo"))
    sys_ = doc.system
    sections = [
        ("Inputs", [("model", f"{files['model'].path} (sha256 {files['model'].sha256[:16]}…)"),
                    ("spec", f"{files['spec'].path} (sha256 {files['spec'].sha256[:16]}…)"),
                    ("formula", format_formula(spec.formula)),
                    ("threshold", f"probability >= {p:g} {which}"),
                    ("states", ", ".join(f"{s.name} in [{s.lo:g}, {s.hi:g}] step {st:g}"
                                         for s, st in zip(model.states, model.state_steps))),
                    ("inputs", ", ".join(f"{u.name}: {c} points in [{u.lo:g}, {u.hi:g}]"
                                         for u, c in zip(model.inputs, model.input_counts))),
                    ("grid", f"{sys_.cells} cells x {sys_.actions} inputs, horizon {sys_.horizon}, "
                             f"{sys_.init_cells} init cells"),
                    ("noise", "Gaussian, std " + ", ".join(f"{v:g}" for v in model.std))]),
        ("Synthesis", [("mode", _fmt(doc.synthesis.mode)),
                       ("objective", {"centre": "centre: maximises V, the abstraction's value",
                                      "robust": "robust: maximises V_lo, the sound bound"}.get(
                                          doc.synthesis.objective,
                                          _fmt(doc.synthesis.objective))),
                       ("grid", f"the model's grid refined {iv.refine}x per dimension"
                                if iv.refine > 1 else "the model's grid"),
                       ("refinement", _refinement_text(doc.synthesis.refinement)),
                       ("actions per cell", _fmt(doc.synthesis.actions_per_cell)),
                       ("settings", _fmt(to_json(doc.synthesis.settings) or {})),
                       ("seconds", _fmt(doc.synthesis.seconds))]),
        ("Margin (paper, Theorem 1)", [
            ("λ (cell diameter)", _fmt_value(m.cell_diameter)), ("H", str(m.horizon)),
            ("𝒜 (measure of X)", _fmt_value(m.measure)),
            ("L_f", _lipschitz_text(m)),
            ("L_τ", _fmt_value(m.l_tau)),
            ("ς = λ·H·𝒜·L_τ", _fmt_value(m.value) + (" — vacuous (≥ 1)" if m.vacuous else "")),
            ("needed λ", ("none: V does not exceed p, so no grid makes the margin hold"
                          if m.needed_lambda is None and m.l_tau is not None else _fmt_value(m.needed_lambda, ".3g"))
             + (f" (about {m.needed_cells:.3g} cells)" if m.needed_cells else "")),
            ("verdict", ("holds: " if m.holds else "fails: ") + m.reason)]),
        ("Sound interval bound", [
            ("grid", f"the synthesis grid: the model's, each cell split {iv.refine} ways per dimension"
                     if iv.refine > 1 else "the synthesis grid: the model's"),
            ("V_lo avg / min over init", f"{iv.v_lo_avg:.6f} / {iv.v_lo_min:.6f}"),
            ("Σ P_lo·V cross-check", f"{iv.plain_avg:.6f} (never above V_lo)"),
            ("seconds", f"{iv.seconds:.2f}"),
            ("verdict", ("holds: " if iv.holds else "fails: ") + iv.reason)]),
    ]
    if mc.samples:
        sections.append(("Monte Carlo", [("samples, seed", f"{mc.samples}, {mc.seed}"),
                                         ("successes", str(mc.successes)),
                                         ("interval", f"[{mc.ci_low:.4f}, {mc.ci_high:.4f}] "
                                                      f"at {100 * mc.confidence:.0f}%"),
                                         ("V_lo over the sampled cells", _fmt(mc.v_lo_sample_mean)),
                                         ("supports p", "yes" if mc.supports_threshold else "no")]))
    if doc.expected_cost is not None:
        c = doc.expected_cost
        summary.append(("J_avg (expected cost)", f"{c.j_avg:.6g}, sound enclosure [{c.j_lo_avg:.6g}, {c.j_hi_avg:.6g}]"
                        + ("" if c.mc_mean is None else f", Monte Carlo {c.mc_mean:.6g}")))
        sections.append(("Expected cost", _cost_rows(c)))
    sections.append(("Provenance", [("tool", f"{doc.tool.name} {doc.tool.version}"),
                                    ("created", doc.created), ("certificate", str(path))]))
    report = Report(f"{model.name} / {Path(files['spec'].path).name}", doc.verdict, doc.certified,
                    summary, sections, warnings=warnings,
                    alarms=[message for _, message in monte_carlo_alarms(doc)])
    if not figures:
        return report
    import matplotlib

    matplotlib.use("Agg")
    sl = choose_slice(model, slice_dims, at)
    report.figures.append(_heatmaps(model, spec, grid, sl, arrays.v_init, arrays.v_lo, p))
    actions = _action_maps(model, spec, automaton, grid, sl, controller, layers)
    if actions is not None:
        report.figures.append(actions)
    rounds = list(doc.synthesis.rounds)
    if len(rounds) >= 1:
        report.figures.append(_history(rounds, p, doc.synthesis.objective))
    if trajectories > 0:
        ro = rollout(model, spec, automaton, layers, controller, arrays.init_mask.astype(bool),
                     samples=trajectories, rng=np.random.default_rng(seed))
        success = ro.satisfied(automaton)
        report.figures += _trajectory_figures(model, spec, automaton, grid, sl, ro, success)
    drawn = _automaton_figure(automaton)
    if drawn is not None:
        report.figures.append(drawn)
    else:
        report.warnings.append(f"the automaton has {len(automaton)} states (more than {MAX_DRAWN_STATES}); "
                               "draw it with "
                               f"nnsynth-check automaton {files['spec'].path} --dot")
    return report


# ---------------------------------------------------------------------------------------------
# Rendering

_CSS = """
body{font-family:system-ui,-apple-system,Segoe UI,Roboto,sans-serif;max-width:1100px;\
margin:2em auto;padding:0 1em;color:#1b1f24;line-height:1.45}
h1{font-size:1.6em;margin-bottom:.2em}\
h2{font-size:1.2em;margin-top:1.8em;border-bottom:1px solid #d0d7de;padding-bottom:.2em}
.badge{display:inline-block;padding:.25em .7em;border-radius:1em;font-weight:600;color:#fff}
.ok{background:#1a7f37}.no{background:#cf222e}
table{border-collapse:collapse;margin:.6em 0;width:100%}\
td,th{border:1px solid #d0d7de;padding:.35em .6em;vertical-align:top;text-align:left}
th{background:#f6f8fa;width:24%}figure{margin:1.4em 0}figure img{max-width:100%;border:1px solid #d0d7de}
figcaption{font-size:.9em;color:#57606a}\
.warn{background:#fff8c5;border:1px solid #d4a72c;padding:.5em .8em;border-radius:4px}
.alarm{background:#cf222e;color:#fff;font-weight:600;padding:.7em 1em;border-radius:4px}
code{font-family:ui-monospace,monospace}
"""

# Marks the page once every embedded plot has decoded (and names any that did not): a reader sees a
# broken plot at once, and a headless browser can check the page.
_SCRIPT = """
window.addEventListener('load', function () {
  var imgs = document.querySelectorAll('figure img'), ok = 0;
  imgs.forEach(function (img) {
    if (img.complete && img.naturalWidth > 0) { ok += 1; }
    else { var p = document.createElement('p'); p.className = 'warn'; \
p.textContent = 'This plot failed to load.'; img.after(p); }
  });
  document.body.setAttribute('data-plots-loaded', ok + '/' + imgs.length);
});
"""


def to_html(report: Report) -> str:
    e = html.escape
    out = ["<!DOCTYPE html>", '<html lang="en"><head><meta charset="utf-8">',
           f"<title>nnsynth report: {e(report.title)}</title>", f"<style>{_CSS}</style></head><body>",
           f"<h1>{e(report.title)}</h1>",
           f'<p><span class="badge {"ok" if report.certified else "no"}">{e(report.verdict.upper())}</span></p>']
    for a in report.alarms:
        out.append(f'<p class="alarm">{e(a)}</p>')
    for w in report.warnings:
        out.append(f'<p class="warn">{e(w)}</p>')
    out.append("<h2>Verdicts</h2><table>")
    out += [f"<tr><th>{e(k)}</th><td>{e(v)}</td></tr>" for k, v in report.summary]
    out.append("</table>")
    for heading, rows in report.sections:
        out.append(f"<h2>{e(heading)}</h2><table>")
        out += [f"<tr><th>{e(k)}</th><td>{e(v)}</td></tr>" for k, v in rows]
        out.append("</table>")
    if report.figures:
        out.append("<h2>Plots</h2>")
    for f in report.figures:
        data = base64.b64encode(f.png).decode("ascii")
        out.append(f'<figure><img alt="{e(f.title)}" src="data:image/png;base64,{data}">'
                   f"<figcaption><b>{e(f.title)}.</b> {e(f.caption)}</figcaption></figure>")
    out.append(f"<script>{_SCRIPT}</script></body></html>")
    return "\n".join(out) + "\n"


def to_markdown(report: Report) -> str:
    def cell(text: str) -> str:
        return text.replace("|", "\\|").replace("\n", " ")

    out = [f"# {report.title}: **{report.verdict.upper()}**", ""]
    out += [f"> **ALARM**: {a}" for a in report.alarms]
    out += [f"> warning: {w}" for w in report.warnings]
    out += ["", "| quantity | value |", "|---|---|"]
    out += [f"| {cell(k)} | {cell(v)} |" for k, v in report.summary]
    for heading, rows in report.sections:
        out += ["", f"## {heading}", "", "| | |", "|---|---|"]
        out += [f"| {cell(k)} | {cell(v)} |" for k, v in rows]
    return "\n".join(out) + "\n"
