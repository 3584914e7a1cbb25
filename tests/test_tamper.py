"""A certificate no one can forge: every field, tampered, is rejected by ``verify`` — or is provenance
that no verdict rests on, which the test proves by the verdict staying what it was."""

from __future__ import annotations

import copy
import io
import json
import os
import re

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
    path = re.sub(r"\[\d+\]", "[*]", path)  # PROVENANCE names a key of every list item as [*]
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


# ---------------------------------------------------------------------------------------------
# Nothing a verdict rests on is taken from the certificate


def _rewrite_controller(path, **edits):
    """controller.npz with arrays replaced, and the certificate's digest of it updated (as a forger
    would)."""
    ctrl = path.parent / CONTROLLER_FILE
    with np.load(ctrl) as z:
        arrays = {k: z[k] for k in z.files}
    arrays.update(edits)
    with open(ctrl, "wb") as fh:
        np.savez_compressed(fh, **arrays)
    data = json.loads(path.read_text())
    data["files"]["controller"]["sha256"] = sha256(ctrl)
    path.write_text(json.dumps(data, indent=2))


# one number of each kind a verdict rests on (the field walk above edits every one of them grossly)
VERDICT_NUMBERS = ["v_avg", "interval.v_lo_avg", "margin.value", "monte_carlo.ci_low",
                   "synthesis.refinement.tried[0].v_lo"]


def test_a_verdict_number_edited_by_one_ulp_is_rejected(certificates, monkeypatch):
    """The smallest edit there is (the next float) of a number a verdict rests on, in certificate.json
    or in one cell of controller.npz, fails its check: verify recomputes each with the same
    arithmetic, bit for bit."""
    path = certificates["exhaustive"]
    monkeypatch.chdir(path.parent.parent)
    original, ctrl = path.read_text(), (path.parent / CONTROLLER_FILE).read_bytes()
    data = json.loads(original)
    try:
        for leaf in VERDICT_NUMBERS:
            value = dict(_leaves(data))[leaf]
            assert isinstance(value, float), (leaf, value)
            edited = copy.deepcopy(data)
            _set(edited, leaf, float(np.nextafter(value, np.inf)))
            path.write_text(json.dumps(edited))
            assert _outcome(path)[0] == "rejected", f"{leaf} moved by one ulp was accepted"
        for array in ("v_lo", "v_init"):
            path.write_text(original)
            with np.load(path.parent / CONTROLLER_FILE) as z:
                values = z[array].copy()
            cell = int(np.flatnonzero((values > 0) & (values < 1))[0])
            values.flat[cell] = np.nextafter(values.flat[cell], 1.0)
            _rewrite_controller(path, **{array: values})
            assert _outcome(path)[0] == "rejected", f"controller.npz's {array} moved by one ulp was accepted"
            (path.parent / CONTROLLER_FILE).write_bytes(ctrl)
    finally:
        path.write_text(original)
        (path.parent / CONTROLLER_FILE).write_bytes(ctrl)


def test_a_bound_a_hair_below_p_is_not_certified_by_raising_every_stored_v_lo(tmp_path, monkeypatch):
    """The forgery of the campaign: an honest V_lo avg 5e-13 below p, every stored V_lo raised by
    9e-13 (controller.npz, the interval section, the refinement, the verdict): verify re-derives the
    bound, and its verdict is its own."""
    monkeypatch.chdir(tmp_path)
    (tmp_path / "probe").mkdir()
    probe = json.loads(_toy(tmp_path / "probe", mode="exhaustive").read_text())
    p = probe["interval"]["v_lo_avg"] + 5e-13
    path = _toy(tmp_path, mode="exhaustive", p=p)
    data = json.loads(path.read_text())
    assert not data["certified"] and data["interval"]["v_lo_avg"] < p
    with np.load(path.parent / CONTROLLER_FILE) as z:
        v_lo = z["v_lo"] + 9e-13
    _rewrite_controller(path, v_lo=v_lo)
    data = json.loads(path.read_text())
    for key in ("v_lo_avg", "v_lo_min"):
        data["interval"][key] += 9e-13
    data["synthesis"]["refinement"]["tried"][-1]["v_lo"] += 9e-13
    data["interval"]["holds"] = data["certified"] = True
    data["verdict"] = "certified"
    path.write_text(json.dumps(data, indent=2))
    result = verify(path)
    assert not result.ok and result.certified is False
    assert {"interval values", "interval"} <= {c.name for c in result.failures}


def test_the_refinements_stop_reason_is_checked(certificates, monkeypatch):
    path = certificates["exhaustive"]
    monkeypatch.chdir(path.parent.parent)
    original = path.read_text()
    data = json.loads(original)
    assert data["synthesis"]["refinement"]["stopped_by"] == "--refine"
    try:
        for stop in ("certified" if not data["certified"] else "the memory budget at K = 4 (made up)",
                     "because I said so"):
            edited = copy.deepcopy(data)
            edited["synthesis"]["refinement"]["stopped_by"] = stop
            path.write_text(json.dumps(edited))
            if stop == "because I said so" or not data["certified"]:
                assert _outcome(path)[0] == "rejected", stop
    finally:
        path.write_text(original)


GP_MODEL = ('model m\nstate x in [0, 4] step 1\ninput u in [0, 1] step 1\ndynamics { x\' = x + u }\n'
            'noise gaussian std 0.5\nerror gp "e.csv"\n')


def _gp_data(drift):
    rows = [f"{x},{u},{drift}" for x in (0.5, 1.5, 2.5, 3.5) for u in (0, 1)]
    return "x,u,g_x\n" + "\n".join(rows * 2) + "\n"


def test_a_gp_certificate_of_other_data_is_rejected(tmp_path, monkeypatch):
    """files.error pointing at another CSV (with its own digest) while the model names e.csv: the
    posterior would be rebuilt from data the model does not declare."""
    monkeypatch.chdir(tmp_path)
    (tmp_path / "m.nnm").write_text(GP_MODEL)
    (tmp_path / "e.csv").write_text(_gp_data(-0.4))
    (tmp_path / "other.csv").write_text(_gp_data(0.0))
    (tmp_path / "s.ltl").write_text("region a = x in [3, 4]\nrequire F[0,2] a\nprobability >= 0.5\n")
    code = main(["m.nnm", "s.ltl", "--exhaustive", "--mc", "100", "--no-report", "--quiet", "--out", "o"],
                out=io.StringIO(), err=io.StringIO())
    assert code in (0, 1)
    path = tmp_path / "o" / CERTIFICATE_FILE
    assert verify(path).ok
    data = json.loads(path.read_text())
    data["files"]["error"] = {"path": "../other.csv", "sha256": sha256(tmp_path / "other.csv")}
    path.write_text(json.dumps(data, indent=2))
    result = verify(path)
    assert not result.ok and [c.name for c in result.failures] == ["model error file"]


def test_the_data_files_a_model_names_follow_the_file_rules(certificates, tmp_path, monkeypatch):
    """A model naming a file outside the allowed folders that is no .csv (/etc/shadow, say): verify
    refuses it before the model's checks would open it."""
    path = certificates["exhaustive"]
    monkeypatch.chdir(path.parent.parent)
    original = path.read_text()
    model = path.parent.parent / "plane.nnm"
    text = model.read_text()
    secret = tmp_path / "elsewhere" / "secret"
    secret.parent.mkdir()
    secret.write_text("x,u,g_x\n")
    opened = []
    real_open = type(secret).open

    def watched(self, *args, **kwargs):
        opened.append(os.path.realpath(self))
        return real_open(self, *args, **kwargs)

    try:
        model.write_text(text + f'error gp "{secret}"\n')
        data = json.loads(original)
        data["files"]["model"]["sha256"] = sha256(model)
        path.write_text(json.dumps(data))
        monkeypatch.setattr(type(secret), "open", watched)
        with pytest.raises(Diagnostic) as caught:
            verify(path)
        assert caught.value.code == "E505" and "the model's error file" in str(caught.value)
        assert str(secret) not in opened
    finally:
        monkeypatch.undo()
        model.write_text(text)
        path.write_text(original)
