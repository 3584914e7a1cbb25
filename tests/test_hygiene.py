"""Project rules that a grep can check: no eval/exec, every error code documented."""

from __future__ import annotations

import re

from .conftest import ROOT

PACKAGE = ROOT / "nnsynth_spec"


def test_nothing_calls_eval_or_exec():
    offenders = []
    for path in PACKAGE.rglob("*.py"):
        for n, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
            code = line.split("#", 1)[0]
            if re.search(r"(?<![\w.])(eval|exec|compile)\s*\(", code) or "__import__" in code:
                offenders.append(f"{path.name}:{n}: {line.strip()}")
    assert offenders == []


def test_every_error_code_is_documented():
    used = set()
    for path in PACKAGE.rglob("*.py"):
        used |= set(re.findall(r'code(?::\s*str)?\s*=\s*"([EW]\d{3})"', path.read_text(encoding="utf-8")))
    doc = (ROOT / "docs" / "language.md").read_text(encoding="utf-8")
    documented = set(re.findall(r"\b([EW]\d{3})\b", doc))
    assert used, "no codes found"
    assert sorted(used - documented) == []
    assert sorted(documented - used) == []


def test_grammars_are_lark_files_in_grammars():
    assert sorted(p.name for p in (ROOT / "grammars").glob("*.lark")) == ["expr.lark", "ltl.lark", "nnm.lark"]


def test_the_checker_shares_no_synthesis_code():
    # the certificate's checker (docs/certificate.md) shares only the schema and the kernel with the synthesis
    banned = re.compile(r"from \.(engine|guide|synthesis)\b|import nnsynth_spec\.(engine|guide|synthesis)")
    for name in ("bound.py", "montecarlo.py", "certificate.py", "verify.py"):
        text = (PACKAGE / name).read_text(encoding="utf-8")
        assert not banned.search(text), name
