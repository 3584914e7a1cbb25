"""numpy and torch compilations of the same expression agree to 1e-12."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from nnsynth_spec.expr import to_source
from nnsynth_spec.numeric import to_numpy, to_torch
from nnsynth_spec.syntax import parse_expression

from .strategies import expressions

VARS = ("x", "y", "u")


@settings(max_examples=300)
@given(expressions(VARS), st.integers(0, 2**31 - 1))
def test_numpy_and_torch_agree_on_random_points(e, seed):
    rng = np.random.default_rng(seed)
    points = rng.uniform(-5, 5, size=(3, 64))
    a = to_numpy(e, VARS)(*points)
    b = to_torch(e, VARS)(*(torch.from_numpy(p) for p in points)).numpy()
    assert a.shape == b.shape == (64,)
    np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-12, equal_nan=True, err_msg=to_source(e))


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
