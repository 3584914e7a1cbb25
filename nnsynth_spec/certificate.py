"""Certificates: the paper's margin check, the sound interval bound and Monte Carlo, written as
``certificate.json`` and ``controller.npz`` (schema: docs/certificate.md).

:func:`certify` takes a synthesis result (anything with ``controller``, ``v_init``, ``init_mask``,
``layers``; a guided result is unwrapped) and derives three verdicts:

- ``margin``: Theorem 1, V_avg >= p + ς (V_min for ``everywhere``), ς = λ·H·𝒜·L_τ;
- ``interval``: the sound bound, the mean (or least) V_lo over init >= p;
- ``monte_carlo``: a 99% Clopper–Pearson interval of the continuous closed loop; not a verdict but a
  consistency check (its upper end may not lie below the bound).

The certificate is ``certified`` when the margin or the interval verdict holds. :func:`write` puts
both files in a folder atomically (temporary file, then rename; the JSON last).
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import time
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Callable

import numpy as np

from .bound import evaluate, interval_bound
from .files import atomic_write
from .margin import Margin, margin
from .model import Model
from .montecarlo import CONFIDENCE as MC_CONFIDENCE
from .montecarlo import simulate
from .product_abstraction import ProductAbstraction, build_abstraction
from .spec import Spec
from .version import __version__

Progress = Callable[[str, int, int], None]

SCHEMA = "nnsynth-certificate"
SCHEMA_VERSION = 3
DEFAULT_SAMPLES = 10_000

CERTIFICATE_FILE = "certificate.json"
CONTROLLER_FILE = "controller.npz"


@dataclass(frozen=True)
class Certificate:
    """The JSON document (``data``) and the arrays of controller.npz."""

    data: dict[str, Any]
    arrays: dict[str, np.ndarray]
    inputs: dict[str, Path] = field(default_factory=dict)  # further files the certificate depends on

    @property
    def certified(self) -> bool:
        return bool(self.data["certified"])

    @property
    def verdict(self) -> str:
        return str(self.data["verdict"])


def sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def pack_controller(controller, layers) -> tuple[np.ndarray, np.ndarray]:
    """(H, S, N) action indices padded with -1, and (H + 1, S) live automaton states padded with -1."""
    H = len(controller)
    N = controller[0].shape[1] if H else 0
    widest = max([len(layer) for layer in layers] + [1])
    psi = np.full((H, widest, N), -1, dtype=np.int32)
    for t, rows in enumerate(controller):
        psi[t, :rows.shape[0]] = rows
    live = np.full((len(layers), widest), -1, dtype=np.int64)
    for t, layer in enumerate(layers):
        live[t, :len(layer)] = layer
    return psi, live


def unpack_controller(psi: np.ndarray, live: np.ndarray) -> tuple[tuple[np.ndarray, ...], tuple[tuple[int, ...], ...]]:
    layers = tuple(tuple(int(s) for s in row if s >= 0) for row in live)
    controller = tuple(psi[t, :len(layers[t])].astype(np.int64) for t in range(psi.shape[0]))
    return controller, layers


def _number(x: float) -> float | None:
    """A float as JSON can hold it: null when it overflowed (a box too large for λ or 𝒜 to be one)."""
    return float(x) if math.isfinite(x) else None


def margin_section(mg: Margin, v: float, p: float, model: Model, everywhere: bool, seconds: float) -> dict:
    """The margin as the certificate states it: every number of ς, where L_f came from, the verdict
    (which only a sound ς can carry, :attr:`Margin.sound`) and a reason in words."""
    holds = mg.holds(v, p)
    which = "V_min" if everywhere else "V_avg"
    lam = mg.needed_diameter(v, p)
    cells = mg.needed_cells(v, p, model)
    if mg.declared and mg.lipschitz_derived is not None:
        source = "declared" if not mg.refuted else "derived (the declared value is below the sound bound)"
    else:
        source = "declared" if mg.declared else "derived"
    if mg.value is None:
        reason = f"unavailable: {mg.unavailable}" + (
            "; declare one with --lipschitz to see ς" if mg.lipschitz_f is None else "")
    elif holds:
        reason = f"{which} {v:.6f} >= p + ς = {p:g} + {mg.value:.4g}"
    elif not mg.sound:
        why = (f"it rests on a declared L_f that nnsynth cannot check ({mg.unavailable})" if mg.unavailable
               else "L_τ is estimated, not a proven bound, for a GP model error")  # unavailable: no sound L_f
        reason = f"ς = {mg.value:.4g} for information only: {why}"
    elif v <= p:
        reason = f"{which} {v:.6f} does not exceed p = {p:g}: no margin can hold"
    else:
        reason = (f"{which} {v:.6f} < p + ς = {p:g} + {mg.value:.4g}" + (" (ς >= 1: vacuous)" if mg.vacuous else "")
                  + (f"; it would need λ <= {lam:.3g}, about {cells:.3g} cells" if lam is not None else ""))
    if mg.refuted:
        reason += (f"; the declared L_f = {mg.lipschitz_declared:.6g} is below the sound bound "
                   f"{mg.lipschitz_derived:.6g}, which ς uses instead")
    return {"lambda": _number(mg.cell_diameter), "horizon": mg.horizon, "measure": _number(mg.measure),
            "lipschitz_f": mg.lipschitz_f, "lipschitz_source": source,
            "lipschitz_declared": mg.lipschitz_declared, "lipschitz_derived": mg.lipschitz_derived,
            "lipschitz_unavailable": mg.unavailable, "sound": mg.sound,
            "l_tau": mg.l_tau, "value": mg.value, "vacuous": mg.vacuous, "estimated": mg.estimated,
            "compared": which, "needed_lambda": lam,
            "needed_cells": None if math.isinf(cells) else cells, "verdict": bool(holds), "reason": reason,
            "seconds": seconds}


def monte_carlo_section(mc: Any, samples: int, seed: int, p: float) -> dict:
    """The Monte Carlo run as the certificate states it; with ``samples`` 0 (``--mc 0``) a section
    that says no run was made, so that a removed section cannot pass for one that was never there."""
    if mc is None:
        return {"samples": 0, "successes": None, "seed": seed, "confidence": MC_CONFIDENCE, "ci_low": None,
                "ci_high": None, "v_lo_sample_mean": None, "consistent": None, "supports_threshold": None,
                "seconds": 0.0}
    return {"samples": mc.samples, "successes": mc.successes, "seed": mc.seed, "confidence": mc.confidence,
            "ci_low": mc.ci_low, "ci_high": mc.ci_high, "v_lo_sample_mean": mc.v_lo_sample_mean,
            "consistent": True, "supports_threshold": bool(mc.ci_low >= p), "seconds": mc.seconds}


def interval_section(v_lo: np.ndarray, plain: np.ndarray, init_mask: np.ndarray, p: float, everywhere: bool,
                     refine: int, seconds: float, gp: bool = False) -> dict:
    avg, low = float(v_lo[init_mask].mean()), float(v_lo[init_mask].min())
    measured, which = (low, "V_lo min") if everywhere else (avg, "V_lo avg")
    holds = measured >= p
    reason = f"{which} {measured:.6f} {'>=' if holds else '<'} p = {p:g}" + (
        f" (on the grid refined {refine} ways per dimension)" if refine > 1 else "")
    return {"refine": refine, "v_lo_avg": avg, "v_lo_min": low, "plain_avg": float(plain[init_mask].mean()),
            "compared": which, "relative_to": "the GP posterior model" if gp else "the model",
            "verdict": bool(holds), "reason": reason, "seconds": seconds}


def overall(margin_s: dict, interval_s: dict) -> tuple[bool, str]:
    if interval_s["verdict"]:
        return True, "the sound interval bound: " + interval_s["reason"]
    if margin_s["verdict"]:
        return True, "Theorem 1's margin: " + margin_s["reason"]
    return False, f"neither holds: interval bound {interval_s['reason']}; margin {margin_s['reason']}"


def certify(model: Model, spec: Spec, result: Any, *, refine: int = 1, samples: int = DEFAULT_SAMPLES,
            seed: int = 0, lipschitz_f: float | None = None, progress: Progress | None = None,
            abstraction: ProductAbstraction | None = None,
            bound: tuple[np.ndarray, np.ndarray, float] | None = None, refinement: dict | None = None) -> Certificate:
    """The certificate of a controller synthesised on ``model``'s grid (see the module docstring).
    ``refine`` is the factor that grid was refined by from the model file's (recorded so that
    ``verify`` rebuilds the same grid); ``bound`` a (V_lo, plain, seconds) already computed for this
    controller on this grid; ``refinement`` what the run's refinement tried (recorded as is). Long:
    the verdicts, then the sections of the JSON document one after another (docs/certificate.md)."""
    best = getattr(result, "result", result)
    p, everywhere = spec.threshold.p, spec.threshold.everywhere
    ab = abstraction if abstraction is not None else build_abstraction(model, spec)
    if tuple(best.layers) != tuple(ab.product.layers):
        raise ValueError("certify: the result's product layers differ from the model's and the spec's")
    mask = np.asarray(best.init_mask, dtype=bool)
    objective = getattr(best, "objective", "centre")
    # V, the abstraction's value of the controller: a robust synthesis maximised V_lo instead
    v_init = np.asarray(best.v_init if objective == "centre" else evaluate(ab, best.controller, "centre").v_init,
                        dtype=np.float64)
    v = float(v_init[mask].min() if everywhere else v_init[mask].mean())

    t0 = time.perf_counter()
    mg = margin(model, spec.horizon, lipschitz_f, ab.gp)
    margin_s = margin_section(mg, v, p, model, everywhere, time.perf_counter() - t0)

    t0 = time.perf_counter()
    if bound is None:
        v_lo, plain = interval_bound(ab, best.controller, progress)
        bound_seconds = time.perf_counter() - t0
    else:
        v_lo, plain, bound_seconds = bound
    if np.any(plain > v_lo + 1e-15):
        raise AssertionError("certify: the plain bound exceeds the ordering algorithm's: a bug in nnsynth")
    interval_s = interval_section(v_lo, plain, mask, p, everywhere, refine, bound_seconds, ab.gp is not None)

    mc = simulate(model, spec, ab.automaton, ab.product.layers, best.controller, mask, samples=samples,
                  seed=seed, v_lo=v_lo, progress=progress, gp=ab.gp) if samples > 0 else None
    certified, reason = overall(margin_s, interval_s)
    psi, live = pack_controller(best.controller, best.layers)
    summary = result.summary() if hasattr(result, "summary") else {}
    data = {
        "schema": SCHEMA, "schema_version": SCHEMA_VERSION,
        "tool": {"name": "nnsynth", "version": __version__},
        "created": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "files": {},
        "system": {
            "model": model.name, "states": list(model.state_names), "inputs": list(model.input_names),
            "cell_counts": list(model.cell_counts), "state_steps": list(model.state_steps),
            "cells": int(model.n_cells), "input_counts": list(model.input_counts), "actions": int(model.n_inputs),
            "horizon": spec.horizon, "live_states_per_layer": [len(layer) for layer in ab.product.layers],
            "init_cells": int(mask.sum()),
        },
        "threshold": {"probability": p, "everywhere": everywhere},
        "synthesis": {
            "mode": summary.get("mode", getattr(best, "mode", None)),
            "objective": objective,
            "refinement": (refinement if refinement is not None
                           else {"tried": [{"refine": refine, "cells": int(model.n_cells)}], "stopped_by": "--refine"}),
            "actions_per_cell": summary.get("actions_per_cell"),
            "settings": summary.get("settings", {}),
            "seconds": summary.get("seconds"),
            "rounds": [r["v_avg"] for r in summary.get("rounds", [])],
        },
        "model_error": None if ab.gp is None else ab.gp.summary(),
        "v_avg": float(v_init[mask].mean()), "v_min": float(v_init[mask].min()), "v_max": float(v_init[mask].max()),
        "margin": margin_s,
        "interval": interval_s,
        "monte_carlo": monte_carlo_section(mc, samples, seed, p),
        "certified": certified,
        "verdict": "certified" if certified else "not certified",
        "reason": reason,
    }
    arrays = {"controller": psi, "layers": live, "v_init": v_init, "v_lo": v_lo, "init_mask": mask}
    if getattr(best, "candidates", None) is not None:  # a guided run's windows (export --actions guided)
        arrays["candidates"] = np.asarray(best.candidates, dtype=np.int32)
    return Certificate(data, arrays, {} if ab.gp is None else {"error": ab.gp.path})


def _relative(target: Path, folder: Path) -> str:
    try:
        return os.path.relpath(target.resolve(), folder.resolve())
    except ValueError:  # another drive
        return str(target.resolve())


def write(cert: Certificate, folder: Path | str, model_path: Path | str, spec_path: Path | str,
          extra_files: dict[str, Path] | None = None) -> Path:
    """Write controller.npz, then certificate.json (with the files' sha256), into ``folder``; returns
    the certificate's path. A reader never sees a half-written file under either name."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    out = folder / CERTIFICATE_FILE
    # an earlier certificate here would name the controller about to be replaced: it goes first, so
    # that an interruption leaves no certificate rather than a wrong one
    out.unlink(missing_ok=True)
    ctrl = folder / CONTROLLER_FILE
    arrays: dict[str, Any] = dict(cert.arrays)
    atomic_write(ctrl, lambda fh: np.savez_compressed(fh, **arrays), binary=True)
    files = {"model": Path(model_path), "spec": Path(spec_path), **cert.inputs, **(extra_files or {})}
    data = dict(cert.data)
    data["files"] = {name: {"path": _relative(p, folder), "sha256": sha256(p)} for name, p in files.items()}
    data["files"]["controller"] = {"path": CONTROLLER_FILE, "sha256": sha256(ctrl)}
    atomic_write(out, lambda fh: fh.write(json.dumps(data, indent=2, allow_nan=False) + "\n"), binary=False)
    return out
