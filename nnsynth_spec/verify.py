"""The independent checker of a certificate: ``verify(path)`` re-derives every verdict from the files.

It reads certificate.json strictly (no NaN or Infinity, no duplicate keys, every section of the
schema with the right types), checks the sha256 of the files it names — only regular files inside
the allowed folders (:func:`resolve_file`) — loads them, and recomputes with policy evaluation only,
never the synthesis: the centre values V (:mod:`bound`'s own evaluation, not the engine's), the
system section, the margin with a freshly derived L_f, the interval bound V_lo, the Monte Carlo run
(same seed, same samples: the same successes), each verdict and its reason. What cannot be
re-derived (when the file was written, how long each phase took, which settings the synthesis used)
is type-checked and checked for consistency with what can; no verdict rests on it (docs/certificate.md,
"What verify checks"). Any difference is a failed check naming the key; a file that cannot be read
as a certificate at all is an :class:`~nnsynth_spec.diagnostics.InputFileError` with its position.
"""

from __future__ import annotations

import json
import math
import os
import re
import stat
import sys
import zipfile
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path
from typing import Any, Callable, Iterable, Sequence

import numpy as np

from .abstraction import refined
from .bound import evaluate, interval_bound
from .certificate import (
    SCHEMA,
    SCHEMA_VERSION,
    interval_section,
    margin_section,
    monte_carlo_section,
    overall,
    sha256,
    unpack_controller,
)
from .diagnostics import InputFileError, Source, Span
from .gp import fit as gp_fit
from .gp import from_hyperparameters
from .margin import margin
from .model import load_model
from .montecarlo import CONFIDENCE, MonteCarloInconsistent, clopper_pearson, simulate
from .product_abstraction import build_abstraction
from .spec import load_spec

Progress = Callable[[str, int, int], None]

VALUE_TOLERANCE = 1e-9  # V from an independent evaluation: the same sums in another order
EXACT_TOLERANCE = 1e-12  # V_lo and the margin: the same arithmetic, recomputed
MAX_CERTIFICATE_BYTES = 16 << 20  # a certificate is a few kB; anything this large is not one
MAX_JSON_DEPTH = 32  # the schema nests 4 levels deep
FILE_NAMES = ("model", "spec", "controller", "expert", "error")
SUFFIXES = {"model": ".nnm", "spec": ".ltl", "controller": ".npz", "expert": ".csv",
            "error": ".csv"}  # names of each kind
ARRAYS = ("controller", "layers", "v_init", "v_lo", "init_mask")
PROVENANCE = ("tool.version", "created", "synthesis.seconds", "synthesis.settings", "synthesis.rounds",
              "synthesis.refinement", "margin.seconds",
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
# Reading certificate.json strictly


class _Refused(ValueError):
    """A JSON document that is valid JSON but not acceptable (duplicate key, non-finite number)."""


def _no_duplicates(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in pairs:
        if k in out:
            raise _Refused(f"the key {k!r} appears twice in one object")
        out[k] = v
    return out


def _no_constant(name: str) -> Any:
    raise _Refused(f"{name} is not a number a certificate may hold (JSON has no NaN or Infinity)")


def _depth(value: Any) -> int:
    """Nesting depth, iteratively (a hostile file must not exhaust the stack here either)."""
    deepest, stack = 0, [(value, 1)]
    while stack:
        v, d = stack.pop()
        deepest = max(deepest, d)
        if d > MAX_JSON_DEPTH:
            return d
        if isinstance(v, dict):
            stack.extend((x, d + 1) for x in v.values())
        elif isinstance(v, list):
            stack.extend((x, d + 1) for x in v)
    return deepest


def _key_span(source: Source, key: str) -> Span | None:
    """Where ``"key":`` first appears in the text, for messages about that key."""
    m = re.search(r'"' + re.escape(key) + r'"\s*:', source.text)
    if m is None:
        return None
    line = source.text.count("\n", 0, m.start()) + 1
    col = m.start() - (source.text.rfind("\n", 0, m.start()) + 1) + 1
    return Span(source, line, col, line, col + len(key) + 2)


def read_certificate(path: Path | str) -> dict[str, Any]:
    """The certificate's JSON, strictly parsed and schema-checked; an InputFileError (E501, E502,
    E504) when it is not one."""
    path = Path(path)
    source = Source.read(path, max_bytes=MAX_CERTIFICATE_BYTES)
    try:
        data = json.loads(source.text, object_pairs_hook=_no_duplicates, parse_constant=_no_constant)
    except json.JSONDecodeError as exc:
        span = Span(source, exc.lineno, exc.colno, exc.lineno, exc.colno + 1)
        raise InputFileError(f"the certificate is not valid JSON: {exc.msg}", span, code="E501",
                             hint="the file is truncated or was edited by hand; write it again with "
                                  "nnsynth-check MODEL SPEC --out DIR") from None
    except _Refused as exc:
        raise InputFileError(f"the certificate is not acceptable JSON: {exc}", code="E501",
                             hint="nnsynth writes every key once and only finite numbers") from None
    except RecursionError:
        raise InputFileError("the certificate is nested too deeply to be one", code="E501",
                             hint="verify reads the certificate.json that nnsynth-check writes") from None
    if _depth(data) > MAX_JSON_DEPTH:
        raise InputFileError("the certificate is nested too deeply to be one", code="E501",
                             hint="verify reads the certificate.json that nnsynth-check writes")
    if not isinstance(data, dict) or data.get("schema") != SCHEMA:
        raise InputFileError(f"{path} is not an nnsynth certificate (no \"schema\": \"{SCHEMA}\")", code="E502",
                             hint="verify reads the certificate.json that nnsynth-check writes")
    if data.get("schema_version") != SCHEMA_VERSION or isinstance(data.get("schema_version"), bool):
        raise InputFileError(f"{path}: certificate schema version {data.get('schema_version')!r} is not "
                             f"supported (this nnsynth reads version {SCHEMA_VERSION})", code="E502",
                             hint="verify it with the nnsynth release that wrote it, or certify again")
    problems = list(_schema_problems(data))
    if problems:
        key, what = problems[0]
        more = f" (and {len(problems) - 1} more)" if len(problems) > 1 else ""
        raise InputFileError(f"{path}: {key} {what}{more}", _key_span(source, key.split(".")[-1].split("[")[0]),
                             code="E504", hint="the schema is docs/certificate.md; write the certificate again "
                                               "with nnsynth-check MODEL SPEC --out DIR")
    return data


# The schema: for each key a test of its value. Sections that verify re-derives are compared key by
# key later; here every value gets its type, so that nothing below meets a string for a number.

def _is_num(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _is_int(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _num(lo: float | None = None, hi: float | None = None, *, null: bool = False) -> Callable[[Any], str | None]:
    def test(v: Any) -> str | None:
        if v is None and null:
            return None
        if not _is_num(v):
            return "is not a finite number" + (" or null" if null else "")
        if (lo is not None and v < lo) or (hi is not None and v > hi):
            return f"is {v!r}, outside [{lo}, {hi}]"
        return None
    return test


def _int(lo: int = 0, *, null: bool = False) -> Callable[[Any], str | None]:
    def test(v: Any) -> str | None:
        if v is None and null:
            return None
        if not _is_int(v):
            return "is not a whole number" + (" or null" if null else "")
        return f"is {v}, below {lo}" if v < lo else None
    return test


def _of(kind: type | tuple[type, ...], *, null: bool = False) -> Callable[[Any], str | None]:
    def test(v: Any) -> str | None:
        if v is None and null:
            return None
        ok = isinstance(v, kind) and not (isinstance(v, bool) and kind is not bool)
        return None if ok else f"is not {'an object' if kind is dict else 'a list' if kind is list else kind.__name__}"  # type: ignore[union-attr]
    return test


def _list_of(item: Callable[[Any], str | None]) -> Callable[[Any], str | None]:
    def test(v: Any) -> str | None:
        if not isinstance(v, list):
            return "is not a list"
        for i, x in enumerate(v):
            bad = item(x)
            if bad:
                return f"[{i}] {bad}"
        return None
    return test


def _iso_time(v: Any) -> str | None:
    if not isinstance(v, str):
        return "is not a string"
    try:
        datetime.fromisoformat(v)
    except ValueError:
        return "is not an ISO 8601 time"
    return None


_BOOL, _STR, _OBJ = _of(bool), _of(str), _of(dict)
_SCHEMA: dict[str, Callable[[Any], str | None]] = {
    "tool": _OBJ, "tool.name": lambda v: None if v == "nnsynth" else "is not \"nnsynth\"", "tool.version": _STR,
    "created": _iso_time, "files": _OBJ,
    "system": _OBJ, "threshold": _OBJ, "threshold.probability": _num(0, 1), "threshold.everywhere": _BOOL,
    "synthesis": _OBJ, "synthesis.mode": _STR, "synthesis.actions_per_cell": _int(1),
    "synthesis.objective": lambda v: None if v in ("centre", "robust") else "is not \"centre\" or \"robust\"",
    "synthesis.refinement": _OBJ, "synthesis.refinement.tried": _list_of(_of(dict)),
    "synthesis.refinement.stopped_by": _STR,
    "synthesis.settings": _OBJ, "synthesis.seconds": _num(0, null=True), "synthesis.rounds": _list_of(_num(0, 1)),
    "model_error": _of(dict, null=True), "v_avg": _num(0, 1), "v_min": _num(0, 1), "v_max": _num(0, 1),
    "margin": _OBJ, "margin.seconds": _num(0), "interval": _OBJ, "interval.refine": _int(1),
    "interval.seconds": _num(0), "monte_carlo": _OBJ, "monte_carlo.samples": _int(0),
    "monte_carlo.seed": _int(-(1 << 63)), "monte_carlo.confidence": _num(0, 1), "monte_carlo.seconds": _num(0),
    "certified": _BOOL, "verdict": _STR, "reason": _STR,
}
_SETTINGS: dict[str, Callable[[Any], str | None]] = {
    "local_actions": _int(1), "iterations": _int(1), "epochs": _int(1), "batch_size": _int(1),
    "learning_rate": _num(0), "seed": _int(-(1 << 63)), "hidden": _list_of(_int(1)), "lift_epochs": _int(0),
    "expert": _of(str, null=True),
}


def _lookup(data: dict, key: str) -> tuple[bool, Any]:
    v: Any = data
    for part in key.split("."):
        if not isinstance(v, dict) or part not in v:
            return False, None
        v = v[part]
    return True, v


def _schema_problems(data: dict) -> Iterable[tuple[str, str]]:
    top = {"schema", "schema_version", *(k.split(".")[0] for k in _SCHEMA)}
    for k in data:
        if k not in top:
            yield k, "is not a key of the certificate schema"
    for key, test in _SCHEMA.items():
        parent = key.rsplit(".", 1)[0] if "." in key else None
        if parent is not None and not isinstance(_lookup(data, parent)[1], dict):
            continue  # reported for the parent
        present, value = _lookup(data, key)
        if not present:
            yield key, "is missing"
            continue
        bad = test(value)
        if bad:
            yield key, bad
    for section in ("tool", "synthesis"):  # the sections verify does not compare key by key
        keys = {k.split(".")[1] for k in _SCHEMA if k.startswith(section + ".")}
        value = data.get(section)
        if isinstance(value, dict):
            for k in value:
                if k not in keys:
                    yield f"{section}.{k}", "is not a key of the certificate schema"
    files = data.get("files")
    if isinstance(files, dict):
        for name, entry in files.items():
            if name not in FILE_NAMES:
                yield f"files.{name}", f"is not a file the certificate can name ({', '.join(FILE_NAMES)})"
            elif not isinstance(entry, dict) or set(entry) != {"path", "sha256"}:
                yield f"files.{name}", "is not an object of exactly path and sha256"
            elif not isinstance(entry["path"], str) or not entry["path"]:
                yield f"files.{name}.path", "is not a file name"
            elif not isinstance(entry["sha256"], str) or not re.fullmatch(r"[0-9a-f]{64}", entry["sha256"]):
                yield f"files.{name}.sha256", "is not a sha256 digest (64 hex digits)"
    settings = _lookup(data, "synthesis.settings")[1]
    if isinstance(settings, dict):
        for k, v in settings.items():
            check = _SETTINGS.get(k)
            if check is None:
                yield f"synthesis.settings.{k}", "is not a synthesis setting"
            elif (problem := check(v)) is not None:
                yield f"synthesis.settings.{k}", problem


# ---------------------------------------------------------------------------------------------
# The files a certificate names


def default_roots(certificate: Path) -> tuple[Path, ...]:
    """The folders whose files a certificate may name: its own folder's tree and the current
    working directory's (the checkout a CI job or a user verifies in)."""
    return (Path(certificate).resolve().parent, Path.cwd().resolve())


def resolve_file(folder: Path, entry: dict, name: str, roots: Sequence[Path]) -> Path:
    """The path a certificate's file entry names, when it may be read: relative to the certificate's
    folder; once links are resolved, inside one of ``roots`` or a file of its kind by name (a model
    ``.nnm``, a spec ``.ltl``, a controller ``.npz``, data ``.csv``); and a regular file (never a device,
    a pipe or a folder). Otherwise an InputFileError (E505) that says which rule it breaks."""
    given = entry["path"]
    hint = ("a certificate names its files relative to its own folder; outside its folder tree and the "
            "current directory's only files named like their kind (.nnm, .ltl, .npz, .csv) are read; pass "
            "--root DIR to allow another tree")
    if Path(given).is_absolute() or "\x00" in given:
        raise InputFileError(f"the certificate's {name} file {given!r} is an absolute path", code="E505",
                             hint=hint)
    target = Path(os.path.realpath(folder / given))
    inside = any(target == r or r in target.parents for r in roots)
    if not inside and target.suffix != SUFFIXES.get(name):
        raise InputFileError(f"the certificate's {name} file {given!r} lies outside the allowed folders "
                             f"({', '.join(str(r) for r in roots)}) and is not a {SUFFIXES.get(name, name)} file",
                             code="E505", hint=hint)
    try:
        mode = target.stat().st_mode
    except OSError:
        raise InputFileError(f"the certificate's {name} file {folder / given} is missing", code="E001",
                             hint="the certificate needs the files it names") from None
    if not stat.S_ISREG(mode):
        raise InputFileError(f"the certificate's {name} file {given!r} is not a regular file", code="E505",
                             hint=hint)
    return target


def _array_header(z: zipfile.ZipFile, name: str) -> tuple[tuple[int, ...], np.dtype]:
    with z.open(f"{name}.npy") as fh:
        version = np.lib.format.read_magic(fh)
        if version == (1, 0):
            shape, _, dtype = np.lib.format.read_array_header_1_0(fh)
        else:
            shape, _, dtype = np.lib.format.read_array_header_2_0(fh)
    return tuple(shape), np.dtype(dtype)


def load_controller(path: Path, expected: dict[str, tuple[tuple[int | None, ...], str]]) -> dict[str, np.ndarray]:
    """The arrays of controller.npz, each checked — shape and kind from its header, before any data is
    read — against ``expected`` (name -> (shape with None for any size, numpy kind letters)); the
    optional ``candidates`` of a guided run too. An InputFileError (E503) names what is wrong."""
    hint = "write the certificate again with nnsynth-check MODEL SPEC --out DIR"
    try:
        with zipfile.ZipFile(path) as z:
            members = {n[:-4] for n in z.namelist() if n.endswith(".npy")}
            if len(members) != len(z.namelist()):
                raise InputFileError(f"{path} holds files that are not arrays", code="E503", hint=hint)
            missing = [k for k in expected if k != "candidates" and k not in members]
            extra = sorted(members - set(expected))
            if missing or extra:
                raise InputFileError(f"{path} is not a controller file: " + "; ".join(
                    ([f"no array {', '.join(missing)}"] if missing else []) +
                    ([f"unexpected arrays {', '.join(extra)}"] if extra else [])), code="E503", hint=hint)
            for name in members:
                shape, dtype = _array_header(z, name)
                want, kinds = expected[name]
                if dtype.kind not in kinds or dtype.hasobject or len(shape) != len(want) or any(
                        w is not None and w != s for w, s in zip(want, shape)):
                    raise InputFileError(f"{path}: the array {name} has shape {shape} and type {dtype}, not "
                                         f"{tuple('*' if w is None else w for w in want)} of kind {kinds}",
                                         code="E503", hint=hint)
        with np.load(path, allow_pickle=False) as z:
            return {k: z[k] for k in members}
    except InputFileError:
        raise
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile, RuntimeError) as exc:
        raise InputFileError(f"{path} is not a controller file: {exc}", code="E503", hint=hint) from None


# ---------------------------------------------------------------------------------------------
# Comparing what the certificate says with what verify derives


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


def _compare(v: Verification, section: str, stored: dict, derived: dict, tol: float,
             detail: str | None = None, skip: Sequence[str] = ("seconds",), top_level: bool = False) -> bool:
    """One check: every key of ``stored`` and ``derived`` (but ``skip``) present in both and equal
    (numbers within ``tol``); ``top_level`` keys are named without the section."""
    keys = [k for k in dict.fromkeys([*derived, *stored]) if k not in skip]
    bad = [k for k in keys if k not in stored or k not in derived or not _close(stored[k], derived[k], tol)]
    name = (lambda k: k) if top_level else (lambda k: f"{section}.{k}")
    if bad:
        return v.add(section, False, "; ".join(
            f"{name(k)} is not in the certificate" if k not in stored else
            f"{name(k)} is not a key of the schema" if k not in derived else
            f"{name(k)} is {stored[k]!r} in the certificate but {derived[k]!r} re-derived" for k in bad))
    return v.add(section, True, detail or str(derived.get("reason", "re-derived")))


def verify(path: Path | str, progress: Progress | None = None, roots: Sequence[Path] | None = None) -> Verification:
    """Re-derive every verdict of the certificate at ``path`` (see the module docstring). ``roots``:
    the folders its files may lie in (default :func:`default_roots`). Long: the checks of
    docs/certificate.md in their order (files, schema, grid, controller, each verdict); each needs what
    the ones before it loaded."""
    path = Path(path)
    data = read_certificate(path)
    v = Verification(path)
    folder = path.parent
    roots = tuple(Path(r).resolve() for r in roots) if roots is not None else default_roots(path)
    files = data["files"]
    synthesis = data["synthesis"]
    settings = synthesis["settings"]

    # which files the run used, and only those
    needed = ["model", "spec", "controller"]
    if settings.get("expert"):
        needed.append("expert")
    if data["model_error"] is not None:
        needed.append("error")
    unexpected = [n for n in files if n not in needed]
    v.add("files", not unexpected and all(n in files for n in needed),
          f"the run used {', '.join(needed)}" if not unexpected and all(n in files for n in needed) else
          "; ".join([f"the certificate names no {n} file (the run used one)" for n in needed if n not in files] +
                    [f"the certificate names a {n} file the run did not use" for n in unexpected]))
    resolved: dict[str, Path] = {}
    for name in needed:
        if name not in files:
            continue
        try:
            found = resolve_file(folder, files[name], name, roots)
        except InputFileError as exc:
            if exc.code != "E001":
                raise  # a file the rules forbid to read: refused, not a failed check
            v.add(f"file {name}", False, exc.message)
            continue
        digest = sha256(found)
        if v.add(f"file {name}", digest == files[name]["sha256"],
                 f"{_shown(found)}: sha256 matches" if digest == files[name]["sha256"] else
                 f"{found} was changed since the certificate was written (sha256 {digest[:12]}..., "
                 f"certificate says {files[name]['sha256'][:12]}...)"):
            resolved[name] = found
    if not v.ok:  # a file missing or changed: nothing below can be re-derived from it
        return v

    model = load_model(resolved["model"])
    spec = load_spec(resolved["spec"], model)
    gp = None
    if data["model_error"] is not None:
        stored_gp = data["model_error"]
        try:
            dims = stored_gp["dimensions"]
            gp = from_hyperparameters(resolved["error"], model.state_names, model.input_names, dims,
                                      int(stored_gp["seed"]))
        except (KeyError, TypeError, ValueError, IndexError, ArithmeticError) as exc:
            v.add("model error", False, f"the model_error section is malformed: {exc!r}")
            return v
        derived_gp = gp.summary()
        ok = _compare(v, "model_error", stored_gp, derived_gp, 1e-9,
                      f"GP posterior rebuilt from {files['error']['path']} and the stored hyperparameters",
                      skip=("fit_seconds", "file"))
        # the hyperparameters are the fit's: verify's own seeded fit finds no better likelihood
        refit = gp_fit(resolved["error"], model.state_names, model.input_names, seed=gp.seed)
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

    source = Source.read(path)
    plan_certificate(model, spec, default_memory_budget(), refine=data["interval"]["refine"],
                     samples=data["monte_carlo"]["samples"], refine_span=_key_span(source, "refine"),
                     samples_span=_key_span(source, "samples"))
    # the controller lives on the grid the run synthesised on: the model file's, refined
    refine = data["interval"]["refine"]
    model, spec = refined(model, spec, refine)
    ab = build_abstraction(model, spec, gp)
    N, A, H = ab.n_cells, model.n_inputs, spec.horizon
    S = max([len(layer) for layer in ab.product.layers] + [1])
    expected = {"controller": ((H, S, N), "iu"), "layers": ((H + 1, S), "iu"), "v_init": ((N,), "f"),
                "v_lo": ((N,), "f"), "init_mask": ((N,), "b"), "candidates": ((H, N, None), "iu")}
    arrays = load_controller(resolved["controller"], expected)
    controller, layers = unpack_controller(arrays["controller"], arrays["layers"])
    in_range = all(np.all((c >= 0) & (c < A)) for c in controller)
    if not v.add("controller", layers == tuple(ab.product.layers) and in_range,
                 f"{len(controller)} layers of {N} cells, actions in 0 .. {A - 1}" if in_range else
                 f"the controller's actions or its live states do not fit the grid ({N} cells, {A} inputs) "
                 "and the product's layers"):
        return v
    mask = ab.init_mask
    p, everywhere = spec.threshold.p, spec.threshold.everywhere
    _compare(v, "threshold", data["threshold"], {"probability": p, "everywhere": everywhere}, 0.0,
             f"probability >= {p:g}" + (" everywhere" if everywhere else " on the average"))
    system = {
        "model": model.name, "states": list(model.state_names), "inputs": list(model.input_names),
        "cell_counts": list(model.cell_counts), "state_steps": list(model.state_steps), "cells": int(model.n_cells),
        "input_counts": list(model.input_counts), "actions": int(model.n_inputs), "horizon": H,
        "live_states_per_layer": [len(layer) for layer in ab.product.layers], "init_cells": int(mask.sum()),
    }
    _compare(v, "system", data["system"], system, 0.0,
             f"{N} cells x {A} inputs, horizon {H}, {int(mask.sum())} init cells")
    tried = synthesis["refinement"]["tried"]
    last = tried[-1] if tried else {}
    v.add("refinement", last.get("refine") == refine and last.get("cells") == N,
          f"synthesised on the model's grid refined {refine}x ({N} cells)" if last.get("refine") == refine
          and last.get("cells") == N else
          f"the refinement's last grid {last!r} is not the one the controller is on (refine {refine}, {N} cells)")
    robust = synthesis["objective"] == "robust"
    _check_synthesis(v, synthesis, arrays, controller, A, data["interval"]["v_lo_avg"] if robust else data["v_avg"])

    # V: the independent centre evaluation of the stored controller
    centre = evaluate(ab, controller, "centre", progress)
    worst = float(np.abs(centre.v_init - arrays["v_init"]).max())
    v.add("values", worst <= VALUE_TOLERANCE and np.array_equal(arrays["init_mask"], mask),
          f"V per cell re-derived (largest difference {worst:.2e})" if worst <= VALUE_TOLERANCE else
          f"controller.npz's V differs from the re-derived V by up to {worst:.3g}")
    derived_v = {"v_avg": float(centre.v_init[mask].mean()), "v_min": float(centre.v_init[mask].min()),
                 "v_max": float(centre.v_init[mask].max())}
    _compare(v, "v_avg", {k: data[k] for k in derived_v}, derived_v, VALUE_TOLERANCE,
             f"V_avg {derived_v['v_avg']:.6f}, V_min {derived_v['v_min']:.6f}, V_max {derived_v['v_max']:.6f}",
             top_level=True)
    # the sections below quote V; they use the certificate's V, now checked against the re-derived one
    v_quoted = data["v_min"] if everywhere else data["v_avg"]

    stored_m = data["margin"]
    declared = stored_m.get("lipschitz_declared")
    if declared is not None and not (_is_num(declared) and declared > 0):
        v.add("margin", False, f"margin.lipschitz_declared is {declared!r}, not a number > 0")
        declared = None
    mg = margin(model, H, declared, gp)
    margin_s = margin_section(mg, v_quoted, p, model, everywhere, 0.0)
    detail = margin_s["reason"]
    if mg.refuted:
        detail = (f"L_f re-derived: the declared {mg.lipschitz_declared:.6g} is below the sound bound "
                  f"{mg.lipschitz_derived:.6g}")
    _compare(v, "margin", stored_m, margin_s, EXACT_TOLERANCE, detail)

    v_lo, plain = interval_bound(ab, controller, progress)
    worst = float(np.abs(v_lo - arrays["v_lo"]).max())
    v.add("interval values", worst <= EXACT_TOLERANCE and bool(np.all(plain <= v_lo + 1e-15)),
          f"V_lo per cell re-derived (largest difference {worst:.2e})" if worst <= EXACT_TOLERANCE else
          f"controller.npz's V_lo differs from the re-derived V_lo by up to {worst:.3g}")
    below = bool(np.all(v_lo <= centre.v_init + 1e-12))
    v.add("V_lo <= V", below, "the bound lies below the centre value in every cell" if below else
          "V_lo exceeds V in some cell: a bug in nnsynth")
    interval_s = interval_section(arrays["v_lo"].astype(np.float64), plain, mask, p, everywhere, refine, 0.0,
                                  gp is not None)
    _compare(v, "interval", data["interval"], interval_s, EXACT_TOLERANCE)

    stored_mc = data["monte_carlo"]
    samples, seed = stored_mc["samples"], stored_mc["seed"]
    try:
        mc = simulate(model, spec, ab.automaton, ab.product.layers, controller, mask, samples=samples,
                      seed=seed, v_lo=v_lo, gp=gp) if samples > 0 else None
        derived_mc = monte_carlo_section(mc, samples, seed, p)
        if mc is not None:
            derived_mc["ci_low"], derived_mc["ci_high"] = clopper_pearson(mc.successes, mc.samples, CONFIDENCE)
        _compare(v, "monte_carlo", stored_mc, derived_mc, EXACT_TOLERANCE,
                 "no Monte Carlo run (--mc 0)" if mc is None else
                 f"{mc.successes} of {mc.samples} simulated trajectories satisfy the spec: "
                 f"[{derived_mc['ci_low']:.4f}, {derived_mc['ci_high']:.4f}] at {100 * CONFIDENCE:.0f}%")
    except MonteCarloInconsistent as exc:
        v.add("monte_carlo", False, str(exc))

    certified, reason = overall(margin_s, interval_s)
    v.certified = certified
    derived_verdict = {"certified": certified, "verdict": "certified" if certified else "not certified",
                       "reason": reason}
    _compare(v, "verdict", {k: data[k] for k in derived_verdict}, derived_verdict, 0.0,
             f"{derived_verdict['verdict']}: {reason}", top_level=True)
    return v


def _shown(path: Path) -> str:
    """A path as a user recognises it: relative to the current directory when below it."""
    try:
        return str(path.relative_to(Path.cwd().resolve()))
    except ValueError:
        return str(path)


def _check_synthesis(v: Verification, synthesis: dict, arrays: dict[str, np.ndarray],
                     controller: Sequence[np.ndarray], n_actions: int, v_avg: float) -> None:
    """What the synthesis section claims, against the controller: the mode and its search (every
    action of a guided controller lies in the window the run says it searched; an exhaustive run
    searched every input), and the best round's V_avg. Timings and settings are provenance."""
    mode, per_cell, rounds = synthesis["mode"], synthesis["actions_per_cell"], synthesis["rounds"]
    tried = synthesis["refinement"]["tried"]
    adaptive = bool(tried) and "leaves" in tried[-1]
    problems = []
    if mode == "exhaustive":
        if per_cell != n_actions:
            problems.append(f"an exhaustive run searches all {n_actions} inputs, not {per_cell}")
        if "candidates" in arrays:
            problems.append("an exhaustive run has no guided windows, but controller.npz holds some")
        if rounds or synthesis["settings"]:
            problems.append("an exhaustive run has no rounds and no guided settings")
    elif mode == "guided":
        cand = arrays.get("candidates")
        if cand is None:
            problems.append("a guided run stores its windows (candidates), but controller.npz has none")
        elif cand.shape[2] != per_cell:
            problems.append(f"the windows hold {cand.shape[2]} inputs per cell, not {per_cell}")
        else:
            for t, rows in enumerate(controller):
                if rows.size and not np.all((rows[:, :, None] == cand[t][None, :, :]).any(axis=2)):
                    problems.append(f"at t = {t} the controller takes inputs outside the windows searched")
                    break
        missing = sorted(set(_SETTINGS) - set(synthesis["settings"]))
        if missing:
            problems.append(f"the guided settings lack {', '.join(missing)}")
        iterations = synthesis["settings"].get("iterations")
        if not rounds:
            problems.append("a guided run has at least one round")
        elif isinstance(iterations, int) and len(rounds) > iterations:
            problems.append(f"{len(rounds)} rounds, more than the {iterations} iterations the settings allow")
        elif adaptive:
            pass  # the rounds' values are of the leaves, which verify does not rebuild: provenance
        elif not _close(max(rounds), v_avg, VALUE_TOLERANCE):
            which = "V_lo avg" if synthesis["objective"] == "robust" else "V_avg"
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
