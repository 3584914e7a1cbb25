"""The one entry point for synthesis: the guided loop (the default) or the engine's DPs."""

from __future__ import annotations

from typing import Any

from .engine import SynthesisResult
from .engine import synthesize as solve
from .guide import GuidedResult, guided_synthesis
from .model import Model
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
