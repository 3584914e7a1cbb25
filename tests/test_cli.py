"""nnsynth-check: parse output parses back, sizes, runs and their certificates, exit codes, no tracebacks."""

from __future__ import annotations

import io
import json
import subprocess
import sys
from pathlib import Path

import pytest

from nnsynth_spec import model_from_text, spec_from_text
from nnsynth_spec.cli import main

from .conftest import DATA, MODELS


@pytest.fixture(autouse=True)
def _in_tmp(tmp_path, monkeypatch):
    # runs write nnsynth-out/<model>-<spec>/ into the working folder
    monkeypatch.chdir(tmp_path)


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


TINY_MODEL = ("model line\nstate x in [0, 4] step 1\ninput u in [-1, 1] step 1\n"
              "dynamics { x' = x + u }\nnoise gaussian std 0.5\ncutoff probability 1e-3\n")
TINY_SPEC = "region goal = x in [3, 4]\nrequire F[0,3] goal\nprobability >= 0.5\n"


def _tiny(tmp_path, model_text=TINY_MODEL, spec_text=TINY_SPEC):
    model = tmp_path / "line.nnm"
    model.write_text(model_text)
    spec = tmp_path / "reach.ltl"
    spec.write_text(spec_text)
    return model, spec


def test_run_exhaustive_json(tmp_path):
    import json

    model, spec = _tiny(tmp_path)
    code, out, err = run(str(model), str(spec), "--exhaustive", "--json")
    assert code == 0, err
    s = json.loads(out)
    for key in ("mode", "cells", "actions", "v_avg", "v_min", "v_max", "max_dropped_mass", "seconds"):
        assert key in s
    assert (s["mode"], s["cells"], s["actions"], s["actions_per_cell"]) == ("exhaustive", 4, 3, 3)
    assert 0.5 <= s["v_min"] <= s["v_avg"] <= s["v_max"] <= 1
    assert s["meets_threshold"] is True
    written = tmp_path / "nnsynth-out" / "line-reach" / "certificate.json"
    assert s["certificate"] == str(Path("nnsynth-out") / "line-reach" / "certificate.json") and written.is_file()
    assert s["certified"] is (s["interval"]["holds"] or s["margin"]["holds"])


def test_run_table_and_exit_1_below_threshold(tmp_path):
    model, spec = _tiny(tmp_path)
    spec.write_text("region goal = x in [3, 4]\nrequire X goal\nprobability >= 0.99 everywhere\n")
    code, out, _ = run(str(model), str(spec), "--exhaustive")
    assert code == 1
    assert "exhaustive synthesis" in out and "does NOT meet" in out


def test_run_auto_is_the_default_and_says_what_it_chose(tmp_path):
    import json

    model, spec = _tiny(tmp_path)
    code, out, err = run(str(model), str(spec), "--json", "--mc", "0", "--no-report")
    assert code in (0, 1), err
    s = json.loads(out)
    choice = s["mode_choice"]
    assert choice["requested"] == "auto" and choice["chosen"] == s["mode"] == "exhaustive"
    assert choice["exhaustive_seconds"] < choice["guided_seconds"] and "estimated" in choice["reason"]
    code, table, _ = run(str(model), str(spec), "--mc", "0", "--no-report")
    assert "--mode auto chose exhaustive" in table
    code, _, err = run(str(model), str(spec), "--exhaustive", "--mode", "guided")
    assert code == 2 and "contradicts" in err


def test_run_guided(tmp_path):
    import json

    model, spec = _tiny(tmp_path)
    code, out, err = run(str(model), str(spec), "--mode", "guided", "--json", "--iterations", "2",
                         "--local-actions", "2", "--batch-size", "64", "--epochs", "5", "--seed", "3")
    assert code == 0, err
    s = json.loads(out)
    assert s["mode"] == "guided" and s["actions_per_cell"] == 2 and len(s["rounds"]) <= 2
    assert "coarsened" in s["bootstrap"] and s["margin"]["value"] > 0
    assert "mode_choice" not in s and set(s["guided_phases"]) == {"imitation", "lift", "projection", "synthesis",
                                                                   "other"}
    code, table, _ = run(str(model), str(spec), "--mode", "guided", "--iterations", "1", "--local-actions", "2",
                         "--epochs", "5")
    assert "guided synthesis" in table and "margin" in table and "bootstrapped" in table


def test_run_guided_with_a_missing_expert_file(tmp_path):
    model, spec = _tiny(tmp_path)
    code, _, err = run(str(model), str(spec), "--expert", str(tmp_path / "none.csv"))
    assert code == 2 and "no such file" in err


def test_run_refuses_what_cannot_fit(tmp_path):
    model, spec = _tiny(tmp_path)
    code, _, err = run(str(model), str(spec), "--exhaustive", "--max-memory", "1k")
    assert code == 2 and "memory budget" in err and "--max-memory" in err


def test_sizes_parse():
    from nnsynth_spec.cli import parse_size

    assert parse_size("8G") == 8 << 30 and parse_size("512M") == 512 << 20 and parse_size("1.5GiB") == int(1.5 * 2**30)
    assert parse_size("1000") == 1000


def test_run_with_dynamics_undefined_on_the_grid(tmp_path):
    model, spec = _tiny(tmp_path, "model bad\nstate x in [-1, 1] step 0.5\ninput u in [0, 1] step 1\n"
                                  "dynamics { x' = log(x) + u }\nnoise gaussian std 0.5\n",
                        "region a = x in [0, 1]\nrequire G[0,2] a\nprobability >= 0.5\n")
    code, _, err = run(str(model), str(spec), "--exhaustive")
    assert code == 2 and "warning[W401]" in err
    assert "give nan at the cell centre (x = -0.75)" in err and "Traceback" not in err


def test_run_warns_about_unaligned_regions(tmp_path):
    model, spec = _tiny(tmp_path)
    spec.write_text("region goal = x in [2.5, 4]\nrequire F[0,3] goal\nprobability >= 0.5\n")
    code, _, err = run(str(model), str(spec), "--exhaustive", "--quiet")
    assert code in (0, 1) and "warning[W303]" in err and "not aligned with the grid" in err


def test_run_with_an_unusable_device(tmp_path):
    import torch

    model, spec = _tiny(tmp_path)
    code, _, err = run(str(model), str(spec), "--exhaustive", "--device", "nonsense")
    assert code == 2 and "error[E005]" in err
    if not torch.cuda.is_available():
        code, _, err = run(str(model), str(spec), "--exhaustive", "--device", "cuda")
        assert code == 2 and "no CUDA device" in err


def test_run_shows_phases_on_a_log_and_nothing_when_quiet(tmp_path):
    model, spec = _tiny(tmp_path)
    code, out, err = run(str(model), str(spec), "--exhaustive", "--mc", "200", "--no-report")
    assert code == 0
    for phase in ("parse", "abstraction and automaton", "synthesis", "interval bound",
                  "certificate (margin, Monte Carlo)", "writing"):
        assert f"] {phase}: done in " in err
    assert "time step 3/3" in err
    # the closing table
    assert "V_lo avg (sound bound)" in out and "CERTIFIED" in out and "check it again: nnsynth-check verify" in out
    code, _, quiet = run(str(model), str(spec), "--exhaustive", "--mc", "200", "--no-report", "--quiet")
    assert code == 0 and quiet == ""


def test_interrupted_run_leaves_no_certificate_that_looks_complete(tmp_path, monkeypatch):
    import nnsynth_spec.certificate as certificate

    model, spec = _tiny(tmp_path)
    folder = tmp_path / "out"
    assert run(str(model), str(spec), "--exhaustive", "--mc", "200", "--out", str(folder))[0] == 0
    assert (folder / "certificate.json").is_file() and (folder / "report.html").is_file()

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    # Ctrl-C while the controller file is being written: the earlier certificate (which named the earlier
    # controller) is gone, no temporary file is left, and the report went with it
    monkeypatch.setattr(certificate.np, "savez_compressed", interrupted)
    code, _, err = run(str(model), str(spec), "--exhaustive", "--mc", "200", "--out", str(folder))
    assert code == 130 and "interrupted" in err and "Traceback" not in err
    assert sorted(p.name for p in folder.iterdir()) == ["controller.npz"]
    monkeypatch.undo()
    # Ctrl-C during the synthesis: nothing is touched
    assert run(str(model), str(spec), "--exhaustive", "--mc", "200", "--out", str(folder))[0] == 0
    before = {p.name: p.stat().st_mtime_ns for p in folder.iterdir()}
    monkeypatch.setattr("nnsynth_spec.refinement.synthesize", interrupted)
    code, _, err = run(str(model), str(spec), "--exhaustive", "--out", str(folder))
    assert code == 130 and "synthesis: interrupted" in err
    assert {p.name: p.stat().st_mtime_ns for p in folder.iterdir()} == before


def test_the_summary_names_the_grids_the_refinement_tried(tmp_path, monkeypatch):
    """Uniform levels are named by their cells, an adaptive run's by its leaves."""
    monkeypatch.chdir(tmp_path)
    model, spec = _tiny(tmp_path, spec_text=TINY_SPEC.replace("0.5", "0.999"))  # not met: every level tried
    for refine, first in (("auto", "K=1 (4 cells)"), ("adaptive", "K=4 (4 leaves)")):
        out = io.StringIO()
        main([str(model), str(spec), "--exhaustive", "--mc", "0", "--no-report", "--refine", refine,
              "--max-cells", "16"], out=out, err=io.StringIO())
        line = next(x for x in out.getvalue().splitlines() if x.strip().startswith("refinement"))
        assert first in line and "None" not in line, line


def test_top_level_help_shows_the_main_usage_and_the_exit_codes():
    out = io.StringIO()
    assert main(["--help"], out=out, err=io.StringIO()) == 0
    text = out.getvalue()
    assert text.startswith("usage: nnsynth-check MODEL SPEC [options]")
    assert "exit codes: 0 certified" in text and "3 internal error" in text and "130 interrupted" in text
    run_help = io.StringIO()
    assert main(["m.nnm", "s.ltl", "--help"], out=run_help, err=io.StringIO()) == 0
    assert "-o DIR, --out DIR" in run_help.getvalue() and "-q, --quiet" in run_help.getvalue()


def test_quiet_prints_only_the_verdict_line_and_short_flags_work(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    model, spec = _tiny(tmp_path)
    out, err = io.StringIO(), io.StringIO()
    code = main([str(model), str(spec), "-e", "-q", "-o", "here", "-r", "1", "--mc", "200"], out=out, err=err)
    lines = out.getvalue().splitlines()
    assert len(lines) == 1 and lines[0].startswith("CERTIFIED " if code == 0 else "NOT CERTIFIED ")
    assert "here/certificate.json" in lines[0] and err.getvalue() == ""
    data = json.loads((tmp_path / "here" / "certificate.json").read_text())
    assert data["synthesis"]["mode"] == "exhaustive" and data["interval"]["refine"] == 1
