"""Hypothesis strategies for expressions and formulas, shared by the property tests."""

from __future__ import annotations

from hypothesis import strategies as st

from nnsynth_spec import formula as L
from nnsynth_spec.expr import BinOp, Call, Name, Neg, Num
from nnsynth_spec.functions import FUNCTIONS

# every function a user may write, from the one table (nnsynth_spec/functions.py)
UNARY_FUNCTIONS = [f for f, arity in FUNCTIONS.items() if arity == 1]
BINARY_FUNCTIONS = [f for f, arity in FUNCTIONS.items() if arity == 2]
TERNARY_FUNCTIONS = [f for f, arity in FUNCTIONS.items() if arity == 3]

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
            st.builds(lambda f, a, b: Call(f, (a, b)), st.sampled_from(BINARY_FUNCTIONS), children, children),
            st.builds(lambda f, a, b, c: Call(f, (a, b, c)), st.sampled_from(TERNARY_FUNCTIONS), children, children,
                      children),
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


def formulas_of_depth(depth: int, atoms=("a", "b", "c"), max_bound: int = 3):
    """Formulas whose syntax tree is exactly ``depth`` deep, drawing every operator, with bounded
    and unbounded intervals."""
    small_bounds = st.tuples(st.integers(0, max_bound), st.integers(0, max_bound)).map(
        lambda ab: L.Bounds(min(ab), max(ab)))
    maybe_bounds = st.one_of(st.none(), small_bounds)
    leaf = st.one_of(st.sampled_from(list(atoms)).map(L.Atom), st.booleans().map(L.Const))
    if depth == 0:
        return leaf
    full = formulas_of_depth(depth - 1, atoms, max_bound)
    any_lower = st.integers(0, depth - 1).flatmap(lambda d: formulas_of_depth(d, atoms, max_bound))
    pair = st.tuples(full, any_lower).flatmap(lambda ab: st.sampled_from([ab, ab[::-1]]))
    return st.one_of(
        st.builds(L.Not, full),
        st.builds(L.Next, full),
        st.builds(L.Finally, full, maybe_bounds),
        st.builds(L.Globally, full, maybe_bounds),
        *(pair.map(lambda ab, cls=cls: cls(*ab)) for cls in (L.And, L.Or, L.Implies, L.Iff)),
        *(st.tuples(pair, maybe_bounds).map(lambda x, cls=cls: cls(x[0][0], x[0][1], x[1]))
          for cls in (L.Until, L.Release, L.WeakUntil)),
    )


def traces(atoms=("a", "b", "c"), max_length: int = 9):
    letter = st.frozensets(st.sampled_from(list(atoms)))
    return st.lists(letter, min_size=1, max_size=max_length)


# certificate documents: every section built from its type annotations and its fields' rules
# (nnsynth_spec/document.py), so that a new field is covered without an edit here

def _of_type(tp, meta):
    import dataclasses
    import types
    import typing

    from nnsynth_spec import document as D

    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin in (typing.Union, types.UnionType):
        inner = [a for a in args if a is not type(None)]
        return st.one_of(st.none(), _of_type(inner[0], meta))
    if origin is typing.Literal:
        return st.sampled_from(args)
    if origin is tuple:
        return st.lists(_of_type(args[0], meta), max_size=3).map(tuple)
    if origin is dict:  # the files of a certificate: keyed by the names it may use
        return st.dictionaries(st.sampled_from(D.FILE_NAMES), _of_type(args[1], {}), max_size=3)
    if dataclasses.is_dataclass(tp):
        return documents(tp)
    if tp is bool:
        return st.booleans()
    if tp is int:
        return st.integers(min_value=int(meta.get("lo", -(1 << 63))), max_value=int(meta.get("hi", (1 << 63) - 1)))
    if tp is float:
        return st.floats(min_value=meta.get("lo"), max_value=meta.get("hi"), allow_nan=False, allow_infinity=False)
    if tp is str:
        if "pattern" in meta:
            return st.from_regex(meta["pattern"], fullmatch=True)
        if meta.get("check") is D._iso_time:
            return st.datetimes().map(lambda t: t.isoformat(timespec="seconds"))
        return st.text(min_size=1 if meta.get("check") is D._file_name else 0, max_size=12)
    raise AssertionError(f"no strategy for {tp!r}")


def documents(cls=None):
    """Any value of a certificate section (the whole document by default) that the schema allows."""
    import dataclasses
    import typing

    from nnsynth_spec.document import Document

    cls = cls or Document
    hints = typing.get_type_hints(cls)
    return st.builds(cls, **{f.name: _of_type(hints[f.name], f.metadata) for f in dataclasses.fields(cls)})
