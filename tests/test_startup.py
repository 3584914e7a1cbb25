"""Start-up: ``--help``, ``--version``, ``parse`` and the errors of missing or broken inputs answer
without loading torch, scipy, matplotlib, rich or networkx (each loads only once a command needs it)."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from .conftest import MODELS, ROOT

DATA = ROOT / "tests" / "data"

HEAVY = ("torch", "scipy", "matplotlib", "rich", "networkx")
PROBE = """
import io, json, sys, time
t0 = time.perf_counter()
import nnsynth_spec.cli
imported = time.perf_counter() - t0
code = nnsynth_spec.cli.main(sys.argv[1:], out=io.StringIO(), err=io.StringIO())
print(json.dumps({"code": code, "import_seconds": imported, "seconds": time.perf_counter() - t0,
                  "heavy": [m for m in %r if m in sys.modules]}))
""" % (HEAVY,)


def _probe(*argv: str) -> dict:
    done = subprocess.run([sys.executable, "-c", PROBE, *argv], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    return json.loads(done.stdout.splitlines()[-1])


@pytest.mark.parametrize("argv, code", [
    (["--version"], 0), (["--help"], 0), (["verify", "--help"], 0),
    (["parse", str(MODELS / "robot2d" / "robot2d.nnm")], 0),
    (["parse", str(MODELS / "robot2d" / "reach-avoid.ltl"), "--model", str(MODELS / "robot2d" / "robot2d.nnm")], 0),
    (["no-such.nnm", "no-such.ltl"], 2),
    ([str(MODELS / "robot2d" / "robot2d.nnm"), "no-such.ltl"], 2),
    ([str(DATA / "bad" / "m_double_star.nnm"), str(MODELS / "robot2d" / "reach-avoid.ltl")], 2),
    ([str(DATA / "plant.nnm"), str(DATA / "bad" / "s_strict_bound.ltl")], 2),
    (["verify", "no-such/certificate.json"], 2), (["report", "no-such/certificate.json"], 2),
    (["export", "no-such.nnm", "no-such.ltl", "-o", "x.drn"], 2),
])
def test_quick_answers_load_no_heavy_module(argv, code):
    got = _probe(*argv)
    assert got["code"] == code and got["heavy"] == [], got


def test_the_cli_module_imports_quickly_without_torch():
    """Measured here (2 cores): about 0.3 s, against 2-3 s once torch loads. The bound is loose, for
    shared CI machines; what it guards is the heavy imports coming back."""
    got = min((_probe("--version") for _ in range(3)), key=lambda g: g["import_seconds"])
    assert got["heavy"] == [] and got["import_seconds"] < 1.5, got


def test_a_run_without_workers_imports_no_ray(tmp_path):
    """--workers and --ray are the only ways in: a whole run (synthesis, bound, certificate) without
    them never imports Ray."""
    probe = PROBE.replace("%r" % (HEAVY,), "('ray',)")
    folder = MODELS / "double-integrator"
    model, spec = folder / "double-integrator.nnm", folder / "reach-avoid.ltl"
    done = subprocess.run([sys.executable, "-c", probe, str(model), str(spec), "--mc", "0", "--no-report",
                           "--out", str(tmp_path / "out")], capture_output=True, text=True, timeout=300)
    got = json.loads(done.stdout.splitlines()[-1])
    assert got["code"] in (0, 1) and got["heavy"] == [], got
