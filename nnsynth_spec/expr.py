"""The expression AST of the model language: nodes, printing, structure, simplification.

Expressions appear in dynamics, costs, constants and region constraints. They are trees of frozen
dataclasses; spans never take part in equality, so a printed-and-reparsed tree equals the original.
``Expr`` is the closed union of the five node types: code that dispatches on it matches every case
and ends in ``assert_never`` (mypy checks that no case is missing). The functions a call may name,
with their numpy, torch and interval rules and their derivatives, are the one table of
:mod:`nnsynth_spec.functions`; compilation lives in :mod:`nnsynth_spec.numeric`, enclosures in
:mod:`nnsynth_spec.interval`.
"""

from __future__ import annotations

import math
import sys
from dataclasses import dataclass, field
from typing import Callable, Mapping, Union, cast

from .diagnostics import Span

if sys.version_info >= (3, 11):
    from typing import assert_never as assert_never  # re-exported: numeric, interval, functions
else:  # pragma: no cover - Python 3.10
    from typing_extensions import assert_never as assert_never

BINARY_OPERATORS = ("+", "-", "*", "/", "^")


@dataclass(frozen=True)
class Node:
    """What every expression node has: its span (never part of equality)."""

    span: Span | None = field(default=None, compare=False, repr=False, kw_only=True)

    def __str__(self) -> str:
        return to_source(cast("Expr", self))


@dataclass(frozen=True)
class Num(Node):
    value: float


@dataclass(frozen=True)
class Name(Node):
    id: str


@dataclass(frozen=True)
class Neg(Node):
    arg: Expr


@dataclass(frozen=True)
class BinOp(Node):
    op: str
    left: Expr
    right: Expr


@dataclass(frozen=True)
class Call(Node):
    func: str
    args: tuple[Expr, ...]


Expr = Union[Num, Name, Neg, BinOp, Call]


# ---------------------------------------------------------------------------------------------
# Printing


def format_number(value: float) -> str:
    """Shortest text that parses back to exactly ``value`` (integers without a decimal point)."""
    if not math.isfinite(value):
        raise ValueError(f"cannot write {value} as a literal")
    if value == int(value) and abs(value) < 1e15:
        return str(int(value))
    return repr(float(value))


_SUM, _PRODUCT, _UNARY, _POWER, _ATOM = range(1, 6)
_LEVEL = {"+": _SUM, "-": _SUM, "*": _PRODUCT, "/": _PRODUCT, "^": _POWER}


def to_source(expr: Expr) -> str:
    """Text in the model language, with the fewest parentheses that keep the tree."""
    return _print(expr, _SUM)


def _print(e: Expr, context: int) -> str:
    match e:
        case Num(value=value):
            if value < 0:  # only made by simplification; the parser reads -2 as Neg(Num(2))
                return f"(-{format_number(-value)})" if context > _SUM else f"-{format_number(-value)}"
            return format_number(value)
        case Name(id=name):
            return name
        case Call(func=func, args=args):
            return f"{func}({', '.join(_print(a, _SUM) for a in args)})"
        case Neg(arg=arg):
            text = "-" + _print(arg, _UNARY)
            return f"({text})" if context > _UNARY else text
        case BinOp(op=op, left=left, right=right):
            level = _LEVEL[op]
            if op == "^":  # right-associative; the base must be an atom
                text = f"{_print(left, _ATOM)}^{_print(right, _UNARY)}"
            else:
                text = _print(left, level) + f" {op} " + _print(right, level + 1)
            return f"({text})" if context > level else text
        case _:
            assert_never(e)


# ---------------------------------------------------------------------------------------------
# Structure


def names(expr: Expr) -> set[str]:
    """Every name the expression reads."""
    out: set[str] = set()
    walk(expr, lambda e: out.add(e.id) if isinstance(e, Name) else None)
    return out


def walk(expr: Expr, visit: Callable[[Expr], None]) -> None:
    """Call ``visit`` on every node, parents before children, left to right (no recursion)."""
    stack = [expr]
    while stack:
        e = stack.pop()
        visit(e)
        stack.extend(reversed(children(e)))


def children(expr: Expr) -> tuple[Expr, ...]:
    match expr:
        case Num() | Name():
            return ()
        case Neg(arg=arg):
            return (arg,)
        case BinOp(left=left, right=right):
            return (left, right)
        case Call(args=args):
            return args
        case _:
            assert_never(expr)


def substitute(expr: Expr, mapping: Mapping[str, Expr]) -> Expr:
    """Replace names by expressions (used to inline constants)."""
    match expr:
        case Num():
            return expr
        case Name(id=name):
            return mapping.get(name, expr)
        case Neg(arg=arg):
            return Neg(substitute(arg, mapping), span=expr.span)
        case BinOp(op=op, left=left, right=right):
            return BinOp(op, substitute(left, mapping), substitute(right, mapping), span=expr.span)
        case Call(func=func, args=args):
            return Call(func, tuple(substitute(a, mapping) for a in args), span=expr.span)
        case _:
            assert_never(expr)


# ---------------------------------------------------------------------------------------------
# Simplification (constant folding and the identities derivatives need)


def _num(value: float, span: Span | None = None) -> Num:
    return Num(float(value), span=span)


def _is(e: Expr, value: float) -> bool:
    return isinstance(e, Num) and e.value == value


def _fold(op: str, a: float, b: float) -> float | None:
    try:
        if op == "+":
            r = a + b
        elif op == "-":
            r = a - b
        elif op == "*":
            r = a * b
        elif op == "/":
            r = a / b
        else:
            r = a ** b
    except (ZeroDivisionError, OverflowError, ValueError):
        return None
    if isinstance(r, complex) or not math.isfinite(r):
        return None
    return float(r)


# the internal factors of 1 that carry only a domain (nnsynth_spec/functions.py: the derivatives of mod
# and atan2 hold only between their jumps): 0 times one of them is not 0 over a box holding a jump, so
# no rule of simplify folds one away (else atan2(0, x), a step, would get the derivative 0 everywhere)
GUARDS = frozenset({"nojump", "nocut"})


def _guarded(e: Expr) -> bool:
    found: list[bool] = []
    walk(e, lambda n: found.append(True) if isinstance(n, Call) and n.func in GUARDS else None)
    return bool(found)


def simplify(expr: Expr) -> Expr:
    """Fold constants and drop neutral elements. Keeps spans of the surviving nodes."""
    if isinstance(expr, Neg):
        arg = simplify(expr.arg)
        if isinstance(arg, Num):
            return _num(-arg.value, expr.span)
        if isinstance(arg, Neg):
            return arg.arg
        return Neg(arg, span=expr.span)
    if isinstance(expr, Call):
        return Call(expr.func, tuple(simplify(a) for a in expr.args), span=expr.span)
    if not isinstance(expr, BinOp):
        return expr
    a, b, op = simplify(expr.left), simplify(expr.right), expr.op
    if isinstance(a, Num) and isinstance(b, Num):
        folded = _fold(op, a.value, b.value)
        if folded is not None:
            return _num(folded, expr.span)
    if op == "+":
        if _is(a, 0):
            return b
        if _is(b, 0):
            return a
        if isinstance(b, Neg):
            return simplify(BinOp("-", a, b.arg, span=expr.span))
    elif op == "-":
        if _is(b, 0):
            return a
        if _is(a, 0):
            return simplify(Neg(b, span=expr.span))
    elif op == "*":
        if (_is(a, 0) and not _guarded(b)) or (_is(b, 0) and not _guarded(a)):
            return _num(0.0, expr.span)
        if _is(a, 1):
            return b
        if _is(b, 1):
            return a
        if _is(a, -1):
            return simplify(Neg(b, span=expr.span))
        if _is(b, -1):
            return simplify(Neg(a, span=expr.span))
    elif op == "/":
        if _is(b, 1):
            return a
        if _is(a, 0) and not _guarded(b):
            return _num(0.0, expr.span)
    elif op == "^":
        if _is(b, 1):
            return a
        if _is(b, 0) and not _guarded(a):
            return _num(1.0, expr.span)
    return BinOp(op, a, b, span=expr.span)
