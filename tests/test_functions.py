"""The one table of functions (nnsynth_spec/functions.py) against every backend that reads it."""

from __future__ import annotations

import itertools
import re

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from nnsynth_spec.bellman import CellImages
from nnsynth_spec.diagnostics import Diagnostic, DomainError, ModelError
from nnsynth_spec.expr import BinOp, Call, Name, Neg, Num, names, substitute, to_source
from nnsynth_spec.functions import BY_NAME, FUNCTIONS, INTERNAL_FUNCTIONS, TABLE, derivative
from nnsynth_spec.interval import Interval, enclose
from nnsynth_spec.margin import lipschitz_bound
from nnsynth_spec.model import model_from_text
from nnsynth_spec.numeric import to_numpy, to_torch
from nnsynth_spec.spec import spec_from_text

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


# ---------------------------------------------------------------------------------------------
# Every function, with every mix of constant and varying arguments, through every stage that
# evaluates expressions: the numpy (centre) and torch evaluations, the interval enclosure (over
# cells, as the interval bound and the cost enclosure take it, and over the whole box, as the model's
# domain warnings and the Lipschitz bound take it), the derivatives, the mean-value form of the
# interval bound, the Lipschitz bound and the model's parser (through to_source). Constant arguments
# are 0-d where the varying ones are arrays: a stage that mixed them up raised (mod(10, u + 3)).

VARIABLES = ("x", "u")  # a state (a box per cell) and an input (a point per cell)
MIXES = [pytest.param(f, mix, id=f"{f.name}-{''.join('v' if m else 'c' for m in mix)}")
         for f in TABLE for mix in itertools.product((False, True), repeat=f.arity)]
values = st.floats(-4, 4, allow_nan=False).map(lambda v: round(v, 3))
constant_arguments = st.one_of(values.map(Num), values.map(lambda v: Neg(Num(abs(v)))), st.just(Name("k")),
                               values.map(lambda v: BinOp("*", Num(v), Name("k"))))
varying_arguments = st.one_of(st.sampled_from([Name("x"), Name("u"), BinOp("*", Name("x"), Name("u"))]),
                              values.map(lambda v: BinOp("+", Name("x"), Num(v))),
                              values.map(lambda v: BinOp("-", Num(v), Name("u"))))


def _cells(seed, boxes=24):
    """Boxes of x (some of them points) and points of u, per cell; and points inside them."""
    rng = np.random.default_rng(seed)
    x_lo = rng.uniform(-4, 4, boxes)
    x_hi = x_lo + np.where(rng.random(boxes) < 0.2, 0.0, rng.uniform(0, 2, boxes))
    u = rng.uniform(-3, 3, boxes)
    pts = [x_lo + rng.random((40, boxes)) * (x_hi - x_lo), np.broadcast_to(u, (40, boxes))]
    pts[0][:2] = np.stack([x_lo, x_hi])  # the ends of the boxes too
    return {"x": Interval(x_lo, x_hi), "u": Interval.point(u)}, pts


def _whole_box(seed):
    rng = np.random.default_rng(seed)
    (x_lo, x_hi), (u_lo, u_hi) = np.sort(rng.uniform(-4, 4, 2)), np.sort(rng.uniform(-3, 3, 2))
    pts = [rng.uniform(x_lo, x_hi, 200), rng.uniform(u_lo, u_hi, 200)]
    pts[0][:2], pts[1][:2] = (x_lo, x_hi), (u_lo, u_hi)
    return {"x": Interval.of(x_lo, x_hi), "u": Interval.of(u_lo, u_hi)}, pts


def _evaluate(e, constants, pts):
    """numpy and torch at the points: the same shape and values."""
    want = to_numpy(e, VARIABLES, constants)(*pts)
    assert want.shape == np.shape(pts[0]) and want.dtype == np.float64
    got = to_torch(e, VARIABLES, constants)(*(torch.as_tensor(np.ascontiguousarray(p)) for p in pts))
    assert tuple(got.shape) == want.shape
    np.testing.assert_allclose(got.numpy(), want, rtol=1e-12, atol=1e-12, equal_nan=True)
    return want


def _enclosure_holds(e, constants, env, pts):
    """The enclosure over the boxes (None where the expression may leave its domain): of the boxes'
    shape, lo <= hi, and holding the value at every point (where it is defined there)."""
    try:
        iv = enclose(e, env, constants)
    except DomainError:
        return None
    shape = np.shape(env["x"].lo)
    lo, hi = np.broadcast_to(iv.lo, shape), np.broadcast_to(iv.hi, shape)
    assert lo.dtype == np.float64 and np.all(lo <= hi)
    v = _evaluate(e, constants, pts)
    assert not np.any(np.isnan(v) & np.isfinite(lo) & np.isfinite(hi)), f"{to_source(e)}: NaN in a finite enclosure"
    inside = np.isnan(v) | ((lo <= v) & (v <= hi))
    assert np.all(inside), f"{to_source(e)} leaves its enclosure"
    return lo, hi


def _mean_value_holds(e, constants, env, pts):
    """The interval bound's mean-value form over the cells holds the values too."""
    box = dict(env)
    lo, hi = env["x"].lo[:, None], env["x"].hi[:, None]
    c = (lo + hi) / 2
    point = {"x": Interval.point(c[:, 0]), "u": env["u"]}
    grads = [derivative(e, "x") if "x" in names(e) else None]
    mv = CellImages._mean_value(e, grads, box, point, lo, hi, c, constants)
    if mv is not None:
        v = to_numpy(e, VARIABLES, constants)(*pts)
        shape = np.shape(env["x"].lo)
        m_lo, m_hi = np.broadcast_to(mv[0], shape), np.broadcast_to(mv[1], shape)
        assert np.all(np.isnan(v) | ((m_lo <= v) & (v <= m_hi))), f"{to_source(e)} leaves its mean-value form"


def _constant_stages(e, constants, pts):
    """A constant expression as constants and region bounds take it: no arguments at all."""
    if names(e) & set(VARIABLES):
        return
    v = to_numpy(e, [], constants)()
    assert np.shape(v) == () and np.array_equal(np.broadcast_to(v, np.shape(pts[0])),
                                                to_numpy(e, VARIABLES, constants)(*pts), equal_nan=True)
    np.testing.assert_allclose(float(to_torch(e, [], constants)()), float(v), rtol=1e-12, equal_nan=True)


def _model_stages(f, e, k):
    """Written in a model (through to_source and the parser: in the dynamics, and in a constant and a
    region bound where it is constant), its checks and the Lipschitz bound; the bound, where one is
    derived, holds |∂f/∂x| at sampled points."""
    constant = not names(e) & set(VARIABLES)
    text = (f"model m\nconst k = {k!r}\n" + (f"const c = {to_source(e)}\n" if constant else "")
            + f"state x in [-2, 2] step 1\ninput u in [-1, 1] step 1\n"
            f"dynamics {{ x' = {to_source(e)} }}\nnoise gaussian std 0.1\n")
    try:
        model = model_from_text(text)
    except Diagnostic as exc:
        # an internal function cannot be written; a constant must be a finite number
        assert (f.internal and exc.code == "E221") or (constant and exc.code == "E225"), exc
        return
    assert not f.internal
    region_bound = to_source(substitute(e, {"k": Num(k)}))  # a region reads numbers and states only
    try:  # a region bound (constant, or refused: not affine in the state, or naming an input)
        spec_from_text(f"region r = x <= {region_bound}\nrequire F[0,1] r\nprobability >= 0.5\n", model)
    except Diagnostic:
        pass
    bound = lipschitz_bound(model)
    assert (bound.value is None) != (bound.unavailable is None)
    if bound.value is not None and "x" in names(e):
        rng = np.random.default_rng(0)
        d = to_numpy(derivative(e, "x"), VARIABLES, {"k": k})(rng.uniform(-2, 2, 100), rng.uniform(-1, 1, 100))
        assert np.all(np.isnan(d) | (np.abs(d) <= bound.value)), f"{to_source(e)}: |∂f/∂x| above the Lipschitz bound"


@pytest.mark.parametrize(("f", "mix"), MIXES)
@given(data=st.data(), k=values, seed=st.integers(0, 2**32 - 1))
@settings(max_examples=12, deadline=None)
def test_every_stage_takes_every_mix_of_constant_and_varying_arguments(f, mix, data, k, seed):
    args = tuple(data.draw(varying_arguments if m else constant_arguments) for m in mix)
    e = Call(f.name, args)
    constants = {"k": k}
    for env, pts in (_cells(seed), _whole_box(seed)):
        _evaluate(e, constants, pts)
        _constant_stages(e, constants, pts)
        _enclosure_holds(e, constants, env, pts)
        for var in sorted(names(e) & set(VARIABLES)):
            d = derivative(e, var)
            _evaluate(d, constants, pts)
            _enclosure_holds(d, constants, env, pts)
    if not f.internal:  # sign, floor and ifpos jump: they only appear in first derivatives, never differentiated
        env, pts = _cells(seed)
        _mean_value_holds(e, constants, env, pts)
    _model_stages(f, e, k)


def test_a_step_keeps_its_guard_in_the_derivative():
    """atan2(0, x) is a step at x = 0 (pi to the left, 0 to the right): its derivative is 0 on
    either side, but neither the mean-value form nor the Lipschitz bound may cross the step."""
    d = derivative(Call("atan2", (Num(0.0), Name("x"))), "x")
    with pytest.raises(DomainError):
        enclose(d, {"x": Interval.of(-1.0, 1.0)})
    iv = enclose(d, {"x": Interval.of(0.5, 1.0)})
    assert float(iv.lo) <= 0.0 <= float(iv.hi) and float(iv.hi - iv.lo) < 1e-300  # 0, rounded outward
    bound = lipschitz_bound(model_from_text(MODEL.format(rhs="atan2(0, x - 0.5)")))
    assert bound.value is None and "atan2 jumps" in bound.unavailable


def test_mod_of_a_constant_by_an_input_is_enclosed():
    """The fuzzer's x1' = x1 + mod(10, u1 + 3): a 0-d dividend and an array divisor."""
    e = Call("mod", (Num(10.0), BinOp("+", Name("u"), Num(3.0))))
    env, pts = _cells(1)
    env["u"] = Interval.point(np.linspace(-1, 1, 24))
    pts[1] = np.broadcast_to(env["u"].lo, pts[0].shape)
    assert _enclosure_holds(e, {}, env, pts) is not None
