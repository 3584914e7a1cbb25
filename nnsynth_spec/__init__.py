"""nnsynth: NN-guided, abstraction-based controller synthesis for stochastic systems.

The public API. Load a model and its specification; every user mistake raises a subclass of
:class:`Diagnostic` that names the file, line and column::

    from nnsynth_spec import load_model, load_spec
    model = load_model("models/robot2d/robot2d.nnm")
    spec = load_spec("models/robot2d/reach-avoid.ltl", model)
"""

from .diagnostics import (
    Diagnostic, DiagnosticWarning, DomainError, InputFileError, ModelError, SpecError, SyntaxDiagnostic,
)
from .model import Model, format_model, load_model, model_from_text
from .spec import Region, Spec, Threshold, format_spec, load_spec, spec_from_text
from .semantics import holds
from .automaton import Automaton, to_automaton
from .engine import Problem, SynthesisResult, evaluate_policy
from .guide import GuidedResult
from .synthesis import synthesize
from .certificate import Certificate, certify
from .verify import Verification, verify
from .syntax import parse_expression, parse_formula

from .version import __version__

__all__ = [
    "Diagnostic", "DiagnosticWarning", "DomainError", "InputFileError", "ModelError", "SpecError",
    "SyntaxDiagnostic", "Model", "Spec", "Region", "Threshold", "load_model", "load_spec",
    "model_from_text", "spec_from_text", "format_model", "format_spec", "parse_expression",
    "parse_formula", "holds", "to_automaton", "Automaton", "synthesize", "evaluate_policy", "Problem",
    "SynthesisResult", "GuidedResult", "certify", "Certificate", "verify", "Verification", "__version__",
]
