"""What CI jobs meet: JUnit XML, the JSON summary, the example job script, and the pytest plugin."""

from __future__ import annotations

import io
import json
import os
import subprocess
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest

from nnsynth_spec.cli import main

from .conftest import ROOT
from .test_cli import TINY_MODEL, TINY_SPEC

HARD_SPEC = "region goal = x in [3, 4]\nrequire X goal\nprobability >= 0.99\n"


@pytest.fixture
def tiny(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "line.nnm").write_text(TINY_MODEL)
    (tmp_path / "reach.ltl").write_text(TINY_SPEC)
    (tmp_path / "hard.ltl").write_text(HARD_SPEC)
    return tmp_path


def _junit(path: Path) -> ET.Element:
    root = ET.parse(path).getroot()
    assert root.tag == "testsuites"
    suites = root.findall("testsuite")
    assert len(suites) == 1
    suite = suites[0]
    cases = suite.findall("testcase")
    count = lambda tag: sum(c.find(tag) is not None for c in cases)  # noqa: E731
    assert int(suite.get("tests")) == len(cases)
    assert (int(suite.get("failures")), int(suite.get("errors")), int(suite.get("skipped"))) == \
        (count("failure"), count("error"), count("skipped"))
    assert float(suite.get("time")) >= 0
    for c in cases:
        assert c.get("classname") and c.get("name") and float(c.get("time")) >= 0
        assert sum(c.find(t) is not None for t in ("failure", "error", "skipped")) <= 1
    return suite


def test_junit_of_a_certified_and_a_failed_run(tiny):
    out = io.StringIO()
    assert main(["line.nnm", "reach.ltl", "--exhaustive", "--junit", "ok.xml", "--mc", "500", "--json"],
                out=out, err=io.StringIO()) == 0
    suite = _junit(tiny / "ok.xml")
    names = [c.get("name") for c in suite.findall("testcase")]
    assert names == ["margin (Theorem 1)", "sound interval bound", "Monte Carlo consistency",
                     "V_avg against Monte Carlo", "certified"]
    margin = suite.find("testcase[@name='margin (Theorem 1)']")
    assert margin.find("skipped") is not None and "not needed" in margin.find("skipped").get("message")
    assert suite.find("testcase[@name='certified']").find("failure") is None

    assert main(["line.nnm", "hard.ltl", "--exhaustive", "--junit", "bad.xml", "--mc", "500"],
                out=io.StringIO(), err=io.StringIO()) == 1
    suite = _junit(tiny / "bad.xml")
    failed = {c.get("name"): c.find("failure").get("message") for c in suite.findall("testcase")
              if c.find("failure") is not None}
    assert set(failed) == {"margin (Theorem 1)", "sound interval bound", "certified"}
    assert "V_lo avg" in failed["sound interval bound"] and "< p = 0.99" in failed["sound interval bound"]


def test_junit_of_verify(tiny):
    """``verify --junit``: one case per check and the re-derived verdict; a tampered certificate's
    failed checks are failures; one that cannot be read is an error case."""
    assert main(["line.nnm", "reach.ltl", "--exhaustive", "--mc", "300", "--out", "c", "--no-report"],
                out=io.StringIO(), err=io.StringIO()) == 0
    assert main(["verify", "c/certificate.json", "--junit", "v.xml"], out=io.StringIO(), err=io.StringIO()) == 0
    suite = _junit(tiny / "v.xml")
    names = [c.get("name") for c in suite.findall("testcase")]
    assert {"file model", "values", "margin", "interval", "monte_carlo", "verdict"} <= set(names)
    assert names[-1] == "certified" and suite.get("failures") == "0"
    data = json.loads((tiny / "c" / "certificate.json").read_text())
    data["interval"]["v_lo_avg"] = 0.999
    (tiny / "c" / "certificate.json").write_text(json.dumps(data))
    assert main(["verify", "c/certificate.json", "--junit", "v.xml"], out=io.StringIO(), err=io.StringIO()) == 1
    suite = _junit(tiny / "v.xml")
    failed = [c.get("name") for c in suite.findall("testcase") if c.find("failure") is not None]
    assert failed == ["interval"] and "certified" not in [c.get("name") for c in suite.findall("testcase")]
    (tiny / "c" / "certificate.json").write_text("{")
    assert main(["verify", "c/certificate.json", "--junit", "v.xml"], out=io.StringIO(), err=io.StringIO()) == 2
    (case,) = _junit(tiny / "v.xml").findall("testcase")
    assert "E501" in case.find("error").get("message")


def test_junit_of_a_run_that_could_not_finish(tiny):
    (tiny / "broken.ltl").write_text("region goal = x in [3, 4]\nrequire F[0,3] gaol\nprobability >= 0.5\n")
    assert main(["line.nnm", "broken.ltl", "--junit", "err.xml"], out=io.StringIO(), err=io.StringIO()) == 2
    suite = _junit(tiny / "err.xml")
    (case,) = suite.findall("testcase")
    assert case.get("name") == "run" and "gaol" in case.find("error").get("message")


def test_json_summary_keys(tiny):
    out = io.StringIO()
    main(["line.nnm", "reach.ltl", "--exhaustive", "--mc", "300", "--json", "--no-report"], out=out, err=io.StringIO())
    s = json.loads(out.getvalue())
    for key in ("verdict", "certified", "reason", "certificate", "controller", "v_lo_avg", "v_lo_min", "margin",
                "interval", "monte_carlo", "phase_seconds", "total_seconds", "report", "junit"):
        assert key in s, key
    assert s["report"] is None and not (tiny / "nnsynth-out" / "line-reach" / "report.html").exists()
    assert set(s["phase_seconds"]) >= {"parse", "synthesis", "interval_bound", "certificate"}  # stable snake_case keys


def _env() -> dict:
    env = dict(os.environ)
    env["PATH"] = str(Path(sys.executable).parent) + os.pathsep + env.get("PATH", "")
    return env


def test_the_example_ci_script(tiny):
    script = ROOT / "docs" / "examples" / "ci-check.sh"
    ok = subprocess.run(["bash", str(script), "line.nnm", "reach.ltl", "out/ok"], capture_output=True, text=True,
                        env=_env(), cwd=tiny, timeout=300)
    assert ok.returncode == 0, ok.stderr[-3000:]
    assert ok.stdout.startswith("certified: ") and "# line / reach.ltl: **CERTIFIED**" in ok.stdout
    for name in ("certificate.json", "controller.npz", "report.html", "junit.xml", "summary.json", "verify.txt"):
        assert (tiny / "out" / "ok" / name).is_file(), name
    assert "verified: certified" in (tiny / "out" / "ok" / "verify.txt").read_text()
    bad = subprocess.run(["bash", str(script), "line.nnm", "hard.ltl", "out/hard"], capture_output=True, text=True,
                         env=_env(), cwd=tiny, timeout=300)
    assert bad.returncode == 1 and bad.stdout.startswith("not certified: ")
    broken = subprocess.run(["bash", str(script), "line.nnm", "missing.ltl", "out/x"], capture_output=True,
                            text=True, env=_env(), cwd=tiny, timeout=300)
    assert broken.returncode == 2


def test_pytest_plugin_collects_certificates_and_manifest_checks(tiny, pytester):
    # (pytester works in a folder of its own: absolute paths)
    model, certs = str(tiny / "line.nnm"), tiny / "certs"
    assert main([model, str(tiny / "reach.ltl"), "--exhaustive", "--mc", "300", "--out", str(certs / "good"),
                 "--no-report"], out=io.StringIO(), err=io.StringIO()) == 0
    assert main([model, str(tiny / "hard.ltl"), "--exhaustive", "--mc", "300", "--out", str(certs / "weak"),
                 "--no-report"], out=io.StringIO(), err=io.StringIO()) == 1
    # a tampered one: the value no longer re-derives
    tampered = tiny / "certs" / "weak" / "certificate.json"
    (tiny / "certs" / "bad").mkdir()
    data = json.loads((tiny / "certs" / "good" / "certificate.json").read_text())
    data["v_avg"] = 0.123
    data["files"] = {k: dict(v, path=str(Path("..") / "good" / v["path"]) if k == "controller" else v["path"])
                     for k, v in data["files"].items()}
    (tiny / "certs" / "bad" / "certificate.json").write_text(json.dumps(data))
    (tiny / "certs" / "nnsynth.toml").write_text(
        '[[check]]\nmodel = "../line.nnm"\nspec = "../reach.ltl"\nmode = "exhaustive"\nmc = 300\nname = "reach"\n\n'
        '[[check]]\nmodel = "../line.nnm"\nspec = "../hard.ltl"\nmode = "exhaustive"\nmc = 300\n')
    assert tampered.is_file()
    result = pytester.runpytest("-p", "no:cacheprovider", "--nnsynth", str(tiny / "certs"), "-q")
    result.assert_outcomes(passed=2, failed=3)
    text = result.stdout.str()
    assert "verification failed: v_avg: v_avg is 0.123 in the certificate" in text
    assert "verified, but not certified" in text
    assert "line.nnm / ../hard.ltl: not certified: neither holds" in text or "hard.ltl: not certified" in text
    selected = pytester.runpytest("-p", "no:cacheprovider", "--nnsynth", str(tiny / "certs"), "-q", "-k", "reach")
    selected.assert_outcomes(passed=1)
    # collected by pytest itself: --collect-only lists the items, and a node id selects one
    listed = pytester.runpytest("-p", "no:cacheprovider", "--nnsynth", str(tiny / "certs"), "--collect-only", "-q")
    ids = [line for line in listed.stdout.lines if "::" in line]
    assert len(ids) == 5, listed.stdout.str()
    assert sum(i.endswith("certificate.json::verify") for i in ids) == 3
    assert any(i.endswith("nnsynth.toml::check[reach]") for i in ids)
    one = pytester.runpytest("-p", "no:cacheprovider", "--nnsynth", str(tiny / "certs"), "-q",
                             str(tiny / "certs" / "good" / "certificate.json") + "::verify")
    one.assert_outcomes(passed=1)
    check = pytester.runpytest("-p", "no:cacheprovider", "--nnsynth", str(tiny / "certs"), "-q",
                               str(tiny / "certs" / "nnsynth.toml") + "::check[reach]")
    check.assert_outcomes(passed=1)


def test_pytest_plugin_rejects_a_bad_manifest(tiny, pytester):
    (tiny / "m").mkdir()
    (tiny / "m" / "nnsynth.toml").write_text('[[check]]\nmodel = "x.nnm"\nspecs = "y.ltl"\n')
    result = pytester.runpytest("-p", "no:cacheprovider", "--nnsynth", str(tiny / "m"))
    assert result.ret != 0
    assert "unknown keys specs" in result.stderr.str() + result.stdout.str()
