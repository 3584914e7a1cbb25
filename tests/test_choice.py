"""--mode auto (nnsynth_spec/choice.py): the estimates and the rule that picks a mode from them."""

from __future__ import annotations

import pytest

from nnsynth_spec import choice as C
from nnsynth_spec import load_model, load_spec
from nnsynth_spec.engine import Problem
from nnsynth_spec.synthesis import guided_settings, synthesize

from .conftest import MODELS


def _robot():
    model = load_model(MODELS / "robot2d" / "robot2d.nnm")
    spec = load_spec(MODELS / "robot2d" / "reach-avoid.ltl", model)
    return model, spec, Problem(model, spec, "cpu")


def test_the_estimates_follow_the_work():
    model, spec, p = _robot()
    settings = guided_settings(model, {})
    assert settings["expert_rows"] == 1936 and settings["local_actions"] == 10
    seconds, path = C.exhaustive_seconds(p)
    assert path == "contraction" and 0 < seconds < 10  # an estimate from the shapes and fitted rates, not a timing
    one, two = C.guided_seconds(p, {**settings, "iterations": 1}), C.guided_seconds(p, {**settings, "iterations": 2})
    assert 0 < one < two  # every round counted
    assert C.guided_seconds(p, {**settings, "iterations": 1, "local_actions": 5}) < one  # fewer local actions


def test_auto_takes_the_cheaper_with_a_margin_for_the_local_optimum(monkeypatch):
    model, spec, p = _robot()
    settings = guided_settings(model, {})
    c = C.choose(p, settings)
    assert c.chosen == "exhaustive" and c.exhaustive_seconds < c.guided_seconds and "contraction" in c.reason
    guided = C.guided_seconds(p, settings)
    # the guided loop only where it is estimated GUIDED_MARGIN times cheaper
    monkeypatch.setattr(C, "exhaustive_seconds", lambda problem: (1.5 * guided, "contraction"))
    assert C.choose(p, settings).chosen == "exhaustive"
    monkeypatch.setattr(C, "exhaustive_seconds", lambda problem: (2.5 * guided, "contraction"))
    assert C.choose(p, settings).chosen == "guided"
    c = C.choose(p, settings, exhaustive_fits=False)
    assert (c.chosen, c.exhaustive_seconds) == ("guided", None) and "memory budget" in c.reason


@pytest.mark.parametrize("fits", [True, False])
def test_synthesize_auto_runs_the_choice_and_records_it(fits):
    model, spec, p = _robot()
    options = dict(iterations=1, epochs=2, lift_epochs=1, hidden=(8,), local_actions=2)
    result = synthesize(model, spec, "auto", problem=p, exhaustive_fits=fits, **options)
    summary = result.summary()
    assert summary["mode"] == ("exhaustive" if fits else "guided")
    assert summary["mode_choice"]["chosen"] == summary["mode"] and summary["mode_choice"]["requested"] == "auto"
