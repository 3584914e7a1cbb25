"""The functions of the expression language, one row each.

Every backend reads this table and nothing else about functions: the parser's checks (names and
arities), :mod:`nnsynth_spec.numeric` (numpy and torch), :mod:`nnsynth_spec.interval` (sound
enclosures and domain errors) and symbolic differentiation (:func:`derivative`). Adding a function
to the language is one row here and its line in docs/language.md; tests/test_functions.py checks
every row against every backend (numpy against torch, enclosures against sampled values,
derivatives against finite differences, domains against the errors they give).

Enclosures take and return ``(lo, hi)`` numpy arrays and round outward themselves: by two ulps
where a library function may be off by one, not at all where the result is exact (min, max, abs).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Callable, Mapping

import numpy as np

from .expr import BinOp, Call, Expr, Name, Neg, Num, names, simplify

Bounds = tuple[np.ndarray, np.ndarray]

_INF = np.inf


def down(x: np.ndarray, ulps: int = 1) -> np.ndarray:
    """``x`` moved ``ulps`` floats towards -inf."""
    for _ in range(ulps):
        x = np.nextafter(x, -_INF)
    return x


def up(x: np.ndarray, ulps: int = 1) -> np.ndarray:
    """``x`` moved ``ulps`` floats towards +inf."""
    for _ in range(ulps):
        x = np.nextafter(x, _INF)
    return x


def contains_point(lo: np.ndarray, hi: np.ndarray, offset: float, period: float) -> np.ndarray:
    """Whether [lo, hi] contains offset + k*period for some integer k; errs towards True."""
    slack = 1e-12 * (1.0 + np.maximum(np.abs(lo), np.abs(hi)))
    k = np.ceil((lo - slack - offset) / period)
    return np.asarray(offset + k * period <= hi + slack)


def _monotone(fn: Callable[[np.ndarray], np.ndarray]) -> Callable[[np.ndarray, np.ndarray], Bounds]:
    """The enclosure of an increasing function: its values at the ends, two ulps outward."""
    def enclose(lo: np.ndarray, hi: np.ndarray) -> Bounds:
        with np.errstate(over="ignore"):
            return down(fn(lo), 2), up(fn(hi), 2)
    return enclose


def _periodic(fn: Callable[[np.ndarray], np.ndarray], peak: float, trough: float
              ) -> Callable[[np.ndarray, np.ndarray], Bounds]:
    """sin and cos: the ends' values, widened to ±1 where the range holds a peak or a trough."""
    def enclose(lo: np.ndarray, hi: np.ndarray) -> Bounds:
        two_pi = 2.0 * math.pi
        flo, fhi = fn(lo), fn(hi)
        out_lo = np.where(contains_point(lo, hi, trough, two_pi), -1.0, down(np.minimum(flo, fhi), 2))
        out_hi = np.where(contains_point(lo, hi, peak, two_pi), 1.0, up(np.maximum(flo, fhi), 2))
        wide = (hi - lo) >= two_pi
        return np.where(wide, -1.0, np.maximum(out_lo, -1.0)), np.where(wide, 1.0, np.minimum(out_hi, 1.0))
    return enclose


def _clamped(enclose: Callable[[np.ndarray, np.ndarray], Bounds], least: float, greatest: float
             ) -> Callable[[np.ndarray, np.ndarray], Bounds]:
    """An enclosure cut to the function's range (rounding must not leave it)."""
    def cut(lo: np.ndarray, hi: np.ndarray) -> Bounds:
        a, b = enclose(lo, hi)
        return np.maximum(a, least), np.minimum(b, greatest)
    return cut


def _abs(lo: np.ndarray, hi: np.ndarray) -> Bounds:
    return (np.where(lo >= 0, lo, np.where(hi <= 0, -hi, 0.0)), np.maximum(np.abs(lo), np.abs(hi)))


def _min(a_lo: np.ndarray, a_hi: np.ndarray, b_lo: np.ndarray, b_hi: np.ndarray) -> Bounds:
    return np.minimum(a_lo, b_lo), np.minimum(a_hi, b_hi)


def _max(a_lo: np.ndarray, a_hi: np.ndarray, b_lo: np.ndarray, b_hi: np.ndarray) -> Bounds:
    return np.maximum(a_lo, b_lo), np.maximum(a_hi, b_hi)


def _clip(x_lo: np.ndarray, x_hi: np.ndarray, lo_lo: np.ndarray, lo_hi: np.ndarray, hi_lo: np.ndarray,
          hi_hi: np.ndarray) -> Bounds:
    m_lo, m_hi = _max(x_lo, x_hi, lo_lo, lo_hi)
    return _min(m_lo, m_hi, hi_lo, hi_hi)


def _ifpos(z_lo: np.ndarray, z_hi: np.ndarray, a_lo: np.ndarray, a_hi: np.ndarray, b_lo: np.ndarray,
           b_hi: np.ndarray) -> Bounds:
    pos, nonpos = z_lo > 0, z_hi <= 0
    return (np.where(pos, a_lo, np.where(nonpos, b_lo, np.minimum(a_lo, b_lo))),
            np.where(pos, a_hi, np.where(nonpos, b_hi, np.maximum(a_hi, b_hi))))


@dataclass(frozen=True)
class Domain:
    """Where a function's first argument leaves its domain: ``bad(lo, hi)`` marks the boxes whose
    range may hold a point outside it; ``message`` says what, ``hint`` what to write instead."""

    bad: Callable[[np.ndarray, np.ndarray], np.ndarray]
    message: str
    hint: str


@dataclass(frozen=True)
class Function:
    """One function of the language.

    ``array(xp)`` is the elementwise function for the array module ``xp`` (numpy or torch; both
    backends share the one definition). ``enclose(lo_1, hi_1, ..., lo_k, hi_k)`` is a sound
    enclosure over boxes. ``derivative(args, d_args)`` is d f(args) from the arguments and their
    derivatives (the chain rule applied). ``internal`` functions are made by derivatives only (the
    branches of abs, min, max and clip) and cannot be written."""

    name: str
    arity: int
    array: Callable[[Any], Callable[..., Any]]
    enclose: Callable[..., Bounds]
    derivative: Callable[[tuple[Expr, ...], tuple[Expr, ...]], Expr]
    domain: Domain | None = None
    internal: bool = False
    meaning: str = ""


def _mul(a: Expr, b: Expr) -> Expr:
    return BinOp("*", a, b)


TABLE: tuple[Function, ...] = (
    Function("sin", 1, lambda xp: xp.sin, _periodic(np.sin, math.pi / 2, -math.pi / 2),
             lambda a, d: _mul(Call("cos", a), d[0]), meaning="sine (radians)"),
    Function("cos", 1, lambda xp: xp.cos, _periodic(np.cos, 0.0, math.pi),
             lambda a, d: Neg(_mul(Call("sin", a), d[0])), meaning="cosine (radians)"),
    Function("tan", 1, lambda xp: xp.tan, _monotone(np.tan),
             lambda a, d: _mul(BinOp("+", Num(1.0), BinOp("^", Call("tan", a), Num(2.0))), d[0]),
             Domain(lambda lo, hi: contains_point(lo, hi, math.pi / 2, math.pi) | ((hi - lo) >= math.pi),
                    "tan has a pole (at pi/2 + k pi) in the range", "keep tan's argument inside (-pi/2, pi/2)"),
             meaning="tangent (radians)"),
    Function("exp", 1, lambda xp: xp.exp, _clamped(_monotone(np.exp), 0.0, _INF),
             lambda a, d: _mul(Call("exp", a), d[0]), meaning="e to the power"),
    Function("log", 1, lambda xp: xp.log, _monotone(np.log), lambda a, d: BinOp("/", d[0], a[0]),
             Domain(lambda lo, hi: lo <= 0, "log of a value that may be 0 or negative", "keep log's argument above 0"),
             meaning="natural logarithm"),
    Function("sqrt", 1, lambda xp: xp.sqrt, _clamped(_monotone(np.sqrt), 0.0, _INF),
             lambda a, d: BinOp("/", d[0], _mul(Num(2.0), Call("sqrt", a))),
             Domain(lambda lo, hi: lo < 0, "sqrt of a value that may be negative",
                    "keep sqrt's argument at or above 0"),
             meaning="square root"),
    Function("abs", 1, lambda xp: xp.abs, _abs, lambda a, d: _mul(Call("sign", a), d[0]), meaning="absolute value"),
    Function("tanh", 1, lambda xp: xp.tanh, _clamped(_monotone(np.tanh), -1.0, 1.0),
             lambda a, d: _mul(BinOp("-", Num(1.0), BinOp("^", Call("tanh", a), Num(2.0))), d[0]),
             meaning="hyperbolic tangent"),
    # min picks x where y - x > 0; max picks x where x - y > 0 (the derivative takes one side at a kink)
    Function("min", 2, lambda xp: xp.minimum, _min,
             lambda a, d: Call("ifpos", (BinOp("-", a[1], a[0]), d[0], d[1])), meaning="the lesser of two"),
    Function("max", 2, lambda xp: xp.maximum, _max,
             lambda a, d: Call("ifpos", (BinOp("-", a[0], a[1]), d[0], d[1])), meaning="the greater of two"),
    Function("clip", 3, lambda xp: lambda x, lo, hi: xp.minimum(xp.maximum(x, lo), hi), _clip,
             lambda a, d: _clip_derivative(a, d), meaning="clip(x, lo, hi) = min(max(x, lo), hi)"),
    Function("sign", 1, lambda xp: xp.sign, lambda lo, hi: (np.sign(lo), np.sign(hi)), lambda a, d: Num(0.0),
             internal=True, meaning="-1, 0 or 1 (abs's derivative)"),
    Function("ifpos", 3, lambda xp: lambda z, a, b: xp.where(z > 0, a, b), _ifpos,
             lambda a, d: Call("ifpos", (a[0], d[1], d[2])), internal=True,
             meaning="ifpos(z, a, b) = a where z > 0, else b (the branch of min, max and clip)"),
)

BY_NAME: Mapping[str, Function] = {f.name: f for f in TABLE}
# what a user may write, with its arity (docs/language.md, "Expressions")
FUNCTIONS: Mapping[str, int] = {f.name: f.arity for f in TABLE if not f.internal}
INTERNAL_FUNCTIONS: Mapping[str, int] = {f.name: f.arity for f in TABLE if f.internal}


def _clip_derivative(a: tuple[Expr, ...], d: tuple[Expr, ...]) -> Expr:
    """clip(x, lo, hi) = min(max(x, lo), hi), differentiated as such."""
    x, lo, hi = a
    inner = Call("max", (x, lo))
    d_inner = BY_NAME["max"].derivative((x, lo), (d[0], d[1]))
    return BY_NAME["min"].derivative((inner, hi), (d_inner, d[2]))


# ---------------------------------------------------------------------------------------------
# Symbolic differentiation


def derivative(expr: Expr, var: str) -> Expr:
    """d expr / d var, simplified. At the kinks of abs, min, max and clip the derivative takes one
    side (through the internal ``sign`` and ``ifpos``); interval evaluation encloses both sides."""
    return simplify(_d(expr, var))


def _d(e: Expr, v: str) -> Expr:
    match e:
        case Num():
            return Num(0.0)
        case Name(id=name):
            return Num(1.0 if name == v else 0.0)
        case Neg(arg=arg):
            return Neg(_d(arg, v))
        case BinOp(op=op, left=a, right=b):
            da, db = _d(a, v), _d(b, v)
            if op in ("+", "-"):
                return BinOp(op, da, db)
            if op == "*":
                return BinOp("+", BinOp("*", da, b), BinOp("*", a, db))
            if op == "/":
                return BinOp("/", BinOp("-", BinOp("*", da, b), BinOp("*", a, db)), BinOp("^", b, Num(2.0)))
            # power: a constant exponent keeps the rule valid for negative bases
            if v not in names(b):
                return BinOp("*", BinOp("*", b, BinOp("^", a, BinOp("-", b, Num(1.0)))), da)
            return BinOp("*", e, BinOp("+", BinOp("*", db, Call("log", (a,))), BinOp("/", BinOp("*", b, da), a)))
        case Call(func=func, args=args):
            return BY_NAME[func].derivative(args, tuple(_d(x, v) for x in args))
    raise TypeError(f"cannot differentiate {e!r}")
