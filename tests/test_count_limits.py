"""Every count a user gives has a cap, the same on the command line as in the model file, planned
before any work (nnsynth_spec/limits.py: GUIDE_CAPS, check_workers, the RL update's memory): exit 2
with the code, never a run without end or a MemoryError. Work is pinned by tracemalloc's peak and by
the modules a refusal never reaches (Ray), not by time."""

from __future__ import annotations

import io
import os
import subprocess
import sys
import tracemalloc
import types

import pytest

from nnsynth_spec import limits, model_from_text, spec_from_text
from nnsynth_spec.cli import main
from nnsynth_spec.diagnostics import ModelError, ResourceError

from .conftest import ROOT

MODEL = """model m
state x in [0, 8] cells 8
state y in [0, 8] cells 8
input u in [-1, 1] points 5
dynamics {
  x' = x + u
  y' = y
}
noise gaussian std 0.5
cutoff probability 1e-3
"""
SPEC = "region goal = x in [6, 8]\nhorizon 16\nrequire G[0,16] !goal\nprobability >= 0.5\n"


@pytest.fixture
def files(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)

    def write(guide: str = "") -> tuple[str, str]:
        (tmp_path / "m.nnm").write_text(MODEL + (f"guide {{\n{guide}\n}}\n" if guide else ""))
        (tmp_path / "s.ltl").write_text(SPEC)
        return "m.nnm", "s.ltl"

    return write


def refused(*args, code, most_bytes=64 << 20):
    """In-process: exit 2 with ``code``, and at most ``most_bytes`` allocated at the peak (tracemalloc)
    on the way there. Returns stderr."""
    out, err = io.StringIO(), io.StringIO()
    tracemalloc.start()
    try:
        status = main([str(a) for a in args], out=out, err=err)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    text = err.getvalue()
    assert status == 2, text
    assert f"error[{code}]" in text, text
    assert "internal error" not in text and "Traceback" not in text
    assert peak < most_bytes, f"allocated {peak >> 20} MiB before refusing"
    return text


@pytest.mark.parametrize("key, option", [("rl_steps", "--rl-steps"), ("rl_samples", "--rl-samples"),
                                         ("epochs", "--epochs"), ("iterations", "--iterations"),
                                         ("batch_size", "--batch-size"), ("local_actions", "--local-actions"),
                                         ("lift_epochs", "--lift-epochs"), ("hidden", "--hidden")])
def test_a_guide_count_has_one_cap_on_the_command_line_and_in_the_model_file(files, key, option):
    cap = limits.GUIDE_CAPS[key]
    m, s = files()
    err = refused(m, s, "--mode", "guided", option, cap + 1, code="E011")  # --rl-steps 1000000001 ran for ever
    assert option in err and f"{cap:,}" in err
    with pytest.raises(ModelError) as info:
        model_from_text(MODEL + f"guide {{\n  {key} {f'[{cap + 1}]' if key == 'hidden' else cap + 1}\n}}\n")
    assert info.value.code == "E107" and f"at most {cap}" in info.value.message
    # the cap itself is taken by both
    model_from_text(MODEL + f"guide {{\n  {key} {f'[{cap}]' if key == 'hidden' else cap}\n}}\n")
    assert main([m, s, option, str(cap), "--help"], out=io.StringIO(), err=io.StringIO()) == 0


def test_seeds_have_one_cap(files):
    m, s = files()
    for option in ("--seed", "--mc-seed"):
        assert "2^32 - 1" in refused(m, s, option, limits.MAX_SEED + 1, code="E011")
    with pytest.raises(ModelError, match="at most 4294967295"):
        model_from_text(MODEL + f"guide {{\n  seed {limits.MAX_SEED + 1}\n}}\n")


def test_more_workers_than_cpus_are_refused_before_ray_starts(files, monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # an import of Ray would fail: the refusal comes first
    m, s = files()
    cpus = limits.usable_cpus()
    err = refused(m, s, "--workers", 1_000_000, code="E609")
    assert "--workers 1,000,000" in err and f"the {cpus:,} CPUs this machine has" in err
    assert f"--workers {cpus} or fewer" in err


def test_the_cluster_api_refuses_them_before_ray_init_too(monkeypatch):
    from nnsynth_spec.cluster import Cluster

    def init(**kwargs):
        raise AssertionError("ray.init must not run")

    monkeypatch.setitem(sys.modules, "ray", types.SimpleNamespace(is_initialized=lambda: False, init=init))
    with pytest.raises(ResourceError) as info:
        Cluster(workers=1_000_000).__enter__()
    assert info.value.code == "E609" and info.value.needed == 1_000_000 and info.value.knob == "--workers"


def test_the_rl_trajectories_are_in_the_memory_plan(files):
    """rl_samples 10^6 is within its cap, but its trajectories need tens of GB (a run ended in
    MemoryError at 14.9 GiB): refused by the plan (E605) at the guide line, with the hint."""
    m, s = files("  update rl\n  rl_samples 1000000")
    err = refused(m, s, "--mode", "guided", "--max-memory", "4G", code="E605")
    assert "m.nnm:13:" in err and "policy-gradient step" in err and "fewer rl_samples (1,000,000 now" in err
    # the same from the command line, which has no line to point at
    m, s = files()
    err = refused(m, s, "--mode", "guided", "--update", "rl", "--rl-samples", "1000000", "--max-memory", "4G",
                  code="E605")
    assert "--rl-samples" in err and "m.nnm:" not in err
    # the default 1000 trajectories fit; the imitation update has no such part
    model = model_from_text(MODEL)
    spec = spec_from_text(SPEC, model)
    def synthesis(**options):
        plan = limits.plan_run(model, spec, 4 << 30, exhaustive=False, **options)
        return next(e for e in plan.estimates if e.what == "the synthesis")

    assert 0 < synthesis(update="rl").parts[limits.RL_PART] < 100 << 20
    assert limits.RL_PART not in synthesis().parts


RL_SCRIPT = """
import torch
torch.set_num_threads(1)
from nnsynth_spec import limits, load_model, load_spec
from nnsynth_spec.bellman import Problem
from nnsynth_spec.guide import PolicyNet, _widest_layer, reinforce
m = load_model("models/robot2d/robot2d.nnm")
s = load_spec("models/robot2d/reach-avoid.ltl", m)
plan = limits.plan_structure(m, s, 8 << 30)
part = limits.synthesis_estimate(limits.Geometry.of(m), plan.product, 8 << 30, exhaustive=False,
                                 rl_samples=8000).parts[limits.RL_PART]
problem = Problem(m, s)
net = PolicyNet(m, s.horizon, _widest_layer(problem), (128, 128))
def status(key):
    with open("/proc/self/status") as fh:
        return next(int(line.split()[1]) << 10 for line in fh if line.startswith(key + ":"))
base = status("VmRSS")
with open("/proc/self/clear_refs", "w") as fh:  # the peak (VmHWM) from here on, not the set-up's
    fh.write("5")
reinforce(net, problem, steps=1, samples=8000, learning_rate=1e-3, seed=0)
print(part, status("VmHWM") - base)
"""


@pytest.mark.skipif(not os.access("/proc/self/clear_refs", os.W_OK), reason="needs Linux's /proc/self/clear_refs")
def test_the_rl_estimate_bounds_the_measured_peak():
    """torch's allocations are not tracemalloc's: the peak resident memory of one policy-gradient step
    (Linux's VmHWM, reset when the step starts: the process's earlier peak is not the step's) stays
    below the plan's part for it."""
    out = subprocess.run([sys.executable, "-c", RL_SCRIPT], capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert out.returncode == 0, out.stderr
    estimate, measured = (int(x) for x in out.stdout.split())
    assert 0 < measured <= estimate, (measured >> 20, estimate >> 20)
