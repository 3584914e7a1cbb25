"""What a run shows (nnsynth_spec/console.py): the summary, the closing table and the verdict line
echo paths and names with their control characters escaped, never raw (docs/language.md, "Diagnostics")."""

from __future__ import annotations

import io
import json

import pytest

from nnsynth_spec.cli import main
from nnsynth_spec.console import render_run, render_summary, verdict_line

from .test_certificate import SPEC
from .test_engine import PLANE

MODEL_NAME = "pl\x1b[2Jane\r.nnm"  # ESC (clear the screen) and CR (back to the line's start)
SPEC_NAME = "re\x9bach\x07.ltl"  # a C1 CSI and a bell
OUT_NAME = "o\x1b]0;title\x07ut"


def _raw_controls(text: str) -> list[str]:
    return [c for c in text if ord(c) < 0x20 and c != "\n" or 0x7F <= ord(c) <= 0x9F]


class _Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


@pytest.fixture(scope="module")
def summary(tmp_path_factory):
    """The JSON summary of a run whose model, spec and --out names hold control characters."""
    folder = tmp_path_factory.mktemp("console")
    model, spec = folder / MODEL_NAME, folder / SPEC_NAME
    model.write_text(PLANE.format(cutoff="cutoff probability 0.01"))
    spec.write_text(SPEC.format(p=0.2))
    out, err = io.StringIO(), io.StringIO()
    code = main([str(model), str(spec), "--exhaustive", "--mc", "50", "--no-report", "--json",
                 "--out", str(folder / OUT_NAME)], out=out, err=err)
    assert code in (0, 1), err.getvalue()
    return json.loads(out.getvalue())


def test_the_summary_and_the_table_escape_the_paths(summary):
    text = render_run(summary)
    plain = io.StringIO()
    render_summary(summary, plain)
    for shown in (text, plain.getvalue(), verdict_line(summary)):
        assert _raw_controls(shown) == [], repr(shown)
    assert "pl\\x1b[2Jane\\x0d.nnm" in text and "re\\x9bach\\x07.ltl" in text
    assert "o\\x1b]0;title\\x07ut" in plain.getvalue()
    assert verdict_line(summary).startswith(("CERTIFIED pl\\x1b[2Jane\\x0d.nnm / re\\x9bach\\x07.ltl: ",
                                             "NOT CERTIFIED pl\\x1b[2Jane\\x0d.nnm / re\\x9bach\\x07.ltl: "))


def test_the_rich_table_on_a_terminal_escapes_them_too(summary, monkeypatch):
    monkeypatch.setenv("NO_COLOR", "1")
    monkeypatch.setenv("TERM", "dumb")  # rich writes no styles of its own: every ESC would be the path's
    tty = _Terminal()
    render_summary(summary, tty)
    shown = tty.getvalue()
    assert MODEL_NAME not in shown and "\r" not in shown and "\x07" not in shown and "\x9b" not in shown
    assert "\\x1b" in shown and "\\x07" in shown


def test_a_run_prints_nothing_raw(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / MODEL_NAME).write_text(PLANE.format(cutoff="cutoff probability 0.01"))
    (tmp_path / SPEC_NAME).write_text(SPEC.format(p=0.2))
    out, err = io.StringIO(), io.StringIO()
    code = main([MODEL_NAME, SPEC_NAME, "--exhaustive", "--mc", "50", "--no-report", "--out", OUT_NAME],
                out=out, err=err)
    assert code in (0, 1), err.getvalue()
    assert _raw_controls(out.getvalue()) == [] and _raw_controls(err.getvalue()) == [], (out.getvalue(),
                                                                                         err.getvalue())
    assert "pl\\x1b[2Jane\\x0d.nnm" in out.getvalue() and "o\\x1b]0;title\\x07ut/certificate.json" in out.getvalue()


@pytest.mark.parametrize("method, line", [
    ("off", "not weighed (--cost off)"),
    ("lexicographic", "lexicographic: the best V within 0.01, then the least J"),
    ("constrained", "constrained: the least J with V_avg >= p, Lagrangian weight 0.5 after 2 probes"),
])
def test_the_cost_line_of_each_method(method, line):
    """--cost off has no tolerance and no weight (None): formatting them ended in exit 3 (found by the
    end-to-end fuzzer of valid models)."""
    from nnsynth_spec.console import _cost_lines

    c = {"method": method, "tolerance": 0.01 if method == "lexicographic" else None,
         "weight": 0.5 if method == "constrained" else None, "probes": [{}, {}] if method == "constrained" else [],
         "expression": "u^2", "j_avg": 1.0, "j_lo_avg": 0.5, "j_hi_avg": 2.0, "mc_mean": None}
    assert line in _cost_lines(c)[0]
