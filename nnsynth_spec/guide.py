"""NN guidance and the NNSynth loop (the paper's Algorithms 1 and 2).

A small MLP proposes an action per (cell, time step); Project-by-Synth snaps it to the input grid
and searches only the window of I grid points per input dimension around it (I^m local actions) with
the engine's local DP. The loop of Algorithm 1 then lifts the synthesized controller back into the
network (imitation of Ψ_k at every cell centre and t), updates it on the expert data, and projects
again, until the stopping rule holds or K rounds have run; the best controller is kept.

The network reads the normalised state, t/H and, where a layer of the product has several live
automaton states, a one-hot code of the state; its output is squashed into U by a sigmoid per input.
Training is seeded and deterministic on the CPU.
"""

from __future__ import annotations

import csv
import dataclasses
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Sequence

import numpy as np
import torch
from torch import nn

from .diagnostics import InputFileError
from .engine import Problem, SynthesisResult, synthesize, window_candidates
from .margin import Margin, margin
from .model import Model, format_model, grid_count, model_from_text
from .spec import Spec, spec_from_text, format_spec

Progress = Callable[[str, int, int], None]

DEFAULTS = {"hidden": (10, 10), "epochs": 50, "batch_size": 256, "local_actions": 10, "iterations": 5,
            "learning_rate": 1e-2, "seed": 0, "lift_epochs": 50}
LIFT_BATCH = 2048  # lifting fits every (cell, t): large batches, far fewer optimiser steps
LIFT_TARGET = 0.99  # DESIGN.md: after Lift the snapped network should equal Ψ_k on 99% of (cell, t)


# ---------------------------------------------------------------------------------------------
# The network


class PolicyNet(nn.Module):
    """(normalised x, t/H, one-hot live state) -> u in U."""

    def __init__(self, model: Model, horizon: int, n_modes: int, hidden: Sequence[int]) -> None:
        super().__init__()
        self.x_lo = torch.tensor([s.lo for s in model.states], dtype=torch.float64)
        self.x_hi = torch.tensor([s.hi for s in model.states], dtype=torch.float64)
        self.u_lo = torch.tensor([u.lo for u in model.inputs], dtype=torch.float64)
        self.u_hi = torch.tensor([u.hi for u in model.inputs], dtype=torch.float64)
        self.horizon = max(1, horizon)
        self.n_modes = n_modes
        width = len(model.states) + 1 + (n_modes if n_modes > 1 else 0)
        layers: list[nn.Module] = []
        for h in hidden:
            layers += [nn.Linear(width, h), nn.Tanh()]
            width = h
        layers.append(nn.Linear(width, len(model.inputs)))
        self.body = nn.Sequential(*layers).double()

    def features(self, x: torch.Tensor, t: torch.Tensor, mode: torch.Tensor | None = None) -> torch.Tensor:
        z = 2 * (x - self.x_lo) / (self.x_hi - self.x_lo) - 1
        parts = [z, (t.to(torch.float64) / self.horizon)[:, None]]
        if self.n_modes > 1:
            m = torch.zeros((x.shape[0], self.n_modes), dtype=torch.float64)
            if mode is not None:
                m[torch.arange(x.shape[0]), mode] = 1.0
            parts.append(m)
        return torch.cat(parts, dim=1)

    def forward_unit(self, x: torch.Tensor, t: torch.Tensor, mode: torch.Tensor | None = None) -> torch.Tensor:
        """The action scaled to [0, 1] per input."""
        return torch.sigmoid(self.body(self.features(x, t, mode)))

    def forward(self, x: torch.Tensor, t: torch.Tensor, mode: torch.Tensor | None = None) -> torch.Tensor:
        return self.u_lo + (self.u_hi - self.u_lo) * self.forward_unit(x, t, mode)


def train(net: PolicyNet, x: np.ndarray, t: np.ndarray, u: np.ndarray, mode: np.ndarray | None, *,
          epochs: int, batch_size: int, learning_rate: float, seed: int) -> float:
    """Imitation: least squares on actions scaled to [0, 1]; returns the final mean loss."""
    if epochs <= 0 or len(x) == 0:
        return float("nan")
    gen = torch.Generator().manual_seed(seed)
    X = torch.as_tensor(x, dtype=torch.float64)
    T = torch.as_tensor(t, dtype=torch.int64)
    M = None if mode is None else torch.as_tensor(mode, dtype=torch.int64)
    target = (torch.as_tensor(u, dtype=torch.float64) - net.u_lo) / (net.u_hi - net.u_lo)
    opt = torch.optim.Adam(net.parameters(), lr=learning_rate)
    n = X.shape[0]
    loss_value = float("nan")
    for _ in range(epochs):
        order = torch.randperm(n, generator=gen)
        total = 0.0
        for lo in range(0, n, batch_size):
            b = order[lo:lo + batch_size]
            pred = net.forward_unit(X[b], T[b], None if M is None else M[b])
            loss = ((pred - target[b]) ** 2).mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
            total += loss.item() * b.numel()
        loss_value = total / n
    return loss_value


def snap(model: Model, u: np.ndarray) -> np.ndarray:
    """Flat input-grid indices of the grid points nearest to actions u (..., m)."""
    idx = []
    for j, v in enumerate(model.inputs):
        pts = model.input_points(j)
        step = (v.hi - v.lo) / (len(pts) - 1)
        idx.append(np.clip(np.rint((u[..., j] - v.lo) / step).astype(np.int64), 0, len(pts) - 1))
    return np.ravel_multi_index(tuple(idx), model.input_counts)


# ---------------------------------------------------------------------------------------------
# Expert data


@dataclass(frozen=True)
class ExpertData:
    x: np.ndarray  # (rows, n)
    t: np.ndarray  # (rows,)
    u: np.ndarray  # (rows, m)
    trajectories: int


def load_expert(path: Path, model: Model) -> ExpertData:
    """Rows of ``traj,t,<states>,<inputs>``; clear errors for missing columns or bad numbers."""
    try:
        with path.open(newline="", encoding="utf-8") as fh:
            rows = list(csv.reader(fh))
    except OSError as exc:
        raise InputFileError(f"cannot read expert file {path}: {exc.strerror}", code="E001") from None
    if not rows:
        raise InputFileError(f"expert file {path} is empty", code="E242")
    header = [h.strip() for h in rows[0]]
    need = ["traj", "t", *model.state_names, *model.input_names]
    missing = [c for c in need if c not in header]
    if missing:
        raise InputFileError(f"expert file {path} lacks the columns {', '.join(missing)}", code="E241",
                             hint="the header must name: " + ",".join(need))
    cols = [header.index(c) for c in need]
    try:
        data = np.array([[float(r[c]) for c in cols] for r in rows[1:] if r], dtype=np.float64)
    except (ValueError, IndexError):
        raise InputFileError(f"expert file {path} has a row that is not all numbers", code="E242") from None
    if data.size == 0 or not np.all(np.isfinite(data)):
        raise InputFileError(f"expert file {path} has no rows, or rows with NaN or inf", code="E242")
    n = len(model.states)
    return ExpertData(data[:, 2:2 + n], data[:, 1].astype(np.int64), data[:, 2 + n:],
                      int(len(np.unique(data[:, 0]))))


# ---------------------------------------------------------------------------------------------
# The loop


@dataclass
class Round:
    index: int
    v_avg: float
    seconds: float
    lift_agreement: float | None  # share of (cell, t, state) where the snapped NN equals Ψ_{k-1}
    training_seconds: float
    lift_coverage: float | None = None  # share where Ψ_{k-1} lies in the round's candidate window


@dataclass
class GuidedResult:
    """The best round's synthesis result, with the history of the loop."""

    result: SynthesisResult
    rounds: list[Round]
    best_round: int
    margin: Margin
    stopped_by: str
    bootstrap: str | None
    seconds: float
    settings: dict = field(default_factory=dict)

    @property
    def v_avg(self) -> float:
        return self.result.v_avg

    def summary(self) -> dict:
        """The engine's summary of the best round, with the loop's history (docs/cli.md)."""
        out = self.result.summary()
        out.update({
            "mode": "guided", "seconds": self.seconds, "synthesis_seconds": sum(r.seconds for r in self.rounds),
            "training_seconds": sum(r.training_seconds for r in self.rounds),
            "rounds": [{"round": r.index, "v_avg": r.v_avg, "seconds": r.seconds,
                        "training_seconds": r.training_seconds, "lift_agreement": r.lift_agreement,
                        "lift_coverage": r.lift_coverage}
                       for r in self.rounds],
            "best_round": self.best_round, "stopped_by": self.stopped_by, "bootstrap": self.bootstrap,
            "lift_target": LIFT_TARGET,
            "lift_target_met": all(r.lift_agreement is None or r.lift_agreement >= LIFT_TARGET for r in self.rounds),
            "margin": {"lambda": self.margin.cell_diameter, "horizon": self.margin.horizon,
                       "measure": self.margin.measure, "lipschitz_f": self.margin.lipschitz_f,
                       "l_tau": self.margin.l_tau, "value": self.margin.value, "vacuous": self.margin.vacuous},
            "settings": self.settings,
        })
        return out


def _widest_layer(problem: Problem) -> int:
    """The most live automaton states any layer of the product has (at least 1)."""
    return max([len(layer) for layer in problem.product.layers] + [1])


def project(net: PolicyNet, problem: Problem, local_actions: int) -> np.ndarray:
    """Candidates (H, cells, K): the windows around the NN's snapped actions at each cell centre and
    t, one window per live state of the layer (K = I^m times the widest layer's live states)."""
    H = problem.spec.horizon
    centres = torch.as_tensor(problem.grid.centres(), dtype=torch.float64)
    N = centres.shape[0]
    widest = max([len(layer) for layer in problem.product.layers[:H]] + [1])
    size = [min(local_actions, c) for c in problem.input_counts]
    out = []
    with torch.no_grad():
        for t in range(H):
            live = max(1, len(problem.product.layers[t]))
            parts = []
            for r in range(widest):
                mode = torch.full((N,), min(r, live - 1), dtype=torch.int64)
                u = net(centres, torch.full((N,), t, dtype=torch.int64), mode).numpy()
                parts.append(window_candidates(problem.input_counts, snap(problem.model, u), size))
            out.append(np.concatenate(parts, axis=1))
    return np.stack(out)


def lift(net: PolicyNet, problem: Problem, controller: Sequence[np.ndarray], *, epochs: int, batch_size: int,
         learning_rate: float, seed: int) -> float:
    """Train the NN to reproduce Ψ at every (cell centre, t, live state); the share of them where the
    snapped NN action equals Ψ afterwards."""
    centres = problem.grid.centres()
    N = centres.shape[0]
    xs, ts, us, ms = [], [], [], []
    actions = problem.actions.cpu().numpy()
    for t, psi in enumerate(controller):
        for r in range(psi.shape[0]):
            xs.append(centres)
            ts.append(np.full(N, t))
            us.append(actions[psi[r]])
            ms.append(np.full(N, r))
    if not xs:
        return 1.0
    x, t, u, m = np.concatenate(xs), np.concatenate(ts), np.concatenate(us), np.concatenate(ms)
    train(net, x, t, u, m if net.n_modes > 1 else None, epochs=epochs, batch_size=max(batch_size, LIFT_BATCH),
          learning_rate=learning_rate, seed=seed)
    with torch.no_grad():
        pred = net(torch.as_tensor(x), torch.as_tensor(t),
                   torch.as_tensor(m) if net.n_modes > 1 else None).numpy()
    target = np.concatenate([psi[r] for psi in controller for r in range(psi.shape[0])])
    return float(np.mean(snap(problem.model, pred) == target))


def coarsened(model: Model, spec: Spec, factor: int) -> tuple[Model, Spec]:
    """The model with every state dimension's cells divided by ``factor`` (at least 1 cell)."""
    states = tuple(dataclasses.replace(s, grid=dataclasses.replace(
        s.grid, kind="cells", value=float(max(1, grid_count(s) // factor)))) for s in model.states)
    m = model_from_text(format_model(dataclasses.replace(model, states=states)),
                        path=str(model.source.path) if model.source else "<coarse>")
    return m, spec_from_text(format_spec(spec), m)


StoppingRule = Callable[[SynthesisResult], bool]


def guided_synthesis(model: Model, spec: Spec, *, local_actions: int | None = None, iterations: int | None = None,
                     epochs: int | None = None, hidden: Sequence[int] | None = None, batch_size: int | None = None,
                     learning_rate: float | None = None, seed: int | None = None, expert: Path | None = None,
                     lift_epochs: int | None = None, stopping_rule: StoppingRule | None = None,
                     device: str = "cpu", max_memory: int | None = None, progress: Progress | None = None,
                     problem: Problem | None = None) -> GuidedResult:
    """The NNSynth loop. Settings default to the model's guide block, then to DEFAULTS."""
    t_start = time.perf_counter()
    g = model.guide_settings
    pick = lambda key, given: given if given is not None else g.get(key, DEFAULTS[key])  # noqa: E731
    I, K = int(pick("local_actions", local_actions)), int(pick("iterations", iterations))
    E_, B = int(pick("epochs", epochs)), int(pick("batch_size", batch_size))
    lr, sd = float(pick("learning_rate", learning_rate)), int(pick("seed", seed))
    widths = tuple(pick("hidden", hidden))
    lift_e = int(lift_epochs if lift_epochs is not None else DEFAULTS["lift_epochs"])
    expert_path = expert if expert is not None else g.get("expert")
    progress = progress or (lambda what, done, total: None)

    torch.manual_seed(sd)
    problem = problem or Problem(model, spec, device)
    H = spec.horizon
    net = PolicyNet(model, H, _widest_layer(problem), widths)
    mg = margin(model, H)
    rule = stopping_rule or (lambda r: mg.holds(r.v_avg, spec.threshold.p))

    bootstrap = None
    t0 = time.perf_counter()
    if expert_path is not None:
        data = load_expert(Path(expert_path), model)
        train(net, data.x, data.t, data.u, None, epochs=E_, batch_size=B, learning_rate=lr, seed=sd)
    else:
        data = None
        factor = _bootstrap_factor(model)
        coarse_model, coarse_spec = coarsened(model, spec, factor)
        coarse_problem = Problem(coarse_model, coarse_spec, device)
        coarse = synthesize(coarse_model, coarse_spec, "exhaustive", device=device, max_memory=max_memory,
                            problem=coarse_problem)
        lift(net, coarse_problem, coarse.controller, epochs=lift_e, batch_size=B, learning_rate=lr, seed=sd)
        bootstrap = (f"no expert data: the network was bootstrapped from an exhaustive solve on the grid "
                     f"coarsened {factor}x per state dimension ({coarse_model.n_cells} cells)")
    train_s = time.perf_counter() - t0

    rounds: list[Round] = []
    best: SynthesisResult | None = None
    best_round = 0
    stopped_by = "iterations"
    agreement: float | None = None
    previous: tuple[np.ndarray, ...] | None = None
    for k in range(K):
        if k > 0:
            t0 = time.perf_counter()
            agreement = lift(net, problem, previous, epochs=lift_e, batch_size=B, learning_rate=lr, seed=sd + k)
            if data is not None:
                train(net, data.x, data.t, data.u, None, epochs=E_, batch_size=B, learning_rate=lr, seed=sd + k)
            train_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        cand = project(net, problem, I)
        coverage = None if previous is None else _coverage(previous, cand)
        result = synthesize(model, spec, "local", candidates=cand, device=device, max_memory=max_memory,
                            problem=problem)
        rounds.append(Round(k, result.v_avg, time.perf_counter() - t0, agreement, train_s, coverage))
        progress("round", k + 1, K)
        if best is None or result.v_avg > best.v_avg:
            best, best_round = result, k
        if rule(result):
            stopped_by = "stopping rule"
            break
        if previous is not None and all(np.array_equal(a, b) for a, b in zip(previous, result.controller)):
            stopped_by = "fixed point (the round reproduced the previous controller)"
            break
        previous = result.controller
    assert best is not None
    settings = {"local_actions": I, "iterations": K, "epochs": E_, "batch_size": B, "learning_rate": lr,
                "seed": sd, "hidden": list(widths), "lift_epochs": lift_e,
                "expert": None if expert_path is None else str(expert_path)}
    return GuidedResult(best, rounds, best_round, mg, stopped_by, bootstrap, time.perf_counter() - t_start, settings)


def _coverage(controller: Sequence[np.ndarray], candidates: np.ndarray) -> float:
    """The share of (t, state, cell) whose action of ``controller`` is among the candidates."""
    hits, total = 0, 0
    for t, psi in enumerate(controller):
        for r in range(psi.shape[0]):
            hits += int(np.sum(np.any(candidates[t] == psi[r][:, None], axis=1)))
            total += psi.shape[1]
    return hits / total if total else 1.0


def _bootstrap_factor(model: Model, target_cells: int = 2000) -> int:
    """The smallest whole factor that brings the grid to at most ``target_cells`` cells."""
    n = len(model.states)
    return max(1, math.ceil((model.n_cells / target_cells) ** (1 / n)))
