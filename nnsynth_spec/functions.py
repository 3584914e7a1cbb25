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


def _least(arrays: list[np.ndarray]) -> np.ndarray:
    """The elementwise least of arrays that broadcast together (a constant argument is 0-d where a
    varying one is an array: numpy's reduce over the plain list would not broadcast them)."""
    return np.minimum.reduce(np.broadcast_arrays(*arrays))


def _greatest(arrays: list[np.ndarray]) -> np.ndarray:
    return np.maximum.reduce(np.broadcast_arrays(*arrays))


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
    """Where a function leaves its domain: ``bad(lo_1, hi_1, ..., lo_k, hi_k)`` marks the boxes of its
    arguments that may hold a point outside it; ``message`` says what, ``hint`` what to write
    instead, ``argument`` which argument the message names."""

    bad: Callable[..., np.ndarray]
    message: str
    hint: str
    argument: int = 0


_TINY = float(np.finfo(np.float64).tiny)  # mod's divisor below this counts as 0 (_python_mod)
_PI_UP = float(np.nextafter(math.pi, math.inf))  # above the real pi (math.pi lies below it)


def _atan2(y_lo: np.ndarray, y_hi: np.ndarray, x_lo: np.ndarray, x_hi: np.ndarray) -> Bounds:
    """atan2(y, x) over boxes: the corners' angles, or [-pi, pi] where the box holds the origin or
    meets the branch cut (y = 0, x < 0; a box that touches y = 0 from either side counts). Elsewhere
    the angle is continuous on the box and takes its extremes at the corners (a convex set)."""
    with np.errstate(invalid="ignore"):
        corners = [np.arctan2(y, x) for y in (y_lo, y_hi) for x in (x_lo, x_hi)]
    lo, hi = down(_least(corners), 2), up(_greatest(corners), 2)
    wide = _meets_cut(y_lo, y_hi, x_lo, x_hi)
    return np.where(wide, -_PI_UP, np.maximum(lo, -_PI_UP)), np.where(wide, _PI_UP, np.minimum(hi, _PI_UP))


def _meets_cut(y_lo: np.ndarray, y_hi: np.ndarray, x_lo: np.ndarray, x_hi: np.ndarray) -> np.ndarray:
    """Boxes where atan2 jumps or has no limit: they hold the origin or meet y = 0 at some x < 0."""
    straddles = (y_lo <= 0) & (y_hi >= 0)
    return np.asarray(straddles & (x_lo <= 0))


def _python_mod(xp: Any) -> Callable[[Any, Any], Any]:
    """Python's (and numpy's) a % b from the exact C fmod, one definition for numpy and torch. A
    subnormal divisor counts as 0 (NaN): torch's vectorised fmod flushes it to 0, numpy's does not."""
    def mod(a: Any, b: Any) -> Any:
        r = xp.fmod(a, b)
        r = xp.where((r != 0) & ((r < 0) != (b < 0)), r + b, r)
        return xp.where(xp.abs(b) >= _TINY, r, math.nan)
    return mod


def _one_period(a_lo: np.ndarray, a_hi: np.ndarray, b_lo: np.ndarray, b_hi: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray]:
    """(k, inside): whether a / b stays clearly inside one period [k, k + 1) over the whole box (its
    extremes are at the corners; 4 spacings of slack for the division's rounding), for mod's
    enclosure and for where its derivative holds."""
    with np.errstate(all="ignore"):
        q = [a / b for a in (a_lo, a_hi) for b in (b_lo, b_hi)]
        q_lo, q_hi = _least(q), _greatest(q)
        k = np.floor(q_lo)
        slack = 4 * np.spacing(np.maximum(np.abs(q_lo), np.abs(q_hi)) + 1.0)
        inside = (q_lo - k > slack) & (k + 1 - q_hi > slack)
    return k, np.asarray(inside & ~((b_lo < _TINY) & (b_hi > -_TINY)))


def _mod(a_lo: np.ndarray, a_hi: np.ndarray, b_lo: np.ndarray, b_hi: np.ndarray) -> Bounds:
    """mod(a, b) = a - b floor(a / b) (the sign of the divisor, as numpy and Python) over boxes: in
    [0, b] for b > 0, [b, 0] for b < 0 (closed: rounding reaches the ends). Where a / b stays clearly
    inside one period [k, k + 1) (:func:`_one_period`), it is a - k b there: that interval, widened by
    4 spacings of what it is computed from, within the former."""
    pos, neg = b_lo > 0, b_hi < 0
    lo = np.where(pos, 0.0, b_lo)
    hi = np.where(neg, 0.0, b_hi)
    k, one_period = _one_period(a_lo, a_hi, b_lo, b_hi)
    with np.errstate(all="ignore"):
        kb_lo, kb_hi = np.minimum(k * b_lo, k * b_hi), np.maximum(k * b_lo, k * b_hi)
        eps = 4 * np.spacing(_greatest([np.abs(a_lo), np.abs(a_hi), np.abs(kb_lo), np.abs(kb_hi)]))
        s_lo, s_hi = a_lo - kb_hi - eps, a_hi - kb_lo + eps
    return np.where(one_period, np.maximum(lo, s_lo), lo), np.where(one_period, np.minimum(hi, s_hi), hi)


def _may_jump(a_lo: np.ndarray, a_hi: np.ndarray, b_lo: np.ndarray, b_hi: np.ndarray) -> np.ndarray:
    """Boxes where mod(a, b) may jump: a / b may reach a whole number (or b may be 0)."""
    return ~_one_period(a_lo, a_hi, b_lo, b_hi)[1]


def _ones(y: np.ndarray, x: np.ndarray) -> Bounds:
    one = np.ones(np.broadcast_shapes(np.shape(y), np.shape(x)))
    return one, one


def _floor(lo: np.ndarray, hi: np.ndarray) -> Bounds:
    return np.floor(lo), np.floor(hi)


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
    Function("atan2", 2, lambda xp: xp.arctan2, _atan2,
             lambda a, d: _mul(BinOp("/", BinOp("-", _mul(a[1], d[0]), _mul(a[0], d[1])),
                                     BinOp("+", BinOp("^", a[0], Num(2.0)), BinOp("^", a[1], Num(2.0)))),
                               Call("nocut", a)),
             meaning="atan2(y, x): the angle of the point (x, y), in [-pi, pi]"),
    Function("mod", 2, lambda xp: _python_mod(xp), _mod,
             lambda a, d: _mul(BinOp("-", d[0], _mul(d[1], Call("floor", (BinOp("/", a[0], a[1]),)))),
                               Call("nojump", a)),
             Domain(lambda a_lo, a_hi, b_lo, b_hi: (b_lo < _TINY) & (b_hi > -_TINY), "mod by a value that may be 0",
                    "keep mod's divisor away from 0", argument=1),
             meaning="mod(a, b) = a - b floor(a / b), with the sign of b (as Python's %)"),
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
    # the derivatives of mod and atan2 hold only between their jumps: they are multiplied by a factor 1
    # (nojump, nocut) that leaves its domain over a box holding a jump, so that no mean-value form (and
    # no Lipschitz bound) is formed across one; a factor, so that simplifying the rest cannot drop it
    Function("floor", 1, lambda xp: xp.floor, _floor, lambda a, d: Num(0.0), internal=True,
             meaning="the floor, in mod's derivative"),
    Function("nojump", 2, lambda xp: lambda a, b: xp.ones_like(a * b), lambda *b: _ones(b[0], b[2]),
             lambda a, d: Num(0.0),
             Domain(_may_jump, "mod jumps (where a / b is a whole number) or divides by 0 in the range",
                    "a derivative of mod exists only between its jumps"),
             internal=True, meaning="1 between mod's jumps (in mod's derivative)"),
    Function("nocut", 2, lambda xp: lambda y, x: xp.ones_like(y * x), lambda *b: _ones(b[0], b[2]),
             lambda a, d: Num(0.0),
             Domain(_meets_cut, "atan2 jumps (at y = 0, x < 0) or has no limit (at 0, 0) in the range",
                    "a derivative of atan2 exists only off its branch cut"),
             internal=True, meaning="1 off atan2's branch cut (in atan2's derivative)"),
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
