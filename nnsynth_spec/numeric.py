"""Compile expression trees to vectorised numpy and torch functions.

The tree is turned into nested closures once; calling the result does no tree walking per element
and nothing is ever handed to ``eval``. Both backends follow the same rules: ``min``/``max`` are
elementwise, ``clip(x, lo, hi) = min(max(x, lo), hi)``, ``^`` is the real power (NaN where a
negative base meets a non-integer exponent, as in numpy).
"""

from __future__ import annotations

from typing import Any, Callable, Mapping, Sequence

import numpy as np

from .expr import BinOp, Call, Expr, Name, Neg, Num

Fn = Callable[[Sequence[Any]], Any]


def _build(expr: Expr, index: Mapping[str, int], constants: Mapping[str, float],
           ops: Mapping[str, Callable[..., Any]], literal: Callable[[float, Sequence[Any]], Any]) -> Fn:
    if isinstance(expr, Num):
        v = float(expr.value)
        return lambda args: literal(v, args)
    if isinstance(expr, Name):
        if expr.id in index:
            i = index[expr.id]
            return lambda args: args[i]
        if expr.id in constants:
            c = float(constants[expr.id])
            return lambda args: literal(c, args)
        raise KeyError(f"unbound name '{expr.id}'")
    if isinstance(expr, Neg):
        f = _build(expr.arg, index, constants, ops, literal)
        return lambda args: -f(args)
    if isinstance(expr, BinOp):
        a = _build(expr.left, index, constants, ops, literal)
        b = _build(expr.right, index, constants, ops, literal)
        op = ops[expr.op]
        return lambda args: op(a(args), b(args))
    if isinstance(expr, Call):
        fs = [_build(arg, index, constants, ops, literal) for arg in expr.args]
        fn = ops[expr.func]
        if len(fs) == 1:
            (f0,) = fs
            return lambda args: fn(f0(args))
        return lambda args: fn(*(f(args) for f in fs))
    raise TypeError(f"not an expression: {expr!r}")


_NUMPY_OPS: dict[str, Callable[..., Any]] = {
    "+": np.add, "-": np.subtract, "*": np.multiply, "/": np.divide, "^": np.power,
    "sin": np.sin, "cos": np.cos, "tan": np.tan, "exp": np.exp, "log": np.log, "sqrt": np.sqrt,
    "abs": np.abs, "tanh": np.tanh, "sign": np.sign, "min": np.minimum, "max": np.maximum,
    "clip": lambda x, lo, hi: np.minimum(np.maximum(x, lo), hi),
    "ifpos": lambda z, a, b: np.where(z > 0, a, b),
}


def to_numpy(expr: Expr, arg_names: Sequence[str],
             constants: Mapping[str, float] | None = None) -> Callable[..., np.ndarray]:
    """``f(*arrays)`` evaluating ``expr`` elementwise; arguments broadcast like numpy's.

    Domain violations give NaN or inf without a warning; interval evaluation is where they are
    reported (see :mod:`nnsynth_spec.interval`).
    """
    index = {n: i for i, n in enumerate(arg_names)}
    body = _build(expr, index, constants or {}, _NUMPY_OPS, lambda v, args: np.float64(v))

    def f(*arrays: Any) -> np.ndarray:
        if len(arrays) != len(index):
            raise TypeError(f"expected {len(index)} arguments ({', '.join(arg_names)}), got {len(arrays)}")
        args = [np.asarray(a, dtype=np.float64) for a in arrays]
        shape = np.broadcast_shapes(*(a.shape for a in args)) if args else ()
        with np.errstate(all="ignore"):
            out = body(args)
        return np.broadcast_to(np.asarray(out, dtype=np.float64), shape).copy()

    return f


def _torch_ops() -> dict[str, Callable[..., Any]]:
    import torch

    return {
        "+": torch.add, "-": torch.sub, "*": torch.mul, "/": torch.div, "^": torch.pow,
        "sin": torch.sin, "cos": torch.cos, "tan": torch.tan, "exp": torch.exp, "log": torch.log,
        "sqrt": torch.sqrt, "abs": torch.abs, "tanh": torch.tanh, "sign": torch.sign,
        "min": torch.minimum, "max": torch.maximum,
        "clip": lambda x, lo, hi: torch.minimum(torch.maximum(x, lo), hi),
        "ifpos": lambda z, a, b: torch.where(z > 0, a, b),
    }


def to_torch(expr: Expr, arg_names: Sequence[str],
             constants: Mapping[str, float] | None = None) -> Callable[..., Any]:
    """``f(*tensors)`` evaluating ``expr`` with torch ops (differentiable, any device and dtype).

    Literals take the dtype and device of the first argument.
    """
    import torch

    index = {n: i for i, n in enumerate(arg_names)}

    def literal(v: float, args: Sequence[Any]) -> Any:
        ref = args[0] if args else None
        if ref is None:
            return torch.tensor(v, dtype=torch.float64)
        return torch.tensor(v, dtype=ref.dtype, device=ref.device)

    body = _build(expr, index, constants or {}, _torch_ops(), literal)

    def f(*tensors: Any) -> Any:
        if len(tensors) != len(index):
            raise TypeError(f"expected {len(index)} arguments ({', '.join(arg_names)}), got {len(tensors)}")
        args = list(tensors)
        out = body(args)
        if args:
            shape = torch.Size(np.broadcast_shapes(*(tuple(a.shape) for a in args)))
            out = out.expand(shape) if out.shape != shape else out
        return out

    return f
