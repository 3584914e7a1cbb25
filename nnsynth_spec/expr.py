"""The expression AST of the model language: nodes, printing, simplification, derivatives.

Expressions appear in dynamics, costs, constants and region constraints. They are trees of frozen
dataclasses; spans never take part in equality, so a printed-and-reparsed tree equals the original.
Compilation to numpy/torch lives in :mod:`nnsynth_spec.numeric`, interval enclosures in
:mod:`nnsynth_spec.interval`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable, Mapping

from .diagnostics import Span

# The functions of the language and their arities (docs/language.md, "Expressions").
FUNCTIONS: Mapping[str, int] = {
    "sin": 1, "cos": 1, "tan": 1, "exp": 1, "log": 1, "sqrt": 1, "abs": 1, "tanh": 1,
    "min": 2, "max": 2, "clip": 3,
}
# Functions that only derivatives produce; users cannot write them.
# ifpos(z, a, b) is a where z > 0, else b (the branch of min, max and clip).
INTERNAL_FUNCTIONS: Mapping[str, int] = {"sign": 1, "ifpos": 3}

BINARY_OPERATORS = ("+", "-", "*", "/", "^")


@dataclass(frozen=True)
class Expr:
    span: Span | None = field(default=None, compare=False, repr=False, kw_only=True)

    def __str__(self) -> str:
        return to_source(self)


@dataclass(frozen=True)
class Num(Expr):
    value: float


@dataclass(frozen=True)
class Name(Expr):
    id: str


@dataclass(frozen=True)
class Neg(Expr):
    arg: Expr


@dataclass(frozen=True)
class BinOp(Expr):
    op: str
    left: Expr
    right: Expr


@dataclass(frozen=True)
class Call(Expr):
    func: str
    args: tuple[Expr, ...]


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
    if isinstance(e, Num):
        if e.value < 0:  # only made by simplification; the parser reads -2 as Neg(Num(2))
            return f"(-{format_number(-e.value)})" if context > _SUM else f"-{format_number(-e.value)}"
        return format_number(e.value)
    if isinstance(e, Name):
        return e.id
    if isinstance(e, Call):
        return f"{e.func}({', '.join(_print(a, _SUM) for a in e.args)})"
    if isinstance(e, Neg):
        text = "-" + _print(e.arg, _UNARY)
        return f"({text})" if context > _UNARY else text
    if isinstance(e, BinOp):
        level = _LEVEL[e.op]
        if e.op == "^":  # right-associative; the base must be an atom
            text = f"{_print(e.left, _ATOM)}^{_print(e.right, _UNARY)}"
        else:
            sep = f" {e.op} "
            text = _print(e.left, level) + sep + _print(e.right, level + 1)
        return f"({text})" if context > level else text
    raise TypeError(f"not an expression: {e!r}")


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
    if isinstance(expr, Neg):
        return (expr.arg,)
    if isinstance(expr, BinOp):
        return (expr.left, expr.right)
    if isinstance(expr, Call):
        return expr.args
    return ()


def substitute(expr: Expr, mapping: Mapping[str, Expr]) -> Expr:
    """Replace names by expressions (used to inline constants)."""
    if isinstance(expr, Name):
        return mapping.get(expr.id, expr)
    if isinstance(expr, Neg):
        return Neg(substitute(expr.arg, mapping), span=expr.span)
    if isinstance(expr, BinOp):
        return BinOp(expr.op, substitute(expr.left, mapping), substitute(expr.right, mapping),
                     span=expr.span)
    if isinstance(expr, Call):
        return Call(expr.func, tuple(substitute(a, mapping) for a in expr.args), span=expr.span)
    return expr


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
        if _is(a, 0) or _is(b, 0):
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
        if _is(a, 0):
            return _num(0.0, expr.span)
    elif op == "^":
        if _is(b, 1):
            return a
        if _is(b, 0):
            return _num(1.0, expr.span)
    return BinOp(op, a, b, span=expr.span)


# ---------------------------------------------------------------------------------------------
# Symbolic differentiation


def derivative(expr: Expr, var: str) -> Expr:
    """d expr / d var, simplified. At the kinks of abs, min, max and clip the derivative takes one
    side (through the internal ``sign`` and ``ifpos``); interval evaluation encloses both sides."""
    return simplify(_d(expr, var))


def _d(e: Expr, v: str) -> Expr:
    if isinstance(e, Num):
        return Num(0.0)
    if isinstance(e, Name):
        return Num(1.0 if e.id == v else 0.0)
    if isinstance(e, Neg):
        return Neg(_d(e.arg, v))
    if isinstance(e, BinOp):
        a, b = e.left, e.right
        da, db = _d(a, v), _d(b, v)
        if e.op in "+-":
            return BinOp(e.op, da, db)
        if e.op == "*":
            return BinOp("+", BinOp("*", da, b), BinOp("*", a, db))
        if e.op == "/":
            return BinOp("/", BinOp("-", BinOp("*", da, b), BinOp("*", a, db)), BinOp("^", b, Num(2.0)))
        # power: a constant exponent keeps the rule valid for negative bases
        if v not in names(b):
            return BinOp("*", BinOp("*", b, BinOp("^", a, BinOp("-", b, Num(1.0)))), da)
        return BinOp("*", e, BinOp("+", BinOp("*", db, Call("log", (a,))),
                                   BinOp("/", BinOp("*", b, da), a)))
    if isinstance(e, Call):
        f, args = e.func, e.args
        x = args[0]
        dx = _d(x, v)
        if f == "sin":
            return BinOp("*", Call("cos", (x,)), dx)
        if f == "cos":
            return Neg(BinOp("*", Call("sin", (x,)), dx))
        if f == "tan":
            return BinOp("*", BinOp("+", Num(1.0), BinOp("^", Call("tan", (x,)), Num(2.0))), dx)
        if f == "exp":
            return BinOp("*", Call("exp", (x,)), dx)
        if f == "log":
            return BinOp("/", dx, x)
        if f == "sqrt":
            return BinOp("/", dx, BinOp("*", Num(2.0), Call("sqrt", (x,))))
        if f == "abs":
            return BinOp("*", Call("sign", (x,)), dx)
        if f == "tanh":
            return BinOp("*", BinOp("-", Num(1.0), BinOp("^", Call("tanh", (x,)), Num(2.0))), dx)
        if f == "sign":
            return Num(0.0)
        if f == "ifpos":
            return Call("ifpos", (args[0], _d(args[1], v), _d(args[2], v)))
        if f in ("min", "max"):
            y = args[1]
            dy = _d(y, v)
            # min picks x where y - x > 0; max picks x where x - y > 0
            z = BinOp("-", y, x) if f == "min" else BinOp("-", x, y)
            return Call("ifpos", (z, dx, dy))
        if f == "clip":
            return _d(Call("min", (Call("max", (x, args[1])), args[2])), v)
    raise TypeError(f"cannot differentiate {e!r}")
