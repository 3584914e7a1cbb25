"""The sections a certificate derives, shared by the run (:func:`nnsynth_spec.certificate.certify`)
and the checker (:func:`nnsynth_spec.verify.verify`) so that both state a verdict in the same words:
Theorem 1's margin, the sound interval bound, the Monte Carlo run, the system, the overall verdict.
Nothing here belongs to the synthesis (docs/certificate.md: the checker shares no synthesis code).
"""

from __future__ import annotations

import math
from typing import Any, Literal

import numpy as np

from . import expr as E
from .document import (
    CostProbe,
    CostSection,
    Document,
    IntervalSection,
    MarginSection,
    ModelError,
    MonteCarloSection,
    System,
    from_json,
)
from .margin import Margin
from .model import Model
from .montecarlo import CONFIDENCE as MC_CONFIDENCE
from .spec import Spec


def _number(x: float) -> float | None:
    """A float as JSON can hold it: null when it overflowed (a box too large for λ or 𝒜 to be one)."""
    return float(x) if math.isfinite(x) else None


def margin_section(mg: Margin, v: float, p: float, model: Model, everywhere: bool, seconds: float) -> MarginSection:
    """The margin as the certificate states it: every number of ς, where L_f came from, the verdict
    (which only a sound ς can carry, :attr:`Margin.sound`) and a reason in words."""
    holds = mg.holds(v, p)
    which: Literal["V_avg", "V_min"] = "V_min" if everywhere else "V_avg"
    lam = mg.needed_diameter(v, p)
    cells = mg.needed_cells(v, p, model)
    if mg.declared and mg.lipschitz_derived is not None:
        source = "declared" if not mg.refuted else "derived (the declared value is below the sound bound)"
    else:
        source = "declared" if mg.declared else "derived"
    if mg.value is None:
        reason = f"unavailable: {mg.unavailable}" + (
            "; declare one with --lipschitz to see ς" if mg.lipschitz_f is None else "")
    elif holds:
        reason = f"{which} {v:.6f} >= p + ς = {p:g} + {mg.value:.4g}"
    elif not mg.sound:
        why = (f"it rests on a declared L_f that nnsynth cannot check ({mg.unavailable})" if mg.unavailable
               else "L_τ is estimated, not a proven bound, for a GP model error")  # unavailable: no sound L_f
        reason = f"ς = {mg.value:.4g} for information only: {why}"
    elif v <= p:
        reason = f"{which} {v:.6f} does not exceed p = {p:g}: no margin can hold"
    else:
        reason = (f"{which} {v:.6f} < p + ς = {p:g} + {mg.value:.4g}" + (" (ς >= 1: vacuous)" if mg.vacuous else "")
                  + (f"; it would need λ <= {lam:.3g}, about {cells:.3g} cells" if lam is not None else ""))
    if mg.refuted:
        reason += (f"; the declared L_f = {mg.lipschitz_declared:.6g} is below the sound bound "
                   f"{mg.lipschitz_derived:.6g}, which ς uses instead")
    return MarginSection(
        cell_diameter=_number(mg.cell_diameter), horizon=mg.horizon, measure=_number(mg.measure),
        lipschitz_f=mg.lipschitz_f, lipschitz_source=source, lipschitz_declared=mg.lipschitz_declared,
        lipschitz_derived=mg.lipschitz_derived, lipschitz_unavailable=mg.unavailable, sound=mg.sound,
        l_tau=mg.l_tau, value=mg.value, vacuous=mg.vacuous, estimated=mg.estimated, compared=which,
        needed_lambda=lam, needed_cells=math.ceil(cells) if cells < 2**63 else None,  # (a certificate's ints: 64 bits)
        holds=bool(holds), reason=reason, seconds=seconds)


def monte_carlo_section(mc: Any, samples: int, seed: int, p: float) -> MonteCarloSection:
    """The Monte Carlo run as the certificate states it; with ``samples`` 0 (``--mc 0``) a section
    that says no run was made, so that a removed section cannot pass for one that was never there."""
    if mc is None:
        return MonteCarloSection(samples=0, successes=None, seed=seed, confidence=MC_CONFIDENCE, ci_low=None,
                                 ci_high=None, v_lo_sample_mean=None, consistent=None, supports_threshold=None,
                                 seconds=0.0)
    return MonteCarloSection(samples=mc.samples, successes=mc.successes, seed=mc.seed, confidence=mc.confidence,
                             ci_low=mc.ci_low, ci_high=mc.ci_high, v_lo_sample_mean=mc.v_lo_sample_mean,
                             consistent=True, supports_threshold=bool(mc.ci_low >= p), seconds=mc.seconds)


def interval_section(v_lo: np.ndarray, plain: np.ndarray, init_mask: np.ndarray, p: float, everywhere: bool,
                     refine: int, seconds: float, gp: bool = False) -> IntervalSection:
    avg, low = float(v_lo[init_mask].mean()), float(v_lo[init_mask].min())
    measured, which = (low, "V_lo min") if everywhere else (avg, "V_lo avg")
    holds = measured >= p
    reason = f"{which} {measured:.6f} {'>=' if holds else '<'} p = {p:g}" + (
        f" (on the grid refined {refine} ways per dimension)" if refine > 1 else "")
    return IntervalSection(refine=refine, v_lo_avg=avg, v_lo_min=low, plain_avg=float(plain[init_mask].mean()),
                           compared="V_lo min" if everywhere else "V_lo avg",
                           relative_to="the GP posterior model" if gp else "the model", holds=bool(holds),
                           reason=reason, seconds=seconds)


def overall(margin_s: MarginSection, interval_s: IntervalSection) -> tuple[bool, str]:
    if interval_s.holds:
        return True, "the sound interval bound: " + interval_s.reason
    if margin_s.holds:
        return True, "Theorem 1's margin: " + margin_s.reason
    return False, f"neither holds: interval bound {interval_s.reason}; margin {margin_s.reason}"


def system_section(model: Model, spec: Spec, layers: Any, init_mask: np.ndarray) -> System:
    """The synthesis grid and the product as the model and the spec dictate them."""
    return System(model=model.name, states=tuple(model.state_names), inputs=tuple(model.input_names),
                  cell_counts=tuple(int(c) for c in model.cell_counts),
                  state_steps=tuple(float(s) for s in model.state_steps), cells=int(model.n_cells),
                  input_counts=tuple(int(c) for c in model.input_counts), actions=int(model.n_inputs),
                  horizon=spec.horizon, live_states_per_layer=tuple(len(layer) for layer in layers),
                  init_cells=int(np.asarray(init_mask).sum()))


def model_error_section(gp: Any) -> ModelError | None:
    return None if gp is None else from_json(gp.summary(), ModelError)


def monte_carlo_alarms(doc: Document) -> list[tuple[str, str]]:
    """What the Monte Carlo run of the continuous closed loop says against the numbers of the
    abstraction, as (kind, message): ``unsound`` when its interval lies below V_lo over the sampled
    cells (the sound bound is wrong: a bug, which nnsynth refuses to certify), ``overclaims`` when it
    lies below V_avg (the abstraction's value does not describe the continuous system: trust V_lo)."""
    mc = doc.monte_carlo
    out: list[tuple[str, str]] = []
    if not mc.samples or mc.ci_high is None:
        return out
    ci = f"[{mc.ci_low:.4f}, {mc.ci_high:.4f}]"
    if mc.v_lo_sample_mean is not None and mc.ci_high < mc.v_lo_sample_mean:
        out.append(("unsound", f"the Monte Carlo interval {ci} lies below the sound bound's V_lo "
                               f"{mc.v_lo_sample_mean:.4f} over the same initial cells: a soundness alarm"))
    if mc.ci_high < doc.v_avg:
        out.append(("overclaims", f"the Monte Carlo interval {ci} of the continuous closed loop lies below the "
                                  f"abstraction's V_avg {doc.v_avg:.4f}: the abstraction overclaims for the "
                                  f"continuous system; V_lo ({doc.interval.v_lo_avg:.4f} avg) is what holds "
                                  "(docs/objectives.md)"))
    return out


def cost_section(model: Model, method: str, tolerance: float | None, weight: float | None,
                 probes: tuple[CostProbe, ...], j_avg: float, j_bounds: tuple[float, float], mc: Any,
                 seconds: float) -> CostSection:
    """The expected cost J as the certificate states it (``mc``: the Monte Carlo run, or None)."""
    assert model.cost is not None, "cost_section: the model declares no cost"
    est = None if mc is None else mc.cost
    return CostSection(
        expression=E.to_source(model.cost), method=method, tolerance=tolerance, weight=weight,  # type: ignore[arg-type]
        probes=probes, j_avg=j_avg, j_lo_avg=j_bounds[0], j_hi_avg=j_bounds[1],
        mc_mean=None if est is None else est.mean, mc_ci_low=None if est is None else est.ci_low,
        mc_ci_high=None if est is None else est.ci_high,
        mc_j_lo_sample_mean=None if est is None else est.j_lo_sample_mean,
        mc_j_hi_sample_mean=None if est is None else est.j_hi_sample_mean,
        consistent=None if est is None else True, seconds=seconds)
