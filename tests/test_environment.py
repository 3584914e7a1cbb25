"""The environment's faults end in exit 2 with one line, never in exit 3 ("internal error: a bug in
nnsynth"): a full disk, a quota, a read-only file system, a folder one may not write to or an I/O
error while an output is written (nnsynth_spec/environment.py), and a standard output that is full
(> /dev/full) or closed (| true: exit 2, nothing said). docs/cli.md, "Exit codes"."""

from __future__ import annotations

import errno
import io
import json
import os
import subprocess
import sys
import tempfile

import pytest

from nnsynth_spec.cli import main

from .conftest import MODELS, ROOT

MODEL = """model m
state x in [0, 4] cells 4
input u in [-1, 1] points 3
dynamics {
  x' = x + u
}
noise gaussian std 0.5
cutoff probability 1e-3
"""
SPEC = "region goal = x in [3, 4]\nrequire F[0,3] goal\nprobability >= 0.5\n"


@pytest.fixture
def toy(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "m.nnm").write_text(MODEL)
    (tmp_path / "s.ltl").write_text(SPEC)
    return tmp_path


def run(*args):
    out, err = io.StringIO(), io.StringIO()
    code = main([str(a) for a in args], out=out, err=err)
    return code, out.getvalue(), err.getvalue()


def failing(monkeypatch, name, code):
    """``name`` ("os.fsync": the data's write-back; "tempfile.mkstemp": creating the file) refuses
    with ``code``, as a full disk (ENOSPC, EDQUOT, EIO) or a read-only or forbidden folder would."""
    def refuse(*args, **kwargs):
        raise OSError(code, os.strerror(code))

    module, attr = name.split(".")
    monkeypatch.setattr({"os": os, "tempfile": tempfile}[module], attr, refuse)


def one_error_line(code, err, *needles):
    assert code == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error[E010]: cannot write "), err
    assert all(n in lines[0] for n in needles), err
    assert "internal error" not in err and "Traceback" not in err


def test_a_full_disk_while_the_certificate_is_written_is_one_line_and_exit_2(toy, monkeypatch):
    failing(monkeypatch, "os.fsync", errno.ENOSPC)
    code, out, err = run("m.nnm", "s.ltl", "--exhaustive", "--mc", "100", "--no-report", "--quiet", "--out", "o")
    one_error_line(code, err, "o/controller.npz", os.strerror(errno.ENOSPC))
    assert not (toy / "o" / "certificate.json").exists()
    assert [p.name for p in (toy / "o").iterdir() if p.name.endswith(".tmp")] == []  # nothing half-written


@pytest.mark.parametrize("name, code", [("os.fsync", errno.ENOSPC), ("os.fsync", errno.EDQUOT),
                                        ("os.fsync", errno.EIO), ("tempfile.mkstemp", errno.EROFS),
                                        ("tempfile.mkstemp", errno.EACCES)])
def test_an_export_the_file_system_refuses_is_one_line_naming_the_file(toy, monkeypatch, name, code):
    failing(monkeypatch, name, code)
    one_error_line(*run("export", "m.nnm", "s.ltl", "-o", "x.drn")[::2], "x.drn", os.strerror(code))


def test_json_says_it_too(toy, monkeypatch):
    failing(monkeypatch, "tempfile.mkstemp", errno.EROFS)
    code, out, err = run("m.nnm", "s.ltl", "--exhaustive", "--mc", "0", "--no-report", "--json", "--out", "o")
    failure = json.loads(out)
    assert code == 2 and failure["exit_code"] == 2 and failure["code"] == "E010" and failure["kind"] == "input"
    assert "controller.npz" in failure["message"] and "Read-only file system" in failure["message"]


def test_a_device_that_is_full_is_one_line(toy):
    if not os.path.exists("/dev/full"):
        pytest.skip("no /dev/full here")
    one_error_line(*run("export", "m.nnm", "s.ltl", "-o", "/dev/full")[::2], "/dev/full")


def _parse(module, stdout):
    """``python -m module parse robot2d.nnm`` with ``stdout``: (exit status, stderr)."""
    return subprocess.Popen([sys.executable, "-m", module, "parse", str(MODELS / "robot2d" / "robot2d.nnm")],
                            stdout=stdout, stderr=subprocess.PIPE, cwd=ROOT, text=True)


@pytest.mark.parametrize("module", ["nnsynth_spec", "nnsynth_spec.cli"])  # os._exit, and the interpreter's own exit
def test_a_closed_standard_output_ends_quietly_with_exit_2(module):
    proc = _parse(module, subprocess.PIPE)
    assert proc.stdout is not None
    proc.stdout.close()  # the reader went away before the first line (| true)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 2, err
    assert err == ""  # nothing said: no traceback, no "Exception ignored ... BrokenPipeError"


@pytest.mark.parametrize("module", ["nnsynth_spec", "nnsynth_spec.cli"])
def test_a_full_standard_output_is_one_line_and_exit_2(module):
    if not os.path.exists("/dev/full"):
        pytest.skip("no /dev/full here")
    with open("/dev/full", "w") as full:
        proc = _parse(module, full)
        _, err = proc.communicate(timeout=60)
    assert proc.returncode == 2, err
    assert err.strip() == "error[E010]: cannot write standard output: No space left on device"
