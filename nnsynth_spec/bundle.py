"""A certificate on disk, read once for everyone: ``verify``, ``report``, ``export``, the pytest
plugin and the API (:func:`load_certificate`) all open it here.

:func:`read_document` parses certificate.json strictly (no NaN or Infinity, no key twice, no nesting
deeper than the schema's, the schema and version, then every section typed by
:func:`nnsynth_spec.document.from_json`); :func:`open_bundle` resolves the files it names — only
regular files inside the allowed folders (:func:`resolve_file`) — and checks their sha256; a
:class:`Bundle` then loads the model and spec and, on the grid the run synthesised on, the
controller's arrays, each checked from its header before any data is read. Every refusal is an
:class:`~nnsynth_spec.diagnostics.InputFileError` with its code (E501-E505) and, for a key of the
JSON, its position.
"""

from __future__ import annotations

import json
import os
import re
import stat
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np

from .diagnostics import InputFileError, Source, Span
from .document import SCHEMA, SCHEMA_VERSION, ControllerArrays, Document, DocumentError, from_json, json_int
from .files import sha256
from .model import Model, load_model
from .spec import Spec, load_spec

MAX_CERTIFICATE_BYTES = 16 << 20  # a certificate is a few kB; anything this large is not one
MAX_JSON_DEPTH = 32  # the schema nests 5 levels deep
SUFFIXES = {"model": ".nnm", "spec": ".ltl", "controller": ".npz", "expert": ".csv",
            "error": ".csv"}  # names of each kind
WRITE_AGAIN = "write the certificate again with nnsynth-check MODEL SPEC --out DIR"


# ---------------------------------------------------------------------------------------------
# certificate.json, strictly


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


def key_span(source: Source, key: str) -> Span | None:
    """Where the key path ``key`` ("interval.refine", "synthesis.refinement.tried[1].v_lo") appears in
    the text, for messages about that key: each name searched after the one before it (a list index
    ``[k]`` skips to the (k+1)-th object's next name), since a short name such as ``refine`` also
    appears in other sections. None when it is not found."""
    at, m = 0, None
    skip = 0
    for part in key.split("."):
        name, _, index = part.partition("[")
        for _ in range(skip + 1):
            m = re.compile(r'"' + re.escape(name) + r'"\s*:').search(source.text, at)
            if m is None:
                return None
            at = m.end()
        skip = int(index.rstrip("]")) if index.rstrip("]").isdigit() else 0
    assert m is not None
    line = source.text.count("\n", 0, m.start()) + 1
    col = m.start() - (source.text.rfind("\n", 0, m.start()) + 1) + 1
    return Span(source, line, col, line, col + len(m.group(0).split(":")[0].rstrip()))


def read_document(path: Path | str) -> tuple[Document, Source]:
    """The certificate's typed document and its text; an InputFileError (E501, E502, E504) when it
    is not one."""
    path = Path(path)
    source = Source.read(path, max_bytes=MAX_CERTIFICATE_BYTES)
    nested = InputFileError("the certificate is nested too deeply to be one", code="E501",
                            hint="verify reads the certificate.json that nnsynth-check writes")
    try:
        # (json_int: an integer past 64 bits is refused at its key by from_json, E504)
        data = json.loads(source.text, object_pairs_hook=_no_duplicates, parse_constant=_no_constant,
                          parse_int=json_int)
    except json.JSONDecodeError as exc:
        span = Span(source, exc.lineno, exc.colno, exc.lineno, exc.colno + 1)
        raise InputFileError(f"the certificate is not valid JSON: {exc.msg}", span, code="E501",
                             hint="the file is truncated or was edited by hand; " + WRITE_AGAIN) from None
    except _Refused as exc:
        raise InputFileError(f"the certificate is not acceptable JSON: {exc}", code="E501",
                             hint="nnsynth writes every key once and only finite numbers") from None
    except RecursionError:
        raise nested from None
    if _depth(data) > MAX_JSON_DEPTH:
        raise nested
    if not isinstance(data, dict) or data.get("schema") != SCHEMA:
        raise InputFileError(f"{path} is not an nnsynth certificate (no \"schema\": \"{SCHEMA}\")", code="E502",
                             hint="verify reads the certificate.json that nnsynth-check writes")
    version = data.get("schema_version")
    if version != SCHEMA_VERSION or isinstance(version, bool):
        raise InputFileError(f"{path}: certificate schema version {version!r} is not supported (this nnsynth "
                             f"reads version {SCHEMA_VERSION})", key_span(source, "schema_version"), code="E502",
                             hint="verify it with the nnsynth release that wrote it, or certify again")
    try:
        return from_json(data), source
    except DocumentError as exc:
        raise InputFileError(f"{path}: {exc}", key_span(source, exc.problems[0][0]), code="E504",
                             hint="the schema is docs/certificate.md; " + WRITE_AGAIN) from None


# ---------------------------------------------------------------------------------------------
# The files a certificate names


def default_roots(certificate: Path | str) -> tuple[Path, ...]:
    """The folders whose files a certificate may name: its own folder's tree and the current
    working directory's (the checkout a CI job or a user verifies in)."""
    return (Path(certificate).resolve().parent, Path.cwd().resolve())


FILE_RULES_HINT = ("a certificate names its files relative to its own folder; outside its folder tree and the "
                   "current directory's only files named like their kind (.nnm, .ltl, .npz, .csv) are read; "
                   "pass --root DIR to allow another tree")


def resolve_file(folder: Path, given: str, name: str, roots: Sequence[Path]) -> Path:
    """The path ``given`` (a certificate's file entry ``name``), when it may be read: relative to the
    certificate's folder; once links are resolved, inside one of ``roots`` or a file of its kind by
    name (a model ``.nnm``, a spec ``.ltl``, a controller ``.npz``, data ``.csv``); and a regular file
    (never a device, a pipe or a folder). Otherwise an InputFileError (E505) that says which rule it
    breaks; E001 when it is missing."""
    if Path(given).is_absolute() or "\x00" in given:
        raise InputFileError(f"the certificate's {name} file {given!r} is an absolute path", code="E505",
                             hint=FILE_RULES_HINT)
    return allowed_file(folder / given, f"the certificate's {name} file {given!r}", name, roots)


def allowed_file(path: Path, what: str, name: str, roots: Sequence[Path]) -> Path:
    """``path`` resolved, when the file rules let verify read it (see :func:`resolve_file`; ``what``
    names it in messages); an InputFileError otherwise (E505; E001 when it is missing)."""
    target = Path(os.path.realpath(path))
    inside = any(target == r or r in target.parents for r in roots)
    if not inside and target.suffix != SUFFIXES.get(name):
        raise InputFileError(f"{what} lies outside the allowed folders ({', '.join(str(r) for r in roots)}) "
                             f"and is not a {SUFFIXES.get(name, name)} file", code="E505", hint=FILE_RULES_HINT)
    try:
        mode = target.stat().st_mode
    except OSError:
        raise InputFileError(f"{what} ({path}) is missing", code="E001",
                             hint="the certificate needs the files it names") from None
    if not stat.S_ISREG(mode):
        raise InputFileError(f"{what} is not a regular file", code="E505", hint=FILE_RULES_HINT)
    return target


def model_data_files(model_path: Path) -> dict[str, tuple[Path, str]]:
    """The data files a model file names (``error`` for ``error gp "..."``, ``expert`` for a guide's
    ``expert "..."``), as name -> (path against the model's folder, as written), read from its syntax
    alone, so that a checker can apply its file rules before the model's checks open them. A model
    that does not parse names none here (loading it reports why)."""
    from .diagnostics import Diagnostic
    from .syntax import ErrorDecl, GuideBlock, parse_model_source

    try:
        parsed = parse_model_source(Source.read(model_path))
    except Diagnostic:
        return {}
    folder = parsed.source.directory
    out: dict[str, tuple[Path, str]] = {}
    for d in parsed.declarations:
        if isinstance(d, ErrorDecl):
            out.setdefault("error", (folder / d.path, d.path))
        elif isinstance(d, GuideBlock):
            for e in d.entries:
                if e.key == "expert" and isinstance(e.value, str):
                    out.setdefault("expert", (folder / str(e.value), str(e.value)))
    return out


def _array_header(z: zipfile.ZipFile, name: str) -> tuple[tuple[int, ...], np.dtype]:
    with z.open(f"{name}.npy") as fh:
        version = np.lib.format.read_magic(fh)
        if version == (1, 0):
            shape, _, dtype = np.lib.format.read_array_header_1_0(fh)
        else:
            shape, _, dtype = np.lib.format.read_array_header_2_0(fh)
    return tuple(shape), np.dtype(dtype)


def load_arrays(path: Path, expected: Mapping[str, tuple[tuple[int | None, ...], str]]) -> ControllerArrays:
    """The arrays of controller.npz, each checked — shape and kind from its header, before any data is
    read — against ``expected`` (name -> (shape with None for any size, numpy kind letters)); only
    ``candidates`` (a guided run's) may be absent. An InputFileError (E503) names what is wrong."""
    try:
        with zipfile.ZipFile(path) as z:
            members = {n[:-4] for n in z.namelist() if n.endswith(".npy")}
            if len(members) != len(z.namelist()):
                raise InputFileError(f"{path} holds files that are not arrays", code="E503", hint=WRITE_AGAIN)
            missing = [k for k in expected if k != "candidates" and k not in members]
            extra = sorted(members - set(expected))
            if missing or extra:
                raise InputFileError(f"{path} is not a controller file: " + "; ".join(
                    ([f"no array {', '.join(missing)}"] if missing else []) +
                    ([f"unexpected arrays {', '.join(extra)}"] if extra else [])), code="E503", hint=WRITE_AGAIN)
            for name in members:
                shape, dtype = _array_header(z, name)
                want, kinds = expected[name]
                if dtype.kind not in kinds or dtype.hasobject or len(shape) != len(want) or any(
                        w is not None and w != s for w, s in zip(want, shape)):
                    raise InputFileError(f"{path}: the array {name} has shape {shape} and type {dtype}, not "
                                         f"{tuple('*' if w is None else w for w in want)} of kind {kinds}",
                                         code="E503", hint=WRITE_AGAIN)
        with np.load(path, allow_pickle=False) as z:
            return ControllerArrays(**{k: z[k] for k in members})
    except InputFileError:
        raise
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile, RuntimeError) as exc:
        raise InputFileError(f"{path} is not a controller file: {exc}", code="E503", hint=WRITE_AGAIN) from None


# ---------------------------------------------------------------------------------------------
# The bundle


@dataclass(frozen=True)
class Bundle:
    """A certificate read from disk: its document, the files it names that were resolved, and what
    their sha256 says (``changed``: name -> the digest found, where it is not the certificate's;
    ``missing``: names whose file is gone)."""

    path: Path
    document: Document
    source: Source
    files: Mapping[str, Path]
    changed: Mapping[str, str]
    missing: tuple[str, ...]
    roots: tuple[Path, ...] = ()

    def key_span(self, key: str) -> Span | None:
        return key_span(self.source, key)

    def file(self, name: str) -> Path:
        """The resolved file ``name``; an InputFileError when the certificate names none or it is gone."""
        if name not in self.document.files:
            raise InputFileError(f"the certificate {self.path} names no {name} file", code="E504",
                                 hint="a certificate of a run names the model, the spec and the controller")
        if name not in self.files:
            raise InputFileError(f"the certificate's {name} file {self.document.files[name].path} is missing",
                                 code="E001", hint="the certificate needs the files it names")
        return self.files[name]

    def inputs(self) -> tuple[Model, Spec]:
        """The model and the spec, as their files declare them (the model file's grid). The data files
        the model names are held to the file rules before its checks open them (E505): a model may
        name any path, and a certificate's checker reads only what the rules allow."""
        model_path = self.file("model")
        for name, (path, written) in model_data_files(model_path).items():
            try:
                allowed_file(path, f"the model's {name} file {written!r}", name, self.roots)
            except InputFileError as exc:
                if exc.code != "E001":
                    raise  # (a missing one: the model's own check reports it, at its line)
        model = load_model(model_path)
        return model, load_spec(self.file("spec"), model)

    def synthesis_grid(self, model: Model, spec: Spec) -> tuple[Model, Spec]:
        """The grid the controller lives on: the model file's, refined ``interval.refine`` times."""
        from .abstraction import refined

        return refined(model, spec, self.document.interval.refine)

    def arrays(self, model: Model, spec: Spec, widest: int | None = None) -> ControllerArrays:
        """controller.npz, checked against the synthesis grid ``model`` and ``spec`` (``widest``: the
        product's most live states in a layer, when known)."""
        return load_arrays(self.file("controller"), ControllerArrays.expected(spec.horizon, model.n_cells, widest))


def open_bundle(path: Path | str, roots: Sequence[Path | str] | None = None,
                names: Sequence[str] | Callable[[Document], Sequence[str]] | None = None) -> Bundle:
    """Read the certificate at ``path`` and resolve the files it names (only ``names``, when given:
    a list, or a function of the document that says which), each within ``roots`` (default
    :func:`default_roots`) and digested. A file the rules forbid to read is refused (E505); one that
    is missing is recorded in ``missing``."""
    path = Path(path)
    document, source = read_document(path)
    if callable(names):
        names = names(document)
    allowed = tuple(Path(r).resolve() for r in roots) if roots is not None else default_roots(path)
    files: dict[str, Path] = {}
    changed: dict[str, str] = {}
    missing: list[str] = []
    for name, entry in document.files.items():
        if names is not None and name not in names:
            continue
        try:
            found = resolve_file(path.parent, entry.path, name, allowed)
        except InputFileError as exc:
            if exc.code != "E001":
                raise  # a file the rules forbid to read: refused
            missing.append(name)
            continue
        files[name] = found
        digest = sha256(found)
        if digest != entry.sha256:
            changed[name] = digest
    return Bundle(path, document, source, files, changed, tuple(missing), allowed)


@dataclass(frozen=True)
class LoadedCertificate:
    """A certificate with everything it names loaded: the document, the model and the spec on the
    grid the controller was synthesised on, the controller (per time step, (live states, cells)
    input indices) and its live automaton states per layer, the arrays of controller.npz."""

    path: Path
    document: Document
    model: Model
    spec: Spec
    controller: tuple[np.ndarray, ...]
    layers: tuple[tuple[int, ...], ...]
    arrays: ControllerArrays
    changed: tuple[str, ...]  # the files changed since it was written (only with strict=False)

    @property
    def certified(self) -> bool:
        return self.document.certified


def load_certificate(path: Path | str, roots: Sequence[Path | str] = (), *, strict: bool = True) -> LoadedCertificate:
    """The certificate at ``path`` with its model, spec and controller loaded and checked to fit
    each other (the controller's layers are the spec's product's, its inputs on the grid, V and V_lo
    probabilities). ``roots``: folders its files may lie in besides the default ones. With ``strict``
    a file changed since the certificate was written is an error (E506; a missing one is E001 either
    way). Re-deriving its verdicts is :func:`nnsynth_spec.verify.verify`'s work, not this one's."""
    return load(path, roots, strict=strict)


def load(path: Path | str, roots: Sequence[Path | str] = (), *, strict: bool = True,
         trajectories: int = 0) -> LoadedCertificate:
    """:func:`load_certificate`, planned for a report that draws ``trajectories`` closed-loop runs."""
    from .abstraction import UniformGrid, label_cells
    from .automaton import to_automaton
    from .limits import EDITED_HINT, check_refine, default_memory_budget, plan_report
    from .product import Product

    path = Path(path)
    bundle = open_bundle(path, (*default_roots(path), *(Path(r).resolve() for r in roots)),
                         names=("model", "spec", "controller"))
    where = {name: bundle.file(name) for name in ("model", "spec", "controller")}
    if strict and bundle.changed:
        name = next(iter(bundle.changed))
        raise InputFileError(f"{where[name]} was changed since the certificate {path} was written "
                             "(its sha256 differs)", code="E506",
                             hint="run nnsynth-check verify on the certificate, or certify the files again")
    model, spec = bundle.inputs()
    # the caps of the synthesis grid, its labels, the controller's arrays and any drawn
    # trajectories before any of them exists (E601-E607)
    check_refine(model, bundle.document.interval.refine, bundle.key_span("interval.refine"), option="interval.refine",
                 hint=EDITED_HINT)
    model, spec = bundle.synthesis_grid(model, spec)
    plan_report(model, spec, default_memory_budget(), trajectories=trajectories)
    arrays = bundle.arrays(model, spec)
    controller, layers = arrays.unpacked()
    product = Product.build(to_automaton(spec), spec.horizon, label_cells(UniformGrid.of(model), spec))
    if layers != tuple(product.layers) or any(np.any((c < 0) | (c >= model.n_inputs)) for c in controller):
        raise InputFileError(f"{where['controller']} does not fit the model's grid and the spec's product",
                             code="E503", hint="run nnsynth-check verify on the certificate")
    if not all(np.all(np.isfinite(a)) and np.all((a >= 0) & (a <= 1)) for a in (arrays.v_init, arrays.v_lo)):
        raise InputFileError(f"{where['controller']}: V or V_lo holds values outside [0, 1]", code="E503",
                             hint="run nnsynth-check verify on the certificate")
    return LoadedCertificate(path, bundle.document, model, spec, controller, layers, arrays,
                             tuple(str(where[n]) for n in bundle.changed))
