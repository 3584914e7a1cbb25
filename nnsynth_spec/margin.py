"""The paper's Theorem 1 margin ς = λ · H · 𝒜 · L_τ (DESIGN.md, "Certificates", 1).

- λ: the Euclidean cell diameter sqrt(Σ step_i²);
- H: the horizon; 𝒜: the Lebesgue measure of the state box;
- L_τ = L_f · e^{-1/2} / (σ_min (2π)^{n/2} Π σ_i), the Lipschitz constant of the Gaussian kernel;
- L_f ≥ sup ‖∂f/∂x‖₂ over X × U: every entry of the symbolic Jacobian is enclosed by interval
  arithmetic over the whole box, and the spectral norm of the matrix of entrywise bounds bounds the
  spectral norm of every Jacobian in the box (|J| ≤ M entrywise implies ‖J‖₂ ≤ ‖M‖₂).

The verdict of Theorem 1: the closed loop satisfies the spec with probability at least p when
V_avg ≥ p + ς. On the paper's benchmarks ς is far above 1, which :class:`Margin` says plainly, with
the λ (and the cell count) that would make it non-vacuous.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from . import expr as E
from .interval import Interval, enclose
from .model import Model


@dataclass(frozen=True)
class Margin:
    cell_diameter: float  # λ
    horizon: int  # H
    measure: float  # 𝒜
    lipschitz_f: float  # L_f
    lipschitz_declared: bool
    l_tau: float  # L_τ
    value: float  # ς
    estimated: bool = False  # L_τ is the formula's value, not a proven bound (a GP's varying variance)

    def holds(self, v_avg: float, p: float) -> bool:
        """Theorem 1's condition: V_avg ≥ p + ς."""
        return v_avg >= p + self.value

    @property
    def vacuous(self) -> bool:
        return self.value >= 1.0

    def needed_diameter(self, v_avg: float, p: float) -> float:
        """The λ that would make the margin rule hold with this V_avg: (V_avg - p) / (H 𝒜 L_τ)."""
        return max(0.0, (v_avg - p) / (self.horizon * self.measure * self.l_tau))

    def needed_cells(self, v_avg: float, p: float, model: Model) -> float:
        """Cells of a grid refined uniformly (all steps scaled alike) to the needed λ."""
        lam = self.needed_diameter(v_avg, p)
        if lam <= 0:
            return math.inf
        return model.n_cells * (self.cell_diameter / lam) ** len(model.states)


def lipschitz_bound(model: Model) -> float:
    """A sound upper bound of sup ‖∂f/∂x‖₂ over X × U by interval evaluation of the Jacobian."""
    box = {v.name: Interval.of(v.lo, v.hi) for v in (*model.states, *model.inputs)}
    n = len(model.states)
    bound = np.zeros((n, n))
    for i, eq in enumerate(model.dynamics):
        for j, s in enumerate(model.states):
            d = E.derivative(eq.expr, s.name)
            iv = enclose(d, box, model.constant_values)
            bound[i, j] = max(abs(float(iv.lo)), abs(float(iv.hi)))
    if not np.all(np.isfinite(bound)):
        return math.inf
    # the largest singular value, widened against rounding
    return float(np.linalg.norm(bound, 2)) * (1 + 1e-12)


def margin(model: Model, horizon: int, lipschitz_f: float | None = None, gp=None) -> Margin:
    """ς for a model and a horizon; ``lipschitz_f`` declares L_f instead of bounding it. With a GP
    error ``gp`` L_f bounds f + μ_g (μ_g's gradient bound, :meth:`gp.GPError.gradient_bound`, is
    added), and L_τ takes the smallest standard deviations, σ: the formula assumes a fixed covariance,
    which the GP's varying posterior variance is not, so the margin is flagged ``estimated``."""
    steps = np.array(model.state_steps, dtype=np.float64)
    lam = float(np.sqrt(np.sum(steps ** 2)))
    measure = float(np.prod([s.hi - s.lo for s in model.states]))
    declared = lipschitz_f is not None
    lf = float(lipschitz_f) if declared else lipschitz_bound(model)
    if gp is not None and not declared:
        lf += gp.gradient_bound(range(len(model.states)))
    sigma = np.array(model.std, dtype=np.float64)
    n = sigma.size
    l_tau = lf * math.exp(-0.5) / (float(sigma.min()) * (2 * math.pi) ** (n / 2) * float(np.prod(sigma)))
    return Margin(lam, horizon, measure, lf, declared, l_tau, lam * horizon * measure * l_tau, gp is not None)
