"""Reference semantics of formulas on finite traces, written straight from docs/language.md.

This is the oracle: the automaton, the product and the Monte Carlo checks are all tested against
:func:`holds`. It favours obviousness over speed (a memoised recursion over positions).

A trace is a sequence of sets of region names, ``trace[t]`` the regions containing ``x_t``; positions
are 0 .. len(trace) - 1 and steps past the end do not exist:

- ``X f``: the next step exists and f holds there (strong next);
- ``F[a,b] f``: f at some existing step in [t+a, t+b]; unbounded: in [t, end];
- ``G[a,b] f``: f at every existing step in [t+a, t+b]; unbounded: in [t, end];
- ``f U[a,b] g``: g at some existing step k in [t+a, t+b], f at every step in [t, k);
- ``f R[a,b] g`` is ``!(!f U[a,b] !g)``; ``f W[a,b] g`` is ``(f U[a,b] g) | G[0,b] f``.
"""

from __future__ import annotations

import functools
from typing import AbstractSet, Sequence

from . import formula as L


def holds(formula: L.Formula, trace: Sequence[AbstractSet[str]], position: int = 0) -> bool:
    """Whether ``formula`` holds at ``position`` of the finite ``trace`` (a non-empty sequence)."""
    letters = tuple(frozenset(letter) for letter in trace)
    if not letters:
        raise ValueError("holds: a trace has at least one position (x_0)")
    if not 0 <= position < len(letters):
        raise ValueError(f"holds: position {position} is not in the trace (0 .. {len(letters) - 1})")
    return _Evaluator(letters).at(formula, position)


class _Evaluator:
    def __init__(self, letters: tuple[frozenset[str], ...]) -> None:
        self.letters = letters
        self.end = len(letters) - 1
        self.at = functools.lru_cache(maxsize=None)(self._at)

    def _steps(self, t: int, bounds: L.Bounds | None) -> range:
        """The existing steps of [t+a, t+b] (all of [t, end] when unbounded)."""
        if bounds is None:
            return range(t, self.end + 1)
        return range(t + bounds.lo, min(t + bounds.hi, self.end) + 1)

    def _at(self, f: L.Formula, t: int) -> bool:
        if isinstance(f, L.Const):
            return f.value
        if isinstance(f, L.Atom):
            return f.name in self.letters[t]
        if isinstance(f, L.Not):
            return not self.at(f.arg, t)
        if isinstance(f, L.And):
            return self.at(f.left, t) and self.at(f.right, t)
        if isinstance(f, L.Or):
            return self.at(f.left, t) or self.at(f.right, t)
        if isinstance(f, L.Implies):
            return (not self.at(f.left, t)) or self.at(f.right, t)
        if isinstance(f, L.Iff):
            return self.at(f.left, t) == self.at(f.right, t)
        if isinstance(f, L.Next):
            return t + 1 <= self.end and self.at(f.arg, t + 1)
        if isinstance(f, L.Finally):
            return any(self.at(f.arg, k) for k in self._steps(t, f.bounds))
        if isinstance(f, L.Globally):
            return all(self.at(f.arg, k) for k in self._steps(t, f.bounds))
        if isinstance(f, L.Until):
            return self._until(f.left, f.right, f.bounds, t)
        if isinstance(f, L.Release):
            return not self._until(L.Not(f.left), L.Not(f.right), f.bounds, t)
        if isinstance(f, L.WeakUntil):
            g_bounds = None if f.bounds is None else L.Bounds(0, f.bounds.hi)
            return self._until(f.left, f.right, f.bounds, t) or all(
                self.at(f.left, k) for k in self._steps(t, g_bounds))
        raise TypeError(f"not a formula: {f!r}")

    def _until(self, left: L.Formula, right: L.Formula, bounds: L.Bounds | None, t: int) -> bool:
        return any(self.at(right, k) and all(self.at(left, j) for j in range(t, k))
                   for k in self._steps(t, bounds))
