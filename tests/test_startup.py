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
import io, json, sys
before = set(sys.modules)
import nnsynth_spec.cli
imported = len(set(sys.modules) - before)
code = nnsynth_spec.cli.main(sys.argv[1:], out=io.StringIO(), err=io.StringIO())
print(json.dumps({"code": code, "imported_modules": imported,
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
    """The import's work, counted in modules: about 200 here (numpy, lark and the standard library's),
    against more than a thousand once torch loads (about 0.3 s against 2-3 s on 2 cores). What it
    guards is the heavy imports coming back, whatever the machine's load."""
    got = _probe("--version")
    assert got["heavy"] == [] and got["imported_modules"] < 400, got


def test_a_run_without_workers_imports_no_ray(tmp_path):
    """--workers and --ray are the only ways in: a whole run (synthesis, bound, certificate) without
    them never imports Ray."""
    from .test_certificate import SPEC
    from .test_engine import PLANE

    probe = PROBE.replace("%r" % (HEAVY,), "('ray',)")
    model, spec = tmp_path / "plane.nnm", tmp_path / "reach.ltl"  # a small model: what is imported counts
    model.write_text(PLANE.format(cutoff="cutoff probability 0.01"))
    spec.write_text(SPEC.format(p=0.2))
    done = subprocess.run([sys.executable, "-c", probe, str(model), str(spec), "--mc", "50",
                           "--out", str(tmp_path / "out")], capture_output=True, text=True, timeout=600)
    got = json.loads(done.stdout.splitlines()[-1])
    assert got["code"] in (0, 1) and got["heavy"] == [], got
