"""The paper's Theorem 1 margin ς = λ · H · 𝒜 · L_τ (docs/certificate.md, derivation 1).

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

from .diagnostics import DomainError
from .functions import derivative
from .interval import Interval, enclose
from .model import Model


@dataclass(frozen=True)
class LipschitzBound:
    """L_f ≥ sup ‖∂f/∂x‖₂ over X × U, or why no sound bound could be derived (``value`` None)."""

    value: float | None
    unavailable: str | None = None


@dataclass(frozen=True)
class Margin:
    """Theorem 1's margin. ``value`` (ς) is None when no L_f is known at all.

    L_f is derived (``lipschitz_derived``, a sound bound) or declared by the user. A declared L_f is
    a claim: it is used for ς only when it is at least the derived bound (a larger Lipschitz constant
    is still one); a smaller one is refuted and the derived bound is used instead; when no bound can
    be derived the declared value gives ς for information, but no verdict rests on it (``sound``
    False). A GP model's L_τ is the formula's value, not a proven bound (``estimated``), and no verdict
    rests on it either."""

    cell_diameter: float  # λ
    horizon: int  # H
    measure: float  # 𝒜
    lipschitz_f: float | None  # the L_f that ς uses
    lipschitz_declared: float | None  # the user's claim, if any
    lipschitz_derived: float | None  # the sound bound, if derivable
    unavailable: str | None  # why no sound L_f could be derived
    l_tau: float | None  # L_τ
    value: float | None  # ς
    estimated: bool = False  # L_τ is the formula's value, not a proven bound (a GP's varying variance)

    @property
    def declared(self) -> bool:
        return self.lipschitz_declared is not None

    @property
    def refuted(self) -> bool:
        """A declared L_f below the sound bound: the claim is false."""
        return (self.lipschitz_declared is not None and self.lipschitz_derived is not None
                and self.lipschitz_declared < self.lipschitz_derived)

    @property
    def sound(self) -> bool:
        """ς rests on a derived L_f (the declared one, when used, is at least it) and a proven L_τ."""
        return (self.value is not None and self.lipschitz_derived is not None and not self.estimated
                and self.unavailable is None)

    def holds(self, v_avg: float, p: float) -> bool:
        """Theorem 1's condition V_avg ≥ p + ς, with a sound ς only."""
        return self.sound and v_avg >= p + float(self.value)  # type: ignore[arg-type]

    @property
    def vacuous(self) -> bool:
        return self.value is not None and self.value >= 1.0

    def needed_diameter(self, v_avg: float, p: float) -> float | None:
        """The λ that would make the margin rule hold with this V_avg: (V_avg - p) / (H 𝒜 L_τ); None
        when no λ can (V_avg does not exceed p, or L_τ is unknown), or when the quotient overflows (a
        subnormal H 𝒜 L_τ: no finite λ is needed)."""
        if self.l_tau is None or not v_avg > p:
            return None
        scale = self.horizon * self.measure * self.l_tau
        if scale <= 0 or not math.isfinite(scale):
            return 0.0 if scale > 0 else None
        with np.errstate(over="ignore"):
            lam = max(0.0, (v_avg - p) / scale)
        return lam if math.isfinite(lam) else None

    def needed_cells(self, v_avg: float, p: float, model: Model) -> float:
        """Cells of a grid refined uniformly (all steps scaled alike) to the needed λ."""
        lam = self.needed_diameter(v_avg, p)
        if lam is None or lam <= 0:
            return math.inf
        with np.errstate(over="ignore"):
            cells = model.n_cells * (self.cell_diameter / lam) ** len(model.states)
        return float(cells) if math.isfinite(cells) else math.inf


def lipschitz_bound(model: Model) -> LipschitzBound:
    """A sound upper bound of sup ‖∂f/∂x‖₂ over X × U by interval evaluation of the Jacobian, or
    the reason none can be derived (a derivative that may divide by 0 or leave its domain, one too
    deep to evaluate, or unbounded)."""
    box = {v.name: Interval.of(v.lo, v.hi) for v in model.axes}
    n = len(model.states)
    bound = np.zeros((n, n))
    for i, eq in enumerate(model.dynamics):
        for j, s in enumerate(model.states):
            where = f"∂({eq.target}')/∂{s.name}"
            try:
                d = derivative(eq.expr, s.name)
                iv = enclose(d, box, model.constant_values)
            except DomainError as exc:
                return LipschitzBound(None, f"{where} cannot be bounded over X × U: {exc.message}")
            except RecursionError:
                return LipschitzBound(None, f"{where} is nested too deeply to be bounded")
            bound[i, j] = max(abs(float(iv.lo)), abs(float(iv.hi)))
    if not np.all(np.isfinite(bound)):
        i, j = np.argwhere(~np.isfinite(bound))[0]
        return LipschitzBound(None, f"∂({model.dynamics[i].target}')/∂{model.states[j].name} is unbounded "
                                    "over X × U")
    # the largest singular value, widened against rounding
    return LipschitzBound(float(np.linalg.norm(bound, 2)) * (1 + 1e-12))


def margin(model: Model, horizon: int, lipschitz_f: float | None = None, gp=None) -> Margin:
    """ς for a model and a horizon; ``lipschitz_f`` declares L_f (see :class:`Margin` for what a
    declaration can and cannot do). With a GP error ``gp`` L_f bounds f + μ_g (μ_g's gradient bound,
    :meth:`gp.GPError.gradient_bound`, is added), and L_τ takes the smallest standard deviations, σ:
    the formula assumes a fixed covariance, which the GP's varying posterior variance is not, so the
    margin is flagged ``estimated``."""
    if lipschitz_f is not None and not (math.isfinite(lipschitz_f) and lipschitz_f > 0):
        raise ValueError(f"a declared L_f is a finite number > 0, not {lipschitz_f!r}")
    steps = np.array(model.state_steps, dtype=np.float64)
    lam = float(np.sqrt(np.sum(steps ** 2)))
    measure = float(np.prod([s.hi - s.lo for s in model.states]))
    derived = lipschitz_bound(model)
    lf_derived = derived.value
    if lf_derived is not None and gp is not None:
        lf_derived += gp.gradient_bound(range(len(model.states)))
    if lipschitz_f is None:
        used = lf_derived
    elif lf_derived is None:
        used = float(lipschitz_f)
    else:
        used = max(float(lipschitz_f), lf_derived)
    l_tau = value = None
    unavailable = None if derived.unavailable is None else f"no sound L_f: {derived.unavailable}"
    if used is not None:
        sigma = np.array(model.std, dtype=np.float64)
        n = sigma.size
        with np.errstate(all="ignore"):
            scale = np.float64(sigma.min()) * np.float64(2 * math.pi) ** (n / 2) * np.prod(sigma)
            l_tau = float(np.float64(used) * math.exp(-0.5) / scale) if scale > 0 else math.inf
            value = float(np.float64(lam) * horizon * np.float64(measure) * l_tau)
        if not (math.isfinite(l_tau) and math.isfinite(value) and math.isfinite(lam) and math.isfinite(measure)):
            # tiny noise or a huge box: ς is beyond floating point, far above 1 (vacuous)
            l_tau = value = None
            unavailable = "ς = λ·H·𝒜·L_τ overflows a float (far above 1: the margin is vacuous)"
    return Margin(lam, horizon, measure, used,
                  None if lipschitz_f is None else float(lipschitz_f), lf_derived, unavailable, l_tau, value,
                  gp is not None)
