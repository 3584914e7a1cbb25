"""The learned model error g(x, u): one Gaussian process per state dimension (docs/gp.md, the paper's
problem ``x+ = f(x, u) + g(x, u) + noise``).

``error gp "data.csv"`` names a CSV file whose columns are the states, the inputs and one residual
``g_<state>`` per state (the observed x' minus f(x, u)). Each state dimension gets an independent GP
with zero prior mean and an RBF kernel with one length scale per input column (the states and the
inputs), a signal variance s² and an observation-noise variance; the hyperparameters maximise the
log marginal likelihood (scipy's L-BFGS-B on their logarithms, from several seeded starts). The
posterior is computed by a Cholesky factorisation with jitter.

The transition kernel uses the posterior mean μ_g and the *latent* posterior variance σ_g² — not the
fitted observation noise, which the model's declared ``noise`` already stands for:
``x+ ~ N(f(x, u) + μ_g(x, u), diag(σ² + σ_g²(x, u)))``. Since σ_g² never exceeds s², the kernel's
standard deviation lies in [σ, sqrt(σ² + s²)] everywhere.
"""

from __future__ import annotations

import hashlib
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import torch
from scipy.linalg import cho_solve, cholesky
from scipy.optimize import minimize

from .datafile import read_columns
from .diagnostics import InputFileError

RESTARTS = 4
JITTERS = (1e-10, 1e-8, 1e-6, 1e-4)  # relative to the signal variance, tried in turn
MIN_ROWS = 5
PREDICT_ELEMENTS = 1 << 23  # query points x training rows per batch of the posterior (64 MiB per array)
# The largest magnitude of a value in the data file (E246). Length scales reach down to 1e-9 and the
# kernel squares (value / length scale) and the residuals: 1e100 keeps every square below 1e220.
MAX_ABS = 1e100


@dataclass(frozen=True)
class GPDimension:
    """The posterior of one state dimension's error: K = s² exp(-½ Σ ((z - z')/ℓ)²) + noise·I."""

    lengthscales: np.ndarray  # (d,)
    signal_variance: float
    noise_variance: float
    jitter: float
    log_likelihood: float
    alpha: np.ndarray  # (rows,): (K + noise I)^-1 y
    chol: np.ndarray  # (rows, rows): lower Cholesky factor of K + (noise + jitter) I
    rkhs_norm: float  # ‖μ‖_H = sqrt(αᵀ K α): the posterior mean's norm in the kernel's RKHS

    @property
    def hyperparameters(self) -> dict:
        return {"lengthscales": self.lengthscales.tolist(), "signal_variance": self.signal_variance,
                "noise_variance": self.noise_variance, "jitter": self.jitter,
                "log_marginal_likelihood": self.log_likelihood, "rkhs_norm": self.rkhs_norm}


@dataclass(frozen=True)
class GPError:
    """The fitted error model: one :class:`GPDimension` per state, over the columns ``inputs``."""

    path: Path
    sha256: str
    inputs: tuple[str, ...]  # the states, then the inputs
    z: np.ndarray  # (rows, d) the training inputs
    dims: tuple[GPDimension, ...]
    fit_seconds: float
    seed: int

    @property
    def rows(self) -> int:
        return int(self.z.shape[0])

    @property
    def max_variance(self) -> np.ndarray:
        """s² per state dimension: an upper bound of the latent posterior variance."""
        return np.array([d.signal_variance for d in self.dims])

    def summary(self) -> dict:
        return {"kind": "gp", "file": str(self.path), "sha256": self.sha256, "rows": self.rows,
                "inputs": list(self.inputs), "seed": self.seed, "fit_seconds": self.fit_seconds,
                "dimensions": [d.hyperparameters for d in self.dims]}

    def predict_numpy(self, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(μ_g, σ_g²) of shape (B, n) at points z (B, d), in plain numpy (the reference)."""
        mu = np.empty((z.shape[0], len(self.dims)))
        var = np.empty_like(mu)
        for i, d in enumerate(self.dims):
            k = d.signal_variance * np.exp(-0.5 * (((z[:, None, :] - self.z[None, :, :])
                                                    / d.lengthscales) ** 2).sum(-1))
            mu[:, i] = k @ d.alpha
            v = np.linalg.solve(np.tril(d.chol), k.T)
            var[:, i] = np.maximum(d.signal_variance - (v ** 2).sum(0), 0.0)
        return mu, var

    def predict(self, z: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(μ_g, σ_g²) of shape (B, n) at points z (B, d), batched in torch."""
        dev, dt = z.device, torch.float64
        train = torch.as_tensor(self.z, dtype=dt, device=dev)
        mu = torch.empty((z.shape[0], len(self.dims)), dtype=dt, device=dev)
        var = torch.empty_like(mu)
        for i, d in enumerate(self.dims):
            ell = torch.as_tensor(d.lengthscales, dtype=dt, device=dev)
            alpha = torch.as_tensor(d.alpha, dtype=dt, device=dev)
            chol = torch.as_tensor(d.chol, dtype=dt, device=dev)
            zt = train / ell
            chunk = max(256, PREDICT_ELEMENTS // max(1, self.rows))
            for lo in range(0, z.shape[0], chunk):
                q = z[lo:lo + chunk] / ell
                sq = (q * q).sum(1)[:, None] + (zt * zt).sum(1)[None, :] - 2 * q @ zt.T
                k = d.signal_variance * torch.exp(-0.5 * sq.clamp(min=0.0))
                mu[lo:lo + chunk, i] = k @ alpha
                v = torch.linalg.solve_triangular(chol, k.T, upper=False)
                var[lo:lo + chunk, i] = (d.signal_variance - (v * v).sum(0)).clamp(min=0.0)
        return mu, var

    def enclose(self, lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Sound bounds over boxes [lo, hi] (B, d) of μ_g and of the latent posterior standard
        deviation σ_g: (mu_lo, mu_hi, sd_lo, sd_hi), each (B, n).

        Both follow from the kernel's reproducing property. With c the box's centre and
        δ = sup_x ‖k_x - k_c‖_H = sqrt(2 s² (1 - exp(-½ Σ (h_i / ℓ_i)²))) (h the half-widths),
        |μ(x) - μ(c)| = |⟨μ, k_x - k_c⟩| <= ‖μ‖_H δ, and σ_g(x), the distance of k_x from what the
        data explain, moves by at most δ as well. No sum over training points is enclosed term by
        term, so nothing is lost to cancellation between them."""
        centre = (lo + hi) / 2
        half = (hi - lo) / 2
        mu_t, var_t = self.predict(torch.as_tensor(centre, dtype=torch.float64))
        mu_c, sd_c = mu_t.numpy(), np.sqrt(var_t.numpy())
        out = [np.empty_like(mu_c) for _ in range(4)]
        for i, d in enumerate(self.dims):
            r2 = ((half / d.lengthscales) ** 2).sum(1)
            delta = np.sqrt(2 * d.signal_variance * -np.expm1(-0.5 * r2)) * (1 + 1e-9) + 1e-12
            slack = 1e-9 * (abs(d.rkhs_norm) * math.sqrt(d.signal_variance) + 1.0)  # the centre's own rounding
            out[0][:, i] = mu_c[:, i] - d.rkhs_norm * delta - slack
            out[1][:, i] = mu_c[:, i] + d.rkhs_norm * delta + slack
            s_max = math.sqrt(d.signal_variance)
            out[2][:, i] = np.clip(sd_c[:, i] - delta - 1e-9, 0.0, s_max)
            out[3][:, i] = np.clip(sd_c[:, i] + delta + 1e-9, 0.0, s_max)
        return out[0], out[1], out[2], out[3]

    def gradient_bound(self, state_columns: Sequence[int]) -> float:
        """A bound of sup ‖∂μ_g/∂x‖₂ over all x (the state columns of the inputs): by the reproducing
        property |∂μ/∂x_j| <= ‖μ‖_H ‖∂k_x/∂x_j‖_H = ‖μ‖_H s / ℓ_j, so the Jacobian's Frobenius norm is
        at most sqrt(Σ_i ‖μ_i‖_H² s_i² Σ_j 1/ℓ_ij²)."""
        total = 0.0
        for d in self.dims:
            ell = np.asarray(d.lengthscales)[list(state_columns)]
            total += d.rkhs_norm ** 2 * d.signal_variance * float(np.sum(1.0 / ell ** 2))
        return math.sqrt(total) * (1 + 1e-9)


# ---------------------------------------------------------------------------------------------
# Data and fitting

def load_data(path: Path, states: Sequence[str], inputs: Sequence[str]) -> tuple[np.ndarray, np.ndarray]:
    """(z, g): the state and input columns (rows, d) and the residuals g_<state> (rows, n)."""
    data = read_columns(path, [*states, *inputs, *(f"g_{s}" for s in states)], "GP error", max_abs=MAX_ABS)
    if data.shape[0] < MIN_ROWS:
        raise InputFileError(f"the GP error file {path} has {data.shape[0]} rows; a fit needs at least {MIN_ROWS}",
                             code="E244", hint="add observations of x' - f(x, u)")
    d = len(states) + len(inputs)
    return data[:, :d], data[:, d:]


def _nll(theta: np.ndarray, z: np.ndarray, y: np.ndarray) -> tuple[float, np.ndarray]:
    """Negative log marginal likelihood and its gradient in θ = (log ℓ_1..d, log s², log noise)."""
    d = z.shape[1]
    ell, s2, noise = np.exp(theta[:d]), math.exp(theta[d]), math.exp(theta[d + 1])
    diff = (z[:, None, :] - z[None, :, :]) / ell
    k = s2 * np.exp(-0.5 * (diff ** 2).sum(-1))
    n = len(y)
    K = k + (noise + 1e-10 * s2) * np.eye(n)
    try:
        L = cholesky(K, lower=True)
    except np.linalg.LinAlgError:
        return 1e25, np.zeros_like(theta)
    alpha = cho_solve((L, True), y)
    nll = 0.5 * y @ alpha + np.log(np.diag(L)).sum() + 0.5 * n * math.log(2 * math.pi)
    W = np.outer(alpha, alpha) - cho_solve((L, True), np.eye(n))  # ∂ log p / ∂K = ½ W
    grad = np.empty_like(theta)
    for j in range(d):
        grad[j] = -0.5 * np.sum(W * k * diff[:, :, j] ** 2)
    grad[d] = -0.5 * np.sum(W * k)
    grad[d + 1] = -0.5 * noise * np.trace(W)
    return float(nll), grad


def _fit_dimension(z: np.ndarray, y: np.ndarray, rng: np.random.Generator, restarts: int) -> GPDimension:
    d = z.shape[1]
    span = np.maximum(z.max(0) - z.min(0), 1e-6)
    var = max(float(np.var(y)), 1e-12)
    lower = np.concatenate([np.log(span * 1e-3), [math.log(var * 1e-6), math.log(var * 1e-10 + 1e-16)]])
    upper = np.concatenate([np.log(span * 1e3), [math.log(var * 1e4 + 1e-12), math.log(var * 10 + 1e-12)]])
    starts = [np.concatenate([np.log(span / 2), [math.log(var), math.log(var * 0.01 + 1e-12)]])]
    for _ in range(restarts - 1):
        starts.append(lower + (upper - lower) * rng.random(d + 2) * 0.6 + (upper - lower) * 0.2)
    best = None
    for theta0 in starts:
        res = minimize(_nll, np.clip(theta0, lower, upper), args=(z, y), jac=True, method="L-BFGS-B",
                       bounds=list(zip(lower, upper)))
        if np.isfinite(res.fun) and (best is None or res.fun < best.fun):
            best = res
    if best is None or best.fun >= 1e24:
        raise _Singular()
    theta = best.x
    ell, s2, noise = np.exp(theta[:d]), math.exp(theta[d]), math.exp(theta[d + 1])
    k = s2 * np.exp(-0.5 * (((z[:, None, :] - z[None, :, :]) / ell) ** 2).sum(-1))
    return _posterior(z, y, ell, s2, noise, -float(best.fun), k)


class _Singular(Exception):
    pass


def _posterior(z, y, ell, s2, noise, loglik, k=None) -> GPDimension:
    if k is None:
        k = s2 * np.exp(-0.5 * (((z[:, None, :] - z[None, :, :]) / ell) ** 2).sum(-1))
    for rel in JITTERS:
        try:
            L = cholesky(k + (noise + rel * s2) * np.eye(len(y)), lower=True)
        except np.linalg.LinAlgError:
            continue
        alpha = cho_solve((L, True), y)
        rkhs = math.sqrt(max(0.0, float(alpha @ k @ alpha))) * (1 + 1e-9)
        return GPDimension(np.asarray(ell, dtype=np.float64), float(s2), float(noise), float(rel * s2), loglik,
                           alpha, L, rkhs)
    raise _Singular()


def fit(path: Path, states: Sequence[str], inputs: Sequence[str], *, seed: int = 0,
        restarts: int = RESTARTS) -> GPError:
    """Fit the GP error of the data file ``path`` (a few seconds: once per run, by :func:`fitted`)."""
    path = Path(path)
    digest = hashlib.sha256(path.read_bytes()).hexdigest() if path.is_file() else ""
    z, g = load_data(path, states, inputs)
    t0 = time.perf_counter()
    rng = np.random.default_rng(seed)
    dims = []
    for i, name in enumerate(states):
        try:
            dims.append(_fit_dimension(z, g[:, i], rng, restarts))
        except _Singular:
            raise InputFileError(f"the GP error file {path}: the fit of g_{name} is singular (the kernel "
                                 "matrix has no Cholesky factor even with jitter)", code="E245",
                                 hint="remove duplicated rows, or add observations that vary") from None
    return GPError(path, digest, (*states, *inputs), z, tuple(dims), time.perf_counter() - t0, seed)


def from_hyperparameters(path: Path, states: Sequence[str], inputs: Sequence[str], params: Sequence[dict],
                         seed: int = 0) -> GPError:
    """The posterior for given hyperparameters (a certificate's), with no optimisation; the log
    marginal likelihood is computed for them, not taken from ``params``."""
    z, g = load_data(Path(path), states, inputs)
    if len(params) != len(states):
        raise ValueError(f"{len(params)} sets of hyperparameters for {len(states)} state dimensions")
    dims = []
    for i, p in enumerate(params):
        ell = np.asarray(p["lengthscales"], dtype=np.float64)
        s2, noise = float(p["signal_variance"]), float(p["noise_variance"])
        if ell.shape != (z.shape[1],) or not (np.all(ell > 0) and s2 > 0 and noise > 0) or not np.all(
                np.isfinite([*ell, s2, noise])):
            raise ValueError(f"the hyperparameters of dimension {i} are not {z.shape[1]} length scales and two "
                             "variances, all finite and > 0")
        theta = np.concatenate([np.log(ell), [math.log(s2), math.log(noise)]])
        dims.append(_posterior(z, g[:, i], ell, s2, noise, -_nll(theta, z, g[:, i])[0]))
    digest = hashlib.sha256(Path(path).read_bytes()).hexdigest()
    return GPError(Path(path), digest, (*states, *inputs), z, tuple(dims), 0.0, seed)


def fitted(model: Any, seed: int = 0) -> Any:
    """The explicit stage that fits a model's ``error gp``: the model with its fit attached
    (``Model.error_fit``), which every later stage reads; a model without one, or already fitted,
    as it is. A run calls it once, after the checks and before the synthesis."""
    if model.error is None or model.error_fit is not None:
        return model
    return model.with_error_fit(fit(error_path(model), model.state_names, model.input_names, seed=seed))


def of_model(model: Any, seed: int = 0) -> GPError | None:
    """A model's fitted error: the one :func:`fitted` attached; None without ``error gp``. A model
    that was not through :func:`fitted` is fitted here, each time (a convenience of the Python API)."""
    if model.error is None:
        return None
    if model.error_fit is not None:
        return model.error_fit
    return fit(error_path(model), model.state_names, model.input_names, seed=seed)


def error_path(model: Any) -> Path:
    """The data file of the model's ``error gp`` (resolved against the model file's folder)."""
    return Path(model.error.path)
