"""Hypothesis strategies for expressions and formulas, shared by the property tests."""

from __future__ import annotations

from hypothesis import strategies as st

from nnsynth_spec import formula as L
from nnsynth_spec.expr import BinOp, Call, Name, Neg, Num

UNARY_FUNCTIONS = ["sin", "cos", "tan", "exp", "log", "sqrt", "abs", "tanh"]

numbers = st.one_of(
    st.integers(0, 12).map(float),
    st.floats(0, 50, allow_nan=False, allow_infinity=False).map(lambda v: abs(v) + 0.0),
)


def expressions(variables=("x", "y", "u"), max_leaves: int = 12):
    leaves = st.one_of(numbers.map(Num), st.sampled_from(list(variables)).map(Name))

    def extend(children):
        return st.one_of(
            st.builds(Neg, children),
            st.builds(BinOp, st.sampled_from(["+", "-", "*", "/", "^"]), children, children),
            st.builds(lambda f, a: Call(f, (a,)), st.sampled_from(UNARY_FUNCTIONS), children),
            st.builds(lambda f, a, b: Call(f, (a, b)), st.sampled_from(["min", "max"]), children, children),
            st.builds(lambda a, b, c: Call("clip", (a, b, c)), children, children, children),
        )

    return st.recursive(leaves, extend, max_leaves=max_leaves)


bounds = st.tuples(st.integers(0, 6), st.integers(0, 6)).map(lambda ab: L.Bounds(min(ab), max(ab)))
optional_bounds = st.one_of(st.none(), bounds)


def formulas(atoms=("a", "b", "c"), max_leaves: int = 16):
    leaves = st.one_of(st.sampled_from(list(atoms)).map(L.Atom), st.booleans().map(L.Const))

    def extend(children):
        return st.one_of(
            st.builds(L.Not, children),
            st.builds(L.Next, children),
            st.builds(L.Finally, children, optional_bounds),
            st.builds(L.Globally, children, optional_bounds),
            *(st.builds(cls, children, children) for cls in (L.And, L.Or, L.Implies, L.Iff)),
            *(st.builds(cls, children, children, optional_bounds) for cls in (L.Until, L.Release, L.WeakUntil)),
        )

    return st.recursive(leaves, extend, max_leaves=max_leaves)
