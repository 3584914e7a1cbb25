"""numpy and torch compilations of the same expression agree to 1e-12."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from nnsynth_spec.expr import BinOp, Call, Name, Neg, children, to_source, walk
from nnsynth_spec.numeric import to_numpy, to_torch
from nnsynth_spec.syntax import parse_expression

from .conftest import MODELS
from .strategies import expressions

VARS = ("x", "y", "u")


def _ill_conditioned(f, points) -> np.ndarray:
    """Points where a relative input change of a few ulps moves the output by more than 1e-13:
    there two correct libms (numpy's, torch's) may legitimately differ beyond 1e-12."""
    base = f(*points)
    bumped = f(*(p * (1 + 4 * np.finfo(float).eps) for p in points))
    with np.errstate(all="ignore"):
        change = np.abs(bumped - base) / np.maximum(1.0, np.abs(base))
    return ~(change <= 1e-13)


@settings(max_examples=300)
@given(expressions(VARS), st.integers(0, 2**31 - 1))
def test_numpy_and_torch_agree_on_random_points(e, seed):
    rng = np.random.default_rng(seed)
    points = rng.uniform(-5, 5, size=(3, 64))
    f = to_numpy(e, VARS)
    a = f(*points)
    b = to_torch(e, VARS)(*(torch.from_numpy(p) for p in points)).numpy()
    assert a.shape == b.shape == (64,)
    keep = ~_ill_conditioned(f, points)
    np.testing.assert_allclose(a[keep], b[keep], rtol=1e-12, atol=1e-12, equal_nan=True, err_msg=to_source(e))


@settings(max_examples=300)
@given(expressions(VARS), st.integers(0, 2**31 - 1))
def test_numpy_and_torch_agree_node_by_node(e, seed):
    """Every operator of the tree, fed the same inputs, gives the same value in both backends."""
    rng = np.random.default_rng(seed)
    points = rng.uniform(-5, 5, size=(3, 64))
    nodes: list = []
    walk(e, nodes.append)
    for node in nodes:
        kids = children(node)
        if kids:
            values = [to_numpy(k, VARS)(*points) for k in kids]
            local = tuple(f"a{i}" for i in range(len(kids)))
            shallow = _with_children(node, [Name(n) for n in local])
        else:
            values, local, shallow = list(points), VARS, node
        a = to_numpy(shallow, local)(*values)
        b = to_torch(shallow, local)(*(torch.from_numpy(np.asarray(v)) for v in values)).numpy()
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-300, equal_nan=True, err_msg=to_source(node))


def _with_children(node, kids):
    if isinstance(node, Neg):
        return Neg(kids[0])
    if isinstance(node, BinOp):
        return BinOp(node.op, kids[0], kids[1])
    return Call(node.func, tuple(kids))


@pytest.mark.parametrize("path", ["robot2d/robot2d.nnm", "room5d/room5d.nnm", "traffic5d/traffic5d.nnm"])
def test_benchmark_dynamics_agree(path):
    from nnsynth_spec import load_model

    m = load_model(MODELS / path)
    rng = np.random.default_rng(0)
    lo = np.array([s.lo for s in m.states])
    hi = np.array([s.hi for s in m.states])
    ulo = np.array([u.lo for u in m.inputs])
    uhi = np.array([u.hi for u in m.inputs])
    x = rng.uniform(lo, hi, size=(1000, len(lo)))
    u = rng.uniform(ulo, uhi, size=(1000, len(ulo)))
    a = m.dynamics_numpy()(x, u)
    b = m.dynamics_torch()(torch.from_numpy(x), torch.from_numpy(u)).numpy()
    np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-12)


def test_constants_broadcast_and_bind():
    f = to_numpy(parse_expression("gain * x + 1"), ["x"], {"gain": 2.0})
    np.testing.assert_array_equal(f(np.array([0.0, 1.0])), [1.0, 3.0])
    g = to_numpy(parse_expression("3"), ["x"])
    assert g(np.zeros((2, 3))).shape == (2, 3)


def test_functions_match_their_definitions():
    x = np.linspace(-2, 2, 9)
    f = to_numpy(parse_expression("clip(x, -1, 0.5) + min(x, 0) * max(x, 1)"), ["x"])
    np.testing.assert_allclose(f(x), np.clip(x, -1, 0.5) + np.minimum(x, 0) * np.maximum(x, 1))


def test_wrong_argument_count_is_reported():
    with pytest.raises(TypeError, match="expected 2 arguments"):
        to_numpy(parse_expression("x + y"), ["x", "y"])(1.0)
