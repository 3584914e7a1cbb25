"""Policy evaluation for certificates: the centre values of a fixed controller and the sound interval
bound V_lo (docs/certificate.md, derivation 2), with no synthesis code.

Both are the Bellman core's recursion (:meth:`nnsynth_spec.bellman.Recursion.evaluate`) with the
controller's action instead of the max; this module keeps only what is specific to certification:
which operator, the plain cross-check, and the refined grid the certificate is computed on.

The interval operator encloses ``f(x, Ψ(t, s, q))`` over the whole cell q (the tighter of the
natural interval extension and the mean-value form); per dimension every cell's probability then
lies in [lo, hi] (:func:`kernel.interval_window_probabilities`), their products bound the joint
probability, and a *failure* successor of value 0 takes the mass that leaves the state box or lands
outside the window (at most ``1 - Π inside_lo + 1 - Π (1 - tail)``). The pessimistic value of the
interval Markov chain is found by the ordering algorithm (:func:`nnsynth_spec.bellman.pessimistic`).
``V_lo(q) <= Pr(x_0 ⊨ φ)`` for every x_0 in q; the feasible set holds the centre's truncated
distribution, so ``V_lo <= V`` as well. The plain bound ``Σ P_lo · V`` is kept as a cross-check that
must never exceed it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable, Sequence

import numpy as np

from .abstraction import refined  # noqa: F401 - re-exported: the certificate's grid
from .bellman import ROUNDING_SLACK, Problem, Recursion  # noqa: F401 - ROUNDING_SLACK re-exported
from .product_abstraction import ProductAbstraction

Progress = Callable[[str, int, int], None]
KINDS = ("centre", "interval")

# The abstraction every certificate-side module reads (one owner: product_abstraction.py).
Abstraction = ProductAbstraction


@dataclass(frozen=True)
class Evaluation:
    """Values of a fixed controller: ``values[t]`` (rows: live states of layer t, then the accepting
    and the rejecting sink), ``v_init`` per cell; for the interval bound also ``plain_init``, the
    Σ P_lo·V cross-check."""

    values: tuple[np.ndarray, ...]
    v_init: np.ndarray
    plain_init: np.ndarray | None = None


def evaluate(ab: ProductAbstraction, controller: Sequence[np.ndarray], kind: str = "centre",
             progress: Progress | None = None, max_memory: int | None = None, *, device: str = "cpu",
             cluster: Any = None) -> Evaluation:
    """Values of the fixed controller ``controller[t]`` (live states of layer t, cells) of action
    indices: ``kind="centre"`` the abstraction's value V, ``kind="interval"`` the sound bound V_lo.
    On ``device`` (the enclosures of the cells' images stay on the CPU: their rounding is numpy's,
    directed), or with each step's cells shared among a ``cluster``'s workers (nnsynth_spec.cluster:
    the same chunks, so the same figures)."""
    if kind not in KINDS:
        raise ValueError(f"evaluate: kind must be 'centre' or 'interval', not {kind!r}")
    H, N = ab.spec.horizon, ab.n_sources  # the cells, or the leaves of a non-uniform grid
    if len(controller) != H:
        raise ValueError(f"evaluate: the controller has {len(controller)} layers, the horizon is {H}")
    for t, psi in enumerate(controller):
        expected = (len(ab.product.layers[t]), N)
        if np.shape(psi) != expected:
            raise ValueError(f"evaluate: layer {t} of the controller has shape {np.shape(psi)}, expected {expected}")
    problem = Problem(ab.model, ab.spec, device, abstraction=ab)

    def run(report: Progress | None) -> Recursion:
        if cluster is None:
            return Recursion(problem, max_memory, report)
        from .cluster import ShardedEvaluation

        return ShardedEvaluation(problem, max_memory, report, cluster)

    memo: dict = {}  # the plain cross-check reads the same interval kernels: computed once
    values, v_init = run(progress).evaluate(controller, kind, memo)
    if kind == "centre":
        return Evaluation(values, v_init)
    _, plain = run(None).evaluate(controller, "plain", memo)
    return Evaluation(values, v_init, plain)


def interval_bound(ab: ProductAbstraction, controller: Sequence[np.ndarray], progress: Progress | None = None,
                   max_memory: int | None = None, *, device: str = "cpu", cluster: Any = None
                   ) -> tuple[np.ndarray, np.ndarray]:
    """(V_lo, plain) per cell of the abstraction's grid for the controller synthesised on it."""
    ev = evaluate(ab, controller, "interval", progress, max_memory, device=device, cluster=cluster)
    assert ev.plain_init is not None
    return ev.v_init, ev.plain_init
