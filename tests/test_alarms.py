"""Monte Carlo against the abstraction's numbers: the abstraction overclaims when the continuous
loop's interval lies below V_avg, the bound is unsound when it lies below V_lo; each is said in the
console, the JSON, JUnit and the report (verdicts.monte_carlo_alarms)."""

from __future__ import annotations

import dataclasses
import html
import io
import json
import xml.etree.ElementTree as ET

import pytest

from nnsynth_spec.junit import run_junit
from nnsynth_spec.report import Report, to_html, to_markdown
from nnsynth_spec.verdicts import monte_carlo_alarms

from .conftest import inside
from .test_certificate import toy_certificate


@pytest.fixture(scope="module")
def document(tmp_path_factory):
    with inside(tmp_path_factory.mktemp("alarms")) as folder:
        return toy_certificate(folder, refine=1, samples=300, seed=2)[1].document


def _with(doc, *, ci_high, v_avg=None, v_lo=None):
    mc = dataclasses.replace(doc.monte_carlo, ci_low=min(doc.monte_carlo.ci_low, ci_high), ci_high=ci_high,
                             v_lo_sample_mean=doc.monte_carlo.v_lo_sample_mean if v_lo is None else v_lo)
    return dataclasses.replace(doc, monte_carlo=mc, v_avg=doc.v_avg if v_avg is None else v_avg)


def test_no_alarm_when_the_interval_reaches_v_avg_and_v_lo(document):
    ok = _with(document, ci_high=1.0)
    assert monte_carlo_alarms(ok) == []
    assert monte_carlo_alarms(dataclasses.replace(ok, monte_carlo=dataclasses.replace(
        ok.monte_carlo, samples=0, ci_low=None, ci_high=None))) == []


def test_overclaims_and_unsound(document):
    over = _with(document, ci_high=0.5, v_avg=0.9, v_lo=0.1)
    assert [k for k, _ in monte_carlo_alarms(over)] == ["overclaims"]
    unsound = _with(document, ci_high=0.05, v_avg=0.9, v_lo=0.1)
    assert [k for k, _ in monte_carlo_alarms(unsound)] == ["unsound", "overclaims"]
    # JUnit: overclaiming fails the case when nothing certifies, is skipped when the bound certified
    for doc, certified, expect in ((over, False, "failure"), (over, True, "skipped")):
        doc = dataclasses.replace(doc, certified=certified)
        suite = ET.fromstring(run_junit(doc, "m.nnm", "s.ltl", 1.0)).find("testsuite")
        case = suite.find("testcase[@name='V_avg against Monte Carlo']")
        assert case.find(expect) is not None and "overclaims" in case.find(expect).get("message")
    suite = ET.fromstring(run_junit(unsound, "m.nnm", "s.ltl", 1.0)).find("testsuite")
    assert "soundness alarm" in suite.find("testcase[@name='Monte Carlo consistency']/failure").get("message")


def test_the_report_and_the_console_show_the_alarm(document):
    over = _with(document, ci_high=0.5, v_avg=0.9, v_lo=0.1)
    message = monte_carlo_alarms(over)[0][1]
    report = Report("t", "not certified", False, [], [], alarms=[message])
    assert f'<p class="alarm">{html.escape(message)}</p>' in to_html(report)
    assert f"> **ALARM**: {message}" in to_markdown(report)


def test_a_run_whose_abstraction_overclaims_says_so(tmp_path, monkeypatch):
    """A grid too coarse for its noise: the centre abstraction promises what the continuous loop
    does not deliver (the room benchmark's failure, in one dimension)."""
    from nnsynth_spec.cli import main

    monkeypatch.chdir(tmp_path)
    (tmp_path / "drift.nnm").write_text("model drift\nstate x in [0, 4] cells 4\ninput u in [-0.2, 0.2] points 3\n"
                                        "dynamics { x' = x + u + 0.45 }\nnoise gaussian std 0.01\n")
    (tmp_path / "stay.ltl").write_text("region ok = x in [0, 4]\nrequire G[0,6] ok\nprobability >= 0.9\n")
    out = io.StringIO()
    main(["drift.nnm", "stay.ltl", "-e", "-r", "1", "--mc", "2000", "--no-report", "--json"], out=out,
         err=io.StringIO())
    summary = json.loads(out.getvalue())
    assert [a["kind"] for a in summary["alarms"]] == ["overclaims"], summary["monte_carlo"]
    text = io.StringIO()
    main(["drift.nnm", "stay.ltl", "-e", "-r", "1", "--mc", "2000", "--no-report", "-o", "t"], out=text,
         err=io.StringIO())
    assert "ALARM       the Monte Carlo interval" in text.getvalue() and "OVERCLAIMS" in text.getvalue()
