"""The one table of functions (nnsynth_spec/functions.py) against every backend that reads it."""

from __future__ import annotations

import re

import numpy as np
import pytest
import torch

from nnsynth_spec.diagnostics import DomainError, ModelError
from nnsynth_spec.expr import Call, Name
from nnsynth_spec.functions import BY_NAME, FUNCTIONS, INTERNAL_FUNCTIONS, TABLE, derivative
from nnsynth_spec.interval import Interval, enclose
from nnsynth_spec.model import model_from_text
from nnsynth_spec.numeric import to_numpy, to_torch

from .conftest import ROOT

ROWS = [pytest.param(f, id=f.name) for f in TABLE]
# where each function's arguments are drawn: inside its domain (tan away from its poles)
SAFE = {"log": (0.05, 5.0), "sqrt": (0.0, 5.0), "tan": (-1.4, 1.4)}


def _points(f, rng, n=200):
    lo, hi = SAFE.get(f.name, (-4.0, 4.0))
    return [rng.uniform(lo, hi, n) for _ in range(f.arity)]


@pytest.mark.parametrize("f", ROWS)
def test_numpy_and_torch_give_the_same_values(f):
    rng = np.random.default_rng(0)
    args = _points(f, rng)
    want = np.asarray(f.array(np)(*args), dtype=np.float64)
    got = f.array(torch)(*(torch.as_tensor(a) for a in args)).numpy()
    np.testing.assert_allclose(got, want, rtol=1e-13, atol=1e-15)


@pytest.mark.parametrize("f", ROWS)
def test_the_compiled_backends_read_the_table(f):
    names = [f"a{i}" for i in range(f.arity)]
    e = Call(f.name, tuple(Name(n) for n in names))
    args = _points(f, np.random.default_rng(1), 50)
    np.testing.assert_array_equal(to_numpy(e, names)(*args), f.array(np)(*args))
    tensors = [torch.as_tensor(a) for a in args]
    np.testing.assert_array_equal(to_torch(e, names)(*tensors).numpy(), f.array(torch)(*tensors).numpy())


@pytest.mark.parametrize("f", ROWS)
def test_the_enclosure_holds_every_sampled_value(f):
    rng = np.random.default_rng(2)
    lo_all, hi_all = SAFE.get(f.name, (-4.0, 4.0))
    boxes = 300
    bounds = []
    for _ in range(f.arity):
        a = rng.uniform(lo_all, hi_all, boxes)
        b = rng.uniform(lo_all, hi_all, boxes)
        width = np.where(rng.random(boxes) < 0.2, 0.0, np.abs(b - a))  # some boxes are points
        lo = np.minimum(a, b)
        bounds.append((lo, np.minimum(lo + width, hi_all)))
    out_lo, out_hi = f.enclose(*[x for pair in bounds for x in pair])
    for _ in range(40):
        pts = [lo + rng.random(boxes) * (hi - lo) for lo, hi in bounds]
        for corner in (False, True):  # the ends of the boxes too
            if corner:
                pts = [np.where(rng.random(boxes) < 0.5, lo, hi) for lo, hi in bounds]
            v = f.array(np)(*pts)
            assert np.all((out_lo <= v) & (v <= out_hi)), f.name


@pytest.mark.parametrize("f", [r for r in ROWS if r.values[0].name not in ("sign", "ifpos", "nocut", "nojump")])
def test_the_derivative_matches_central_differences(f):
    rng = np.random.default_rng(3)
    names = [f"a{i}" for i in range(f.arity)]
    e = Call(f.name, tuple(Name(n) for n in names))
    value = to_numpy(e, names)
    args = _points(f, rng, 100)
    if f.name in ("log", "sqrt"):
        args = [a + 0.2 for a in args]  # a step of h stays inside the domain
    h = 1e-6
    for i, n in enumerate(names):
        d = to_numpy(derivative(e, n), names)(*args)
        plus = [a + h if j == i else a for j, a in enumerate(args)]
        minus = [a - h if j == i else a for j, a in enumerate(args)]
        central = (value(*plus) - value(*minus)) / (2 * h)
        # away from the kinks of abs, min, max and clip (where the derivative takes one side)
        far = np.ones_like(d, dtype=bool)
        if f.name in ("abs", "min", "max", "clip"):
            kinks = ([args[0]] if f.name == "abs" else [args[0] - args[1]] if f.name in ("min", "max")
                     else [args[0] - args[1], args[0] - args[2]])
            far = np.all([np.abs(k) > 1e-3 for k in kinks], axis=0)
        if f.name == "mod":  # away from its jumps (a / b whole) and from b = 0
            q = args[0] / args[1]
            far = (np.abs(q - np.round(q)) > 1e-3) & (np.abs(args[1]) > 0.05)
        if f.name == "atan2":  # away from its branch cut (y = 0, x < 0)
            far = ~((np.abs(args[0]) < 1e-3) & (args[1] < 0))
        assert far.sum() > 50
        np.testing.assert_allclose(d[far], central[far], rtol=1e-5, atol=1e-6)


# per function with a domain: its arguments over a box outside it, and over one inside it
DOMAIN_BOXES = {"log": ([(-1.0, 0.5)], [(0.06, 4.99)]), "sqrt": ([(-0.5, 1.0)], [(0.01, 4.99)]),
                "tan": ([(1.0, 2.0)], [(-1.39, 1.39)]),
                "nojump": ([(0.5, 1.5), (1.0, 1.0)], [(0.11, 0.89), (1.0, 1.0)]),
                "mod": ([(1.0, 2.0), (-0.5, 0.5)], [(1.0, 2.0), (0.5, 3.0)]),
                "nocut": ([(-0.1, 0.1), (-2.0, -1.0)], [(-0.1, 0.1), (1.0, 2.0)])}


@pytest.mark.parametrize("f", [r for r in ROWS if r.values[0].domain is not None])
def test_a_domain_violation_is_a_domain_error_and_a_safe_box_is_not(f):
    names = [f"a{i}" for i in range(f.arity)]
    e = Call(f.name, tuple(Name(n) for n in names))
    outside, inside = DOMAIN_BOXES[f.name]
    with pytest.raises(DomainError):
        enclose(e, {n: Interval.of(*b) for n, b in zip(names, outside)})
    iv = enclose(e, {n: Interval.of(*b) for n, b in zip(names, inside)})
    assert np.all(np.isfinite(iv.lo)) and np.all(np.isfinite(iv.hi))
    assert bool(f.domain.bad(*[np.array(x) for b in outside for x in b]))
    assert not bool(f.domain.bad(*[np.array(x) for b in inside for x in b]))


def test_the_user_functions_and_the_internal_ones_partition_the_table():
    assert set(FUNCTIONS) | set(INTERNAL_FUNCTIONS) == set(BY_NAME)
    assert not set(FUNCTIONS) & set(INTERNAL_FUNCTIONS)
    assert len(BY_NAME) == len(TABLE)
    assert set(INTERNAL_FUNCTIONS) == {"sign", "ifpos", "floor", "nocut", "nojump"}


def test_the_language_reference_documents_every_function_a_user_may_write():
    doc = (ROOT / "docs" / "language.md").read_text(encoding="utf-8")
    rows = re.findall(r"^\| `([a-z][a-z0-9]*)\(([^)]*)\)` \|", doc, flags=re.M)
    documented = {name: len(args.split(",")) for name, args in rows}
    assert documented == dict(FUNCTIONS), "docs/language.md's function table differs from the code's"
    assert not set(documented) & set(INTERNAL_FUNCTIONS)


MODEL = """model m
state x in [0, 1] step 0.5
input u in [0, 1] step 0.5
dynamics {{ x' = {rhs} }}
noise gaussian std 0.1
"""


@pytest.mark.parametrize("f", ROWS)
def test_the_model_checks_read_arities_and_internal_names_from_the_table(f):
    good = f"{f.name}({', '.join(['x + 2'] * f.arity)})"
    bad = f"{f.name}({', '.join(['x + 2'] * (f.arity + 1))})"
    if f.internal:  # a user cannot call it
        with pytest.raises(ModelError) as err:
            model_from_text(MODEL.format(rhs=f"x + 0 * {good}"))
        assert err.value.code == "E221"
        return
    model_from_text(MODEL.format(rhs=f"x + 0 * {good}"))
    with pytest.raises(ModelError) as err:
        model_from_text(MODEL.format(rhs=f"x + 0 * {bad}"))
    assert err.value.code == "E222"
