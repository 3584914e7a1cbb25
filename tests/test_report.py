"""The certificate report: HTML with embedded plots, Markdown, slices, and a headless browser render."""

from __future__ import annotations

import base64
import io
import re
import shutil
import subprocess

import numpy as np
import pytest

from nnsynth_spec import Diagnostic, load_model
from nnsynth_spec.cli import main
from nnsynth_spec.report import build, choose_slice, to_html, to_markdown

from .conftest import MODELS
from .test_certificate import toy_certificate


@pytest.fixture(scope="module")
def cert_path(tmp_path_factory):
    return toy_certificate(tmp_path_factory.mktemp("report"), refine=1, samples=500, seed=1)[0]


def _images(page: str) -> list[bytes]:
    return [base64.b64decode(m) for m in re.findall(r'src="data:image/png;base64,([^"]+)"', page)]


def test_html_is_self_contained_with_every_section(cert_path):
    report = build(cert_path, trajectories=10)
    page = to_html(report)
    for heading in ("Verdicts", "Inputs", "Synthesis", "Margin (paper, Theorem 1)", "Sound interval bound",
                    "Monte Carlo", "Plots"):
        assert f"<h2>{heading}</h2>" in page
    for part in ("λ (cell diameter)", "L_τ", "ς = λ·H·𝒜·L_τ", "V_lo avg / min over init"):
        assert part in page
    images = _images(page)
    titles = [f.title for f in report.figures]
    # an exhaustive run has no rounds, so no V_avg history
    assert titles == ["Value functions", "The controller's actions", "Closed-loop trajectories", "States over time",
                      "The specification's automaton"]
    assert len(images) == len(titles) and all(img[:8] == b"\x89PNG\r\n\x1a\n" and len(img) > 5000 for img in images)
    assert "http://" not in page and "https://" not in page  # nothing fetched from elsewhere


def test_markdown_for_ci_logs(cert_path):
    text = to_markdown(build(cert_path, figures=False))
    assert text.startswith("# plane / reach.ltl: **")
    assert "| V_lo (sound bound) |" in text and "## Margin (paper, Theorem 1)" in text
    assert "data:image" not in text


def test_cli_report_writes_html_and_markdown(cert_path, tmp_path):
    out, err = io.StringIO(), io.StringIO()
    target = tmp_path / "r.html"
    assert main(["report", str(cert_path), "-o", str(target), "--trajectories", "5"], out=out, err=err) == 0
    page = target.read_text()
    assert target.is_file() and len(_images(page)) == 5  # values, actions, trajectories, states, automaton
    assert "The controller&#x27;s actions" in page or "The controller's actions" in page
    md = io.StringIO()
    assert main(["report", str(cert_path), "--markdown"], out=md, err=err) == 0
    assert "**" in md.getvalue()
    bad = io.StringIO()
    assert main(["report", str(cert_path), "--slice", "x9"], out=io.StringIO(), err=bad) == 2
    assert "E006" in bad.getvalue() and "x1, x2" in bad.getvalue()


def test_slices_of_a_five_dimensional_grid():
    model = load_model(MODELS / "room5d" / "room5d.nnm")
    sl = choose_slice(model, ["T1", "T3"], {"T2": 20.1})
    assert sl.dims == (0, 2)
    assert sl.held == {1: 3, 3: 3, 4: 3}  # 20.1 lies in [20.0, 20.4], the fourth cell; others the middle
    with pytest.raises(Diagnostic, match="not a state"):
        choose_slice(model, None, {"T9": 1.0})


CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser") or shutil.which("google-chrome")


@pytest.mark.skipif(CHROMIUM is None, reason="no Chromium on this machine (.ci/run installs Debian's chromium)")
def test_report_renders_in_headless_chromium(cert_path, tmp_path):
    page = tmp_path / "report.html"
    report = build(cert_path, trajectories=10)
    page.write_text(to_html(report))
    flags = [CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--hide-scrollbars"]
    dom = subprocess.run(flags + ["--dump-dom", page.as_uri()], capture_output=True, text=True, timeout=120)
    assert dom.returncode == 0, dom.stderr[-2000:]
    n = len(report.figures)
    # the page's own check: every embedded plot decoded, none replaced by a failure notice
    assert f'data-plots-loaded="{n}/{n}"' in dom.stdout
    assert '<p class="warn">This plot failed to load' not in dom.stdout
    shot = tmp_path / "shot.png"
    run = subprocess.run(flags + ["--window-size=1200,4000", f"--screenshot={shot}", page.as_uri()],
                         capture_output=True, text=True, timeout=120)
    assert run.returncode == 0 and shot.is_file(), run.stderr[-2000:]
    assert shot.stat().st_size > 100_000
    import matplotlib.image

    pixels = matplotlib.image.imread(str(shot))
    assert pixels.shape[0] >= 4000 * 0.9 and float(np.std(pixels[..., :3])) > 0.05  # not a blank page


@pytest.mark.parametrize("formula", ["!obst U[0,16] goal", "G[0,8] safe", "F[0,3] a & F[0,5] b",
                                     "(a U[0,4] b) | G[0,6] !c", "X[3] a"])
def test_the_automaton_layout_never_stacks_two_states(formula):
    from nnsynth_spec.automaton import Automaton
    from nnsynth_spec.report import layered_layout
    from nnsynth_spec.syntax import parse_formula

    automaton = Automaton(parse_formula(formula))
    pos = layered_layout(automaton)
    assert set(pos) == set(automaton.graph.nodes)
    assert len(set(pos.values())) == len(pos)  # no two states at one place
    if automaton.accept_sink is not None and automaton.reject_sink is not None:
        (xa, ya), (xr, yr) = pos[automaton.accept_sink], pos[automaton.reject_sink]
        assert xa == xr and ya > yr  # the sinks apart: accepting above, rejecting below


def test_a_drawn_trajectory_stops_where_the_spec_is_decided():
    from nnsynth_spec.automaton import Automaton
    from nnsynth_spec.report import decided_at
    from nnsynth_spec.syntax import parse_formula

    automaton = Automaton(parse_formula("F[0,3] goal"), ["goal"])
    masks = np.array([[0, 0, 0], [0, 1, 0], [1, 0, 0], [0, 0, 0]])  # (t, trajectory): bit 0 = goal
    assert decided_at(automaton, masks).tolist() == [2, 1, 3]  # reached at t = 2, t = 1; never: the end


TWO_D_COST = ("model m\nstate x1 in [0, 4] cells 4\nstate x2 in [0, 4] cells 4\ninput u in [-1, 1] points 3\n"
              "dynamics {\n  x1' = x1 + u\n  x2' = x2\n}\nnoise gaussian std 0.5\ncost u^2\n")


@pytest.mark.parametrize("spec, options", [
    ("region goal = x1 in [3, 4]\nrequire F[0,2] goal\nprobability >= 0.5\n", ["--cost", "off"]),
    ("region goal = x1 in [3, 4]\nhorizon 0\nrequire F goal\nprobability >= 0.1\n", []),
])
def test_the_report_of_cost_off_and_of_a_spec_decided_at_x0(tmp_path, monkeypatch, spec, options):
    """Both ended in exit 3 while the report was drawn (found by benchmarks/fuzz.py --valid): --cost
    off has no tolerance to print, and a spec of depth 0 no step whose actions a map could show."""
    monkeypatch.chdir(tmp_path)
    (tmp_path / "m.nnm").write_text(TWO_D_COST)
    (tmp_path / "s.ltl").write_text(spec)
    err = io.StringIO()
    code = main(["m.nnm", "s.ltl", "-e", "--mc", "50", "-q", "-o", "o", *options], out=io.StringIO(), err=err)
    assert code in (0, 1), err.getvalue()
    page = (tmp_path / "o" / "report.html").read_text()
    assert "Traceback" not in err.getvalue() and "<html" in page
