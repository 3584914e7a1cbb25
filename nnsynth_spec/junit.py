"""JUnit XML of a run's verdicts and of a verification's checks, for CI systems that show test
reports.

A run (:func:`run_junit`, from the typed certificate): one ``testsuite`` with one ``testcase`` per
verdict — Theorem 1's margin, the sound interval bound, Monte Carlo's consistency with the bound,
and the overall certification — each carrying its reason. A verdict that fails is a ``failure``,
unless the controller is certified by the other verdict: then the case is ``skipped`` with the
reason (it did not hold, and was not needed). ``verify --junit`` (:func:`verify_junit`): one case per
check, and the re-derived verdict. A run that stopped on bad input or an internal error is a single
``error`` case.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:  # pragma: no cover
    from .document import Document
    from .verify import Verification


def _case(suite: ET.Element, classname: str, name: str, seconds: float, *, failure: str | None = None,
          skipped: str | None = None, error: str | None = None, detail: str = "") -> None:
    case = ET.SubElement(suite, "testcase", classname=classname, name=name, time=f"{max(0.0, seconds):.3f}")
    if failure is not None:
        ET.SubElement(case, "failure", message=failure, type="NotCertified").text = detail or failure
    elif skipped is not None:
        ET.SubElement(case, "skipped", message=skipped)
    elif error is not None:
        ET.SubElement(case, "error", message=error, type="RunError").text = detail or error
    if detail and failure is None and error is None:
        ET.SubElement(case, "system-out").text = detail


def _document(suite: ET.Element, seconds: float | None = None) -> str:
    cases = suite.findall("testcase")
    suite.set("tests", str(len(cases)))
    suite.set("failures", str(sum(c.find("failure") is not None for c in cases)))
    suite.set("errors", str(sum(c.find("error") is not None for c in cases)))
    suite.set("skipped", str(sum(c.find("skipped") is not None for c in cases)))
    total = seconds if seconds is not None else sum(float(c.get("time", 0)) for c in cases)
    suite.set("time", f"{total:.3f}")
    root = ET.Element("testsuites")
    root.append(suite)
    ET.indent(root)
    return '<?xml version="1.0" encoding="UTF-8"?>\n' + ET.tostring(root, encoding="unicode") + "\n"


def _classname(model: str, spec: str) -> str:
    return f"nnsynth.{Path(model).stem}.{Path(spec).stem}"


def run_junit(document: "Document", model: str, spec: str, seconds: float) -> str:
    """The verdicts of a finished run: its certificate's ``document``; ``seconds`` the whole run's."""
    cls = _classname(model, spec)
    suite = ET.Element("testsuite", name=f"nnsynth {Path(model).name} {Path(spec).name}")
    certified = document.certified
    for name, verdict, reason, took in (
            ("margin (Theorem 1)", document.margin.holds, document.margin.reason, document.margin.seconds),
            ("sound interval bound", document.interval.holds, document.interval.reason, document.interval.seconds)):
        if verdict:
            _case(suite, cls, name, took, detail=reason)
        elif certified:
            _case(suite, cls, name, took, skipped=f"did not hold, not needed: {reason}")
        else:
            _case(suite, cls, name, took, failure=reason)
    mc = document.monte_carlo
    if mc.samples:
        from .verdicts import monte_carlo_alarms

        alarms = dict(monte_carlo_alarms(document))
        seen = (f"{mc.successes} of {mc.samples} trajectories: [{mc.ci_low:.4f}, {mc.ci_high:.4f}] "
                f"at {100 * mc.confidence:.0f}%")
        if "unsound" in alarms:
            _case(suite, cls, "Monte Carlo consistency", mc.seconds, failure=alarms["unsound"], detail=seen)
        else:
            _case(suite, cls, "Monte Carlo consistency", mc.seconds,
                  detail=f"{seen}, not below the bound's {mc.v_lo_sample_mean:.4f}")
        # the abstraction's V against the continuous loop: a failure when nothing else certifies
        if "overclaims" not in alarms:
            _case(suite, cls, "V_avg against Monte Carlo", 0.0, detail=f"{seen}, not below V_avg {document.v_avg:.4f}")
        elif certified:
            _case(suite, cls, "V_avg against Monte Carlo", 0.0,
                  skipped=f"{alarms['overclaims']}; not needed: the certificate rests on the sound bound")
        else:
            _case(suite, cls, "V_avg against Monte Carlo", 0.0, failure=alarms["overclaims"])
    if certified:
        _case(suite, cls, "certified", seconds, detail=document.reason)
    else:
        _case(suite, cls, "certified", seconds, failure=document.reason)
    return _document(suite, seconds)


def verify_junit(verification: "Verification", seconds: float) -> str:
    """``verify --junit``: each check a case (a failed check a failure), then the re-derived verdict."""
    path = verification.path
    cls = f"nnsynth.verify.{path.parent.name or 'certificate'}"
    suite = ET.Element("testsuite", name=f"nnsynth verify {path}")
    for c in verification.checks:
        if c.ok:
            _case(suite, cls, c.name, 0.0, detail=c.detail)
        else:
            _case(suite, cls, c.name, 0.0, failure=c.detail)
    if verification.ok:
        verdict = next((c.detail for c in verification.checks if c.name == "verdict"), "")
        if verification.certified:
            _case(suite, cls, "certified", seconds, detail=verdict)
        else:
            _case(suite, cls, "certified", seconds, failure=verdict or "not certified")
    return _document(suite, seconds)


def error_junit(model: str, spec: str, message: str) -> str:
    """A run that could not finish: one error case with the message."""
    suite = ET.Element("testsuite", name=f"nnsynth {Path(model).name} {Path(spec).name}")
    _case(suite, _classname(model, spec), "run", 0.0, error=message.split("\n", 1)[0] if message else "error",
          detail=message)
    return _document(suite)
