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

MODES = ("guided", "exhaustive", "local")


def synthesize(model: Model, spec: Spec, mode: str = "guided", **options: Any) -> SynthesisResult | GuidedResult:
    """``mode="guided"``: the NNSynth loop (options: local_actions, iterations, epochs, hidden,
    batch_size, learning_rate, seed, expert, lift_epochs, stopping_rule, device, max_memory,
    progress), returning a :class:`~nnsynth_spec.guide.GuidedResult`. ``"exhaustive"`` and
    ``"local"`` (with ``candidates``) run the engine's DP directly and return a
    :class:`~nnsynth_spec.engine.SynthesisResult`."""
    if mode == "guided":
        return guided_synthesis(model, spec, **options)
    if mode in ("exhaustive", "local"):
        return solve(model, spec, mode, **options)
    raise ValueError(f"synthesize: mode must be one of {', '.join(MODES)}, not {mode!r}")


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
