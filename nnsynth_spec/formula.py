"""The formula AST of the specification language (bounded LTL over finite traces, Spot's syntax).

Nodes are frozen dataclasses; spans never take part in equality. ``X[k] f`` is stored as k nested
:class:`Next` nodes, ``F[a:b]`` as ``F[a,b]``, so equal meanings written alike compare equal.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

from .diagnostics import Span


@dataclass(frozen=True)
class Bounds:
    """An inclusive interval of steps ``[lo, hi]`` on a temporal operator."""

    lo: int
    hi: int
    span: Span | None = field(default=None, compare=False, repr=False, kw_only=True)

    def __str__(self) -> str:
        return f"[{self.lo},{self.hi}]"


@dataclass(frozen=True)
class Formula:
    span: Span | None = field(default=None, compare=False, repr=False, kw_only=True)

    def __str__(self) -> str:
        return to_source(self)


@dataclass(frozen=True)
class Const(Formula):
    value: bool


@dataclass(frozen=True)
class Atom(Formula):
    name: str


@dataclass(frozen=True)
class Not(Formula):
    arg: Formula


@dataclass(frozen=True)
class And(Formula):
    left: Formula
    right: Formula


@dataclass(frozen=True)
class Or(Formula):
    left: Formula
    right: Formula


@dataclass(frozen=True)
class Implies(Formula):
    left: Formula
    right: Formula


@dataclass(frozen=True)
class Iff(Formula):
    left: Formula
    right: Formula


@dataclass(frozen=True)
class Next(Formula):
    """Strong next: false at the last position of the trace."""

    arg: Formula


@dataclass(frozen=True)
class Finally(Formula):
    arg: Formula
    bounds: Bounds | None = None


@dataclass(frozen=True)
class Globally(Formula):
    arg: Formula
    bounds: Bounds | None = None


@dataclass(frozen=True)
class Until(Formula):
    left: Formula
    right: Formula
    bounds: Bounds | None = None


@dataclass(frozen=True)
class Release(Formula):
    left: Formula
    right: Formula
    bounds: Bounds | None = None


@dataclass(frozen=True)
class WeakUntil(Formula):
    left: Formula
    right: Formula
    bounds: Bounds | None = None


BOOLEAN_BINARY = {And: "&", Or: "|", Implies: "->", Iff: "<->"}
TEMPORAL_BINARY = {Until: "U", Release: "R", WeakUntil: "W"}
TEMPORAL_UNARY = {Finally: "F", Globally: "G"}
# Words a region may not be called: they mean something in a formula.
RESERVED = frozenset({"true", "false", "F", "G", "X", "U", "R", "W"})


def children(f: Formula) -> tuple[Formula, ...]:
    if isinstance(f, (Not, Next, Finally, Globally)):
        return (f.arg,)
    if isinstance(f, (And, Or, Implies, Iff, Until, Release, WeakUntil)):
        return (f.left, f.right)
    return ()


def walk(f: Formula, visit: Callable[[Formula], None]) -> None:
    """Call ``visit`` on every node, parents before children, left to right (no recursion)."""
    stack = [f]
    while stack:
        g = stack.pop()
        visit(g)
        stack.extend(reversed(children(g)))


def atoms(f: Formula) -> set[str]:
    out: set[str] = set()
    walk(f, lambda g: out.add(g.name) if isinstance(g, Atom) else None)
    return out


def is_propositional(f: Formula) -> bool:
    """No temporal operator anywhere."""
    found: list[Formula] = []
    walk(f, lambda g: found.append(g) if isinstance(
        g, (Next, Finally, Globally, Until, Release, WeakUntil)) else None)
    return not found


def first_temporal(f: Formula) -> Formula | None:
    found: list[Formula] = []
    walk(f, lambda g: found.append(g) if isinstance(
        g, (Next, Finally, Globally, Until, Release, WeakUntil)) else None)
    return found[0] if found else None


def bounded_depth(f: Formula) -> int | None:
    """The last step, counted from position 0, that the formula can look at; None when an
    unbounded temporal operator makes it depend on the trace's length.

    F[a,b] g and G[a,b] g: b + depth(g); g U[a,b] h (and R, W): b + max(depth(g), depth(h));
    X g: 1 + depth(g); Boolean operators: the maximum of their operands.
    """
    if isinstance(f, (Const, Atom)):
        return 0
    if isinstance(f, Not):
        return bounded_depth(f.arg)
    if isinstance(f, Next):
        d = bounded_depth(f.arg)
        return None if d is None else 1 + d
    if isinstance(f, (And, Or, Implies, Iff)):
        a, b = bounded_depth(f.left), bounded_depth(f.right)
        return None if a is None or b is None else max(a, b)
    if isinstance(f, (Finally, Globally)):
        d = bounded_depth(f.arg)
        return None if d is None or f.bounds is None else f.bounds.hi + d
    if isinstance(f, (Until, Release, WeakUntil)):
        a, b = bounded_depth(f.left), bounded_depth(f.right)
        if a is None or b is None or f.bounds is None:
            return None
        return f.bounds.hi + max(a, b)
    raise TypeError(f"not a formula: {f!r}")


def required_horizon(f: Formula) -> int:
    """The last step, counted from position 0, that a bounded window of the formula reaches when every
    unbounded operator's window is taken from its start (F g, G g, g U h read at position 0 only).

    A horizon at least this long cuts no bounded window that starts at position 0 or at a fixed offset
    from it; it equals :func:`bounded_depth` when the formula has no unbounded operator. (A window
    nested under an unbounded operator, read at later positions, meets the end of the finite trace as
    the semantics says: that is the meaning of such a formula, not a cut.)
    """
    if isinstance(f, (Const, Atom)):
        return 0
    if isinstance(f, (Not, Next)):
        return (1 if isinstance(f, Next) else 0) + required_horizon(f.arg)
    if isinstance(f, (And, Or, Implies, Iff)):
        return max(required_horizon(f.left), required_horizon(f.right))
    if isinstance(f, (Finally, Globally)):
        return (0 if f.bounds is None else f.bounds.hi) + required_horizon(f.arg)
    if isinstance(f, (Until, Release, WeakUntil)):
        return (0 if f.bounds is None else f.bounds.hi) + max(required_horizon(f.left), required_horizon(f.right))
    raise TypeError(f"not a formula: {f!r}")


# ---------------------------------------------------------------------------------------------
# Printing: precedence levels, loosest first (docs/language.md)

_IMPLICATION, _DISJUNCTION, _CONJUNCTION, _UNTIL, _PREFIX = range(1, 6)


def to_source(f: Formula) -> str:
    """Text in the specification language, with the fewest parentheses that keep the tree."""
    return _print(f, _IMPLICATION)


def _wrap(text: str, level: int, context: int) -> str:
    return f"({text})" if context > level else text


def _bounds(b: Bounds | None) -> str:
    return "" if b is None else str(b)


def _print(f: Formula, context: int) -> str:
    if hasattr(f, "source_text"):  # internal nodes of later stages (the automaton's [more])
        return str(f.source_text())
    if isinstance(f, Const):
        return "true" if f.value else "false"
    if isinstance(f, Atom):
        return f.name
    if isinstance(f, Not):
        return "!" + _print(f.arg, _PREFIX)
    if isinstance(f, Next):
        return "X " + _print(f.arg, _PREFIX)
    if isinstance(f, (Finally, Globally)):
        return f"{TEMPORAL_UNARY[type(f)]}{_bounds(f.bounds)} " + _print(f.arg, _PREFIX)
    if isinstance(f, (Until, Release, WeakUntil)):  # right-associative
        text = (f"{_print(f.left, _PREFIX)} {TEMPORAL_BINARY[type(f)]}{_bounds(f.bounds)} "
                f"{_print(f.right, _UNTIL)}")
        return _wrap(text, _UNTIL, context)
    if isinstance(f, (Implies, Iff)):  # right-associative, one level
        text = f"{_print(f.left, _DISJUNCTION)} {BOOLEAN_BINARY[type(f)]} {_print(f.right, _IMPLICATION)}"
        return _wrap(text, _IMPLICATION, context)
    if isinstance(f, Or):
        return _wrap(f"{_print(f.left, _DISJUNCTION)} | {_print(f.right, _CONJUNCTION)}",
                     _DISJUNCTION, context)
    if isinstance(f, And):
        return _wrap(f"{_print(f.left, _CONJUNCTION)} & {_print(f.right, _UNTIL)}",
                     _CONJUNCTION, context)
    raise TypeError(f"not a formula: {f!r}")
