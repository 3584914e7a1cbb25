"""Rendering of diagnostics: location, quoted line, caret, hint; collecting several problems; the
taxonomy of failures (bad input, usage, limits, internal) and its one mapping to exit codes."""

from __future__ import annotations

import io

import pytest

from nnsynth_spec import Diagnostic, ModelError, load_model, load_spec, model_from_text, supported
from nnsynth_spec import cli as cli_module
from nnsynth_spec.diagnostics import (
    EXIT_BAD_INPUT,
    EXIT_INTERNAL,
    EXIT_INTERRUPTED,
    InternalError,
    ResourceError,
    Source,
    Span,
    UsageError,
    did_you_mean,
    exit_code,
)
from nnsynth_spec.limits import check_model, check_refine, check_samples

from .conftest import MODELS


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


# ---------------------------------------------------------------------------------------------
# The error taxonomy: four kinds, one mapping to exit codes (docs/cli.md)



def test_each_kind_of_failure_has_its_exit_code():
    src = Source("m.nnm", "model m\n")
    assert exit_code(ModelError("bad", Span(src, 1, 1, 1, 2), code="E220")) == EXIT_BAD_INPUT
    assert exit_code(UsageError("argument --mc: a count is 0 or more")) == EXIT_BAD_INPUT
    assert exit_code(ResourceError("too big", code="E601", needed=2, limit=1, unit="cells", knob="x")) == 2
    assert exit_code(KeyboardInterrupt()) == EXIT_INTERRUPTED == 130
    assert exit_code(RuntimeError("kaboom")) == exit_code(InternalError(RuntimeError("x"))) == EXIT_INTERNAL == 3


def _main(argv):
    out, err = io.StringIO(), io.StringIO()
    return cli_module.main(argv, out=out, err=err), err.getvalue()


def test_a_bad_option_is_a_coded_usage_error_after_the_usage_line():
    code, err = _main([str(MODELS / "robot2d" / "robot2d.nnm"), str(MODELS / "robot2d" / "reach-avoid.ltl"),
                       "--mc=-5"])
    lines = err.splitlines()
    assert code == 2 and lines[0].startswith("usage: nnsynth-check")
    assert "error[E011]: argument --mc: a count is 0 or more" in err and "hint: 'nnsynth-check --help'" in err
    code, err = _main(["verify"])
    assert code == 2 and "error[E011]" in err and "the following arguments are required" in err


def test_internal_errors_interruptions_and_deep_inputs_are_mapped_in_one_place(monkeypatch):
    for raised, want, text in ((RuntimeError("kaboom"), 3, "internal error: RuntimeError: kaboom"),
                               (KeyboardInterrupt(), 130, "interrupted"),
                               (RecursionError(), 2, "error[E106]")):
        def boom(*args, raised=raised, **kwargs):
            raise raised
        monkeypatch.setattr(cli_module, "_dispatch", boom)
        code, err = _main(["parse", str(MODELS / "robot2d" / "robot2d.nnm")])
        assert code == want and text in err and "Traceback" not in err


def _grid_model(cells: int, dims: int = 1):
    states = "".join(f"state x{i} in [0, {cells}] step 1\n" for i in range(dims))
    dynamics = " ".join(f"x{i}' = x{i} + u" for i in range(dims))
    return model_from_text(f"model m\n{states}input u in [0, 1] step 1\ndynamics {{ {dynamics} }}\n"
                           "noise gaussian std 1\n")


def test_every_limit_says_its_estimate_its_cap_and_its_knob():
    found = []
    for check in (lambda: check_model(_grid_model(100_000, dims=2)),
                  lambda: check_samples(10**8),
                  lambda: check_refine(_grid_model(10), 65),
                  lambda: check_refine(_grid_model(1000, dims=2), 64)):
        with pytest.raises(ResourceError) as info:
            check()
        found.append(info.value)
    m = load_model(MODELS / "robot2d" / "robot2d.nnm")
    s = load_spec(MODELS / "robot2d" / "reach-avoid.ltl", m)
    small = supported(m, s, "exhaustive", budget=1 << 20)
    assert not small and small.problem is not None and small.plan is None
    found.append(small.problem)
    for e in found:
        assert e.code.startswith("E60"), e.code
        assert e.needed is not None and e.limit is not None and e.needed > e.limit, e.code
        assert e.unit and e.knob, e.code
    assert found[-1].code == "E605" and found[-1].knob == "--max-memory" and found[-1].unit == "bytes"


def test_supported_says_yes_with_the_plan_for_a_shipped_benchmark():
    m = load_model(MODELS / "robot2d" / "robot2d.nnm")
    s = load_spec(MODELS / "robot2d" / "reach-avoid.ltl", m)
    ok = supported(m, s, "guided", budget=8 << 30)
    assert ok and ok.problem is None and ok.plan is not None and 0 < ok.plan.peak <= 8 << 30


# ---------------------------------------------------------------------------------------------
# terminal safety: what a user's file holds is shown, never acted on (docs/language.md, "Diagnostics")


def _raw_controls(text: str) -> list[str]:
    """The characters of ``text`` a terminal would act on: C0 but the line break, DEL, C1."""
    return [c for c in text if ord(c) < 0x20 and c != "\n" or 0x7F <= ord(c) <= 0x9F]


def _parse(path, *extra) -> str:
    err = io.StringIO()
    assert cli_module.main(["parse", str(path), *map(str, extra)], out=io.StringIO(), err=err) == 2, err.getvalue()
    return err.getvalue()


ESC_MODEL = ("model plant # \x1b]0;owned\x07 a title, and a bell\n"
             "state x1 in [-10, 10] step 1\n"
             "input u1 in [-1, 1] step 0.5\n"
             "dynamics {\n"
             "  x1' = x1 +\r \x1bu1\n"  # a CR (white space to the parser), then ESC: no token starts with it
             "}\n"
             "noise gaussian std 0.5\n")


def test_control_characters_of_a_bad_token_are_escaped_and_the_caret_stays_under_them(tmp_path):
    path = tmp_path / "m\x1b[2J.nnm"  # a path that would clear the screen
    path.write_bytes(ESC_MODEL.encode())
    err = _parse(path)
    assert _raw_controls(err) == [], repr(err)
    head, quoted, caret = err.split("\n")[:3]
    assert head.startswith(f"{tmp_path}/m\\x1b[2J.nnm:5:15: error[E100]: unexpected character '\\x1b'"), head
    assert quoted == "    5 |   x1' = x1 +\\x0d \\x1bu1"
    start = quoted.index("\\x1bu1")  # the ESC's escape, 4 wide, after the CR's, also 4 wide
    assert caret == " " * 6 + "|" + " " * (start - 7) + "^^^^"


def test_control_characters_in_a_comment_are_escaped_in_the_quote(tmp_path):
    m = tmp_path / "m.nnm"
    m.write_bytes(ESC_MODEL.replace("\r \x1bu1", " u1").encode())
    s = tmp_path / "s.ltl"
    s.write_bytes("region goal = x1 in [2, 3] & x9 in [1, 3] # \x1b[31m\x7f\x85\x9b\u202e\r\nrequire F[0,3] goal\n"
                  "probability >= 0.5\n".encode())
    err = _parse(s, "--model", m)
    assert _raw_controls(err) == [] and "\u202e" not in err, repr(err)
    lines = err.split("\n")
    assert lines[0].startswith(f"{s}:1:30: error["), lines[0]
    assert lines[1] == "    1 | region goal = x1 in [2, 3] & x9 in [1, 3] # \\x1b[31m\\x7f\\x85\\x9b\\u202e"
    assert lines[2].index("^") == lines[1].index("x9") and lines[2].endswith("^^")


def test_escapes_count_in_the_caret_and_tabs_stay_tabs():
    src = Source("m.nnm", "\t\x1b\x00x' = y\n")
    d = ModelError("bad", Span(src, 1, 9, 1, 10), code="E220")
    quoted, caret = d.render().splitlines()[1:3]
    assert quoted == "    1 | \t\\x1b\\x00x' = y"
    assert caret == "      | \t" + " " * 13 + "^"
    assert quoted[len("    1 | ") + caret.index("^") - len("      | ")] == "y"


def test_messages_hints_and_internal_errors_escape_what_they_echo():
    d = UsageError("unrecognized arguments: \x1b[2J\u2028x", hint="not \x9b here")
    assert d.render() == "error[E011]: unrecognized arguments: \\x1b[2J\\u2028x\n  hint: not \\x9b here"
    assert _raw_controls(InternalError(OSError("cannot open a\rb")).render()) == []


def test_diagnostics_survive_pickling():
    """A Ray worker's warning or refusal reaches the driver pickled (its keyword-only code broke
    Exception's pickling: exit 3 for a model with a warning under --workers)."""
    import pickle

    from nnsynth_spec.diagnostics import DiagnosticWarning, ResourceError, Source, Span

    source = Source("m.nnm", "model m\nstate x in [0, 1] step 0.5\n")
    for d in (Diagnostic("bad", Span(source, 2, 1, 2, 6), code="E101", hint="fix it"),
              DiagnosticWarning("odd", None, code="W303"),
              ResourceError("too big", None, code="E605", needed=2.0, limit=1.0, unit="bytes", knob="--max-memory")):
        back = pickle.loads(pickle.dumps(d))
        assert type(back) is type(d) and back.render() == d.render() and back.code == d.code
        assert str(back) == str(d) and getattr(back, "needed", None) == getattr(d, "needed", None)
