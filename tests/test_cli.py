"""nnsynth-check parse: output parses back, sizes, exit codes, no tracebacks."""

from __future__ import annotations

import io
import subprocess
import sys

import pytest

from nnsynth_spec import model_from_text, spec_from_text
from nnsynth_spec.cli import main

from .conftest import DATA, MODELS


def run(*args):
    out, err = io.StringIO(), io.StringIO()
    code = main(list(args), out=out, err=err)
    return code, out.getvalue(), err.getvalue()


@pytest.mark.parametrize("path, sizes", [
    ("robot2d/robot2d.nnm", "1600 cells x 441 inputs"),
    ("robot2d-paper/robot2d-paper.nnm", "1600 cells x 441 inputs"),
    ("room5d/room5d.nnm", "7776 cells x 441 inputs"),
    ("traffic5d/traffic5d.nnm", "12500 cells x 10000 inputs"),
])
def test_parse_model_prints_sizes_and_parseable_text(path, sizes):
    code, out, err = run("parse", str(MODELS / path))
    assert code == 0 and err == ""
    assert f"# grid: {sizes}" in out
    from nnsynth_spec import load_model
    assert model_from_text(out, path=str(MODELS / path)) == load_model(MODELS / path)


def test_parse_spec_with_and_without_model_flag():
    spec = MODELS / "robot2d" / "reach-avoid.ltl"
    code, out, _ = run("parse", str(spec), "--model", str(MODELS / "robot2d" / "robot2d.nnm"))
    assert code == 0
    assert "1600 cells x 441 inputs" in out and "the trace is x_0 .. x_16" in out
    code2, out2, _ = run("parse", str(spec))  # the only .nnm beside it
    assert code2 == 0 and out2 == out
    from nnsynth_spec import load_model
    model = load_model(MODELS / "robot2d" / "robot2d.nnm")
    assert spec_from_text(out, model) is not None


def test_spec_without_a_findable_model_is_bad_input(tmp_path):
    spec = tmp_path / "s.ltl"
    spec.write_text("region a = x in [0, 1]\nrequire G[0,2] a\nprobability >= 0.5\n")
    code, out, err = run("parse", str(spec))
    assert code == 2 and "needs its model" in err and "--model" in err


def test_missing_file_and_usage_errors():
    assert run("parse", "nowhere.nnm")[0] == 2
    assert run("frobnicate")[0] == 2
    assert run()[0] == 2
    assert run("parse", str(MODELS / "robot2d" / "robot2d.nnm"), "--model", "x.nnm")[0] == 2


def test_warnings_go_to_stderr(tmp_path):
    path = tmp_path / "w.nnm"
    path.write_text("model w\nstate x in [-1, 1] step 1\ninput u in [0, 1] step 1\n"
                    "dynamics { x' = log(x) + u }\nnoise gaussian std 1\n")
    code, out, err = run("parse", str(path))
    assert code == 0
    assert "warning[W401]" in err and f"{path}:4:" in err


def test_console_script_runs_as_a_program():
    proc = subprocess.run([sys.executable, "-m", "nnsynth_spec", "parse", str(DATA / "bad" / "m_unknown_name.nnm")],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr
    assert "m_unknown_name.nnm:8:12: error[E220]: unknown name 'gian'" in proc.stderr
    assert "did you mean 'gain'?" in proc.stderr


def test_internal_errors_exit_3_without_traceback(monkeypatch):
    import nnsynth_spec.cli as cli

    def boom(*a, **k):
        raise RuntimeError("kaboom")

    monkeypatch.setattr(cli, "load_model", boom)
    code, _, err = run("parse", str(MODELS / "robot2d" / "robot2d.nnm"))
    assert code == 3 and "internal error: RuntimeError: kaboom" in err and "Traceback" not in err
    code, _, err = run("--debug", "parse", str(MODELS / "robot2d" / "robot2d.nnm"))
    assert code == 3 and "Traceback" in err


def test_automaton_command_lists_states_and_layers():
    code, out, err = run("automaton", str(MODELS / "robot2d" / "reach-avoid.ltl"))
    assert code == 0, err
    assert "19 states (17 live, accepting sink 2, rejecting sink 3)" in out
    assert "->   0  no              !obst U[0,16] goal" in out
    assert "live states per layer t = 0..16: " + " ".join(["1"] * 16 + ["0"]) in out
    assert "#   goal: 16 / 0 / 1584" in out


def test_automaton_command_dot():
    code, out, _ = run("automaton", str(MODELS / "room5d" / "safety.ltl"), "--dot")
    assert code == 0 and out.startswith('digraph "safety" {') and out.rstrip().endswith("}")


def test_automaton_command_bad_spec_exits_2():
    code, _, err = run("automaton", str(DATA / "bad" / "s_unknown_region.ltl"), "--model", str(DATA / "plant.nnm"))
    assert code == 2 and "error[E310]" in err
