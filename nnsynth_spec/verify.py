"""The independent checker of a certificate: ``verify(path)`` re-derives every verdict from the files.

It opens the certificate as every reader does (:mod:`nnsynth_spec.bundle`: the JSON strictly, every
section typed, the sha256 of the files it names — only regular files inside the allowed folders),
loads them, and recomputes with policy evaluation only,
never the synthesis: the centre values V (:mod:`bound`'s own evaluation, not the engine's), the
system section, the margin with a freshly derived L_f, the interval bound V_lo, the Monte Carlo run
(same seed, same samples: the same successes), each verdict and its reason. What cannot be
re-derived (when the file was written, how long each phase took, which settings the synthesis used)
is type-checked and checked for consistency with what can; no verdict rests on it (docs/certificate.md,
"What verify checks"). Any difference is a failed check naming the key; a file that cannot be read
as a certificate at all is an :class:`~nnsynth_spec.diagnostics.InputFileError` with its position.
"""

from __future__ import annotations

import dataclasses
import math
import os
import re
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from .bound import evaluate, interval_bound
from .bundle import open_bundle
from .cost import average, cost_to_go
from .document import CostSection, Document, IntervalSection, Refinement, Synthesis, Threshold, to_json
from .gp import fit as gp_fit
from .gp import from_hyperparameters
from .margin import margin
from .montecarlo import CONFIDENCE, MonteCarloInconsistent, clopper_pearson, simulate
from .product_abstraction import build_abstraction
from .verdicts import (
    cost_section,
    interval_section,
    margin_section,
    model_error_section,
    monte_carlo_section,
    overall,
    system_section,
)

Progress = Callable[[str, int, int], None]

# The numbers a verdict rests on (V, V_lo, the margin, the Monte Carlo counts) are recomputed by the
# same functions on the same inputs, so they must be the certificate's bit for bit: an edit of any of
# them, however small, fails its check; and the verdicts are computed from the re-derived numbers
# only. A bound computed on another device (interval.device) sums in another order: its V_lo is
# compared to DEVICE_TOLERANCE, which cannot move a verdict, which verify derives itself.
EXACT_TOLERANCE = 0.0
DEVICE_TOLERANCE = 1e-9
DEVICE = re.compile(r"cpu|cuda(:\d+)?|mps|xpu(:\d+)?")  # interval.device: where the run computed V_lo
VALUE_TOLERANCE = 1e-9  # the synthesis's own V (a guided round's V_avg): the DP's sums in another order
PROVENANCE = ("tool.version", "created", "synthesis.seconds", "synthesis.settings", "synthesis.rounds",
              "synthesis.refinement.tried[*].seconds", "synthesis.objective", "margin.seconds",
              "interval.seconds", "monte_carlo.seconds", "model_error.fit_seconds", "model_error.file")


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


# ---------------------------------------------------------------------------------------------
# Comparing what the certificate says with what verify derives


def _is_num(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _close(a: Any, b: Any, tol: float) -> bool:
    if isinstance(a, bool) or isinstance(b, bool) or a is None or b is None:
        return type(a) is type(b) and a == b
    if _is_num(a) and _is_num(b):
        return abs(float(a) - float(b)) <= tol * max(1.0, abs(float(a)), abs(float(b)))
    if isinstance(a, (int, float)) and isinstance(b, (int, float)):  # inf on either side
        return a == b
    if isinstance(a, list) and isinstance(b, list):
        return len(a) == len(b) and all(_close(x, y, tol) for x, y in zip(a, b))
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(_close(a[k], b[k], tol) for k in a)
    return type(a) is type(b) and a == b


def _compare(v: Verification, section: str, stored: Any, derived: Any, tol: float,
             detail: str | None = None, skip: Sequence[str] = ("seconds",), top_level: bool = False) -> bool:
    """One check: every key of the sections ``stored`` and ``derived`` (typed sections or their JSON
    objects; but ``skip``) equal (numbers within ``tol``); ``top_level`` keys are named without the
    section."""
    stored_j, derived_j = to_json(stored), to_json(derived)
    keys = [k for k in dict.fromkeys([*derived_j, *stored_j]) if k not in skip]
    bad = [k for k in keys if k not in stored_j or k not in derived_j or not _close(stored_j[k], derived_j[k], tol)]
    name = (lambda k: k) if top_level else (lambda k: f"{section}.{k}")
    if bad:
        return v.add(section, False, "; ".join(
            f"{name(k)} is not in the certificate" if k not in stored_j else
            f"{name(k)} is not a key of the schema" if k not in derived_j else
            f"{name(k)} is {stored_j[k]!r} in the certificate but {derived_j[k]!r} re-derived" for k in bad))
    return v.add(section, True, detail or str(derived_j.get("reason", "re-derived")))


def verify(path: Path | str, progress: Progress | None = None, roots: Sequence[Path] | None = None) -> Verification:
    """Re-derive every verdict of the certificate at ``path`` (see the module docstring). ``roots``:
    the folders its files may lie in (default :func:`~nnsynth_spec.bundle.default_roots`). Long: the
    checks of docs/certificate.md in their order (files, schema, grid, controller, each verdict); each
    needs what the ones before it loaded."""
    path = Path(path)
    bundle = open_bundle(path, roots, names=_needed)
    doc = bundle.document
    v = Verification(path)

    # which files the run used, and only those
    needed = _needed(doc)
    named = doc.files
    unexpected = [n for n in named if n not in needed]
    complete = not unexpected and all(n in named for n in needed)
    v.add("files", complete, f"the run used {', '.join(needed)}" if complete else
          "; ".join([f"the certificate names no {n} file (the run used one)" for n in needed if n not in named] +
                    [f"the certificate names a {n} file the run did not use" for n in unexpected]))
    for name in needed:
        if name in bundle.missing:
            v.add(f"file {name}", False, f"the certificate's {name} file {path.parent / named[name].path} is missing")
        elif name in bundle.changed:
            found, digest = bundle.files[name], bundle.changed[name]
            v.add(f"file {name}", False, f"{found} was changed since the certificate was written (sha256 "
                  f"{digest[:12]}..., certificate says {named[name].sha256[:12]}...)")
        elif name in bundle.files:
            v.add(f"file {name}", True, f"{_shown(bundle.files[name])}: sha256 matches")
    if not v.ok:  # a file missing or changed: nothing below can be re-derived from it
        return v

    model, spec = bundle.inputs()
    if not _same_data_files(v, model, bundle.files):
        return v
    gp = None
    if doc.model_error is not None:
        stored_gp = doc.model_error
        try:
            gp = from_hyperparameters(bundle.files["error"], model.state_names, model.input_names,
                                      [to_json(d) for d in stored_gp.dimensions], stored_gp.seed)
        except (KeyError, TypeError, ValueError, IndexError, ArithmeticError) as exc:
            v.add("model error", False, f"the model_error section is malformed: {exc!r}")
            return v
        ok = _compare(v, "model_error", stored_gp, model_error_section(gp), 1e-9,
                      f"GP posterior rebuilt from {named['error'].path} and the stored hyperparameters",
                      skip=("fit_seconds", "file"))
        # the hyperparameters are the fit's: verify's own seeded fit finds no better likelihood
        refit = gp_fit(bundle.files["error"], model.state_names, model.input_names, seed=gp.seed)
        worse = [i for i, (a, b) in enumerate(zip(gp.dims, refit.dims))
                 if a.log_likelihood < b.log_likelihood - 1e-6 * max(1.0, abs(b.log_likelihood))]
        ok = v.add("model error fit", not worse, "the stored hyperparameters maximise the log marginal likelihood "
                   "as well as verify's own fit" if not worse else
                   f"verify's own fit of g_{model.state_names[worse[0]]} has a higher log marginal likelihood "
                   f"({refit.dims[worse[0]].log_likelihood:.6g}) than the stored hyperparameters "
                   f"({gp.dims[worse[0]].log_likelihood:.6g}): they are not the fit's") and ok
        if not ok or model.error is None:
            if model.error is None:
                v.add("model error", False, "the certificate has a GP error but the model has no error gp")
            return v
    elif model.error is not None:
        v.add("model error", False, "the model has an error gp but the certificate no model_error section")
        return v
    # the certificate's refinement and samples are the JSON's: capped and estimated before the
    # abstraction exists (E604-E607, with the key's position)
    from .limits import default_memory_budget, plan_certificate

    refine, samples, seed = doc.interval.refine, doc.monte_carlo.samples, doc.monte_carlo.seed
    plan_certificate(model, spec, default_memory_budget(), refine=refine, samples=samples,
                     refine_span=bundle.key_span("interval.refine"),
                     samples_span=bundle.key_span("monte_carlo.samples"))
    # the controller lives on the grid the run synthesised on: the model file's, refined
    model, spec = bundle.synthesis_grid(model, spec)
    ab = build_abstraction(model, spec, gp)
    N, A, H = ab.n_cells, model.n_inputs, spec.horizon
    arrays = bundle.arrays(model, spec, max([len(layer) for layer in ab.product.layers] + [1]))
    controller, layers = arrays.unpacked()
    in_range = all(np.all((c >= 0) & (c < A)) for c in controller)
    if not v.add("controller", layers == tuple(ab.product.layers) and in_range,
                 f"{len(controller)} layers of {N} cells, actions in 0 .. {A - 1}" if in_range else
                 f"the controller's actions or its live states do not fit the grid ({N} cells, {A} inputs) "
                 "and the product's layers"):
        return v
    mask = ab.init_mask
    p, everywhere = spec.threshold.p, spec.threshold.everywhere
    _compare(v, "threshold", doc.threshold, Threshold(p, everywhere), 0.0,
             f"probability >= {p:g}" + (" everywhere" if everywhere else " on the average"))
    _compare(v, "system", doc.system, system_section(model, spec, ab.product.layers, mask), 0.0,
             f"{N} cells x {A} inputs, horizon {H}, {int(mask.sum())} init cells")
    tried = doc.synthesis.refinement.tried
    last = tried[-1] if tried else None
    on_grid = last is not None and last.refine == refine and last.cells == N
    v.add("refinement", on_grid, f"synthesised on the model's grid refined {refine}x ({N} cells)" if on_grid else
          f"the refinement's last grid {None if last is None else to_json(last)!r} is not the one the controller "
          f"is on (refine {refine}, {N} cells)")
    robust = doc.synthesis.objective == "robust"
    _check_synthesis(v, doc.synthesis, arrays.candidates, controller, A,
                     doc.interval.v_lo_avg if robust else doc.v_avg, doc.expected_cost)

    # V: the independent centre evaluation of the stored controller
    centre = evaluate(ab, controller, "centre", progress)
    same = np.array_equal(centre.v_init, arrays.v_init) and np.array_equal(arrays.init_mask, mask)
    v.add("values", same, "V per cell re-derived: the certificate's, bit for bit" if same else
          f"controller.npz's V differs from the re-derived V (by up to "
          f"{float(np.abs(centre.v_init - arrays.v_init).max()):.3g})")
    derived_v = {"v_avg": float(centre.v_init[mask].mean()), "v_min": float(centre.v_init[mask].min()),
                 "v_max": float(centre.v_init[mask].max())}
    _compare(v, "v_avg", {"v_avg": doc.v_avg, "v_min": doc.v_min, "v_max": doc.v_max}, derived_v, EXACT_TOLERANCE,
             f"V_avg {derived_v['v_avg']:.6f}, V_min {derived_v['v_min']:.6f}, V_max {derived_v['v_max']:.6f}",
             top_level=True)
    # the sections below quote V: the re-derived V, never the certificate's
    v_derived = derived_v["v_min" if everywhere else "v_avg"]

    declared = doc.margin.lipschitz_declared
    if declared is not None and not declared > 0:
        v.add("margin", False, f"margin.lipschitz_declared is {declared!r}, not a number > 0")
        declared = None
    mg = margin(model, H, declared, gp)
    margin_s = margin_section(mg, v_derived, p, model, everywhere, 0.0)
    detail = margin_s.reason
    if mg.refuted:
        detail = (f"L_f re-derived: the declared {mg.lipschitz_declared:.6g} is below the sound bound "
                  f"{mg.lipschitz_derived:.6g}")
    _compare(v, "margin", doc.margin, margin_s, EXACT_TOLERANCE, detail)

    v_lo, plain = interval_bound(ab, controller, progress)
    device = doc.interval.device
    if not v.add("interval device", DEVICE.fullmatch(device) is not None, f"V_lo was computed on {device}"
                 if DEVICE.fullmatch(device) else f"interval.device {device!r} is no torch device nnsynth runs on"):
        return v
    bound_tolerance = EXACT_TOLERANCE if device == "cpu" else DEVICE_TOLERANCE
    worst = float(np.abs(v_lo - arrays.v_lo).max())
    v.add("interval values", worst <= bound_tolerance and bool(np.all(plain <= v_lo + 1e-15)),
          f"V_lo per cell re-derived (largest difference {worst:.2e})" if worst <= bound_tolerance else
          f"controller.npz's V_lo differs from the re-derived V_lo by up to {worst:.3g}")
    below = bool(np.all(v_lo <= centre.v_init + 1e-12))
    v.add("V_lo <= V", below, "the bound lies below the centre value in every cell" if below else
          "V_lo exceeds V in some cell: a bug in nnsynth")
    # the verdict from the re-derived V_lo, never controller.npz's
    interval_s = dataclasses.replace(interval_section(v_lo, plain, mask, p, everywhere, refine, 0.0, gp is not None),
                                     device=doc.interval.device)
    _compare(v, "interval", doc.interval, interval_s, bound_tolerance)
    _check_refinement(v, doc.synthesis.refinement, interval_s, p, bound_tolerance)

    enclosure = None
    if (doc.expected_cost is None) != (model.cost is None):
        v.add("expected_cost", False, "the model declares a cost but the certificate has no expected_cost section"
              if doc.expected_cost is None else "the certificate has an expected_cost section but the model no cost")
    elif model.cost is not None:
        enclosure = cost_to_go(ab, controller, "interval", progress=progress)
    try:
        mc = simulate(model, spec, ab.automaton, ab.product.layers, controller, mask, samples=samples,
                      seed=seed, v_lo=v_lo, gp=gp,
                      j_bounds=None if enclosure is None else enclosure.bounds) if samples > 0 else None
        derived_mc = monte_carlo_section(mc, samples, seed, p)
        if mc is not None:
            low, high = clopper_pearson(mc.successes, mc.samples, CONFIDENCE)
            derived_mc = dataclasses.replace(derived_mc, ci_low=low, ci_high=high)
        _compare(v, "monte_carlo", doc.monte_carlo, derived_mc, EXACT_TOLERANCE,
                 "no Monte Carlo run (--mc 0)" if mc is None else
                 f"{mc.successes} of {mc.samples} simulated trajectories satisfy the spec: "
                 f"[{derived_mc.ci_low:.4f}, {derived_mc.ci_high:.4f}] at {100 * CONFIDENCE:.0f}%")
    except MonteCarloInconsistent as exc:
        v.add("monte_carlo", False, str(exc))
        mc = None
    if enclosure is not None and doc.expected_cost is not None:
        _check_cost(v, doc, ab, controller, enclosure, mc, mask)

    certified, reason = overall(margin_s, interval_s)
    v.certified = certified
    derived_verdict = {"certified": certified, "verdict": "certified" if certified else "not certified",
                       "reason": reason}
    _compare(v, "verdict", {"certified": doc.certified, "verdict": doc.verdict, "reason": doc.reason},
             derived_verdict, 0.0, f"{derived_verdict['verdict']}: {reason}", top_level=True)
    return v


def _check_cost(v: Verification, doc: Document, ab: Any, controller: Sequence[np.ndarray], enclosure: Any,
                mc: Any, mask: np.ndarray) -> None:
    """The expected_cost section re-derived: J of the stored controller (centre), the enclosure's
    means and the Monte Carlo estimate (the same run as monte_carlo's). How the synthesis weighed the
    cost (rule, tolerance, weight, probes) is provenance, checked for consistency: a constrained
    controller's weight is a probe that met p with the certificate's V_avg and J, the least J of those
    that met it."""
    stored = doc.expected_cost
    assert stored is not None
    weights = None if ab.leaves is None else ab.source_weights()
    centre = cost_to_go(ab, controller, "centre")
    derived = cost_section(ab.model, stored.method, stored.tolerance, stored.weight, stored.probes,
                           average(centre.values, mask, weights),
                           tuple(average(b, mask, weights) for b in enclosure.bounds), mc, 0.0)  # type: ignore[arg-type]
    inside = derived.j_lo_avg - 1e-9 <= derived.j_avg <= derived.j_hi_avg + 1e-9
    _compare(v, "expected_cost", stored, derived, VALUE_TOLERANCE,
             f"J_avg {derived.j_avg:.6g} in [{derived.j_lo_avg:.6g}, {derived.j_hi_avg:.6g}]" + (
                 "" if derived.mc_mean is None else
                 f"; Monte Carlo {derived.mc_mean:.6g} [{derived.mc_ci_low:.6g}, {derived.mc_ci_high:.6g}]"))
    v.add("cost enclosure", inside, "the abstraction's J_avg lies in the enclosure's means" if inside else
          "the abstraction's J_avg lies outside [J_lo avg, J_hi avg]: a bug in nnsynth")
    if stored.method == "constrained":
        problems = _sweep_problems(stored, doc)
        v.add("cost sweep", not problems, "; ".join(problems) or
              f"weight {stored.weight:.6g}: the least J of the {sum(x.meets for x in stored.probes)} probes that met p")


def _sweep_problems(stored: CostSection, doc: Document) -> list[str]:
    kept = [x for x in stored.probes if x.weight == stored.weight]
    meeting = [x for x in stored.probes if x.meets]
    if not kept:
        return [f"the weight {stored.weight!r} is none of the sweep's probes"]
    x = kept[0]
    out = []
    p = doc.threshold.probability
    if x.meets != (x.v_avg >= p):
        out.append(f"the probe at weight {x.weight!r} says meets={x.meets} for V {x.v_avg!r} and p = {p:g}")
    tried = doc.synthesis.refinement.tried
    adaptive = bool(tried) and tried[-1].leaves is not None
    same = _close(x.v_avg, doc.measured, VALUE_TOLERANCE) and _close(x.j_avg, stored.j_avg, VALUE_TOLERANCE)
    if not adaptive and not same:
        out.append(f"the kept probe's V {x.v_avg!r} and J {x.j_avg!r} are not the certificate's "
                   f"({doc.measured!r}, {stored.j_avg!r})")
    if meeting and min(m.j_avg for m in meeting) < x.j_avg - VALUE_TOLERANCE * max(1.0, abs(x.j_avg)):
        out.append("a probe that met p has a lower J than the kept one")
    return out


# how a refinement may stop (nnsynth_spec/refinement.py): certified, the one grid asked for, or a budget
STOP_REASONS = ("certified", "--refine", "the cell budget (", "the memory budget at K = ", "the finest lattice (")


def _check_refinement(v: Verification, refinement: Refinement, interval_s: IntervalSection, p: float,
                      tolerance: float) -> None:
    """The refinement's record against the re-derived bound: its last grid's V_lo is the certificate's
    (on a uniform grid, which verify rebuilds; an adaptive run's leaves are provenance), the
    refinement stopped as its rule says (certified exactly when the last grid's V_lo meets p, and no
    earlier grid met it), and the reason is one the refinement gives."""
    tried, stop = refinement.tried, refinement.stopped_by
    measured = interval_s.v_lo_min if interval_s.compared == "V_lo min" else interval_s.v_lo_avg
    problems = []
    last = tried[-1] if tried else None
    if last is not None and last.leaves is None and not _close(last.v_lo, measured, tolerance):
        problems.append(f"the last grid's V_lo {last.v_lo!r} is not the re-derived {measured!r}")
    if not any(stop == r or (r.endswith("(") or r.endswith("= ")) and stop.startswith(r) for r in STOP_REASONS):
        problems.append(f"stopped_by {stop!r} is no reason the refinement gives")
    if stop == "certified" and not interval_s.holds:
        problems.append("the refinement says it stopped certified, but the re-derived V_lo does not meet p")
    if last is not None and last.leaves is None and len(tried) > 1:
        if interval_s.holds and stop != "certified":
            problems.append(f"the last grid's V_lo meets p, so the refinement stopped certified, not by {stop!r}")
        if any(level.v_lo >= p for level in tried[:-1]):
            problems.append("an earlier grid's V_lo meets p: the refinement would have stopped there")
    v.add("refinement record", not problems, "; ".join(problems) or
          f"{len(tried)} grid{'s' if len(tried) != 1 else ''} tried, stopped: {stop}")


def _same_data_files(v: Verification, model: Any, files: Any) -> bool:
    """The GP data the model names is the file the certificate lists (by resolved path; its sha256 was
    checked with the certificate's files): else the posterior verify rebuilds would be of data other
    than the model's. (The expert data is provenance: the controller is checked, not how it was found;
    ``--expert`` may name another file than the model's guide.)"""
    if model.error is None or "error" not in files:
        return True
    declared = Path(os.path.realpath(model.error.path))
    return v.add("model error file", declared == files["error"],
                 f"{_shown(declared)} is the file the model names" if declared == files["error"] else
                 f"the model names {model.error.written or model.error.path} ({_shown(declared)}) but the "
                 f"certificate lists {_shown(files['error'])}: the GP would be rebuilt from other data")


def _needed(doc: Document) -> list[str]:
    """The files the run used: the model, spec and controller; the expert data when the guide read
    some; the GP's data for a model with ``error gp``."""
    needed = ["model", "spec", "controller"]
    if doc.synthesis.settings is not None and doc.synthesis.settings.expert:
        needed.append("expert")
    if doc.model_error is not None:
        needed.append("error")
    return needed


def _shown(path: Path) -> str:
    """A path as a user recognises it: relative to the current directory when below it."""
    try:
        return str(path.relative_to(Path.cwd().resolve()))
    except ValueError:
        return str(path)


def _check_synthesis(v: Verification, synthesis: Synthesis, candidates: np.ndarray | None,
                     controller: Sequence[np.ndarray], n_actions: int, v_avg: float,
                     cost: CostSection | None = None) -> None:
    """What the synthesis section claims, against the controller: the mode and its search (every
    action of a guided controller lies in the window the run says it searched; an exhaustive run
    searched every input), and the best round's V_avg (with a lexicographic cost: a round's, within
    the tolerance of the best). Timings and settings are provenance."""
    mode, per_cell, rounds = synthesis.mode, synthesis.actions_per_cell, synthesis.rounds
    tried = synthesis.refinement.tried
    adaptive = bool(tried) and tried[-1].leaves is not None
    problems = []
    if mode == "exhaustive":
        if per_cell != n_actions:
            problems.append(f"an exhaustive run searches all {n_actions} inputs, not {per_cell}")
        if candidates is not None:
            problems.append("an exhaustive run has no guided windows, but controller.npz holds some")
        if rounds or synthesis.settings is not None:
            problems.append("an exhaustive run has no rounds and no guided settings")
    elif mode == "guided":
        if candidates is None:
            problems.append("a guided run stores its windows (candidates), but controller.npz has none")
        elif candidates.shape[2] != per_cell:
            problems.append(f"the windows hold {candidates.shape[2]} inputs per cell, not {per_cell}")
        else:
            for t, rows in enumerate(controller):
                if rows.size and not np.all((rows[:, :, None] == candidates[t][None, :, :]).any(axis=2)):
                    problems.append(f"at t = {t} the controller takes inputs outside the windows searched")
                    break
        if synthesis.settings is None:
            problems.append("the guided settings are missing (null)")
        iterations = synthesis.settings.iterations if synthesis.settings is not None else None
        if not rounds:
            problems.append("a guided run has at least one round")
        elif iterations is not None and len(rounds) > iterations:
            problems.append(f"{len(rounds)} rounds, more than the {iterations} iterations the settings allow")
        elif adaptive:
            pass  # the rounds' values are of the leaves, which verify does not rebuild: provenance
        elif cost is not None and cost.method != "off":
            kept = any(_close(r, v_avg, VALUE_TOLERANCE) for r in rounds)
            if not kept or v_avg < max(rounds) - (cost.tolerance or 0.0) - VALUE_TOLERANCE:
                problems.append(f"the certificate's V_avg {v_avg!r} is not a round's within the cost's tolerance "
                                f"{cost.tolerance!r} of the best round's {max(rounds)!r}")
        elif not _close(max(rounds), v_avg, VALUE_TOLERANCE):
            which = "V_lo avg" if synthesis.objective == "robust" else "V_avg"
            problems.append(f"the best round's {which} {max(rounds)!r} is not the certificate's {which} {v_avg!r}")
    else:
        problems.append(f"mode {mode!r} is neither guided nor exhaustive")
    v.add("synthesis", not problems, "; ".join(problems) or
          f"{mode}: {per_cell} inputs searched per cell" + (f", {len(rounds)} rounds" if rounds else ""))


class _CallableModule(type(sys.modules[__name__])):  # type: ignore[misc]
    """``nnsynth_spec.verify`` is this module once it is imported (Python binds a package's
    submodules to its attributes); calling it calls :func:`verify`, as the package's API promises."""

    def __call__(self, *args: Any, **kwargs: Any) -> Verification:
        return verify(*args, **kwargs)


sys.modules[__name__].__class__ = _CallableModule
