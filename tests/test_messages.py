"""Messages a new user met (issue 16, point 8): each mistake gets a hint that names the fix, and a
region no cell fits wholly is a warning that says what grid would fit one."""

from __future__ import annotations

import dataclasses
import io
import math

import pytest

from nnsynth_spec import Diagnostic, model_from_text, spec_from_text
from nnsynth_spec.abstraction import UniformGrid, label_cells
from nnsynth_spec.cli import main
from nnsynth_spec.console import _searched
from nnsynth_spec.margin import margin

MODEL = ("model m\nstate x in [0, 10] step 1\nstate y in [0, 10] step 1\ninput u in [-1, 1] step 1\n"
         "dynamics {{ x' = x + u\n y' = y }}\n{noise}\n")


def _hint(kind: str, text: str) -> str:
    with pytest.raises(Diagnostic) as info:
        if kind == "model":
            model_from_text(text)
        else:
            spec_from_text(text, model_from_text(MODEL.format(noise="noise gaussian std 0.5")))
    return info.value.hint or ""


@pytest.mark.parametrize("kind, text, says", [
    ("model", MODEL.format(noise="noise gaussian std 0.05 + 0.1*abs(x)"), "state-dependent noise is not supported"),
    ("model", MODEL.format(noise="noise gaussian std [0.1, y]"), "state-dependent noise is not supported"),
    ("model", MODEL.format(noise="noise gaussian std 0.1\nstate z in [0, u] cells 4"),
     "numbers, constants and pi, not states or inputs"),
    ("spec", "region goal = x in [4, 5]\ninit x in [0, 3]\nrequire F[0,5] goal\nprobability >= 0.5\n",
     "declare the set as one (region start"),
    ("spec", "region goal = x in [4, 5]\nrequire eventually goal\nprobability >= 0.5\n", "write F for 'eventually'"),
    ("spec", "region goal = x in [4, 5]\nrequire always !goal\nprobability >= 0.5\n", "write G for 'always'"),
    ("spec", "region goal = x in [4, 5]\nrequire F<3 goal\nprobability >= 0.5\n", "F<=k"),
])
def test_a_hint_names_the_fix(kind, text, says):
    assert says in _hint(kind, text)


def test_a_region_without_a_whole_cell_is_a_warning_with_the_grid_that_fits_one(tmp_path):
    model = model_from_text(MODEL.format(noise="noise gaussian std 0.5"))
    spec = spec_from_text("region goal = x in [4.3, 5.2] & y in [4.3, 5.6]\nrequire F[0,5] goal\n"
                          "probability >= 0.5\n", model)
    (w,) = label_cells(UniformGrid.of(model), spec).warnings
    assert w.code == "W305" and "never counts it as reached" in w.message and "--refine 3" in w.hint
    # the hint's grid does hold a whole cell of it
    fine = model.with_cells([3 * c for c in model.cell_counts])
    assert label_cells(UniformGrid.of(fine), spec).inside.any()
    # parse shows it, as a run would
    (tmp_path / "m.nnm").write_text(MODEL.format(noise="noise gaussian std 0.5"))
    (tmp_path / "s.ltl").write_text("region goal = x in [4.3, 5.2] & y in [4.3, 5.6]\nrequire F[0,5] goal\n"
                                    "probability >= 0.5\n")
    err = io.StringIO()
    assert main(["parse", str(tmp_path / "s.ltl"), "--model", str(tmp_path / "m.nnm")], out=io.StringIO(),
                err=err) == 0
    assert "warning[W305]" in err.getvalue()


def test_no_needed_lambda_when_v_does_not_exceed_p():
    model = model_from_text(MODEL.format(noise="noise gaussian std 0.5"))
    mg = margin(model, 5)
    assert mg.needed_diameter(0.4, 0.5) is None and mg.needed_diameter(0.5, 0.5) is None
    assert mg.needed_diameter(0.6, 0.5) > 0
    # a subnormal H·𝒜·L_τ overflowed the quotient to inf, which no certificate holds (found by the
    # end-to-end fuzzer of valid models: exit 3 while writing the certificate)
    tiny = dataclasses.replace(mg, l_tau=5e-324)
    assert tiny.needed_diameter(0.6, 0.0) is None and tiny.needed_cells(0.6, 0.0, model) == math.inf
    # a grid of 10^22 cells is no 64-bit integer, which is all a certificate holds (its own writer
    # wrote one that verify refused, E504: found by benchmarks/fuzz.py --valid)
    from nnsynth_spec.verdicts import margin_section

    steep = dataclasses.replace(mg, l_tau=1e12)
    assert steep.needed_cells(0.6, 0.5, model) >= 2**63
    assert margin_section(steep, 0.6, 0.5, model, False, 0.0).needed_cells is None
    assert margin_section(mg, 0.6, 0.5, model, False, 0.0).needed_cells == math.ceil(mg.needed_cells(0.6, 0.5, model))


def test_searched_per_cell_never_exceeds_the_inputs():
    assert _searched({"actions_per_cell": 4, "actions": 9}) == "4 searched per cell"
    assert _searched({"actions_per_cell": 18, "actions": 9}).startswith("all 9 searched per cell")


def test_one_state_is_singular(tmp_path):
    (tmp_path / "m.nnm").write_text(MODEL.format(noise="noise gaussian std 0.5"))
    (tmp_path / "s.ltl").write_text("region goal = x in [4, 5]\nrequire true\nprobability >= 0.5\n")
    out = io.StringIO()
    assert main(["automaton", str(tmp_path / "s.ltl"), "--model", str(tmp_path / "m.nnm")], out=out,
                err=io.StringIO()) == 0
    assert "# 1 state (" in out.getvalue()
