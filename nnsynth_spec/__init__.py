"""nnsynth: NN-guided, abstraction-based controller synthesis for stochastic systems.

The public API. Load a model and its specification; every user mistake raises a subclass of
:class:`Diagnostic` that names the file, line and column::

    from nnsynth_spec import load_model, load_spec
    model = load_model("models/robot2d/robot2d.nnm")
    spec = load_spec("models/robot2d/reach-avoid.ltl", model)

Names are imported on first use (PEP 562), so that ``import nnsynth_spec`` — and the command line's
start-up, which an interrupt may hit — does not load torch until something needs it.
"""

from __future__ import annotations

import importlib
from typing import Any

from .version import __version__

_WHERE = {
    "Diagnostic": "diagnostics", "DiagnosticWarning": "diagnostics", "DomainError": "diagnostics",
    "InputFileError": "diagnostics", "ModelError": "diagnostics", "SpecError": "diagnostics",
    "SyntaxDiagnostic": "diagnostics", "ResourceError": "diagnostics", "UsageError": "diagnostics",
    "InternalError": "diagnostics", "exit_code": "diagnostics", "supported": "limits", "Support": "limits",
    "Model": "model", "format_model": "model", "load_model": "model", "model_from_text": "model",
    "StateAxis": "model", "InputAxis": "model", "Noise": "model", "ErrorSource": "model",
    "ProbabilityCutoff": "model", "RadiusCutoff": "model", "Equation": "syntax",
    "Region": "spec", "Spec": "spec", "Threshold": "spec", "format_spec": "spec", "load_spec": "spec",
    "spec_from_text": "spec",
    "holds": "semantics", "Automaton": "automaton", "to_automaton": "automaton",
    "Problem": "engine", "SynthesisResult": "engine", "evaluate_policy": "engine",
    "GuidedResult": "guide", "synthesize": "synthesis", "Outcome": "synthesis", "Certificate": "certificate",
    "certify": "certificate", "Document": "document", "load_certificate": "bundle",
    "LoadedCertificate": "bundle", "Controller": "controller", "Trajectories": "controller",
    "simulate": "controller",
    "Verification": "verify", "verify": "verify", "parse_expression": "syntax", "parse_formula": "syntax",
}

__all__ = [*_WHERE, "__version__"]


def __getattr__(name: str) -> Any:
    module = _WHERE.get(name)
    if module is None:
        raise AttributeError(f"module 'nnsynth_spec' has no attribute {name!r}")
    value = getattr(importlib.import_module(f".{module}", __name__), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(__all__)
