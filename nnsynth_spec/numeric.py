"""Compile expression trees to vectorised numpy and torch functions.

The tree is turned into nested closures once; calling the result does no tree walking per element
and nothing is ever handed to ``eval``. Both backends follow the same rules: ``min``/``max`` are
elementwise, ``clip(x, lo, hi) = min(max(x, lo), hi)``, ``^`` is the real power (NaN where a
negative base meets a non-integer exponent, as in numpy).
"""

from __future__ import annotations

from typing import Any, Callable, Mapping, Sequence

import numpy as np

from .expr import BinOp, Call, Expr, Name, Neg, Num, assert_never
from .functions import TABLE

Fn = Callable[[Sequence[Any]], Any]


def _build(expr: Expr, index: Mapping[str, int], constants: Mapping[str, float],
           ops: Mapping[str, Callable[..., Any]], literal: Callable[[float, Sequence[Any]], Any]) -> Fn:
    match expr:
        case Num(value=value):
            v = float(value)
            return lambda args: literal(v, args)
        case Name(id=name):
            if name in index:
                i = index[name]
                return lambda args: args[i]
            if name in constants:
                c = float(constants[name])
                return lambda args: literal(c, args)
            raise KeyError(f"unbound name '{name}'")
        case Neg(arg=arg):
            f = _build(arg, index, constants, ops, literal)
            return lambda args: -f(args)
        case BinOp(op=op_name, left=left, right=right):
            a = _build(left, index, constants, ops, literal)
            b = _build(right, index, constants, ops, literal)
            op = ops[op_name]
            return lambda args: op(a(args), b(args))
        case Call(func=func, args=call_args):
            fs = [_build(arg, index, constants, ops, literal) for arg in call_args]
            fn = ops[func]
            if len(fs) == 1:
                (f0,) = fs
                return lambda args: fn(f0(args))
            return lambda args: fn(*(g(args) for g in fs))
        case _:
            assert_never(expr)


def _ops(xp: Any, operators: Mapping[str, Callable[..., Any]]) -> dict[str, Callable[..., Any]]:
    """The operators, and every function of the table for the array module ``xp``."""
    return {**operators, **{f.name: f.array(xp) for f in TABLE}}


_NUMPY_OPS = _ops(np, {"+": np.add, "-": np.subtract, "*": np.multiply, "/": np.divide, "^": np.power})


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

    return _ops(torch, {"+": torch.add, "-": torch.sub, "*": torch.mul, "/": torch.div, "^": torch.pow})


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
