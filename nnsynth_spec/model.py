"""The model stage: a parsed ``.nnm`` file checked against every rule of the model language.

:func:`load_model` returns a :class:`Model` — names, grids, dynamics, noise, truncation, optional
GP error, cost and guide defaults — or raises a :class:`~nnsynth_spec.diagnostics.ModelError` (with
every other problem of the file attached). :func:`format_model` writes a model back as source text
that parses to an equal model.
"""

from __future__ import annotations

import csv
import dataclasses
import itertools
import math
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable, Mapping, Sequence, Sized, Union

import numpy as np

from . import expr as E
from . import functions as F
from .diagnostics import Collector, DiagnosticWarning, DomainError, ModelError, Source, Span, at_line, did_you_mean
from .interval import Interval, enclose
from .limits import GUIDE_CAPS, MAX_GUIDE_COUNT, MAX_SEED
from .numeric import to_numpy, to_torch
from .syntax import (
    MAX_COUNT,
    ConstDecl,
    CostDecl,
    DynamicsBlock,
    Equation,
    ErrorDecl,
    GridSpec,
    GuideBlock,
    GuideEntry,
    ModelFile,
    Number,
    ValuesDecl,
    VariableDecl,
    Word,
    parse_model_source,
)

KEYWORDS = frozenset({
    "model", "const", "state", "input", "in", "step", "cells", "points", "dynamics", "noise",
    "gaussian", "std", "variance", "cutoff", "probability", "radius", "error", "gp", "cost", "guide",
})
RESERVED = KEYWORDS | frozenset(F.FUNCTIONS) | frozenset(F.INTERNAL_FUNCTIONS)

# built-in constants: any expression of the model may read them, a model may declare its own instead
BUILTIN_CONSTANTS = {"pi": math.pi}
DEFAULT_CUTOFF_PROBABILITY = 1e-9  # docs/semantics.md, "Truncation"
TRIM_SIGMAS = 8.3  # Φ(-8.3) < 1e-16: wider kernel windows only add mass below float64 resolution


@dataclass(frozen=True)
class ProbabilityCutoff:
    """``cutoff probability p``: per dimension, the cells within r_i = σ_i Φ⁻¹(1 - p/2) of the mean."""

    probability: float
    span: Span | None = field(default=None, compare=False, repr=False)


@dataclass(frozen=True)
class RadiusCutoff:
    """``cutoff radius r``: per dimension, the cells within ``radii[i]`` of the mean."""

    radii: tuple[float, ...]
    span: Span | None = field(default=None, compare=False, repr=False)


Truncation = Union[ProbabilityCutoff, RadiusCutoff]


# The semantic model: what a model *is*, whichever way it was written. A model file's declarations
# become these (keeping their spans for later messages, and how they were written, so that
# format_model prints them back as the user wrote them); Python code builds them directly.


@dataclass(frozen=True)
class StateAxis:
    """A state dimension: [lo, hi] divided into ``cells`` cells of width ``step`` (the declared step,
    or (hi - lo) / cells)."""

    name: str
    lo: float
    hi: float
    cells: int
    step: float
    span: Span | None = field(default=None, compare=False, repr=False)
    name_span: Span | None = field(default=None, compare=False, repr=False)
    grid_span: Span | None = field(default=None, compare=False, repr=False)  # the grid's number
    written: GridSpec | None = field(default=None, compare=False, repr=False)  # as declared
    # the dimension wraps around: hi is lo again (an angle); docs/language.md, "Periodic states"
    periodic: bool = False

    @classmethod
    def uniform(cls, name: str, lo: float, hi: float, cells: int, periodic: bool = False) -> "StateAxis":
        return cls(name, float(lo), float(hi), int(cells), (float(hi) - float(lo)) / int(cells), periodic=periodic)

    @property
    def period(self) -> float:
        return self.hi - self.lo

    @property
    def count(self) -> int:
        return self.cells

    def edges(self) -> np.ndarray:
        """The cell boundaries (cells + 1 values)."""
        return np.linspace(self.lo, self.hi, self.cells + 1)


@dataclass(frozen=True)
class InputAxis:
    """An input dimension: ``points`` grid points lo, lo + step, ..., hi."""

    name: str
    lo: float
    hi: float
    points: int
    step: float
    span: Span | None = field(default=None, compare=False, repr=False)
    name_span: Span | None = field(default=None, compare=False, repr=False)
    grid_span: Span | None = field(default=None, compare=False, repr=False)
    written: GridSpec | None = field(default=None, compare=False, repr=False)

    @classmethod
    def uniform(cls, name: str, lo: float, hi: float, points: int) -> "InputAxis":
        return cls(name, float(lo), float(hi), int(points), (float(hi) - float(lo)) / max(1, int(points) - 1))

    @property
    def count(self) -> int:
        return self.points

    def grid(self) -> np.ndarray:
        return np.linspace(self.lo, self.hi, self.points)


Axis = Union[StateAxis, InputAxis]


@dataclass(frozen=True)
class Noise:
    """Additive Gaussian noise: its standard deviation per state dimension."""

    std: tuple[float, ...]
    span: Span | None = field(default=None, compare=False, repr=False)
    written: ValuesDecl | None = field(default=None, compare=False, repr=False)  # as declared


@dataclass(frozen=True)
class ErrorSource:
    """``error gp "file.csv"``: the data of the learned model error g (docs/gp.md), ``path`` resolved
    against the model file's folder; ``written`` as the file names it."""

    path: Path
    written: str | None = field(default=None, compare=False, repr=False)
    span: Span | None = field(default=None, compare=False, repr=False)
    path_span: Span | None = field(default=None, compare=False, repr=False)

# The guide settings' defaults, the one place they live (docs/guide.md): the guided loop, the memory
# estimates and the CLI read them here; a model's guide block overrides them key by key (lift_epochs
# is set from the command line or the API only).
GUIDE_DEFAULTS: Mapping[str, Any] = {
    "hidden": (128, 128), "epochs": 50, "batch_size": 512, "local_actions": 10, "iterations": 5,
    "learning_rate": 3e-3, "seed": 0, "lift_epochs": 100,
    "update": "imitation", "rl_steps": 40, "rl_samples": 1000,
}
UPDATES = ("imitation", "rl")  # the guide's Update: imitation of expert data, or reinforcement learning
MAX_NOISE_STD = 1e100  # a standard deviation whose square and sums stay finite
MIN_RELATIVE_WIDTH, MIN_WIDTH = 1e-9, 1e-200  # a range's width, relative to its bounds and absolute
GRID_TOLERANCE = 1e-9  # (hi - lo) / step must be whole within this relative error
MAX_INPUT_POINTS = 10_000  # grid points per input dimension (E107): each is searched per cell

# guide key -> (kind, description); kind: "path", "int", "ints", "float"
GUIDE_KEYS: Mapping[str, tuple[str, str]] = {
    "expert": ("path", 'a quoted CSV file name, e.g. "expert.csv"'),
    "hidden": ("ints", "a list of positive layer widths, e.g. [10, 10]"),
    "epochs": ("int", "a positive whole number of epochs per Update"),
    "batch_size": ("int", "a positive whole number"),
    "local_actions": ("int", "I, a positive whole number of grid points per input dimension"),
    "iterations": ("int", "K, a positive whole number of rounds"),
    "learning_rate": ("float", "a positive number, e.g. 1e-3"),
    "seed": ("seed", "a whole number >= 0"),
    "lift_epochs": ("int", "a positive whole number: the most epochs of a Lift"),
    "update": ("word", "imitation or rl: how Update trains the network (rl: policy gradient on simulated runs)"),
    "rl_steps": ("int", "a positive whole number of policy-gradient steps per Update"),
    "rl_samples": ("int", "a positive whole number of simulated trajectories per policy-gradient step"),
}


@dataclass(frozen=True)
class Model:
    """A validated model: its axes, dynamics, noise, truncation, GP error source, cost and guide
    settings. Equality ignores spans and the file it came from. :func:`load_model` builds one from a
    file; Python code can build one directly and check it with :meth:`checked`."""

    name: str
    states: tuple[StateAxis, ...]
    inputs: tuple[InputAxis, ...]
    dynamics: tuple[Equation, ...]  # one per state, in state order
    noise: Noise
    cutoff: Truncation | None = None  # None: the default (Model.truncation)
    error: ErrorSource | None = None
    cost: E.Expr | None = None  # c(x, u), as declared
    # ``cost ... tolerance T``: how much of V the lexicographic DP may give up for the cost (None: the default)
    cost_tolerance: float | None = None
    cost_span: Span | None = field(default=None, compare=False, repr=False)  # where the cost was declared
    guide: Mapping[str, Any] = field(default_factory=dict, hash=False)  # the guide settings (paths resolved)
    constants: tuple[ConstDecl, ...] = ()  # as declared; their values are constant_values
    source: Source | None = field(default=None, compare=False, repr=False)
    guide_written: GuideBlock | None = field(default=None, compare=False, repr=False)  # for printing back
    constant_values: Mapping[str, float] = field(default_factory=dict, compare=False, repr=False)
    # the constants the file's numbers read (bounds, steps, noise: `[-pi, pi]`), so that one used only there is used
    number_names: frozenset[str] = field(default=frozenset(), compare=False, repr=False)
    warnings: tuple[DiagnosticWarning, ...] = field(default=(), compare=False, repr=False)
    # the learned error g, fitted once by gp.fitted (the explicit stage) and carried from here on:
    # the refined and coarsened grids keep it (with_cells), so no later stage fits it again
    error_fit: Any = field(default=None, compare=False, repr=False)

    # --- names and grids ------------------------------------------------------------------
    @property
    def state_names(self) -> tuple[str, ...]:
        return tuple(s.name for s in self.states)

    @property
    def input_names(self) -> tuple[str, ...]:
        return tuple(u.name for u in self.inputs)

    @property
    def axes(self) -> tuple[Axis, ...]:
        """The states, then the inputs."""
        return (*self.states, *self.inputs)

    @property
    def cell_counts(self) -> tuple[int, ...]:
        """Cells per state dimension."""
        return tuple(s.cells for s in self.states)

    @property
    def input_counts(self) -> tuple[int, ...]:
        """Grid points per input dimension."""
        return tuple(u.points for u in self.inputs)

    @property
    def n_cells(self) -> int:
        return math.prod(self.cell_counts)

    @property
    def n_inputs(self) -> int:
        return math.prod(self.input_counts)

    @property
    def state_steps(self) -> tuple[float, ...]:
        return tuple(s.step for s in self.states)

    @property
    def input_steps(self) -> tuple[float, ...]:
        return tuple(u.step for u in self.inputs)

    def input_points(self, i: int) -> np.ndarray:
        """The grid points of input ``i``: lo, lo + step, ..., hi."""
        return self.inputs[i].grid()

    def checked(self) -> "Model":
        """This model with its warnings, when it keeps the rules of docs/language.md: how a model built
        in Python (no source text) is checked; a file's model is checked as it is built. Raises a
        ModelError (the file's codes) listing every rule it breaks."""
        out = Collector(ModelError)
        check_semantics(self, out)
        out.raise_if_any()
        return _with_warnings(self, out)

    def with_error_fit(self, fit: Any) -> "Model":
        """This model with its ``error gp`` fitted (:func:`nnsynth_spec.gp.fitted` makes it)."""
        return dataclasses.replace(self, error_fit=fit)

    def with_cells(self, cells: Sequence[int]) -> "Model":
        """This model with ``cells[i]`` cells along state ``i`` over the same box: how the refined
        and coarsened grids of synthesis and certificates are made (no text is printed or parsed;
        the declarations keep their spans in the user's file)."""
        if len(cells) != len(self.states) or any(int(c) != c or c < 1 for c in cells):
            raise ValueError(f"with_cells: one whole number >= 1 per state ({len(self.states)}), not {list(cells)}")
        # each axis keeps its spans (in the user's file) and is printed back in the cells form
        states = tuple(dataclasses.replace(s, cells=int(c), step=(s.hi - s.lo) / int(c),
                                           written=dataclasses.replace(s.written, kind="cells", value=float(c))
                                           if s.written is not None else None)
                       for s, c in zip(self.states, cells))
        return dataclasses.replace(self, states=states)

    @property
    def periodic(self) -> tuple[bool, ...]:
        """Per state: whether it wraps around (docs/language.md, "Periodic states")."""
        return tuple(s.periodic for s in self.states)

    def cell_edges(self, i: int) -> np.ndarray:
        """The cell boundaries of state ``i`` (cells + 1 values)."""
        return self.states[i].edges()

    @property
    def std(self) -> tuple[float, ...]:
        """Noise standard deviation per state dimension."""
        return self.noise.std

    @property
    def truncation(self) -> Truncation:
        """The Gaussian's truncation: a probability cut per dimension or a radius per state (the
        default probability when the model declares none; docs/semantics.md, "Truncation")."""
        return self.cutoff if self.cutoff is not None else ProbabilityCutoff(DEFAULT_CUTOFF_PROBABILITY)

    def guide_setting(self, key: str) -> Any:
        """A guide setting: the guide block's value, else :data:`GUIDE_DEFAULTS`' (None for ``expert``)."""
        if key not in GUIDE_KEYS and key not in GUIDE_DEFAULTS:
            raise KeyError(f"guide_setting: no guide setting {key!r}")
        return self.guide_settings.get(key, GUIDE_DEFAULTS.get(key))

    @property
    def guide_settings(self) -> dict[str, Any]:
        """The guide block's keys with their values (paths resolved against the model's folder)."""
        return dict(self.guide)

    # --- functions ------------------------------------------------------------------------
    @property
    def variable_names(self) -> tuple[str, ...]:
        """Argument order of the compiled functions: states, then inputs."""
        return self.state_names + self.input_names

    def dynamics_numpy(self) -> Callable[[np.ndarray, np.ndarray], np.ndarray]:
        """``f(x, u)`` on arrays of shape (..., n) and (..., m), returning (..., n)."""
        fs = [to_numpy(eq.expr, self.variable_names, self.constant_values) for eq in self.dynamics]
        n = len(self.states)

        def f(x: np.ndarray, u: np.ndarray) -> np.ndarray:
            x, u = np.asarray(x, dtype=np.float64), np.asarray(u, dtype=np.float64)
            args = [x[..., i] for i in range(n)] + [u[..., j] for j in range(u.shape[-1])]
            return np.stack([fi(*args) for fi in fs], axis=-1)

        return f

    def cost_numpy(self) -> Callable[[np.ndarray, np.ndarray], np.ndarray]:
        """``c(x, u)`` on arrays of shape (..., n) and (..., m), returning (...); the model must have a cost."""
        assert self.cost is not None, "cost_numpy: the model declares no cost"
        c = to_numpy(self.cost, self.variable_names, self.constant_values)
        n = len(self.states)

        def cost(x: np.ndarray, u: np.ndarray) -> np.ndarray:
            x, u = np.asarray(x, dtype=np.float64), np.asarray(u, dtype=np.float64)
            args = [x[..., i] for i in range(n)] + [u[..., j] for j in range(u.shape[-1])]
            return np.broadcast_to(np.asarray(c(*args), dtype=np.float64), x.shape[:-1])

        return cost

    def cost_torch(self) -> Callable[[Any, Any], Any]:
        """``c(x, u)`` on tensors of shape (..., n) and (..., m), returning (...)."""
        import torch

        assert self.cost is not None, "cost_torch: the model declares no cost"
        c = to_torch(self.cost, self.variable_names, self.constant_values)
        n = len(self.states)

        def cost(x: Any, u: Any) -> Any:
            args = [x[..., i] for i in range(n)] + [u[..., j] for j in range(u.shape[-1])]
            return torch.broadcast_to(torch.as_tensor(c(*args), dtype=torch.float64, device=x.device), x.shape[:-1])

        return cost

    def dynamics_torch(self) -> Callable[[Any, Any], Any]:
        """``f(x, u)`` on tensors of shape (..., n) and (..., m), returning (..., n)."""
        import torch

        fs = [to_torch(eq.expr, self.variable_names, self.constant_values) for eq in self.dynamics]
        n = len(self.states)

        def f(x: Any, u: Any) -> Any:
            args = [x[..., i] for i in range(n)] + [u[..., j] for j in range(u.shape[-1])]
            return torch.stack([fi(*args) for fi in fs], dim=-1)

        return f

    def __str__(self) -> str:
        return format_model(self)


# ---------------------------------------------------------------------------------------------
# Grids


def _whole(x: float) -> int:
    """round(x) as an int; never raises: inf becomes a huge count (which any cap refuses), NaN 0."""
    if math.isnan(x):
        return 0
    return int(round(x)) if math.isfinite(x) else int(sys.float_info.max)


def grid_count(v: VariableDecl) -> int:
    """Cells of a state, grid points of an input (assumes a validated declaration). Never raises,
    whatever the declaration: a step too fine for a float ratio gives a huge count."""
    if v.grid.kind == "step":
        with np.errstate(all="ignore"):
            ratio = (v.hi - v.lo) / v.grid.value if v.grid.value > 0 else math.inf
        n = _whole(ratio)
        return n if v.role == "state" else n + 1
    return _whole(v.grid.value)


def grid_step(v: VariableDecl) -> float:
    if v.grid.kind == "step":
        return v.grid.value
    intervals = _whole(v.grid.value) if v.grid.kind == "cells" else _whole(v.grid.value) - 1
    return (v.hi - v.lo) / max(1, intervals)


def _too_many_points(v: VariableDecl, points: int, span: Span | None, out: Collector) -> None:
    out.error(f"input '{v.name}' has {points:,} grid points, more than the {MAX_INPUT_POINTS:,} per input "
              "nnsynth searches", span, code="E107",
              hint=f"every cell searches every input point (or a window of them): use at most {MAX_INPUT_POINTS:,} "
                   "points per input, e.g. a coarser step")


def _check_grid(v: VariableDecl, out: Collector) -> None:
    """The rules of a state's or input's grid (docs/language.md, "Grids"). Long: one rule after the
    other, in the order the language reference states them, each with its own message."""
    what = "state" if v.role == "state" else "input"
    if not v.lo < v.hi:
        out.error(f"empty range [{E.format_number(v.lo)}, {E.format_number(v.hi)}] for {what} '{v.name}': "
                  "the lower bound must be below the upper", v.range_span, code="E203",
                  hint=f"did you mean [{E.format_number(v.hi)}, {E.format_number(v.lo)}]?" if v.lo > v.hi else None)
        return
    g = v.grid
    width = v.hi - v.lo
    if not math.isfinite(width):
        out.error(f"the range [{E.format_number(v.lo)}, {E.format_number(v.hi)}] of {what} '{v.name}' is too "
                  "wide: hi - lo exceeds the largest floating-point number (about 1.8e308)", v.range_span,
                  code="E105", hint="write a range whose width is a finite number")
        return
    # grid lines closer than this cannot be told apart in 64-bit floats (or underflow when divided)
    if width < MIN_RELATIVE_WIDTH * max(abs(v.lo), abs(v.hi)) or width < MIN_WIDTH:
        out.error(f"the range [{E.format_number(v.lo)}, {E.format_number(v.hi)}] of {what} '{v.name}' is too "
                  f"narrow for its bounds: {width:.3g} wide", v.range_span, code="E209",
                  hint="a range must be wider than 1e-9 of its bounds' magnitude and than 1e-200: change "
                       "its units (e.g. micrometres instead of metres)")
        return
    if v.role == "input" and g.kind == "cells":
        out.error(f"inputs are grid points, not cells: '{v.name}' cannot use 'cells'", g.span, code="E207",
                  hint=f"write 'points {E.format_number(g.value + 1)}' (cells + 1) or "
                       f"'step {f'{width / g.value:.6g}' if g.value > 0 else 'S'}'")
        return
    if v.role == "state" and g.kind == "points":
        out.error(f"states are divided into cells, not points: '{v.name}' cannot use 'points'", g.span,
                  code="E207", hint="write 'cells N' or 'step S'")
        return
    if g.kind == "step":
        if not g.value > 0:
            out.error(f"the step of '{v.name}' must be > 0, not {E.format_number(g.value)}", g.value_span,
                      code="E204")
            return
        ratio = width / g.value
        unit = "cells" if v.role == "state" else "intervals between grid points"
        if not ratio <= MAX_COUNT:  # inf for a subnormal step
            out.error(f"step {E.format_number(g.value)} divides [{E.format_number(v.lo)}, {E.format_number(v.hi)}] "
                      f"into {ratio:.6g} {unit}, more than {MAX_COUNT}", g.value_span, code="E107",
                      hint=f"a grid has at most {MAX_COUNT} (10^6) {unit} per dimension: "
                           f"a step of at least {width / MAX_COUNT:.6g}")
            return
        n = round(ratio)
        if v.role == "input" and n + 1 > MAX_INPUT_POINTS:
            _too_many_points(v, n + 1, g.value_span, out)
            return
        if n < 1 or abs(ratio - n) > GRID_TOLERANCE * max(1.0, ratio):
            n = max(1, n)
            out.error(f"step {E.format_number(g.value)} does not divide [{E.format_number(v.lo)}, "
                      f"{E.format_number(v.hi)}]: (hi - lo) / step = {ratio:.6g} is not a whole number",
                      g.value_span, code="E205",
                      hint=f"step {width / n:.6g} would fit ({n} {unit})")
        return
    minimum = 1 if g.kind == "cells" else 2
    if v.role == "input" and g.value == int(g.value) and MAX_INPUT_POINTS < g.value <= MAX_COUNT:
        _too_many_points(v, int(g.value), g.value_span, out)
        return
    if g.value != int(g.value) or g.value < minimum:
        out.error(f"'{g.kind}' takes a whole number >= {minimum}, not {E.format_number(g.value)}",
                  g.value_span, code="E206",
                  hint="an input grid has at least its two end points" if g.kind == "points" else None)
    elif g.value > MAX_COUNT:
        out.error(f"'{g.kind} {E.format_number(g.value)}' exceeds the largest count, {MAX_COUNT}", g.value_span,
                  code="E107", hint=f"a grid has at most {MAX_COUNT} (10^6) {g.kind} per dimension")


# ---------------------------------------------------------------------------------------------
# Hints that scale: a file with thousands of names and mistakes is still checked in linear time

HINTED_ERRORS = 100  # "did you mean" (difflib, linear in the names) for the first errors of a pass only


def suggest_name(out: Collector, name: str, candidates: Iterable[str], *, otherwise: str | None = None
                 ) -> str | None:
    """did_you_mean, for the first HINTED_ERRORS errors of ``out``; ``otherwise`` after them."""
    if len(out.errors) >= HINTED_ERRORS:
        return otherwise
    return did_you_mean(name, candidates, otherwise=otherwise)


def listing(names: Iterable[str], limit: int = 12) -> str:
    """'a, b, c' — the first ``limit`` names, and how many there are when there are more."""
    total = len(names) if isinstance(names, Sized) else None
    head = list(itertools.islice(names, limit + 1))
    if len(head) <= limit:
        return ", ".join(head)
    return ", ".join(head[:limit]) + (f", ... ({total} in all)" if total is not None else ", ...")


# ---------------------------------------------------------------------------------------------
# Expressions: names and functions


def _name_span(call: E.Call) -> Span | None:
    s = call.span
    return None if s is None else Span(s.source, s.line, s.column, s.line, s.column + len(call.func))


def check_expression(expr: E.Expr, allowed: Mapping[str, str], out: Collector, *,
                     context: str, extra_hint: Callable[[str], str | None] = lambda n: None) -> None:
    """Every name declared (``allowed``: name -> what it is), every function known with its arity."""

    def visit(e: E.Expr) -> None:
        if isinstance(e, E.Name):
            if e.id in F.FUNCTIONS:
                out.error(f"'{e.id}' is a function; call it with arguments: {e.id}(...)", e.span, code="E223")
            elif e.id not in allowed:
                hint = extra_hint(e.id) or suggest_name(out, e.id, allowed, otherwise=(
                    f"{context} may use: {listing(allowed)}" if allowed else None))
                out.error(f"unknown name '{e.id}' in {context}", e.span, code="E220", hint=hint)
        elif isinstance(e, E.Call):
            arity = F.FUNCTIONS.get(e.func)
            if arity is None:
                out.error(f"unknown function '{e.func}'", _name_span(e), code="E221",
                          hint=suggest_name(out, e.func, F.FUNCTIONS,
                                            otherwise="functions: " + ", ".join(F.FUNCTIONS)))
            elif len(e.args) != arity:
                plural = "argument" if arity == 1 else "arguments"
                out.error(f"{e.func} takes {arity} {plural}, got {len(e.args)}", e.span, code="E222",
                          hint="clip(x, lo, hi) bounds x to [lo, hi]" if e.func == "clip" else None)

    E.walk(expr, visit)


# ---------------------------------------------------------------------------------------------
# The checks


def _first_and_duplicates(decls: list[Any], what: str, out: Collector, code: str = "E211") -> Any:
    for d in decls[1:]:
        out.error(f"{what} is given twice (first at {at_line(decls[0].span)})", d.span, code=code,
                  hint="keep one")
    return decls[0] if decls else None


def _check_values(decl: ValuesDecl, n_states: int, out: Collector) -> None:
    spans = decl.value_spans or (decl.span,) * len(decl.values)
    if decl.keyword == "noise":
        for v, s in zip(decl.values, spans):
            if not v > 0:
                out.error(f"noise {decl.kind} must be > 0, not {E.format_number(v)}", s, code="E231",
                          hint="the noise is Gaussian with a positive standard deviation in every dimension")
            elif v > (MAX_NOISE_STD if decl.kind == "std" else MAX_NOISE_STD ** 2):
                # its square (the variance) and the kernel's sums must stay finite floats
                out.error(f"noise {decl.kind} {E.format_number(v)} is beyond the largest nnsynth computes with "
                          f"({'1e100' if decl.kind == 'std' else '1e200'})", s, code="E237",
                          hint="noise this wide is not a model of anything: check the units")
        if decl.is_list and len(decl.values) != n_states:
            out.error(f"noise lists one {decl.kind} per state: {n_states} states, {len(decl.values)} values",
                      decl.span, code="E232", hint=f"give {n_states} values, or one number for all states")
        return
    if decl.kind == "probability":
        if decl.is_list:
            out.error("cutoff probability takes one number (the tail mass dropped per dimension)", decl.span,
                      code="E235", hint="write e.g. 'cutoff probability 1e-3'")
            return
        v = decl.values[0]
        if not 0 < v < 1:
            out.error(f"cutoff probability must lie in (0, 1), not {E.format_number(v)}", spans[0], code="E233",
                      hint="it is the per-dimension tail mass dropped, e.g. 1e-3")
        return
    for v, s in zip(decl.values, spans):
        if not v > 0:
            out.error(f"cutoff radius must be > 0, not {E.format_number(v)}", s, code="E234")
    if decl.is_list and len(decl.values) != n_states:
        out.error(f"cutoff radius lists one radius per state: {n_states} states, {len(decl.values)} values",
                  decl.span, code="E236", hint=f"give {n_states} values, or one number for all states")


def _check_data_file(model_dir: Path, path: str, span: Span | None, required: list[str], what: str,
                     out: Collector) -> None:
    full = model_dir / path
    try:
        found = full.is_file()
    except OSError:  # a name too long for the file system, ...
        found = False
    if not found:
        out.error(f"{what} file not found: {path}", span, code="E240",
                  hint=f"paths are relative to the model file's folder ({model_dir or '.'})")
        return
    try:
        with full.open(newline="", encoding="utf-8-sig") as fh:  # a byte order mark is no part of the header
            header = next(csv.reader(fh), None)
    except (OSError, UnicodeDecodeError) as exc:
        out.error(f"cannot read {what} file {path}: {exc}", span, code="E242")
        return
    except csv.Error as exc:  # a field over csv's size limit (128 KiB), a NUL byte
        out.error(f"cannot read {what} file {path}, line 1: {exc}", span, code="E242",
                  hint="the first line is a header of column names, e.g. " + ",".join(required))
        return
    if not header:
        out.error(f"{what} file {path} is empty; it needs a header line", span, code="E242",
                  hint="columns: " + ",".join(required))
        return
    columns = [h.strip() for h in header]
    missing = [c for c in required if c not in columns]
    if missing:
        out.error(f"{what} file {path} lacks the column{'s' if len(missing) > 1 else ''} "
                  f"{', '.join(missing)}", span, code="E241",
                  hint="the header must name: " + ",".join(required))


def _largest(v: str | float | tuple[float, ...]) -> float:
    """The largest number of a checked int, seed or ints guide value."""
    return float(max(v)) if isinstance(v, tuple) else float(v)


def _check_guide(block: GuideBlock, model_dir: Path, columns: list[str], out: Collector) -> None:
    seen: dict[str, GuideEntry] = {}
    for e in block.entries:
        if e.key not in GUIDE_KEYS:
            out.error(f"unknown guide key '{e.key}'", e.key_span, code="E250",
                      hint=did_you_mean(e.key, GUIDE_KEYS, otherwise="keys: " + ", ".join(GUIDE_KEYS)))
            continue
        if e.key in seen:
            out.error(f"guide key '{e.key}' is given twice (first at {at_line(seen[e.key].span)})",
                      e.key_span, code="E252", hint="keep one")
            continue
        seen[e.key] = e
        kind, description = GUIDE_KEYS[e.key]
        v = e.value
        ok = {
            "path": isinstance(v, str) and not isinstance(v, Word),
            "word": isinstance(v, str) and str(v) in UPDATES,
            "int": isinstance(v, float) and v == int(v) and v >= 1,
            "seed": isinstance(v, float) and v == int(v) and v >= 0,
            "float": isinstance(v, float) and v > 0 and math.isfinite(v),
            "ints": isinstance(v, tuple) and len(v) > 0 and all(x == int(x) and x >= 1 for x in v),
        }[kind]
        cap = GUIDE_CAPS.get(e.key, MAX_GUIDE_COUNT)  # the command line's options share these caps
        if not ok:
            out.error(f"guide key '{e.key}' takes {description}", e.value_span, code="E251")
        elif kind in ("int", "seed", "ints") and _largest(v) > cap:
            out.error(f"guide key '{e.key}' takes at most {cap}, not "
                      f"{E.format_number(_largest(v))}", e.value_span, code="E107",
                      hint=f"guide counts are at most {MAX_GUIDE_COUNT} (10^6), a seed at most {MAX_SEED} (2^32 - 1)")
        elif kind == "path":
            _check_data_file(model_dir, str(v), e.value_span, columns, "expert", out)


def build_model(file: ModelFile) -> Model:
    """Check a parsed model file against the rules of docs/language.md; raise ModelError if any fails.
    Each rule is a short function below; every problem they find is reported at once, in file order."""
    out = Collector(ModelError)
    if file.name in RESERVED:
        out.error(f"'{file.name}' is a reserved word and cannot name a model", file.name_span, code="E201")
    constants = [d for d in file.declarations if isinstance(d, ConstDecl)]
    variables = [d for d in file.declarations if isinstance(d, VariableDecl)]
    states = [v for v in variables if v.role == "state"]
    inputs = [v for v in variables if v.role == "input"]
    _check_names(constants, variables, out)
    constant_values = _evaluate_constants(constants, variables, out)
    file, in_numbers = _resolve_numbers(file, constants, constant_values, variables, out)
    variables = [d for d in file.declarations if isinstance(d, VariableDecl)]
    states = [v for v in variables if v.role == "state"]
    inputs = [v for v in variables if v.role == "input"]
    _check_variables(file, states, inputs, variables, out)
    blocks = _single_blocks(file, out)
    state_names = [v.name for v in states]
    input_names = [u.name for u in inputs]
    expr_names = {**{k: "constant" for k in constant_values}, **{s: "state" for s in state_names},
                  **{u: "input" for u in input_names}}
    ordered = _ordered_equations(file, blocks.dynamics, states, set(input_names), constant_values, expr_names, out)
    _check_blocks(file, blocks, len(states), state_names, input_names, expr_names, out)
    out.raise_if_any()
    assert blocks.noise is not None  # E230 otherwise
    model = Model(
        name=file.name, states=tuple(_state_axis(v) for v in states), inputs=tuple(_input_axis(u) for u in inputs),
        dynamics=tuple(ordered), noise=_noise(blocks.noise, len(states)),
        cutoff=None if blocks.cutoff is None else _truncation(blocks.cutoff, len(states)),
        error=None if blocks.error is None else ErrorSource(
            file.source.directory / blocks.error.path, blocks.error.path, blocks.error.span, blocks.error.path_span),
        cost=None if blocks.cost is None else blocks.cost.expr,
        cost_tolerance=None if blocks.cost is None or blocks.cost.tolerance is None else blocks.cost.tolerance.value,
        cost_span=None if blocks.cost is None else blocks.cost.span,
        guide={} if blocks.guide is None else _guide_settings(blocks.guide, file.source.directory),
        constants=tuple(constants), source=file.source, constant_values=constant_values,
        guide_written=blocks.guide, number_names=frozenset(in_numbers),
    )
    return _with_warnings(model, out)


# ---------------------------------------------------------------------------------------------
# From declarations to the semantic model (each declaration already checked)


def _state_axis(v: VariableDecl) -> StateAxis:
    return StateAxis(v.name, v.lo, v.hi, grid_count(v), grid_step(v), v.span, v.name_span,
                     v.grid.value_span or v.grid.span, v.grid, periodic=v.periodic is not None)


def _input_axis(v: VariableDecl) -> InputAxis:
    return InputAxis(v.name, v.lo, v.hi, grid_count(v), grid_step(v), v.span, v.name_span,
                     v.grid.value_span or v.grid.span, v.grid)


def _per_state(decl: ValuesDecl, n_states: int) -> tuple[float, ...]:
    return tuple(float(v) for v in (decl.values if decl.is_list else decl.values * n_states))


def _noise(decl: ValuesDecl, n_states: int) -> Noise:
    values = _per_state(decl, n_states)
    return Noise(tuple(math.sqrt(v) for v in values) if decl.kind == "variance" else values, decl.span, decl)


def _guide_settings(block: GuideBlock, folder: Path) -> dict[str, Any]:
    """The guide block's keys with their values as the loop reads them (a path resolved against the
    model file's folder, counts as ints)."""
    out: dict[str, Any] = {}
    for e in block.entries:
        kind = GUIDE_KEYS[e.key][0]
        if kind == "path":
            out[e.key] = folder / str(e.value) if not Path(str(e.value)).is_absolute() else Path(str(e.value))
        elif kind in ("int", "seed"):
            out[e.key] = int(e.value)  # type: ignore[arg-type]
        elif kind == "ints":
            out[e.key] = tuple(int(v) for v in e.value)  # type: ignore[union-attr]
        elif kind == "word":
            out[e.key] = str(e.value)
        else:
            out[e.key] = float(e.value)  # type: ignore[arg-type]
    return out


def _truncation(decl: ValuesDecl, n_states: int) -> Truncation:
    if decl.kind == "radius":
        return RadiusCutoff(_per_state(decl, n_states), decl.span)
    return ProbabilityCutoff(float(decl.values[0]), decl.span)


def _check_names(constants: list[ConstDecl], variables: list[VariableDecl], out: Collector) -> None:
    """Reserved words, then uniqueness across const, state and input (in file order)."""
    declared: dict[str, ConstDecl | VariableDecl] = {}
    named: list[ConstDecl | VariableDecl] = [*constants, *variables]
    for d in sorted(named, key=lambda d: (d.span.line, d.span.column) if d.span is not None else (0, 0)):
        role = "constant" if isinstance(d, ConstDecl) else d.role
        if d.name in RESERVED:
            kind = "function name" if d.name in F.FUNCTIONS else "keyword"
            out.error(f"'{d.name}' is a {kind} and cannot name a {role}", d.name_span, code="E201",
                      hint=f"choose another name, e.g. '{d.name}_'")
        elif d.name in declared:
            first = declared[d.name]
            out.error(f"'{d.name}' is already declared ({at_line(first.span)})", d.name_span, code="E202",
                      hint="names are unique across const, state and input")
        else:
            declared[d.name] = d


def _check_variables(file: ModelFile, states: list[VariableDecl], inputs: list[VariableDecl],
                     variables: list[VariableDecl], out: Collector) -> None:
    """At least one state and one input; every grid well formed."""
    if not states:
        out.error(f"model '{file.name}' needs at least one state", file.name_span, code="E208",
                  hint="declare one: state x in [lo, hi] step s")
    if not inputs:
        out.error(f"model '{file.name}' needs at least one input", file.name_span, code="E208",
                  hint="declare one: input u in [lo, hi] step s")
    for v in variables:
        _check_grid(v, out)
        if v.role == "input" and v.periodic is not None:
            out.error(f"input '{v.name}' is declared periodic: only a state can wrap around", v.periodic,
                      code="E239", hint="drop `periodic` from the input; an input's grid is a set of points")


def builtin_constants(constants: Sequence[ConstDecl], variables: Sequence[VariableDecl]) -> dict[str, float]:
    """The built-in constants (``pi``) a model has: those it does not declare itself."""
    declared = {d.name for d in constants} | {v.name for v in variables}
    return {k: v for k, v in BUILTIN_CONSTANTS.items() if k not in declared}


def _evaluate_constants(constants: list[ConstDecl], variables: list[VariableDecl], out: Collector
                        ) -> dict[str, float]:
    """Each constant from numbers, built-in and earlier constants only, evaluated here, once."""
    constant_values: dict[str, float] = builtin_constants(constants, variables)
    # the constants with a value so far (kept as we go: no O(n^2))
    ok_names: dict[str, str] = {k: "constant" for k in constant_values}
    constant_names = {d.name for d in constants}
    var_names = {v.name for v in variables}
    for c in constants:
        before = len(out.errors)
        check_expression(c.expr, ok_names, out, context=f"constant '{c.name}'",
                         extra_hint=lambda n: (f"'{n}' is declared after '{c.name}'; constants may use only "
                                               "earlier constants" if n in constant_names and n != c.name
                                               and n not in constant_values else
                                               "constants may use numbers and earlier constants only, "
                                               "not states or inputs" if n in var_names else None))
        if len(out.errors) > before:
            continue
        value = float(to_numpy(c.expr, [], constant_values)())
        if not math.isfinite(value):
            out.error(f"constant '{c.name}' is not a finite number ({value})", c.expr.span, code="E225")
            continue
        if c.name not in constant_values:
            constant_values[c.name] = value
            ok_names[c.name] = "constant"
    return constant_values


def _resolve_numbers(file: ModelFile, constants: list[ConstDecl], constant_values: Mapping[str, float],
                     variables: list[VariableDecl], out: Collector) -> tuple[ModelFile, set[str]]:
    """The file with every number written as a constant expression (``[-pi, pi]``, ``step 2 * w``)
    replaced by its value, from numbers, functions and constants only (E220 at a state or input, E225
    where it is not finite). One that reads a constant in error is left out silently: that
    constant's own error says why; the check then stops before the bounds, so that no NaN is judged.
    Also the names the numbers read (a constant used only there is used)."""
    allowed = {**{d.name: "constant" for d in constants}, **{k: "constant" for k in constant_values}}
    var_names = {v.name for v in variables}
    unresolved = False
    read: set[str] = set()

    def hint(name: str, what: str) -> str | None:
        if name not in var_names:
            return None
        if what.startswith("the noise"):
            return ("noise is Gaussian with one constant standard deviation per state, a number or a list "
                    "[s1, s2]: state-dependent noise is not supported")
        return "a number may use numbers, constants and pi, not states or inputs"

    def value(n: Number, what: str) -> float:
        nonlocal unresolved
        if n.expr is None:
            return n.value
        read.update(E.names(n.expr))
        before = len(out.errors)
        check_expression(n.expr, allowed, out, context=what, extra_hint=lambda name: hint(name, what))
        if len(out.errors) > before or not E.names(n.expr) <= set(constant_values):
            unresolved = True
            return math.nan
        v = float(to_numpy(n.expr, [], constant_values)())
        if not math.isfinite(v):
            out.error(f"{what} is not a finite number ({v})", n.span, code="E225")
            unresolved = True
        return v

    decls: list[Any] = []
    for d in file.declarations:
        if isinstance(d, VariableDecl) and (d.bound_exprs is not None or d.grid.expr is not None):
            where = f"{d.role} '{d.name}'"
            lo, hi = d.bound_exprs if d.bound_exprs is not None else (Number(d.lo), Number(d.hi))
            written = Number(d.grid.value, d.grid.value_span, d.grid.expr)
            grid = d.grid if d.grid.expr is None else dataclasses.replace(
                d.grid, value=value(written, f"the {d.grid.kind} of {where}"), expr=None)
            d = dataclasses.replace(d, lo=value(lo, f"the lower bound of {where}"),
                                    hi=value(hi, f"the upper bound of {where}"), grid=grid, bound_exprs=None)
        elif isinstance(d, CostDecl) and d.tolerance is not None and d.tolerance.expr is not None:
            d = dataclasses.replace(d, tolerance=Number(value(d.tolerance, "the cost's tolerance"), d.tolerance.span))
        elif isinstance(d, ValuesDecl) and d.numbers is not None:
            d = dataclasses.replace(d, values=tuple(value(n, f"the {d.keyword} value") for n in d.numbers),
                                    numbers=None)
        decls.append(d)
    if unresolved:
        out.raise_if_any()
    return dataclasses.replace(file, declarations=tuple(decls)), read


@dataclass(frozen=True)
class _Blocks:
    """The declarations a model has at most one of (the first, when a second is reported)."""

    dynamics: DynamicsBlock | None
    noise: ValuesDecl | None
    cutoff: ValuesDecl | None
    error: ErrorDecl | None
    cost: CostDecl | None
    guide: GuideBlock | None


def _single_blocks(file: ModelFile, out: Collector) -> _Blocks:
    d = file.declarations
    return _Blocks(
        _first_and_duplicates([x for x in d if isinstance(x, DynamicsBlock)], "the dynamics block", out),
        _first_and_duplicates([x for x in d if isinstance(x, ValuesDecl) and x.keyword == "noise"], "noise", out),
        _first_and_duplicates([x for x in d if isinstance(x, ValuesDecl) and x.keyword == "cutoff"], "cutoff", out),
        _first_and_duplicates([x for x in d if isinstance(x, ErrorDecl)], "error gp", out),
        _first_and_duplicates([x for x in d if isinstance(x, CostDecl)], "cost", out),
        _first_and_duplicates([x for x in d if isinstance(x, GuideBlock)], "the guide block", out))


def _ordered_equations(file: ModelFile, block: DynamicsBlock | None, states: list[VariableDecl],
                       input_set: set[str], constant_values: Mapping[str, float], expr_names: Mapping[str, str],
                       out: Collector) -> list[Equation]:
    """Exactly one dynamics equation per state, in the order of the states."""
    state_names = [s.name for s in states]
    if block is None:
        out.error(f"model '{file.name}' has no dynamics block", file.name_span, code="E210",
                  hint="add: dynamics { " + " ".join(f"{s}' = ..." for s in state_names) + " }")
        return []
    by_target: dict[str, Equation] = {}
    for eq in block.equations:
        if eq.target in by_target:
            out.error(f"'{eq.target}' has two equations (first at {at_line(by_target[eq.target].span)})",
                      eq.target_span, code="E215", hint="keep one")
            continue
        if eq.target not in set(state_names):
            if eq.target in input_set or eq.target in constant_values:
                what = "an input" if eq.target in input_set else "a constant"
                out.error(f"'{eq.target}' is {what}; only states have equations", eq.target_span, code="E214")
            else:
                out.error(f"equation for undeclared state '{eq.target}'", eq.target_span, code="E213",
                          hint=suggest_name(out, eq.target, state_names, otherwise="states: " + listing(state_names)))
            continue
        by_target[eq.target] = eq
        check_expression(eq.expr, expr_names, out, context=f"the equation of {eq.target}'")
    ordered = []
    for s in states:
        if s.name not in by_target:
            out.error(f"state '{s.name}' has no dynamics equation", block.span, code="E212",
                      hint=f"add {s.name}' = ... to the dynamics block")
        else:
            ordered.append(by_target[s.name])
    return ordered


def _check_blocks(file: ModelFile, blocks: _Blocks, n_states: int, state_names: list[str], input_names: list[str],
                  expr_names: Mapping[str, str], out: Collector) -> None:
    """Noise (required), cutoff, cost, the GP error's data file and the guide block."""
    if blocks.noise is None:
        out.error(f"model '{file.name}' has no noise declaration", file.name_span, code="E230",
                  hint="add e.g.: noise gaussian std 0.1   (one number, or a list with one per state)")
    else:
        _check_values(blocks.noise, n_states, out)
    if blocks.cutoff is not None:
        _check_values(blocks.cutoff, n_states, out)
    if blocks.cost is not None:
        check_expression(blocks.cost.expr, expr_names, out, context="the cost")
        tol = blocks.cost.tolerance
        if tol is not None and not 0 <= tol.value < 1:
            out.error(f"the cost's tolerance {tol.value:g} is not in [0, 1)", tol.span, code="E238",
                      hint="the tolerance is how much satisfaction probability the cost may cost, e.g. "
                           "`tolerance 0.01`; 0 keeps only the actions of the best value")
    model_dir = file.source.directory
    if blocks.error is not None:
        _check_data_file(model_dir, blocks.error.path, blocks.error.path_span,
                         state_names + input_names + [f"g_{s}" for s in state_names], "GP error", out)
    if blocks.guide is not None:
        _check_guide(blocks.guide, model_dir, ["traj", "t"] + state_names + input_names, out)


def check_semantics(model: Model, out: Collector) -> None:
    """The language's rules on a semantic model (one built in Python): names, axes, one equation per
    state over declared names, noise and truncation per state. Long: the rules one after another,
    each with the code a model file breaking it gets."""
    for what, group in (("state", model.states), ("input", model.inputs)):
        if not group:
            out.error(f"model '{model.name}' needs at least one {what}", None, code="E208")
    seen: set[str] = set(model.constant_values)
    for a in model.axes:
        if a.name in RESERVED:
            out.error(f"'{a.name}' is a keyword or function name and cannot name a variable", a.name_span,
                      code="E201")
        elif a.name in seen:
            out.error(f"'{a.name}' is already declared", a.name_span, code="E202",
                      hint="names are unique across const, state and input")
        seen.add(a.name)
        what, least, most = ("state", 1, MAX_COUNT) if isinstance(a, StateAxis) else ("input", 2, MAX_INPUT_POINTS)
        if not (math.isfinite(a.lo) and math.isfinite(a.hi) and a.lo < a.hi):
            out.error(f"{what} '{a.name}': [{_num(a.lo)}, {_num(a.hi)}] is not a finite range with lo < hi",
                      a.span, code="E203")
        elif not least <= a.count <= most:
            out.error(f"{what} '{a.name}' has {a.count} {'cells' if what == 'state' else 'points'}", a.span,
                      code="E206", hint=f"at least {least}, at most {most}")
        else:
            intervals = a.count if what == "state" else a.count - 1
            if not abs(a.step * intervals - (a.hi - a.lo)) <= GRID_TOLERANCE * (a.hi - a.lo):
                out.error(f"{what} '{a.name}': step {_num(a.step)} x {intervals} is not hi - lo = "
                          f"{_num(a.hi - a.lo)}", a.span, code="E205",
                          hint=f"use {what.capitalize()}Axis.uniform(name, lo, hi, count)")
    names = {**{k: "constant" for k in model.constant_values}, **{a: "state" for a in model.state_names},
             **{u: "input" for u in model.input_names}}
    targets = [eq.target for eq in model.dynamics]
    if targets != list(model.state_names):
        out.error(f"the dynamics give {', '.join(targets) or 'no'} equations; one per state is needed, in the "
                  f"states' order ({', '.join(model.state_names)})", None, code="E212")
    for eq in model.dynamics:
        check_expression(eq.expr, names, out, context=f"the equation of {eq.target}'")
    if model.cost is not None:
        check_expression(model.cost, names, out, context="the cost")
    if model.cost_tolerance is not None and not 0 <= model.cost_tolerance < 1:
        out.error(f"the cost's tolerance {model.cost_tolerance:g} is not in [0, 1)", None, code="E238")
    n = len(model.states)
    if len(model.noise.std) != n:
        out.error(f"noise lists one std per state: {n} states, {len(model.noise.std)} values", model.noise.span,
                  code="E232")
    if not all(0 < v <= MAX_NOISE_STD for v in model.noise.std):
        out.error(f"noise std must lie in (0, 1e100], not {list(model.noise.std)}", model.noise.span, code="E231")
    cut = model.cutoff
    if isinstance(cut, ProbabilityCutoff) and not 0 < cut.probability < 1:
        out.error(f"cutoff probability must lie in (0, 1), not {_num(cut.probability)}", cut.span, code="E233")
    elif isinstance(cut, RadiusCutoff):
        if not all(r > 0 for r in cut.radii):
            out.error(f"cutoff radius must be > 0, not {list(cut.radii)}", cut.span, code="E234")
        if len(cut.radii) != n:
            out.error(f"cutoff radius lists one radius per state: {n} states, {len(cut.radii)} values", cut.span,
                      code="E236")


def _with_warnings(model: Model, out: Collector) -> Model:
    """Warnings about a valid model: unused inputs and constants, expressions that may leave their
    domain somewhere in X x U (interval arithmetic over the whole box)."""
    in_dynamics: set[str] = set().union(*(E.names(eq.expr) for eq in model.dynamics))
    used = in_dynamics.union(*(E.names(c.expr) for c in model.constants)) | model.number_names
    if model.cost is not None:
        used |= E.names(model.cost)
    for u in model.inputs:
        if u.name not in in_dynamics:
            out.warn(f"input '{u.name}' does not appear in the dynamics", u.name_span, code="W201",
                     hint="it cannot influence the system")
    for c in model.constants:
        if c.name not in used:
            out.warn(f"constant '{c.name}' is never used", c.name_span, code="W202")
    box = {v.name: Interval.of(v.lo, v.hi) for v in model.axes}
    exprs = [(eq.expr, f"{eq.target}'") for eq in model.dynamics]
    if model.cost is not None:
        exprs.append((model.cost, "the cost"))
    for e, where in exprs:
        try:
            enclose(e, box, model.constant_values)
        except DomainError as exc:
            out.warn(f"{where} may be undefined somewhere in the state and input space: {exc.message}",
                     exc.span, code="W401", hint=exc.hint)
    return dataclasses.replace(model, warnings=tuple(out.warnings))


def load_model(path: str | Path) -> Model:
    """Read, parse and check a model file. Raises a Diagnostic subclass on any problem."""
    return build_model(parse_model_source(Source.read(path)))


def model_from_text(text: str, path: str = "<model>") -> Model:
    """Parse and check model source given as a string (``path`` names it in messages)."""
    return build_model(parse_model_source(Source(path, text)))


# ---------------------------------------------------------------------------------------------
# Printing


def _num(v: float) -> str:
    return E.format_number(v)


def _values(decl: ValuesDecl) -> str:
    if decl.is_list:
        return "[" + ", ".join(_num(v) for v in decl.values) + "]"
    return _num(decl.values[0])


def _guide_value(v: Any) -> str:
    if isinstance(v, Word) or v in UPDATES:
        return str(v)
    if isinstance(v, str):
        return f'"{v}"'
    if isinstance(v, tuple):
        return "[" + ", ".join(_num(x) for x in v) + "]"
    return _num(v)


def format_model(model: Model, *, annotate: bool = False) -> str:
    """Source text of the model; ``annotate`` adds comments with grid sizes (still parseable)."""
    lines = [f"model {model.name}", ""]
    if model.constants:
        lines += [f"const {c.name} = {E.to_source(c.expr)}" for c in model.constants] + [""]
    for role, group in (("state", model.states), ("input", model.inputs)):
        for a in group:
            default = f"cells {a.count}" if role == "state" else f"points {a.count}"
            grid = f"{a.written.kind} {_num(a.written.value)}" if a.written is not None else default
            text = f"{role} {a.name} in [{_num(a.lo)}, {_num(a.hi)}] {grid}"
            if getattr(a, "periodic", False):
                text += " periodic"
            if annotate:
                text += (f"    # {a.count} cells of width {a.step:.6g}" if role == "state"
                         else f"    # {a.count} points, spacing {a.step:.6g}")
            lines.append(text)
        lines.append("")
    lines.append("dynamics {")
    lines += [f"  {eq.target}' = {E.to_source(eq.expr)}" for eq in model.dynamics]
    lines += ["}", ""]
    written = model.noise.written
    lines.append(f"noise gaussian {written.kind} {_values(written)}" if written is not None else
                 f"noise gaussian std [{', '.join(_num(v) for v in model.noise.std)}]")
    cut = model.cutoff
    if isinstance(cut, ProbabilityCutoff):
        lines.append(f"cutoff probability {_num(cut.probability)}")
    elif isinstance(cut, RadiusCutoff):
        lines.append(f"cutoff radius [{', '.join(_num(r) for r in cut.radii)}]")
    elif annotate:
        lines.append(f"# cutoff probability {_num(DEFAULT_CUTOFF_PROBABILITY)} (the default)")
    if model.error is not None:
        lines.append(f'error gp "{model.error.written if model.error.written is not None else model.error.path}"')
    if model.cost is not None:
        tolerance = "" if model.cost_tolerance is None else f" tolerance {_num(model.cost_tolerance)}"
        lines.append(f"cost {E.to_source(model.cost)}{tolerance}")
    if model.guide_written is not None:  # as the file wrote it (a path relative to its folder)
        lines += ["", "guide {"] + [f"  {e.key} {_guide_value(e.value)}" for e in model.guide_written.entries] + ["}"]
    elif model.guide:
        lines += ["", "guide {"] + [f"  {k} {_guide_value(str(v) if isinstance(v, Path) else v)}"
                                    for k, v in model.guide.items()] + ["}"]
    return "\n".join(lines).rstrip() + "\n"
