"""Certificates: the schema, atomic files, the verdicts, and ``verify`` against tampering."""

from __future__ import annotations

import io
import json
import math
import shutil

import numpy as np
import pytest

from nnsynth_spec import Diagnostic, load_model, load_spec
from nnsynth_spec.abstraction import refined
from nnsynth_spec.certificate import CERTIFICATE_FILE, CONTROLLER_FILE, certify, write
from nnsynth_spec.cli import main
from nnsynth_spec.engine import synthesize
from nnsynth_spec.synthesis import Outcome
from nnsynth_spec.verify import verify

from .conftest import MODELS
from .test_engine import PLANE

SPEC = ("region goal = x1 in [2, 3] & x2 in [1, 3]\nregion obst = x1 in [1, 2] & x2 in [0, 1]\n"
        "init !goal & !obst\nrequire !obst U[0,3] goal\nprobability >= {p}\n")


def toy_certificate(folder, *, refine: int, samples: int, seed: int):
    """A certificate of the 2-d toy written into folder/out, with its model and spec files there."""
    mp, sp = folder / "plane.nnm", folder / "reach.ltl"
    mp.write_text(PLANE.format(cutoff="cutoff probability 0.01"))
    sp.write_text(SPEC.format(p=0.2))
    model = load_model(mp)
    spec = load_spec(sp, model)
    model, spec = refined(model, spec, refine)  # the controller lives on the refined grid
    cert = certify(Outcome(model, spec, synthesize(model, spec), refine=refine), samples=samples, seed=seed)
    return write(cert, folder / "out", mp, sp), cert, mp, sp


@pytest.fixture(scope="module")
def _master(tmp_path_factory):
    """The toy's certificate, synthesised and certified once for the module."""
    folder = tmp_path_factory.mktemp("master")
    return folder, toy_certificate(folder, refine=2, samples=2000, seed=5)[1]


@pytest.fixture
def written(_master, tmp_path, monkeypatch):
    """A copy of the master certificate's folder (model, spec, out/) for a test to edit: its files
    name each other relative to it."""
    folder, cert = _master
    shutil.copytree(folder, tmp_path, dirs_exist_ok=True)
    monkeypatch.chdir(tmp_path)  # verify reads files below the current folder or the certificate's
    return tmp_path / "out" / CERTIFICATE_FILE, cert, tmp_path / "plane.nnm", tmp_path / "reach.ltl"


def test_schema_has_the_documented_keys(written):
    path, cert, _, _ = written
    data = json.loads(path.read_text())
    assert data["schema"] == "nnsynth-certificate" and data["schema_version"] == 6
    assert {"v_avg", "margin", "interval", "monte_carlo", "verdict", "files", "tool", "system",
            "synthesis", "threshold", "expected_cost"} <= set(data)
    assert data["expected_cost"] is None  # the model declares no cost
    assert {"lambda", "horizon", "measure", "lipschitz_f", "l_tau", "value", "holds"} <= set(data["margin"])
    assert {"v_lo_avg", "v_lo_min", "holds", "refine", "device"} <= set(data["interval"])
    assert data["interval"]["device"] == "cpu"
    assert {"samples", "successes", "ci_low", "ci_high", "seed"} <= set(data["monte_carlo"])
    assert set(data["files"]) == {"model", "spec", "controller"}
    assert all(len(f["sha256"]) == 64 for f in data["files"].values())
    # no temporary files are left behind
    assert sorted(p.name for p in path.parent.iterdir()) == [CERTIFICATE_FILE, CONTROLLER_FILE]
    with np.load(path.parent / CONTROLLER_FILE) as z:
        assert set(z.files) == {"controller", "layers", "v_init", "v_lo", "init_mask"}


def test_verdicts_follow_their_inputs(written):
    _, cert, _, _ = written
    d = cert.document
    p = d.threshold.probability
    m = d.margin
    assert m.value == pytest.approx(m.cell_diameter * m.horizon * m.measure * m.l_tau, rel=1e-12)
    assert m.holds is (d.v_avg >= p + m.value)
    assert d.interval.holds is (d.interval.v_lo_avg >= p)
    assert d.interval.v_lo_avg <= d.v_avg
    assert d.certified is (m.holds or d.interval.holds)
    mc = d.monte_carlo
    assert mc.ci_low <= mc.successes / mc.samples <= mc.ci_high
    assert mc.ci_high >= mc.v_lo_sample_mean


def test_verify_accepts_an_untouched_certificate(written):
    path = written[0]
    result = verify(path)
    assert result.ok, [c.detail for c in result.failures]
    assert result.certified == json.loads(path.read_text())["certified"]
    names = [c.name for c in result.checks]
    for needed in ("file model", "file spec", "file controller", "values", "margin", "interval",
                   "monte_carlo", "verdict"):
        assert needed in names


def _failures(path) -> str:
    result = verify(path)
    assert not result.ok
    return " | ".join(f"{c.name}: {c.detail}" for c in result.failures)


def test_a_changed_controller_entry_is_rejected(written):
    path = written[0]
    ctrl = path.parent / CONTROLLER_FILE
    with np.load(ctrl) as z:
        arrays = {k: z[k] for k in z.files}
    arrays["controller"][0, 0, 0] = (arrays["controller"][0, 0, 0] + 1) % 5
    np.savez_compressed(ctrl, **arrays)
    assert "controller.npz was changed" in _failures(path)
    # with the hash brought up to date, the re-derived values no longer match
    from nnsynth_spec.certificate import sha256

    data = json.loads(path.read_text())
    data["files"]["controller"]["sha256"] = sha256(ctrl)
    path.write_text(json.dumps(data))
    assert "differs from the re-derived V" in _failures(path)


def test_an_edited_model_is_rejected(written):
    path, _, mp, _ = written
    mp.write_text(mp.read_text().replace("0.7 * u", "0.8 * u"))
    assert "plane.nnm was changed since the certificate was written" in _failures(path)


def test_an_edited_value_is_rejected(written):
    path = written[0]
    for key, edit in (("v_avg", lambda d: d.__setitem__("v_avg", d["v_avg"] + 1e-3)),
                      ("interval.v_lo_avg", lambda d: d["interval"].__setitem__("v_lo_avg", 0.99)),
                      ("monte_carlo.successes", lambda d: d["monte_carlo"].__setitem__("successes", 3)),
                      ("margin.l_tau", lambda d: d["margin"].__setitem__("l_tau", 1e-9))):
        original = path.read_text()
        data = json.loads(original)
        edit(data)
        path.write_text(json.dumps(data))
        assert key in _failures(path), key
        path.write_text(original)


def test_an_edited_verdict_is_rejected(written):
    path = written[0]
    data = json.loads(path.read_text())
    data["certified"] = not data["certified"]
    data["verdict"] = "certified" if data["certified"] else "not certified"
    path.write_text(json.dumps(data))
    assert "certified is True in the certificate but False re-derived" in _failures(path) or \
        "certified is False in the certificate but True re-derived" in _failures(path)


def test_a_truncated_certificate_is_a_diagnostic(written):
    path = written[0]
    text = path.read_text()
    path.write_text(text[: len(text) // 2])
    with pytest.raises(Diagnostic) as info:
        verify(path)
    d = info.value
    assert d.code == "E501" and "not valid JSON" in d.message and d.line is not None and d.column is not None
    err = io.StringIO()
    assert main(["verify", str(path)], out=io.StringIO(), err=err) == 2
    assert "E501" in err.getvalue() and "Traceback" not in err.getvalue()


def test_a_foreign_json_is_a_diagnostic(tmp_path):
    path = tmp_path / "c.json"
    path.write_text('{"hello": 1}')
    with pytest.raises(Diagnostic, match="not an nnsynth certificate"):
        verify(path)


def test_a_moved_file_is_named(written):
    path, _, _, sp = written
    shutil.move(sp, sp.with_suffix(".bak"))
    assert "reach.ltl is missing" in _failures(path)


def test_cli_run_writes_and_verify_reads(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    out, err = io.StringIO(), io.StringIO()
    mp, sp = tmp_path / "plane.nnm", tmp_path / "reach.ltl"
    mp.write_text(PLANE.format(cutoff="cutoff probability 0.01"))
    sp.write_text(SPEC.format(p=0.2))
    folder = tmp_path / "cert"
    code = main([str(mp), str(sp), "--exhaustive", "--out", str(folder), "--mc", "1000", "--json"], out=out, err=err)
    summary = json.loads(out.getvalue())
    assert code == (0 if summary["certified"] else 1)
    assert summary["certificate"] == str(folder / CERTIFICATE_FILE)
    assert {"verdict", "v_lo_avg", "margin", "monte_carlo", "interval"} <= set(summary)
    out2 = io.StringIO()
    assert main(["verify", str(folder / CERTIFICATE_FILE)], out=out2, err=err) == code
    assert "verified: " in out2.getvalue()
    # a threshold the bound cannot meet: not certified, exit 1, and verify agrees
    sp.write_text(SPEC.format(p=0.99))
    assert main([str(mp), str(sp), "--exhaustive", "--out", str(folder), "--mc", "200", "--refine", "1"],
                out=io.StringIO(), err=err) == 1  # (on the model's grid: auto would refine it to the cell budget)
    out3 = io.StringIO()
    assert main(["verify", str(folder / CERTIFICATE_FILE)], out=out3, err=err) == 1
    assert "verified: not certified" in out3.getvalue()


def test_robot_margin_parts_and_needed_grid():
    model = load_model(MODELS / "robot2d" / "robot2d.nnm")
    spec = load_spec(MODELS / "robot2d" / "reach-avoid.ltl", model)
    from nnsynth_spec.margin import margin
    from nnsynth_spec.verdicts import margin_section

    mg = margin(model, spec.horizon)
    s = margin_section(mg, 0.98, 0.9, model, False, 0.0)
    lam_needed = 0.08 / (16 * 400 * mg.l_tau)
    assert s.needed_lambda == pytest.approx(lam_needed, rel=1e-12)
    assert s.needed_cells == pytest.approx(1600 * (math.sqrt(0.5) / lam_needed) ** 2, rel=1e-9)
    assert not s.holds and s.vacuous and "vacuous" in s.reason
    # a declared L_f below the sound bound is refuted: ς uses the bound, and the verdict cannot change
    refuted = margin_section(margin(model, spec.horizon, 1e-7), 0.98, 0.9, model, False, 0.0)
    assert refuted.lipschitz_declared == 1e-7 and refuted.lipschitz_f == mg.lipschitz_f
    assert not refuted.holds and "below the sound bound" in refuted.reason
    assert refuted.lipschitz_source.startswith("derived")
    # a larger one is a Lipschitz constant too: used, and still sound
    larger = margin_section(margin(model, spec.horizon, 10 * mg.lipschitz_f), 0.98, 0.9, model, False, 0.0)
    assert larger.lipschitz_f == 10 * mg.lipschitz_f and larger.sound and larger.lipschitz_source == "declared"


# a spec of depth 0 (no temporal operator): decided at x_0, no input ever applied (docs/semantics.md,
# "Horizon 0"). Cells [0,1] .. [3,4]; goal = [1.5, 3] holds [2, 3] and half of [1, 2], which is
# adversarially 0; so V = V_lo = (0, 0, 1, 0), and the Monte Carlo's share of init's points is 3/8
DEPTH_0_MODEL = ("model tiny\nstate x in [0, 4] step 1\ninput u in [-1, 1] step 1\ndynamics { x' = x + u }\n"
                 "noise gaussian std 0.5\ncost 1\n")
DEPTH_0_SPEC = "region goal = x in [1.5, 3]\nrequire {formula}\nprobability >= 0.2\n"


@pytest.mark.parametrize("mode", ["exhaustive", "guided"])
@pytest.mark.parametrize("formula, v", [("goal", [0, 0, 1, 0]), ("true", [1, 1, 1, 1]), ("!goal", [1, 0, 0, 1])])
def test_a_spec_decided_at_x0_runs_end_to_end(tmp_path, monkeypatch, mode, formula, v):
    """Before, the guided mode failed ("need at least one array to concatenate") and verify refused
    every such certificate (E504: system.horizon 0 below 1)."""
    monkeypatch.chdir(tmp_path)
    (tmp_path / "tiny.nnm").write_text(DEPTH_0_MODEL)
    (tmp_path / "d0.ltl").write_text(DEPTH_0_SPEC.format(formula=formula))
    out, err = io.StringIO(), io.StringIO()
    report = [] if (mode, formula) == ("exhaustive", "goal") else ["--no-report"]
    code = main(["tiny.nnm", "d0.ltl", "--mode", mode, "--mc", "2000", "-o", "out", "--json", *report],
                out=out, err=err)
    assert code == 0, err.getvalue()
    s = json.loads(out.getvalue())
    assert s["horizon"] == 0 and s["certified"] and s["margin"]["value"] == 0
    assert s["v_avg"] == s["v_lo_avg"] == pytest.approx(np.mean(v))
    mc = s["monte_carlo"]
    assert mc["ci_low"] <= {"goal": 3 / 8, "true": 1.0, "!goal": 5 / 8}[formula] <= mc["ci_high"]
    assert s["expected_cost"]["j_avg"] == s["expected_cost"]["mc_mean"] == 0.0  # no step is paid
    with np.load(tmp_path / "out" / CONTROLLER_FILE) as z:
        assert z["controller"].shape[0] == 0 and z["controller"].shape[2] == 4
        assert z["v_init"].tolist() == z["v_lo"].tolist() == v
    assert main(["verify", "out/certificate.json"], out=io.StringIO(), err=err) == 0, err.getvalue()
    assert main(["report", "out/certificate.json", "--markdown"], out=io.StringIO(), err=err) == 0, err.getvalue()
    if not report:
        assert (tmp_path / "out" / "report.html").is_file()
