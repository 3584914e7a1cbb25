"""Certificates: the paper's margin check, the sound interval bound and Monte Carlo, written as
``certificate.json`` and ``controller.npz`` (schema: docs/certificate.md, sections:
:mod:`nnsynth_spec.document`).

:func:`certify` takes a synthesis :class:`~nnsynth_spec.synthesis.Outcome` and derives three verdicts:

- ``margin``: Theorem 1, V_avg >= p + ς (V_min for ``everywhere``), ς = λ·H·𝒜·L_τ;
- ``interval``: the sound bound, the mean (or least) V_lo over init >= p;
- ``monte_carlo``: a 99% Clopper–Pearson interval of the continuous closed loop; not a verdict but a
  consistency check (its upper end may not lie below the bound).

The certificate is ``certified`` when the margin or the interval verdict holds. :func:`write` puts
both files in a folder atomically (temporary file, then rename; the JSON last).
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Callable, Literal, Mapping, cast

import numpy as np

from . import reads
from .bound import evaluate, interval_bound
from .cost import average, cost_to_go
from .diagnostics import InputFileError
from .document import (
    SCHEMA,
    SCHEMA_VERSION,
    ControllerArrays,
    CostProbe,
    CostSection,
    Document,
    FileEntry,
    GuidedSettings,
    Refinement,
    RefinementLevel,
    Synthesis,
    Threshold,
    Tool,
    from_json,
    pack_controller,
    to_json,
)
from .environment import writing
from .files import atomic_write, discard, sha256
from .guide import GuidedResult
from .margin import margin
from .montecarlo import simulate
from .product_abstraction import ProductAbstraction, build_abstraction
from .synthesis import Outcome
from .verdicts import (
    cost_section,
    interval_section,
    margin_section,
    model_error_section,
    monte_carlo_section,
    overall,
    system_section,
)
from .version import __version__

Progress = Callable[[str, int, int], None]

DEFAULT_SAMPLES = 10_000

CERTIFICATE_FILE = "certificate.json"
CONTROLLER_FILE = "controller.npz"

__all__ = ["SCHEMA", "SCHEMA_VERSION", "Certificate", "certify", "write", "sha256"]


@dataclass(frozen=True)
class Certificate:
    """What :func:`certify` derived: the document of certificate.json (its ``files`` are filled in by
    :func:`write`) and the arrays of controller.npz; ``inputs`` the further files it rests on."""

    document: Document
    arrays: ControllerArrays
    inputs: Mapping[str, Path] = field(default_factory=dict)

    @property
    def certified(self) -> bool:
        return self.document.certified

    @property
    def verdict(self) -> str:
        return self.document.verdict

    @property
    def reason(self) -> str:
        return self.document.reason


def synthesis_section(outcome: Outcome, v_lo: float, bound_seconds: float) -> Synthesis:
    """How the controller was found, from the typed result (a guided loop's settings and rounds); an
    outcome without a refinement record is its one grid, with the V_lo it reached (``v_lo``)."""
    result, best = outcome.result, outcome.best
    if isinstance(result, GuidedResult):
        settings: GuidedSettings | None = from_json(result.settings, GuidedSettings)
        mode, seconds, rounds = "guided", result.seconds, tuple(float(r.v_avg) for r in result.rounds)
    else:
        settings, mode, seconds, rounds = None, best.mode, best.seconds, ()
    if best.objective not in ("centre", "robust"):
        raise ValueError(f"certify: objective {best.objective!r} is neither centre nor robust")
    return Synthesis(mode=mode, objective=cast(Literal["centre", "robust"], best.objective),
                     refinement=Refinement(outcome.tried or (RefinementLevel(
                         refine=outcome.refine, cells=int(outcome.model.n_cells), v_lo=v_lo,
                         seconds=float(seconds or 0.0) + bound_seconds, leaves=None),), outcome.stopped_by),
                     actions_per_cell=int(best.actions_per_cell), settings=settings,
                     seconds=None if seconds is None else float(seconds), rounds=rounds)


def certify(outcome: Outcome, *, samples: int = DEFAULT_SAMPLES, seed: int = 0, lipschitz_f: float | None = None,
            progress: Progress | None = None, device: str = "cpu", cluster: Any = None) -> Certificate:
    """The certificate of the controller of ``outcome`` (see the module docstring), on the grid it was
    synthesised on: the model file's refined ``outcome.refine`` times (recorded so that ``verify``
    rebuilds the same grid). The outcome's bound and abstraction are used where it carries them. The
    bound and the Monte Carlo run go to ``device``, or are shared among a ``cluster``'s workers (the
    same figures: nnsynth_spec.cluster).
    Long: the verdicts, then the sections of the document one after another (docs/certificate.md)."""
    model, spec, best = outcome.model, outcome.spec, outcome.best
    p, everywhere = spec.threshold.p, spec.threshold.everywhere
    ab: ProductAbstraction = outcome.abstraction if outcome.abstraction is not None else build_abstraction(model, spec)
    if tuple(best.layers) != tuple(ab.product.layers):
        raise ValueError("certify: the result's product layers differ from the model's and the spec's")
    mask = np.asarray(best.init_mask, dtype=bool)
    # V, the abstraction's value of the controller, by the policy evaluation verify repeats (bit for bit:
    # the synthesis's own V sums in another order, and a robust synthesis maximised V_lo instead)
    v_init = np.asarray(evaluate(ab, best.controller, "centre").v_init, dtype=np.float64)
    v = float(v_init[mask].min() if everywhere else v_init[mask].mean())

    t0 = time.perf_counter()
    mg = margin(model, spec.horizon, lipschitz_f, ab.gp)
    margin_s = margin_section(mg, v, p, model, everywhere, time.perf_counter() - t0)

    t0 = time.perf_counter()
    if outcome.bound is None:
        v_lo, plain = interval_bound(ab, best.controller, progress, device=device, cluster=cluster)
        bound_seconds = time.perf_counter() - t0
    else:
        v_lo, plain, bound_seconds = outcome.bound.v_lo, outcome.bound.plain, outcome.bound.seconds
    if np.any(plain > v_lo + 1e-15):
        raise AssertionError("certify: the plain bound exceeds the ordering algorithm's: a bug in nnsynth")
    interval_s = dataclasses.replace(
        interval_section(v_lo, plain, mask, p, everywhere, outcome.refine, bound_seconds, ab.gp is not None),
        device="cpu" if str(device).split(":")[0] == "cpu" else str(device))  # the refinement's bound: the same

    t0 = time.perf_counter()
    enclosure = None if model.cost is None else cost_to_go(ab, best.controller, "interval", device=device,
                                                           progress=progress)
    cost_seconds = time.perf_counter() - t0
    j_bounds = None if enclosure is None else enclosure.bounds
    mc = simulate(model, spec, ab.automaton, ab.product.layers, best.controller, mask, samples=samples,
                  seed=seed, v_lo=v_lo, progress=progress, gp=ab.gp, device=device,
                  cluster=cluster, j_bounds=j_bounds) if samples > 0 else None
    expected_cost = None if model.cost is None else _cost_section(ab, best, mask, mc, enclosure, cost_seconds)
    certified, reason = overall(margin_s, interval_s)
    psi, live = pack_controller(best.controller, best.layers, len(mask))
    document = Document(
        schema=SCHEMA, schema_version=SCHEMA_VERSION, tool=Tool("nnsynth", __version__),
        created=datetime.now(timezone.utc).isoformat(timespec="seconds"), files={},
        system=system_section(model, spec, ab.product.layers, mask),
        threshold=Threshold(probability=p, everywhere=everywhere),
        synthesis=synthesis_section(outcome, interval_s.v_lo_min if everywhere else interval_s.v_lo_avg, bound_seconds),
        model_error=model_error_section(ab.gp),
        v_avg=float(v_init[mask].mean()), v_min=float(v_init[mask].min()), v_max=float(v_init[mask].max()),
        margin=margin_s, interval=interval_s, monte_carlo=monte_carlo_section(mc, samples, seed, p),
        expected_cost=expected_cost, certified=certified, verdict="certified" if certified else "not certified",
        reason=reason)
    candidates = getattr(best, "candidates", None)  # a guided run's windows (export --actions guided)
    arrays = ControllerArrays(psi, live, v_init, np.asarray(v_lo, dtype=np.float64), mask,
                              None if candidates is None else np.asarray(candidates, dtype=np.int32))
    inputs: dict[str, Path] = {}  # the further files the run read, which the certificate names too
    if document.synthesis.settings is not None and document.synthesis.settings.expert:
        inputs["expert"] = Path(document.synthesis.settings.expert)
    if ab.gp is not None:
        inputs["error"] = Path(ab.gp.path)
    return Certificate(document, arrays, inputs)


def _cost_section(ab: ProductAbstraction, best: Any, mask: np.ndarray, mc: Any, enclosure: Any,
                  seconds: float) -> CostSection:
    """The expected cost of the controller: J from the synthesis where it weighed the cost (else its
    own evaluation), the enclosure's means, the Monte Carlo estimate, the rule that weighed it."""
    t0 = time.perf_counter()
    j_init = best.j_init if best.j_init is not None else cost_to_go(ab, best.controller, "centre").values
    weights = None if ab.leaves is None else ab.source_weights()
    method, tolerance, weight = "off", None, None
    probes: tuple[CostProbe, ...] = ()
    if best.cost_rule is not None:
        method, tolerance, weight = "lexicographic", best.cost_rule.tolerance, best.cost_rule.weight
        if best.cost_sweep is not None:
            method = "constrained"
            probes = tuple(CostProbe(x.weight, x.v_avg, x.j_avg, x.meets) for x in best.cost_sweep.probes)
    return cost_section(ab.model, method, tolerance, weight, probes, average(j_init, mask, weights),
                        (average(enclosure.j_lo, mask, weights), average(enclosure.j_hi, mask, weights)), mc,
                        seconds + time.perf_counter() - t0)


def _relative(target: Path, folder: Path) -> str:
    try:
        return os.path.relpath(target.resolve(), folder.resolve())
    except ValueError:  # another drive
        return str(target.resolve())


def _read_digest(path: Path) -> str:
    """The sha256 of the bytes the run read from ``path`` (:mod:`nnsynth_spec.reads`), once the file
    is checked to hold them still; E020 when it changed during the run."""
    now = sha256(path)
    ledger = reads.current()
    digest = now if ledger is None else ledger.digest(path, now)
    if digest is None:
        raise InputFileError(f"{path} changed while the run was using it (its sha256 is no longer that of "
                             "the bytes the run read): no certificate is written", code="E020",
                             hint="let a run finish before editing its inputs, then run it again")
    return digest


def write(cert: Certificate, folder: Path | str, model_path: Path | str, spec_path: Path | str,
          extra_files: dict[str, Path] | None = None) -> Path:
    """Write controller.npz, then certificate.json (with the files' sha256), into ``folder``; returns
    the certificate's path. A reader never sees a half-written file under either name."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    # the inputs first: one changed during the run (E020) leaves the folder as it was
    files = {"model": Path(model_path), "spec": Path(spec_path), **cert.inputs, **(extra_files or {})}
    entries = {name: FileEntry(_relative(p, folder), _read_digest(p)) for name, p in files.items()}
    out = folder / CERTIFICATE_FILE
    # an earlier certificate here would name the controller about to be replaced: it goes first, so
    # that an interruption leaves no certificate rather than a wrong one
    discard(out)  # a regular file (through a link too); a device or pipe there is left as it is
    ctrl = folder / CONTROLLER_FILE
    arrays = cert.arrays.as_dict()
    with writing(ctrl):  # a full disk, a read-only folder: E010 naming the file (environment.py)
        atomic_write(ctrl, lambda fh: np.savez_compressed(fh, **arrays), binary=True)  # type: ignore[arg-type]
    entries["controller"] = FileEntry(CONTROLLER_FILE, sha256(ctrl))
    data = to_json(dataclasses.replace(cert.document, files=entries))
    with writing(out):
        atomic_write(out, lambda fh: fh.write(json.dumps(data, indent=2, allow_nan=False) + "\n"), binary=False)
    return out
