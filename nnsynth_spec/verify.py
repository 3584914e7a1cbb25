"""The independent checker of a certificate: ``verify(path)`` re-derives every verdict from the files.

It reads certificate.json, checks its schema, the sha256 of the model, the spec and the controller
files, loads them, and recomputes — with policy evaluation only, never the synthesis — the centre
values V (:mod:`bound`'s own evaluation, not the engine's), the margin, the interval bound V_lo, the
Monte Carlo run (same seed, same samples: the same successes) and each verdict. Any difference is a
failed check naming the file or the key; a file that cannot be read as a certificate at all is a
:class:`~nnsynth_spec.diagnostics.InputFileError` with its position.
"""

from __future__ import annotations

import json
import os
import math
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from .bound import Abstraction, evaluate, interval_bound
from .certificate import (
    SCHEMA, SCHEMA_VERSION, interval_section, margin_section, overall, sha256, unpack_controller,
)
from .diagnostics import InputFileError, Source, Span
from .gp import from_hyperparameters
from .margin import margin
from .model import load_model
from .montecarlo import MonteCarloInconsistent, clopper_pearson, simulate
from .spec import load_spec

Progress = Callable[[str, int, int], None]

VALUE_TOLERANCE = 1e-9  # V from an independent evaluation: the same sums in another order
EXACT_TOLERANCE = 1e-12  # V_lo and the margin: the same arithmetic, recomputed


@dataclass(frozen=True)
class Check:
    name: str
    ok: bool
    detail: str


@dataclass
class Verification:
    path: Path
    checks: list[Check] = field(default_factory=list)
    certified: bool | None = None  # the re-derived overall verdict

    @property
    def ok(self) -> bool:
        return all(c.ok for c in self.checks)

    @property
    def failures(self) -> list[Check]:
        return [c for c in self.checks if not c.ok]

    def add(self, name: str, ok: bool, detail: str) -> bool:
        self.checks.append(Check(name, bool(ok), detail))
        return bool(ok)


def read_certificate(path: Path) -> dict[str, Any]:
    """The certificate's JSON, schema-checked; an InputFileError (E501, E502) when it is not one."""
    source = Source.read(path)
    try:
        data = json.loads(source.text)
    except json.JSONDecodeError as exc:
        span = Span(source, exc.lineno, exc.colno, exc.lineno, exc.colno + 1)
        raise InputFileError(f"the certificate is not valid JSON: {exc.msg}", span, code="E501",
                             hint="the file is truncated or was edited by hand; write it again with "
                                  "nnsynth-check MODEL SPEC --out DIR") from None
    if not isinstance(data, dict) or data.get("schema") != SCHEMA:
        raise InputFileError(f"{path} is not an nnsynth certificate (no \"schema\": \"{SCHEMA}\")", code="E502",
                             hint="verify reads the certificate.json that nnsynth-check writes")
    if data.get("schema_version") != SCHEMA_VERSION:
        raise InputFileError(f"{path}: certificate schema version {data.get('schema_version')!r} is not "
                             f"supported (this nnsynth reads version {SCHEMA_VERSION})", code="E502",
                             hint="verify it with the nnsynth release that wrote it, or certify again")
    missing = [k for k in ("files", "system", "threshold", "v_avg", "v_min", "margin", "interval",
                           "monte_carlo", "certified", "verdict") if k not in data]
    if missing:
        raise InputFileError(f"{path}: the certificate lacks the keys {', '.join(missing)}", code="E502",
                             hint="the schema is docs/certificate.md")
    return data


def _close(a: Any, b: Any, tol: float) -> bool:
    if a is None or b is None:
        return a is b
    if isinstance(a, bool) or isinstance(b, bool):
        return a == b
    if isinstance(a, (int, float)) and isinstance(b, (int, float)):
        if math.isinf(a) or math.isinf(b):
            return a == b
        return abs(float(a) - float(b)) <= tol * max(1.0, abs(float(a)), abs(float(b)))
    return a == b


def _compare(v: Verification, section: str, stored: Any, derived: dict, tol: float, detail: str | None = None) -> None:
    if not isinstance(stored, dict):
        v.add(section, False, f"the {section} section is not an object")
        return
    bad = [k for k in derived if k != "seconds" and not _close(stored.get(k), derived[k], tol)]
    if bad:
        v.add(section, False, "; ".join(f"{section}.{k} is {stored.get(k)!r} in the certificate but "
                                        f"{derived[k]!r} re-derived" for k in bad))
    else:
        v.add(section, True, detail or derived.get("reason", "re-derived"))


def verify(path: Path | str, progress: Progress | None = None) -> Verification:
    """Re-derive every verdict of the certificate at ``path`` (see the module docstring)."""
    path = Path(path)
    data = read_certificate(path)
    v = Verification(path)
    folder = path.parent
    files = data["files"]
    resolved: dict[str, Path] = {}
    if not isinstance(files, dict):
        files = {}
    for name in dict.fromkeys(["model", "spec", "controller", *files]):
        entry = files.get(name)
        if not isinstance(entry, dict) or "path" not in entry or "sha256" not in entry:
            v.add(f"file {name}", False, f"the certificate names no {name} file with its sha256")
            continue
        p = Path(os.path.normpath(folder / entry["path"]))
        if not p.is_file():
            v.add(f"file {name}", False, f"the {name} file {p} is missing")
            continue
        digest = sha256(p)
        if v.add(f"file {name}", digest == entry["sha256"],
                 f"{p}: sha256 matches" if digest == entry["sha256"] else
                 f"{p} was changed since the certificate was written (sha256 {digest[:12]}..., "
                 f"certificate says {str(entry['sha256'])[:12]}...)"):
            resolved[name] = p
    if not v.ok:  # a file missing or changed: nothing below can be re-derived from it
        return v

    model = load_model(resolved["model"])
    spec = load_spec(resolved["spec"], model)
    try:
        with np.load(resolved["controller"]) as z:
            arrays = {k: z[k] for k in ("controller", "layers", "v_init", "v_lo", "init_mask")}
    except (OSError, ValueError, KeyError, zipfile.BadZipFile) as exc:
        raise InputFileError(f"{resolved['controller']} is not a controller file: {exc}", code="E503",
                             hint="write the certificate again with nnsynth-check MODEL SPEC --out DIR") from None
    gp = None
    if data.get("model_error") is not None:
        if "error" not in resolved:
            v.add("model error", False, "the certificate has a GP error but names no checked error file")
            return v
        try:
            gp = from_hyperparameters(resolved["error"], model.state_names, model.input_names,
                                      data["model_error"]["dimensions"], int(data["model_error"].get("seed", 0)))
        except (KeyError, TypeError, ValueError) as exc:
            v.add("model error", False, f"the model_error section is malformed: {exc}")
            return v
        v.add("model error", True, f"GP posterior rebuilt from {resolved['error']} and the stored hyperparameters")
    elif model.error is not None:
        v.add("model error", False, "the model has an error gp but the certificate no model_error section")
        return v
    ab = Abstraction.build(model, spec, gp)
    N, A, H = ab.n_cells, model.n_inputs, spec.horizon
    controller, layers = unpack_controller(arrays["controller"], arrays["layers"])
    shape_ok = (arrays["controller"].ndim == 3 and arrays["controller"].shape[0] == H
                and arrays["controller"].shape[2] == N and layers == tuple(ab.product.layers))
    if not v.add("controller", shape_ok and all(np.all((c >= 0) & (c < A)) for c in controller),
                 f"{len(controller)} layers of {N} cells, actions in 0 .. {A - 1}" if shape_ok else
                 f"the controller's shape {arrays['controller'].shape} or its live states do not fit the "
                 f"grid ({N} cells), the horizon ({H}) and the product's layers"):
        return v
    mask = ab.init_mask
    p, everywhere = spec.threshold.p, spec.threshold.everywhere
    v.add("threshold", data["threshold"] == {"probability": p, "everywhere": everywhere},
          f"probability >= {p:g}" + (" everywhere" if everywhere else " on the average"))

    # V: the independent centre evaluation of the stored controller
    centre = evaluate(ab, controller, "centre", progress)
    worst = float(np.abs(centre.v_init - arrays["v_init"]).max())
    v.add("values", worst <= VALUE_TOLERANCE and np.array_equal(arrays["init_mask"].astype(bool), mask),
          f"V per cell re-derived (largest difference {worst:.2e})" if worst <= VALUE_TOLERANCE else
          f"controller.npz's V differs from the re-derived V by up to {worst:.3g}")
    v_avg, v_min = float(centre.v_init[mask].mean()), float(centre.v_init[mask].min())
    bad = [f"{k} is {data[k]!r} in the certificate but {x!r} re-derived"
           for k, x in (("v_avg", v_avg), ("v_min", v_min)) if not _close(data[k], x, VALUE_TOLERANCE)]
    v.add("v_avg", not bad, "; ".join(bad) or f"V_avg {v_avg:.6f}, V_min {v_min:.6f}")

    stored_m = data["margin"]
    declared = stored_m.get("lipschitz_f") if stored_m.get("lipschitz_declared") else None
    mg = margin(model, H, declared, gp)
    margin_s = margin_section(mg, v_min if everywhere else v_avg, p, model, everywhere, 0.0)
    _compare(v, "margin", stored_m, margin_s, EXACT_TOLERANCE)

    stored_i = data["interval"]
    refine = int(stored_i.get("refine", 1))
    v_lo, plain = interval_bound(model, spec, controller, refine, ab, progress)
    worst = float(np.abs(v_lo - arrays["v_lo"]).max())
    v.add("interval values", worst <= EXACT_TOLERANCE and bool(np.all(plain <= v_lo + 1e-15)),
          f"V_lo per cell re-derived (largest difference {worst:.2e})" if worst <= EXACT_TOLERANCE else
          f"controller.npz's V_lo differs from the re-derived V_lo by up to {worst:.3g}")
    if refine == 1 or not ab.labelling.partial.any():  # else a finer grid may resolve partial labels
        below = bool(np.all(v_lo <= centre.v_init + 1e-12))
        v.add("V_lo <= V", below, "the bound lies below the centre value in every cell" if below else
              "V_lo exceeds V in some cell: a bug in nnsynth")
    interval_s = interval_section(v_lo, plain, mask, p, everywhere, refine, 0.0, gp is not None)
    _compare(v, "interval", stored_i, interval_s, EXACT_TOLERANCE)

    stored_mc = data["monte_carlo"]
    if stored_mc is not None:
        try:
            mc = simulate(model, spec, ab.automaton, ab.product.layers, controller, mask,
                          samples=int(stored_mc["samples"]), seed=int(stored_mc["seed"]), v_lo=v_lo, gp=gp)
            low, high = clopper_pearson(mc.successes, mc.samples, float(stored_mc["confidence"]))
            derived = {"samples": mc.samples, "successes": mc.successes, "ci_low": low, "ci_high": high,
                       "v_lo_sample_mean": mc.v_lo_sample_mean, "consistent": True,
                       "supports_threshold": bool(low >= p)}
            _compare(v, "monte_carlo", stored_mc, derived, EXACT_TOLERANCE,
                     f"{mc.successes} of {mc.samples} simulated trajectories satisfy the spec: "
                     f"[{low:.4f}, {high:.4f}] at {100 * float(stored_mc['confidence']):.0f}%")
        except MonteCarloInconsistent as exc:
            v.add("monte_carlo", False, str(exc))
        except (KeyError, TypeError, ValueError) as exc:
            v.add("monte_carlo", False, f"the monte_carlo section is malformed: {exc}")

    certified, reason = overall(margin_s, interval_s)
    v.certified = certified
    ok = data["certified"] is certified and data["verdict"] == ("certified" if certified else "not certified")
    v.add("verdict", ok, f"{'certified' if certified else 'not certified'}: {reason}" if ok else
          f"the certificate says {data['verdict']!r} but the re-derived verdict is "
          f"{'certified' if certified else 'not certified'} ({reason})")
    return v
