"""``--mode auto``: which synthesis to run, from what each would cost (docs/engine.md, "Choosing the
mode").

Both costs are estimated from the problem's shapes before anything runs: the exhaustive DP's from
the path it would take (the contraction's multiply-adds along opt_einsum's path, the values it
reduces and the masses pass; or the elements the pair gathers read), the guided loop's from its
settings (the network's training steps and multiply-adds, the projection of every (cell, t, state),
and the local DP's gathered elements per round, every round counted). Each count is divided by a
rate measured on the project's 2-core machine (below, with how it was measured); the rates differ
on other machines, but both modes' counts move with them, and the choice rests on their ratio.

The guided loop searches near its network's proposals and finds a local optimum: its V_avg is at
most the exhaustive one (docs/guide.md). ``auto`` therefore takes the guided loop only where it is
estimated at least :data:`GUIDED_MARGIN` times cheaper, or where the exhaustive DP does not fit the
memory budget.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from .bellman import Problem

# Rates of the 2-core x86_64 machine (torch 2.13 CPU, float64 DP, float32 network), fitted to the
# phases benchmarks/speed.py measured on the shipped benchmarks (2026-12-15); docs/engine.md has them.
CONTRACTION_FLOPS = 20e9  # the exhaustive contraction's products (traffic5d: 20-30 GFLOP/s)
COUPLED_FLOPS = 9e9  # ... where every dimension reads every input: batched 20 x 20 products (thruster3d)
MAXIMUM_ELEMENTS = 2.5e9  # values reduced to their first maximum per second
MASS_ELEMENTS = 0.27e9  # pairs whose dropped and outside masses are multiplied out per second
STEP_SECONDS = 5e-3  # the exhaustive DP's fixed cost per (state, time step)
PAIR_SECONDS = 3e-7  # a pair's kernel and expectation on the gather path, besides its window's reads
GATHER_ELEMENTS = 1e9  # window elements the pair gathers read per second
TRAIN_FLOPS = 40e9  # the network's training (6 x parameters multiply-adds per sample and epoch)
EPOCH_SECONDS = 0.025  # an imitation epoch's fixed cost (its optimiser steps, the agreement check)
LIFT_STEP_SECONDS = 4e-3  # a lift batch's fixed cost (batches of 2048)
LIFT_EPOCHS = 20  # a Lift stops at its 99 % target after about this many epochs (robot2d, room5d)
PROJECT_SECONDS = 3e-6  # one (cell, t, state) projected: the forward pass
WINDOW_SECONDS = 1.2e-7  # ... and each action of its window
GUIDED_MARGIN = 2.0  # how much cheaper the guided loop must be estimated: it finds a local optimum


@dataclass(frozen=True)
class Choice:
    """What ``auto`` chose and why; the estimates in seconds (None: not estimated)."""

    chosen: str  # "exhaustive" or "guided"
    reason: str
    exhaustive_seconds: float | None
    guided_seconds: float | None

    def summary(self) -> dict[str, Any]:
        return {"requested": "auto", "chosen": self.chosen, "reason": self.reason,
                "exhaustive_seconds": self.exhaustive_seconds, "guided_seconds": self.guided_seconds}


def _steps(problem: Problem) -> int:
    """The DP's (state, time step) pairs: the live automaton states summed over the layers."""
    return sum(len(problem.product.layers[t]) for t in range(problem.spec.horizon))


def _window_reads(problem: Problem) -> int:
    """Elements one pair's centre expectation reads on the gather path: the input-dependent
    dimensions' windows (the state-only ones are contracted once per cell)."""
    return math.prod(int(problem.window.width[i]) for i in problem.u_dims)


def exhaustive_seconds(problem: Problem) -> tuple[float, str]:
    """The exhaustive DP's estimated seconds and the path it would take."""
    from .contraction import _path, pays

    steps = _steps(problem)
    pairs = problem.n_cells * problem.n_actions
    path = _path(problem)
    if path is not None and pays(problem):  # the engine's own rule
        coupled = all(set(t.input_dims) == set(range(len(problem.model.inputs))) for t in problem.dim_tables or [])
        rate = COUPLED_FLOPS if coupled and len(problem.model.inputs) > 1 else CONTRACTION_FLOPS
        seconds = (2 * path.macs * steps / rate + pairs * steps / MAXIMUM_ELEMENTS
                   + pairs / MASS_ELEMENTS + steps * STEP_SECONDS)
        return seconds, "contraction"
    return pairs * steps * (PAIR_SECONDS + _window_reads(problem) / GATHER_ELEMENTS), "gather"


def guided_seconds(problem: Problem, settings: dict[str, Any]) -> float:
    """The guided loop's estimated seconds, every round of ``settings["iterations"]`` run."""
    model = problem.model
    m, n = len(model.inputs), len(model.states)
    from .guide import FREQUENCIES

    sizes = [(n + 1) * (1 + 2 * FREQUENCIES), *settings["hidden"], sum(model.input_counts)]  # PolicyNet's
    params = sum(a * b for a, b in zip(sizes, sizes[1:]))
    H, N = problem.spec.horizon, problem.n_cells
    widest = max([len(layer) for layer in problem.product.layers] + [1])
    lattice = N * sum(max(1, len(problem.product.layers[t])) for t in range(H))
    rounds = int(settings["iterations"])
    samples = settings.get("expert_rows") or lattice // 10  # no expert data: the bootstrap's coarse lattice
    imitation = int(settings["epochs"]) * (6 * params * samples / TRAIN_FLOPS + EPOCH_SECONDS)
    lift_epochs = min(int(settings["lift_epochs"]), LIFT_EPOCHS)
    per_epoch = 6 * params * lattice / TRAIN_FLOPS + math.ceil(lattice / 2048) * LIFT_STEP_SECONDS
    lift = (rounds - 1) * lift_epochs * per_epoch
    local = min(problem.n_actions, int(settings["local_actions"]) ** m * widest)
    project = rounds * H * widest * N * (PROJECT_SECONDS + local * WINDOW_SECONDS)
    # round 0 searches the network's windows; later rounds those and the previous controller's
    pair_steps = N * local * _steps(problem) * (1 + 2 * (rounds - 1))
    search = pair_steps * (PAIR_SECONDS + _window_reads(problem) / GATHER_ELEMENTS)
    return rounds * imitation + lift + project + search


def choose(problem: Problem, settings: dict[str, Any], exhaustive_fits: bool = True) -> Choice:
    """The mode ``auto`` runs: exhaustive unless the guided loop is estimated at least
    GUIDED_MARGIN times cheaper, or the exhaustive DP does not fit the memory budget."""
    guided = guided_seconds(problem, settings)
    if not exhaustive_fits:
        return Choice("guided", "the exhaustive DP does not fit the memory budget", None, guided)
    exhaustive, path = exhaustive_seconds(problem)
    if guided * GUIDED_MARGIN <= exhaustive:
        return Choice("guided", f"estimated {guided:.3g} s against {exhaustive:.3g} s exhaustive ({path})",
                      exhaustive, guided)
    return Choice("exhaustive", f"estimated {exhaustive:.3g} s ({path}) against {guided:.3g} s guided",
                  exhaustive, guided)
