"""Monte Carlo: the Clopper–Pearson interval, initial states in init, and the loud failures."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats

from nnsynth_spec import model_from_text, spec_from_text
from nnsynth_spec.abstraction import UniformGrid
from nnsynth_spec.bound import Abstraction
from nnsynth_spec.engine import synthesize
from nnsynth_spec.montecarlo import MonteCarloInconsistent, clopper_pearson, initial_states, simulate

from .test_engine import LINE, PLANE


@pytest.mark.parametrize("k, n", [(0, 10), (10, 10), (3, 10), (981, 1000), (5000, 10000)])
def test_clopper_pearson_is_scipys_exact_interval(k, n):
    ci = stats.binomtest(k, n).proportion_ci(confidence_level=0.99, method="exact")
    assert clopper_pearson(k, n) == pytest.approx((ci.low, ci.high), abs=1e-12)


def test_initial_states_lie_in_init():
    model = model_from_text(PLANE.format(cutoff=""))
    spec = spec_from_text("region a = x1 + x2 <= 1.5\nregion b = x2 in [2, 3]\ninit a & !b\n"
                          "require F[0,2] b\nprobability >= 0.5\n", model)
    ab = Abstraction.build(model, spec)
    x = initial_states(model, spec, UniformGrid.of(model), ab.init_mask, 3000, np.random.default_rng(0))
    assert x.shape == (3000, 2)
    assert np.all(x[:, 0] + x[:, 1] <= 1.5) and not np.any((x[:, 1] >= 2) & (x[:, 1] <= 3))
    assert x[:, 0].min() < 0.2 and x[:, 0].max() > 1.3  # spread over the init set


def _line():
    model = model_from_text(LINE.format(cutoff="cutoff probability 1e-6"))
    spec = spec_from_text("region a = x in [3, 4]\nrequire F[0,3] a\nprobability >= 0.5\n", model)
    return model, spec, Abstraction.build(model, spec), synthesize(model, spec)


def test_same_seed_same_run():
    model, spec, ab, r = _line()
    runs = [simulate(model, spec, ab.automaton, ab.product.layers, r.controller, ab.init_mask, samples=500, seed=4)
            for _ in range(2)]
    assert runs[0].successes == runs[1].successes and runs[0].samples == 500


def test_an_interval_below_the_bound_fails_loudly():
    model, spec, ab, r = _line()
    with pytest.raises(MonteCarloInconsistent, match="lies below the sound bound"):
        simulate(model, spec, ab.automaton, ab.product.layers, r.controller, ab.init_mask, samples=500, seed=4,
                 v_lo=np.ones(ab.n_cells))


def test_leaving_the_box_fails_unless_already_accepted():
    # x' = x + 3: from [0, 1] the next state leaves [0, 4] only from x > 1; "F[0,1] a" with a = [0, 1]
    # is accepted at x_0 in a, before leaving
    model = model_from_text("model jump\nstate x in [0, 4] step 1\ninput u in [0, 1] step 1\n"
                            "dynamics { x' = x + 3 + u }\nnoise gaussian std 0.01\n")
    spec = spec_from_text("region a = x in [0, 1]\nregion b = x in [1, 4]\nrequire F[0,1] a | G[0,1] b\n"
                          "probability >= 0.5\n", model)
    ab = Abstraction.build(model, spec)
    r = synthesize(model, spec)
    mc = simulate(model, spec, ab.automaton, ab.product.layers, r.controller, ab.init_mask, samples=4000, seed=0)
    # x_0 in [0, 1): accepted at once (a); x_0 in [1, 4]: b holds at x_0 but x_1 = x_0 + 3 (+ u) > 4 leaves
    # the box before G[0,1] b is decided: failure. So the rate is the share of [0, 1] in [0, 4]
    assert mc.ci_low <= 0.25 <= mc.ci_high


def test_batches_each_draw_their_own_stream_the_first_the_seeds():
    """A run of at most one batch is the seed's own stream (the rollout from default_rng(seed)); a
    longer run is its batches, batch b from default_rng([seed, b]), summed."""
    from nnsynth_spec.montecarlo import batch_sizes, rollout, simulate_batch

    model, spec, ab, r = _line()
    args = (model, spec, ab.automaton, ab.product.layers, r.controller, ab.init_mask)
    one = simulate(*args, samples=400, seed=9)
    ro = rollout(*args, samples=400, rng=np.random.default_rng(9))
    assert one.successes == int(ro.satisfied(ab.automaton).sum())
    assert batch_sizes(2500, 1000) == [1000, 1000, 500] and batch_sizes(1000, 1000) == [1000]
    v_lo = np.full(ab.n_cells, 0.1)
    whole = simulate(*args, samples=2500, seed=9, batch=1000, v_lo=v_lo)
    parts = [simulate_batch(*args, samples=n, seed=9, b=b, v_lo=v_lo) for b, n in enumerate([1000, 1000, 500])]
    assert whole.samples == 2500 and whole.successes == sum(p.successes for p in parts)
    assert whole.v_lo_sample_mean == pytest.approx(0.1, abs=1e-15)
    assert parts[0].successes == simulate(*args, samples=1000, seed=9).successes  # batch 0: the seed's stream
    streams = [rollout(*args, samples=50, rng=np.random.default_rng(s)).x for s in (9, [9, 1], [9, 2])]
    assert not np.array_equal(streams[0], streams[1]) and not np.array_equal(streams[1], streams[2])


def test_the_dynamics_on_another_device_are_the_same_function():
    """rollout's device path: torch's f(x, u) (here on the CPU: the code a GPU runs) equals numpy's."""
    from nnsynth_spec.montecarlo import dynamics_on

    model, _, _, _ = _line()
    x, u = np.random.default_rng(0).random((64, 1)) * 4, np.random.default_rng(1).random((64, 1))
    numpy_f, torch_f = dynamics_on(model, "cpu"), dynamics_on(model, "cpu", use_torch=True)
    assert torch_f.__name__ == "on_device" and numpy_f.__name__ != "on_device"
    assert np.allclose(numpy_f(x, u), torch_f(x, u), rtol=0, atol=1e-12)
    assert isinstance(torch_f(x, u), np.ndarray)


def test_an_init_that_rejection_sampling_cannot_reach_is_a_clear_error():
    """init [0, 2] inside cells 10^9 wide: almost no uniform point of its cell meets it. E610 at the
    init line, with the fix; before, an internal error (found by benchmarks/fuzz.py, seed 7)."""
    from nnsynth_spec.diagnostics import ResourceError

    model = model_from_text("model huge\nstate x in [0, 4e9] cells 4\ninput u in [-1, 1] points 3\n"
                            "dynamics { x' = x + u }\nnoise gaussian std 0.5\n")
    spec = spec_from_text("region start = x in [0, 2]\nregion goal = x in [2e9, 3e9]\ninit start\n"
                          "require F[0,2] goal\nprobability >= 0.1\n", model)
    ab = Abstraction.build(model, spec)
    with pytest.raises(ResourceError) as info:
        initial_states(model, spec, UniformGrid.of(model), ab.init_mask, 200, np.random.default_rng(0))
    assert info.value.code == "E610" and "--mc 0" in (info.value.hint or "")
    assert info.value.span is not None and info.value.span.line == 3


# cost 1 a step. From [0, 1] the input 1 jumps into the goal [2, 4], but x_1 falls short of 2 with
# probability ~4e-4 and that run pays a second step: the expected cost, and so the enclosure's J_lo,
# lies above 1, while a sample of 200 runs all paying 1 (standard error 0) is the common case
RARE = ("model rare\nstate x in [0, 4] step 1\ninput u in [0, 1] step 1\ndynamics { x' = 0.1 * x + 3 * u }\n"
        "noise gaussian std 0.3\ncost 1\n")
RARE_SPEC = ("region goal = x in [2, 4]\nregion start = x in [0, 1]\ninit start\nrequire F[0,3] goal\n"
             "probability >= 0.5\n")


def _rare():
    from nnsynth_spec.cost import cost_to_go
    from nnsynth_spec.product_abstraction import build_abstraction

    model = model_from_text(RARE)
    spec = spec_from_text(RARE_SPEC, model)
    ab, r = build_abstraction(model, spec), synthesize(model, spec)
    enc = cost_to_go(ab, r.controller, "interval")
    return model, spec, ab, r, (enc.j_lo, enc.j_hi)


def test_runs_that_all_pay_the_same_are_no_evidence_against_the_enclosure():
    """Before, the zero-width normal interval [1, 1] outside [J_lo, J_hi] ~ [1.0001, 1.003] raised "the
    enclosure is wrong" (exit 3 on a valid model). A constant far outside still raises."""
    model, spec, ab, r, j = _rare()
    args = (model, spec, ab.automaton, ab.product.layers, r.controller, ab.init_mask)
    for seed in (1, 2, 3):
        mc = simulate(*args, samples=200, seed=seed, j_bounds=j)
        assert mc.cost is not None and mc.cost.mean == 1.0 == mc.cost.ci_low == mc.cost.ci_high
        assert 1.0 < mc.cost.j_lo_sample_mean <= mc.cost.j_hi_sample_mean < 1.01
    with pytest.raises(MonteCarloInconsistent, match="outside the sound enclosure"):
        simulate(*args, samples=200, seed=1, j_bounds=(j[0] + 1, j[1] + 1))


def test_the_alarm_slack_is_the_empirical_bernstein_bound():
    from nnsynth_spec.montecarlo import Batch, _cost_alarm_slack, _cost_estimate, run_cost_width

    assert run_cost_width(model_from_text(RARE), 3) == 3.0  # every run pays 0 .. 3
    log_term = np.log(4e6)
    assert _cost_alarm_slack(200, 0.0, 3.0) == pytest.approx(7 * 3 * log_term / (3 * 199))
    assert _cost_alarm_slack(10_000, 2.0, 0.0) == pytest.approx(np.sqrt(2 * 4 * log_term / 10_000))
    assert _cost_alarm_slack(1, 0.0, 0.0) == np.inf  # one run says nothing
    # 200 runs that each paid 3: J's mean 0.4 above is no evidence; 0.6 above is (the slack is 0.535)
    for above, wrong in ((0.4, False), (0.6, True)):
        batch = Batch(200, 200, None, 600.0, 1800.0, (200 * (3 + above), 200 * (3.1 + above)))
        if wrong:
            with pytest.raises(MonteCarloInconsistent):
                _cost_estimate([batch], 3.0)
        else:
            assert _cost_estimate([batch], 3.0).mean == 3.0
    # a cost that cannot vary (width 0: c = 0, or H = 0) is held to rounding
    with pytest.raises(MonteCarloInconsistent):
        _cost_estimate([Batch(200, 200, None, 0.0, 0.0, (200e-6, 400e-6))], 0.0)
    assert _cost_estimate([Batch(200, 200, None, 0.0, 0.0, (0.0, 0.0))], 0.0).mean == 0.0


def test_a_run_whose_sampled_costs_are_all_equal_certifies_and_verifies(tmp_path):
    import io

    from nnsynth_spec.cli import main

    (tmp_path / "rare.nnm").write_text(RARE)
    (tmp_path / "rare.ltl").write_text(RARE_SPEC)
    out, err = io.StringIO(), io.StringIO()
    code = main([str(tmp_path / "rare.nnm"), str(tmp_path / "rare.ltl"), "--mc", "200", "--mc-seed", "1",
                 "-o", str(tmp_path / "out"), "--no-report", "-q"], out=out, err=err)
    assert code == 0, err.getvalue()
    code = main(["verify", str(tmp_path / "out" / "certificate.json")], out=out, err=err)
    assert code == 0, err.getvalue()
