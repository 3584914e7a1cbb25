"""The learned model error: GP predictions against a direct computation, the fit, the enclosures'
soundness, bad data files, and the GP model's synthesis against its ground truth."""

from __future__ import annotations

import io

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import stats

from nnsynth_spec import Diagnostic, load_model, load_spec, model_from_text
from nnsynth_spec.cli import main
from nnsynth_spec.gp import fit, fitted, of_model
from nnsynth_spec.kernel import Window, interval_window_probabilities, window_probabilities

from .conftest import MODELS

GP_DIR = MODELS / "robot2d-gp"


@pytest.fixture(scope="module")
def robot_gp():
    model = fitted(load_model(GP_DIR / "robot2d-gp.nnm"))
    return model, of_model(model)


def _direct(gp, z):
    """μ and the latent variance straight from the formulas, with numpy's dense solves."""
    mus, vars_ = [], []
    for d in gp.dims:
        def k(a, b):
            return d.signal_variance * np.exp(-0.5 * (((a[:, None, :] - b[None, :, :]) / d.lengthscales) ** 2).sum(-1))
        K = k(gp.z, gp.z) + (d.noise_variance + d.jitter) * np.eye(gp.rows)
        ks = k(z, gp.z)
        y = K @ d.alpha  # the residuals the fit saw
        mus.append(ks @ np.linalg.solve(K, y))
        vars_.append(d.signal_variance - np.einsum("ij,ji->i", ks, np.linalg.solve(K, ks.T)))
    return np.stack(mus, 1), np.stack(vars_, 1)


def test_predictions_match_a_direct_computation(robot_gp):
    _, gp = robot_gp
    z = np.random.default_rng(0).uniform(-1, 1, (500, 4)) * [10, 10, 1, 1]
    mu, var = gp.predict(torch.as_tensor(z))
    mu_d, var_d = _direct(gp, z)
    np.testing.assert_allclose(mu.numpy(), mu_d, rtol=0, atol=1e-9)
    np.testing.assert_allclose(var.numpy(), np.maximum(var_d, 0), rtol=0, atol=1e-9)
    mu_n, var_n = gp.predict_numpy(z)
    np.testing.assert_allclose(mu_n, mu_d, rtol=0, atol=1e-9)


def test_fit_learns_the_drift_and_ignores_the_inputs(robot_gp):
    _, gp = robot_gp
    z = np.random.default_rng(1).uniform(-1, 1, (2000, 4)) * [10, 10, 1, 1]
    mu, var = gp.predict_numpy(z)
    truth = np.stack([0.3 * np.sin(z[:, 1] / 3), -0.3 * np.cos(z[:, 0] / 4)], 1)  # benchmarks/make_gp_data.py
    assert np.abs(mu - truth).max() < 0.03
    assert np.sqrt(var).max() < 0.05
    # automatic relevance: g1 reads x2 only, g2 x1 only; neither reads the inputs
    ell1, ell2 = gp.dims[0].lengthscales, gp.dims[1].lengthscales
    assert ell1[1] < 20 and min(ell1[0], ell1[2], ell1[3]) > 100
    assert ell2[0] < 20 and min(ell2[1], ell2[2], ell2[3]) > 100


@settings(max_examples=40)
@given(st.integers(0, 2**31 - 1), st.floats(0.01, 3.0))
def test_enclosures_hold_every_point_of_the_box(robot_gp, seed, size):
    _, gp = robot_gp
    rng = np.random.default_rng(seed)
    centre = rng.uniform(-1, 1, 4) * [10, 10, 1, 1]
    half = np.array([size, size * 0.7, 0.0, 0.0])  # a cell box at a fixed input
    lo, hi = (centre - half)[None], (centre + half)[None]
    mu_lo, mu_hi, sd_lo, sd_hi = gp.enclose(lo, hi)
    x = lo + (hi - lo) * rng.random((200, 4))
    x = np.concatenate([x, lo, hi])  # corners too
    mu, var = gp.predict_numpy(x)
    assert np.all(mu >= mu_lo - 1e-12) and np.all(mu <= mu_hi + 1e-12)
    assert np.all(np.sqrt(var) >= sd_lo - 1e-9) and np.all(np.sqrt(var) <= sd_hi + 1e-9)


def test_gradient_bound_holds(robot_gp):
    _, gp = robot_gp
    bound = gp.gradient_bound([0, 1])
    z = np.random.default_rng(2).uniform(-1, 1, (300, 4)) * [10, 10, 1, 1]
    eps = 1e-5
    worst = 0.0
    for j in range(300):
        J = np.stack([(gp.predict_numpy(z[[j]] + eps * np.eye(4)[i])[0]
                       - gp.predict_numpy(z[[j]] - eps * np.eye(4)[i])[0])[0]
                      / (2 * eps) for i in range(2)], 1)
        worst = max(worst, float(np.linalg.norm(J, 2)))
    assert worst <= bound


@settings(max_examples=60)
@given(st.integers(0, 2**31 - 1))
def test_interval_kernel_with_a_range_of_deviations(seed):
    # means in [m_lo, m_hi] and standard deviations in [s_lo, s_hi]: every exact probability in [lo, hi]
    model = model_from_text("model m\nstate x in [0, 4] step 0.5\ninput u in [0, 1] step 1\n"
                            "dynamics { x' = x + u }\nnoise gaussian std 0.3\ncutoff probability 1e-3\n")
    rng = np.random.default_rng(seed)
    win = Window.of(model, np.array([0.5]))
    m_lo = rng.uniform(-0.5, 4.5)
    m_hi = m_lo + rng.uniform(0, 1.0)
    s_lo = rng.uniform(0.3, 0.6)
    s_hi = min(float(win.sigma[0]), s_lo + rng.uniform(0, 0.3))
    t = lambda v: torch.tensor([[v]], dtype=torch.float64)  # noqa: E731
    k = interval_window_probabilities(t(m_lo), t(m_hi), win, t(s_lo), t(s_hi))
    edges = np.arange(0, 4.01, 0.5)
    j = k.start[0, 0].item() + np.arange(k.lo[0].shape[1])
    ok = k.valid[0][0].numpy()
    for _ in range(50):
        m, sd = rng.uniform(m_lo, m_hi), rng.uniform(s_lo, s_hi)
        exact = np.diff(stats.norm.cdf(edges, m, sd))
        seen = np.where(ok, exact[np.minimum(j, 7)], 0.0)
        assert np.all(seen >= k.lo[0][0].numpy() - 1e-15) and np.all(seen[ok] <= k.hi[0][0].numpy()[ok] + 1e-15)
        inside = stats.norm.cdf(4, m, sd) - stats.norm.cdf(0, m, sd)
        assert k.inside_lo[0, 0] - 1e-15 <= inside <= k.inside_hi[0, 0] + 1e-15


def test_per_pair_deviations_equal_to_sigma_change_nothing():
    model = model_from_text("model m\nstate x in [0, 4] step 0.5\ninput u in [0, 1] step 1\n"
                            "dynamics { x' = x + u }\nnoise gaussian std 0.3\ncutoff probability 1e-3\n")
    win = Window.of(model)
    mean = torch.linspace(-0.5, 4.5, 37, dtype=torch.float64)[:, None]
    a = window_probabilities(mean, win, (0,))
    b = window_probabilities(mean, win, (0,), torch.full_like(mean, 0.3))
    assert torch.equal(a.start, b.start) and torch.allclose(a.prob[0], b.prob[0], rtol=0, atol=1e-15)


BAD = [
    ("x1,x2,u1,u2,g_x1\n" + "0,0,0,0,0\n" * 6, "E241", "lacks the columns g_x2"),
    ("x1,x2,u1,u2,g_x1,g_x2\n" + "0,0,0,0,0,0\n" * 5 + "1,nan,0,0,0,0\n", "E243", "line 7: NaN or inf"),
    ("x1,x2,u1,u2,g_x1,g_x2\n" + "0,0,0,0,0,0\n" * 5 + "1,abc,0,0,0,0\n", "E242",
     "line 7: a value that is not a number"),
    ("x1,x2,u1,u2,g_x1,g_x2\n1,2,0,0,0.1,0.2\n2,1,0,0,0.1,0.2\n", "E244", "has 2 rows; a fit needs at least 5"),
]


@pytest.mark.parametrize("text, code, message", BAD, ids=[b[1] for b in BAD])
def test_bad_gp_data_files(tmp_path, text, code, message):
    path = tmp_path / "err.csv"
    path.write_text(text)
    with pytest.raises(Diagnostic) as info:
        fit(path, ("x1", "x2"), ("u1", "u2"))
    assert info.value.code == code and message in info.value.message


def test_singular_fit_is_a_diagnostic(tmp_path, monkeypatch):
    import nnsynth_spec.gp as gp_module

    path = tmp_path / "err.csv"
    path.write_text("x,u,g_x\n" + "".join(f"{i},0,{0.1 * i}\n" for i in range(8)))

    def no_factor(*args, **kwargs):
        raise np.linalg.LinAlgError("not positive definite")

    monkeypatch.setattr(gp_module, "cholesky", no_factor)
    with pytest.raises(Diagnostic) as info:
        fit(path, ("x",), ("u",))
    assert info.value.code == "E245" and "singular" in info.value.message


def test_bad_gp_data_through_the_cli(tmp_path):
    (tmp_path / "m.nnm").write_text('model m\nstate x in [0, 4] step 1\ninput u in [0, 1] step 1\n'
                                    'dynamics { x\' = x + u }\nnoise gaussian std 0.5\nerror gp "e.csv"\n')
    (tmp_path / "e.csv").write_text("x,u,g_x\n1,0,nan\n" + "0,0,0\n" * 5)
    (tmp_path / "s.ltl").write_text("region a = x in [3, 4]\nrequire F[0,2] a\nprobability >= 0.5\n")
    err = io.StringIO()
    code = main([str(tmp_path / "m.nnm"), str(tmp_path / "s.ltl"), "--out", str(tmp_path / "o")],
                out=io.StringIO(), err=err)
    assert code == 2 and "E243" in err.getvalue() and "Traceback" not in err.getvalue()


def test_gp_model_against_its_ground_truth(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    import shutil

    from nnsynth_spec.bound import Abstraction, evaluate
    from nnsynth_spec.certificate import certify, write
    from nnsynth_spec.engine import Problem, evaluate_policy, synthesize
    from nnsynth_spec.synthesis import Outcome
    from nnsynth_spec.verify import verify

    # a copy of the example, so that its data file can be edited below
    shutil.copytree(GP_DIR, tmp_path / "robot2d-gp")
    (tmp_path / "robot2d").mkdir()
    shutil.copy(MODELS / "robot2d" / "expert.csv", tmp_path / "robot2d")
    here = tmp_path / "robot2d-gp"
    model = fitted(load_model(here / "robot2d-gp.nnm"))  # the explicit stage: fitted once, carried below
    spec = load_spec(here / "reach-avoid.ltl", model)
    truth = load_model(GP_DIR / "robot2d-truth.nnm")
    problem = Problem(model, spec)
    learned = synthesize(model, spec, problem=problem)
    exact = synthesize(truth, load_spec(GP_DIR / "reach-avoid.ltl", truth))
    assert abs(learned.v_avg - exact.v_avg) <= 0.05  # measured: 0.99318 against 0.99322
    # the certificate's own evaluation (GP and per-pair deviations included) agrees with the engine
    ab = Abstraction.build(model, spec)
    np.testing.assert_allclose(evaluate(ab, learned.controller).v_init, learned.v_init, rtol=0, atol=1e-12)
    _, v = evaluate_policy(problem, learned.controller)
    np.testing.assert_allclose(v, learned.v_init, rtol=0, atol=1e-12)
    # its certificate: relative to the GP posterior model, margin estimated, re-derived by verify
    cert = certify(Outcome(model, spec, learned), samples=1000, seed=2)
    assert cert.document.interval.relative_to == "the GP posterior model" and cert.document.margin.estimated
    assert np.all(cert.arrays.v_lo <= learned.v_init + 1e-12)
    path = write(cert, tmp_path / "out", here / "robot2d-gp.nnm", here / "reach-avoid.ltl")
    result = verify(path)
    assert result.ok, [c.detail for c in result.failures]
    assert "error" in {c.name.split()[-1] for c in result.checks if c.name.startswith("file")}
    assert any(c.name == "model error fit" and c.ok for c in result.checks)
    # hyperparameters are derived, not trusted: an edited one (the certificate's numbers all made to
    # agree with it) no longer has the fit's likelihood, and an edited likelihood is recomputed
    import json

    from nnsynth_spec.gp import from_hyperparameters

    original = path.read_text()
    doc = json.loads(original)
    dims = doc["model_error"]["dimensions"]
    ell = dims[0]["lengthscales"]
    ell[ell.index(min(ell))] *= 3.0  # the one that matters (others are ~1e4: irrelevant inputs)
    rebuilt = from_hyperparameters(here / "robot2d_error.csv", model.state_names, model.input_names, dims, 0)
    doc["model_error"]["dimensions"] = rebuilt.summary()["dimensions"]
    path.write_text(json.dumps(doc))
    failed = {c.name for c in verify(path).failures}
    assert "model error fit" in failed
    doc = json.loads(original)
    doc["model_error"]["dimensions"][1]["log_marginal_likelihood"] += 1.0
    path.write_text(json.dumps(doc))
    assert "model_error" in {c.name for c in verify(path).failures}
    path.write_text(original)
    data = here / "robot2d_error.csv"
    data.write_text(data.read_text().replace("\n", "\n", 1)[:-30] + "\n")
    assert any("robot2d_error.csv was changed" in c.detail for c in verify(path).failures)
