"""The syntax layer: Lark grammars in, frozen dataclasses with source spans out.

No Lark ``Tree`` leaves this module. Syntax errors become :class:`SyntaxDiagnostic` with the
position, the source line, a caret and — for the mistakes people make most — a hint. The checks of
meaning (declared names, grids, noise, ...) are the next stage's: :mod:`nnsynth_spec.model` and
:mod:`nnsynth_spec.spec`.
"""

from __future__ import annotations

import functools
import math
import unicodedata
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Union

from lark import Lark, Token, Transformer, Tree, v_args
from lark.exceptions import UnexpectedCharacters, UnexpectedEOF, UnexpectedInput, VisitError
from lark.lexer import PatternStr
from lark.visitors import Discard

from . import expr as E
from . import formula as L
from .diagnostics import Diagnostic, Source, Span, SyntaxDiagnostic, suggest

# ---------------------------------------------------------------------------------------------
# Limits (docs/language.md, "Limits")

# The most levels an expression or a formula may nest (E106): a number, name or atom is level 1,
# every operator, function call, '-' or '!' one more than its deepest operand, X[k] k more (it is k
# nested X). The parser and the builder do not recurse, but much after them does (simplification,
# derivatives, compiled closures, printing, the automaton's progression). Measured on full exhaustive
# runs (nnsynth-check M S --exhaustive --mc 100 --refine 1) at exactly this depth, the deepest Python
# stack is about 410 frames (the automaton's progression of F[0,1] F[0,1] ... a, four frames a
# level) and 310 for the margin's derivative of x1 / (x2^2 + 1) / ... (three times deeper than the
# expression, simplified recursively); most shapes stay near 215. Python's default limit is 1000.
MAX_NESTING = 100
# The largest whole number of steps, cells or points, or guide count a file may write (E107).
MAX_COUNT = 10**6


# ---------------------------------------------------------------------------------------------
# Declarations of the two file kinds. Spans never take part in equality.


def _span() -> Any:
    return field(default=None, compare=False, repr=False)


@dataclass(frozen=True)
class Number:
    """A number with where it was written: a literal, or a constant expression (``expr``: ``-pi``,
    ``2 * w``) whose value the model's check computes once the constants are known (NaN until then)."""

    value: float
    span: Span | None = _span()
    expr: E.Expr | None = None


@dataclass(frozen=True)
class ConstDecl:
    name: str
    expr: E.Expr
    span: Span | None = _span()
    name_span: Span | None = _span()


@dataclass(frozen=True)
class GridSpec:
    """How a variable's grid was written: ``step 0.5``, ``cells 40`` or ``points 21``."""

    kind: str
    value: float
    span: Span | None = _span()
    value_span: Span | None = _span()
    expr: E.Expr | None = field(default=None, compare=False)  # a constant expression, until resolved


@dataclass(frozen=True)
class VariableDecl:
    """``state NAME in [lo, hi] grid`` or ``input NAME in [lo, hi] grid``."""

    role: str
    name: str
    lo: float
    hi: float
    grid: GridSpec
    span: Span | None = _span()
    name_span: Span | None = _span()
    range_span: Span | None = _span()
    # the bounds written as constant expressions (lo, hi; None: a literal), until the model resolves them
    bound_exprs: tuple[Number, Number] | None = field(default=None, compare=False, repr=False)
    periodic: Span | None = _span()  # where ``periodic`` was written (None: not periodic)


@dataclass(frozen=True)
class Equation:
    target: str
    expr: E.Expr
    span: Span | None = _span()
    target_span: Span | None = _span()


@dataclass(frozen=True)
class DynamicsBlock:
    equations: tuple[Equation, ...]
    span: Span | None = _span()


@dataclass(frozen=True)
class ValuesDecl:
    """``noise gaussian std|variance V`` or ``cutoff probability|radius V``; V one number or a list."""

    keyword: str
    kind: str
    values: tuple[float, ...]
    is_list: bool
    span: Span | None = _span()
    value_spans: tuple[Span, ...] = field(default=(), compare=False, repr=False)
    # the values written as constant expressions, until the model resolves them (None: all literals)
    numbers: tuple[Number, ...] | None = field(default=None, compare=False, repr=False)


@dataclass(frozen=True)
class ErrorDecl:
    """``error gp "file.csv"``: the learned model error g(x, u)."""

    path: str
    span: Span | None = _span()
    path_span: Span | None = _span()


@dataclass(frozen=True)
class CostDecl:
    expr: E.Expr
    span: Span | None = _span()
    tolerance: Number | None = None  # ``cost EXPR tolerance T``: V's allowed loss to the cost


class Word(str):
    """A guide value written as a bare word (``update rl``), not a quoted string."""


GuideValue = Union[str, float, tuple[float, ...]]


@dataclass(frozen=True)
class GuideEntry:
    key: str
    value: GuideValue
    span: Span | None = _span()
    key_span: Span | None = _span()
    value_span: Span | None = _span()


@dataclass(frozen=True)
class GuideBlock:
    entries: tuple[GuideEntry, ...]
    span: Span | None = _span()


ModelDeclaration = Union[ConstDecl, VariableDecl, DynamicsBlock, ValuesDecl, ErrorDecl, CostDecl, GuideBlock]


@dataclass(frozen=True)
class ModelFile:
    name: str
    declarations: tuple[ModelDeclaration, ...]
    source: Source = field(compare=False, repr=False)
    name_span: Span | None = _span()


@dataclass(frozen=True)
class BoxConstraint:
    """``state in [lo, hi]``."""

    state: str
    lo: float
    hi: float
    span: Span | None = _span()
    state_span: Span | None = _span()


@dataclass(frozen=True)
class LinearConstraint:
    """``left OP right`` with OP one of <= >= < >; both sides affine in the states."""

    left: E.Expr
    op: str
    right: E.Expr
    span: Span | None = _span()


Constraint = Union[BoxConstraint, LinearConstraint]


@dataclass(frozen=True)
class RegionDecl:
    name: str
    constraints: tuple[Constraint, ...]
    span: Span | None = _span()
    name_span: Span | None = _span()


@dataclass(frozen=True)
class HorizonDecl:
    value: float
    span: Span | None = _span()
    value_span: Span | None = _span()


@dataclass(frozen=True)
class InitDecl:
    formula: L.Formula
    span: Span | None = _span()


@dataclass(frozen=True)
class RequireDecl:
    formula: L.Formula
    span: Span | None = _span()


@dataclass(frozen=True)
class ProbabilityDecl:
    value: float
    everywhere: bool
    span: Span | None = _span()
    value_span: Span | None = _span()


SpecItem = Union[RegionDecl, HorizonDecl, InitDecl, RequireDecl, ProbabilityDecl]


@dataclass(frozen=True)
class SpecFile:
    items: tuple[SpecItem, ...]
    source: Source = field(compare=False, repr=False)


# ---------------------------------------------------------------------------------------------
# Grammars


def grammar_dir() -> Path:
    """Where the .lark files are: inside the installed package, or grammars/ in a source tree."""
    try:
        from importlib.resources import files

        here = Path(str(files("nnsynth_spec.grammars")))
        if (here / "nnm.lark").is_file():
            return here
    except (ImportError, TypeError, OSError):
        pass
    return Path(__file__).resolve().parent.parent / "grammars"


@functools.cache
def _parser(kind: str) -> Lark:
    name, starts = {"model": ("nnm.lark", ["start", "expression"]),
                    "spec": ("ltl.lark", ["start", "formula_only"])}[kind]
    path = grammar_dir() / name
    return Lark.open(str(path), parser="lalr", propagate_positions=True, maybe_placeholders=True,
                     start=starts, tree_class=_DepthTree)


# ---------------------------------------------------------------------------------------------
# Nesting depth, measured while the parser builds the tree

# The rules that nest (one level each); every other rule (declarations, argument lists, bounds)
# passes its children's depth through.
_NESTING_RULES = frozenset({
    "expr__number", "expr__name", "expr__call", "expr__add", "expr__sub", "expr__mul", "expr__div",
    "expr__pow", "expr__neg",
    "true", "false", "atom", "not_", "finally_", "globally", "next_", "until", "release", "weak_until",
    "and_", "or_", "implies", "iff",
})
# prefix operators: the operator's own character, written before the first child
_PREFIX = {"expr__neg": "-", "not_": "!", "next_": "X", "finally_": "F", "globally": "G"}


class _TooDeep(Exception):
    def __init__(self, node: Tree, depth: int) -> None:
        self.node, self.depth = node, depth


def _next_steps(children: list) -> int:
    """The k of X[k] (1 for a plain X, and for a k the builder refuses: E104, E105, E107)."""
    steps = children[0] if children else None
    if not isinstance(steps, Tree) or not steps.children:
        return 1
    number = steps.children[0]
    if not isinstance(number, Tree) or number.data != "expr__positive":
        return 1
    try:
        k = float(str(number.children[0]))
    except (ValueError, IndexError):
        return 1
    return int(k) if math.isfinite(k) and k == int(k) and 1 <= k <= MAX_COUNT else 1


class _DepthTree(Tree):
    """A Lark tree that knows its nesting depth. The LALR parser builds trees bottom-up, without
    recursion, so the first node nested deeper than MAX_NESTING stops the parse at once: a sum of
    50 000 terms fails after MAX_NESTING of them, and nothing recursive ever sees the deep tree."""

    def __init__(self, data: str, children: list, meta: Any = None) -> None:
        super().__init__(data, children, meta)
        if data[0] == "_":  # Lark's repetition rules, inlined into their parent, which counts;
            self.depth = 0     # their children list grows one item per call: looking would be O(n^2)
            return
        depth = 0
        for c in children:
            if isinstance(c, Tree):
                d = getattr(c, "depth", 0)
                if d > depth:
                    depth = d
        if data in _NESTING_RULES:
            depth += _next_steps(children) if data == "next_" else 1
            if depth > MAX_NESTING:
                raise _TooDeep(self, depth)
        self.depth = depth


def _position(item: Any, end: bool = False) -> tuple[int, int, int] | None:
    """(line, column, offset) where a child tree or token starts (or ends)."""
    if isinstance(item, Token):
        where = (item.end_line, item.end_column, item.end_pos) if end else (item.line, item.column, item.start_pos)
        line, column, offset = where
        return None if line is None or column is None or offset is None else (line, column, offset)
    if isinstance(item, Tree) and not item.meta.empty:
        m = item.meta
        return (m.end_line, m.end_column, m.end_pos) if end else (m.line, m.column, m.start_pos)
    return None


def _too_deep(exc: _TooDeep, source: Source) -> SyntaxDiagnostic:
    node = exc.node
    data = str(node.data)
    children = [c for c in node.children if c is not None]
    first = next((p for p in map(_position, children) if p is not None), None)
    last = next((p for p in (_position(c, end=True) for c in reversed(children)) if p is not None), None)
    span = None
    if first is not None:
        line, column, offset = first
        op = _PREFIX.get(data)
        if op is not None:  # point at the operator: the last character before the first child
            text = source.text
            i = offset - 1
            while True:  # back over white space and comments
                while i >= 0 and text[i] in " \t\f\r\n":
                    i -= 1
                line_start = text.rfind("\n", 0, i + 1) + 1 if i >= 0 else 0
                hash_at = text.find("#", line_start, i + 1)
                if i < 0 or hash_at < 0:
                    break
                i = hash_at - 1
            if i >= 0 and text[i] == op:
                line = text.count("\n", 0, i) + 1
                column = i - line_start + 1
        end_line, end_column = (last[0], last[1]) if last is not None else (line, column + 1)
        if (end_line, end_column) <= (line, column):
            end_line, end_column = line, column + 1
        span = Span(source, line, column, end_line, end_column)
    what = "expression" if data.startswith("expr__") else "formula"
    if data == "next_" and _next_steps(node.children) > 1:
        hint = "X[k] f is k nested X: write F[k,k] f, which means the same and does not nest"
    elif data == "next_":
        hint = "X X ... X f (k times) nests k levels: write F[k,k] f, which means the same and does not nest"
    elif data in ("expr__add", "expr__sub", "expr__mul", "expr__div"):
        hint = ("each term of a long sum or product is one more level: group the terms in parentheses, "
                "(a + b + ...) + (c + d + ...)")
    elif data in ("and_", "or_"):
        hint = "each operand of a long '&' or '|' chain is one more level: group them, (a & b & ...) & (c & ...)"
    elif data == "expr__neg":
        hint = "'- -x' is 'x': drop pairs of '-'"
    elif data == "not_":
        hint = "'!!f' is 'f': drop pairs of '!'"
    else:
        hint = f"split the {what}: nnsynth reads at most {MAX_NESTING} nested levels"
    return SyntaxDiagnostic(f"this {what} nests more than {MAX_NESTING} levels deep", span, code="E106",
                            hint=hint)


# ---------------------------------------------------------------------------------------------
# Tree -> dataclasses


def _tok_span(source: Source, tok: Token) -> Span:
    line, col = tok.line or 1, tok.column or 1  # the parser's tokens always carry their position
    end_line = tok.end_line if tok.end_line is not None else line
    end_col = tok.end_column if tok.end_column is not None else col + len(tok)
    return Span(source, line, col, end_line, end_col)


def _meta_span(source: Source, meta: Any) -> Span | None:
    if getattr(meta, "empty", True):
        return None
    return Span(source, meta.line, meta.column, meta.end_line, meta.end_column)


class _Builder(Transformer):
    """Shared by both grammars: numbers, expressions, formulas."""

    def __init__(self, source: Source) -> None:
        super().__init__()
        self.source = source

    def transform(self, tree: Tree) -> Any:
        """Lark's Transformer.transform without its recursion (two Python frames per level of the
        tree): the same callbacks, called in post-order from an explicit stack."""
        values: list[Any] = []
        stack: list[tuple[Any, bool]] = [(tree, False)]
        while stack:
            node, children_done = stack.pop()
            if not isinstance(node, Tree):
                values.append(self._call_userfunc_token(node) if isinstance(node, Token) else node)
            elif not children_done:
                stack.append((node, True))
                stack.extend((c, False) for c in reversed(node.children))
            else:
                n = len(node.children)
                children = [c for c in values[len(values) - n:] if c is not Discard]
                del values[len(values) - n:]
                values.append(self._call_userfunc(node, children))
        return values[0]

    def _s(self, meta: Any) -> Span | None:
        return _meta_span(self.source, meta)

    def _t(self, tok: Token) -> Span:
        return _tok_span(self.source, tok)

    def _float(self, tok: Token) -> float:
        """The value of a NUMBER token; E105 where it is not a finite 64-bit float (1e400)."""
        value = float(tok)
        if not math.isfinite(value):
            raise SyntaxDiagnostic(f"the number {str(tok)[:40]} is out of range: it exceeds the largest "
                                   "floating-point number (about 1.8e308)", self._t(tok), code="E105",
                                   hint="numbers are 64-bit floats: write one of magnitude below 1.8e308")
        return value

    # signed literals
    @v_args(meta=True)
    def expr__positive(self, meta: Any, items: list) -> Number:
        return Number(self._float(items[0]), self._s(meta))

    @v_args(meta=True)
    def expr__negative(self, meta: Any, items: list) -> Number:
        return Number(-self._float(items[0]), self._s(meta))

    # expressions
    @v_args(meta=True)
    def expr__number(self, meta: Any, items: list) -> E.Expr:
        return E.Num(self._float(items[0]), span=self._s(meta))

    @v_args(meta=True)
    def expr__name(self, meta: Any, items: list) -> E.Expr:
        return E.Name(str(items[0]), span=self._s(meta))

    @staticmethod
    def _bin(op: str) -> Callable[..., E.Expr]:  # a small factory for the five arithmetic rules
        @v_args(meta=True)
        def rule(self: "_Builder", meta: Any, items: list) -> E.Expr:
            return E.BinOp(op, items[0], items[1], span=self._s(meta))
        return rule

    expr__add = _bin("+")
    expr__sub = _bin("-")
    expr__mul = _bin("*")
    expr__div = _bin("/")
    expr__pow = _bin("^")

    @v_args(meta=True)
    def expr__neg(self, meta: Any, items: list) -> E.Expr:
        return E.Neg(items[0], span=self._s(meta))

    @v_args(meta=True)
    def expr__call(self, meta: Any, items: list) -> E.Expr:
        name, args = items
        return E.Call(str(name), tuple(args), span=self._s(meta))

    def expr__arguments(self, items: list) -> list:
        return list(items)

    def expression(self, items: list) -> E.Expr:
        return items[0]

    # formulas
    def formula_only(self, items: list) -> L.Formula:
        return items[0]

    @v_args(meta=True)
    def true(self, meta: Any, items: list) -> L.Formula:
        return L.Const(True, span=self._s(meta))

    @v_args(meta=True)
    def false(self, meta: Any, items: list) -> L.Formula:
        return L.Const(False, span=self._s(meta))

    @v_args(meta=True)
    def atom(self, meta: Any, items: list) -> L.Formula:
        return L.Atom(str(items[0]), span=self._s(meta))

    @v_args(meta=True)
    def not_(self, meta: Any, items: list) -> L.Formula:
        return L.Not(items[0], span=self._s(meta))

    @v_args(meta=True)
    def bounds(self, meta: Any, items: list) -> tuple[Number, Number, Span | None]:
        return (items[0], items[1], self._s(meta))

    @v_args(meta=True)
    def bounds_upto(self, meta: Any, items: list) -> tuple[Number, Number, Span | None]:
        """PRISM's ``F<=k``, ``U<=k``: the interval [0, k]."""
        return (Number(0.0, self._s(meta)), items[0], self._s(meta))

    @v_args(meta=True)
    def steps(self, meta: Any, items: list) -> tuple[Number, Span | None]:
        return (items[0], self._s(meta))

    @v_args(meta=True)
    def strong_next(self, meta: Any, items: list) -> tuple[Number, Span | None]:
        """Spot's LTLf ``X[!] f``: the strong next, which is what nnsynth's ``X`` is."""
        return (Number(1.0, self._s(meta)), self._s(meta))

    @staticmethod
    def _bool(cls: Callable[..., L.Formula]) -> Callable[..., L.Formula]:
        @v_args(meta=True)
        def rule(self: "_Builder", meta: Any, items: list) -> L.Formula:
            return cls(items[0], items[1], span=self._s(meta))
        return rule

    and_ = _bool(L.And)
    or_ = _bool(L.Or)
    implies = _bool(L.Implies)
    iff = _bool(L.Iff)

    @staticmethod
    def _temporal2(cls: Callable[..., L.Formula]) -> Callable[..., L.Formula]:
        @v_args(meta=True)
        def rule(self: "_Builder", meta: Any, items: list) -> L.Formula:
            left, bounds, right = items
            return cls(left, right, self._bounds(bounds), span=self._s(meta))
        return rule

    until = _temporal2(L.Until)
    release = _temporal2(L.Release)
    weak_until = _temporal2(L.WeakUntil)

    @staticmethod
    def _temporal1(cls: Callable[..., L.Formula]) -> Callable[..., L.Formula]:
        @v_args(meta=True)
        def rule(self: "_Builder", meta: Any, items: list) -> L.Formula:
            bounds, arg = items
            return cls(arg, self._bounds(bounds), span=self._s(meta))
        return rule

    finally_ = _temporal1(L.Finally)
    globally = _temporal1(L.Globally)

    @v_args(meta=True)
    def next_(self, meta: Any, items: list) -> L.Formula:
        steps, arg = items
        count, where = (1, None) if steps is None else (steps[0].value, steps[0].span)
        if count != int(count) or count < 0:
            raise SyntaxDiagnostic(f"X[k] needs a whole number of steps k >= 0, not {E.format_number(count)}",
                                   where, code="E104", hint="for example X[2] f, meaning X X f")
        if count > MAX_COUNT:
            raise SyntaxDiagnostic(f"X[{E.format_number(count)}] exceeds the largest number of steps, "
                                   f"{MAX_COUNT}", where, code="E107",
                                   hint=f"steps, bounds and horizons are at most {MAX_COUNT} (10^6)")
        out = arg
        for _ in range(int(count)):
            out = L.Next(out, span=self._s(meta))
        return out

    def _bounds(self, raw: tuple[Number, Number, Span | None] | None) -> L.Bounds | None:
        if raw is None:
            return None
        lo, hi, span = raw
        for n in (lo, hi):
            if n.value != int(n.value) or n.value < 0:
                raise SyntaxDiagnostic(f"interval bounds are whole steps >= 0, not {E.format_number(n.value)}",
                                       n.span, code="E102", hint="write bounds as [a,b] with 0 <= a <= b")
            if n.value > MAX_COUNT:
                raise SyntaxDiagnostic(f"the interval bound {E.format_number(n.value)} exceeds the largest "
                                       f"number of steps, {MAX_COUNT}", n.span, code="E107",
                                       hint=f"steps, bounds and horizons are at most {MAX_COUNT} (10^6)")
        if lo.value > hi.value:
            raise SyntaxDiagnostic(f"empty interval [{int(lo.value)},{int(hi.value)}]: "
                                   "the lower bound exceeds the upper",
                                   span, code="E103", hint=f"did you mean [{int(hi.value)},{int(lo.value)}]?")
        return L.Bounds(int(lo.value), int(hi.value), span=span)


class _ModelBuilder(_Builder):
    def start(self, items: list) -> ModelFile:
        (name, name_span), *decls = items
        return ModelFile(name, tuple(decls), self.source, name_span)

    def model_header(self, items: list) -> tuple[str, Span]:
        return (str(items[0]), self._t(items[0]))

    @v_args(meta=True)
    def constant(self, meta: Any, items: list) -> ConstDecl:
        return ConstDecl(str(items[0]), items[1], self._s(meta), self._t(items[0]))

    @staticmethod
    def _variable(role: str) -> Callable[..., VariableDecl]:
        @v_args(meta=True)
        def rule(self: "_ModelBuilder", meta: Any, items: list) -> VariableDecl:
            name, (lo, hi, range_span), grid = items[:3]
            periodic = self._t(items[3]) if len(items) > 3 else None
            pending = (lo, hi) if lo.expr is not None or hi.expr is not None else None
            return VariableDecl(role, str(name), lo.value, hi.value, grid, self._s(meta),
                                self._t(name), range_span, pending, periodic)
        return rule

    state = _variable("state")
    input = _variable("input")

    @v_args(meta=True)
    def number(self, meta: Any, items: list) -> Number:
        """A literal (``3``, ``-0.5``) is its value; anything else waits for the constants."""
        expr, span = items[0], self._s(meta)
        if isinstance(expr, E.Num):
            return Number(expr.value, span)
        if isinstance(expr, E.Neg) and isinstance(expr.arg, E.Num):
            return Number(-expr.arg.value, span)
        return Number(math.nan, span, expr)

    @v_args(meta=True)
    def range(self, meta: Any, items: list) -> tuple[Number, Number, Span | None]:
        return (items[0], items[1], self._s(meta))

    @staticmethod
    def _grid(kind: str) -> Callable[..., GridSpec]:
        @v_args(meta=True)
        def rule(self: "_ModelBuilder", meta: Any, items: list) -> GridSpec:
            return GridSpec(kind, items[0].value, self._s(meta), items[0].span, items[0].expr)
        return rule

    grid_step = _grid("step")
    grid_cells = _grid("cells")
    grid_points = _grid("points")

    @v_args(meta=True)
    def dynamics(self, meta: Any, items: list) -> DynamicsBlock:
        return DynamicsBlock(tuple(items), self._s(meta))

    @v_args(meta=True)
    def equation(self, meta: Any, items: list) -> Equation:
        return Equation(str(items[0]), items[1], self._s(meta), self._t(items[0]))

    def one_value(self, items: list) -> tuple[bool, list[Number]]:
        return (False, [items[0]])

    def value_list(self, items: list) -> tuple[bool, list[Number]]:
        return (True, list(items))

    @staticmethod
    def _values(keyword: str) -> Callable[..., ValuesDecl]:
        @v_args(meta=True)
        def rule(self: "_ModelBuilder", meta: Any, items: list) -> ValuesDecl:
            kind, (is_list, numbers) = items
            pending = tuple(numbers) if any(n.expr is not None for n in numbers) else None
            return ValuesDecl(keyword, str(kind), tuple(n.value for n in numbers), is_list,
                              self._s(meta), tuple(n.span for n in numbers), pending)
        return rule

    noise = _values("noise")
    cutoff = _values("cutoff")

    @v_args(meta=True)
    def error(self, meta: Any, items: list) -> ErrorDecl:
        return ErrorDecl(str(items[0])[1:-1], self._s(meta), self._t(items[0]))

    @v_args(meta=True)
    def cost(self, meta: Any, items: list) -> CostDecl:
        return CostDecl(items[0], self._s(meta), items[1] if len(items) > 1 else None)

    @v_args(meta=True)
    def guide(self, meta: Any, items: list) -> GuideBlock:
        return GuideBlock(tuple(items), self._s(meta))

    @v_args(meta=True)
    def guide_entry(self, meta: Any, items: list) -> GuideEntry:
        key, (value, value_span) = items
        return GuideEntry(str(key), value, self._s(meta), self._t(key), value_span)

    @v_args(meta=True)
    def guide_string(self, meta: Any, items: list) -> tuple[GuideValue, Span | None]:
        return (str(items[0])[1:-1], self._s(meta))

    @v_args(meta=True)
    def guide_word(self, meta: Any, items: list) -> tuple[GuideValue, Span | None]:
        return (Word(str(items[0])), self._s(meta))

    @v_args(meta=True)
    def guide_number(self, meta: Any, items: list) -> tuple[GuideValue, Span | None]:
        return (items[0].value, self._s(meta))

    @v_args(meta=True)
    def guide_list(self, meta: Any, items: list) -> tuple[GuideValue, Span | None]:
        return (tuple(n.value for n in items), self._s(meta))


class _SpecBuilder(_Builder):
    def start(self, items: list) -> SpecFile:
        return SpecFile(tuple(items), self.source)

    @v_args(meta=True)
    def region(self, meta: Any, items: list) -> RegionDecl:
        name, *constraints = items
        return RegionDecl(str(name), tuple(constraints), self._s(meta), self._t(name))

    @v_args(meta=True)
    def box_constraint(self, meta: Any, items: list) -> BoxConstraint:
        name, lo, hi = items
        return BoxConstraint(str(name), lo.value, hi.value, self._s(meta), self._t(name))

    @v_args(meta=True)
    def linear_constraint(self, meta: Any, items: list) -> LinearConstraint:
        left, op, right = items
        return LinearConstraint(left, str(op), right, self._s(meta))

    @v_args(meta=True)
    def horizon(self, meta: Any, items: list) -> HorizonDecl:
        return HorizonDecl(items[0].value, self._s(meta), items[0].span)

    @v_args(meta=True)
    def init(self, meta: Any, items: list) -> InitDecl:
        return InitDecl(items[0], self._s(meta))

    @v_args(meta=True)
    def require(self, meta: Any, items: list) -> RequireDecl:
        return RequireDecl(items[0], self._s(meta))

    @v_args(meta=True)
    def probability(self, meta: Any, items: list) -> ProbabilityDecl:
        number, everywhere = items
        return ProbabilityDecl(number.value, everywhere is not None, self._s(meta), number.span)


def _run(kind: str, source: Source, start: str, builder: _Builder) -> Any:
    parser = _parser(kind)
    try:
        tree = parser.parse(source.text, start=start)
    except UnexpectedInput as exc:
        raise _syntax_error(exc, source, parser, kind) from None
    except _TooDeep as exc:
        raise _too_deep(exc, source) from None
    try:
        return builder.transform(tree)
    except VisitError as exc:  # a Diagnostic raised inside a rule arrives wrapped
        if isinstance(exc.orig_exc, Diagnostic):
            raise exc.orig_exc from None
        raise


def parse_model_source(source: Source) -> ModelFile:
    return _run("model", source, "start", _ModelBuilder(source))


def parse_spec_source(source: Source) -> SpecFile:
    return _run("spec", source, "start", _SpecBuilder(source))


def parse_expression(text: str, path: str = "<expression>") -> E.Expr:
    """One expression of the model language (no name checks: that is the model's job)."""
    source = Source(path, text)
    return _run("model", source, "expression", _ModelBuilder(source))


def parse_formula(text: str, path: str = "<formula>") -> L.Formula:
    """One formula of the specification language (no name checks: that is the spec's job)."""
    source = Source(path, text)
    return _run("spec", source, "formula_only", _SpecBuilder(source))


# ---------------------------------------------------------------------------------------------
# Syntax errors people can act on

_TERMINAL_WORDS = {
    "NAME": "a name", "NUMBER": "a number", "STRING": 'a quoted "file name"',
    "COMPARISON": "a comparison (<=, >=, <, >)", "NOISE_KIND": "'std' or 'variance'",
    "CUTOFF_KIND": "'probability' or 'radius'", "EVERYWHERE": "'everywhere'",
    "$END": "the end of the file",
}
PRIME = "a prime (')"
_DECLARATION_KEYWORDS = {
    "model": ["const", "state", "input", "dynamics", "noise", "cutoff", "error", "cost", "guide"],
    "spec": ["region", "horizon", "init", "require", "probability"],
}


def _describe(parser: Lark, name: str) -> str:
    if name in _TERMINAL_WORDS:
        return _TERMINAL_WORDS[name]
    try:
        pattern = parser.get_terminal(name).pattern
    except KeyError:
        return name
    if isinstance(pattern, PatternStr):
        return PRIME if pattern.value == "'" else f"'{pattern.value}'"
    return name.lower()


def _expected_text(parser: Lark, expected: set[str]) -> str:
    words = sorted({_describe(parser, n) for n in expected})
    if len(words) > 10:
        words = words[:10] + ["..."]
    return ", ".join(words)


def _syntax_error(exc: UnexpectedInput, source: Source, parser: Lark, kind: str) -> SyntaxDiagnostic:
    text = source.text
    if isinstance(exc, UnexpectedCharacters):
        pos = exc.pos_in_stream or 0  # the lexer always says where it stopped
        char = text[pos]
        span = Span(source, exc.line, exc.column, exc.line, exc.column + 1)
        hint = _character_hint(char, text, pos)
        return SyntaxDiagnostic(f"unexpected character {char!r}", span, hint=hint, code="E100")

    expected = set(getattr(exc, "expected", None) or ())
    interactive = getattr(exc, "interactive_parser", None)
    if interactive is not None:  # exact: LALR's merged lookaheads list tokens of other contexts
        try:
            expected = set(interactive.accepts()) or expected
        except Exception:  # noqa: BLE001 - fall back to the parser's own list
            pass
    token = getattr(exc, "token", None)
    at_end = isinstance(exc, UnexpectedEOF) or (token is not None and token.type == "$END")
    if at_end:
        span = Span.at_end(source)
        hint = None
        if "RBRACE" in expected or "}" in {_describe(parser, n).strip("'") for n in expected}:
            hint = "a '{' block is not closed: add '}'"
        return SyntaxDiagnostic(f"unexpected end of file; expected {_expected_text(parser, expected)}",
                                span, hint=hint, code="E101")

    assert token is not None
    span = _tok_span(source, token)
    value = str(token)
    hint = _token_hint(token, value, expected, parser, kind, text)
    return SyntaxDiagnostic(f"unexpected {value!r}; expected {_expected_text(parser, expected)}",
                            span, hint=hint, code="E101")


def _character_hint(char: str, text: str, pos: int) -> str | None:
    unicode_ops = {"≤": "<=", "≥": ">=", "∧": "&", "∨": "|", "¬": "!", "→": "->", "↔": "<->", "−": "-",
                   "·": "*", "×": "*", "²": "^2", "³": "^3"}
    if char in unicode_ops:
        return f"write '{unicode_ops[char]}' instead of '{char}'"
    if char == '"':
        return 'a quoted file name must close on the same line: "name.csv"'
    if char == "=" and text[pos:pos + 2] == "==":
        return "constraints use 'in [lo, hi]' or <=, >=, <, >; equations use a single '='"
    if char == "'":
        return "a prime (') only follows a state name on the left of a dynamics equation"
    if char in "~&|" and text[pos:pos + 2] in ("&&", "||"):
        return "write '&' and '|' (one character)"
    if char.isdigit():
        return "numbers are written in ASCII digits 0-9"
    if unicodedata.category(char) in ("Cc", "Cf", "Zs", "Zl", "Zp"):
        return (f"an invisible character (U+{ord(char):04X}): delete it; only spaces, tabs and line breaks "
                "separate words, and only \\n ends a line")
    return None


def _token_hint(token: Token, value: str, expected: set[str], parser: Lark, kind: str,
                text: str) -> str | None:
    described = {_describe(parser, n) for n in expected}
    prev = text[token.start_pos - 1] if token.start_pos and token.start_pos > 0 else ""
    if value == "*" and prev == "*":
        return "powers are written '^', not '**'"
    if value in ("&", "|") and prev == value:
        return "write '&' and '|' (one character)"
    if value == "<" and "'<='" in described:
        return "a bound is F<=k (the steps 0 .. k) or F[a,b]; PRISM's strict F<k is F<=k-1"
    line = text[text.rfind("\n", 0, token.start_pos) + 1:token.start_pos]
    words = line.split()
    if kind != "model" and value == "in":
        return ("a formula names regions: declare the set as one (region start = x in [0, 3]) and write its name, "
                "e.g. init start")
    temporal = {"eventually": "F", "finally": "F", "always": "G", "globally": "G", "next": "X", "until": "U",
                "release": "R"}
    if kind != "model" and words and words[-1] in temporal:
        return (f"temporal operators are letters: write {temporal[words[-1]]} for '{words[-1]}' "
                "(F eventually, G always, X next, U until, R release, W weak until)")
    if value == "=" and PRIME in described:
        return "an equation's left side is a primed state name: x1' = ..."
    if kind == "model" and token.type != "$END" and token.start_pos == _first_token_pos(text) \
            and "'model'" in described:
        return "a model file starts with 'model NAME'"
    if token.type == "NAME":
        # a misspelt keyword: suggest among the words the parser would have taken here
        words = sorted(d.strip("'") for d in described if d.startswith("'") and d.strip("'").isalpha())
        best = suggest(value, words)
        if best:
            return f"did you mean '{best}'?"
        keywords = _DECLARATION_KEYWORDS[kind]
        if any(f"'{k}'" in described for k in keywords):
            return "each declaration starts with one of: " + ", ".join(keywords)
    if value == "=" and kind == "spec":
        return "a constraint is 'x in [lo, hi]' or uses <=, >=, <, >"
    if token.type == "NUMBER" and value.startswith(".") and "','" in described:
        return "write intervals as [a,b] or [a:b], not [a..b]"
    return None


def _first_token_pos(text: str) -> int:
    i = 0
    while i < len(text):
        if text[i].isspace():
            i += 1
        elif text[i] == "#":
            while i < len(text) and text[i] != "\n":
                i += 1
        else:
            return i
    return i
