"""The command line under stress: options checked before any work, margins that cannot be computed,
one horizon rule, masses over every step used, interrupts, permissions, atomic exports, warnings."""

from __future__ import annotations

import io
import json
import os
import signal
import stat
import subprocess
import sys
import time

import pytest

from nnsynth_spec import cli, load_model, load_spec
from nnsynth_spec.cli import main
from nnsynth_spec.engine import synthesize

from .conftest import ROOT
from .test_certificate import SPEC
from .test_engine import PLANE


@pytest.fixture
def toy(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "plane.nnm").write_text(PLANE.format(cutoff="cutoff probability 0.01"))
    (tmp_path / "reach.ltl").write_text(SPEC.format(p=0.2))
    return tmp_path / "plane.nnm", tmp_path / "reach.ltl"


def _run(argv):
    """Exit code, standard output and error, and how often the synthesis was started."""
    out, err = io.StringIO(), io.StringIO()
    started = []
    real = cli._synthesise

    def counted(*args, **kwargs):
        started.append(args)
        return real(*args, **kwargs)

    cli._synthesise = counted
    try:
        code = main([str(a) for a in argv], out=out, err=err)
    finally:
        cli._synthesise = real
    return code, out.getvalue(), err.getvalue(), len(started)


@pytest.mark.parametrize("option", [
    "--lipschitz=0", "--lipschitz=-1e6", "--local-actions=0", "--iterations=0", "--epochs=0", "--batch-size=0",
    "--learning-rate=0", "--learning-rate=inf", "--max-memory=inf", "--max-memory=nan", "--max-memory=-1G",
    "--max-memory=1e30T", "--seed=-1", "--mc=-5", "--refine=0", "--mc-seed=99999999999999999999999",
])
def test_bad_option_values_are_usage_errors_before_any_work(toy, option):
    code, _, err, started = _run([*toy, "--exhaustive", option, "--out", "o"])
    assert code == 2 and "Traceback" not in err and "internal error" not in err
    assert option.split("=")[0] in err and started == 0


def test_an_out_that_is_a_file_is_refused_before_the_synthesis(toy, tmp_path):
    (tmp_path / "taken").write_text("x")
    for out in ("taken", "taken/sub"):
        code, _, err, started = _run([*toy, "--exhaustive", "--out", out])
        assert code == 2 and "E010" in err and "is a file" in err and started == 0
    code, _, err, _ = _run([*toy, "--exhaustive", "--out", "/proc/nnsynth-cannot-write-here"])
    assert code == 2 and "E010" in err and "cannot be written" in err
    code, _, err, _ = _run([*toy, "--exhaustive", "--out", "o", "--junit", str(tmp_path)])
    assert code == 2 and "E010" in err and "is a folder" in err
    code, _, err, _ = _run(["export", *toy, "-o", str(tmp_path)])
    assert code == 2 and "E010" in err


SQRT_MODEL = """model tank
state h1 in [0, 2] step 0.25
input q in [0, 1] points 3
dynamics {
  h1' = h1 - 0.3 * sqrt(h1) + 0.4 * q
}
noise gaussian std 0.2
"""
SQRT_SPEC = "region ok = h1 in [0.5, 1.5]\nrequire G[0,4] ok\nprobability >= 0.1\n"


def test_a_margin_that_cannot_be_computed_is_unavailable_and_the_run_goes_on(tmp_path, monkeypatch):
    """sqrt(h1) on h1 in [0, 2]: the derivative 1 / (2 sqrt(h1)) may divide by 0 (the fuzzing
    campaign's new-user case, which aborted the certificate stage with E402)."""
    monkeypatch.chdir(tmp_path)
    (tmp_path / "tank.nnm").write_text(SQRT_MODEL)
    (tmp_path / "ok.ltl").write_text(SQRT_SPEC)
    code, out, err, started = _run(["tank.nnm", "ok.ltl", "--exhaustive", "--mc", "200", "--json", "--no-report"])
    assert code in (0, 1) and started == 1, err  # (what the refusals above count: one synthesis here)
    m = json.loads(out)["margin"]
    assert m["value"] is None and m["lipschitz_f"] is None and not m["holds"] and not m["sound"]
    assert "unavailable" in m["reason"] and "h1" in m["lipschitz_unavailable"]
    # a declared L_f gives ς for information, but cannot carry the verdict: nothing can check it
    code, out, err, _ = _run(["tank.nnm", "ok.ltl", "--exhaustive", "--mc", "200", "--json", "--no-report",
                              "--lipschitz", "1e-12"])
    m = json.loads(out)["margin"]
    assert m["value"] is not None and m["value"] < 1e-6 and not m["holds"] and not m["sound"]
    assert "for information only" in m["reason"]
    assert main(["verify", "nnsynth-out/tank-ok/certificate.json"], out=io.StringIO(), err=io.StringIO()) == code
    # the guided loop too (it used to compute the margin without the declared value, and crash)
    code, out, err, _ = _run(["tank.nnm", "ok.ltl", "--iterations", "1", "--hidden", "8", "--lift-epochs", "5",
                              "--mc", "100", "--json", "--no-report", "--lipschitz", "3"])
    assert code in (0, 1), err
    assert json.loads(out)["margin"]["lipschitz_declared"] == 3


def test_the_horizon_rule_is_the_same_with_an_unbounded_operator_beside(toy, tmp_path):
    model = load_model(toy[0])
    from nnsynth_spec.diagnostics import SpecError
    from nnsynth_spec.spec import spec_from_text

    regions = "region goal = x1 in [2, 3]\nregion safe = x2 in [0, 2]\n"
    for formula in ("G[0,10] safe", "G[0,10] safe & F goal", "F goal & G[0,10] safe", "X G[0,9] safe | goal U goal"):
        with pytest.raises(SpecError) as info:
            spec_from_text(regions + f"horizon 5\nrequire {formula}\nprobability >= 0.5\n", model)
        assert info.value.code == "E313" and "10" in info.value.message and "horizon 10" in info.value.hint
    spec = spec_from_text(regions + "horizon 10\nrequire G[0,10] safe & F goal\nprobability >= 0.5\n", model)
    assert spec.horizon == 10


def test_masses_are_the_largest_over_every_step_used(tmp_path):
    """A horizon longer than the formula's depth leaves the last layers without live states; the
    exhaustive run's masses must still be those of the pairs it used (they were 0 before)."""
    base = PLANE.format(cutoff="cutoff probability 0.01")
    model = load_model_text(tmp_path, base)
    short = load_spec_text(tmp_path, model, "region goal = x1 in [2, 3]\nrequire F[0,2] goal\nprobability >= 0.1\n")
    long = load_spec_text(tmp_path, model, "region goal = x1 in [2, 3]\nhorizon 6\nrequire F[0,2] goal\n"
                                           "probability >= 0.1\n")
    a, b = synthesize(model, short), synthesize(model, long)
    assert a.max_dropped_mass > 1e-4 and a.max_outside_mass > 0
    assert b.max_dropped_mass == pytest.approx(a.max_dropped_mass, rel=1e-12)
    assert b.max_outside_mass == pytest.approx(a.max_outside_mass, rel=1e-12)


def load_model_text(folder, text):
    (folder / "m.nnm").write_text(text)
    return load_model(folder / "m.nnm")


def load_spec_text(folder, model, text):
    path = folder / f"s{abs(hash(text))}.ltl"
    path.write_text(text)
    return load_spec(path, model)


def test_files_respect_the_umask(toy, tmp_path):
    old = os.umask(0o027)
    try:
        code, *_ = _run([*toy, "--exhaustive", "--mc", "100", "--out", "o", "--junit", "j.xml"])
        assert code in (0, 1)
        assert _run(["export", *toy, "-o", "x.drn"])[0] == 0
    finally:
        os.umask(old)
    for f in ("o/certificate.json", "o/controller.npz", "o/report.html", "j.xml", "x.drn"):
        assert stat.S_IMODE((tmp_path / f).stat().st_mode) == 0o640, f


def test_export_is_atomic(toy, tmp_path, monkeypatch):
    import nnsynth_spec.export as export

    target = tmp_path / "x.drn"
    target.write_text("the previous export\n")

    def broken(ex, fh, comment=""):
        fh.write("half a file")
        raise KeyboardInterrupt

    monkeypatch.setattr(export, "write_drn", broken)
    code, _, err, _ = _run(["export", *toy, "-o", target])
    assert code == 130 and "interrupted" in err
    assert target.read_text() == "the previous export\n"
    assert sorted(p.name for p in tmp_path.iterdir() if p.name.startswith(".")) == []


def _cli(*args, **kw):
    return subprocess.Popen([sys.executable, "-m", "nnsynth_spec", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, cwd=ROOT, **kw)


@pytest.mark.parametrize("delay, after_start", [(0.2, False), (0.5, False), (0.0, True), (1.0, True)])
def test_ctrl_c_at_any_moment_exits_130_with_one_line(delay, after_start, tmp_path):
    """During the imports of numpy, torch and matplotlib (the first half second; an interrupt inside a C
    extension's import used to surface as an ImportError traceback), and once the run has begun. (The
    Python interpreter's own start-up, its first tens of milliseconds, runs no nnsynth code.)"""
    proc = _cli("models/robot2d/robot2d.nnm", "models/robot2d/reach-avoid.ltl", "--exhaustive",
                "--out", str(tmp_path / "out"))
    if after_start:
        proc.stderr.readline()  # the first phase line: every import is done
    time.sleep(delay)
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=60)
    if proc.returncode == 130:
        assert "Traceback" not in err and "KeyboardInterrupt" not in err
        said = [line for line in err.splitlines() if line.strip() and not line.startswith("[")]
        assert len(said) == 1 and said[0].startswith("interrupted"), err
    else:  # the run finished before the signal arrived
        assert proc.returncode in (0, 1)


def test_numpy_warnings_never_reach_the_user(tmp_path):
    (tmp_path / "hot.nnm").write_text("model hot\nstate x in [0, 800] step 100\ninput u in [0, 1] points 2\n"
                                      "dynamics {\n  x' = exp(x) * u + x\n}\nnoise gaussian std 1\n")
    (tmp_path / "s.ltl").write_text("region a = x in [0, 100]\nrequire G[0,2] a\nprobability >= 0.5\n")
    proc = _cli(str(tmp_path / "hot.nnm"), str(tmp_path / "s.ltl"), "--exhaustive", "--out", str(tmp_path / "o"))
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 2, err
    assert "Warning" not in err and "Traceback" not in err


def test_an_init_no_cell_meets_is_a_located_error(toy):
    toy[1].write_text("region goal = x1 in [2, 3]\ninit goal & !goal\nrequire F[0,2] goal\nprobability >= 0.5\n")
    code, _, err, _ = _run([*toy, "--exhaustive", "--mc", "50", "--out", "o"])
    assert code == 2 and "reach.ltl:2:6: error[E319]" in err and "init goal & !goal" in err


@pytest.mark.parametrize("std, code", [("1e300", 2), ("1e-320", 1)])
def test_extreme_noise_is_refused_or_computed(tmp_path, monkeypatch, std, code):
    """std 1e300 ended in an internal error in the kernel (a window wider than any integer); noise
    that wide is now refused (E237), while a subnormal one is computed like any small noise."""
    monkeypatch.chdir(tmp_path)
    (tmp_path / "m.nnm").write_text("model m\nstate x in [0, 1] step 0.25\ninput u in [0, 1] points 2\n"
                                    f"dynamics {{\n  x' = 0.5 * x + 0.1 * u\n}}\nnoise gaussian std {std}\n")
    (tmp_path / "a.ltl").write_text("region a = x in [0, 0.5]\nrequire G[0,2] a\nprobability >= 0.9\n")
    got, _, err, _ = _run(["m.nnm", "a.ltl", "--exhaustive", "--mc", "100", "--out", "o", "--no-report"])
    assert got == code and "internal error" not in err
    if code == 2:
        assert "m.nnm:7:20: error[E237]" in err
