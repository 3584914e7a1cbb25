"""The DP sharded over a local 2-worker Ray cluster (nnsynth_spec/cluster.py) gives the in-process
engine's values and controllers: bit for bit where the shards are the engine's own chunks and cells."""

from __future__ import annotations

import os

import numpy as np
import pytest

from nnsynth_spec import load_model, load_spec
from nnsynth_spec.engine import Problem, synthesize, window_candidates

from .conftest import MODELS

ray = pytest.importorskip("ray", reason="Ray is not installed (pip install 'nnsynth[ray]')")

# every shipped model and spec
CASES = [("robot2d", "reach-avoid.ltl"), ("double-integrator", "reach-avoid.ltl"), ("duffing", "stay.ltl"),
         ("robot2d-gp", "reach-avoid.ltl"), ("room5d", "safety.ltl"), ("robot2d-paper", "reach-avoid.ltl"),
         ("traffic5d", "safety.ltl"), ("thruster3d", "reach-avoid.ltl"), ("unicycle", "reach-avoid.ltl")]
LARGE = {"traffic5d", "thruster3d", "unicycle"}  # their local searches take long: exhaustive only, and the bound


def test_the_cases_are_every_shipped_model():
    shipped = {(m.name, s.name) for m in MODELS.iterdir() if m.is_dir() for s in m.glob("*.ltl")}
    assert shipped == set(CASES)


def _load(name, spec_file):
    model = load_model(MODELS / name / f"{name}.nnm")
    if model.error is not None:
        from nnsynth_spec.gp import fitted

        model = fitted(model)
    return model, load_spec(MODELS / name / spec_file, model)


@pytest.fixture(scope="module")
def cluster():
    from nnsynth_spec.cluster import Cluster

    with Cluster(workers=2) as c:
        yield c
    assert not ray.is_initialized()  # the cluster went down with the context


@pytest.mark.parametrize("name, spec_file", CASES)
def test_two_workers_give_the_in_process_values_and_controller(cluster, name, spec_file):
    model, spec = _load(name, spec_file)
    p = Problem(model, spec, "cpu")
    here = synthesize(model, spec, problem=p)
    there = synthesize(model, spec, problem=p, cluster=cluster)
    # the contraction path's shards are the in-process chunks of the first input (one on a small grid)
    assert there.kernel_path == here.kernel_path and there.timings["workers"] in (1, 2)
    assert max(float(abs(a - b).max()) for a, b in zip(here.values, there.values)) <= 1e-12
    assert all(np.array_equal(a, b) for a, b in zip(here.controller, there.controller))
    assert (there.max_dropped_mass, there.max_outside_mass) == (here.max_dropped_mass, here.max_outside_mass)
    if name in LARGE:
        return
    # a local search (the guided loop's DPs), sharded by cells
    centre = np.stack([c[0] if c.shape[0] else np.zeros(model.n_cells, dtype=np.int64) for c in here.controller])
    cand = window_candidates(model.input_counts, centre, 2)
    a = synthesize(model, spec, "local", candidates=cand, problem=p)
    b = synthesize(model, spec, "local", candidates=cand, problem=p, cluster=cluster)
    assert b.timings["workers"] == 2  # cells shared on the gather path
    assert all(np.array_equal(x, y) for x, y in zip(a.values, b.values))
    assert all(np.array_equal(x, y) for x, y in zip(a.controller, b.controller))


# traffic5d's interval bound takes about two minutes in process (its 5-d windows), so four here
BOUND_CASES = [c if c[0] != "traffic5d" else pytest.param(*c, marks=pytest.mark.skipif(
    not os.environ.get("NNSYNTH_SLOW"), reason="traffic5d's bound takes minutes: NNSYNTH_SLOW=1 runs it"))
    for c in CASES]


@pytest.mark.parametrize("name, spec_file", BOUND_CASES)
def test_two_workers_give_the_in_process_bound(cluster, name, spec_file, monkeypatch):
    """The interval bound, its plain cross-check and the centre values of a fixed controller, each
    step's cells shared between the workers: bit for bit the in-process figures. The chunks of cells
    are made small (a fifth of the grid; the driver tells the workers its chunk), so that both
    workers have several."""
    from nnsynth_spec.bellman import Recursion
    from nnsynth_spec.bound import evaluate
    from nnsynth_spec.cluster import cell_shards

    model, spec = _load(name, spec_file)
    p = Problem(model, spec, "cpu")
    ab = p.abstraction
    # a controller that is not the synthesis's: random actions per cell, the same at every step (so
    # that the chunks' kernels are computed once, as for a synthesised controller that repeats itself)
    acts = np.random.default_rng(1).integers(0, model.n_inputs, size=ab.n_sources)
    controller = [np.tile(acts, (len(layer), 1)) for layer in ab.product.layers[:-1]]
    chunk = -(-ab.n_sources // 5)
    monkeypatch.setattr(Recursion, "_pair_chunk", lambda self, operator="centre": chunk)
    assert len(cell_shards(ab.n_sources, chunk, 2)) == 2
    for kind in ("interval", "centre"):
        here = evaluate(ab, controller, kind)
        there = evaluate(ab, controller, kind, cluster=cluster)
        assert np.array_equal(here.v_init, there.v_init)
        assert all(np.array_equal(a, b) for a, b in zip(here.values, there.values))
        if kind == "interval":
            assert np.array_equal(here.plain_init, there.plain_init)


def test_two_workers_give_the_in_process_monte_carlo(cluster):
    """Batches shared between the workers, each on its own stream: the in-process figures."""
    from nnsynth_spec.bound import interval_bound
    from nnsynth_spec.montecarlo import simulate

    model, spec = _load("robot2d", "reach-avoid.ltl")
    p = Problem(model, spec, "cpu")
    result = synthesize(model, spec, problem=p)
    ab = p.abstraction
    args = (model, spec, ab.automaton, ab.product.layers, result.controller, ab.init_mask)
    v_lo, _ = interval_bound(ab, result.controller)
    here = simulate(*args, samples=2500, seed=5, v_lo=v_lo, batch=1000)
    there = simulate(*args, samples=2500, seed=5, v_lo=v_lo, batch=1000, cluster=cluster)
    assert (here.samples, here.successes, here.ci_low, here.ci_high, here.v_lo_sample_mean) == \
        (there.samples, there.successes, there.ci_low, there.ci_high, there.v_lo_sample_mean)
    assert here.samples == 2500


def test_the_robust_objective_is_refused_on_a_cluster(cluster):
    from nnsynth_spec.diagnostics import UsageError

    model = load_model(MODELS / "double-integrator" / "double-integrator.nnm")
    spec = load_spec(MODELS / "double-integrator" / "reach-avoid.ltl", model)
    with pytest.raises(UsageError, match="robust"):
        synthesize(model, spec, objective="robust", cluster=cluster)


def test_the_command_line_shards_with_workers(cluster, tmp_path):
    import io
    import json

    from nnsynth_spec.cli import main

    model, spec = MODELS / "robot2d" / "robot2d.nnm", MODELS / "robot2d" / "reach-avoid.ltl"
    cluster._release()  # the fixture's workers hold both CPUs: the run's own need them
    runs = []
    for extra in ([], ["--workers", "2"]):
        out = io.StringIO()
        code = main([str(model), str(spec), "--mode", "exhaustive", "--mc", "0", "--no-report", "--json",
                     "--out", str(tmp_path / str(len(extra))), *extra], out=out, err=io.StringIO())
        assert code == 0
        runs.append(json.loads(out.getvalue()))
    # robot2d's contraction is one chunk: one shard (docs/cluster.md); its bound's cells are two
    assert "workers" not in runs[0]["timings"] and runs[1]["timings"]["workers"] == 1
    assert runs[0]["v_avg"] == runs[1]["v_avg"] and runs[0]["v_lo_avg"] == runs[1]["v_lo_avg"]
    assert ray.is_initialized()  # a cluster it joined (the fixture's) stays up
    err = io.StringIO()
    assert main([str(model), str(spec), "--workers", "2", "--objective", "robust"], out=io.StringIO(), err=err) == 2
    assert "robust objective does not run on a cluster" in err.getvalue()
    cluster.actors(Problem(load_model(model), load_spec(spec, load_model(model)), "cpu"))  # holds both CPUs again
    err = io.StringIO()
    assert main([str(model), str(spec), "--workers", "1", "--mc", "0", "--no-report", "--out", str(tmp_path / "x")],
                out=io.StringIO(), err=err) == 2  # no free CPU: a clear error (E609), never a wait
    assert "E609" in err.getvalue() and "free CPUs" in err.getvalue()


def test_a_worker_killed_mid_run_is_restarted_and_its_shard_recomputed(cluster):
    """One worker killed after the third time step: Ray restarts it, the run gives it its problem
    and shard again and recomputes that step; values and controller stay the in-process ones."""
    model = load_model(MODELS / "robot2d" / "robot2d.nnm")
    spec = load_spec(MODELS / "robot2d" / "reach-avoid.ltl", model)
    p = Problem(model, spec, "cpu")
    here = synthesize(model, spec, problem=p)
    killed = []

    def progress(what, done, total):
        if what == "time step" and done == 3 and not killed:
            ray.kill(cluster.actors(p)[0], no_restart=False)
            killed.append(done)

    there = synthesize(model, spec, problem=p, cluster=cluster, progress=progress)
    assert killed and there.timings["restarts"] >= 1
    assert all(np.array_equal(a, b) for a, b in zip(here.values, there.values))
    assert all(np.array_equal(a, b) for a, b in zip(here.controller, there.controller))
    assert (there.max_dropped_mass, there.max_outside_mass) == (here.max_dropped_mass, here.max_outside_mass)


def test_gpu_workers_need_free_gpus(cluster):
    """With a CUDA device each worker takes one GPU: a cluster without them is refused (E609) at
    once, never waited on; and a CPU problem is not given to GPU workers."""
    from nnsynth_spec.cluster import Cluster
    from nnsynth_spec.diagnostics import ResourceError, UsageError

    gpus = Cluster(workers=1, device="cuda").__enter__()  # joins the fixture's Ray: no GPU in it
    assert not gpus.started
    with pytest.raises(ResourceError, match="free GPUs") as info:
        gpus._start()
    assert info.value.code == "E609"
    model, spec = _load("double-integrator", "reach-avoid.ltl")
    with pytest.raises(UsageError, match="workers run on cuda"):
        gpus.actors(Problem(model, spec, "cpu"))


def test_a_worker_killed_during_the_bound_is_restarted_and_its_cells_recomputed(cluster, monkeypatch):
    """The same for the interval bound: one worker killed after its third time step; V_lo and the
    plain cross-check stay the in-process ones, bit for bit."""
    from nnsynth_spec.bellman import Recursion
    from nnsynth_spec.bound import interval_bound

    model, spec = _load("robot2d", "reach-avoid.ltl")
    p = Problem(model, spec, "cpu")
    result = synthesize(model, spec, problem=p)
    chunk = -(-p.n_cells // 4)
    monkeypatch.setattr(Recursion, "_pair_chunk", lambda self, operator="centre": chunk)
    here = interval_bound(p.abstraction, result.controller)
    killed = []

    def progress(what, done, total):
        if what == "time step" and done == 3 and not killed:
            ray.kill(cluster.actors(p)[1], no_restart=False)
            killed.append(done)

    before = cluster.restarts
    there = interval_bound(p.abstraction, result.controller, progress, cluster=cluster)
    assert killed and cluster.restarts > before
    assert np.array_equal(here[0], there[0]) and np.array_equal(here[1], there[1])
