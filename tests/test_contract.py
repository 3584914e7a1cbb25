"""The --json contract (nnsynth_spec/contract.py): the shipped JSON Schema is what the code builds,
every document the CLI prints validates against it (conftest sets NNSYNTH_CHECK_JSON, so the CLI
checks its own output in every test), and a failure under --json is JSON on stdout too."""

from __future__ import annotations

import io
import json

import jsonschema
import pytest

from nnsynth_spec.cli import main
from nnsynth_spec.contract import SCHEMA_FILE, schema_text

from .test_cli import TINY_MODEL, TINY_SPEC


def test_the_shipped_schema_is_the_one_the_code_builds():
    assert SCHEMA_FILE.read_text(encoding="utf-8") == schema_text(), "run: python -m nnsynth_spec.contract"
    jsonschema.Draft202012Validator.check_schema(json.loads(schema_text()))


@pytest.fixture
def tiny(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "line.nnm").write_text(TINY_MODEL)
    (tmp_path / "reach.ltl").write_text(TINY_SPEC)
    return tmp_path


def _json(argv) -> tuple[int, dict]:
    out = io.StringIO()
    code = main(argv, out=out, err=io.StringIO())
    return code, json.loads(out.getvalue())


def test_run_and_verify_print_documents_of_the_schema(tiny):
    schema = json.loads(SCHEMA_FILE.read_text())
    for argv in (["line.nnm", "reach.ltl", "-e", "--mc", "200", "-o", "a", "--no-report", "--json"],
                 ["line.nnm", "reach.ltl", "--mc", "200", "-o", "b", "--no-report", "--json", "-r", "2"]):
        code, doc = _json(argv)
        jsonschema.validate(doc, schema)
        assert doc["schema"] == "nnsynth-run" and doc["schema_version"] == 1 and code == (0 if doc["certified"] else 1)
        assert set(doc["phase_seconds"]) <= {"parse", "gp_error_fit", "abstraction", "synthesis", "interval_bound",
                                             "certificate", "writing", "report"}
        assert isinstance(doc["margin"]["holds"], bool) and isinstance(doc["verdict"], str)
    code, doc = _json(["verify", "a/certificate.json", "--json"])
    jsonschema.validate(doc, schema)
    assert doc["schema"] == "nnsynth-verify" and doc["ok"] and code == 0


@pytest.mark.parametrize("argv, kind, code", [
    (["line.nnm", "nothing.ltl", "--json"], "input", "E001"),
    (["line.nnm", "reach.ltl", "--mc", "-3", "--json"], "usage", "E011"),
    (["line.nnm", "reach.ltl", "--max-memory", "1K", "--json"], "limit", "E605"),
    (["verify", "nothing.json", "--json"], "input", "E001"),
])
def test_a_failure_under_json_is_a_diagnostic_document(tiny, argv, kind, code):
    exit_code, doc = _json(argv)
    jsonschema.validate(doc, json.loads(SCHEMA_FILE.read_text()))
    assert doc["schema"] == "nnsynth-diagnostic" and doc["kind"] == kind and doc["code"] == code
    assert doc["exit_code"] == exit_code == 2 and doc["message"]
    if kind == "limit":
        assert doc["needed"] > doc["limit"] and doc["unit"] == "bytes" and doc["knob"]


def test_a_syntax_error_under_json_names_file_line_and_column(tiny):
    (tiny / "broken.ltl").write_text("region goal = x in [3, 4]\nrequire F<3 goal\nprobability >= 0.5\n")
    exit_code, doc = _json(["line.nnm", "broken.ltl", "--json"])
    assert exit_code == 2 and doc["code"] == "E101" and doc["file"] == "broken.ltl"
    assert (doc["line"], doc["column"]) == (2, 10) and "F<=k" in doc["hint"]
