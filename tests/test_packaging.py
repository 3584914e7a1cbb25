"""A non-editable install into a fresh venv, used from another folder, parses a model.

This proves the grammars ship inside the wheel: the fresh venv sees the installed package only,
never the source tree. Its third-party dependencies come from the current environment through a
.pth file (so the test needs no network), which does not activate the editable install here.
"""

from __future__ import annotations

import os
import subprocess
import sys
import sysconfig
from pathlib import Path

from .conftest import MODELS, ROOT


def _run(cmd, **kw):
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=600, **kw)
    assert proc.returncode == 0, f"{cmd}\n{proc.stdout}\n{proc.stderr}"
    return proc


def test_wheel_installed_in_a_fresh_venv_parses_from_another_folder(tmp_path):
    dist = tmp_path / "dist"
    _run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "--quiet",
          "-w", str(dist), str(ROOT)])
    wheel = next(dist.glob("nnsynth-*.whl"))

    venv = tmp_path / "venv"
    _run([sys.executable, "-m", "venv", "--without-pip", str(venv)])
    python = venv / "bin" / "python"
    _run([sys.executable, "-m", "pip", "--python", str(python), "install", "--no-deps", "--quiet", str(wheel)])
    site = Path(_run([str(python), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"]).stdout.strip())
    (site / "zz_test_dependencies.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")

    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    where = _run([str(python), "-c", "import nnsynth_spec, nnsynth_spec.syntax as s; "
                  "print(nnsynth_spec.__file__); print(s.grammar_dir())"], cwd=elsewhere, env=env).stdout.split()
    assert all(str(venv) in w for w in where), where
    assert Path(where[1], "nnm.lark").is_file() and Path(where[1], "ltl.lark").is_file()

    proc = _run([str(venv / "bin" / "nnsynth-check"), "parse", str(MODELS / "robot2d" / "robot2d.nnm")],
                cwd=elsewhere, env=env)
    assert "# grid: 1600 cells x 441 inputs" in proc.stdout
    proc = _run([str(venv / "bin" / "nnsynth-check"), "parse", str(MODELS / "robot2d" / "reach-avoid.ltl")],
                cwd=elsewhere, env=env)
    assert "require !obst U[0,16] goal" in proc.stdout
    # the shipped models come with the wheel: examples copies them out of the installed package
    proc = _run([str(venv / "bin" / "nnsynth-check"), "examples", "ex"], cwd=elsewhere, env=env)
    assert f"{sum(1 for m in MODELS.iterdir() if m.is_dir())} models copied" in proc.stdout
    copied = elsewhere / "ex" / "robot2d" / "expert.csv"
    assert copied.read_bytes() == (MODELS / "robot2d" / "expert.csv").read_bytes()
    proc = _run([str(venv / "bin" / "nnsynth-check"), "parse", "ex/room5d/room5d.nnm"], cwd=elsewhere, env=env)
    assert "model room5d" in proc.stdout
    # the metadata a package index shows
    meta = _run([str(python), "-c", "import importlib.metadata as m; d = m.metadata('nnsynth'); "
                 "print(d['License-Expression']); print(len(d.get_all('Classifier'))); "
                 "print(sorted(p.name for p in m.files('nnsynth') if p.name == 'LICENSE'))"],
                cwd=elsewhere, env=env).stdout.split("\n")
    assert meta[0] == "MIT" and int(meta[1]) >= 10 and "LICENSE" in meta[2]


def test_examples_never_overwrite(tmp_path):
    import io

    from nnsynth_spec.cli import main

    out = io.StringIO()
    assert main(["examples", str(tmp_path / "ex")], out=out, err=io.StringIO()) == 0
    assert sorted(p.name for p in (tmp_path / "ex").iterdir()) == sorted(
        p.name for p in MODELS.iterdir() if p.is_dir() and any(p.glob("*.nnm")))
    (tmp_path / "ex" / "robot2d" / "robot2d.nnm").write_text("edited")
    err = io.StringIO()
    assert main(["examples", str(tmp_path / "ex")], out=io.StringIO(), err=err) == 2
    assert "E012" in err.getvalue() and (tmp_path / "ex" / "robot2d" / "robot2d.nnm").read_text() == "edited"
