"""Monte Carlo of the continuous closed loop (docs/certificate.md, derivation 3).

Trajectories start uniformly in init (a uniform init cell, a uniform point in it, kept when the
point satisfies init), run ``x_{t+1} = f(x_t, u_t) + N(0, diag σ²)`` with the true dynamics and
untruncated noise, and act by ``u_t = Ψ(t, s_t, cell(x_t))`` where s_t is the automaton state after
the exact labels of x_0 .. x_t. A trajectory is judged by the reference semantics
(:func:`semantics.holds`) on the exact labels of x_0 .. x_H — except one that leaves the state box
while its automaton state is not yet accepting for good, which fails (the outside sink of docs/semantics.md).
Trajectories whose automaton has already decided keep moving under the first input grid point; the
verdict no longer depends on it. The automaton's verdict is checked against the reference semantics
on every trajectory that stays in the box: a disagreement is a bug and raises.

The 99% Clopper–Pearson interval of the success rate is reported; its upper end must not fall below
the interval bound's mean over the sampled initial cells (a soundness bug otherwise: raise).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Any, Callable, Sequence

import numpy as np
import torch
from scipy import stats

from .abstraction import UniformGrid
from .automaton import Automaton
from .diagnostics import DomainError, ResourceError
from .gp import GPError
from .gp import of_model as gp_of_model
from .interval import Interval, enclose
from .limits import MC_BATCH, check_samples
from .model import Model
from .semantics import holds
from .spec import Spec

Progress = Callable[[str, int, int], None]
CONFIDENCE = 0.99
# a cost's interval is the normal one at CONFIDENCE; the enclosure is contradicted only beyond the
# empirical Bernstein bound at this level (a check that a correct bound fails once in 10^6 runs, not
# once in 100, whatever the costs' distribution: _cost_alarm_slack)
COST_ALARM_LEVEL = 1e-6
INIT_ROUNDS = 1000  # rounds of rejection sampling of init's points before E610


class MonteCarloInconsistent(AssertionError):
    """The simulation contradicts a bound or the automaton: a bug in nnsynth, never in the input."""


@dataclass(frozen=True)
class MonteCarlo:
    samples: int
    successes: int
    seed: int
    confidence: float
    ci_low: float
    ci_high: float
    v_lo_sample_mean: float | None  # the interval bound's mean over the sampled initial cells
    seconds: float
    cost: "CostEstimate | None" = None  # with a cost: the trajectories' mean cost and its interval

    @property
    def rate(self) -> float:
        return self.successes / self.samples if self.samples else float("nan")


@dataclass(frozen=True)
class CostEstimate:
    """The Monte Carlo estimate of the expected cost J: the mean of the trajectories' Σ c(x_t, u_t),
    its normal confidence interval, and the enclosure [J_lo, J_hi]'s means over the same initial cells."""

    mean: float
    ci_low: float
    ci_high: float
    j_lo_sample_mean: float | None
    j_hi_sample_mean: float | None


def clopper_pearson(successes: int, samples: int, confidence: float = CONFIDENCE) -> tuple[float, float]:
    """The exact (Clopper–Pearson) two-sided interval of a binomial proportion."""
    if samples <= 0:
        return 0.0, 1.0
    alpha = 1 - confidence
    k, n = successes, samples
    low = 0.0 if k == 0 else float(stats.beta.ppf(alpha / 2, k, n - k + 1))
    high = 1.0 if k == n else float(stats.beta.ppf(1 - alpha / 2, k + 1, n - k))
    return low, high


def region_masks(spec: Spec, x: np.ndarray) -> np.ndarray:
    """Bitmask (bit i: region i) of the regions that contain each point."""
    out = np.zeros(x.shape[0], dtype=np.int64)
    for i, region in enumerate(spec.regions):
        out |= region.contains(x).astype(np.int64) << i
    return out


def _init_ok(spec: Spec, masks: np.ndarray) -> np.ndarray:
    if spec.init is None:
        return np.ones(masks.shape[0], dtype=bool)
    names = [r.name for r in spec.regions]
    cache: dict[int, bool] = {}
    for m in np.unique(masks).tolist():
        cache[m] = holds(spec.init, [frozenset(n for i, n in enumerate(names) if m >> i & 1)])
    return np.array([cache[m] for m in masks.tolist()], dtype=bool)


def initial_states(model: Model, spec: Spec, grid: UniformGrid, init_mask: np.ndarray, samples: int,
                   rng: np.random.Generator) -> np.ndarray:
    """Uniform points of init: uniform init cells, uniform points in them, kept where init holds."""
    cells = np.flatnonzero(init_mask)
    if cells.size == 0:
        raise ValueError("initial_states: no cell meets init")
    lo, hi = grid.bounds()
    out: list[np.ndarray] = []
    have = 0
    for _ in range(INIT_ROUNDS):
        pick = cells[rng.integers(0, cells.size, size=samples)]
        x = lo[pick] + (hi[pick] - lo[pick]) * rng.random((samples, grid.dim))
        x = x[_init_ok(spec, region_masks(spec, x))]
        out.append(x)
        have += x.shape[0]
        if have >= samples:
            break
    else:  # a user's init (unaligned with a huge cell) that rejection sampling cannot reach: say so
        tried = INIT_ROUNDS * samples
        raise ResourceError(
            f"the Monte Carlo run cannot draw its initial states: init holds almost none of the cells it meets "
            f"(only {have} of {tried:,} uniform points in them met init)", getattr(spec.init, "span", None),
            code="E610", needed=float(samples), limit=float(have), unit="points",
            hint="align init's bounds with the grid's cell edges (or refine the grid), or skip the Monte Carlo "
                 "run with --mc 0")
    return np.concatenate(out)[:samples]


@dataclass(frozen=True)
class Rollout:
    """Simulated closed-loop trajectories: ``x`` (n, H + 1, dims) (frozen after leaving the box),
    ``masks`` (H + 1, n) the region bitmasks of each point, ``state`` the automaton state after the
    last point in the box, ``left_at`` the step that left the box (-1: never), and whether the
    automaton had accepted for good before that."""

    x: np.ndarray
    masks: np.ndarray
    state: np.ndarray
    left_at: np.ndarray
    decided_before_leaving: np.ndarray
    start_cells: np.ndarray
    inputs: np.ndarray | None = None  # (n, H, m) the inputs applied (NaN once outside), when recorded
    costs: np.ndarray | None = None  # (n,) Σ c(x_t, u_t) over the steps before the spec is decided (a cost)

    def satisfied(self, automaton: Automaton) -> np.ndarray:
        """Whether each trajectory satisfies the spec, by the automaton (Monte Carlo checks it against
        the reference semantics): accepted at the end, or accepted for good before leaving the box."""
        return np.where(self.left_at >= 0, self.decided_before_leaving, automaton.accepting[self.state].astype(bool))


def rollout(model: Model, spec: Spec, automaton: Automaton, layers: Sequence[Sequence[int]],
            controller: Sequence[np.ndarray], init_mask: np.ndarray | None, *, samples: int,
            rng: np.random.Generator, progress: Progress | None = None, gp: GPError | None = None,
            x0: np.ndarray | None = None, record_inputs: bool = False, device: str = "cpu") -> Rollout:
    """Trajectories of the continuous closed loop from uniform initial states of init (or from the
    given ``x0``, (samples, dims), inside the box). With a GP error (``gp``, default the model's own)
    the step is the GP posterior model's: ``f + μ_g + sqrt(σ² + σ_g²) ξ``. Long: one loop over the
    time steps; each groups the trajectories by their automaton state. On another ``device`` (cuda)
    the dynamics and the GP error are evaluated there; the noise is drawn here, so that a seed gives
    the same trajectories on every device (to the rounding of f)."""
    check_samples(samples)  # E606 before the paths exist
    progress = progress or (lambda what, done, total: None)
    gp = gp if gp is not None else gp_of_model(model)
    grid = UniformGrid.of(model)
    H = spec.horizon
    f = dynamics_on(model, device)
    sigma = np.array(model.std, dtype=np.float64)
    axes = [model.input_points(j) for j in range(len(model.inputs))]
    actions = np.stack([g.reshape(-1) for g in np.meshgrid(*axes, indexing="ij")], axis=1)

    if x0 is None:
        assert init_mask is not None
        x = initial_states(model, spec, grid, init_mask, samples, rng)
    else:
        x = wrapped(model, np.asarray(x0, dtype=np.float64).reshape(samples, grid.dim))
    n = x.shape[0]
    inputs = np.full((n, H, len(model.inputs)), np.nan) if record_inputs else None
    cost = model.cost_numpy() if model.cost is not None else None
    costs = np.zeros(n) if cost is not None else None
    path = np.empty((n, H + 1, grid.dim))
    path[:, 0] = x
    start_cells = grid.locate(x)
    masks = np.zeros((H + 1, n), dtype=np.int64)
    masks[0] = region_masks(spec, x)
    state = _step_all(automaton, np.full(n, automaton.initial), masks[0])
    left_at = np.full(n, -1)
    decided_before_leaving = np.zeros(n, dtype=bool)
    for t in range(H):
        inside = left_at < 0
        cells = grid.locate(x)
        act = np.zeros(n, dtype=np.int64)
        for r, s in enumerate(layers[t]):
            sel = inside & (state == s)
            act[sel] = np.asarray(controller[t])[r, cells[sel]]
        u = actions[act]
        if inputs is not None:
            inputs[inside, t] = u[inside]
        if costs is not None and cost is not None:  # spent while undecided, as the DP's J counts it
            live = inside & np.isin(state, np.asarray(layers[t], dtype=np.int64))
            costs[live] += cost(x[live], u[live])
        mean, sd = f(x, u), sigma
        if gp is not None:
            xu = torch.as_tensor(np.concatenate([x, u], axis=1), dtype=torch.float64, device=device)
            mu, var = gp.predict(xu)
            mean, sd = mean + mu.cpu().numpy(), np.sqrt(sigma ** 2 + var.cpu().numpy())
        x = np.where(inside[:, None], wrapped(model, mean + sd * rng.standard_normal(x.shape)), x)
        path[:, t + 1] = x
        out = inside & (grid.locate(x) < 0)
        left_at[out] = t + 1
        decided_before_leaving[out] = state[out] == automaton.accept_sink
        still = left_at < 0
        masks[t + 1] = np.where(still, region_masks(spec, x), 0)
        state = np.where(still, _step_all(automaton, state, masks[t + 1]), state)
        progress("Monte Carlo step", t + 1, H)
    return Rollout(path, masks, state, left_at, decided_before_leaving, start_cells, inputs, costs)


def wrapped(model: Model, x: np.ndarray) -> np.ndarray:
    """States with each periodic dimension reduced to its period [lo, hi) (docs/language.md,
    "Periodic states"): an angle that turned past hi is lo again, and never leaves the box."""
    if not any(model.periodic):
        return x
    x = x.copy()
    for i, s in enumerate(model.states):
        if s.periodic:
            x[:, i] = s.lo + np.mod(x[:, i] - s.lo, s.period)
            x[:, i] = np.where(x[:, i] >= s.hi, s.lo, x[:, i])  # mod's rounding can give hi itself
    return x


def batch_sizes(samples: int, batch: int = MC_BATCH) -> list[int]:
    """The trajectories of each batch: ``batch`` each, the last one the rest."""
    return [min(batch, samples - i) for i in range(0, samples, batch)]


def batch_rng(seed: int, b: int) -> np.random.Generator:
    """Batch b's random stream: the seed's own for the first (so a run of at most one batch is the
    seed's stream, as before batches), ``default_rng([seed, b])`` for the others."""
    return np.random.default_rng(seed if b == 0 else [seed, b])


@dataclass(frozen=True)
class Batch:
    """One batch of the Monte Carlo run: its trajectories, their successes, and the interval bound
    summed over their initial cells (None without a bound)."""

    samples: int
    successes: int
    v_lo_sum: float | None
    cost_sum: float | None = None  # with a cost: Σ and Σ² of the trajectories' costs,
    cost_squares: float | None = None
    j_sums: tuple[float, float] | None = None  # and the enclosure [J_lo, J_hi] summed over their initial cells


def simulate_batch(model: Model, spec: Spec, automaton: Automaton, layers: Sequence[Sequence[int]],
                   controller: Sequence[np.ndarray], init_mask: np.ndarray, *, samples: int, seed: int, b: int,
                   v_lo: np.ndarray | None = None, progress: Progress | None = None,
                   gp: GPError | None = None, device: str = "cpu",
                   j_bounds: tuple[np.ndarray, np.ndarray] | None = None) -> Batch:
    """Batch b of :func:`simulate` (``samples`` trajectories from :func:`batch_rng`), each judged by
    the reference semantics; raise :class:`MonteCarloInconsistent` where the automaton disagrees.
    A cluster's worker runs this for its batches (nnsynth_spec.cluster)."""
    ro = rollout(model, spec, automaton, layers, controller, init_mask, samples=samples, rng=batch_rng(seed, b),
                 progress=progress, gp=gp, device=device)
    names = [r.name for r in spec.regions]
    n = ro.x.shape[0]
    success = np.zeros(n, dtype=bool)
    gone = ro.left_at >= 0
    success[gone] = ro.decided_before_leaving[gone]
    stayed = np.flatnonzero(~gone)
    cache: dict[bytes, bool] = {}
    automaton_says = automaton.accepting[ro.state].astype(bool)
    for i in stayed.tolist():
        key = ro.masks[:, i].tobytes()
        if key not in cache:
            trace = [frozenset(nm for j, nm in enumerate(names) if m >> j & 1) for m in ro.masks[:, i].tolist()]
            cache[key] = holds(spec.formula, trace)
        success[i] = cache[key]
    disagree = stayed[success[stayed] != automaton_says[stayed]]
    if disagree.size:
        raise MonteCarloInconsistent(
            f"the automaton and the reference semantics disagree on {disagree.size} simulated trajectories")
    v_lo_sum = None if v_lo is None else float(np.sum(np.asarray(v_lo)[ro.start_cells]))
    if ro.costs is None:
        return Batch(n, int(success.sum()), v_lo_sum)
    j_sums = None if j_bounds is None else (float(np.sum(np.asarray(j_bounds[0])[ro.start_cells])),
                                            float(np.sum(np.asarray(j_bounds[1])[ro.start_cells])))
    return Batch(n, int(success.sum()), v_lo_sum, float(ro.costs.sum()), float(np.square(ro.costs).sum()), j_sums)


def simulate(model: Model, spec: Spec, automaton: Automaton, layers: Sequence[Sequence[int]],
             controller: Sequence[np.ndarray], init_mask: np.ndarray, *, samples: int, seed: int,
             v_lo: np.ndarray | None = None, progress: Progress | None = None,
             gp: GPError | None = None, device: str = "cpu", cluster: Any = None,
             batch: int = MC_BATCH, j_bounds: tuple[np.ndarray, np.ndarray] | None = None) -> MonteCarlo:
    """Run the closed loop from ``samples`` initial states, in batches of ``batch`` (batch b from
    :func:`batch_rng`; with a ``cluster``, the batches shared among its workers: the same figures);
    raise :class:`MonteCarloInconsistent` when the Clopper–Pearson upper end lies below the mean of
    ``v_lo`` over the sampled initial cells. With a cost, the mean cost too, checked against the
    enclosure ``j_bounds`` (J_lo, J_hi per cell) in the same way."""
    check_samples(samples)  # E606 before anything runs
    t0 = time.perf_counter()
    sizes = batch_sizes(samples, batch)
    args = (model, spec, automaton, layers, controller, init_mask)
    if cluster is not None:
        batches = cluster.simulate(args, sizes, seed=seed, v_lo=v_lo, gp=gp, progress=progress, j_bounds=j_bounds)
    else:
        batches = []
        for b, size in enumerate(sizes):
            step = progress if len(sizes) == 1 else None  # one line per batch, not per step of each
            batches.append(simulate_batch(*args, samples=size, seed=seed, b=b, v_lo=v_lo, progress=step,
                                          gp=gp, device=device, j_bounds=j_bounds))
            if len(sizes) > 1 and progress is not None:
                progress("Monte Carlo batch", b + 1, len(sizes))
    n = sum(x.samples for x in batches)
    k = sum(x.successes for x in batches)
    low, high = clopper_pearson(k, n)
    comparand = None
    if v_lo is not None:
        comparand = sum(float(x.v_lo_sum or 0.0) for x in batches) / n
        if high < comparand:
            raise MonteCarloInconsistent(
                f"Monte Carlo's {100 * CONFIDENCE:.0f}% interval [{low:.4f}, {high:.4f}] lies below the sound "
                f"bound's mean {comparand:.4f} over the same initial cells: the bound is wrong")
    cost = _cost_estimate(batches, run_cost_width(model, spec.horizon))
    return MonteCarlo(n, k, seed, CONFIDENCE, low, high, comparand, time.perf_counter() - t0, cost)


def run_cost_width(model: Model, horizon: int) -> float:
    """The width R of an interval that holds every run's cost, [H·min(c_lo, 0), H·max(c_hi, 0)]: a run
    pays c at most H times, only inside the box and at input grid points, where c lies in its
    enclosure [c_lo, c_hi] over the box and the input ranges (inf where c cannot be enclosed)."""
    if model.cost is None:
        return 0.0
    try:
        iv = enclose(model.cost, {v.name: Interval.of(v.lo, v.hi) for v in model.axes}, model.constant_values)
    except DomainError:
        return math.inf
    return horizon * (max(float(np.max(iv.hi)), 0.0) - min(float(np.min(iv.lo)), 0.0))


def _cost_alarm_slack(n: int, sd: float, width: float) -> float:
    """How far the mean cost of n runs may lie from the mean of their cells' J before it contradicts
    the enclosure. Not the normal interval's 5 standard errors: the runs' costs can be far from
    normal, and a sample where every run paid the same (sd 0, easy at 200 runs when the rare dearer
    or cheaper runs have probability ~1/n) makes that interval a point, while the expectation can lie
    anywhere a rare run takes it — in [J_lo, J_hi] and away from the point. What holds whatever the
    distribution is the empirical Bernstein bound (Maurer and Pontil 2009, Theorem 4): n independent
    costs (given their initial cells; each cell's mean at least its J_lo, at most its J_hi, when the
    enclosure is sound) in an interval of width R, with sample standard deviation sd, have a mean
    within sqrt(2 sd² ln(4/δ) / n) + 7 R ln(4/δ) / (3 (n - 1)) of their expectation's but with
    probability δ (COST_ALARM_LEVEL, two-sided). With sd > 0 its first term is 5.5 standard errors;
    with sd = 0 the second alone: a constant cost outside the enclosure by more than that is evidence,
    one inside it (or by rounding's 1e-9 relative) never is."""
    if n < 2:
        return math.inf
    log_term = math.log(4 / COST_ALARM_LEVEL)
    return math.sqrt(2 * sd * sd * log_term / n) + 7 * width * log_term / (3 * (n - 1))


def _cost_estimate(batches: Sequence[Batch], width: float) -> CostEstimate | None:
    """The mean cost of the batches and its interval, checked against the enclosure: raise when the
    mean lies beyond _cost_alarm_slack outside it, the runs' costs in an interval of ``width``."""
    if not batches or batches[0].cost_sum is None:
        return None
    n = sum(x.samples for x in batches)
    total = sum(float(x.cost_sum or 0.0) for x in batches)
    squares = sum(float(x.cost_squares or 0.0) for x in batches)
    mean = total / n
    sd = math.sqrt(max(0.0, squares / n - mean * mean) * n / max(1, n - 1))
    se = sd / math.sqrt(n)
    z = float(stats.norm.ppf(0.5 + CONFIDENCE / 2))
    lo_mean = hi_mean = None
    if batches[0].j_sums is not None:
        lo_mean = sum(x.j_sums[0] for x in batches if x.j_sums is not None) / n
        hi_mean = sum(x.j_sums[1] for x in batches if x.j_sums is not None) / n
        slack = _cost_alarm_slack(n, sd, width) + 1e-9 * (1 + abs(mean))
        if mean < lo_mean - slack or mean > hi_mean + slack:
            raise MonteCarloInconsistent(
                f"Monte Carlo's mean cost {mean:.6g} (standard error {se:.3g}) lies outside the sound "
                f"enclosure [{lo_mean:.6g}, {hi_mean:.6g}] over the same initial cells: the enclosure is wrong")
    return CostEstimate(mean, mean - z * se, mean + z * se, lo_mean, hi_mean)


def dynamics_on(model: Model, device: str = "cpu", use_torch: bool | None = None
                ) -> Callable[[np.ndarray, np.ndarray], np.ndarray]:
    """``f(x, u)`` on arrays: numpy's on the CPU, torch's on another device (the arrays moved there
    and the result back; ``use_torch`` forces either)."""
    if not (torch.device(device).type != "cpu" if use_torch is None else use_torch):
        return model.dynamics_numpy()
    f = model.dynamics_torch()

    def on_device(x: np.ndarray, u: np.ndarray) -> np.ndarray:
        xt = torch.as_tensor(x, dtype=torch.float64, device=device)
        ut = torch.as_tensor(u, dtype=torch.float64, device=device)
        return f(xt, ut).cpu().numpy()

    return on_device


def _step_all(automaton: Automaton, state: np.ndarray, masks: np.ndarray) -> np.ndarray:
    """The automaton's next state for every trajectory, grouped by current state."""
    out = state.copy()
    for s in np.unique(state).tolist():
        sel = state == s
        out[sel] = automaton.step_masks(int(s), masks[sel])
    return out
