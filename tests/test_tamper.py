"""A certificate no one can forge: every field, tampered, is rejected by ``verify`` — or is provenance
that no verdict rests on, which the test proves by the verdict staying what it was."""

from __future__ import annotations

import copy
import io
import json
import os

import numpy as np
import pytest

from nnsynth_spec import Diagnostic, load_model, load_spec
from nnsynth_spec.abstraction import refined
from nnsynth_spec.certificate import CERTIFICATE_FILE, CONTROLLER_FILE, certify, sha256, write
from nnsynth_spec.cli import main
from nnsynth_spec.engine import synthesize
from nnsynth_spec.synthesis import Outcome
from nnsynth_spec.verify import PROVENANCE, verify

from .test_certificate import SPEC
from .test_engine import PLANE


def _loaded(mp, sp):
    model = load_model(mp)
    return model, load_spec(sp, model)


def _toy(folder, *, mode: str, p: float = 0.2, samples: int = 300):
    mp, sp = folder / "plane.nnm", folder / "reach.ltl"
    mp.write_text(PLANE.format(cutoff="cutoff probability 0.01"))
    sp.write_text(SPEC.format(p=p))
    model, spec = refined(*_loaded(mp, sp), 2)  # the controller lives on the refined grid
    if mode == "guided":
        from nnsynth_spec.synthesis import synthesize as run

        result = run(model, spec, "guided", iterations=2, hidden=(16, 16), lift_epochs=20, seed=1)
    else:
        result = synthesize(model, spec)
    cert = certify(Outcome(model, spec, result, refine=2), samples=samples, seed=3)
    return write(cert, folder / "out", mp, sp)


@pytest.fixture(scope="module")
def certificates(tmp_path_factory):
    """An exhaustive and a guided certificate of the toy, each in its own folder."""
    out = {}
    for mode in ("exhaustive", "guided"):
        folder = tmp_path_factory.mktemp(mode)
        out[mode] = _toy(folder, mode=mode)
    return out


def _leaves(value, prefix=""):
    """(dotted path, value) of every leaf of a JSON document; lists of numbers count as one leaf."""
    if isinstance(value, dict):
        if not value and prefix:
            yield prefix, value
        for k, v in value.items():
            yield from _leaves(v, f"{prefix}.{k}" if prefix else k)
    elif isinstance(value, list) and value and isinstance(value[0], dict):
        for i, v in enumerate(value):
            yield from _leaves(v, f"{prefix}[{i}]")
    else:
        yield prefix, value


def _set(data, path, value):
    parts = path.replace("]", "").replace("[", ".").split(".")
    target = data
    for part in parts[:-1]:
        target = target[int(part)] if isinstance(target, list) else target[part]
    last = parts[-1]
    if isinstance(target, list):
        target[int(last)] = value
    else:
        target[last] = value


def _mutated(value):
    """A different value of the same JSON type (and a few of another)."""
    if isinstance(value, bool):
        return [not value]
    if isinstance(value, int):
        return [value + 1, str(value)]
    if isinstance(value, float):
        return [value * 1.5 + 0.37, None]
    if isinstance(value, str):
        return [value + "x", 7]
    if value is None:
        return [0.5, "x"]
    if isinstance(value, list):
        return [value + [value[-1] if value else 1], value[:-1] if value else [0.5]]
    if isinstance(value, dict):
        return [{"x": 1}]
    raise AssertionError(value)


def _is_provenance(path: str) -> bool:
    return any(path == p or path.startswith(p + ".") or path.startswith(p + "[") for p in PROVENANCE)


def _outcome(path) -> tuple[str, bool | None]:
    """'rejected' (a failed check, or refused as input) or 'accepted', with the re-derived verdict."""
    try:
        result = verify(path)
    except Diagnostic:
        return "rejected", None
    return ("accepted" if result.ok else "rejected"), result.certified


@pytest.mark.parametrize("mode", ["exhaustive", "guided"])
def test_every_field_tampered_is_rejected_or_harmless(certificates, mode, monkeypatch):
    path = certificates[mode]
    monkeypatch.chdir(path.parent.parent)
    original = path.read_text()
    data = json.loads(original)
    assert _outcome(path) == ("accepted", data["certified"])
    tried, harmless = 0, []
    try:
        for leaf, value in list(_leaves(data)):
            if leaf in ("schema",):
                continue
            for new in _mutated(value):
                edited = copy.deepcopy(data)
                _set(edited, leaf, new)
                path.write_text(json.dumps(edited))
                outcome, certified = _outcome(path)
                tried += 1
                if outcome == "accepted":
                    # only provenance may change unnoticed, and it must not move the verdict
                    assert _is_provenance(leaf), f"{leaf} = {new!r} was accepted"
                    assert certified == data["certified"]
                    harmless.append(leaf)
        # every key removed, and one added, at every level
        for leaf, _ in list(_leaves(data)):
            edited = copy.deepcopy(data)
            parts = leaf.replace("]", "").replace("[", ".").split(".")
            target = edited
            for part in parts[:-1]:
                target = target[int(part)] if isinstance(target, list) else target[part]
            if isinstance(target, dict):
                del target[parts[-1]]
                path.write_text(json.dumps(edited))
                assert _outcome(path)[0] == "rejected", f"{leaf} removed was accepted"
                target[parts[-1] + "_extra"] = 1
                target.setdefault(parts[-1], 0)
                path.write_text(json.dumps(edited))
                assert _outcome(path)[0] == "rejected", f"a key beside {leaf} was accepted"
    finally:
        path.write_text(original)
    assert tried > 100
    assert set(harmless) <= {leaf for leaf, _ in _leaves(data) if _is_provenance(leaf)}


def test_the_forged_verdict_of_the_fuzzing_campaign_is_refused(tmp_path, monkeypatch):
    """`--lipschitz=-1e6` (or 0) is a usage error; a declared L_f below the sound bound is refuted."""
    monkeypatch.chdir(tmp_path)
    mp, sp = tmp_path / "plane.nnm", tmp_path / "reach.ltl"
    mp.write_text(PLANE.format(cutoff="cutoff probability 0.01"))
    sp.write_text(SPEC.format(p=0.999))
    for bad in ("-1e6", "0", "nan", "inf", "-0"):
        err = io.StringIO()
        code = main([str(mp), str(sp), "--exhaustive", f"--lipschitz={bad}", "--out", "o"], out=io.StringIO(), err=err)
        assert code == 2 and "--lipschitz" in err.getvalue(), bad
    out = io.StringIO()
    code = main([str(mp), str(sp), "--exhaustive", "--lipschitz=1e-30", "--mc", "200", "--out", "o", "--json",
                 "--no-report"], out=out, err=io.StringIO())
    summary = json.loads(out.getvalue())
    assert code == 1 and not summary["certified"]
    m = summary["margin"]
    assert m["lipschitz_declared"] == 1e-30 and m["lipschitz_f"] == m["lipschitz_derived"] > 1e-30
    assert not m["holds"] and "below the sound bound" in m["reason"]
    assert main(["verify", "o/" + CERTIFICATE_FILE], out=io.StringIO(), err=io.StringIO()) == 1


def test_a_consistently_forged_certificate_is_rejected(tmp_path, monkeypatch):
    """A forger who makes every number agree with a false L_f (here: the margin code patched to
    derive 1e-30) still fails verify, which derives L_f itself."""
    import nnsynth_spec.margin as margin_module

    monkeypatch.chdir(tmp_path)
    real = margin_module.lipschitz_bound
    monkeypatch.setattr(margin_module, "lipschitz_bound", lambda model: margin_module.LipschitzBound(1e-30))
    mp, sp = tmp_path / "plane.nnm", tmp_path / "reach.ltl"
    mp.write_text(PLANE.format(cutoff="cutoff probability 0.01"))
    sp.write_text(SPEC.format(p=0.5))
    model = load_model(mp)
    v_avg = synthesize(model, load_spec(sp, model)).v_avg
    # a threshold the abstraction meets and the sound bound does not: only the margin could certify
    sp.write_text(SPEC.format(p=round(v_avg - 1e-3, 6)))
    spec = load_spec(sp, model)
    forged = certify(Outcome(model, spec, synthesize(model, spec)), samples=200, seed=0)
    assert not forged.document.interval.holds
    assert forged.certified and forged.document.margin.holds  # the lie, told consistently
    path = write(forged, tmp_path / "out", mp, sp)
    monkeypatch.setattr(margin_module, "lipschitz_bound", real)
    result = verify(path)
    assert not result.ok and result.certified is False
    assert any(c.name == "margin" and not c.ok for c in result.checks)
    assert main(["verify", str(path)], out=io.StringIO(), err=io.StringIO()) == 1


def test_an_edited_declared_lipschitz_is_rejected(certificates, monkeypatch):
    path = certificates["exhaustive"]
    monkeypatch.chdir(path.parent.parent)
    original = path.read_text()
    try:
        data = json.loads(original)
        data["margin"].update(lipschitz_declared=1e-30, lipschitz_f=1e-30, lipschitz_source="declared",
                              holds=True)
        data["certified"], data["verdict"] = True, "certified"
        path.write_text(json.dumps(data))
        result = verify(path)
        assert not result.ok and result.certified is False
    finally:
        path.write_text(original)


@pytest.mark.parametrize("text, what", [
    ('{"a": NaN}', "NaN"), ('{"a": Infinity}', "Infinity"), ('{"a": 1, "a": 2}', "twice"),
    ("[" * 100000 + "]" * 100000, "nested"),
])
def test_json_that_is_not_acceptable_is_refused(tmp_path, text, what):
    path = tmp_path / CERTIFICATE_FILE
    path.write_text(text)
    err = io.StringIO()
    assert main(["verify", str(path)], out=io.StringIO(), err=err) == 2
    assert "E501" in err.getvalue() and what in err.getvalue()


def _edit(path, change):
    data = json.loads(path.read_text())
    change(data)
    path.write_text(json.dumps(data))


def test_files_outside_the_allowed_folders_are_not_read(certificates, tmp_path, monkeypatch):
    path = certificates["exhaustive"]
    original = path.read_text()
    monkeypatch.chdir(tmp_path)  # neither the certificate's tree nor the model's
    try:
        for given, code in (("/etc/passwd", "E505"), ("../../../../../../../../etc/passwd", "E505"),
                            ("/dev/zero", "E505")):
            _edit(path, lambda d: d["files"]["model"].__setitem__("path", given))
            err = io.StringIO()
            assert main(["verify", str(path)], out=io.StringIO(), err=err) == 2, given
            assert code in err.getvalue(), err.getvalue()
        # a model named like one is read wherever it lies; a file of another name only inside the
        # certificate's tree, the current directory's or a --root
        path.write_text(original)
        assert verify(path).ok
        model = path.parent.parent / "plane.nnm"
        (path.parent.parent / "plane.txt").write_bytes(model.read_bytes())
        _edit(path, lambda d: d["files"]["model"].__setitem__("path", "../plane.txt"))
        err = io.StringIO()
        assert main(["verify", str(path)], out=io.StringIO(), err=err) == 2 and "E505" in err.getvalue()
        assert main(["verify", str(path), "--root", str(path.parent.parent)], out=io.StringIO(),
                    err=io.StringIO()) in (0, 1)
        assert verify(path, roots=[path.parent.parent]).ok
    finally:
        path.write_text(original)


def test_a_device_inside_the_root_is_not_read(certificates, monkeypatch):
    path = certificates["exhaustive"]
    original = path.read_text()
    monkeypatch.chdir(path.parent.parent)
    fifo = path.parent.parent / "model.fifo"
    os.mkfifo(fifo)
    try:
        _edit(path, lambda d: d["files"]["model"].__setitem__("path", "../model.fifo"))
        err = io.StringIO()
        assert main(["verify", str(path)], out=io.StringIO(), err=err) == 2
        assert "not a regular file" in err.getvalue()
    finally:
        path.write_text(original)
        fifo.unlink()


@pytest.mark.parametrize("arrays", [
    {}, {"controller": np.zeros((1,))}, "not a zip",
    "extra",
])
def test_a_malformed_controller_file_is_a_diagnostic(certificates, monkeypatch, arrays, tmp_path):
    path = certificates["exhaustive"]
    monkeypatch.chdir(path.parent.parent)
    ctrl = path.parent / CONTROLLER_FILE
    saved, original = ctrl.read_bytes(), path.read_text()
    try:
        if arrays == "not a zip":
            ctrl.write_bytes(b"hello")
        elif arrays == "extra":
            with np.load(io.BytesIO(saved)) as z:
                content = {k: z[k] for k in z.files}
            content["payload"] = np.zeros(3)
            np.savez(ctrl, **content)
        else:
            np.savez(ctrl, **arrays)
        _edit(path, lambda d: d["files"]["controller"].__setitem__("sha256", sha256(ctrl)))
        err = io.StringIO()
        assert main(["verify", str(path)], out=io.StringIO(), err=err) == 2
        assert "E503" in err.getvalue() and "Traceback" not in err.getvalue()
    finally:
        ctrl.write_bytes(saved)
        path.write_text(original)


def test_a_removed_expert_entry_is_rejected(tmp_path, monkeypatch):
    """A guided run that read expert data names that file; removing the entry fails verify."""
    monkeypatch.chdir(tmp_path)
    path = _toy(tmp_path, mode="guided")
    data = json.loads(path.read_text())
    assert data["synthesis"]["settings"]["expert"] is None and "expert" not in data["files"]
    data["synthesis"]["settings"]["expert"] = "expert.csv"
    path.write_text(json.dumps(data))
    result = verify(path)
    assert not result.ok and any("expert" in c.detail for c in result.failures)


@pytest.mark.parametrize("edit, code", [
    (lambda d: d["interval"].__setitem__("refine", 0), "E504"),
    (lambda d: d["files"]["model"].__setitem__("path", None), "E504"),
    (lambda d: d["files"]["spec"].__setitem__("path", 12), "E504"),
    (lambda d: d["files"].__setitem__("model", "plane.nnm"), "E504"),
    (lambda d: d.__setitem__("monte_carlo", None), "E504"),
    (lambda d: d["monte_carlo"].__setitem__("samples", -1), "E504"),
    (lambda d: d.__setitem__("v_avg", "0.9"), "E504"),
    (lambda d: d.__setitem__("schema_version", True), "E502"),
])
def test_malformed_certificates_are_located_errors(certificates, monkeypatch, edit, code):
    """The fuzzing campaign's malformed certificates (a path that is a number or null, refine 0, ...)
    ended in internal errors; each is now an input error that names the key."""
    path = certificates["exhaustive"]
    monkeypatch.chdir(path.parent.parent)
    original = path.read_text()
    try:
        data = json.loads(original)
        edit(data)
        path.write_text(json.dumps(data, indent=2))
        err = io.StringIO()
        assert main(["verify", str(path)], out=io.StringIO(), err=err) == 2
        assert f"error[{code}]" in err.getvalue() and "Traceback" not in err.getvalue()
        for command in (["report", str(path), "--markdown"],
                        ["export", "plane.nnm", "reach.ltl", "--controller", str(path), "-o", "x.drn"]):
            err = io.StringIO()
            assert main(command, out=io.StringIO(), err=err) == 2, command
            assert "error[E5" in err.getvalue()
    finally:
        path.write_text(original)
