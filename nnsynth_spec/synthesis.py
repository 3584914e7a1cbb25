"""The one entry point for synthesis: the guided loop (the default) or the engine's DPs; and the
typed :class:`Outcome` of a finished synthesis, which the certificate is derived from."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from .document import RefinementLevel
from .engine import SynthesisResult
from .engine import synthesize as solve
from .guide import GuidedResult, guided_synthesis
from .model import Model
from .product_abstraction import ProductAbstraction
from .spec import Spec

MODES = ("auto", "guided", "exhaustive", "local")
GUIDED_OPTIONS = ("local_actions", "iterations", "epochs", "hidden", "batch_size", "learning_rate", "seed",
                  "expert", "lift_epochs", "stopping_rule", "lipschitz_f", "baseline", "update", "rl_steps",
                  "rl_samples")  # cluster and cost go to both


def synthesize(model: Model, spec: Spec, mode: str = "guided", **options: Any) -> SynthesisResult | GuidedResult:
    """``mode="guided"``: the NNSynth loop (options: local_actions, iterations, epochs, hidden,
    batch_size, learning_rate, seed, expert, lift_epochs, stopping_rule, device, max_memory,
    progress), returning a :class:`~nnsynth_spec.guide.GuidedResult`. ``"exhaustive"`` and
    ``"local"`` (with ``candidates``) run the engine's DP directly and return a
    :class:`~nnsynth_spec.engine.SynthesisResult`. ``"auto"`` runs the one
    :func:`~nnsynth_spec.choice.choose` estimates cheaper (``exhaustive_fits=False``: the exhaustive
    DP does not fit the memory budget) and records the choice on the result (``choice``)."""
    from .constrained import Constrained

    if isinstance(options.get("cost"), Constrained):  # the Lagrangian sweep (docs/objectives.md, "Cost")
        return _constrained(model, spec, mode, options)
    if mode == "auto":
        from .bellman import Problem
        from .choice import choose
        from .limits import supported

        fits = options.pop("exhaustive_fits", None)
        if fits is None:  # the exhaustive DP within the budget the run has (as the command line plans it)
            fits = supported(model, spec, "exhaustive", budget=options.get("max_memory")).ok
        problem = options.get("problem") or Problem(model, spec, options.get("device", "cpu"))
        options["problem"] = problem
        choice = choose(problem, guided_settings(model, options), fits)
        if choice.chosen == "exhaustive":
            result: SynthesisResult | GuidedResult = solve(
                model, spec, "exhaustive", **{k: v for k, v in options.items() if k not in GUIDED_OPTIONS})
        else:
            result = guided_synthesis(model, spec, **options)
        result.choice = choice
        return result
    if mode == "guided":
        return guided_synthesis(model, spec, **options)
    if mode in ("exhaustive", "local"):
        return solve(model, spec, mode, **options)
    raise ValueError(f"synthesize: mode must be one of {', '.join(MODES)}, not {mode!r}")


def _constrained(model: Model, spec: Spec, mode: str, options: dict[str, Any]) -> SynthesisResult | GuidedResult:
    """The constrained form: a sweep of ``mode`` syntheses over the weight; the kept one carries it."""
    from .bellman import Problem
    from .constrained import sweep

    request = options.pop("cost")
    if options.get("problem") is None:  # every probe on one problem: its kernels computed once
        options["problem"] = Problem(model, spec, options.get("device", "cpu"))
    fits = options.pop("exhaustive_fits", None)

    def run(rule: Any) -> SynthesisResult | GuidedResult:
        extra = {} if fits is None else {"exhaustive_fits": fits}
        return synthesize(model, spec, mode, **options, **extra, cost=rule)

    found = sweep(run, spec.threshold.p, request.tolerance, everywhere=spec.threshold.everywhere, best=best_of)
    best_of(found.result).cost_sweep = found
    result: SynthesisResult | GuidedResult = found.result
    return result


def guided_settings(model: Model, options: dict[str, Any]) -> dict[str, Any]:
    """The guided loop's settings as it would run them: the options given, else the model's guide
    block, else the defaults; with the expert file's row count (None without one)."""
    out = {key: options.get(key) if options.get(key) is not None else model.guide_setting(key)
           for key in ("local_actions", "iterations", "epochs", "hidden", "batch_size", "lift_epochs", "expert")}
    expert = out.pop("expert")
    rows = None
    if expert is not None:
        try:
            with open(expert, "rb") as fh:
                rows = max(0, sum(1 for _ in fh) - 1)  # the header line
        except OSError:
            rows = None  # the loop itself reports the file
    out["expert_rows"] = rows
    return out


def best_of(result: SynthesisResult | GuidedResult) -> SynthesisResult:
    """The synthesis result itself, or a guided loop's best round."""
    return result.result if isinstance(result, GuidedResult) else result


@dataclass(frozen=True)
class IntervalBound:
    """The sound bound of a controller, already computed: V_lo and the plain Σ P_lo·V per cell."""

    v_lo: np.ndarray
    plain: np.ndarray
    seconds: float


@dataclass(frozen=True)
class Outcome:
    """A finished synthesis, as :func:`~nnsynth_spec.certificate.certify` takes it: the result on the
    grid it ran on (``model`` and ``spec``: the model file's refined ``refine`` times), the abstraction
    and the bound where the run already built them, and the grids a refinement tried (none: the
    certificate records this one grid).

    For a synthesis run by hand, ``Outcome(model, spec, synthesize(model, spec))``."""

    model: Model
    spec: Spec
    result: SynthesisResult | GuidedResult
    refine: int = 1
    abstraction: ProductAbstraction | None = None
    bound: IntervalBound | None = None
    tried: tuple[RefinementLevel, ...] = ()
    stopped_by: str = "--refine"

    @property
    def best(self) -> SynthesisResult:
        return best_of(self.result)
