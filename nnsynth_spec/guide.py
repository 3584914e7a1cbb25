"""NN guidance and the NNSynth loop (the paper's Algorithms 1 and 2).

An MLP proposes an action per (cell, time step); Project-by-Synth searches only the window of I grid
points per input dimension around it (I^m local actions) with the engine's local DP, keeping the
proposal wherever nothing in the window is better by more than the engine's tie tolerance. The loop
of Algorithm 1 then lifts the synthesized controller back into the network (imitation of Ψ_k at every
cell centre and t, until the snapped network reproduces it on LIFT_TARGET of them or lift_epochs
have run), updates it on the expert data, and projects again, until the stopping rule holds or K
rounds have run; the best controller is kept.

The network reads the normalised state z in [-1, 1]^n and t/H through a fixed Fourier encoding
(sin and cos of k·π/2 times each, k = 1..FREQUENCIES) and, where a layer of the product has several
live automaton states, a one-hot code of the state. Its output is one softmax per input dimension
over that dimension's grid points: the proposal is the most likely grid point, and the continuous
action (the softmax mean) lies in U by construction. Training is cross-entropy against grid points,
seeded and deterministic on the CPU.

Why not the paper's plain 10 x 10 regression network: the Lift must memorise a controller that
changes from cell to cell, and docs/guide.md asks 99 % of it. Measured on the robot's exhaustive
controller (27200 cell-time pairs), the plain network reaches 10 % (2 x 10) to 41 % (2 x 256, 27 s);
the encoded 2 x 128 classifier reaches 99 % in about 5 s (docs/guide.md).
"""

from __future__ import annotations

import functools
import math
import operator
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np
import torch
from torch import nn

from .abstraction import regridded
from .bellman import CostRule, Problem
from .datafile import read_columns
from .engine import SynthesisResult, synthesize, window_candidates
from .margin import Margin, margin
from .model import GUIDE_DEFAULTS, Model
from .spec import Spec

Progress = Callable[[str, int, int], None]

DEFAULTS = GUIDE_DEFAULTS  # the guide settings' defaults live with the model's guide keys
LIFT_BATCH = 2048  # lifting fits every (cell, t): large batches, far fewer optimiser steps
LIFT_LEARNING_RATE = 2e-2  # memorisation, decaying to a tenth: measured fastest to 99 % on the robot
LIFT_TARGET = 0.99  # docs/guide.md: after Lift the snapped network should equal Ψ_k on 99% of (cell, t)
FREQUENCIES = 12  # Fourier encoding: the highest frequency is 6 periods across the grid
DTYPE = torch.float32  # the network only proposes actions: single precision trains twice as fast


# ---------------------------------------------------------------------------------------------
# The network


class PolicyNet(nn.Module):
    """(normalised x, t/H, one-hot live state) -> a softmax over each input dimension's grid points."""

    def __init__(self, model: Model, horizon: int, n_modes: int, hidden: Sequence[int],
                 frequencies: int = FREQUENCIES) -> None:
        super().__init__()
        self.x_lo = torch.tensor([s.lo for s in model.states], dtype=DTYPE)
        self.x_hi = torch.tensor([s.hi for s in model.states], dtype=DTYPE)
        self.counts = tuple(model.input_counts)
        self.points = [torch.as_tensor(model.input_points(j), dtype=DTYPE) for j in range(len(model.inputs))]
        self.horizon = max(1, horizon)
        self.n_modes = n_modes
        self.freqs = torch.arange(1, frequencies + 1, dtype=DTYPE) * (math.pi / 2)
        width = (len(model.states) + 1) * (1 + 2 * frequencies) + (n_modes if n_modes > 1 else 0)
        layers: list[nn.Module] = []
        for h in hidden:
            layers += [nn.Linear(width, h), nn.Tanh()]
            width = h
        layers.append(nn.Linear(width, sum(self.counts)))
        self.body = nn.Sequential(*layers).to(DTYPE)

    def features(self, x: torch.Tensor | np.ndarray, t: torch.Tensor | np.ndarray,
                 mode: torch.Tensor | np.ndarray | None = None) -> torch.Tensor:
        z = 2 * (torch.as_tensor(x, dtype=DTYPE) - self.x_lo) / (self.x_hi - self.x_lo) - 1
        zt = torch.cat([z, (torch.as_tensor(t).to(DTYPE) / self.horizon)[:, None]], dim=1)
        parts = [zt]
        if self.freqs.numel():
            angle = zt[:, :, None] * self.freqs
            parts += [torch.sin(angle).flatten(1), torch.cos(angle).flatten(1)]
        if self.n_modes > 1:
            m = torch.zeros((z.shape[0], self.n_modes), dtype=DTYPE)
            if mode is not None:
                m[torch.arange(z.shape[0]), torch.as_tensor(mode)] = 1.0
            parts.append(m)
        return torch.cat(parts, dim=1)

    def logits(self, features: torch.Tensor) -> list[torch.Tensor]:
        """One block of logits per input dimension."""
        return list(torch.split(self.body(features), list(self.counts), dim=1))

    def forward(self, x: torch.Tensor, t: torch.Tensor, mode: torch.Tensor | None = None) -> torch.Tensor:
        """The continuous action: per input, the softmax mean of its grid points (inside U)."""
        return torch.stack([torch.softmax(b, dim=1) @ pts for b, pts in zip(self.logits(self.features(x, t, mode)),
                                                                        self.points)], dim=1)

    def propose(self, features: torch.Tensor) -> np.ndarray:
        """Flat input-grid indices of the most likely grid point per input dimension."""
        with torch.no_grad():
            idx = [b.argmax(dim=1).numpy() for b in self.logits(features)]
        return np.ravel_multi_index(tuple(idx), self.counts)


def train(net: PolicyNet, features: torch.Tensor, target: np.ndarray, *, epochs: int, batch_size: int,
          learning_rate: float, seed: int, stop_at: float | None = None, progress: Progress | None = None,
          label: str = "training epoch") -> float:
    """Cross-entropy imitation of flat input-grid indices ``target`` at ``features``; with ``stop_at``,
    the learning rate decays linearly to a tenth over the epochs and training ends once the proposals
    equal the targets on that share (checked after each epoch). Returns the final share."""
    target = np.asarray(target)
    if len(target) == 0:
        return 1.0
    per_dim = torch.as_tensor(np.stack(np.unravel_index(target, net.counts), axis=1))
    gen = torch.Generator().manual_seed(seed)
    opt = torch.optim.Adam(net.parameters(), lr=learning_rate)
    n = len(target)
    steps_per_epoch = -(-n // batch_size)
    total_steps, step = max(1, epochs * steps_per_epoch), 0
    agreement = float(np.mean(net.propose(features) == target))
    for epoch in range(epochs):
        if stop_at is not None and agreement >= stop_at:
            break
        order = torch.randperm(n, generator=gen)
        for lo in range(0, n, batch_size):
            if stop_at is not None:
                for group in opt.param_groups:
                    group["lr"] = learning_rate * max(0.1, 1 - step / total_steps)
            b = order[lo:lo + batch_size]
            loss = functools.reduce(operator.add, [nn.functional.cross_entropy(block, per_dim[b, j])
                                                   for j, block in enumerate(net.logits(features[b]))])
            opt.zero_grad()
            loss.backward()
            opt.step()
            step += 1
        agreement = float(np.mean(net.propose(features) == target))
        if progress is not None:
            progress(label, epoch + 1, epochs)
    return agreement


def imitate(net: PolicyNet, model: Model, data: "ExpertData", *, epochs: int, batch_size: int,
            learning_rate: float, seed: int, progress: Progress | None = None) -> float:
    """Update: imitation of the expert actions snapped to the input grid."""
    return train(net, net.features(data.x, data.t), snap(model, data.u), epochs=epochs,
                 batch_size=batch_size, learning_rate=learning_rate, seed=seed, progress=progress,
                 label="imitation epoch")


def snap(model: Model, u: np.ndarray) -> np.ndarray:
    """Flat input-grid indices of the grid points nearest to actions u (..., m)."""
    idx = []
    for j, v in enumerate(model.inputs):
        pts = model.input_points(j)
        step = (v.hi - v.lo) / (len(pts) - 1)
        idx.append(np.clip(np.rint((u[..., j] - v.lo) / step).astype(np.int64), 0, len(pts) - 1))
    return np.ravel_multi_index(tuple(idx), model.input_counts)


# ---------------------------------------------------------------------------------------------
# The reinforcement-learning update (docs/guide.md, "Update by reinforcement learning")

RL_COST_SHARE = 0.1  # the most a trajectory's cost takes off its return: satisfaction comes first
RL_INIT_STEPS = 4  # without expert data, the first Update's steps: this many times rl_steps


@dataclass(frozen=True)
class PolicyGradient:
    """What a REINFORCE update did: its steps, and the satisfied share and mean cost of the
    trajectories of its first and last step (the network's own stochastic policy)."""

    steps: int
    satisfied_first: float
    satisfied_last: float
    cost_first: float | None
    cost_last: float | None
    seconds: float


def reinforce(net: PolicyNet, problem: Problem, *, steps: int, samples: int, learning_rate: float, seed: int,
              progress: Progress | None = None) -> PolicyGradient:
    """Update by reinforcement learning (the paper's equation for ∇J): ``steps`` policy-gradient steps,
    each on ``samples`` trajectories of the continuous model from uniform initial states, the actions
    drawn from the network's softmax over each input's grid points (the live automaton state its
    mode). The return-to-go of step t is 1{φ} - Σ_{τ >= t} c(x_τ, u_τ) / scale, the cost (counted while
    the spec is undecided, as J counts it) scaled so that it takes at most RL_COST_SHARE off: the
    controller must satisfy φ first. The estimator is REINFORCE with a baseline, the mean return of
    the live trajectories at the same t, the advantages normalised; Adam. Long: the rollout and the
    gradient share their per-step records."""
    from .abstraction import UniformGrid
    from .cost import cost_range
    from .montecarlo import _step_all, initial_states, region_masks, wrapped

    t_start = time.perf_counter()
    model, spec = problem.model, problem.spec
    ab = problem.abstraction
    H, layers, automaton = spec.horizon, problem.product.layers, problem.automaton
    grid = UniformGrid.of(model)
    f = model.dynamics_numpy()
    cost = model.cost_numpy() if model.cost is not None else None
    scale = 1.0
    if cost is not None:
        c_lo, c_hi = cost_range(ab)
        scale = max(abs(c_lo), abs(c_hi), 1e-300) * H / RL_COST_SHARE
    sigma = np.asarray(model.std, dtype=np.float64)
    points = [np.asarray(model.input_points(j)) for j in range(len(model.inputs))]
    rng = np.random.default_rng(seed)
    gen = torch.Generator().manual_seed(seed)
    opt = torch.optim.Adam(net.parameters(), lr=learning_rate)
    history: list[tuple[float, float | None]] = []
    for step in range(steps):
        x = initial_states(model, spec, grid, ab.init_mask, samples, rng)
        n = x.shape[0]
        state = _step_all(automaton, np.full(n, automaton.initial), region_masks(spec, x))
        inside = np.ones(n, dtype=bool)
        accepted_before = np.zeros(n, dtype=bool)  # of the trajectories that left the box
        logps: list[torch.Tensor] = []
        rows: list[np.ndarray] = []
        spent = np.zeros((H, n))
        for t in range(H):
            live_rows = np.isin(state, np.asarray(layers[t], dtype=np.int64)) & inside
            idx = np.flatnonzero(live_rows)
            u = np.zeros((n, len(points)))
            if idx.size:
                mode = np.searchsorted(np.asarray(layers[t]), state[idx]) if len(layers[t]) else np.zeros(idx.size)
                blocks = net.logits(net.features(x[idx], np.full(idx.size, t), mode.astype(np.int64)))
                logp = torch.zeros(idx.size, dtype=DTYPE)
                for j, block in enumerate(blocks):
                    dist = torch.log_softmax(block, dim=1)
                    pick = torch.multinomial(dist.exp().detach(), 1, generator=gen)[:, 0]
                    logp = logp + dist.gather(1, pick[:, None])[:, 0]
                    u[idx, j] = points[j][pick.numpy()]
                logps.append(logp)
                rows.append(idx + t * n)
                if cost is not None:
                    spent[t, idx] = cost(x[idx], u[idx])
            nxt = wrapped(model, f(x, u) + sigma * rng.standard_normal(x.shape))
            x = np.where(inside[:, None], nxt, x)
            out = inside & (grid.locate(x) < 0)
            accepted_before[out] = state[out] == automaton.accept_sink
            inside &= ~out
            masks = np.where(inside, region_masks(spec, x), 0)
            state = np.where(inside, _step_all(automaton, state, masks), state)
        satisfied = np.where(inside, automaton.accepting[state].astype(bool), accepted_before).astype(np.float64)
        to_go = np.cumsum(spent[::-1], axis=0)[::-1] / scale  # Σ_{τ >= t} c, scaled: (H, n)
        returns = satisfied[None, :] - to_go
        history.append((float(satisfied.mean()), float(spent.sum(0).mean()) if cost is not None else None))
        if not logps:
            break
        flat = np.concatenate(rows)
        g = returns.reshape(-1)[flat]
        t_of = flat // n
        baseline = np.zeros(H)
        np.add.at(baseline, t_of, g)
        baseline /= np.maximum(np.bincount(t_of, minlength=H), 1)
        adv = g - baseline[t_of]
        adv = adv / (adv.std() + 1e-8)
        loss = -(torch.cat(logps) * torch.as_tensor(adv, dtype=DTYPE)).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        if progress is not None:
            progress("policy-gradient step", step + 1, steps)
    first, last = history[0], history[-1]
    return PolicyGradient(len(history), first[0], last[0], first[1], last[1], time.perf_counter() - t_start)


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
    data = read_columns(path, ["traj", "t", *model.state_names, *model.input_names], "expert",
                        unreadable_code="E001")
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
    training_seconds: float  # imitation + lift
    lift_coverage: float | None = None  # share where Ψ_{k-1} lies in the round's candidate window
    imitation_seconds: float = 0.0  # Update: training on the expert data (round 0: the first imitation)
    lift_seconds: float = 0.0  # Lift: training on Ψ_{k-1} (round 0: the bootstrap's, without expert data)
    projection_seconds: float = 0.0  # Project: the network's proposals and their windows
    synthesis_seconds: float = 0.0  # the local DP (seconds = projection + synthesis)

    def phases(self) -> dict[str, float]:
        return {"imitation": self.imitation_seconds, "lift": self.lift_seconds,
                "projection": self.projection_seconds, "synthesis": self.synthesis_seconds}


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
    choice: Any = None  # --mode auto: the choice.Choice that picked this run

    @property
    def v_avg(self) -> float:
        return self.result.v_avg

    def phases(self) -> dict[str, float]:
        """Seconds per phase of the whole loop: imitation, lift, projection, synthesis (the local
        DPs) and the rest (the problem's build, the bootstrap's solve, the margin)."""
        out = {k: sum(r.phases()[k] for r in self.rounds) for k in ("imitation", "lift", "projection", "synthesis")}
        out["other"] = max(0.0, self.seconds - sum(out.values()))
        return out

    def summary(self) -> dict:
        """The engine's summary of the best round, with the loop's history (docs/cli.md)."""
        out = self.result.summary()
        out.update({
            "mode": "guided", "seconds": self.seconds, "synthesis_seconds": sum(r.seconds for r in self.rounds),
            "training_seconds": sum(r.training_seconds for r in self.rounds),
            "rounds": [{"round": r.index, "v_avg": r.v_avg, "seconds": r.seconds,
                        "training_seconds": r.training_seconds, "lift_agreement": r.lift_agreement,
                        "lift_coverage": r.lift_coverage, "phases": r.phases()}
                       for r in self.rounds],
            "guided_phases": self.phases(),
            "best_round": self.best_round, "stopped_by": self.stopped_by, "bootstrap": self.bootstrap,
            "lift_target": LIFT_TARGET,
            "lift_target_met": all(r.lift_agreement is None or r.lift_agreement >= LIFT_TARGET for r in self.rounds),
            "margin": {"lambda": self.margin.cell_diameter, "horizon": self.margin.horizon,
                       "measure": self.margin.measure, "lipschitz_f": self.margin.lipschitz_f,
                       "lipschitz_declared": self.margin.lipschitz_declared,
                       "lipschitz_derived": self.margin.lipschitz_derived, "sound": self.margin.sound,
                       "unavailable": self.margin.unavailable,
                       "l_tau": self.margin.l_tau, "value": self.margin.value, "vacuous": self.margin.vacuous},
            "settings": self.settings,
            **({} if self.choice is None else {"mode_choice": self.choice.summary()}),
        })
        return out


def _widest_layer(problem: Problem) -> int:
    """The most live automaton states any layer of the product has (at least 1)."""
    return max([len(layer) for layer in problem.product.layers] + [1])


def _lattice(problem: Problem, rows: Sequence[int]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(cell centre, t, live state) for ``rows[t]`` states of each layer t, t-major then state then
    cell; a state past the layer's live ones reads as its last live one."""
    centres = problem.abstraction.source_centres()  # the cells, or the leaves of a non-uniform grid
    N = centres.shape[0]
    xs, ts, ms = [], [], []
    for t, count in enumerate(rows):
        live = max(1, len(problem.product.layers[t]))
        for r in range(count):
            xs.append(centres)
            ts.append(np.full(N, t))
            ms.append(np.full(N, min(r, live - 1)))
    if not xs:
        return np.zeros((0, centres.shape[1])), np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
    return np.concatenate(xs), np.concatenate(ts), np.concatenate(ms)


def project(net: PolicyNet, problem: Problem, local_actions: int) -> tuple[np.ndarray, np.ndarray]:
    """Candidates (H, cells, K): the windows around the NN's proposals at each cell centre and t, one
    window per live state of the layer (K = I^m times the widest layer's live states); and the
    proposals themselves (H, widest, cells), which the synthesis keeps where they tie."""
    H, N = problem.spec.horizon, problem.n_cells
    widest = _widest_layer(problem)
    x, t, m = _lattice(problem, [widest] * H)
    proposal = net.propose(net.features(x, t, m if net.n_modes > 1 else None)).reshape(H, widest, N)
    size = [min(local_actions, c) for c in problem.input_counts]
    windows = window_candidates(problem.input_counts, proposal, size)  # (H, widest, N, I^m)
    return np.moveaxis(windows, 1, 2).reshape(H, N, widest * windows.shape[-1]), proposal  # H may be 0


def lift(net: PolicyNet, problem: Problem, controller: Sequence[np.ndarray], *, epochs: int, seed: int,
         learning_rate: float = LIFT_LEARNING_RATE, progress: Progress | None = None) -> float:
    """Train the NN to reproduce Ψ at every (cell centre, t, live state) until its proposals equal Ψ on
    LIFT_TARGET of them, or for ``epochs``; returns the share reached."""
    x, t, m = _lattice(problem, [psi.shape[0] for psi in controller])
    if not len(x):  # nothing to reproduce: no live state at any step (or none at all, a spec of depth 0)
        return 1.0
    target = np.concatenate([psi.reshape(-1) for psi in controller])
    return train(net, net.features(x, t, m if net.n_modes > 1 else None), target, epochs=epochs,
                 batch_size=LIFT_BATCH, learning_rate=learning_rate, seed=seed, stop_at=LIFT_TARGET,
                 progress=progress, label="lift epoch")


def coarsened(model: Model, spec: Spec, factor: int) -> tuple[Model, Spec]:
    """The model with every state dimension's cells divided by ``factor`` (at least 1 cell)."""
    return regridded(model, spec, [max(1, c // factor) for c in model.cell_counts])


StoppingRule = Callable[[SynthesisResult], bool]


def guided_synthesis(model: Model, spec: Spec, *, local_actions: int | None = None, iterations: int | None = None,
                     epochs: int | None = None, hidden: Sequence[int] | None = None, batch_size: int | None = None,
                     learning_rate: float | None = None, seed: int | None = None, expert: Path | None = None,
                     lift_epochs: int | None = None, stopping_rule: StoppingRule | None = None,
                     device: str = "cpu", max_memory: int | None = None, progress: Progress | None = None,
                     problem: Problem | None = None, lipschitz_f: float | None = None,
                     objective: str = "centre", baseline: Sequence[np.ndarray] | None = None,
                     cluster: Any = None, cost: CostRule | None = None, update: str | None = None,
                     rl_steps: int | None = None, rl_samples: int | None = None) -> GuidedResult:
    """The NNSynth loop (Long: Algorithm 1 step by step, the bootstrap, then Project-by-Synth, Lift
    and Update per round, kept in one function so that it reads as the paper's listing). Settings
    default to the model's guide block, then to DEFAULTS. With the
    centre objective the loop stops early when Theorem 1's margin holds, with ``lipschitz_f`` declared
    as for the certificate (the margin's rules, :class:`~nnsynth_spec.margin.Margin`: only a sound ς
    can stop it); with the robust objective each round's values are the sound bound V_lo of its
    controller, and the loop stops once V_lo meets the threshold. Its candidates are the network's
    windows and the I x I windows around the actions of a ``baseline`` controller (default: this
    loop's own centre-objective run), so that its V_lo is at least the baseline's in every cell (the
    local DP's optimum over sets that contain the baseline's actions; up to H x TIE_TOLERANCE where
    a proposal is kept on a near tie). With a ``cost`` rule every DP weighs the cost (the bootstrap's
    too), and the round kept is the one of least J among those within the rule's tolerance of the
    best V_avg (docs/objectives.md, "Cost"). ``update="rl"``: the Update is :func:`reinforce` (a
    policy-gradient step on the simulated continuous model, the cost in its return) instead of the
    imitation of expert data; without expert data the network starts from RL_INIT_STEPS times as many
    steps of it instead of the coarse bootstrap (docs/guide.md, "Update by reinforcement learning")."""
    t_start = time.perf_counter()
    def pick(key: str, given: Any) -> Any:
        return given if given is not None else model.guide_setting(key)

    I, K = int(pick("local_actions", local_actions)), int(pick("iterations", iterations))
    E_, B = int(pick("epochs", epochs)), int(pick("batch_size", batch_size))
    lr, sd = float(pick("learning_rate", learning_rate)), int(pick("seed", seed))
    widths = tuple(pick("hidden", hidden))
    lift_e = int(pick("lift_epochs", lift_epochs))
    expert_path = pick("expert", expert)
    how = str(pick("update", update))
    n_rl, m_rl = int(pick("rl_steps", rl_steps)), int(pick("rl_samples", rl_samples))
    progress = progress or (lambda what, done, total: None)

    problem = problem or Problem(model, spec, device)
    if objective == "robust" and baseline is None:
        # the paper's loop first: the robust windows then also hold its actions (see above)
        baseline = guided_synthesis(
            model, spec, local_actions=local_actions, iterations=iterations, epochs=epochs, hidden=hidden,
            batch_size=batch_size, learning_rate=learning_rate, seed=seed, expert=expert, lift_epochs=lift_epochs,
            device=device, max_memory=max_memory, progress=progress, problem=problem,
            lipschitz_f=lipschitz_f, update=update, rl_steps=rl_steps, rl_samples=rl_samples).result.controller
    torch.manual_seed(sd)
    H = spec.horizon
    net = PolicyNet(model, H, _widest_layer(problem), widths)
    mg = margin(model, H, lipschitz_f, problem.gp)
    p = spec.threshold.p
    if stopping_rule is not None:
        rule = stopping_rule
    elif objective == "robust":
        rule = lambda r: (r.v_min if spec.threshold.everywhere else r.v_avg) >= p  # noqa: E731
    else:
        rule = lambda r: mg.holds(r.v_avg, p)  # noqa: E731

    bootstrap = None
    t0 = time.perf_counter()
    imitation_s = lift_s = 0.0
    rl_runs: list[PolicyGradient] = []

    def rl_update(steps: int, seed: int) -> None:
        rl_runs.append(reinforce(net, problem, steps=steps, samples=m_rl, learning_rate=lr, seed=seed,
                                 progress=progress))

    if expert_path is not None:
        data = load_expert(Path(expert_path), model)
        imitate(net, model, data, epochs=E_, batch_size=B, learning_rate=lr, seed=sd, progress=progress)
        if how == "rl":
            rl_update(n_rl, sd)
        imitation_s = time.perf_counter() - t0
    elif how == "rl":  # Algorithm 1 with reinforcement learning: no expert data, no coarse solve
        data = None
        rl_update(RL_INIT_STEPS * n_rl, sd)
        imitation_s = time.perf_counter() - t0
        first = rl_runs[0]
        bootstrap = (f"no expert data: the network was trained by reinforcement learning ({first.steps} policy-"
                     f"gradient steps of {m_rl} simulated trajectories; satisfied share {first.satisfied_first:.3f}"
                     f" -> {first.satisfied_last:.3f})")
    else:
        data = None
        factor = _bootstrap_factor(model)
        coarse_model, coarse_spec = coarsened(model, spec, factor)
        coarse_problem = Problem(coarse_model, coarse_spec, device)
        coarse = synthesize(coarse_model, coarse_spec, "exhaustive", device=device, max_memory=max_memory,
                            problem=coarse_problem, progress=progress, cost=cost)
        t1 = time.perf_counter()
        lift(net, coarse_problem, coarse.controller, epochs=lift_e, seed=sd, progress=progress)
        lift_s = time.perf_counter() - t1
        bootstrap = (f"no expert data: the network was bootstrapped from an exhaustive solve on the grid "
                     f"coarsened {factor}x per state dimension ({coarse_model.n_cells} cells)")
    train_s = time.perf_counter() - t0

    rounds: list[Round] = []
    results: list[SynthesisResult] = []
    best: SynthesisResult | None = None
    best_round = 0
    stopped_by = "iterations"
    agreement: float | None = None
    previous: tuple[np.ndarray, ...] | None = None
    for k in range(K):
        if k > 0:
            t0 = time.perf_counter()
            assert previous is not None  # set by the round before
            agreement = lift(net, problem, previous, epochs=lift_e, seed=sd + k, progress=progress)
            lift_s = time.perf_counter() - t0
            if how == "rl":
                rl_update(n_rl, sd + k)
            elif data is not None:
                imitate(net, model, data, epochs=E_, batch_size=B, learning_rate=lr, seed=sd + k, progress=progress)
            train_s = time.perf_counter() - t0
            imitation_s = train_s - lift_s
        t0 = time.perf_counter()
        cand, proposal = project(net, problem, I)
        if baseline is not None:
            cand = np.concatenate([cand, _windows_around(baseline, problem, I)], axis=2)
        if previous is not None:
            # and the windows around the previous round's actions: that controller stays among the
            # candidates, so no round is worse than the one before (Bellman's operator is monotone),
            # however much of it the Lift reproduced
            cand = np.concatenate([cand, _windows_around(previous, problem, I)], axis=2)
        coverage = None if previous is None else _coverage(previous, cand)
        t1 = time.perf_counter()
        result = synthesize(model, spec, "local", candidates=cand, preferred=proposal, device=device,
                            max_memory=max_memory, problem=problem, progress=progress, objective=objective,
                            cluster=cluster, cost=cost)
        t2 = time.perf_counter()
        rounds.append(Round(k, result.v_avg, t2 - t0, agreement, train_s, coverage, imitation_s, lift_s,
                            t1 - t0, t2 - t1))
        progress("round", k + 1, K)
        results.append(result)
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
    if cost is not None and cost.weight == 0:  # the least J among the rounds within the tolerance of the best V
        near = [k for k, r in enumerate(results) if r.v_avg >= best.v_avg - cost.tolerance]
        best_round = min(near, key=lambda k: (float(results[k].j_avg or 0.0), k))
        best = results[best_round]
    settings = {"local_actions": I, "iterations": K, "epochs": E_, "batch_size": B, "learning_rate": lr,
                "seed": sd, "hidden": list(widths), "lift_epochs": lift_e,
                "expert": None if expert_path is None else str(expert_path),
                "update": how, "rl_steps": n_rl, "rl_samples": m_rl}
    return GuidedResult(best, rounds, best_round, mg, stopped_by, bootstrap, time.perf_counter() - t_start, settings)


def _windows_around(controller: Sequence[np.ndarray], problem: Problem, local_actions: int) -> np.ndarray:
    """(H, cells, widest x I^m) the I x I windows around a controller's actions of every live state:
    where the robust optimum lies near the centre one (the centre value bounds the robust one from
    above), the robust loop finds it there."""
    rows = _rows_as_candidates(controller, problem)
    size = [min(local_actions, c) for c in problem.input_counts]
    return window_candidates(problem.input_counts, rows, size).reshape(*rows.shape[:2], rows.shape[2] * math.prod(size))


def _rows_as_candidates(controller: Sequence[np.ndarray], problem: Problem) -> np.ndarray:
    """(H, cells, widest) a controller's actions of every live state as extra candidates per cell
    (a layer with fewer live states repeats its last row; none: action 0)."""
    widest = _widest_layer(problem)
    out = np.zeros((len(controller), problem.n_cells, widest), dtype=np.int64)
    for t, psi in enumerate(controller):
        psi = np.asarray(psi)
        if psi.shape[0]:
            rows = psi[np.minimum(np.arange(widest), psi.shape[0] - 1)]  # (widest, N)
            out[t] = rows.T
    return out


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
