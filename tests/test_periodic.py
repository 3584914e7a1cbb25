"""Periodic state dimensions (docs/language.md, "Periodic states"): the wrapped kernel against scipy's
quadrature, the interval bound through the wrap, no box boundary along them, the contraction and
gather paths, the Monte Carlo's reduction, regions across the wrap, and the language."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import integrate, stats

from nnsynth_spec import Diagnostic, model_from_text, spec_from_text
from nnsynth_spec.bound import interval_bound
from nnsynth_spec.engine import _Run, synthesize
from nnsynth_spec.model import format_model
from nnsynth_spec.montecarlo import rollout, simulate, wrapped
from nnsynth_spec.product_abstraction import build_abstraction

RING = """model ring
state th in [0, 1] cells 4 periodic
input u in [-0.5, 0.5] points 3
dynamics {{ th' = {f} }}
noise gaussian std {std}
cutoff radius {r}
"""
ONE_STEP = "region a = th in [0.5, 0.75]\nhorizon 1\ninit !a\nrequire F[0,1] a\nprobability >= 0.1\n"


def _wrapped_mass(mean: float, std: float, r: float, lo: float, hi: float, period: float = 1.0) -> float:
    """The mass a periodic cell [lo, hi] receives: every turn of it whose interior meets the radius."""
    total = 0.0
    for k in range(-20, 21):
        a, b = lo + k * period, hi + k * period
        if a < mean + r and b > mean - r:
            total += integrate.quad(lambda y: stats.norm.pdf(y, mean, std), a, b, epsabs=1e-15, epsrel=1e-13)[0]
    return total


@pytest.mark.parametrize("std, r", [(0.05, 0.4), (0.3, 1.2), (0.8, 3.0)])  # within one cell .. round thrice
def test_the_wrapped_kernel_is_the_brute_force_one(std, r):
    model = model_from_text(RING.format(f="th + u", std=std, r=r))
    spec = spec_from_text(ONE_STEP, model)
    result = synthesize(model, spec, "exhaustive")
    for q in (0, 1, 3):
        centre = (q + 0.5) / 4
        best = max(_wrapped_mass(centre + u, std, min(r, 8.3 * std), 0.5, 0.75) for u in (-0.5, 0.0, 0.5))
        assert result.v_init[q] == pytest.approx(best, abs=1e-9)
    assert result.max_outside_mass == 0.0  # nothing leaves the box along a periodic dimension


def test_the_interval_bound_holds_through_the_wrap():
    # a nonlinear map whose images of the cells cross the period's ends
    model = model_from_text(RING.format(f="th + 0.3 * sin(6.283185307179586 * th) + u", std=0.1, r=0.5))
    spec = spec_from_text(ONE_STEP, model)
    ab = build_abstraction(model, spec)
    result = synthesize(model, spec, "exhaustive")
    v_lo, _ = interval_bound(ab, result.controller)
    us = np.array([-0.5, 0.0, 0.5])
    f = model.dynamics_numpy()
    for q in (0, 1, 3):
        u = us[result.controller[0][0, q]]
        for x in np.linspace(q / 4, (q + 1) / 4, 9):
            mean = float(f(np.array([[x]]), np.array([[u]]))[0, 0])
            assert v_lo[q] <= _wrapped_mass(mean, 0.1, 0.5, 0.5, 0.75) + 1e-12
        assert v_lo[q] > 0  # and not vacuous: the wrap is bounded, not given up


PLANE = """model car
state x in [0, 4] cells 8
state th in [-pi, pi] cells 12 periodic
input v in [0, 1] points 3
input w in [-1, 1] points 5
dynamics {
  x' = x + 0.5 * v * cos(th)
  th' = th + w
}
noise gaussian std [0.1, 0.2]
"""
PLANE_SPEC = ("region goal = x in [3, 4]\nhorizon 5\ninit !goal\nrequire F[0,5] goal\nprobability >= 0.5\n")


def test_the_contraction_and_the_gather_paths_agree_on_a_periodic_model(monkeypatch):
    model = model_from_text(PLANE)
    spec = spec_from_text(PLANE_SPEC, model)
    contracted = synthesize(model, spec, "exhaustive")
    assert contracted.kernel_path == "contraction"
    monkeypatch.setattr(_Run, "_contraction_fits", lambda self: False)
    gathered = synthesize(model, spec, "exhaustive")
    assert gathered.v_init == pytest.approx(contracted.v_init, abs=1e-12)
    # a car facing away (th near ±pi) turns round: the best action differs from one facing the goal
    assert contracted.v_avg > 0.3


def test_monte_carlo_reduces_the_angle_and_agrees_with_the_bound():
    model = model_from_text(PLANE)
    spec = spec_from_text(PLANE_SPEC, model)
    ab = build_abstraction(model, spec)
    result = synthesize(model, spec, "exhaustive")
    v_lo, _ = interval_bound(ab, result.controller)
    mc = simulate(model, spec, ab.automaton, ab.product.layers, result.controller, ab.init_mask, samples=4000,
                  seed=0, v_lo=v_lo)  # raises when its interval lies below the bound
    assert mc.ci_high >= float(v_lo[ab.init_mask].mean())
    turn = tuple(np.full_like(c, 4) for c in result.controller)  # v = 0, w = +1: turning on the spot
    ro = rollout(model, spec, ab.automaton, ab.product.layers, turn, None, samples=200,
                 rng=np.random.default_rng(1), x0=np.tile([0.5, 3.1], (200, 1)))
    th = ro.x[:, :, 1]
    assert np.all((th >= -np.pi) & (th < np.pi))
    gone = np.flatnonzero(ro.left_at >= 0)  # only across x's ends: the angle never leaves
    x_out = ro.x[gone, ro.left_at[gone], 0]
    assert np.all((x_out < 0) | (x_out > 4))
    assert np.any(th[:, 1] < 0)  # some turned past pi and came back at -pi


def test_wrapping_reduces_only_the_periodic_dimensions():
    model = model_from_text(PLANE)
    x = wrapped(model, np.array([[5.0, 3 * np.pi / 2], [-1.0, -7.0], [2.0, np.pi]]))
    assert x[:, 0].tolist() == [5.0, -1.0, 2.0]
    assert x[:, 1] == pytest.approx([-np.pi / 2, -7.0 + 2 * np.pi, -np.pi])


def test_a_region_across_the_wrap_is_two_regions():
    model = model_from_text(PLANE)
    spec = spec_from_text("region back_a = th in [2.5, 3.15]\nregion back_b = th in [-3.15, -2.5]\nhorizon 1\n"
                          "require F[0,1] (back_a | back_b)\nprobability >= 0.5\n", model)
    ab = build_abstraction(model, spec)
    th_cell = np.arange(ab.n_cells) % 12
    either = (ab.labelling.inside & 3) != 0
    partial = (ab.labelling.partial & 3) != 0
    assert set(th_cell[either].tolist()) == {0, 11}  # [-pi, -2.618] and [2.618, pi]
    assert set(th_cell[partial].tolist()) == {1, 10}  # the cut cells beside them
    with pytest.raises(Diagnostic) as info:  # the interval written across the ends: the hint says how
        spec_from_text("region back = th in [2.5, -2.5]\nrequire F[0,1] back\nprobability >= 0.5\n", model)
    assert info.value.code == "E305" and "two regions" in (info.value.hint or "")


def test_periodic_in_the_language():
    model = model_from_text(PLANE)
    assert model.periodic == (False, True)
    text = format_model(model)
    assert "cells 12 periodic" in text and model_from_text(text).periodic == (False, True)
    assert model.with_cells([4, 6]).periodic == (False, True)
    with pytest.raises(Diagnostic) as info:
        model_from_text(PLANE.replace("input w in [-1, 1] points 5", "input w in [-1, 1] points 5 periodic"))
    assert info.value.code == "E239" and info.value.line == 5
    with pytest.raises(Diagnostic) as bad:
        model_from_text(PLANE.replace("cells 12 periodic", "periodic cells 12"))
    assert bad.value.code == "E101"


def test_a_periodic_dimension_only_adds_to_the_bound():
    # the same model without `periodic` loses the mass beyond the heading's ends; with it nothing is
    # lost there, so its bound is at least as high in every cell (and as positive where that one is)
    model = model_from_text(PLANE)
    flat = model_from_text(PLANE.replace(" periodic", ""))
    spec = spec_from_text(PLANE_SPEC, model)
    flat_spec = spec_from_text(PLANE_SPEC, flat)
    result = synthesize(flat, flat_spec, "exhaustive")
    v_lo, _ = interval_bound(build_abstraction(model, spec), result.controller)
    v_flat, _ = interval_bound(build_abstraction(flat, flat_spec), result.controller)
    assert np.all(v_lo >= v_flat - 1e-12) and v_flat.max() > 0.3
