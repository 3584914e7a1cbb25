"""Resource limits (nnsynth_spec.limits): every size refused before allocation, with a code (E601-E608),
the estimate, the budget and a hint; and the estimates bound what a run allocates.

The regression tests replay the fuzzing campaign's defects in-process: each must be refused in well
under a second, exit 2 (never 3), and allocate next to nothing (tracemalloc's peak).
"""

from __future__ import annotations

import io
import json
import subprocess
import sys
import tracemalloc

import numpy as np
import pytest

from nnsynth_spec import limits, model_from_text, spec_from_text
from nnsynth_spec.cli import main
from nnsynth_spec.diagnostics import ResourceError

from .conftest import ROOT
from .counting import calls


@pytest.fixture(autouse=True)
def _in_tmp(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # runs write nnsynth-out/ into the working folder


@pytest.fixture(scope="module", autouse=True)
def _imported():
    """The modules a run imports (torch): the tests time the refusals, not the imports."""
    import nnsynth_spec.certificate  # noqa: F401
    import nnsynth_spec.console  # noqa: F401
    import nnsynth_spec.engine  # noqa: F401
    import nnsynth_spec.synthesis  # noqa: F401
    import nnsynth_spec.verify  # noqa: F401


def run(*args):
    out, err = io.StringIO(), io.StringIO()
    code = main([str(a) for a in args], out=out, err=err)
    return code, out.getvalue(), err.getvalue()


def model_text(states=(("x", 0, 4, 4),), inputs=(("u", -1, 1, 3),), dynamics=None, std="0.5"):
    lines = ["model m"]
    lines += [f"state {n} in [{lo}, {hi}] cells {c}" for n, lo, hi, c in states]
    lines += [f"input {n} in [{lo}, {hi}] points {p}" for n, lo, hi, p in inputs]
    eqs = dynamics or [f"{s[0]}' = {s[0]} + {inputs[0][0]}" if i == 0 else f"{s[0]}' = {s[0]}"
                       for i, s in enumerate(states)]
    lines += ["dynamics {", *[f"  {e}" for e in eqs], "}", f"noise gaussian std {std}", "cutoff probability 1e-3"]
    return "\n".join(lines) + "\n"


def spec_text(formula="F[0,3] goal", horizon=None, regions=("goal = x in [3, 4]",)):
    lines = [f"region {r}" for r in regions]
    if horizon is not None:
        lines.append(f"horizon {horizon}")
    return "\n".join(lines + [f"require {formula}", "probability >= 0.5"]) + "\n"


def write(tmp_path, model=None, spec=None):
    m, s = tmp_path / "m.nnm", tmp_path / "s.ltl"
    m.write_text(model or model_text())
    s.write_text(spec or spec_text())
    return m, s


def refused(*args, code, most_calls=100_000, most_bytes=64 << 20, trace=True):
    """Run in-process; assert exit 2 with ``code``, and that the refusal came before any work: a second
    run makes fewer than ``most_calls`` function calls (the defects ran for minutes), and a
    third allocates less than ``most_bytes`` at its peak (tracemalloc: numpy's and Python's; measured
    apart, since tracing slows Python code down many times; ``trace`` False skips it). Returns stderr."""
    status, out, err = run(*args)
    assert status == 2, err
    assert f"error[{code}]" in err, err
    assert "internal error" not in err and "Traceback" not in err
    again, work = calls(run, *args)
    assert again[0] == 2
    assert work < most_calls, f"{work:,} calls before refusing"
    if not trace:
        return err
    tracemalloc.start()
    try:
        again = run(*args)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert again[0] == 2
    assert peak < most_bytes, f"allocated {peak >> 20} MiB before refusing"
    return err


# ---------------------------------------------------------------------------------------------
# The fuzzing campaign's defects


def test_a_grid_of_1e8_cells_is_refused_at_once(tmp_path):
    m, s = write(tmp_path, model_text(states=(("x", 0, 10000, 10000), ("y", 0, 10000, 10000))))
    err = refused(m, s, "--exhaustive", "--max-memory", "64M", code="E605")
    assert "m.nnm:2:" in err and "^" in err  # the larger state's grid, quoted with a caret
    assert "needs about" in err and "memory budget is 64.0 MiB" in err and "--max-memory" in err
    assert "100,000,000" in err  # the hint names the grid's size
    # the default budget (half of the available memory) refuses it just as fast: 1e8 cells need ~18 GiB
    err = refused(m, s, "--exhaustive", code="E605")


def test_the_default_budget_respects_ulimit():
    code = ("import resource; resource.setrlimit(resource.RLIMIT_AS, (3 << 30, 3 << 30)); "
            "from nnsynth_spec.limits import default_memory_budget; print(default_memory_budget())")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=60)
    assert out.returncode == 0, out.stderr
    assert int(out.stdout) <= 3 << 29  # half of what the address space leaves


def test_horizon_of_a_million_steps_is_refused_at_once(tmp_path):
    m, s = write(tmp_path, model_text(states=(("x", 0, 400, 400),)),
                 spec_text("F goal", horizon=1_000_000))
    err = refused(m, s, "--exhaustive", code="E603")
    assert "s.ltl:2:9:" in err and "1,000,000" in err and "10,000" in err


def test_a_horizon_within_the_cap_is_still_estimated(tmp_path):
    m, s = write(tmp_path, model_text(states=(("x", 0, 400, 400),)), spec_text("F goal", horizon=10_000))
    err = refused(m, s, "--exhaustive", "--max-memory", "64M", code="E605")
    assert "value arrays" in err and "shorter horizon" in err


def test_four_million_cells_with_a_small_budget_are_refused_at_once(tmp_path):
    m, s = write(tmp_path, model_text(states=(("x", 0, 2000, 2000), ("y", 0, 2000, 2000))))
    err = refused(m, s, "--exhaustive", "--max-memory", "64M", code="E605")
    assert "4,000,000" in err


def test_a_billion_monte_carlo_trajectories_are_refused(tmp_path):
    m, s = write(tmp_path)
    err = refused(m, s, "--mc", "1000000000", code="E606")
    assert "1,000,000,000" in err and "--mc" in err


def test_a_refinement_of_1000_is_refused(tmp_path):
    m, s = write(tmp_path)
    err = refused(m, s, "--refine", "1000", code="E607")
    assert "--refine 64" in err


@pytest.fixture(scope="module")
def certificate(tmp_path_factory):
    folder = tmp_path_factory.mktemp("cert")
    m, s = write(folder)
    code, _, err = run(m, s, "--exhaustive", "--mc", "200", "--no-report", "--quiet", "--out", folder / "out")
    assert code in (0, 1), err
    return folder / "out" / "certificate.json"


@pytest.mark.parametrize("key, value, code", [("refine", 1000, "E607"), ("samples", 1_000_000_000, "E606")])
def test_a_certificate_asking_too_much_is_refused_by_verify(certificate, tmp_path, key, value, code):
    text = certificate.read_text()
    section = "interval" if key == "refine" else "monte_carlo"
    data = json.loads(text)
    data[section][key] = value
    edited = certificate.parent / f"edited-{key}.json"
    edited.write_text(json.dumps(data, indent=2) + "\n")
    err = refused("verify", edited, code=code)
    lines = edited.read_text().splitlines()
    opened = next(i for i, t in enumerate(lines) if f'"{section}":' in t)  # the section's, not an earlier key's
    line = next(i for i, t in enumerate(lines[opened:], opened + 1) if f'"{key}":' in t)
    assert f"{edited}:{line}:" in err  # the key's position in the certificate


def test_a_formula_whose_automaton_is_too_large_is_refused(tmp_path):
    m, s = write(tmp_path, spec=spec_text("F[0,5000] (goal & F[0,5000] !goal)"))
    # its work and allocations are the automaton's states up to the cap (7.1 million calls measured;
    # not traced, which is slow)
    err = refused(m, s, "--exhaustive", code="E604", most_calls=15_000_000, trace=False)
    assert "s.ltl:2:9:" in err and "too large to build" in err
    # the automaton command refuses it the same way
    refused("automaton", s, "--model", m, code="E604", most_calls=15_000_000, trace=False)


def test_too_many_regions_in_one_obligation_are_refused_before_their_letters_exist(tmp_path):
    regions = tuple(f"r{i} = x in [{i % 4}, {i % 4 + 1}]" for i in range(17))
    m, s = write(tmp_path, spec=spec_text(" & ".join(f"r{i}" for i in range(17)), horizon=1, regions=regions))
    err = refused("automaton", s, "--model", m, code="E604")
    assert "transitions" in err


def test_a_product_with_too_many_live_pairs_is_refused(tmp_path):
    m, s = write(tmp_path, model_text(states=(("x", 0, 4, 4),)),
                 spec_text("G (goal -> F[0,400] !goal)", horizon=10_000))
    refused(m, s, "--exhaustive", code="E604", most_calls=500_000)  # 185 000 measured: the product's layers


@pytest.mark.parametrize("command", ["parse", "automaton", "export", "run"])
def test_a_subnormal_step_is_refused_by_every_command(tmp_path, command):
    m, s = write(tmp_path, "model m\nstate x in [0, 4] step 1e-320\ninput u in [-1, 1] step 1\n"
                           "dynamics { x' = x + u }\nnoise gaussian std 0.5\n")
    args = {"parse": ["parse", m], "automaton": ["automaton", s, "--model", m],
            "export": ["export", m, s, "-o", tmp_path / "x.drn"], "run": [m, s]}[command]
    err = refused(*args, code="E107")
    assert "m.nnm:2:" in err


def test_parse_refuses_a_grid_over_the_cell_cap(tmp_path):
    m, _ = write(tmp_path, model_text(states=(("x", 0, 1, 1_000_000), ("y", 0, 1, 1_000_000))))
    err = refused("parse", m, code="E601")
    assert "m.nnm:2:" in err and "1,000,000,000,000 cells" in err


def test_an_export_with_too_many_transitions_is_refused(tmp_path):
    m, s = write(tmp_path, model_text(states=(("x", 0, 400, 400),), inputs=(("u", -1, 1, 10_000), ("w", -1, 1, 1_000))),
                 spec_text("F[0,16] goal"))
    err = refused("export", m, s, "-o", tmp_path / "x.drn", code="E608")
    assert "transitions" in err and not (tmp_path / "x.drn").exists()


def test_the_engines_own_refusal_is_coded(tmp_path):
    from nnsynth_spec.engine import Problem, ProblemTooLarge, synthesize

    model = model_from_text(model_text())
    spec = spec_from_text(spec_text(), model)
    with pytest.raises(ProblemTooLarge) as info:
        synthesize(model, spec, "exhaustive", problem=Problem(model, spec), max_memory=1024)
    assert isinstance(info.value, ResourceError) and info.value.code == "E605"
    assert "memory budget is 1.0 KiB" in info.value.render()


def test_library_entry_points_keep_the_caps():
    from nnsynth_spec.abstraction import refined
    from nnsynth_spec.montecarlo import rollout

    model = model_from_text(model_text())
    spec = spec_from_text(spec_text(), model)
    with pytest.raises(ResourceError) as info:
        refined(model, spec, 1000)
    assert info.value.code == "E607"
    with pytest.raises(ResourceError) as info:
        rollout(model, spec, None, [], [], np.ones(4, bool), samples=10**9, rng=np.random.default_rng(0))
    assert info.value.code == "E606"


# ---------------------------------------------------------------------------------------------
# The estimates


def _plan(model_src, spec_src, budget=8 << 30):
    model = model_from_text(model_src)
    spec = spec_from_text(spec_src, model)
    return model, spec, limits.plan_structure(model, spec, budget)


def test_estimates_grow_with_every_size():
    def synthesis(cells=100, horizon=8, points=3):
        model, spec, plan = _plan(model_text(states=(("x", 0, cells, cells),), inputs=(("u", -1, 1, points),)),
                                  spec_text("F goal", horizon=horizon))
        return limits.synthesis_estimate(limits.Geometry.of(model), plan.product, 8 << 30).peak

    assert synthesis(1000) > synthesis(100) and synthesis(horizon=80) > synthesis(horizon=8)
    assert synthesis(points=301) > synthesis(points=3)
    model, spec, plan = _plan(model_text(states=(("x", 0, 100, 100), ("y", 0, 10, 10))), spec_text())
    cert = [limits.certificate_estimate(model, spec, plan.product, refine=r, samples=n)
            for r, n in ((1, 0), (2, 0), (4, 0), (4, 10**4), (4, 10**5), (4, 10**7))]
    peaks = [c.peak for c in cert]
    assert peaks == sorted(peaks) and peaks[0] < peaks[1] < peaks[2]
    # the Monte Carlo run holds one batch of trajectories at a time (limits.MC_BATCH = 10^5)
    assert cert[3].parts["Monte Carlo"] < cert[4].parts["Monte Carlo"] == cert[5].parts["Monte Carlo"]
    g = limits.Geometry.of(model)
    assert limits.export_estimate(g, plan.product, 3).peak > limits.export_estimate(g, plan.product, 1).peak


def test_the_plan_covers_the_engines_own_estimate():
    from nnsynth_spec.engine import Problem, _Run

    src = model_text(states=(("x", 0, 30, 30), ("y", 0, 20, 20)), inputs=(("u", -1, 1, 5), ("v", -1, 1, 3)),
                     dynamics=["x' = x + 2 * u", "y' = 0.9 * y + v"])
    for formula in ("!bad U[0,6] goal", "G[0,4] !bad", "F goal & G !bad"):
        model, spec, plan = _plan(src, spec_text(formula, horizon=6, regions=(
            "goal = x in [20, 22.5]", "bad = x in [1, 2] & y in [0.5, 3]")))
        budget = 8 << 30
        problem = Problem(model, spec)
        engine = _Run(problem, budget, None)._estimate(model.n_cells * model.n_inputs, 0)
        est = limits.synthesis_estimate(limits.Geometry.of(model), plan.product, budget)
        assert est.peak >= engine
        # and the product's bound holds the real layers and tables
        real = problem.product
        assert all(len(layer) <= bound for layer, bound in zip(real.layers, plan.product.live))
        columns = [sum(problem.tables[(t, s)].shape[1] for s in real.layers[t]) for t in range(spec.horizon)]
        assert all(c <= b for c, b in zip(columns, plan.product.columns))
        assert problem.initial_table.shape[1] <= plan.product.initial_columns


def _numpy_peak(fn):
    tracemalloc.start()
    try:
        fn()
        return tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()


def test_estimates_bound_the_numpy_allocations_of_small_stages():
    from nnsynth_spec.abstraction import UniformGrid, label_cells
    from nnsynth_spec.bound import Abstraction
    from nnsynth_spec.export import build
    from nnsynth_spec.montecarlo import simulate

    src = model_text(states=(("x", 0, 30, 30), ("y", 0, 20, 20)), inputs=(("u", -1, 1, 3),))
    model, spec, plan = _plan(src, spec_text("F[0,4] goal", regions=("goal = x in [15, 17] & y in [0, 20]",)))
    g = limits.Geometry.of(model)
    assert _numpy_peak(lambda: label_cells(UniformGrid.of(model), spec)) <= limits.labelling_peak(g.N, g.n)
    build_peak, _ = limits._abstraction_bytes(g, plan.product)
    assert _numpy_peak(lambda: Abstraction.build(model, spec)) <= build_peak
    assert _numpy_peak(lambda: build(model, spec)) <= limits.export_estimate(g, plan.product, g.A).peak
    ab = Abstraction.build(model, spec)
    ctrl = [np.zeros((len(ab.product.layers[t]), g.N), dtype=np.int64) for t in range(spec.horizon)]
    mc = limits.monte_carlo_bytes(5000, spec.horizon, g.n, g.m, len(spec.regions)) + limits.bounds_peak(g.N, g.n)
    assert _numpy_peak(lambda: simulate(model, spec, ab.automaton, ab.product.layers, ctrl, ab.init_mask,
                                        samples=5000, seed=0)) <= mc
    # in batches of 1000, what one batch holds
    one = limits.monte_carlo_bytes(1000, spec.horizon, g.n, g.m, len(spec.regions)) + limits.bounds_peak(g.N, g.n)
    assert one < mc
    assert _numpy_peak(lambda: simulate(model, spec, ab.automaton, ab.product.layers, ctrl, ab.init_mask,
                                        samples=5000, seed=0, batch=1000)) <= one


RSS_SCRIPT = """
import resource, sys
import torch
torch.set_num_threads(1)
from nnsynth_spec import limits, model_from_text, spec_from_text
from nnsynth_spec.engine import Problem, synthesize
N = 150_000
model = model_from_text(f"model m\\nstate x in [0, {N}] cells {N}\\ninput u in [-1, 1] points 3\\n"
                        "dynamics { x' = x + 2 * u }\\nnoise gaussian std 0.7\\ncutoff probability 1e-3\\n")
spec = spec_from_text(f"region goal = x in [{N // 2}, {N // 2 + 2}]\\nregion bad = x in [0.5, 1.5]\\n"
                      "require !bad U[0,3] goal\\nprobability >= 0.5\\n", model)
plan = limits.plan_structure(model, spec, 8 << 30)
est = limits.synthesis_estimate(limits.Geometry.of(model), plan.product, 8 << 30).peak
base = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
synthesize(model, spec, "exhaustive", problem=Problem(model, spec), max_memory=est)  # no transition cache
print(est, resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024 - base)
"""


INTERVAL_SCRIPT = """
import resource
import numpy as np, torch
torch.set_num_threads(1)
from nnsynth_spec import limits, load_model, load_spec
from nnsynth_spec.bound import Abstraction, interval_bound
m = load_model("models/robot2d/robot2d.nnm")
s = load_spec("models/robot2d/reach-avoid.ltl", m)
plan = limits.plan_structure(m, s, 8 << 30)
est = limits.certificate_estimate(m, s, plan.product, refine=1, samples=0).parts["interval bound"]
ab = Abstraction.build(m, s)
ctrl = [np.zeros((len(ab.product.layers[t]), ab.n_cells), dtype=np.int64) for t in range(s.horizon)]
base = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
interval_bound(ab, ctrl)
print(est, resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024 - base)
"""


@pytest.mark.parametrize("script", [RSS_SCRIPT, INTERVAL_SCRIPT], ids=["synthesis", "interval bound"])
def test_the_estimates_bound_the_measured_peak(script):
    """The engine's and the bound's arrays are torch's (tracemalloc cannot see them): the peak resident
    memory of a process running one exhaustive synthesis, or one interval bound, stays below the
    plan's estimate of it."""
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert out.returncode == 0, out.stderr
    estimate, measured = (int(x) for x in out.stdout.split())
    assert measured <= estimate, (measured >> 20, estimate >> 20)


def test_the_product_bound_holds_the_shipped_benchmarks():
    from nnsynth_spec import load_model, load_spec
    from nnsynth_spec.abstraction import UniformGrid, label_cells
    from nnsynth_spec.automaton import to_automaton
    from nnsynth_spec.product import Product

    for spec_path in sorted((ROOT / "models").glob("*/*.ltl")):
        models = sorted(spec_path.parent.glob("*.nnm"))
        if len(models) != 1:
            continue
        model = load_model(models[0])
        spec = load_spec(spec_path, model)
        automaton = to_automaton(spec)
        bound = limits.product_bound(automaton, spec.horizon, limits.possibly_partial(model, spec))
        labelling = label_cells(UniformGrid.of(model), spec)
        real = Product.build(automaton, spec.horizon, labelling)
        assert all(len(a) <= b for a, b in zip(real.layers, bound.live)), spec_path
        if labelling.partial.any():  # a region found partial is one the bound expects partial
            partial = {r for r in spec.region_names if (labelling.partial >> labelling.bit(r) & 1).any()}
            assert partial <= limits.possibly_partial(model, spec), spec_path
        for t in range(spec.horizon):
            width = sum(real.successor_table(labelling, t, s).shape[1] for s in real.layers[t])
            assert width <= bound.columns[t], spec_path


# ---------------------------------------------------------------------------------------------
# The automaton's construction within its caps


def _moore_reference(tables, bits, accepting):
    """The plain Moore refinement the worklist version replaced (every state, every round)."""
    n = len(tables)
    used = sorted({int(b) for bs in bits for b in bs})
    position = {b: j for j, b in enumerate(used)}
    letters = np.arange(1 << len(used), dtype=np.int64)
    full = np.empty((n, letters.size), dtype=np.int64)
    for s in range(n):
        local = np.zeros(letters.size, dtype=np.int64)
        for i, bit in enumerate(bits[s]):
            local |= ((letters >> position[int(bit)]) & 1) << i
        full[s] = tables[s][local]
    cls = accepting.astype(np.int64)
    while True:
        _, new = np.unique(np.column_stack([cls, cls[full]]), axis=0, return_inverse=True)
        new = new.reshape(-1)
        if len(np.unique(new)) == len(np.unique(cls)):
            break
        cls = new
    order: dict[int, int] = {}
    for c in cls.tolist():
        order.setdefault(c, len(order))
    return np.array([order[c] for c in cls.tolist()], dtype=np.int64)


def test_minimisation_equals_moores_refinement(monkeypatch):
    from hypothesis import given, settings

    import nnsynth_spec.automaton as A

    from .strategies import formulas

    seen = []
    real = A._minimize

    def both(tables, bits, accepting):
        got = real(tables, bits, accepting)
        assert np.array_equal(got, _moore_reference(tables, bits, accepting))
        seen.append(len(tables))
        return got

    monkeypatch.setattr(A, "_minimize", both)

    @settings(max_examples=150, deadline=None)
    @given(formulas())
    def check(f):
        A.Automaton(f, ["a", "b", "c"])

    check()
    assert max(seen) > 5


def test_long_bounded_operators_build_in_linear_time():
    """a U[0,n] b has n + 3 states; building it from n to 2n doubles the work (calls made), where the
    quadratic construction it replaced made four times as many."""
    from nnsynth_spec import formula as L
    from nnsynth_spec.automaton import Automaton

    def build(n):
        return calls(Automaton, L.Until(L.Not(L.Atom("b")), L.Atom("a"), L.Bounds(0, n)), ["a", "b"])

    build(10)  # the formula caches of the shared sub-formulas, warm for both
    (small, work), (large, work_twice) = build(1000), build(2000)
    assert (len(small), len(large)) == (1003, 2003)
    assert work_twice < 2.5 * work, (work, work_twice)


def test_sizes_read_well():
    assert limits.format_bytes(64 << 20) == "64.0 MiB" and limits.format_bytes(3 << 30) == "3.00 GiB"
    assert limits.format_bytes(512) == "512 B"
    assert set(limits.CODES) == {f"E60{i}" for i in range(1, 9)}
