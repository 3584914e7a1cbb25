"""Bounded LTL to a deterministic automaton, by formula progression.

A state is a *residual*: the obligation that the rest of the trace must meet, kept in canonical form
(a reduced ordered BDD over its temporal sub-obligations) so that equal residuals merge; a final
Moore minimisation merges residuals that differ in form but accept the same traces. Reading the
letter of position t (the set of regions containing x_t) progresses the residual to the obligation
on positions t+1, t+2, ...; the run accepts when, after the last letter, the residual is met by the
empty rest ("nullable").

The residual semantics extends the finite-trace semantics to a possibly empty rest: atoms, ``X``,
``F`` and ``U`` need a position and are false on it; ``G`` and ``R`` constrain only existing positions
and are true on it. The residual of the strong next ``X f`` is ``[more] & f``, where the internal
:class:`More` means "the trace goes on" — which is what makes ``X`` false at the last position.
Progression is correct when ``σ·w ⊨ f  ⟺  w ⊨ prog(f, σ)`` for every rest ``w``, empty or not; the
tests check the automaton against the reference semantics of :mod:`nnsynth_spec.semantics`.
"""

from __future__ import annotations

import functools
import itertools
from dataclasses import dataclass
from typing import TYPE_CHECKING, AbstractSet, Hashable, Iterable, Sequence

import numpy as np

from . import formula as L
from .diagnostics import ResourceError
from .limits import MAX_AUTOMATON_LETTERS, MAX_AUTOMATON_STATES, MAX_MINIMIZE_ENTRIES, MAX_RESIDUAL_NODES

if TYPE_CHECKING:
    import networkx as nx

    from .spec import Spec

TRUE = L.Const(True)
FALSE = L.Const(False)


@dataclass(frozen=True)
class More(L.Formula):
    """Internal: true at every existing position, false on the empty rest of a trace."""

    def source_text(self) -> str:
        return "[more]"


MORE = More()

# ---------------------------------------------------------------------------------------------
# Normal form of user formulas: -> and W expanded, constants folded, operands ordered


@functools.lru_cache(maxsize=None)
def _key(f: L.Formula) -> str:
    return repr(f)


@functools.lru_cache(maxsize=None)
def atoms(f: L.Formula) -> frozenset[str]:
    return frozenset(L.atoms(f))


def _not(f: L.Formula) -> L.Formula:
    if isinstance(f, L.Const):
        return L.Const(not f.value)
    return f.arg if isinstance(f, L.Not) else L.Not(f)


def _assoc(cls: type[L.And] | type[L.Or], unit: L.Const, parts: list[L.Formula]) -> L.Formula:
    zero = L.Const(not unit.value)
    flat: dict[L.Formula, None] = {}
    stack = list(parts)
    while stack:
        p = stack.pop()
        if isinstance(p, cls):
            stack += [p.left, p.right]
        elif p == zero:
            return zero
        elif p != unit:
            flat[p] = None
    items = sorted(flat, key=_key)
    if not items:
        return unit
    out = items[-1]
    for p in reversed(items[:-1]):
        out = cls(p, out)
    return out


def normalize(f: L.Formula) -> L.Formula:
    """A user formula with -> and W expanded (docs/language.md's definitions) and constants folded."""
    if isinstance(f, (L.Const, L.Atom, More)):
        return f
    if isinstance(f, L.Not):
        return _not(normalize(f.arg))
    if isinstance(f, L.And):
        return _assoc(L.And, TRUE, [normalize(f.left), normalize(f.right)])
    if isinstance(f, L.Or):
        return _assoc(L.Or, FALSE, [normalize(f.left), normalize(f.right)])
    if isinstance(f, L.Implies):
        return _assoc(L.Or, FALSE, [_not(normalize(f.left)), normalize(f.right)])
    if isinstance(f, L.Iff):
        a, b = normalize(f.left), normalize(f.right)
        if isinstance(a, L.Const):
            return b if a.value else _not(b)
        if isinstance(b, L.Const):
            return a if b.value else _not(a)
        return L.Iff(*sorted((a, b), key=_key))
    if isinstance(f, L.Next):
        arg = normalize(f.arg)
        return FALSE if arg == FALSE else L.Next(arg)
    if isinstance(f, L.Finally):
        arg = normalize(f.arg)
        return FALSE if arg == FALSE else L.Finally(arg, _plain(f.bounds))
    if isinstance(f, L.Globally):
        arg = normalize(f.arg)
        return TRUE if arg == TRUE else L.Globally(arg, _plain(f.bounds))
    if isinstance(f, L.Until):
        left, right = normalize(f.left), normalize(f.right)
        return FALSE if right == FALSE else L.Until(left, right, _plain(f.bounds))
    if isinstance(f, L.Release):
        left, right = normalize(f.left), normalize(f.right)
        return TRUE if right == TRUE else L.Release(left, right, _plain(f.bounds))
    if isinstance(f, L.WeakUntil):
        # f W[a,b] g = (f U[a,b] g) | G[0,b] f  (docs/language.md); unbounded: (f U g) | G f
        g_bounds = None if f.bounds is None else L.Bounds(0, f.bounds.hi)
        return normalize(L.Or(L.Until(f.left, f.right, f.bounds), L.Globally(f.left, g_bounds)))
    raise TypeError(f"not a formula: {f!r}")


def _plain(b: L.Bounds | None) -> L.Bounds | None:
    return None if b is None else L.Bounds(b.lo, b.hi)


def _shift(b: L.Bounds) -> L.Bounds:
    return L.Bounds(b.lo - 1, b.hi - 1)


# ---------------------------------------------------------------------------------------------
# Residuals as reduced ordered BDDs over their temporal "leaves"
#
# A leaf is an atom, [more], or a formula whose top operator is temporal (X, F, G, U, R). A residual
# is a Boolean function of leaves, kept as a BDD node: equal functions are the same node, so
# absorption, distribution and the like never make equal residuals look different. Leaves are finite
# in number (subformulas with shifted intervals), so the construction terminates.

_LEAF_TYPES = (L.Atom, More, L.Next, L.Finally, L.Globally, L.Until, L.Release)


def _leaf_nullable(f: L.Formula) -> bool:
    """A leaf on the empty rest of a trace: atoms, X, F, U need a position; G and R hold."""
    return isinstance(f, (L.Globally, L.Release))


class _Residuals:
    """The BDD manager of one construction, with progression and nullability."""

    FALSE, TRUE = 0, 1

    def __init__(self) -> None:
        self.node: list[tuple[int, int, int]] = [(-1, 0, 0), (-1, 1, 1)]  # (leaf, low, high)
        self.unique: dict[tuple[int, int, int], int] = {}
        self.leaves: list[L.Formula] = []
        self.leaf_id: dict[L.Formula, int] = {}
        self._and: dict[tuple[int, int], int] = {}
        self._not: dict[int, int] = {}
        self._from: dict[L.Formula, int] = {}
        self._prog: dict[tuple[int, frozenset[str]], int] = {}
        self._prog_leaf: dict[tuple[int, frozenset[str]], int] = {}
        self._nullable: dict[int, bool] = {0: False, 1: True}
        self._atoms: dict[int, frozenset[str]] = {0: frozenset(), 1: frozenset()}

    # --- the BDD -------------------------------------------------------------------------
    def mk(self, leaf: int, low: int, high: int) -> int:
        if low == high:
            return low
        key = (leaf, low, high)
        n = self.unique.get(key)
        if n is None:
            n = len(self.node)
            self.node.append(key)
            self.unique[key] = n
        return n

    def var(self, f: L.Formula) -> int:
        i = self.leaf_id.get(f)
        if i is None:
            i = len(self.leaves)
            self.leaves.append(f)
            self.leaf_id[f] = i
        return self.mk(i, self.FALSE, self.TRUE)

    def neg(self, a: int) -> int:
        if a < 2:
            return 1 - a
        r = self._not.get(a)
        if r is None:
            leaf, low, high = self.node[a]
            r = self.mk(leaf, self.neg(low), self.neg(high))
            self._not[a] = r
        return r

    def conj(self, a: int, b: int) -> int:
        if a == self.FALSE or b == self.FALSE:
            return self.FALSE
        if a == self.TRUE:
            return b
        if b == self.TRUE or a == b:
            return a
        if a > b:
            a, b = b, a
        r = self._and.get((a, b))
        if r is None:
            (va, la, ha), (vb, lb, hb) = self.node[a], self.node[b]
            v = min(va, vb)
            a0, a1 = (la, ha) if va == v else (a, a)
            b0, b1 = (lb, hb) if vb == v else (b, b)
            r = self.mk(v, self.conj(a0, b0), self.conj(a1, b1))
            self._and[(a, b)] = r
        return r

    def disj(self, a: int, b: int) -> int:
        return self.neg(self.conj(self.neg(a), self.neg(b)))

    def iff(self, a: int, b: int) -> int:
        return self.disj(self.conj(a, b), self.conj(self.neg(a), self.neg(b)))

    # --- formulas <-> BDDs ---------------------------------------------------------------
    def of(self, f: L.Formula) -> int:
        """The BDD of a normalized formula."""
        r = self._from.get(f)
        if r is not None:
            return r
        if isinstance(f, L.Const):
            r = self.TRUE if f.value else self.FALSE
        elif isinstance(f, _LEAF_TYPES):
            r = self.var(f)
        elif isinstance(f, L.Not):
            r = self.neg(self.of(f.arg))
        elif isinstance(f, L.And):
            r = self.conj(self.of(f.left), self.of(f.right))
        elif isinstance(f, L.Or):
            r = self.disj(self.of(f.left), self.of(f.right))
        elif isinstance(f, L.Iff):
            r = self.iff(self.of(f.left), self.of(f.right))
        else:
            raise TypeError(f"not a normalized formula: {f!r}")
        self._from[f] = r
        return r

    def formula(self, n: int) -> L.Formula:
        """A readable formula for node n (if-then-else patterns folded into & and |)."""
        if n < 2:
            return L.Const(n == self.TRUE)
        leaf, low, high = self.node[n]
        v = self.leaves[leaf]
        if low == self.FALSE:
            return v if high == self.TRUE else L.And(v, self.formula(high))
        if high == self.FALSE:
            return L.Not(v) if low == self.TRUE else L.And(L.Not(v), self.formula(low))
        if high == self.TRUE:
            return L.Or(v, self.formula(low))
        if low == self.TRUE:
            return L.Or(L.Not(v), self.formula(high))
        return L.Or(L.And(v, self.formula(high)), L.And(L.Not(v), self.formula(low)))

    def atoms(self, n: int) -> frozenset[str]:
        r = self._atoms.get(n)
        if r is None:
            leaf, low, high = self.node[n]
            r = atoms(self.leaves[leaf]) | self.atoms(low) | self.atoms(high)
            self._atoms[n] = r
        return r

    def nullable(self, n: int) -> bool:
        r = self._nullable.get(n)
        if r is None:
            leaf, low, high = self.node[n]
            r = self.nullable(high if _leaf_nullable(self.leaves[leaf]) else low)
            self._nullable[n] = r
        return r

    # --- progression ---------------------------------------------------------------------
    def progress(self, n: int, letter: frozenset[str]) -> int:
        """The residual on positions t+1, ... after reading ``letter`` (the regions true at t)."""
        if n < 2:
            return n
        key = (n, letter)
        r = self._prog.get(key)
        if r is None:
            leaf, low, high = self.node[n]
            now = self.progress_leaf(leaf, letter)
            r = self.disj(self.conj(now, self.progress(high, letter)),
                          self.conj(self.neg(now), self.progress(low, letter)))
            self._prog[key] = r
        return r

    def progress_leaf(self, leaf: int, letter: frozenset[str]) -> int:
        key = (leaf, letter)
        r = self._prog_leaf.get(key)
        if r is None:
            r = self._progress_leaf(self.leaves[leaf], letter)
            self._prog_leaf[key] = r
        return r

    def _now(self, f: L.Formula, letter: frozenset[str]) -> int:
        return self.progress(self.of(f), letter)

    def _progress_leaf(self, f: L.Formula, letter: frozenset[str]) -> int:
        if isinstance(f, L.Atom):
            return self.TRUE if f.name in letter else self.FALSE
        if isinstance(f, More):
            return self.TRUE
        if isinstance(f, L.Next):  # strong: the next position must exist
            return self.conj(self.var(MORE), self.of(f.arg))
        b: L.Bounds | None = getattr(f, "bounds", None)  # the bounded operators below all have one
        if isinstance(f, (L.Finally, L.Globally)):
            join = self.disj if isinstance(f, L.Finally) else self.conj
            cls = type(f)
            if b is None:
                return join(self._now(f.arg, letter), self.var(f))
            if b.lo > 0:
                return self.var(cls(f.arg, _shift(b)))
            now = self._now(f.arg, letter)
            return join(now, self.var(cls(f.arg, L.Bounds(0, b.hi - 1)))) if b.hi >= 1 else now
        if isinstance(f, L.Until):
            left, right = self._now(f.left, letter), self._now(f.right, letter)
            if b is None:
                return self.disj(right, self.conj(left, self.var(f)))
            if b.lo > 0:
                return self.conj(left, self.var(L.Until(f.left, f.right, _shift(b))))
            if b.hi == 0:
                return right
            return self.disj(right, self.conj(left, self.var(L.Until(f.left, f.right, L.Bounds(0, b.hi - 1)))))
        if isinstance(f, L.Release):  # the dual of U: f R g = !(!f U !g)
            left, right = self._now(f.left, letter), self._now(f.right, letter)
            if b is None:
                return self.conj(right, self.disj(left, self.var(f)))
            if b.lo > 0:
                return self.disj(left, self.var(L.Release(f.left, f.right, _shift(b))))
            if b.hi == 0:
                return right
            return self.conj(right, self.disj(left, self.var(L.Release(f.left, f.right, L.Bounds(0, b.hi - 1)))))
        raise TypeError(f"not a leaf: {f!r}")


# ---------------------------------------------------------------------------------------------
# The automaton


class AutomatonTooLarge(ResourceError):
    """The formula's automaton exceeds a cap of :mod:`nnsynth_spec.limits` (E604): raised as soon as
    the construction passes it, before the states or tables beyond it exist."""


def _minimize(tables: list[np.ndarray], state_bits: list[np.ndarray], accepting: np.ndarray) -> np.ndarray:
    """Moore partition refinement; returns the class of every state (class 0 holds state 0).

    States are compared on every letter over the regions the automaton reads (up to 2^14 letters,
    and MAX_MINIMIZE_ENTRIES states x letters); beyond that, on their own tables only (sound: never
    merges states that differ)."""
    n = len(tables)
    used = sorted({int(b) for bits in state_bits for b in bits})
    position = {b: j for j, b in enumerate(used)}
    if len(used) <= 14 and n << len(used) <= MAX_MINIMIZE_ENTRIES:
        letters = np.arange(1 << len(used), dtype=np.int64)  # bit j: region used[j]
        full = np.empty((n, letters.size), dtype=np.int64)
        for s in range(n):
            local = np.zeros(letters.size, dtype=np.int64)
            for i, bit in enumerate(state_bits[s]):
                local |= ((letters >> position[int(bit)]) & 1) << i
            full[s] = tables[s][local]
        rows = full.tolist()
        keys: list[Hashable] = [bool(a) for a in accepting.tolist()]
    else:  # own tables: states that read other regions never share a class
        rows = [t.tolist() for t in tables]
        keys = [(bool(a), tuple(b.tolist())) for a, b in zip(accepting.tolist(), state_bits)]
    cls = _refine(rows, keys)
    # renumber classes in order of first appearance so that the initial state is class 0
    order: dict[int, int] = {}
    for c in cls:
        order.setdefault(c, len(order))
    return np.array([order[c] for c in cls], dtype=np.int64)


def _refine(rows: list[list[int]], keys: list[Hashable]) -> list[int]:
    """The coarsest partition of the states that separates different ``keys`` and in which the states
    of a class reach the same classes on every column of ``rows`` (Moore's refinement).

    A worklist version: a round recomputes the signatures (successor classes) of the predecessors of
    the states whose class changed in the round before, and nothing else, so a chain of n states
    (what every bounded operator unrolls into) costs O(n), not the O(n^2) of recomputing every state
    each round. Invariant: at the start of a round, the members of a class that the round does not
    touch share one signature (``sig[c]``); a split moves only touched states to new classes."""
    n = len(rows)
    ids: dict[Hashable, int] = {}
    cls = [ids.setdefault(k, len(ids)) for k in keys]
    n_cls = len(ids)
    size = [0] * (n + 1)
    for c in cls:
        size[c] += 1
    sig: list[tuple[int, ...] | None] = [None] * (n + 1)
    preds: list[list[int]] = [[] for _ in range(n)]
    for s, row in enumerate(rows):
        for t in set(row):
            preds[t].append(s)
    touched: Iterable[int] = range(n)
    while True:
        groups: dict[tuple[int, tuple[int, ...]], list[int]] = {}
        for s in touched:
            groups.setdefault((cls[s], tuple([cls[t] for t in rows[s]])), []).append(s)
        by_class: dict[int, list[tuple[tuple[int, ...], list[int]]]] = {}
        for (c, signature), members in groups.items():
            by_class.setdefault(c, []).append((signature, members))
        changed: list[int] = []
        for c, parts in by_class.items():
            if size[c] > sum(len(m) for _, m in parts):  # untouched members keep c and their signature
                keep = next((j for j, (signature, _) in enumerate(parts) if signature == sig[c]), -1)
            else:
                keep = max(range(len(parts)), key=lambda j: len(parts[j][1]))
                sig[c] = parts[keep][0]
            for j, (signature, members) in enumerate(parts):
                if j == keep:
                    continue
                for s in members:
                    cls[s] = n_cls
                size[n_cls], sig[n_cls] = len(members), signature
                size[c] -= len(members)
                n_cls += 1
                changed += members
        if not changed:
            return cls
        touched = {p for s in changed for p in preds[s]}


class Automaton:
    """A deterministic automaton over letters (sets of region names), accepting at the trace's end.

    ``graph`` is a networkx DiGraph: node ``s`` has ``formula`` (the residual), ``text``,
    ``accepting`` and ``atoms`` (the regions whose truth decides its next state); edge ``s -> t``
    has ``letters``: the valuations of ``atoms(s)`` that lead there (each a frozenset of the true
    ones). ``table[s][m]`` is the next state for the valuation whose bit ``i`` tells whether
    ``atoms(s)[i]`` is true.
    """

    def __init__(self, formula: L.Formula, regions: Sequence[str] | None = None,
                 max_states: int = MAX_AUTOMATON_STATES, max_letters: int = MAX_AUTOMATON_LETTERS) -> None:
        """Build the automaton of ``formula`` by progression over ``regions`` (default: the ones it
        reads), then minimise it. Long: one worklist loop whose counters the caps check as it runs
        (E604 before any state beyond a cap exists); split, those counters would travel between
        functions."""
        start = normalize(formula)
        self.regions: tuple[str, ...] = tuple(regions) if regions is not None else tuple(sorted(atoms(start)))
        order = {r: i for i, r in enumerate(self.regions)}
        missing = atoms(start) - set(order)
        if missing:
            raise ValueError(f"Automaton: the formula names regions not in the list: {sorted(missing)}")
        bdd = _Residuals()
        nodes = [bdd.of(start)]
        ids = {nodes[0]: 0}
        tables: list[np.ndarray] = []
        state_atoms: list[tuple[str, ...]] = []
        s = 0
        letters_so_far = 0
        span = getattr(formula, "span", None)
        while s < len(nodes):
            n = nodes[s]
            mine = tuple(sorted(bdd.atoms(n), key=order.__getitem__))
            letters_so_far += 1 << len(mine)  # checked before the row exists: 2^|atoms| entries
            if letters_so_far > max_letters:
                raise AutomatonTooLarge(
                    f"the formula's automaton needs more than {max_letters:,} transitions (state {s} alone "
                    f"reads {len(mine)} regions: {2 ** len(mine):,} letters)", span, code="E604",
                    hint="use fewer regions in one obligation, or combine regions into one",
                    needed=letters_so_far, limit=max_letters, unit="transitions", knob="the formula's regions")
            row = np.empty(1 << len(mine), dtype=np.int64)
            for m in range(1 << len(mine)):
                letter = frozenset(a for i, a in enumerate(mine) if m >> i & 1)
                g = bdd.progress(n, letter)
                if g not in ids:
                    if len(nodes) >= max_states:
                        raise AutomatonTooLarge(
                            f"the formula's automaton has more than {max_states:,} states, the most nnsynth "
                            "builds", span, code="E604",
                            hint="shorten the intervals of its temporal operators (each step of F[0,k] or "
                                 "G[0,k] is a state), or nest fewer of them",
                            needed=len(nodes) + 1, limit=max_states, unit="automaton states",
                            knob="the formula's intervals")
                    ids[g] = len(nodes)
                    nodes.append(g)
                row[m] = ids[g]
            tables.append(row)
            state_atoms.append(mine)
            s += 1
            if len(bdd.node) > MAX_RESIDUAL_NODES:  # nested windows: each state's residual grows too
                raise AutomatonTooLarge(
                    f"the formula's automaton is too large to build: after {len(nodes):,} states its residual "
                    f"formulas hold more than {MAX_RESIDUAL_NODES:,} nodes", span, code="E604",
                    hint="shorten the intervals of nested temporal operators (F[0,a] (p & F[0,b] q) tracks "
                         "every pending window), or nest fewer of them",
                    needed=len(bdd.node), limit=MAX_RESIDUAL_NODES, unit="residual formula nodes",
                    knob="the formula's nested intervals")
        bits = [np.array([order[a] for a in mine], dtype=np.int64) for mine in state_atoms]
        accepting = np.array([bdd.nullable(n) for n in nodes], dtype=bool)
        cls = _minimize(tables, bits, accepting) if len(nodes) > 1 else np.zeros(1, dtype=np.int64)
        # one representative per class: the first state of the breadth-first order
        reps = np.full(int(cls.max()) + 1, -1, dtype=np.int64)
        for state in range(len(nodes) - 1, -1, -1):
            reps[cls[state]] = state
        self.initial = 0
        self.formulas: tuple[L.Formula, ...] = tuple(bdd.formula(nodes[r]) for r in reps)
        self.atoms: tuple[tuple[str, ...], ...] = tuple(state_atoms[r] for r in reps)
        self.table: tuple[np.ndarray, ...] = tuple(cls[tables[r]] for r in reps)
        self.accepting = accepting[reps]
        self._bits = tuple(bits[r] for r in reps)
        self.accept_sink = self._sink(True)
        self.reject_sink = self._sink(False)

    def _sink(self, accepting: bool) -> int | None:
        for s, row in enumerate(self.table):
            if bool(self.accepting[s]) == accepting and np.all(row == s):
                return s
        return None

    def __len__(self) -> int:
        return len(self.formulas)

    def is_sink(self, s: int) -> bool:
        return s == self.accept_sink or s == self.reject_sink

    def text(self, s: int) -> str:
        return L.to_source(self.formulas[s])

    def step(self, s: int, letter: AbstractSet[str]) -> int:
        m = 0
        for i, a in enumerate(self.atoms[s]):
            if a in letter:
                m |= 1 << i
        return int(self.table[s][m])

    def step_masks(self, s: int, masks: np.ndarray) -> np.ndarray:
        """Next states for many letters given as bitmasks over ``regions`` (bit i: regions[i])."""
        masks = np.asarray(masks, dtype=np.int64)
        local = np.zeros(masks.shape, dtype=np.int64)
        for i, bit in enumerate(self._bits[s]):
            local |= ((masks >> bit) & 1) << i
        return self.table[s][local]

    def run(self, trace: Sequence[AbstractSet[str]]) -> list[int]:
        """The states after each letter (the state after reading x_0 .. x_t at index t)."""
        states, s = [], self.initial
        for letter in trace:
            s = self.step(s, letter)
            states.append(s)
        return states

    def accepts(self, trace: Sequence[AbstractSet[str]]) -> bool:
        if len(trace) == 0:
            raise ValueError("accepts: a trace has at least one position (x_0)")
        return bool(self.accepting[self.run(trace)[-1]])

    @functools.cached_property
    def graph(self) -> "nx.DiGraph":
        """The automaton as a networkx graph (built on first use: networkx loads only then)."""
        import networkx as nx

        g = nx.DiGraph()
        for s, f in enumerate(self.formulas):
            kind = "accept" if s == self.accept_sink else "reject" if s == self.reject_sink else "live"
            g.add_node(s, formula=f, text=L.to_source(f), accepting=bool(self.accepting[s]),
                       atoms=self.atoms[s], kind=kind)
        for s, row in enumerate(self.table):
            mine = self.atoms[s]
            for m, t in enumerate(row.tolist()):
                letter = frozenset(a for i, a in enumerate(mine) if m >> i & 1)
                if g.has_edge(s, t):
                    g.edges[s, t]["letters"].append(letter)
                else:
                    g.add_edge(s, t, letters=[letter])
        return g

    def guard_text(self, s: int, t: int) -> str:
        """The letters of edge s -> t as a short Boolean formula over atoms(s)."""
        mine = self.atoms[s]
        letters = self.graph.edges[s, t]["letters"]
        minterms = [sum(1 << i for i, a in enumerate(mine) if a in letter) for letter in letters]
        cubes = _cover(minterms, len(mine))
        if cubes == [(0, 0)]:
            return "true"
        terms = []
        for care, value in cubes:
            lits = [a if value >> i & 1 else f"!{a}" for i, a in enumerate(mine) if care >> i & 1]
            terms.append(" & ".join(lits))
        return " | ".join(f"({x})" if len(cubes) > 1 and "&" in x else x for x in terms)

    def to_dot(self, name: str = "automaton") -> str:
        """Graphviz DOT: double circles accept at the end of the trace; the initial state has an arrow."""
        def esc(text: str) -> str:
            return text.replace("\\", "\\\\").replace('"', '\\"')

        lines = [f'digraph "{esc(name)}" {{', "  rankdir=LR;", '  node [shape=circle, fontname="monospace"];',
                 '  start [shape=point];', f"  start -> {self.initial};"]
        for s in self.graph.nodes:
            shape = "doublecircle" if self.accepting[s] else "circle"
            lines.append(f'  {s} [shape={shape}, label="{s}: {esc(self.text(s))}"];')
        for s, t in self.graph.edges:
            lines.append(f'  {s} -> {t} [label="{esc(self.guard_text(s, t))}"];')
        lines.append("}")
        return "\n".join(lines) + "\n"


def _cover(minterms: list[int], width: int) -> list[tuple[int, int]]:
    """A small cover of the minterms by cubes (care mask, values): Quine-McCluskey prime implicants
    and a greedy choice among them; the minterms themselves beyond 8 variables."""
    full = (1 << width) - 1
    if len(minterms) == 1 << width:
        return [(0, 0)]
    if width > 8:
        return [(full, m) for m in sorted(minterms)]
    cubes = {(full, m) for m in minterms}
    primes: set[tuple[int, int]] = set()
    while cubes:
        merged: set[tuple[int, int]] = set()
        used: set[tuple[int, int]] = set()
        for care, value in cubes:
            for i in range(width):
                bit = 1 << i
                if care & bit and not value & bit and (care, value | bit) in cubes:
                    merged.add((care & ~bit, value))
                    used |= {(care, value), (care, value | bit)}
        primes |= cubes - used
        cubes = merged
    todo, chosen = set(minterms), []
    def covers(cube: tuple[int, int], m: int) -> bool:
        return (m & cube[0]) == cube[1]

    while todo:
        best = max(sorted(primes), key=lambda c: sum(covers(c, m) for m in todo))
        chosen.append(best)
        todo = {m for m in todo if not covers(best, m)}
    return chosen


def to_automaton(spec_or_formula: Spec | L.Formula, regions: Sequence[str] | None = None) -> Automaton:
    """The automaton of a :class:`~nnsynth_spec.spec.Spec` (its formula, over its regions) or of a
    bare formula (over the regions it names, or ``regions``)."""
    if isinstance(spec_or_formula, L.Formula):
        formula = spec_or_formula
    else:
        formula = spec_or_formula.formula
        regions = spec_or_formula.region_names if regions is None else regions
    return _automaton_of(formula, None if regions is None else tuple(regions))


@functools.lru_cache(maxsize=8)
def _automaton_of(formula: L.Formula, regions: tuple[str, ...] | None) -> Automaton:
    """One construction per formula and regions: a run builds the automaton for its plan, its problem,
    its certificate and its report (an automaton is never changed after it is built)."""
    return Automaton(formula, regions)


def letters_of(regions: Sequence[str]) -> Iterable[frozenset[str]]:
    """Every letter over ``regions`` (2^n of them)."""
    for bits in itertools.product((False, True), repeat=len(regions)):
        yield frozenset(r for r, b in zip(regions, bits) if b)
