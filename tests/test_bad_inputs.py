"""Every malformed file in tests/data/bad/ gives the expected Diagnostic at the expected place.

Each file states its expectation on its first line: ``# expect: LINE:COL CODE message``; a spec
names the model it is checked against on its second: ``# model: PATH``.
"""

from __future__ import annotations

import io
import re
from pathlib import Path

import pytest

from nnsynth_spec import Diagnostic, load_model, load_spec
from nnsynth_spec.cli import main

from .conftest import DATA

BAD = sorted((DATA / "bad").glob("*.nnm")) + sorted((DATA / "bad").glob("*.ltl"))
EXPECT = re.compile(r"# expect: (\d+):(\d+) (E\d+) (.*)")


def _expectation(path: Path) -> tuple[int, int, str, str, Path | None]:
    lines = path.read_text(encoding="utf-8").splitlines()
    m = EXPECT.fullmatch(lines[0])
    assert m, f"{path.name}: first line must be '# expect: LINE:COL CODE message'"
    model = None
    if path.suffix == ".ltl":
        assert lines[1].startswith("# model: ")
        model = path.parent / lines[1].removeprefix("# model: ").strip()
    return int(m[1]), int(m[2]), m[3], m[4], model


def _load(path: Path, model: Path | None) -> None:
    if model is None:
        load_model(path)
    else:
        load_spec(path, load_model(model))


def test_there_are_at_least_forty():
    assert len(BAD) >= 40


@pytest.mark.parametrize("path", BAD, ids=lambda p: p.name)
def test_diagnostic_message_and_position(path):
    line, col, code, message, model = _expectation(path)
    with pytest.raises(Diagnostic) as info:
        _load(path, model)
    d = info.value
    assert (d.line, d.column, d.code) == (line, col, code), d.render()
    assert message in d.message, d.render()
    rendered = d.render_one().splitlines()
    assert rendered[0].startswith(f"{path}:{line}:{col}: error[{code}]: ")
    # the quoted source line and a caret under the offending column
    source_line = path.read_text(encoding="utf-8").splitlines()[line - 1] if line <= len(
        path.read_text(encoding="utf-8").splitlines()) else ""
    if source_line:
        assert rendered[1].endswith(source_line)
        caret_line = rendered[2]
        gutter = caret_line.index("| ") + 2
        assert caret_line.index("^") - gutter == col - 1


@pytest.mark.parametrize("path", BAD, ids=lambda p: p.name)
def test_cli_exits_2_without_traceback(path):
    line, col, code, _, model = _expectation(path)
    args = ["parse", str(path)] + (["--model", str(model)] if model else [])
    out, err = io.StringIO(), io.StringIO()
    assert main(args, out=out, err=err) == 2
    assert "Traceback" not in err.getvalue()
    assert f"{path}:{line}:{col}: error[{code}]" in err.getvalue()
    assert out.getvalue() == ""
