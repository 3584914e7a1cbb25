"""The specification stage: a parsed ``.ltl`` file resolved against its model.

:func:`load_spec` returns a :class:`Spec` — regions as conjunctions of half-spaces over the model's
states, the formula, the horizon, the init set and the threshold — or raises a
:class:`~nnsynth_spec.diagnostics.SpecError` (with every other problem of the file attached).
:func:`format_spec` writes it back as source text that parses to an equal spec.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from . import expr as E
from . import formula as L
from . import functions as F
from .diagnostics import Collector, DiagnosticWarning, Source, Span, SpecError, at_line
from .model import Model, check_expression, listing, suggest_name
from .numeric import to_numpy
from .syntax import (
    MAX_COUNT,
    BoxConstraint,
    Constraint,
    HorizonDecl,
    InitDecl,
    ProbabilityDecl,
    RegionDecl,
    RequireDecl,
    SpecFile,
    parse_spec_source,
)

KEYWORDS = frozenset({"region", "in", "horizon", "init", "require", "probability", "everywhere"})
RESERVED = KEYWORDS | L.RESERVED | frozenset(F.FUNCTIONS)


@dataclass(frozen=True)
class HalfSpace:
    """``coefficients · x <= bound`` (``<`` when strict) over the model's states, in state order."""

    coefficients: tuple[float, ...]
    bound: float
    strict: bool = False

    def holds(self, x: np.ndarray) -> np.ndarray:
        lhs = np.asarray(x, dtype=np.float64) @ np.asarray(self.coefficients)
        return np.asarray(lhs < self.bound if self.strict else lhs <= self.bound)


@dataclass(frozen=True)
class Region:
    """A named conjunction of box and affine constraints: a convex polytope of the state space."""

    name: str
    constraints: tuple[Constraint, ...]
    halfspaces: tuple[HalfSpace, ...] = field(compare=False, repr=False, default=())
    span: Span | None = field(default=None, compare=False, repr=False)

    @property
    def is_box(self) -> bool:
        return all(isinstance(c, BoxConstraint) for c in self.constraints)

    def contains(self, x: np.ndarray) -> np.ndarray:
        """Membership of points x of shape (..., n)."""
        x = np.asarray(x, dtype=np.float64)
        inside = np.ones(x.shape[:-1], dtype=bool)
        for h in self.halfspaces:
            inside &= h.holds(x)
        return inside


@dataclass(frozen=True)
class Threshold:
    """``probability >= p`` on the average over init, or from every init cell (``everywhere``)."""

    p: float
    everywhere: bool = False


@dataclass(frozen=True)
class Spec:
    """A validated specification. ``horizon`` is the resolved H (the trace is x_0 .. x_H)."""

    regions: tuple[Region, ...]
    formula: L.Formula
    horizon: int
    horizon_declared: bool
    init: L.Formula | None
    threshold: Threshold
    state_names: tuple[str, ...]
    source: Source | None = field(default=None, compare=False, repr=False)
    warnings: tuple[DiagnosticWarning, ...] = field(default=(), compare=False, repr=False)
    # where the horizon's number is written (None: no horizon line); messages about its size point here
    horizon_span: Span | None = field(default=None, compare=False, repr=False)

    @property
    def region_names(self) -> tuple[str, ...]:
        return tuple(r.name for r in self.regions)

    def region(self, name: str) -> Region:
        for r in self.regions:
            if r.name == name:
                return r
        raise KeyError(name)

    @property
    def depth(self) -> int | None:
        return L.bounded_depth(self.formula)

    def __str__(self) -> str:
        return format_spec(self)


# ---------------------------------------------------------------------------------------------
# Affine forms of region constraints


class _NotAffine(Exception):
    def __init__(self, node: E.Expr, why: str) -> None:
        self.node, self.why = node, why


def affine_form(expr: E.Expr, states: Sequence[str]) -> tuple[np.ndarray, float]:
    """``expr`` as ``c · x + d`` over ``states``; raises _NotAffine at the first offending node."""
    n = len(states)
    index = {s: i for i, s in enumerate(states)}

    def const(v: float) -> tuple[np.ndarray, float]:
        return np.zeros(n), float(v)

    def go(e: E.Expr) -> tuple[np.ndarray, float]:
        if isinstance(e, E.Num):
            return const(e.value)
        if isinstance(e, E.Name):
            c = np.zeros(n)
            c[index[e.id]] = 1.0
            return c, 0.0
        if isinstance(e, E.Neg):
            c, d = go(e.arg)
            return -c, -d
        if isinstance(e, E.BinOp):
            (ca, da), (cb, db) = go(e.left), go(e.right)
            a_const, b_const = not ca.any(), not cb.any()
            if e.op == "+":
                return ca + cb, da + db
            if e.op == "-":
                return ca - cb, da - db
            if e.op == "*":
                if a_const:
                    return da * cb, da * db
                if b_const:
                    return db * ca, db * da
                raise _NotAffine(e, "a product of two terms that both depend on the state")
            if e.op == "/":
                if not b_const:
                    raise _NotAffine(e, "a division by a term that depends on the state")
                if db == 0:
                    raise _NotAffine(e, "a division by 0")
                return ca / db, da / db
            if a_const and b_const:
                with np.errstate(all="ignore"):
                    v = float(np.power(da, db))
                if not math.isfinite(v):
                    raise _NotAffine(e, "a power that is not a finite number")
                return const(v)
            raise _NotAffine(e, "a power of a term that depends on the state")
        if isinstance(e, E.Call):
            parts = [go(a) for a in e.args]
            if any(c.any() for c, _ in parts):
                raise _NotAffine(e, f"{e.func}(...) of a term that depends on the state")
            # the arguments' folded values: an argument such as 0 * x2 names a state yet is constant
            v = float(to_numpy(E.Call(e.func, tuple(E.Num(d) for _, d in parts)), [])())
            if not math.isfinite(v):
                raise _NotAffine(e, "a function value that is not a finite number")
            return const(v)
        raise TypeError(f"not an expression: {e!r}")

    with np.errstate(all="ignore"):  # an overflow gives inf, which _halfspaces refuses (E306)
        return go(expr)


def _halfspaces(region: RegionDecl, states: Sequence[str], out: Collector,
                index: dict[str, int] | None = None) -> tuple[HalfSpace, ...]:
    n = len(states)
    index = index if index is not None else {s: i for i, s in enumerate(states)}
    result: list[HalfSpace] = []
    for c in region.constraints:
        if isinstance(c, BoxConstraint):
            lo = np.zeros(n)
            i = index[c.state]
            lo[i] = -1.0
            hi = np.zeros(n)
            hi[i] = 1.0
            result += [HalfSpace(tuple(lo), -c.lo), HalfSpace(tuple(hi), c.hi)]
            continue
        try:
            (cl, dl), (cr, dr) = affine_form(c.left, states), affine_form(c.right, states)
        except _NotAffine as exc:
            out.error(f"region '{region.name}' is not a box or half-space: '{E.to_source(exc.node)}' is "
                      f"{exc.why}", exc.node.span, code="E306",
                      hint="regions are conjunctions of 'x in [lo, hi]' and affine constraints a*x + b*y <= c")
            continue
        with np.errstate(all="ignore"):
            coeffs, bound = cl - cr, dr - dl
        if not (np.all(np.isfinite(coeffs)) and math.isfinite(bound)):
            out.error(f"a constraint of region '{region.name}' has a coefficient or a bound that is not a finite "
                      "number", c.span, code="E306",
                      hint="the numbers of an affine constraint must stay below about 1.8e308")
            continue
        if c.op in (">=", ">"):
            coeffs, bound = -coeffs, -bound
        if not coeffs.any():
            out.error(f"this constraint of region '{region.name}' does not depend on any state", c.span,
                      code="E307", hint="a constraint compares an affine expression of the states with a number")
            continue
        result.append(HalfSpace(tuple(float(v) + 0.0 for v in coeffs), float(bound) + 0.0, c.op in ("<", ">")))
    return tuple(result)


# ---------------------------------------------------------------------------------------------
# The checks


def _check_formula_atoms(f: L.Formula, regions: Sequence[str], out: Collector, where: str) -> None:
    known = set(regions)

    def visit(g: L.Formula) -> None:
        if isinstance(g, L.Atom) and g.name not in known:
            out.error(f"unknown region '{g.name}' in {where}", g.span, code="E310",
                      hint=suggest_name(out, g.name, regions, otherwise=(
                          "regions: " + listing(regions) if regions else
                          "declare it first: region NAME = x in [lo, hi]")))

    L.walk(f, visit)


def _single(items: list[Any], what: str, out: Collector) -> Any:
    for d in items[1:]:
        out.error(f"{what} is given twice (first at {at_line(items[0].span)})", d.span, code="E318",
                  hint="keep one")
    return items[0] if items else None


def build_spec(file: SpecFile, model: Model) -> Spec:
    """Check a parsed spec file against its model; raise SpecError if any rule fails. Each rule is a
    short function below; every problem they find is reported at once, in file order."""
    out = Collector(SpecError)
    region_decls = [d for d in file.items if isinstance(d, RegionDecl)]
    regions = _regions(region_decls, model, out)
    region_names = [r.name for r in region_decls]
    horizon = _single([d for d in file.items if isinstance(d, HorizonDecl)], "horizon", out)
    init = _single([d for d in file.items if isinstance(d, InitDecl)], "init", out)
    require = _single([d for d in file.items if isinstance(d, RequireDecl)], "require", out)
    probability = _single([d for d in file.items if isinstance(d, ProbabilityDecl)], "probability", out)
    _check_statements(file.source, region_names, init, require, probability, out)
    resolved_horizon = _horizon(horizon, require, out)
    out.raise_if_any()
    assert require is not None and probability is not None  # E316 and E317 otherwise

    used = L.atoms(require.formula) | (L.atoms(init.formula) if init is not None else set())
    for region in regions:
        if region.name not in used:
            out.warn(f"region '{region.name}' is not used by the formula or init", region.span, code="W301")

    return Spec(
        regions=tuple(regions), formula=require.formula, horizon=resolved_horizon,
        horizon_declared=horizon is not None, init=init.formula if init is not None else None,
        threshold=Threshold(probability.value, probability.everywhere), state_names=tuple(model.state_names),
        source=file.source, warnings=tuple(out.warnings),
        horizon_span=horizon.value_span if horizon is not None else None,
    )


def _regions(region_decls: list[RegionDecl], model: Model, out: Collector) -> list[Region]:
    """Each region: a free name, constraints over states only, non-empty intervals; as half-spaces."""
    states = list(model.state_names)
    inputs = set(model.input_names)
    state_kinds = {s: "state" for s in states}
    state_index = {s: i for i, s in enumerate(states)}
    state_decls = {s.name: s for s in model.states}
    regions: list[Region] = []
    seen: dict[str, RegionDecl] = {}
    for r in region_decls:
        if r.name in RESERVED:
            kind = ("a temporal operator" if r.name in L.RESERVED - {"true", "false"} else
                    "a Boolean constant" if r.name in ("true", "false") else
                    "a function name" if r.name in F.FUNCTIONS else "a keyword")
            out.error(f"'{r.name}' is {kind} and cannot name a region", r.name_span, code="E301",
                      hint=f"choose another name, e.g. '{r.name.lower()}_region'")
            continue
        if r.name in seen:
            out.error(f"region '{r.name}' is already declared ({at_line(seen[r.name].span)})", r.name_span,
                      code="E302", hint="region names are unique")
            continue
        seen[r.name] = r
        before = len(out.errors)
        for c in r.constraints:
            if isinstance(c, BoxConstraint):
                if c.state not in state_kinds:
                    _unknown_state(c.state, c.state_span, states, inputs, model, out)
                elif not c.lo < c.hi:
                    wraps = any(s.name == c.state and s.periodic for s in model.states)
                    out.error(f"empty interval [{E.format_number(c.lo)}, {E.format_number(c.hi)}] for "
                              f"'{c.state}' in region '{r.name}'", c.span, code="E305",
                              hint=(f"'{c.state}' is periodic, but a region is one box: for an interval across "
                                    f"its ends write two regions, e.g. {r.name}_a = {c.state} in "
                                    f"[{E.format_number(c.lo)}, hi] and {r.name}_b = {c.state} in "
                                    f"[lo, {E.format_number(c.hi)}], and ({r.name}_a | {r.name}_b) in the formula")
                              if wraps else "the lower bound must be below the upper")
            else:
                for side in (c.left, c.right):
                    check_expression(side, state_kinds, out, context=f"region '{r.name}'",
                                     extra_hint=lambda n: _state_hint(n, inputs, model))
        if len(out.errors) > before:
            continue
        hs = _halfspaces(r, states, out, state_index)
        if len(out.errors) > before:
            continue
        regions.append(Region(r.name, r.constraints, hs, r.span))
        _warn_outside(regions[-1], model, out, state_decls)
    return regions


def _check_statements(source: Source, region_names: list[str], init: InitDecl | None, require: RequireDecl | None,
                      probability: ProbabilityDecl | None, out: Collector) -> None:
    """A formula over declared regions; an init without temporal operators; a probability in [0, 1]."""
    if require is None:
        out.error("the specification has no formula", Span.at_end(source), code="E316",
                  hint="add e.g.: require !obst U[0,16] goal")
    else:
        _check_formula_atoms(require.formula, region_names, out, "the formula")
    if init is not None:
        _check_formula_atoms(init.formula, region_names, out, "init")
        temporal = L.first_temporal(init.formula)
        if temporal is not None:
            out.error("init selects cells and cannot use temporal operators", temporal.span, code="E311",
                      hint="write a Boolean combination of regions, e.g. init !goal & !obst")
    if probability is None:
        out.error("the specification has no probability threshold", Span.at_end(source), code="E317",
                  hint="add e.g.: probability >= 0.9")
    elif not 0 <= probability.value <= 1:
        out.error(f"a probability lies in [0, 1], not {E.format_number(probability.value)}",
                  probability.value_span, code="E315", hint="write e.g. probability >= 0.9")


def _horizon(horizon: HorizonDecl | None, require: RequireDecl | None, out: Collector) -> int:
    """The horizon: as declared (a whole number no shorter than the formula's windows reach), or
    the formula's bounded depth."""
    depth = L.bounded_depth(require.formula) if require is not None else 0
    if horizon is None:
        if require is not None and depth is None:
            out.error("the formula has an unbounded temporal operator, so the horizon must be given",
                      require.span, code="E314",
                      hint="add 'horizon N' (the trace is x_0 .. x_N), or bound every operator: F[0,N]")
            return 0
        return depth if require is not None and depth is not None else 0
    h = horizon.value
    if h != int(h) or h < 0:
        out.error(f"the horizon is a whole number of steps >= 0, not {E.format_number(h)}",
                  horizon.value_span, code="E312")
        return 0
    if h > MAX_COUNT:
        out.error(f"the horizon {E.format_number(h)} exceeds the largest number of steps, {MAX_COUNT}",
                  horizon.value_span, code="E107", hint=f"steps, bounds and horizons are at most {MAX_COUNT} (10^6)")
        return 0
    resolved = int(h)
    # one rule for every formula: no bounded window may be cut by the end of the trace
    needed = L.required_horizon(require.formula) if require is not None else 0
    if resolved < needed:
        what = (f"the formula's bounded depth {depth}" if depth is not None else
                f"step {needed}, which the formula's bounded windows reach")
        out.error(f"horizon {resolved} is shorter than {what}", horizon.value_span, code="E313",
                  hint=f"use horizon {needed} or more" + (
                      ", or drop the line (it defaults to the depth)" if depth is not None else ""))
    return resolved


def _state_hint(name: str, inputs: set[str], model: Model) -> str | None:
    if name in inputs:
        return f"'{name}' is an input; regions are sets of states ({listing(model.state_names)})"
    if name in model.constant_values:
        return f"'{name}' is a constant of the model; regions use numbers and states only"
    return None


def _unknown_state(name: str, span: Span | None, states: list[str], inputs: set[str], model: Model,
                   out: Collector) -> None:
    hint = _state_hint(name, inputs, model) or suggest_name(
        out, name, states, otherwise=f"the states of model {model.name}: {listing(states)}")
    out.error(f"unknown state '{name}' (model {model.name})", span, code="E303", hint=hint)


def _warn_outside(region: Region, model: Model, out: Collector, by_name: dict[str, Any] | None = None) -> None:
    """Warn about a box region that misses the state space entirely (a likely unit mistake)."""
    by_name = by_name if by_name is not None else {s.name: s for s in model.states}
    for c in region.constraints:
        if isinstance(c, BoxConstraint):
            s = by_name[c.state]
            if c.hi <= s.lo or c.lo >= s.hi:
                out.warn(f"region '{region.name}': '{c.state}' in [{E.format_number(c.lo)}, "
                         f"{E.format_number(c.hi)}] lies outside the state space [{E.format_number(s.lo)}, "
                         f"{E.format_number(s.hi)}]", c.span, code="W302",
                         hint="no cell of the grid can be inside this region")


def load_spec(path: str | Path, model: Model) -> Spec:
    """Read, parse and check a spec file against ``model``. Raises a Diagnostic subclass."""
    return build_spec(parse_spec_source(Source.read(path)), model)


def spec_from_text(text: str, model: Model, path: str = "<spec>") -> Spec:
    return build_spec(parse_spec_source(Source(path, text)), model)


# ---------------------------------------------------------------------------------------------
# Printing


def _constraint_source(c: Constraint) -> str:
    if isinstance(c, BoxConstraint):
        return f"{c.state} in [{E.format_number(c.lo)}, {E.format_number(c.hi)}]"
    return f"{E.to_source(c.left)} {c.op} {E.to_source(c.right)}"


def format_spec(spec: Spec) -> str:
    """Source text of the spec, parseable back to an equal spec."""
    lines = [f"region {r.name} = " + " & ".join(_constraint_source(c) for c in r.constraints)
             for r in spec.regions]
    if lines:
        lines.append("")
    if spec.horizon_declared:
        lines.append(f"horizon {spec.horizon}")
    if spec.init is not None:
        lines.append(f"init {L.to_source(spec.init)}")
    lines.append(f"require {L.to_source(spec.formula)}")
    everywhere = " everywhere" if spec.threshold.everywhere else ""
    lines.append(f"probability >= {E.format_number(spec.threshold.p)}{everywhere}")
    return "\n".join(lines) + "\n"
