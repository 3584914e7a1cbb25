"""Rendering of diagnostics: location, quoted line, caret, hint; collecting several problems."""

from __future__ import annotations

import pytest

from nnsynth_spec import Diagnostic, ModelError, model_from_text
from nnsynth_spec.diagnostics import Source, Span, did_you_mean


def test_render_has_location_source_caret_and_hint():
    src = Source("m.nnm", "model m\nstate x in [0, 1] step 0.3\n")
    d = ModelError("step 0.3 does not divide [0, 1]", Span(src, 2, 24, 2, 27), hint="step 0.25 would fit",
                   code="E205")
    assert d.render().splitlines() == [
        "m.nnm:2:24: error[E205]: step 0.3 does not divide [0, 1]",
        "    2 | state x in [0, 1] step 0.3",
        "      |                        ^^^",
        "  hint: step 0.25 would fit",
    ]


def test_caret_follows_tabs():
    src = Source("m.nnm", "\tx' = y\n")
    line = ModelError("bad", Span(src, 1, 7, 1, 8), code="E220").render().splitlines()[2]
    assert line.endswith("| \t     ^")


def test_all_problems_of_a_file_are_reported_in_order():
    with pytest.raises(ModelError) as info:
        model_from_text("model m\nstate x in [0, 1] step 0.3\ninput u in [1, 0] step 0.5\n"
                        "dynamics { x' = x + v }\nnoise gaussian std -1\n", path="m.nnm")
    d = info.value
    codes = [d.code] + [a.code for a in d.also]
    assert codes == ["E205", "E203", "E220", "E231"]
    assert d.render().count("error[") == 4


def test_did_you_mean():
    assert did_you_mean("gian", ["gain", "x"]) == "did you mean 'gain'?"
    assert did_you_mean("zzz", ["gain"], otherwise="names: gain") == "names: gain"


def test_diagnostic_without_span():
    assert Diagnostic("no such file: a.nnm", hint="check the path", code="E001").render() == \
        "error[E001]: no such file: a.nnm\n  hint: check the path"
