"""Resource limits: every size of a run estimated and checked before anything large exists.

A model and a spec fix every size nnsynth works with: cells, inputs, the horizon, the automaton's
states and the product's layers, and from them the bytes of every array the run allocates. This
module computes those sizes with Python integers from the declarations alone (it never allocates
what it measures), compares them with the documented caps below and with the memory budget, and
refuses a problem that cannot run with a :class:`~nnsynth_spec.diagnostics.ResourceError` (exit 2):
the code, the estimate, the budget, and what to change. docs/engine.md, "Limits", lists them.

Codes: E601 cells · E602 inputs or state-input pairs · E603 horizon · E604 automaton states,
transitions or product layers · E605 a memory estimate over the budget · E606 Monte Carlo samples ·
E607 the certificate's refinement · E608 the export's size.

The estimates are upper bounds of the arrays the code allocates (they are tested against measured
allocations), with two exceptions that the code itself keeps small by chunking: windows that depend
on the dynamics (the interval bound's, a GP error's), and the engine's optional transition cache,
which it fills only within the budget. Pure: nothing here prints; it reads only /proc, the cgroup's
limit and the free disk space.
"""

from __future__ import annotations

import math
import os
import shutil
from dataclasses import dataclass, field
from pathlib import Path
from statistics import NormalDist
from typing import TYPE_CHECKING, Any, Iterable, Sequence, TypeVar

from .diagnostics import ResourceError, Span

if TYPE_CHECKING:  # pragma: no cover
    from .automaton import Automaton
    from .model import Axis, Model
    from .spec import Spec

# ---------------------------------------------------------------------------------------------
# The caps (docs/engine.md, "Limits"). Each is far beyond the paper's benchmarks (at most 12 500
# cells, 10 000 inputs, horizon 16) and below where a size stops being a matter of memory alone.

MAX_CELLS = 10**9  # E601: cells of the grid (the product over the state dimensions)
MAX_ACTIONS = 2**31 - 1  # E602: input grid points; certificates store input indices as int32
MAX_PAIRS = 10**12  # E602: state-input pairs, the exhaustive search's work per time step
MAX_HORIZON = 10_000  # E603: time steps; the dynamic program loops over them one by one (~0.5 ms each)
MAX_AUTOMATON_STATES = 10_000  # E604: states of the formula's automaton (construction <= ~2 s)
MAX_RESIDUAL_NODES = 500_000  # E604: BDD nodes of the progression's residual formulas (its work and memory)
MAX_AUTOMATON_LETTERS = 1 << 16  # E604: transitions of its tables, 2^|regions read| per state
MAX_PRODUCT_STATES = 1_000_000  # E604: live (time step, automaton state) pairs of the product
MAX_SAMPLES = 10**7  # E606: Monte Carlo trajectories (--mc, a certificate's, report --trajectories)
# a certificate's Monte Carlo runs in batches of this many trajectories, batch b on its own random stream
# (docs/certificate.md, derivation 3): the memory of one batch, and the unit a cluster shares out
MC_BATCH = 100_000
MAX_REFINE = 64  # E607: the interval bound's split per dimension (--refine, a certificate's)
DEFAULT_MAX_CELLS = 10_000  # --refine auto refines no further than this many cells (--max-cells)
MAX_EXPORT_TRANSITIONS = 10**9  # E608: transitions of an exported product
MAX_MINIMIZE_ENTRIES = 1 << 20  # states x letters compared by the automaton's minimisation
MAX_PARTIAL_REGIONS = 16  # a cell partly inside more regions has more than 2^16 possible letters
# The counts a user gives, one cap each for the model file's guide block and the command line's
# options alike (E107 in a file, E011 on the command line; docs/language.md, "Limits")
MAX_SEED = 2**32 - 1  # seeds: a guide's, --seed, --mc-seed, report --seed, a certificate's
MAX_GUIDE_COUNT = 10**6  # syntax.MAX_COUNT: every whole number of the guide block
GUIDE_CAPS = {**{key: MAX_GUIDE_COUNT for key in ("local_actions", "iterations", "epochs", "batch_size",
                                                 "lift_epochs", "hidden", "rl_steps", "rl_samples")},
              "seed": MAX_SEED}

MIN_BUDGET = 256 << 20
DEFAULT_FALLBACK_BUDGET = 4 << 30
F8 = 8  # bytes of a float64 or an int64

CODES = {
    "E601": "cells", "E602": "inputs or state-input pairs", "E603": "horizon",
    "E604": "automaton states, transitions or product layers", "E605": "memory estimate over the budget",
    "E606": "Monte Carlo samples", "E607": "refinement of the interval bound", "E608": "export size",
}

MEMORY_HINT = "raise --max-memory (the default is half of the memory available)"


# ---------------------------------------------------------------------------------------------
# The budget


def _read_int(path: str) -> int | None:
    try:
        with open(path, encoding="ascii") as fh:
            text = fh.read().strip()
    except (OSError, UnicodeDecodeError):
        return None
    return int(text) if text.isdigit() else None


def _cgroup_headroom() -> int | None:
    """Bytes the process's memory cgroup still allows (v2 memory.max, v1 limit_in_bytes), if limited."""
    for limit_path, used_path in (("/sys/fs/cgroup/memory.max", "/sys/fs/cgroup/memory.current"),
                                  ("/sys/fs/cgroup/memory/memory.limit_in_bytes",
                                   "/sys/fs/cgroup/memory/memory.usage_in_bytes")):
        limit = _read_int(limit_path)
        if limit is not None and limit < 1 << 60:
            used = _read_int(used_path) or 0
            return max(0, limit - used)
    return None


def _address_space_headroom() -> int | None:
    """Bytes of address space left under ``ulimit -v`` (RLIMIT_AS), if one is set."""
    try:
        import resource

        soft, _ = resource.getrlimit(resource.RLIMIT_AS)
    except (ImportError, OSError, ValueError):
        return None
    if soft in (resource.RLIM_INFINITY, -1) or soft <= 0:
        return None
    size = 0
    try:
        with open("/proc/self/status", encoding="ascii") as fh:
            for line in fh:
                if line.startswith("VmSize:"):
                    size = int(line.split()[1]) * 1024
    except (OSError, ValueError):
        pass
    return max(0, soft - size)


def default_memory_budget() -> int:
    """Half of the memory available now (MemAvailable, and what a cgroup limit or ``ulimit -v``
    leaves), at least 256 MiB."""
    available = None
    try:
        with open("/proc/meminfo", encoding="ascii") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    available = int(line.split()[1]) * 1024
    except (OSError, ValueError):
        pass
    if available is None:
        available = 2 * DEFAULT_FALLBACK_BUDGET
    for other in (_cgroup_headroom(), _address_space_headroom()):
        if other is not None:
            available = min(available, other)
    return max(MIN_BUDGET, available // 2)


def format_bytes(n: float) -> str:
    """1.50 GiB, 64.0 MiB, 12.0 KiB, 100 B."""
    n = float(n)
    for unit, size in (("EiB", 1 << 60), ("PiB", 1 << 50), ("TiB", 1 << 40), ("GiB", 1 << 30)):
        if n >= size:
            return f"{n / size:.2f} {unit}"
    if n >= 1 << 20:
        return f"{n / (1 << 20):.1f} MiB"
    if n >= 1 << 10:
        return f"{n / (1 << 10):.1f} KiB"
    return f"{int(n)} B"


def chunk_elements(budget: int) -> int:
    """Elements of the engine's largest temporary per chunk: an eighth of the budget at most."""
    return max(1 << 14, min(budget // 64, 1 << 23))


# ---------------------------------------------------------------------------------------------
# Sizes of the declarations


_Decl = TypeVar("_Decl")


def _grid_span(axis: "Axis | None") -> Span | None:
    """Where an axis's grid was written (its number), else its declaration."""
    return None if axis is None else axis.grid_span or axis.span


def _largest(decls: Sequence[_Decl], counts: Sequence[int]) -> tuple[_Decl | None, int]:
    if not decls:
        return None, 1
    i = max(range(len(counts)), key=lambda j: counts[j])
    return decls[i], counts[i]


def _name(decl: Any) -> str:
    return str(getattr(decl, "name", "?"))


def _dims_text(names: Sequence[str], counts: Sequence[int]) -> str:
    return " x ".join(f"{c:,} ({n})" for n, c in zip(names, counts))


def cells_span(model: "Model") -> Span | None:
    """The grid of the state with the most cells: what a smaller grid changes first."""
    decl, _ = _largest(model.states, model.cell_counts)
    return _grid_span(decl) if decl is not None else None


def horizon_span(spec: "Spec") -> Span | None:
    return getattr(spec, "horizon_span", None) or getattr(spec.formula, "span", None)


def check_model(model: "Model") -> None:
    """The grid's caps: cells (E601), input points and state-input pairs (E602)."""
    cells, inputs = model.cell_counts, model.input_counts
    N, A = math.prod(cells), math.prod(inputs)
    if N > MAX_CELLS:
        state, c = _largest(model.states, cells)
        raise ResourceError(
            f"the grid has {N:,} cells ({_dims_text(model.state_names, cells)}), more than the "
            f"{MAX_CELLS:,} nnsynth works with", _grid_span(state), code="E601",
            hint=f"use a coarser step: '{_name(state)}' alone has {c:,} cells",
            needed=N, limit=MAX_CELLS, unit="cells", knob=f"the grid of state '{_name(state)}'")
    if A > MAX_ACTIONS:
        decl, c = _largest(model.inputs, inputs)
        raise ResourceError(
            f"the input grid has {A:,} points ({_dims_text(model.input_names, inputs)}), more than the "
            f"{MAX_ACTIONS:,} nnsynth works with", _grid_span(decl), code="E602",
            hint=f"use a coarser input step: '{_name(decl)}' alone has {c:,} points",
            needed=A, limit=MAX_ACTIONS, unit="input points", knob=f"the grid of input '{_name(decl)}'")
    if N * A > MAX_PAIRS:
        decl, c = _largest(model.inputs, inputs)
        raise ResourceError(
            f"the model has {N:,} cells x {A:,} inputs = {N * A:,} state-input pairs, more than the "
            f"{MAX_PAIRS:,} nnsynth searches", _grid_span(decl), code="E602",
            hint="use fewer input points or fewer cells",
            needed=N * A, limit=MAX_PAIRS, unit="state-input pairs", knob=f"the grid of input '{_name(decl)}'")


def check_horizon(spec: "Spec") -> None:
    if spec.horizon > MAX_HORIZON:
        raise ResourceError(
            f"the horizon {spec.horizon:,} is longer than the {MAX_HORIZON:,} steps nnsynth runs",
            horizon_span(spec), code="E603",
            hint=f"use a horizon of at most {MAX_HORIZON:,}; the dynamic program takes one pass per step",
            needed=spec.horizon, limit=MAX_HORIZON, unit="steps", knob="the spec's horizon")


def check_sizes(model: "Model", spec: "Spec | None" = None) -> None:
    """The caps that need no automaton and no budget: cells, inputs, pairs, the horizon."""
    check_model(model)
    if spec is not None:
        check_horizon(spec)


EDITED_HINT = ("nnsynth-check never writes such a certificate: it was edited or written by another tool; "
               "certify again with nnsynth-check MODEL SPEC")


def check_samples(samples: int, span: Span | None = None, option: str = "--mc", hint: str | None = None) -> None:
    if samples > MAX_SAMPLES:
        raise ResourceError(f"{samples:,} Monte Carlo trajectories are more than the {MAX_SAMPLES:,} nnsynth "
                            "simulates", span, code="E606",
                            hint=hint or f"use {option} {MAX_SAMPLES} or fewer: 10000 give the success rate "
                                         "to about ±1.3% at 99%",
                            needed=samples, limit=MAX_SAMPLES, unit="trajectories", knob=option)


def usable_cpus() -> int:
    """The CPUs this process may run on (its affinity mask; os.cpu_count where there is none)."""
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


def check_workers(workers: int, cpus: int, where: str = "this machine has", option: str = "--workers") -> None:
    """E609: more workers than CPUs. Each takes one: a local cluster would start a process per worker
    (a million of them for ``--workers 1000000``), an actor on a Ray cluster would wait forever."""
    if workers > cpus:
        raise ResourceError(f"{option} {workers:,} asks for more workers than the {cpus:,} CPUs {where}",
                            code="E609", hint=f"use {option} {max(1, cpus)} or fewer: each worker takes one CPU",
                            needed=workers, limit=cpus, unit="CPUs", knob=option)


def auto_levels(model: "Model", max_cells: int = DEFAULT_MAX_CELLS) -> list[int]:
    """The refinements ``--refine auto`` tries in turn: 1, 2, 4, ... while the grid keeps within
    ``max_cells`` cells (1 always)."""
    n = len(model.states)
    levels = [1]
    while levels[-1] * 2 <= MAX_REFINE and model.n_cells * (levels[-1] * 2) ** n <= max_cells:
        levels.append(levels[-1] * 2)
    return levels


def check_refine(model: "Model", refine: int, span: Span | None = None, option: str = "--refine",
                 hint: str | None = None) -> int:
    """The cap on the refinement and on its grid; returns the refined grid's cells."""
    if refine > MAX_REFINE:
        raise ResourceError(f"a refinement of {refine:,} per dimension is more than the {MAX_REFINE} nnsynth "
                            "splits a cell into", span, code="E607",
                            hint=hint or f"use {option} {MAX_REFINE} or less (the default, auto, keeps the "
                                         "verification grid within 10000 cells)",
                            needed=refine, limit=MAX_REFINE, unit="splits per dimension", knob=option)
    fine = model.n_cells * refine ** len(model.states)
    if fine > MAX_CELLS:
        raise ResourceError(f"{option} {refine} splits the {model.n_cells:,} cells into {fine:,}, more than "
                            f"the {MAX_CELLS:,} nnsynth works with", span, code="E607",
                            hint=hint or f"use a smaller {option}",
                            needed=fine, limit=MAX_CELLS, unit="cells", knob=option)
    return fine


# ---------------------------------------------------------------------------------------------
# The geometry of a model's kernel, without building it


def _window_widths(model: "Model", counts: Sequence[int]) -> list[int]:
    """Cells a window spans per dimension (kernel.Window.width) for ``counts`` cells per state."""
    from .model import TRIM_SIGMAS, ProbabilityCutoff

    cut = model.truncation
    out = []
    for i, (s, c) in enumerate(zip(model.states, counts)):
        sigma = model.std[i]
        if isinstance(cut, ProbabilityCutoff):
            radius = sigma * -NormalDist().inv_cdf(cut.probability / 2)
        else:
            radius = cut.radii[i]
        radius = min(radius, TRIM_SIGMAS * sigma)
        step = (s.hi - s.lo) / c
        width = math.floor(2 * radius / step * (1 + 1e-12)) + 2 if math.isfinite(2 * radius / step) else c
        out.append(int(width if s.periodic else min(width, c)))  # a periodic window may go round
    return out


def _depth(expr) -> int:
    from . import expr as E

    kids = E.children(expr)
    return 1 + max((_depth(k) for k in kids), default=0)


def _reads(model: "Model") -> list[tuple[set[str], bool]]:
    """Per state dimension: the names its dynamics read and whether they read an input."""
    from . import expr as E

    inputs = set(model.input_names)
    gp = model.error is not None
    return [(E.names(eq.expr), gp or bool(E.names(eq.expr) & inputs)) for eq in model.dynamics]


@dataclass(frozen=True)
class Geometry:
    """Sizes of a model's grid and kernel: counts, windows, and the dimensions that read inputs."""

    counts: tuple[int, ...]
    input_counts: tuple[int, ...]
    widths: tuple[int, ...]
    u_dims: tuple[int, ...]
    x_dims: tuple[int, ...]
    table_keys: tuple[int, ...] | None  # keys of the per-dimension kernel tables (None: per pair)
    depth: int = 1  # the deepest dynamics expression: its evaluation's live temporaries

    @property
    def n(self) -> int:
        return len(self.counts)

    @property
    def m(self) -> int:
        return len(self.input_counts)

    @property
    def N(self) -> int:
        return math.prod(self.counts)

    @property
    def A(self) -> int:
        return math.prod(self.input_counts)

    @classmethod
    def of(cls, model: "Model", refine: int = 1) -> "Geometry":
        counts = tuple(c * refine for c in model.cell_counts)
        reads = _reads(model)
        u = tuple(i for i, (_, r) in enumerate(reads) if r)
        x = tuple(i for i, (_, r) in enumerate(reads) if not r)
        widths = tuple(_window_widths(model, counts))
        keys: list[int] | None = None
        if model.error is None:
            keys = []
            states, inputs = list(model.state_names), list(model.input_names)
            for i in u:
                read = reads[i][0]
                k = math.prod([counts[j] for j, s in enumerate(states) if s in read] +
                              [model.input_counts[j] for j, v in enumerate(inputs) if v in read])
                if k > 1 << 22:  # engine.Problem._dimension_tables' max_keys
                    keys = None
                    break
                keys.append(k)
        depth = max([_depth(eq.expr) for eq in model.dynamics] + [1])
        return cls(counts, tuple(model.input_counts), widths, u, x, None if keys is None else tuple(keys), depth)


# ---------------------------------------------------------------------------------------------
# The product's layers, bounded from the automaton alone


def possibly_partial(model: "Model", spec: "Spec") -> frozenset[str]:
    """Regions that may have cells partly inside them: every region but those whose constraints are
    all axis-aligned with bounds on cell edges (or outside the box), which label every cell exactly."""
    out = set()
    steps = [(s.hi - s.lo) / c for s, c in zip(model.states, model.cell_counts)]
    for region in spec.regions:
        for h in region.halfspaces:
            nonzero = [i for i, a in enumerate(h.coefficients) if a != 0]
            if len(nonzero) != 1:
                out.add(region.name)
                break
            i = nonzero[0]
            s = model.states[i]
            where = h.bound / h.coefficients[i]
            if not math.isfinite(where):
                out.add(region.name)
                break
            k = (where - s.lo) / steps[i]
            # half the labelling's tolerance (1e-9 of a cell): an edge here is an edge there
            if 0 < k < model.cell_counts[i] and abs(k - round(k)) > 0.5e-9 * max(1.0, abs(k)):
                out.add(region.name)
                break
    return frozenset(out)


@dataclass(frozen=True)
class ProductBound:
    """Upper bounds of the product's layers: live states per layer t = 0..H, and per layer t < H the
    columns of its successor tables (summed over its live states); ``initial_columns`` for x_0."""

    live: tuple[int, ...]
    columns: tuple[int, ...]
    initial_columns: int

    @property
    def horizon(self) -> int:
        return len(self.live) - 1

    @property
    def rows(self) -> int:
        """Rows of all value arrays: each layer's live states and the two sinks."""
        return sum(s + 2 for s in self.live)

    @property
    def widest(self) -> int:
        return max(list(self.live) + [1])

    @property
    def live_pairs(self) -> int:
        """Live (t, state) pairs of layers 0 .. H-1: the rows of the controller."""
        return sum(self.live[:-1])

    @property
    def table_columns(self) -> int:
        return sum(self.columns) + self.initial_columns


def product_bound(automaton: "Automaton", horizon: int, partial: Iterable[str] = (),
                  span: Span | None = None) -> ProductBound:
    """The layers of the product, following every letter (a labelling only removes letters, so these
    layers hold the real ones); E604 past MAX_PRODUCT_STATES. Stops early once a layer repeats."""
    import numpy as np

    partial = set(partial)
    sinks = {s for s in (automaton.accept_sink, automaton.reject_sink) if s is not None}
    succ, cols = [], []
    for s in range(len(automaton)):
        nxt = set(np.unique(automaton.table[s]).tolist())
        succ.append(frozenset(nxt - sinks))
        k = sum(1 for a in automaton.atoms[s] if a in partial)
        cols.append(min(len(nxt), 1 << k))  # distinct next rows of a table; 1 where every cell has one letter
    live: list[int] = []
    columns: list[int] = []
    frontier = frozenset({automaton.initial})
    total = 0
    t = 0
    while t <= horizon:
        layer = frozenset().union(*(succ[s] for s in frontier))
        width = sum(cols[s] for s in layer)
        repeat = 1 + (horizon - t if layer == frontier else 0)  # a fixed point: every later layer equal
        total += len(layer) * repeat
        if total > MAX_PRODUCT_STATES:
            raise ResourceError(
                f"the product of the automaton and the {horizon:,} time steps has more than "
                f"{MAX_PRODUCT_STATES:,} live (step, state) pairs ({len(automaton):,} automaton states)",
                span, code="E604",
                hint="shorten the horizon or the formula's intervals: each live pair is one pass of the "
                     "dynamic program over every cell",
                needed=total, limit=MAX_PRODUCT_STATES, unit="live (step, state) pairs",
                knob="the spec's horizon and the formula's intervals")
        live += [len(layer)] * repeat
        columns += [width] * repeat
        t += repeat
        frontier = layer
    return ProductBound(tuple(live), tuple(columns[:horizon]), cols[automaton.initial])


def build_automaton(spec: "Spec") -> "Automaton":
    """The spec's automaton, within MAX_AUTOMATON_STATES and MAX_AUTOMATON_LETTERS (E604)."""
    from .automaton import to_automaton

    return to_automaton(spec)


# ---------------------------------------------------------------------------------------------
# Estimates: bytes of the arrays each stage allocates, from sizes only


@dataclass
class Estimate:
    """The peak bytes of a stage, with its largest parts (label -> bytes) for the message."""

    what: str
    peak: int
    parts: dict[str, int] = field(default_factory=dict)
    kept: int = 0  # what the stage's result keeps once it is done (a synthesis: values, controller)

    def describe(self, most: int = 3) -> str:
        big = sorted(((v, k) for k, v in self.parts.items() if v > 0), reverse=True)[:most]
        return ", ".join(f"{k} {format_bytes(v)}" for v, k in big)


def labelling_peak(N: int, n: int) -> int:
    """abstraction.label_cells: the cells' bounds (N x n, twice), the half-space temporaries, the
    bitmasks."""
    return N * (64 * n + 64)


def grouping_peak(N: int, columns: int) -> int:
    """Labelling.groups and one successor table: a (N, 2) key array, np.unique's sort, the table."""
    return N * (96 + F8 * columns)


def bounds_peak(N: int, n: int) -> int:
    """UniformGrid.bounds / centres: flat and multi indices, both corners, the centres."""
    return N * (8 + 48 * n)


def labels_resident(N: int) -> int:
    return N * (16 + 1)  # inside and partial bitmasks, the init mask


def tables_resident(N: int, pb: ProductBound) -> int:
    return N * F8 * pb.table_columns


def means_bytes(rows: int, g: Geometry) -> int:
    """f(x, u) at ``rows`` points: the gathered states and inputs, each dimension's temporaries (as
    deep as its expression), the stacked means and their finiteness check."""
    return rows * (F8 * (2 * (g.n + g.m) + g.n * (2 + g.depth)) + g.n)


def kernel_bytes(rows: int, width: int) -> int:
    """kernel.window_probabilities and mass_accounting along one dimension: about 14 (rows, width)
    arrays live at once (the window's indices and edges, the normal CDF's terms, the result)."""
    return rows * (F8 * 14 * width + 64)


def dimension_tables_bytes(g: Geometry) -> tuple[int, int]:
    """engine.DimensionTable: (resident, build peak): per key a start, a window of probabilities,
    inside and kept masses; while one is built, its keys' cells, inputs, means and kernel."""
    if not g.table_keys:
        return 0, 0
    resident, build = 0, 0
    for k, i in zip(g.table_keys, g.u_dims):
        resident += k * F8 * (g.widths[i] + 3)
        build = max(build, k * F8 * 3 * (g.n + g.m) + means_bytes(k, g) + kernel_bytes(k, g.widths[i]))
    return resident, build


def run_bytes(live: Sequence[int], n_cells: int, counts: Sequence[int], widths: Sequence[int],
              u_dims: Sequence[int], x_dims: Sequence[int], chunk_elems: int, cached_pairs: int = 0,
              bytes_per_pair: int = 0) -> int:
    """The engine's dynamic program: value arrays, the prepared step, a working chunk, the cache and,
    while it is built, its chunks' concatenation and the ids' sort (``engine._Run._estimate`` adds
    what the problem already holds)."""
    layers = sum(int(s) + 2 for s in live)
    values = layers * n_cells * F8
    smax = max([int(s) for s in live] + [1])
    upad = [int(counts[i]) + 2 * int(widths[i]) for i in u_dims]
    stage = smax * (n_cells if x_dims else 1) * max(1, math.prod(upad)) * F8
    stage *= 1 + (int(widths[u_dims[-1]]) if u_dims else 0)
    working = F8 * chunk_elems * 3
    return values + stage + working + cached_pairs * (2 * bytes_per_pair + 32)


def _x_stage_bytes(g: Geometry, smax: int) -> int:
    """The state-only dimensions' contraction: the padded values and the cached X kernel."""
    if not g.x_dims:
        return 0
    nu = math.prod(g.counts[i] for i in g.u_dims) if g.u_dims else 1
    padded = smax * nu * math.prod(g.counts[i] + 2 * g.widths[i] for i in g.x_dims) * F8
    kernel = g.N * (F8 * len(g.x_dims) + F8 * sum(g.widths[i] for i in g.x_dims) + 16 + F8 * g.n * 4)
    return padded + kernel


def problem_estimate(g: Geometry, pb: ProductBound, budget: int) -> tuple[int, int, dict[str, int]]:
    """(build peak, resident bytes, parts) of engine.Problem, then what its exhaustive DP adds."""
    N, n, A, m = g.N, g.n, g.A, g.m
    cmax = max([int(c) for c in pb.columns] + [pb.initial_columns, 1])
    tables, tables_build = dimension_tables_bytes(g)
    parts = {
        "labels": labels_resident(N),
        "cell centres and indices": 2 * N * n * F8 + 4 * A * m * F8,
        "successor tables": tables_resident(N, pb),
        "kernel tables": tables,
    }
    resident = sum(parts.values())
    build = max(labelling_peak(N, n), resident + max(grouping_peak(N, cmax), bounds_peak(N, n), tables_build))
    return build, resident, parts


def synthesis_estimate(g: Geometry, pb: ProductBound, budget: int, *, exhaustive: bool = True,
                       local_actions: int | None = None, hidden: Sequence[int] | None = None,
                       rl_samples: int | None = None) -> Estimate:
    """The peak of engine.Problem and a synthesis on it (the guided loop's network, lattice and
    candidate windows too; with ``rl_samples``, a policy-gradient step's trajectories), and what the
    result keeps."""
    N = g.N
    build, resident, parts = problem_estimate(g, pb, budget)
    chunk = chunk_elements(budget)
    run = run_bytes(pb.live, N, g.counts, g.widths, g.u_dims, g.x_dims, chunk)
    cmax = max([int(c) for c in pb.columns] + [pb.initial_columns, 1])
    smax = pb.widest
    parts["value arrays"] = pb.rows * N * F8
    parts["controller"] = pb.live_pairs * N * F8
    # the step's arrays, the state-only contraction, and every cell's mean and state-only kernel
    # (engine.Problem.x_kernel, built once)
    x_kernel = means_bytes(N, g) + 2 * N * F8 + max([kernel_bytes(N, g.widths[i]) for i in g.x_dims] + [0])
    parts["prepared step"] = (run - parts["value arrays"] + _x_stage_bytes(g, smax) + N * F8 * (3 * smax + cmax)
                              + x_kernel)
    if not exhaustive:
        parts.update(_guided_parts(g, pb, local_actions, hidden, budget, rl_samples))
    peak = max(build, resident + sum(v for k, v in parts.items() if k not in (
        "labels", "cell centres and indices", "successor tables", "kernel tables")))
    kept = parts["value arrays"] + parts["controller"] + parts.get("kept results", 0)
    return Estimate("the synthesis", peak, parts, kept)


FREQUENCIES = 12  # guide.FREQUENCIES (the network's Fourier features)


def _guided_parts(g: Geometry, pb: ProductBound, local_actions: int | None, hidden: Sequence[int] | None,
                  budget: int, rl_samples: int | None = None) -> dict[str, int]:
    """The guided loop: the network and its optimiser, the (cell, t, state) lattice and its
    features, the candidate windows, the local DP's ids, the kept best result, the coarse bootstrap;
    with ``rl_samples``, the Update by reinforcement learning's step."""
    from .model import GUIDE_DEFAULTS

    I = int(local_actions or GUIDE_DEFAULTS["local_actions"])
    widths = list(hidden or GUIDE_DEFAULTS["hidden"])
    H, W, N, n, m = pb.horizon, pb.widest, g.N, g.n, g.m
    K = math.prod(min(I, c) for c in g.input_counts)
    rows = H * W * N
    feat = (n + 1) * (1 + 2 * FREQUENCIES) + (W if W > 1 else 0)
    layer_sizes = [feat, *widths, sum(g.input_counts)]
    params = sum(a * b + b for a, b in zip(layer_sizes, layer_sizes[1:]))
    # Project: the lattice's features through the network, then its proposals' windows; the local DP:
    # the sorted candidates, their pair ids and np.unique's sort, the preferred actions' check
    features = rows * (4 * feat + 4 * (n + 1) * FREQUENCIES * 3 + 8 * (n + 2) * 2)
    forward = rows * 4 * 2 * max(layer_sizes[1:])
    windows = rows * K * F8 * (m + 4) + rows * m * F8 * 2
    search = rows * K * F8 * 5 + rows * W * K
    parts = {
        "network": 16 * params,
        "guided lattice and windows": max(features + forward, windows, search),
        "kept results": pb.rows * N * F8 + pb.live_pairs * N * F8 + rows * K * F8,  # the best round's
    }
    if rl_samples:
        parts[RL_PART] = rl_bytes(rl_samples, H, g, feat, widths)
    factor = max(1, math.ceil((N / 2000) ** (1 / n)))
    if factor > 1:  # the bootstrap's coarse problem and its result stay while the loop runs
        coarse = Geometry(tuple(max(1, c // factor) for c in g.counts), g.input_counts, g.widths, g.u_dims,
                          g.x_dims, g.table_keys, g.depth)
        _, c_res, _ = problem_estimate(coarse, pb, budget)
        parts["coarse bootstrap"] = c_res + (pb.rows + pb.live_pairs) * coarse.N * F8
    return parts


RL_PART = "policy-gradient step"


def rl_bytes(samples: int, horizon: int, g: Geometry, features: int, hidden: Sequence[int]) -> int:
    """guide.reinforce, one policy-gradient step on ``samples`` trajectories: every live (t, trajectory)
    row keeps, for the backward pass, its features, each hidden layer's activations and each input's
    log-softmax (float32), and its pick, index and return (int64, float64); then the batch's states, a
    step's temporaries and the grid's bounds (the initial states). Every row counted live, a quarter
    more for the backward pass's gradients: measured on robot2d, a live row took 1 919 B with hidden
    [128, 128] (this counts 2 283 B) and 4 916 B with [512, 512] (6 123 B)."""
    row = 5 * (sum(hidden) + features + 2 * sum(g.input_counts)) + F8 * (g.m + 24)
    return samples * max(1, horizon) * row + samples * F8 * (8 * g.n + 2 * g.m + 16) + bounds_peak(g.N, g.n)


def _rl_setting(model: "Model", update: str | None, rl_samples: int | None) -> tuple[int | None, Span | None]:
    """The trajectories of a policy-gradient step, when the Update is ``rl`` (``update``, else the
    model's), and where the model file gave them (None: the option, or the default)."""
    from .model import GUIDE_DEFAULTS

    if (update or model.guide_setting("update")) != "rl":
        return None, None
    if rl_samples is not None:
        return rl_samples, None
    written = model.guide_written.entries if model.guide_written is not None else ()
    span = next((e.value_span for e in written if e.key == "rl_samples"), None)
    return int(model.guide_settings.get("rl_samples", GUIDE_DEFAULTS["rl_samples"])), span


def monte_carlo_bytes(samples: int, horizon: int, n: int, m: int, regions: int) -> int:
    """montecarlo.rollout and simulate: the paths, the region masks, a step's temporaries, and the
    per-trajectory trace cache."""
    path = samples * (horizon + 1) * n * F8
    masks = (horizon + 1) * samples * F8
    step = samples * (F8 * (8 * n + m + 10) + F8 * regions)
    start = samples * (F8 * (4 * n + 6))
    cache = samples * ((horizon + 1) * F8 + 200)
    return path + masks + max(step, start) + cache


def _evaluation_bytes(g: Geometry, pb: ProductBound) -> int:
    """bound.evaluate of the interval kind: two value arrays per layer, the cells' corners and centres,
    one chunk of window temporaries (about 32 arrays of its pairs x window cells: the bounds, the
    successors, the ordering algorithm's sorts and sums)."""
    guess = math.prod(min(w + 3, c) for w, c in zip(g.widths, g.counts))
    # bellman.Recursion._pair_chunk of the interval operator, at the largest chunk it takes
    cells = min(g.N, max(1, chunk_elements(1 << 62) // 4 // max(1, guess)))
    return (2 * pb.rows * g.N * F8 + 3 * g.N * g.n * F8 + bounds_peak(g.N, g.n) + 2 * g.A * g.m * F8
            + 32 * F8 * cells * guess + 2 * means_bytes(cells, g) + g.N * F8 * 4 * pb.widest)


def _abstraction_bytes(g: Geometry, pb: ProductBound) -> tuple[int, int]:
    """(peak while built, resident) of bound.Abstraction: labels and successor tables."""
    cmax = max([int(c) for c in pb.columns] + [pb.initial_columns, 1])
    resident = labels_resident(g.N) + tables_resident(g.N, pb)
    return max(labelling_peak(g.N, g.n), resident + grouping_peak(g.N, cmax)), resident


def certificate_estimate(model: "Model", spec: "Spec", pb: ProductBound, *, refine: int, samples: int,
                         g: Geometry | None = None) -> Estimate:
    """certificate.certify (and verify): the abstraction, the interval bound on the (refined) grid,
    Monte Carlo."""
    g = g or Geometry.of(model)
    build, resident = _abstraction_bytes(g, pb)
    parts = {"abstraction": resident}
    interval = _evaluation_bytes(g, pb)
    if refine > 1:
        fine = Geometry.of(model, refine)
        f_build, f_res = _abstraction_bytes(fine, pb)
        inherit = pb.live_pairs * fine.N * F8 + fine.N * F8 * (fine.n + 4)
        interval = max(f_build, f_res + _evaluation_bytes(fine, pb) + inherit)
    parts["interval bound" + (f" (refined {refine}x)" if refine > 1 else "")] = interval
    mc = monte_carlo_bytes(min(samples, MC_BATCH), spec.horizon, g.n, g.m, len(spec.regions)) if samples > 0 else 0
    if mc:
        parts["Monte Carlo"] = mc + bounds_peak(g.N, g.n)
    peak = max(build, resident + max(interval, parts.get("Monte Carlo", 0)))
    return Estimate("the certificate", peak, parts)


def export_sizes(g: Geometry, pb: ProductBound, actions_per_cell: int) -> tuple[int, int, int]:
    """(states, choices, transitions) of export.build: one state per (t, live state, cell) and three
    sinks; per state ``actions_per_cell`` choices, each with its window's cells, the outside and the
    truncated mass."""
    window = math.prod(g.widths)
    states = 3 + pb.live_pairs * g.N
    choices = 3 + pb.live_pairs * g.N * actions_per_cell
    transitions = 3 + pb.live_pairs * g.N * actions_per_cell * (window + 2)
    return states, choices, transitions


def export_estimate(g: Geometry, pb: ProductBound, actions_per_cell: int) -> Estimate:
    """export.build: the abstraction, one (t, state)'s pairs and windows, the sparse rows and their
    merge (about 16 arrays of the transitions' length)."""
    _, choices, transitions = export_sizes(g, pb, actions_per_cell)
    build, resident = _abstraction_bytes(g, pb)
    window = math.prod(g.widths)
    pairs = g.N * actions_per_cell
    step = (pairs * (F8 * (2 * g.n + sum(g.widths)) + window * 60) + means_bytes(pairs, g)
            + kernel_bytes(pairs, max(g.widths)))
    rows = 24 * transitions + 24 * choices
    merge = 128 * transitions + 16 * choices
    parts = {"abstraction": resident + 3 * g.N * g.n * F8, "one step's windows": step,
             "sparse rows": rows, "merging the rows": merge}
    peak = max(build, resident + 3 * g.N * g.n * F8 + rows + max(step, merge))
    return Estimate("the export", peak, parts)


def export_file_bytes(states: int, choices: int, transitions: int) -> int:
    """About the size of the DRN or PRISM text: a line per transition, per choice, per state."""
    return 32 * transitions + 40 * choices + 16 * states


# ---------------------------------------------------------------------------------------------
# Plans: the checks of one command, in the order that refuses the cheapest first


@dataclass
class Plan:
    """What a command's check found: the automaton it built (to reuse), the product's bound, the
    estimates it compared with the budget."""

    budget: int
    automaton: "Automaton | None" = None
    product: ProductBound | None = None
    estimates: list[Estimate] = field(default_factory=list)

    @property
    def peak(self) -> int:
        return max([e.peak for e in self.estimates] + [0])

    @property
    def bound(self) -> ProductBound:
        """The product's bound, which :func:`plan_structure` always sets."""
        assert self.product is not None, "a Plan's product is set by plan_structure"
        return self.product


def _over_budget(e: Estimate, budget: int, span: Span | None, hint: str) -> ResourceError:
    return ResourceError(f"{e.what} needs about {format_bytes(e.peak)} ({e.describe()}) but the memory "
                         f"budget is {format_bytes(budget)}", span, code="E605", hint=hint,
                         needed=e.peak, limit=budget, unit="bytes", knob="--max-memory")


def check_budget(e: Estimate, budget: int, span: Span | None, hint: str) -> Estimate:
    if e.peak > budget:
        raise _over_budget(e, budget, span, hint)
    return e


def _floor_estimate(g: Geometry, horizon: int) -> Estimate:
    """What any run on this grid and horizon allocates at least, whatever its automaton: the sinks'
    value rows, the labels, the centres. Refuses a grid far too large before the automaton is built."""
    parts = {"value arrays (sinks only)": 2 * (horizon + 1) * g.N * F8,
             "labels": labels_resident(g.N), "cell centres and indices": 2 * g.N * g.n * F8}
    return Estimate("the abstraction", max(labelling_peak(g.N, g.n), sum(parts.values())), parts)


def _synthesis_hint(model: "Model", spec: "Spec") -> str:
    return (f"use fewer cells (a coarser step; the grid has {model.n_cells:,}), a shorter horizon "
            f"({spec.horizon:,} now), fewer input points, or {MEMORY_HINT}")


def plan_structure(model: "Model", spec: "Spec", budget: int, *, floor: bool = True) -> Plan:
    """Caps, a floor of the memory every run (and verify) needs, then the automaton (E604) and the
    product's layers: everything later estimates need. Nothing large exists yet."""
    check_sizes(model, spec)
    g = Geometry.of(model)
    plan = Plan(budget)
    if floor:
        plan.estimates.append(check_budget(_floor_estimate(g, spec.horizon), budget, cells_span(model),
                                           _synthesis_hint(model, spec)))
    plan.automaton = build_automaton(spec)
    plan.product = product_bound(plan.automaton, spec.horizon, possibly_partial(model, spec), horizon_span(spec))
    return plan


def plan_run(model: "Model", spec: "Spec", budget: int, *, exhaustive: bool, local_actions: int | None = None,
             hidden: Sequence[int] | None = None, refine: int = 1, samples: int = 0,
             refine_option: str = "--refine", update: str | None = None, rl_samples: int | None = None) -> Plan:
    """``nnsynth-check MODEL SPEC``: the synthesis, then the certificate while the result is kept.
    ``update``, ``rl_samples``: the options' (None: the model's guide block, then the defaults)."""
    check_sizes(model, spec)  # first: the grid's own caps point at the model's lines
    check_samples(samples)
    check_refine(model, refine, option=refine_option)
    plan = plan_structure(model, spec, budget)
    g = Geometry.of(model)
    settings = model.guide_settings
    rl, rl_span = None, None
    if not exhaustive:
        local_actions = local_actions or settings.get("local_actions")
        hidden = hidden or settings.get("hidden")
        rl, rl_span = _rl_setting(model, update, rl_samples)
    synth = synthesis_estimate(g, plan.bound, budget, exhaustive=exhaustive, local_actions=local_actions,
                               hidden=hidden, rl_samples=rl)
    span, hint = cells_span(model), _synthesis_hint(model, spec) + ("" if exhaustive else ", or fewer --local-actions")
    if rl and 2 * synth.parts[RL_PART] >= synth.peak:  # the trajectories are most of it: say so, where they were set
        span = rl_span
        hint = (f"use fewer rl_samples ({rl:,} now; --rl-samples, or the guide block's): a policy-gradient step "
                f"keeps each trajectory's {spec.horizon:,} steps for its gradient, or {MEMORY_HINT}")
    plan.estimates.append(check_budget(synth, budget, span, hint))
    cert = certificate_estimate(model, spec, plan.bound, refine=refine, samples=samples, g=g)
    cert.peak += synth.kept  # the synthesis result stays while its certificate is derived
    cert.parts["the synthesis result"] = synth.kept
    # the grid (its cells and their windows) is what the interval bound's size follows: point at it
    plan.estimates.append(check_budget(cert, budget, cells_span(model), _certificate_hint(refine, samples)))
    return plan


@dataclass(frozen=True)
class Support:
    """What :func:`supported` found: ``ok``, the limit hit (``problem``: a coded ResourceError with
    its estimate, the cap or budget and the knob), or the plan with its estimates."""

    ok: bool
    problem: ResourceError | None = None
    plan: Plan | None = None

    def __bool__(self) -> bool:
        return self.ok


def supported(model: "Model", spec: "Spec", mode: str = "guided", *, budget: int | None = None, refine: int = 1,
              samples: int = 0, local_actions: int | None = None, hidden: Sequence[int] | None = None,
              update: str | None = None, rl_samples: int | None = None) -> Support:
    """Whether nnsynth can synthesise and certify ``spec`` on ``model`` in ``mode`` ("guided",
    "exhaustive" or "local") within ``budget`` bytes (default: half of the available memory), asked
    before anything large exists (as Storm's canHandle is): the caps, the automaton and the product's
    layers, and every memory estimate of :func:`plan_run`. The command line runs the same checks."""
    try:
        plan = plan_run(model, spec, budget if budget is not None else default_memory_budget(),
                        exhaustive=mode == "exhaustive", local_actions=local_actions, hidden=hidden, refine=refine,
                        samples=samples, update=update, rl_samples=rl_samples)
    except ResourceError as problem:
        return Support(False, problem)
    return Support(True, None, plan)


def _certificate_hint(refine: int, samples: int, refine_option: str = "--refine", mc_option: str = "--mc") -> str:
    fixes = []
    if refine > 1:
        fixes.append(f"a smaller {refine_option} ({refine} now)")
    if samples > 0:
        fixes.append(f"fewer Monte Carlo trajectories ({mc_option}, {samples:,} now)")
    fixes.append("a coarser grid or less noise per cell (the interval bound follows the cells and their windows)")
    fixes.append(MEMORY_HINT)
    return "use " + ", or ".join(fixes) if len(fixes) > 1 else fixes[0]


def plan_certificate(model: "Model", spec: "Spec", budget: int, *, refine: int, samples: int,
                     refine_span: Span | None = None, samples_span: Span | None = None) -> Plan:
    """``verify``: a certificate's refinement and samples come from its JSON (E606, E607, E605)."""
    check_samples(samples, samples_span, option="monte_carlo.samples", hint=EDITED_HINT)
    check_refine(model, refine, refine_span, option="interval.refine", hint=EDITED_HINT)
    plan = plan_structure(model, spec, budget)
    cert = certificate_estimate(model, spec, plan.bound, refine=refine, samples=samples)
    span = refine_span if refine > 1 and cert.parts.get(f"interval bound (refined {refine}x)", 0) >= \
        cert.parts.get("Monte Carlo", 0) else samples_span
    plan.estimates.append(check_budget(cert, budget, span, "verify re-derives the certificate's interval bound "
                                       "and Monte Carlo run as the run did: verify it on a machine with more "
                                       "memory (the budget is half of the memory available)"))
    return plan


def plan_report(model: "Model", spec: "Spec", budget: int, *, trajectories: int) -> Plan:
    """``report``: the labels and product, the controller's arrays (int32 read, int64 unpacked), the
    heat maps, the drawn trajectories."""
    check_samples(trajectories, option="--trajectories",
                  hint="draw a few dozen --trajectories (the default, 30, shows the closed loop's spread)")
    plan = plan_structure(model, spec, budget, floor=False)
    g = Geometry.of(model)
    entries = spec.horizon * plan.bound.widest * g.N
    parts = {"labels": labelling_peak(g.N, g.n), "controller": 12 * entries + 8 * g.N * F8,
             "trajectories": monte_carlo_bytes(trajectories, spec.horizon, g.n, g.m, len(spec.regions))
             + bounds_peak(g.N, g.n)}
    plan.estimates.append(check_budget(Estimate("the report", sum(parts.values()), parts), budget, None,
                                       f"draw fewer --trajectories, or {MEMORY_HINT}"))
    return plan


def plan_automaton(model: "Model", spec: "Spec", budget: int) -> Plan:
    """``automaton``: the automaton (E604), the labels of every cell and the product's layers."""
    check_sizes(model, spec)
    N, n = model.n_cells, len(model.states)
    e = Estimate("labelling the cells", labelling_peak(N, n) + grouping_peak(N, 1),
                 {"labels": labelling_peak(N, n), "grouping": grouping_peak(N, 1)})
    plan = Plan(budget)
    plan.estimates.append(check_budget(e, budget, cells_span(model),
                                       f"use fewer cells (a coarser step; the grid has {N:,})"))
    plan.automaton = build_automaton(spec)
    plan.product = product_bound(plan.automaton, spec.horizon, possibly_partial(model, spec), horizon_span(spec))
    return plan


def plan_export(model: "Model", spec: "Spec", budget: int, *, actions_per_cell: int | None = None,
                output: Path | None = None) -> Plan:
    """``export``: caps, the transitions (E608), the memory (E605), the disk the file needs (E608).
    ``actions_per_cell``: every input (None), a guided run's window size, or 1 (a controller)."""
    plan = plan_structure(model, spec, budget, floor=False)
    g = Geometry.of(model)
    K = g.A if actions_per_cell is None else actions_per_cell
    states, choices, transitions = export_sizes(g, plan.bound, K)
    hint = ("export a controller's Markov chain (--controller CERT) or a guided run's windows (--actions "
            "guided), or use fewer cells, input points or a shorter horizon")
    if transitions > MAX_EXPORT_TRANSITIONS:  # (which also keeps choice x state keys within int64)
        raise ResourceError(f"the export would have {states:,} states, {choices:,} choices and up to "
                            f"{transitions:,} transitions, more than the {MAX_EXPORT_TRANSITIONS:,} nnsynth "
                            "writes", cells_span(model), code="E608", hint=hint,
                            needed=transitions, limit=MAX_EXPORT_TRANSITIONS, unit="transitions",
                            knob="export --actions / --controller")
    plan.estimates.append(check_budget(export_estimate(g, plan.bound, K), budget, cells_span(model),
                                       hint + f", or {MEMORY_HINT}"))
    if output is not None:
        size = export_file_bytes(states, choices, transitions)
        folder = Path(output).parent if str(Path(output).parent) else Path(".")
        try:
            free = shutil.disk_usage(folder if folder.exists() else Path(".")).free
        except OSError:
            free = None
        if free is not None and size > free:
            raise ResourceError(f"the export would write about {format_bytes(size)} ({transitions:,} transitions) "
                                f"but {folder} has {format_bytes(free)} free", None, code="E608", hint=hint,
                                needed=size, limit=free, unit="bytes", knob="export -o")
    return plan


def nbytes(arrays: Iterable) -> int:
    """Bytes held by numpy arrays and torch tensors (None skipped)."""
    return int(sum(int(a.nbytes) for a in arrays if a is not None))
