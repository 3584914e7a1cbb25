"""Export to Storm and PRISM: the exported models checked by stormpy agree with our DP per initial
cell — the exhaustive MDP, a guided run's action windows, and a controller's Markov chain; on a tiny
1-d model and on a coarsened robot. Skipped without stormpy (.ci/run installs it)."""

from __future__ import annotations

import io
import json
from pathlib import Path

import numpy as np
import pytest

from nnsynth_spec import Diagnostic, model_from_text, spec_from_text
from nnsynth_spec.abstraction import refined
from nnsynth_spec.cli import main
from nnsynth_spec.engine import Problem, evaluate_policy, synthesize
from nnsynth_spec.export import build, write

from .conftest import MODELS

stormpy = pytest.importorskip("stormpy", reason="stormpy is not installed (pip install 'nnsynth[storm]')")

LINE = ("model line\nstate x in [0, 4] step 1\ninput u in [-1, 1] step 0.5\n"
        "dynamics { x' = 0.8 * x + u + 0.3 }\nnoise gaussian std 0.6\ncutoff probability 1e-3\n")
LINE_SPEC = "region a = x in [3, 4]\nregion b = x in [0, 1]\nrequire !b U[0,3] a\nprobability >= 0.5\n"


def coarse_robot():
    text = (MODELS / "robot2d" / "robot2d.nnm").read_text().replace("step 0.5", "step 1").replace("step 0.1", "step 1")
    model = model_from_text(text.split("guide {")[0])
    return model, spec_from_text((MODELS / "robot2d" / "reach-avoid.ltl").read_text(), model)


RING = ("model ring\nstate x in [0, 2] cells 4\nstate th in [0, 1] cells 5 periodic\ninput u in [-0.4, 0.4] points 3\n"
        "dynamics { x' = x + 0.4 * cos(6.283185307179586 * th)\n th' = th + u }\nnoise gaussian std [0.2, 0.15]\n")
RING_SPEC = "region goal = x in [1.5, 2]\nhorizon 4\nrequire F[0,4] goal\nprobability >= 0.5\n"
CASES = {"line": lambda: (lambda m: (m, spec_from_text(LINE_SPEC, m)))(model_from_text(LINE)), "robot": coarse_robot,
         "ring": lambda: (lambda m: (m, spec_from_text(RING_SPEC, m)))(model_from_text(RING))}  # a periodic angle


def _storm_values(ex, tmp_path, fmt):
    paths = write(ex, tmp_path / "model.drn" if fmt == "drn" else tmp_path / "model", fmt)
    if fmt == "drn":
        built = stormpy.build_model_from_drn(str(paths[0]))
    else:
        built = stormpy.build_model_from_explicit(str(paths[0]), str(paths[1]))
    assert built.nr_states == ex.n_states and built.nr_transitions == ex.n_transitions
    result = stormpy.model_checking(built, stormpy.parse_properties(ex.property)[0], only_initial_states=False)
    values = np.array(result.get_value_vector())
    cells = np.flatnonzero(ex.cell_state >= 0)
    return cells, values[ex.cell_state[cells]]


@pytest.mark.parametrize("fmt", ["drn", "prism"])
@pytest.mark.parametrize("case", sorted(CASES))
def test_exhaustive_mdp_agrees_with_storm(case, fmt, tmp_path):
    model, spec = CASES[case]()
    ours = synthesize(model, spec)
    ex = build(model, spec)
    assert ex.kind == "mdp" and ex.property == 'Pmax=? [F "accept"]'
    cells, storm = _storm_values(ex, tmp_path, fmt)
    np.testing.assert_allclose(storm, ours.v_init[cells], rtol=0, atol=1e-9)


@pytest.mark.parametrize("fmt", ["drn", "prism"])
@pytest.mark.parametrize("case", sorted(CASES))
def test_controller_markov_chain_and_guided_windows_agree_with_storm(case, fmt, tmp_path):
    model, spec = CASES[case]()
    problem = Problem(model, spec)
    rng = np.random.default_rng(0)
    cand = rng.integers(0, model.n_inputs, size=(spec.horizon, problem.n_cells, 2))
    local = synthesize(model, spec, "local", candidates=cand, problem=problem)
    ex = build(model, spec, cand)
    cells, storm = _storm_values(ex, tmp_path, fmt)
    np.testing.assert_allclose(storm, local.v_init[cells], rtol=0, atol=1e-9)
    controller = tuple(rng.integers(0, model.n_inputs, size=c.shape) for c in local.controller)
    _, v = evaluate_policy(problem, controller)
    chain = build(model, spec, controller=controller)
    assert chain.kind == "dtmc" and chain.property == 'P=? [F "accept"]'
    cells, storm = _storm_values(chain, tmp_path, fmt)
    np.testing.assert_allclose(storm, v[cells], rtol=0, atol=1e-9)


def test_partial_labels_are_refused():
    model = model_from_text(LINE)
    spec = spec_from_text("region a = x in [2.5, 4]\nrequire F[0,3] a\nprobability >= 0.5\n", model)
    with pytest.raises(Diagnostic) as info:
        build(model, spec)
    assert info.value.code == "E007" and "game" in info.value.message
    assert "the first: the cell [" in info.value.message and "partly in " in info.value.message  # where, not an index


def test_cli_export_of_a_certificate(tmp_path):
    mp, sp = tmp_path / "line.nnm", tmp_path / "reach.ltl"
    mp.write_text(LINE)
    sp.write_text(LINE_SPEC)
    err = io.StringIO()
    assert main([str(mp), str(sp), "--mode", "guided", "--out", str(tmp_path / "c"), "--mc", "200", "--no-report",
                 "--iterations", "1",
                 "--local-actions", "2", "--epochs", "3"], out=io.StringIO(), err=err) in (0, 1)
    cert = tmp_path / "c" / "certificate.json"
    for actions, kind in (("controller", "DTMC"), ("guided", "MDP"), ("all", "MDP")):
        out = io.StringIO()
        code = main(["export", str(mp), str(sp), "--format", "drn", "-o", str(tmp_path / f"{actions}.drn"),
                     "--controller", str(cert), "--actions", actions], out=out, err=err)
        assert code == 0, err.getvalue()
        assert f": {kind} with" in out.getvalue() and "check: P" in out.getvalue()
        assert Path(tmp_path / f"{actions}.drn").is_file()
    # the certificate's chain against its own values
    built = stormpy.build_model_from_drn(str(tmp_path / "controller.drn"))
    values = np.array(stormpy.model_checking(built, stormpy.parse_properties('P=? [F "accept"]')[0],
                                             only_initial_states=False).get_value_vector())
    with np.load(tmp_path / "c" / "controller.npz") as z:
        v_init = z["v_init"]
    model = model_from_text(LINE)
    # the controller lives on the grid the run refined to (docs/objectives.md)
    refine = json.loads(cert.read_text())["interval"]["refine"]
    ex = build(*refined(model, spec_from_text(LINE_SPEC, model), refine))
    cells = np.flatnonzero(ex.cell_state >= 0)
    np.testing.assert_allclose(values[ex.cell_state[cells]], v_init[cells], rtol=0, atol=1e-9)
    # a certificate of other files is refused
    other = tmp_path / "other.ltl"
    other.write_text(LINE_SPEC.replace("0.5", "0.6"))
    bad = io.StringIO()
    assert main(["export", str(mp), str(other), "-o", str(tmp_path / "x.drn"), "--controller", str(cert)],
                out=io.StringIO(), err=bad) == 2
    assert "E004" in bad.getvalue() and "sha256 differs" in bad.getvalue()
