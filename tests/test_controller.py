"""The controller in Python (nnsynth_spec/controller.py): the input at a continuous state agrees
with the stored Ψ and with the Monte Carlo's closed loop, replayed step by step."""

from __future__ import annotations

import io
import os
import re

import numpy as np
import pytest

from nnsynth_spec import Controller, load_certificate, simulate
from nnsynth_spec.abstraction import UniformGrid
from nnsynth_spec.cli import main

from .conftest import MODELS, ROOT, inside
from .test_certificate import toy_certificate


@pytest.fixture(scope="module")
def toy(tmp_path_factory):
    with inside(tmp_path_factory.mktemp("ctrl")) as folder:
        path = toy_certificate(folder, refine=2, samples=200, seed=1)[0]
        yield Controller.of(load_certificate(path))


def test_the_action_at_each_cell_centre_is_the_stored_one(toy):
    c = toy
    grid = UniformGrid.of(c.model)
    centres = grid.centres()
    inputs = np.stack([g.reshape(-1) for g in np.meshgrid(*[c.model.input_points(j)
                                                             for j in range(len(c.model.inputs))],
                                                            indexing="ij")], axis=1)
    for t in range(c.horizon):
        for row, q in enumerate(c.layers[t]):
            for cell in range(0, c.model.n_cells, 3):
                assert c.cell_of(centres[cell]) == cell
                u = c.action(t, centres[cell], q)
                np.testing.assert_array_equal(u, inputs[c.psi[t][row, cell]])
    with pytest.raises(ValueError, match="outside the state box"):
        c.cell_of([-1.0, 0.5])
    with pytest.raises(ValueError, match="automaton state is needed"):
        c.action(1, centres[0])


def test_simulate_replays_step_by_step_with_the_public_api(toy):
    c = toy
    rng = np.random.default_rng(4)
    lo = np.array([s.lo for s in c.model.states])
    hi = np.array([s.hi for s in c.model.states])
    x0 = lo + (hi - lo) * rng.random((40, 2))
    runs = simulate(c.model, c.spec, c, x0=x0, seed=7)
    again = simulate(c.model, c.spec, c, x0=x0, seed=7)
    np.testing.assert_array_equal(runs.x, again.x)  # seeded
    for i in range(x0.shape[0]):
        q = c.initial_state(runs.x[i, 0])
        for t in range(c.horizon):
            if 0 <= runs.left_at[i] <= t:
                assert np.all(np.isnan(runs.inputs[i, t]))
                continue
            u = c.action(t, runs.x[i, t], q)
            if u is not None:  # decided states apply an input too, which changes nothing
                np.testing.assert_array_equal(runs.inputs[i, t], u)
            if runs.left_at[i] != t + 1:
                q = c.next_state(q, runs.x[i, t + 1])
        if runs.left_at[i] < 0:
            assert runs.satisfied[i] == bool(c.automaton.accepting[q])
    with pytest.raises(ValueError, match="outside"):
        simulate(c.model, c.spec, c, x0=[[9.0, 9.0]])


def test_the_getting_started_example_runs(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    os.symlink(MODELS, tmp_path / "models")
    assert main(["models/robot2d/robot2d.nnm", "models/robot2d/reach-avoid.ltl", "-e", "-r", "1", "--mc", "0",
                 "--no-report", "-q"], out=io.StringIO(), err=io.StringIO()) in (0, 1)
    text = (ROOT / "docs" / "getting-started.md").read_text(encoding="utf-8")
    block = re.search(r"<!-- run by tests/test_controller.py.*?-->\n```python\n(.*?)```", text, re.S).group(1)
    out = io.StringIO()
    namespace: dict = {"print": lambda *a: out.write(" ".join(map(str, a)) + "\n")}
    exec(compile(block, "getting-started.md", "exec"), namespace)  # the documented example, as written
    lines = out.getvalue().splitlines()
    assert len(lines) == 3 and lines[2].startswith("(200, 17, 2) ")
    assert 0.0 <= float(lines[2].split()[-1]) <= 1.0
