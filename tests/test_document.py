"""The typed certificate (nnsynth_spec/document.py): the JSON codec round-trips every document the
schema allows, and every problem is named by its key path."""

from __future__ import annotations

import copy
import io
import json

import pytest
from hypothesis import given, settings

from nnsynth_spec import Diagnostic
from nnsynth_spec.bundle import load_certificate, read_document
from nnsynth_spec.cli import main
from nnsynth_spec.document import (
    SCHEMA_VERSION,
    Document,
    DocumentError,
    MarginSection,
    RefinementLevel,
    from_json,
    to_json,
)

from .strategies import documents
from .test_certificate import toy_certificate


@settings(max_examples=60, deadline=None)
@given(documents())
def test_every_document_round_trips_through_json_text(doc):
    text = json.dumps(to_json(doc), allow_nan=False)
    assert from_json(json.loads(text)) == doc


@settings(max_examples=60, deadline=None)
@given(documents(MarginSection))
def test_a_section_round_trips_and_keeps_its_json_names(section):
    data = to_json(section)
    assert "lambda" in data and "cell_diameter" not in data  # the JSON key, not the Python name
    assert from_json(data, MarginSection) == section


@pytest.fixture(scope="module")
def document_json(tmp_path_factory):
    folder = tmp_path_factory.mktemp("doc")
    path = toy_certificate(folder, refine=1, samples=200, seed=1)[0]
    return path, json.loads(path.read_text())


def _problems(data) -> list[tuple[str, str]]:
    with pytest.raises(DocumentError) as info:
        from_json(data)
    return list(info.value.problems)


def test_a_written_certificate_is_a_document(document_json):
    path, data = document_json
    doc = from_json(data)
    assert isinstance(doc, Document) and doc.schema_version == SCHEMA_VERSION == 6
    assert to_json(doc) == data  # nothing lost, nothing added
    assert all(isinstance(level, RefinementLevel) for level in doc.synthesis.refinement.tried)


@pytest.mark.parametrize("edit, key, what", [
    (lambda d: d["margin"].pop("lambda"), "margin.lambda", "is missing"),
    (lambda d: d["margin"].__setitem__("lambda", "1"), "margin.lambda", "is not a finite number or null"),
    (lambda d: d["interval"].__setitem__("refine", 0), "interval.refine", "is 0, below 1"),
    (lambda d: d["interval"].__setitem__("refine", 2.0), "interval.refine", "is not a whole number"),
    (lambda d: d["synthesis"]["refinement"]["tried"][0].__setitem__("cells", -3),
     "synthesis.refinement.tried[0].cells", "is -3, below 1"),
    (lambda d: d["synthesis"].__setitem__("rounds", [0.5, 1.5]), "synthesis.rounds[1]", "outside [0, 1]"),
    (lambda d: d["files"]["model"].__setitem__("sha256", "abc"), "files.model.sha256", "is not a sha256 digest"),
    (lambda d: d["files"]["model"].__setitem__("path", ""), "files.model.path", "is not a file name"),
    (lambda d: d["files"].__setitem__("payload", {"path": "x", "sha256": "0" * 64}), "files",
     "not a file the certificate can name"),
    (lambda d: d["monte_carlo"].__setitem__("extra", 1), "monte_carlo.extra", "is not a key of the certificate schema"),
    (lambda d: d.__setitem__("verdict", "maybe"), "verdict", 'is not "certified" or "not certified"'),
    (lambda d: d["threshold"].__setitem__("everywhere", 1), "threshold.everywhere", "is not true or false"),
    (lambda d: d.__setitem__("created", "yesterday"), "created", "is not an ISO 8601 time"),
    (lambda d: d.__setitem__("system", []), "system", "is not an object"),
])
def test_every_problem_is_named_by_its_key_path(document_json, edit, key, what):
    _, data = document_json
    edited = copy.deepcopy(data)
    edit(edited)
    problems = _problems(edited)
    assert any(k == key and what in w for k, w in problems), problems


def test_all_problems_are_listed(document_json):
    _, data = document_json
    edited = copy.deepcopy(data)
    edited["v_avg"], edited["interval"]["refine"] = "high", 0
    del edited["reason"]
    assert {k for k, _ in _problems(edited)} == {"v_avg", "interval.refine", "reason"}


def test_the_error_points_at_the_key_in_the_file(document_json, tmp_path):
    path, data = document_json
    edited = copy.deepcopy(data)
    edited["monte_carlo"]["samples"] = -1
    bad = tmp_path / "certificate.json"
    bad.write_text(json.dumps(edited, indent=2))
    with pytest.raises(Diagnostic) as info:
        read_document(bad)
    d = info.value
    assert d.code == "E504" and "monte_carlo.samples is -1, below 0" in d.message
    line = bad.read_text().splitlines()[d.line - 1]
    assert line[d.column - 1:].startswith('"samples"')


def test_an_older_schema_version_is_refused(document_json, tmp_path):
    _, data = document_json
    old = dict(data, schema_version=3)
    bad = tmp_path / "certificate.json"
    bad.write_text(json.dumps(old))
    with pytest.raises(Diagnostic) as info:
        read_document(bad)
    assert info.value.code == "E502" and "version 3 is not supported" in info.value.message


def test_load_certificate_gives_the_typed_certificate_and_its_controller(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    path, cert, mp, sp = toy_certificate(tmp_path, refine=2, samples=200, seed=1)
    loaded = load_certificate(path)
    assert loaded.document == from_json(json.loads(path.read_text()))
    assert loaded.certified == cert.certified and loaded.changed == ()
    assert loaded.model.n_cells == cert.document.system.cells  # the synthesis grid: refined 2x
    assert len(loaded.controller) == loaded.spec.horizon
    assert all(rows.shape == (len(layer), loaded.model.n_cells) for rows, layer in zip(loaded.controller,
                                                                                      loaded.layers))
    # a file changed since: an error by default, a note with strict=False
    sp.write_text(sp.read_text() + "\n")
    with pytest.raises(Diagnostic) as info:
        load_certificate(path)
    assert info.value.code == "E506" and "reach.ltl" in info.value.message
    assert load_certificate(path, strict=False).changed == (str(sp.resolve()),)


# ---------------------------------------------------------------------------------------------
# Numbers a certificate cannot hold: refused at their key (E504), never an internal error


def _refused_at(path, data, key_path, placeholder=None, text=None):
    """``data`` written to ``path`` (``placeholder``, a string value, replaced by ``text`` in the JSON
    text), read by read_document and by ``verify``: E504 naming ``key_path`` at its key, exit 2."""
    raw = json.dumps(data, indent=2)
    if placeholder is not None:
        raw = raw.replace(json.dumps(placeholder), text)
    path.write_text(raw)
    with pytest.raises(Diagnostic) as info:
        read_document(path)
    d = info.value
    assert d.code == "E504" and key_path in d.message, d.message
    name = key_path.rsplit(".", 1)[-1]
    assert raw.splitlines()[d.line - 1][d.column - 1:].startswith(f'"{name}"')
    out, err = io.StringIO(), io.StringIO()
    assert main(["verify", str(path)], out=out, err=err) == 2
    assert "error[E504]" in err.getvalue() and "internal error" not in err.getvalue()
    return d.message


@pytest.mark.parametrize("section, key, value, what", [
    ("monte_carlo", "seed", -1, "is -1, below 0"),  # numpy refuses a negative seed deep inside verify
    ("monte_carlo", "seed", 1 << 32, "is 4294967296, above 4294967295"),  # as --mc-seed (2^32 - 1 at most)
    ("monte_carlo", "samples", 1 << 63, "beyond the 64-bit integers"),
    ("interval", "refine", -(1 << 70), "beyond the 64-bit integers"),
    ("margin", "lambda", 10**400, "beyond the 64-bit integers"),  # a float key: float() would overflow
])
def test_a_number_out_of_range_is_refused_at_its_key(document_json, tmp_path, section, key, value, what):
    _, data = document_json
    edited = copy.deepcopy(data)
    edited[section][key] = value
    assert what in _refused_at(tmp_path / "certificate.json", edited, f"{section}.{key}")


@pytest.mark.parametrize("section, key", [("monte_carlo", "seed"), ("system", "cells"), ("margin", "lambda"),
                                          ("synthesis", "rounds")])
def test_an_integer_of_4301_digits_is_refused_at_its_key(document_json, tmp_path, section, key):
    """Python's int() refuses more than 4300 digits with a ValueError from inside the JSON parser:
    such a number is kept unconverted (document.json_int) and refused where it stands."""
    _, data = document_json
    edited = copy.deepcopy(data)
    edited[section][key] = "@BIG@" if key != "rounds" else ["@BIG@"]
    digits = "-" + "9" * 4301
    message = _refused_at(tmp_path / "certificate.json", edited, f"{section}.{key}", "@BIG@", digits)
    assert "a whole number of 4,301 digits" in message


def test_an_oversized_schema_version_is_not_a_version(document_json, tmp_path):
    _, data = document_json
    bad = tmp_path / "certificate.json"
    bad.write_text(json.dumps(dict(data, schema_version="@BIG@")).replace('"@BIG@"', "1" * 5000))
    with pytest.raises(Diagnostic) as info:
        read_document(bad)
    assert info.value.code == "E502" and "a whole number of 5,000 digits" in info.value.message
