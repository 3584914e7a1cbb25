"""Interval arithmetic over expression trees: a sound enclosure of an expression over a box.

``enclose(expr, {"x": Interval(lo, hi), ...})`` returns an :class:`Interval` that contains the value
of ``expr`` at every point of the box. Bounds are numpy arrays, so one call encloses many boxes at
once (every cell of a grid, say). Results are rounded outward by one ulp per operation (two for
library functions, whose results may be off by an ulp), so floating-point error cannot make an
enclosure unsound.

Where an expression may leave the domain of a function over the box — ``log`` or ``sqrt`` of a value
that may be negative, a division by an interval containing 0, ``tan`` across a pole, a non-integer
power of a possibly negative base — a :class:`~nnsynth_spec.diagnostics.DomainError` says which
sub-expression, where it is written and what range its argument covers.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Mapping

import numpy as np

from .diagnostics import DomainError
from .expr import BinOp, Call, Expr, Name, Neg, Num, assert_never, children, names, to_source
from .functions import BY_NAME
from .functions import down as _down
from .functions import up as _up
from .numeric import to_numpy

_INF = np.inf


@dataclass(frozen=True)
class Interval:
    """Elementwise intervals ``[lo, hi]``; ``lo`` and ``hi`` broadcast against each other."""

    lo: np.ndarray
    hi: np.ndarray

    @classmethod
    def point(cls, value: float | np.ndarray) -> "Interval":
        v = np.asarray(value, dtype=np.float64)
        return cls(v, v)

    @classmethod
    def of(cls, lo: float | np.ndarray, hi: float | np.ndarray) -> "Interval":
        lo_a, hi_a = np.asarray(lo, dtype=np.float64), np.asarray(hi, dtype=np.float64)
        if np.any(lo_a > hi_a):
            raise ValueError("Interval: lo must not exceed hi")
        return cls(lo_a, hi_a)

    def contains(self, value: np.ndarray) -> np.ndarray:
        return (self.lo <= value) & (value <= self.hi)

    @property
    def width(self) -> np.ndarray:
        return np.asarray(self.hi - self.lo)


def _out(lo: np.ndarray, hi: np.ndarray, ulps: int = 1) -> Interval:
    return Interval(_down(lo, ulps), _up(hi, ulps))


def _range_text(iv: Interval, bad: np.ndarray) -> str:
    lo = np.broadcast_to(iv.lo, bad.shape)[bad]
    hi = np.broadcast_to(iv.hi, bad.shape)[bad]
    return f"[{lo.min():.6g}, {hi.max():.6g}]"


def _domain_error(expr: Expr, what: str, iv: Interval, bad: np.ndarray, hint: str) -> DomainError:
    return DomainError(
        f"{what}: the argument of '{to_source(expr)}' ranges over {_range_text(iv, bad)}",
        expr.span, hint=hint, code="E401",
    )


def _mul(a: Interval, b: Interval) -> Interval:
    with np.errstate(invalid="ignore"):
        p = np.stack(np.broadcast_arrays(a.lo * b.lo, a.lo * b.hi, a.hi * b.lo, a.hi * b.hi))
    # 0 * inf is 0 for the sets involved (a zero factor times a bounded one)
    p = np.where(np.isnan(p), 0.0, p)
    return _out(p.min(axis=0), p.max(axis=0))


def _reciprocal(b: Interval, expr: Expr, divisor: Expr) -> Interval:
    bad = (b.lo <= 0) & (b.hi >= 0)
    if np.any(bad):
        raise DomainError(
            f"division by a value that may be 0: '{to_source(divisor)}' ranges over {_range_text(b, bad)}",
            expr.span, hint="keep the divisor away from 0 over the whole state and input space",
            code="E402",
        )
    with np.errstate(divide="ignore"):
        return _out(1.0 / b.hi, 1.0 / b.lo)


def _int_power(a: Interval, n: int) -> Interval:
    """a^n for an integer n >= 0."""
    if n == 0:
        return Interval.point(np.ones(np.broadcast_shapes(a.lo.shape, a.hi.shape)))
    with np.errstate(over="ignore"):
        plo, phi = np.power(a.lo, n), np.power(a.hi, n)
    if n % 2 == 1:
        return _out(plo, phi, 2)
    lo = np.where(a.lo >= 0, plo, np.where(a.hi <= 0, phi, 0.0))
    hi = np.where(a.lo >= 0, phi, np.where(a.hi <= 0, plo, np.maximum(plo, phi)))
    out = _out(lo, hi, 2)
    return Interval(np.maximum(out.lo, 0.0), out.hi)


def _is_constant(e: Expr, env: Mapping[str, Interval]) -> bool:
    return not (names(e) & set(env))


def enclose(expr: Expr, env: Mapping[str, Interval],
            constants: Mapping[str, float] | None = None) -> Interval:
    """A sound enclosure of ``expr`` over the box ``env`` (name -> Interval)."""
    # Overflow to inf is sound; a NaN bound (inf - inf) widens to the whole line.
    with np.errstate(all="ignore"):
        iv = _Enclosure(env, constants or {}).evaluate(expr)
    return Interval(np.where(np.isnan(iv.lo), -_INF, iv.lo), np.where(np.isnan(iv.hi), _INF, iv.hi))


class _Enclosure:
    """Evaluates a tree in post-order from an explicit stack, not by recursion: the trees it meets
    (symbolic derivatives in particular) can be several times deeper than anything a user wrote."""

    def __init__(self, env: Mapping[str, Interval], constants: Mapping[str, float]) -> None:
        self.env = env
        self.constants = constants
        self._exponents: dict[int, float | None] = {}  # id of a power node -> its constant exponent

    def _operands(self, e: Expr) -> tuple[Expr, ...]:
        """The children whose enclosures ``e`` needs (a constant exponent is evaluated exactly)."""
        if isinstance(e, BinOp) and e.op == "^":
            return (e.left,) if self._constant_exponent(e) is not None else (e.left, e.right)
        return children(e)

    def _constant_exponent(self, e: BinOp) -> float | None:
        key = id(e)
        if key not in self._exponents:
            p = None
            if _is_constant(e.right, self.env):
                # a constant exponent is evaluated exactly, so 2^(3-1) stays an integer power
                with np.errstate(all="ignore"):
                    value = float(to_numpy(e.right, [], self.constants)())
                p = value if math.isfinite(value) else None
            self._exponents[key] = p
        return self._exponents[key]

    def evaluate(self, root: Expr) -> Interval:
        results: list[Interval] = []
        stack: list[tuple[Expr, bool]] = [(root, False)]
        while stack:
            e, operands_done = stack.pop()
            if not operands_done:
                stack.append((e, True))
                stack.extend((c, False) for c in reversed(self._operands(e)))
                continue
            n = len(self._operands(e))
            args = results[len(results) - n:] if n else []
            del results[len(results) - n:]
            results.append(self._node(e, args))
        return results[0]

    def _node(self, e: Expr, args: list[Interval]) -> Interval:
        match e:
            case Num(value=value):
                return Interval.point(value)
            case Name(id=name):
                if name in self.env:
                    return self.env[name]
                if name in self.constants:
                    return Interval.point(self.constants[name])
                raise KeyError(f"unbound name '{name}'")
            case Neg():
                (a,) = args
                return Interval(-a.hi, -a.lo)
            case BinOp():
                return self.binop(e, args)
            case Call():
                return self.call(e, args)
            case _:
                assert_never(e)

    def binop(self, e: BinOp, args: list[Interval]) -> Interval:
        if e.op == "^":
            return self.power(e, args)
        a, b = args
        if e.op == "+":
            return _out(a.lo + b.lo, a.hi + b.hi)
        if e.op == "-":
            return _out(a.lo - b.hi, a.hi - b.lo)
        if e.op == "*":
            return _mul(a, b)
        if e.op == "/":
            return _mul(a, _reciprocal(b, e, e.right))
        raise ValueError(f"unknown operator {e.op}")

    def power(self, e: BinOp, args: list[Interval]) -> Interval:
        base = args[0]
        p = self._constant_exponent(e)
        if p is not None:
            return self.constant_power(e, base, p)
        exponent = args[1]
        # a general power x^y = exp(y log x) needs x > 0; it is monotone in each argument,
        # and y*log(x) is bilinear, so the extremes sit at the corners of the box.
        bad = base.lo <= 0
        if np.any(bad):
            raise _domain_error(e.left, "a power with a variable exponent needs a positive base",
                                base, np.broadcast_to(bad, np.broadcast_shapes(base.lo.shape, base.hi.shape)),
                                "use an integer or constant exponent, or keep the base above 0")
        with np.errstate(over="ignore"):
            c = np.stack(np.broadcast_arrays(
                np.power(base.lo, exponent.lo), np.power(base.lo, exponent.hi),
                np.power(base.hi, exponent.lo), np.power(base.hi, exponent.hi)))
        return _out(c.min(axis=0), c.max(axis=0), 2)

    def constant_power(self, e: BinOp, base: Interval, p: float) -> Interval:
        shape = np.broadcast_shapes(base.lo.shape, base.hi.shape)
        if p == round(p) and abs(p) < 2**53:
            n = int(p)
            if n >= 0:
                return _int_power(base, n)
            return _reciprocal(_int_power(base, -n), e, e)
        if p > 0:
            bad = base.lo < 0
            if np.any(bad):
                raise _domain_error(e.left, f"a non-integer power (^{p:g}) of a value that may be negative",
                                    base, np.broadcast_to(bad, shape), "keep the base at or above 0")
        else:
            bad = base.lo <= 0
            if np.any(bad):
                raise _domain_error(e.left, f"a negative power (^{p:g}) of a value that may be 0 or negative",
                                    base, np.broadcast_to(bad, shape), "keep the base above 0")
        with np.errstate(over="ignore", divide="ignore"):
            a, b = np.power(base.lo, p), np.power(base.hi, p)
        return _out(np.minimum(a, b), np.maximum(a, b), 2)

    def call(self, e: Call, args: list[Interval]) -> Interval:
        f = BY_NAME.get(e.func)
        if f is None:
            raise ValueError(f"unknown function {e.func}")
        if f.domain is not None:
            bad = f.domain.bad(*[bound for iv in args for bound in (iv.lo, iv.hi)])
            if np.any(bad):
                a = args[f.domain.argument]
                shape = np.broadcast_shapes(*[np.shape(b) for iv in args for b in (iv.lo, iv.hi)])
                raise _domain_error(e.args[f.domain.argument], f.domain.message, a,
                                    np.broadcast_to(bad, shape), f.domain.hint)
        lo, hi = f.enclose(*[bound for iv in args for bound in (iv.lo, iv.hi)])
        return Interval(lo, hi)
