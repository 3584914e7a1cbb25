"""The certificate as typed data (docs/certificate.md): one frozen dataclass per section of
``certificate.json`` and ``controller.npz``, and the versioned JSON codec.

:func:`to_json` writes any section as the JSON value the file holds; :func:`from_json` reads a whole
document back, strictly: every key of the schema present, none other, each of its type and range;
a :class:`DocumentError` lists every problem with its key path (``margin.lambda``,
``synthesis.refinement.tried[0].cells``). The codec is driven by the dataclasses' type annotations
(bool, int, float, str, ``X | None``, ``Literal``, ``tuple[X, ...]``, ``dict[str, X]``, sections)
and by the bounds each field declares with :func:`value`, so a section is defined once, here.

Nothing here reads files (:mod:`nnsynth_spec.bundle` does) or derives a number
(:mod:`nnsynth_spec.certificate` does).
"""

from __future__ import annotations

import dataclasses
import math
import re
import types
import typing
from dataclasses import dataclass, field
from datetime import datetime
from typing import Any, Callable, Final, Literal, Mapping, Union

import numpy as np

from .limits import MAX_SEED

SCHEMA: Final = "nnsynth-certificate"
SCHEMA_VERSION: Final = 6
FILE_NAMES = ("model", "spec", "controller", "expert", "error")
INT64 = (-(1 << 63), (1 << 63) - 1)  # every whole number a certificate holds is a 64-bit integer


def rule(*, key: str | None = None, lo: float | None = None, hi: float | None = None,
         pattern: str | None = None, what: str | None = None,
         check: Callable[[Any], str | None] | None = None) -> dict[str, Any]:
    """A field's metadata: its JSON ``key`` (when not the field's name), the range of its numbers
    (items of a list too), the ``pattern`` its string matches (``what`` says what such a string is),
    or a further ``check`` (a problem in words, or None)."""
    return {k: v for k, v in dict(key=key, lo=lo, hi=hi, pattern=pattern, what=what, check=check).items()
            if v is not None}


def _iso_time(v: str) -> str | None:
    try:
        datetime.fromisoformat(v)
    except ValueError:
        return "is not an ISO 8601 time"
    return None


def _file_name(v: str) -> str | None:
    return None if v else "is not a file name"


# ---------------------------------------------------------------------------------------------
# The sections


@dataclass(frozen=True)
class Tool:
    name: Literal["nnsynth"]
    version: str


@dataclass(frozen=True)
class FileEntry:
    """A file the certificate rests on: its path relative to the certificate's folder, its sha256."""

    path: str = field(metadata=rule(check=_file_name))
    sha256: str = field(metadata=rule(pattern=r"[0-9a-f]{64}", what="a sha256 digest (64 hex digits)"))


@dataclass(frozen=True)
class System:
    """The synthesis grid and the product, as the model and the spec dictate them."""

    model: str
    states: tuple[str, ...]
    inputs: tuple[str, ...]
    cell_counts: tuple[int, ...] = field(metadata=rule(lo=1))
    state_steps: tuple[float, ...] = field(metadata=rule(lo=0))
    cells: int = field(metadata=rule(lo=1))
    input_counts: tuple[int, ...] = field(metadata=rule(lo=1))
    actions: int = field(metadata=rule(lo=1))
    horizon: int = field(metadata=rule(lo=0))
    live_states_per_layer: tuple[int, ...] = field(metadata=rule(lo=0))
    init_cells: int = field(metadata=rule(lo=0))


@dataclass(frozen=True)
class Threshold:
    probability: float = field(metadata=rule(lo=0, hi=1))
    everywhere: bool


@dataclass(frozen=True)
class RefinementLevel:
    """One grid the run tried: the model's refined ``refine`` times (``leaves`` of an adaptive run)."""

    refine: int = field(metadata=rule(lo=1))
    cells: int = field(metadata=rule(lo=1))
    v_lo: float
    seconds: float = field(metadata=rule(lo=0))
    leaves: int | None = field(metadata=rule(lo=1))


@dataclass(frozen=True)
class Refinement:
    tried: tuple[RefinementLevel, ...]
    stopped_by: str


@dataclass(frozen=True)
class GuidedSettings:
    """Every setting and seed of a guided run (docs/guide.md)."""

    local_actions: int = field(metadata=rule(lo=1))
    iterations: int = field(metadata=rule(lo=1))
    epochs: int = field(metadata=rule(lo=1))
    batch_size: int = field(metadata=rule(lo=1))
    learning_rate: float = field(metadata=rule(lo=0))
    seed: int = field(metadata=rule(lo=0, hi=MAX_SEED))  # the seeds a run takes (cli._seed, limits.MAX_SEED)
    hidden: tuple[int, ...] = field(metadata=rule(lo=1))
    lift_epochs: int = field(metadata=rule(lo=0))
    expert: str | None
    update: Literal["imitation", "rl"]
    rl_steps: int = field(metadata=rule(lo=1))
    rl_samples: int = field(metadata=rule(lo=1))


@dataclass(frozen=True)
class Synthesis:
    """How the controller was found; provenance except where verify checks it against the controller."""

    mode: str
    objective: Literal["centre", "robust"]
    refinement: Refinement
    actions_per_cell: int = field(metadata=rule(lo=1))
    settings: GuidedSettings | None  # null for an exhaustive run
    seconds: float | None = field(metadata=rule(lo=0))
    rounds: tuple[float, ...] = field(metadata=rule(lo=0, hi=1))  # V_avg per guided round (V_lo avg when robust)


@dataclass(frozen=True)
class GPHyperparameters:
    lengthscales: tuple[float, ...]
    signal_variance: float
    noise_variance: float
    jitter: float
    log_marginal_likelihood: float
    rkhs_norm: float


@dataclass(frozen=True)
class ModelError:
    """A model's fitted ``error gp`` (docs/gp.md)."""

    kind: Literal["gp"]
    file: str
    sha256: str = field(metadata=rule(pattern=r"[0-9a-f]{64}", what="a sha256 digest (64 hex digits)"))
    rows: int = field(metadata=rule(lo=1))
    inputs: tuple[str, ...]
    seed: int = field(metadata=rule(lo=0, hi=MAX_SEED))  # the seeds a run takes (cli._seed, limits.MAX_SEED)
    fit_seconds: float = field(metadata=rule(lo=0))
    dimensions: tuple[GPHyperparameters, ...]


@dataclass(frozen=True)
class MarginSection:
    """Theorem 1's margin ς = λ·H·𝒜·L_τ with every number it rests on (null where one overflowed
    or none is known)."""

    cell_diameter: float | None = field(metadata=rule(key="lambda"))
    horizon: int = field(metadata=rule(lo=0))
    measure: float | None
    lipschitz_f: float | None
    lipschitz_source: str
    lipschitz_declared: float | None
    lipschitz_derived: float | None
    lipschitz_unavailable: str | None
    sound: bool
    l_tau: float | None
    value: float | None
    vacuous: bool
    estimated: bool
    compared: Literal["V_avg", "V_min"]
    needed_lambda: float | None
    needed_cells: int | None = field(metadata=rule(lo=1))  # cells of a grid with the needed λ
    holds: bool  # the verdict: V >= p + ς, with a sound ς
    reason: str
    seconds: float = field(metadata=rule(lo=0))


@dataclass(frozen=True)
class IntervalSection:
    """The sound bound V_lo on the synthesis grid (the model's refined ``refine`` times)."""

    refine: int = field(metadata=rule(lo=1))
    v_lo_avg: float
    v_lo_min: float
    plain_avg: float
    compared: Literal["V_lo avg", "V_lo min"]
    relative_to: str
    holds: bool  # the verdict: V_lo avg (min) >= p
    reason: str
    seconds: float = field(metadata=rule(lo=0))
    device: str = "cpu"  # where V_lo was computed: verify compares another device's to 1e-9, cpu's bit for bit


@dataclass(frozen=True)
class MonteCarloSection:
    """The continuous closed loop simulated; with ``samples`` 0 a section that says no run was made."""

    samples: int = field(metadata=rule(lo=0))
    successes: int | None = field(metadata=rule(lo=0))
    seed: int = field(metadata=rule(lo=0, hi=MAX_SEED))  # the seeds a run takes (cli._seed, limits.MAX_SEED)
    confidence: float = field(metadata=rule(lo=0, hi=1))
    ci_low: float | None = field(metadata=rule(lo=0, hi=1))
    ci_high: float | None = field(metadata=rule(lo=0, hi=1))
    v_lo_sample_mean: float | None
    consistent: bool | None
    supports_threshold: bool | None
    seconds: float = field(metadata=rule(lo=0))


@dataclass(frozen=True)
class CostProbe:
    """One synthesis of the constrained sweep: its weight w and what its controller reached."""

    weight: float = field(metadata=rule(lo=0))
    v_avg: float = field(metadata=rule(lo=0, hi=1))
    j_avg: float
    meets: bool


@dataclass(frozen=True)
class CostSection:
    """The controller's expected cost J (docs/objectives.md, "Cost"): the abstraction's J_avg, the
    sound enclosure's means [J_lo avg, J_hi avg], and the Monte Carlo mean with its interval; how the
    synthesis weighed it (the method, the tolerance on V, the sweep's weight and probes)."""

    expression: str
    method: Literal["lexicographic", "constrained", "off"]
    tolerance: float | None = field(metadata=rule(lo=0, hi=1))
    weight: float | None = field(metadata=rule(lo=0))
    probes: tuple[CostProbe, ...]
    j_avg: float
    j_lo_avg: float
    j_hi_avg: float
    mc_mean: float | None
    mc_ci_low: float | None
    mc_ci_high: float | None
    mc_j_lo_sample_mean: float | None
    mc_j_hi_sample_mean: float | None
    consistent: bool | None  # the Monte Carlo mean within the enclosure's (None: no run)
    seconds: float = field(metadata=rule(lo=0))


@dataclass(frozen=True)
class Document:
    """certificate.json, schema version 5 (docs/certificate.md)."""

    schema: Literal["nnsynth-certificate"]
    schema_version: Literal[6]
    tool: Tool
    created: str = field(metadata=rule(check=_iso_time))
    files: dict[str, FileEntry] = field(metadata=rule(check=lambda v: next(
        (f"has {k!r}, not a file the certificate can name ({', '.join(FILE_NAMES)})" for k in v
         if k not in FILE_NAMES), None)))
    system: System
    threshold: Threshold
    synthesis: Synthesis
    model_error: ModelError | None
    v_avg: float = field(metadata=rule(lo=0, hi=1))
    v_min: float = field(metadata=rule(lo=0, hi=1))
    v_max: float = field(metadata=rule(lo=0, hi=1))
    margin: MarginSection
    interval: IntervalSection
    monte_carlo: MonteCarloSection
    expected_cost: CostSection | None  # null for a model without a cost
    certified: bool
    verdict: Literal["certified", "not certified"]
    reason: str

    @property
    def measured(self) -> float:
        """V as the threshold reads it: V_min for ``everywhere``, else V_avg."""
        return self.v_min if self.threshold.everywhere else self.v_avg


# ---------------------------------------------------------------------------------------------
# The codec


@dataclass(frozen=True)
class DocumentError(ValueError):
    """A JSON value that is not the section it should be: (key path, problem) for each problem."""

    problems: tuple[tuple[str, str], ...]

    def __str__(self) -> str:
        key, what = self.problems[0]
        more = f" (and {len(self.problems) - 1} more)" if len(self.problems) > 1 else ""
        return f"{key} {what}{more}"


def to_json(obj: Any) -> Any:
    """A section (or a value of one) as the JSON value the file holds: objects, lists, numbers."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {_key(f): to_json(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, (tuple, list)):
        return [to_json(x) for x in obj]
    if isinstance(obj, Mapping):
        return {str(k): to_json(v) for k, v in obj.items()}
    if isinstance(obj, float) and not math.isfinite(obj):
        raise ValueError(f"to_json: {obj!r} is not a number a certificate may hold")
    if isinstance(obj, np.generic):
        return obj.item()
    return obj


T = typing.TypeVar("T")


def from_json(data: Any, cls: type[T] = Document) -> T:  # type: ignore[assignment]
    """The section ``cls`` (the whole document by default) from its JSON value; a
    :class:`DocumentError` naming every key that is missing, unknown, or of the wrong type or range."""
    problems: list[tuple[str, str]] = []
    out = _decode(cls, data, "", {}, problems)
    if problems:
        raise DocumentError(tuple(problems))
    return typing.cast(T, out)


def _key(f: "dataclasses.Field[Any]") -> str:
    return str(f.metadata.get("key", f.name))


_BAD = object()  # a value that did not decode (its problem is recorded)
_HINTS: dict[type, dict[str, Any]] = {}


def _hints(cls: type) -> dict[str, Any]:
    if cls not in _HINTS:
        _HINTS[cls] = typing.get_type_hints(cls)
    return _HINTS[cls]


def _join(path: str, key: str) -> str:
    return f"{path}.{key}" if path else key


def _decode(tp: Any, v: Any, path: str, meta: Mapping[str, Any], problems: list[tuple[str, str]]) -> Any:
    """``v`` as the type ``tp`` (problems recorded under ``path``); _BAD when it is not one. Long:
    one case per kind of annotation the sections use."""
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin in (Union, types.UnionType):
        inner = [a for a in args if a is not type(None)]
        if v is None and len(inner) < len(args):
            return None
        local: list[tuple[str, str]] = []
        out = _decode(inner[0], v, path, meta, local)
        problems.extend((k, what + " or null" if k == path and what.startswith("is not") else what)
                        for k, what in local)
        return out
    if origin is Literal:
        if any(type(v) is type(a) and v == a for a in args):
            return v
        problems.append((path, "is not " + " or ".join(f'"{a}"' if isinstance(a, str) else repr(a) for a in args)))
        return _BAD
    if origin is tuple:
        if not isinstance(v, list):
            problems.append((path, "is not a list"))
            return _BAD
        items = [_decode(args[0], x, f"{path}[{i}]", meta, problems) for i, x in enumerate(v)]
        return _BAD if any(x is _BAD for x in items) else tuple(items)
    if origin is dict:
        if not isinstance(v, dict):
            problems.append((path, "is not an object"))
            return _BAD
        entries = {k: _decode(args[1], x, _join(path, k), {}, problems) for k, x in v.items()}
        return _BAD if any(x is _BAD for x in entries.values()) else _checked(entries, path, meta, problems)
    if dataclasses.is_dataclass(tp):
        return _decode_section(tp, v, path, problems)
    return _checked(_decode_scalar(tp, v, path, meta, problems), path, meta, problems)


def _decode_section(cls: Any, v: Any, path: str, problems: list[tuple[str, str]]) -> Any:
    if not isinstance(v, dict):
        problems.append((path or "the certificate", "is not an object"))
        return _BAD
    hints = _hints(cls)
    fields = {_key(f): f for f in dataclasses.fields(cls)}
    for k in v:
        if k not in fields:
            problems.append((_join(path, k), "is not a key of the certificate schema"))
    values: dict[str, Any] = {}
    for k, f in fields.items():
        if k not in v:
            problems.append((_join(path, k), "is missing"))
            continue
        values[f.name] = _decode(hints[f.name], v[k], _join(path, k), f.metadata, problems)
    if len(values) < len(fields) or any(x is _BAD for x in values.values()) or len(v) > len(fields):
        return _BAD
    return cls(**values)


def _decode_scalar(tp: Any, v: Any, path: str, meta: Mapping[str, Any], problems: list[tuple[str, str]]) -> Any:
    if tp is bool:
        if isinstance(v, bool):
            return v
        problems.append((path, "is not true or false"))
        return _BAD
    if tp is str:
        if not isinstance(v, str):
            problems.append((path, "is not a string"))
            return _BAD
        if "pattern" in meta and not re.fullmatch(meta["pattern"], v):
            problems.append((path, f"is not {meta.get('what', 'of the form ' + meta['pattern'])}"))
            return _BAD
        return v
    if tp in (int, float) and (isinstance(v, Oversized) or isinstance(v, int) and not INT64[0] <= v <= INT64[1]):
        problems.append((path, f"is {v!r}, beyond the 64-bit integers a certificate holds"))
        return _BAD
    if tp is int:
        if not isinstance(v, int) or isinstance(v, bool):
            problems.append((path, "is not a whole number"))
            return _BAD
        if "lo" in meta and v < meta["lo"] or "hi" in meta and v > meta["hi"]:
            problems.append((path, f"is {v}, below {meta['lo']}" if v < meta.get("lo", v) else
                                   f"is {v}, above {meta['hi']}"))
            return _BAD
        return v
    if tp is float:
        if not isinstance(v, (int, float)) or isinstance(v, bool) or not math.isfinite(v):
            problems.append((path, "is not a finite number"))
            return _BAD
        lo, hi = meta.get("lo"), meta.get("hi")
        if (lo is not None and v < lo) or (hi is not None and v > hi):
            problems.append((path, f"is {v!r}, outside [{lo}, {hi}]"))
            return _BAD
        return float(v)
    raise TypeError(f"the certificate schema has no codec for {tp!r}")  # a section defined wrongly


class Oversized:
    """A JSON integer of more digits than any 64-bit integer has (:func:`json_int`): kept unconverted,
    so that the codec refuses it at its key (Python's int() refuses more than 4300 digits, deep inside
    the JSON parser, and would take quadratic time below that)."""

    def __init__(self, digits: int) -> None:
        self.digits = digits

    def __repr__(self) -> str:
        return f"a whole number of {self.digits:,} digits"


def json_int(text: str) -> int | Oversized:
    """json.loads' ``parse_int``: an integer, or :class:`Oversized` past 19 digits (2^63 has 19)."""
    digits = len(text) - text.startswith("-")
    return Oversized(digits) if digits > 19 else int(text)


def _checked(v: Any, path: str, meta: Mapping[str, Any], problems: list[tuple[str, str]]) -> Any:
    if v is _BAD or "check" not in meta:
        return v
    problem = meta["check"](v)
    if problem is not None:
        problems.append((path, problem))
        return _BAD
    return v


def json_schema(tp: Any, meta: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """The JSON Schema of a section (or a field's type), from the same annotations and rules the
    codec reads: what ``from_json`` accepts, for tools that validate without nnsynth."""
    meta = meta or {}
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin in (Union, types.UnionType):
        inner = [a for a in args if a is not type(None)]
        return {"anyOf": [json_schema(inner[0], meta), {"type": "null"}]}
    if origin is Literal:
        return {"enum": list(args)}
    if origin is tuple:
        return {"type": "array", "items": json_schema(args[0], meta)}
    if origin is dict:
        return {"type": "object", "additionalProperties": json_schema(args[1])}
    if dataclasses.is_dataclass(tp) and isinstance(tp, type):
        hints = _hints(tp)
        props = {_key(f): json_schema(hints[f.name], f.metadata) for f in dataclasses.fields(tp)}
        return {"type": "object", "properties": props, "required": sorted(props), "additionalProperties": False}
    out: dict[str, Any] = {bool: {"type": "boolean"}, int: {"type": "integer"}, float: {"type": "number"},
                           str: {"type": "string"}}[tp].copy()
    if tp in (int, float):
        out.update({k: meta[m] for k, m in (("minimum", "lo"), ("maximum", "hi")) if m in meta})
    if tp is int:  # a 64-bit integer, as the codec reads it
        out = {"minimum": INT64[0], "maximum": INT64[1], **out}
    if tp is str and "pattern" in meta:
        out["pattern"] = f"^(?:{meta['pattern']})$"
    return out


# ---------------------------------------------------------------------------------------------
# controller.npz


@dataclass(frozen=True)
class ControllerArrays:
    """The arrays of controller.npz (docs/certificate.md, "Files"): Ψ padded with -1 per layer's live
    states, the live states, V and V_lo per cell, the init cells, a guided run's windows."""

    controller: np.ndarray  # (H, S, N) int
    layers: np.ndarray  # (H + 1, S) int
    v_init: np.ndarray  # (N,) float64
    v_lo: np.ndarray  # (N,) float64
    init_mask: np.ndarray  # (N,) bool
    candidates: np.ndarray | None = None  # (H, N, I) int

    NAMES = ("controller", "layers", "v_init", "v_lo", "init_mask", "candidates")

    @staticmethod
    def expected(horizon: int, cells: int, widest: int | None = None) -> dict[str, tuple[tuple[int | None, ...], str]]:
        """Each array's shape (None: any size) and numpy kinds on a grid of ``cells`` cells."""
        H, N, S = horizon, cells, widest
        return {"controller": ((H, S, N), "iu"), "layers": ((H + 1, S), "iu"), "v_init": ((N,), "f"),
                "v_lo": ((N,), "f"), "init_mask": ((N,), "b"), "candidates": ((H, N, None), "iu")}

    def as_dict(self) -> dict[str, np.ndarray]:
        out = {k: getattr(self, k) for k in self.NAMES}
        return {k: v for k, v in out.items() if v is not None}

    def unpacked(self) -> tuple[tuple[np.ndarray, ...], tuple[tuple[int, ...], ...]]:
        """(Ψ per time step as (live states, N) arrays, the live states per layer)."""
        return unpack_controller(self.controller, self.layers)


def pack_controller(controller: typing.Sequence[np.ndarray], layers: typing.Sequence[typing.Sequence[int]],
                    cells: int) -> tuple[np.ndarray, np.ndarray]:
    """(H, S, N) action indices padded with -1, and (H + 1, S) live automaton states padded with -1, on
    a grid of ``cells`` cells (H = 0, a spec decided at x_0, has no time step to take the size from)."""
    H, N = len(controller), cells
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
