"""Regression tests for the parser-side defects a fuzzing campaign found: every one must end in exit 2
with a coded, located diagnostic that quotes the right line, quickly — never exit 3 ("internal error").

Out-of-range numbers (E105, E107), nesting (E106) and file size (E008), line counting (only "\\n" ends a
line), ASCII digits, and the crashes of region folding, CSV fields, GP data and subnormal steps.
"""

from __future__ import annotations

import io
import re
import tracemalloc
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from nnsynth_spec import Diagnostic, load_model, model_from_text, spec_from_text
from nnsynth_spec.cli import main
from nnsynth_spec.datafile import read_columns
from nnsynth_spec.diagnostics import MAX_FILE_BYTES, MAX_REPORTED, InputFileError, Source, printable, split_lines
from nnsynth_spec.syntax import MAX_COUNT, MAX_NESTING

from .counting import calls

MODEL = """model plant
state x1 in [-10, 10] step 1
state x2 in [-10, 10] step 1
input u1 in [-1, 1] step 0.5
dynamics {
  x1' = x1 + u1
  x2' = x2 - u1
}
noise gaussian std 0.5
"""
SPEC = """region goal = x1 in [5, 7] & x2 in [5, 7]
require F[0,5] goal
probability >= 0.5
"""
LOCATION = re.compile(r"^(.*):(\d+):(\d+): error\[(E\d{3})\]: ")


def _run(args: list[str]) -> tuple[int, str, int]:
    """Exit code, standard error and the work done (function calls made, :mod:`tests.counting`)."""
    out, err = io.StringIO(), io.StringIO()
    rc, work = calls(main, args, out=out, err=err)
    return rc, err.getvalue(), work


def _write(path: Path, text: str) -> Path:
    path.write_bytes(text.encode("utf-8"))
    return path


def _expect(tmp_path: Path, code: str, line: int, col: int, *, model: str = MODEL, spec: str | None = None,
            most_calls: int = 1_000_000) -> str:
    """Parse the model (or the spec against the model) with the CLI: exit 2, ``code`` at line:col,
    the quoted line is that line of the file split at "\\n" with its control characters escaped (tabs
    kept: docs/language.md, "Diagnostics"), and the caret stands under col in it; the run
    made fewer than ``most_calls`` function calls (no runaway work before the refusal)."""
    m = _write(tmp_path / "m.nnm", model)
    target, args = m, ["parse", str(m)]
    if spec is not None:
        target = _write(tmp_path / "s.ltl", spec)
        args = ["parse", str(target), "--model", str(m)]
    rc, err, work = _run(args)
    assert rc == 2, err
    assert "Traceback" not in err and "internal error" not in err
    assert work < most_calls, f"{work:,} calls"
    lines = err.split("\n")  # "\n" only: a quoted line may hold \x1c or \x85 (escaped, but split to be sure)
    assert lines[0].startswith(f"{target}:{line}:{col}: error[{code}]: "), err
    raw = split_lines(target.read_text(encoding="utf-8-sig"))[line - 1]
    assert lines[1] == f"{line:>5} | {printable(raw, keep=chr(9))}", err
    gutter = lines[2].index("| ") + 2
    assert lines[2].index("^") - gutter == len(printable(raw[:col - 1], keep=chr(9))), err
    return err


# ---------------------------------------------------------------------------------------------
# 1. numbers out of range (E105) and whole numbers over their cap (E107)

NONFINITE_MODEL = [
    ("state x1 in [-10, 10] step 1", "state x1 in [-1e400, 10] step 1", 2, 15),
    ("state x1 in [-10, 10] step 1", "state x1 in [-10, 10] step 1e400", 2, 28),
    ("noise gaussian std 0.5", "noise gaussian std 1e400", 9, 20),
    ("noise gaussian std 0.5", "noise gaussian std 0.5\ncutoff radius 1e999", 10, 15),
    ("noise gaussian std 0.5", "noise gaussian std 0.5\ncutoff probability 2e308", 10, 20),
    ("x1' = x1 + u1", "x1' = x1 + 1e400 * u1", 6, 14),
    ("model plant", "model plant\nconst c = 1e400", 2, 11),
    ("noise gaussian std 0.5", "noise gaussian std 0.5\nguide {\n  learning_rate 1e400\n}", 11, 17),
    ("noise gaussian std 0.5", "noise gaussian std 0.5\nguide {\n  epochs 1e400\n}", 11, 10),
]


@pytest.mark.parametrize("old,new,line,col", NONFINITE_MODEL, ids=[n for _, n, _, _ in NONFINITE_MODEL])
def test_a_literal_that_is_not_a_finite_float_is_e105(tmp_path, old, new, line, col):
    err = _expect(tmp_path, "E105", line, col, model=MODEL.replace(old, new))
    assert "out of range" in err and "1.8e308" in err


NONFINITE_SPEC = [
    ("x1 in [5, 7]", "x1 in [5, 1e400]", 1, 25),
    ("require F[0,5] goal", "require F[0,1e400] goal", 2, 13),
    ("require F[0,5] goal", "require X[1e400] goal", 2, 11),
    ("probability >= 0.5", "probability >= 1e400", 3, 16),
    ("require F[0,5] goal", "require F[0,5] goal\nhorizon 1e400", 3, 9),
    ("region goal = x1 in [5, 7] & x2 in [5, 7]", "region goal = x1 + 1e309 <= 3", 1, 20),
]


@pytest.mark.parametrize("old,new,line,col", NONFINITE_SPEC, ids=[n for _, n, _, _ in NONFINITE_SPEC])
def test_a_spec_literal_that_is_not_a_finite_float_is_e105(tmp_path, old, new, line, col):
    _expect(tmp_path, "E105", line, col, spec=SPEC.replace(old, new))


def test_a_range_whose_width_overflows_is_e105(tmp_path):
    _expect(tmp_path, "E105", 2, 13,
            model=MODEL.replace("state x1 in [-10, 10] step 1", "state x1 in [-1e308, 1e308] cells 4"))


CAPPED_SPEC = [
    ("require F[0,5] goal", "require X[1000000000000000000000000000000] goal", 2, 11),
    ("require F[0,5] goal", "require F[0,1e12] goal", 2, 13),
    ("require F[0,5] goal", "require goal U[2000000,3000000] goal", 2, 16),
    ("require F[0,5] goal", "require F[0,5] goal\nhorizon 1e12", 3, 9),
]


@pytest.mark.parametrize("old,new,line,col", CAPPED_SPEC, ids=[n for _, n, _, _ in CAPPED_SPEC])
def test_steps_bounds_and_horizons_are_capped_e107(tmp_path, old, new, line, col):
    err = _expect(tmp_path, "E107", line, col, spec=SPEC.replace(old, new))
    assert str(MAX_COUNT) in err


CAPPED_MODEL = [
    ("state x1 in [-10, 10] step 1", "state x1 in [-10, 10] cells 1e7", 2, 29),
    ("input u1 in [-1, 1] step 0.5", "input u1 in [-1, 1] points 2000001", 4, 28),
    ("state x1 in [-10, 10] step 1", "state x1 in [-10, 10] step 1e-320", 2, 28),  # subnormal: ratio inf
    ("state x1 in [-10, 10] step 1", "state x1 in [-10, 10] step 1e-6", 2, 28),  # 2e7 cells
    ("noise gaussian std 0.5", "noise gaussian std 0.5\nguide {\n  epochs 1e12\n}", 11, 10),
    ("noise gaussian std 0.5", "noise gaussian std 0.5\nguide {\n  hidden [10, 10000000]\n}", 11, 10),
    ("noise gaussian std 0.5", "noise gaussian std 0.5\nguide {\n  seed 1e30\n}", 11, 8),
]


@pytest.mark.parametrize("old,new,line,col", CAPPED_MODEL, ids=[n for _, n, _, _ in CAPPED_MODEL])
def test_grid_and_guide_counts_are_capped_e107(tmp_path, old, new, line, col):
    _expect(tmp_path, "E107", line, col, model=MODEL.replace(old, new))


def test_the_caps_themselves_are_accepted(tmp_path):
    from nnsynth_spec.syntax import parse_formula

    text = MODEL + f"guide {{\n  epochs {MAX_COUNT}\n  hidden [{MAX_COUNT}]\n  seed 4294967295\n}}\n"
    assert load_model(_write(tmp_path / "m.nnm", text)).guide_settings["seed"] == 2**32 - 1
    assert parse_formula(f"F[0,{MAX_COUNT}] a U[{MAX_COUNT},{MAX_COUNT}] b")


# ---------------------------------------------------------------------------------------------
# 2. nesting (E106) and file size (E008)


def test_a_long_sum_is_e106_at_the_start_of_the_sum(tmp_path):
    model = MODEL.replace("x1' = x1 + u1", "x1' = " + " + ".join(["x1"] * 1000))
    err = _expect(tmp_path, "E106", 6, 9, model=model)
    assert f"more than {MAX_NESTING} levels" in err and "parentheses" in err


def test_fifty_thousand_terms_fail_fast(tmp_path):
    model = MODEL.replace("x1' = x1 + u1", "x1' = " + " + ".join(["u1"] * 60_000))
    _expect(tmp_path, "E106", 6, 9, model=model, most_calls=1_000_000)


def test_ten_thousand_minus_signs_are_e106_at_the_crossing_minus(tmp_path):
    model = MODEL.replace("x1' = x1 + u1", "x1' = " + "-" * 10_000 + "x1")
    # x1 is level 1, the k-th '-' from the right level k + 1: the limit is crossed at the
    # MAX_NESTING-th '-' from the right
    _expect(tmp_path, "E106", 6, 9 + 10_000 - MAX_NESTING, model=model)


def test_ten_thousand_nots_are_e106_at_the_crossing_not(tmp_path):
    spec = SPEC.replace("require F[0,5] goal", "require " + "!" * 10_000 + "goal")
    err = _expect(tmp_path, "E106", 2, 9 + 10_000 - MAX_NESTING, spec=spec)
    assert "'!!f' is 'f'" in err


def test_x_k_counts_k_levels_and_the_hint_says_f_k_k(tmp_path):
    spec = SPEC.replace("require F[0,5] goal", f"require X[{MAX_NESTING}] goal")
    err = _expect(tmp_path, "E106", 2, 9, spec=spec)
    assert "F[k,k]" in err
    _write(tmp_path / "s.ltl", SPEC.replace("require F[0,5] goal", f"require F[{MAX_NESTING},{MAX_NESTING}] goal"))
    assert _run(["parse", str(tmp_path / "s.ltl"), "--model", str(tmp_path / "m.nnm")])[0] == 0


def test_nesting_across_lines_points_at_the_operator_not_a_comment(tmp_path):
    chain = "".join("-  # minus\n" for _ in range(MAX_NESTING + 5))
    model = MODEL.replace("x1' = x1 + u1", "x1' = \n" + chain + "x1")
    # the crossing '-' is the MAX_NESTING-th from the last: line 7 + 5
    _expect(tmp_path, "E106", 7 + 5, 1, model=model)


def test_a_file_over_the_size_cap_is_refused_unread(tmp_path):
    m = tmp_path / "big.nnm"
    with m.open("wb") as fh:  # 8 GiB, sparse: reading it whole would allocate all of it
        fh.write(MODEL.encode())
        fh.truncate(8 << 30)
    tracemalloc.start()
    try:
        rc, err, _ = _run(["parse", str(m)])
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert rc == 2 and err.startswith(f"error[E008]: {m} is larger than 1 MiB"), err
    assert peak < 2 * MAX_FILE_BYTES + (1 << 20), f"{peak:,} bytes allocated"  # the cap and one byte were read


def test_thousands_of_problems_on_one_long_line_report_the_first_fifty(tmp_path):
    """Only the first fifty are shown, and the work grows linearly with the problems: twice as many
    cost at most 2.5 times the calls (each problem quoting the whole long line cost four times)."""
    work = {}
    for n in (2500, 5000):
        constraints = " & ".join(f"y{i} in [0, 1]" for i in range(n))
        spec = SPEC.replace("x1 in [5, 7] & x2 in [5, 7]", constraints)
        err = _expect(tmp_path, "E303", 1, 15, spec=spec, most_calls=2_000 * n)
        assert err.count("error[E303]") == MAX_REPORTED
        assert err.rstrip().endswith(f"... and {n - MAX_REPORTED} more problems, not shown: fix these first")
        work[n] = _run(["parse", str(tmp_path / "s.ltl"), "--model", str(tmp_path / "m.nnm")])[2]
    assert work[5000] < 2.5 * work[2500], work


def _deep(shape: str, depth: int) -> str:
    if shape == "sin":
        return "sin(" * (depth - 1) + "x1" + ")" * (depth - 1)
    if shape == "sum":
        return "x1" + " + u1" * (depth - 1)
    if shape == "div":  # its derivative in x2 is about three times deeper than itself
        return "x1" + " / (cos(x2) + 2)" * (depth - 3)
    if shape == "X!":
        return "X !" * ((depth - 1) // 2) + "X " * ((depth - 1) % 2) + "goal"
    raise KeyError(shape)


def test_expression_and_formula_at_max_nesting_go_through_an_exhaustive_run(tmp_path):
    """The deepest trees the parser lets through survive the whole pipeline — checks, compiled
    closures, interval enclosures, the margin's symbolic derivative (deeper than the expression)
    and the automaton's progression — with 600 frames of stack to spare above this test's, well
    under Python's default 1000 (a full run at the cap measured at most about 410)."""
    import inspect
    import json
    import sys

    from nnsynth_spec import syntax

    for shape in ("sin", "sum", "div"):
        assert syntax.parse_expression(_deep(shape, MAX_NESTING))  # exactly at the cap
        with pytest.raises(Diagnostic) as info:
            syntax.parse_expression(_deep(shape, MAX_NESTING + 1))
        assert info.value.code == "E106"
    for text in (_deep("X!", MAX_NESTING), "!" * (MAX_NESTING - 1) + "goal", f"X[{MAX_NESTING - 1}] goal"):
        assert syntax.parse_formula(text)
        with pytest.raises(Diagnostic):
            syntax.parse_formula("!" + text)
    model = MODEL.replace("x1' = x1 + u1", "x1' = " + _deep("sin", MAX_NESTING)).replace(
        "x2' = x2 - u1", "x2' = " + _deep("div", MAX_NESTING)).replace("step 1\n", "step 5\n")
    model += "cost " + _deep("sum", MAX_NESTING) + "\n"
    spec = f"region goal = x1 in [0, 10] & x2 in [0, 10]\nrequire {_deep('X!', MAX_NESTING)}\nprobability >= 0.5\n"
    m, s = _write(tmp_path / "m.nnm", model), _write(tmp_path / "s.ltl", spec)
    limit = sys.getrecursionlimit()
    sys.setrecursionlimit(len(inspect.stack()) + 600)
    try:
        rc, err, _ = _run([str(m), str(s), "--exhaustive", "--mc", "100", "--refine", "1", "--no-report",
                           "--out", str(tmp_path / "out")])
    finally:
        sys.setrecursionlimit(limit)
    assert rc in (0, 1), err
    assert "internal error" not in err and "Traceback" not in err
    margin = json.loads((tmp_path / "out" / "certificate.json").read_text(encoding="utf-8"))["margin"]
    assert margin.get("lipschitz_unavailable") is None, margin  # the derivative was enclosed


# ---------------------------------------------------------------------------------------------
# 3. positions: lines end at "\n" only; BOM; ASCII digits


@pytest.mark.parametrize("char", ["\v", "\x1c", "\x1d", "\x1e", "\x85", "\u2028", "\u2029"],
                         ids=lambda c: f"U+{ord(c):04X}")
def test_a_control_character_is_e100_on_its_own_line(tmp_path, char):
    model = MODEL.replace("x2' = x2 - u1", f"x2' = x2 {char}- u1")
    _expect(tmp_path, "E100", 7, 12, model=model)


def test_form_feeds_are_white_space_and_do_not_end_lines(tmp_path):
    model = MODEL.replace("state x2", "\f\fstate x2").replace("x2' = x2 - u1", "x2' = x2 - v")
    _expect(tmp_path, "E220", 7, 14, model=model)


def test_crlf_lines_are_quoted_without_the_cr(tmp_path):
    model = MODEL.replace("x2' = x2 - u1", "x2' = x2 - v").replace("\n", "\r\n")
    _expect(tmp_path, "E220", 7, 14, model=model)


def test_a_byte_order_mark_is_accepted_and_columns_stay_right(tmp_path):
    m = _write(tmp_path / "m.nnm", "\ufeff" + MODEL)
    assert _run(["parse", str(m)])[0] == 0
    _expect(tmp_path, "E101", 1, 13, model="\ufeff" + MODEL.replace("model plant", "model plant x"))


@pytest.mark.parametrize("digits", ["\u0660.\u0665", "\uff10.\uff15", "0.\u0665"], ids=["arabic", "fullwidth", "mixed"])
def test_only_ascii_digits_make_numbers(tmp_path, digits):
    col = 20 if digits[0] != "0" else 22
    err = _expect(tmp_path, "E100", 9, col, model=MODEL.replace("std 0.5", f"std {digits}"))
    assert "ASCII digits" in err


WHITE = ["\n", "\r\n", "\r", "\f", "\t", " ", "\n\f\n"]  # white space to the parser
CONTROL = ["\v", "\x1c", "\x1d", "\x1e", "\x85", "\u2028", "\u2029", "\x00", "\ufeff", "\u00a0"]  # errors (E100)
SEPARATORS = st.one_of(st.sampled_from(WHITE), st.sampled_from(WHITE), st.sampled_from(CONTROL))


@settings(max_examples=150, deadline=None)
@given(st.data())
def test_every_quoted_line_is_the_line_split_at_newline(data):
    """Random separators inserted into a model or a spec: every diagnostic (and warning) quotes line
    N of the text split at "\\n", and its column lies within that line (or just after it)."""
    is_spec = data.draw(st.booleans())
    base = SPEC if is_spec else MODEL
    if data.draw(st.booleans()):  # a mistake after the parser: an unknown name on a later line
        base = base.replace("F[0,5] goal", "F[0,5] gaol") if is_spec else base.replace("x2 - u1", "x2 - v")
    pieces = re.split(r"( )", base)
    for _ in range(data.draw(st.integers(1, 5))):
        i = data.draw(st.integers(0, len(pieces)))
        pieces.insert(i, data.draw(SEPARATORS))
    text = "".join(pieces)
    diagnostics: list[Diagnostic] = []
    try:
        if is_spec:
            spec_from_text(text, model_from_text(MODEL), path="s.ltl")
        else:
            diagnostics += model_from_text(text, path="m.nnm").warnings
    except Diagnostic as d:
        diagnostics += [d, *d.also]
    lines = [line.removesuffix("\r") for line in text.removeprefix("\ufeff").split("\n")]
    for d in diagnostics:
        if d.span is None:
            continue
        assert 1 <= d.line <= len(lines), d.render()
        rendered = d.render_one().split("\n")
        quoted = lines[d.line - 1]
        if quoted:
            assert rendered[1] == f"{d.line:>5} | {printable(quoted, keep=chr(9))}", (text, d.render())
        assert 1 <= d.column <= len(quoted) + 1, (text, d.render())
        if d.code == "E100":  # the unexpected character is where the position says
            assert repr(quoted[d.column - 1]) in d.message, (text, d.render())


def test_source_lines_split_at_newline_only():
    src = Source("a", "\ufeffa\fb\r\nc\x85d\u2028e\n\nf\r")
    assert src.text.startswith("a")
    assert src.lines == ("a\fb", "c\x85d\u2028e", "", "f")
    assert src.line(2) == "c\x85d\u2028e" and src.line(9) == ""


# ---------------------------------------------------------------------------------------------
# 4. other crashes: region folding, CSV fields, GP magnitudes


def test_a_function_of_a_zero_weighted_state_folds_to_its_value():
    model = model_from_text(MODEL)
    spec = spec_from_text("region goal = x1 + sin(0 * x2) + cos(x2 - x2) <= 1\nrequire F[0,2] goal\n"
                          "probability >= 0.5\n", model)
    (h,) = spec.region("goal").halfspaces
    assert h.coefficients == (1.0, 0.0) and h.bound == 0.0


def test_an_overflowing_constraint_is_e306(tmp_path):
    _expect(tmp_path, "E306", 1, 15,
            spec=SPEC.replace("x1 in [5, 7] & x2 in [5, 7]", "x1 * 1e308 * 10 <= 1"))


def _big_field_csv(path: Path, header: str, row: str, big_line: int) -> Path:
    lines = [header] + [row] * 6
    lines[big_line - 1] = "9" * 200_000 + lines[big_line - 1][1:]
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return path


@pytest.mark.parametrize("what", ["error gp", "expert"])
def test_a_csv_field_over_128_kib_in_the_header_is_e242(tmp_path, what):
    if what == "error gp":
        _big_field_csv(tmp_path / "d.csv", "x1,x2,u1,g_x1,g_x2", "0,0,0,0,0", 1)
        model = MODEL + 'error gp "d.csv"\n'
        line, col = 10, 10
    else:
        _big_field_csv(tmp_path / "d.csv", "traj,t,x1,x2,u1", "0,0,0,0,0", 1)
        model = MODEL + 'guide {\n  expert "d.csv"\n}\n'
        line, col = 11, 10
    err = _expect(tmp_path, "E242", line, col, model=model)
    assert "line 1" in err and "field larger than field limit" in err


def test_a_csv_field_over_128_kib_in_a_row_names_its_line(tmp_path):
    p = _big_field_csv(tmp_path / "d.csv", "x1,u1,g_x1", "0,0,0", 4)
    with pytest.raises(InputFileError) as info:
        read_columns(p, ["x1", "u1", "g_x1"], "GP error")
    assert info.value.code == "E242" and "line 4" in info.value.message


def test_gp_data_that_would_overflow_the_kernel_is_e246(tmp_path):
    rng = np.random.default_rng(0)
    rows = ["x1,x2,u1,g_x1,g_x2"] + [",".join(f"{v!r}" for v in rng.uniform(-1, 1, 5).tolist()) for _ in range(9)]
    rows[4] = "1.0,2.0,0.5,1e300,0.0"
    (tmp_path / "d.csv").write_text("\n".join(rows) + "\n", encoding="utf-8")
    m = _write(tmp_path / "m.nnm", MODEL.replace("step 1\n", "step 5\n") + 'error gp "d.csv"\n')
    s = _write(tmp_path / "s.ltl", SPEC)
    rc, err, _ = _run([str(m), str(s), "--exhaustive", "--mc", "10", "--no-report", "--out", str(tmp_path / "o")])
    assert rc == 2, err
    assert "error[E246]" in err and "line 5" in err and str(tmp_path / "d.csv") in err
