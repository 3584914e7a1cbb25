"""The JSON contract of ``--json`` (docs/cli.md, "JSON"): what the run, ``verify`` and a failure print,
each one object with ``schema`` and ``schema_version``, described by a JSON Schema that ships in the
package (``nnsynth_spec/cli.schema.json``).

The schema is built here — the certificate's sections from their dataclasses
(:func:`nnsynth_spec.document.json_schema`), so that they are defined once — and written to the file
by ``python -m nnsynth_spec.contract``; a test keeps the file equal to what this module builds, and
the test suite validates every JSON document the CLI prints against the file (``NNSYNTH_CHECK_JSON``).
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any, TextIO

from .diagnostics import Diagnostic, InternalError, ResourceError, UsageError, exit_code
from .document import CostSection, IntervalSection, MarginSection, MonteCarloSection, Refinement, json_schema

RUN_SCHEMA, VERIFY_SCHEMA, DIAGNOSTIC_SCHEMA = "nnsynth-run", "nnsynth-verify", "nnsynth-diagnostic"
JSON_SCHEMA_VERSION = 1
SCHEMA_FILE = Path(__file__).resolve().parent / "cli.schema.json"

_NUM = {"type": "number"}
_INT = {"type": "integer"}
_BOOL = {"type": "boolean"}
_STR = {"type": "string"}


def _null(s: dict[str, Any]) -> dict[str, Any]:
    return {"anyOf": [s, {"type": "null"}]}


def _head(name: str) -> dict[str, Any]:
    return {"schema": {"const": name}, "schema_version": {"const": JSON_SCHEMA_VERSION}}


def _obj(properties: dict[str, Any], required: list[str] | None = None) -> dict[str, Any]:
    return {"type": "object", "properties": properties, "required": sorted(required or properties),
            "additionalProperties": False}


_PHASES = _obj({"imitation": _NUM, "lift": _NUM, "projection": _NUM, "synthesis": _NUM})


def _run() -> dict[str, Any]:
    """The run's summary: the engine's result, the guided loop's history (guided runs only), the
    certificate's sections and verdict, the paths written, the phases' seconds."""
    common = {
        **_head(RUN_SCHEMA), "model": _STR, "spec": _STR, "mode": {"enum": ["guided", "exhaustive", "local"]},
        "objective": {"enum": ["centre", "robust"]}, "cells": _INT, "actions": _INT, "actions_per_cell": _INT,
        "horizon": _INT, "init_cells": _INT, "live_states_per_layer": {"type": "array", "items": _INT},
        "v_avg": _NUM, "v_min": _NUM, "v_max": _NUM, "max_dropped_mass": _NUM, "max_outside_mass": _NUM,
        "seconds": _NUM, "timings": {"type": "object", "additionalProperties": _NUM},
        "memory_estimate_bytes": _INT, "device": _STR, "kernel_path": {"enum": ["gather", "contraction"]},
        "refinement": json_schema(Refinement), "refine": _INT,
        "threshold": _NUM, "everywhere": _BOOL, "meets_threshold": _BOOL,
        "verdict": {"enum": ["certified", "not certified"]}, "certified": _BOOL, "reason": _STR,
        "certificate": _STR, "controller": _STR, "report": _null(_STR), "junit": _null(_STR),
        "v_lo_avg": _NUM, "v_lo_min": _NUM, "interval": json_schema(IntervalSection),
        "margin": json_schema(MarginSection), "monte_carlo": json_schema(MonteCarloSection),
        "phase_seconds": {"type": "object", "propertyNames": {"pattern": "^[a-z][a-z0-9_]*$"},
                          "additionalProperties": _NUM},
        "alarms": {"type": "array", "items": _obj({"kind": {"enum": ["unsound", "overclaims"]}, "message": _STR})},
        "total_seconds": _NUM,
        "expected_cost": _null(json_schema(CostSection)), "j_avg": _null(_NUM), "cost_tolerance": _NUM,
        "cost_weight": _NUM, "cost_sweep": _obj({"weight": _NUM, "p": _NUM, "met": _BOOL, "probes": {
            "type": "array", "items": _obj({"weight": _NUM, "v_avg": _NUM, "j_avg": _NUM, "meets": _BOOL,
                                            "seconds": _NUM})}}),
        "mode_choice": _obj({"requested": {"const": "auto"}, "chosen": {"enum": ["exhaustive", "guided"]},
                             "reason": _STR, "exhaustive_seconds": _null(_NUM), "guided_seconds": _null(_NUM)}),
    }
    guided = {
        "synthesis_seconds": _NUM, "training_seconds": _NUM,
        "rounds": {"type": "array", "items": _obj({"round": _INT, "v_avg": _NUM, "seconds": _NUM,
                                                   "training_seconds": _NUM, "lift_agreement": _null(_NUM),
                                                   "lift_coverage": _null(_NUM), "phases": _PHASES})},
        "guided_phases": _obj({**_PHASES["properties"], "other": _NUM}),
        "best_round": _INT, "stopped_by": _STR, "bootstrap": _null(_STR), "lift_target": _NUM,
        "lift_target_met": _BOOL,
        "settings": _obj({"local_actions": _INT, "iterations": _INT, "epochs": _INT, "batch_size": _INT,
                          "learning_rate": _NUM, "seed": _INT, "hidden": {"type": "array", "items": _INT},
                          "lift_epochs": _INT, "expert": _null(_STR), "update": {"enum": ["imitation", "rl"]},
                          "rl_steps": _INT, "rl_samples": _INT}),
    }
    optional = ("mode_choice", "j_avg", "cost_tolerance", "cost_weight", "cost_sweep")  # a run's choice, a cost's rule
    return _obj({**common, **guided}, required=[k for k in common if k not in optional])


def _verify() -> dict[str, Any]:
    return _obj({**_head(VERIFY_SCHEMA), "certificate": _STR, "ok": _BOOL, "certified": _null(_BOOL),
                 "checks": {"type": "array", "items": _obj({"name": _STR, "ok": _BOOL, "detail": _STR})}})


def _diagnostic() -> dict[str, Any]:
    one = {"code": _null({"type": "string", "pattern": "^[EW][0-9]{3}$"}), "message": _STR, "file": _null(_STR),
           "line": _null(_INT), "column": _null(_INT), "hint": _null(_STR)}
    limit = {"needed": _null(_NUM), "limit": _null(_NUM), "unit": _null(_STR), "knob": _null(_STR)}
    return _obj({**_head(DIAGNOSTIC_SCHEMA), "exit_code": {"enum": [1, 2, 3, 130]},
                 "kind": {"enum": ["input", "usage", "limit", "internal", "interrupted"]}, **one,
                 "also": {"type": "array", "items": _obj(one)}, **limit},
                required=["schema", "schema_version", "exit_code", "kind", *one, "also"])


def schema() -> dict[str, Any]:
    """The JSON Schema (draft 2020-12) of everything --json prints."""
    return {"$schema": "https://json-schema.org/draft/2020-12/schema", "title": "nnsynth-check --json",
            "description": "One object per invocation: the run's summary, verify's checks, or a failure.",
            "oneOf": [{"$ref": "#/$defs/run"}, {"$ref": "#/$defs/verify"}, {"$ref": "#/$defs/diagnostic"}],
            "$defs": {"run": _run(), "verify": _verify(), "diagnostic": _diagnostic()}}


def write_json(document: dict[str, Any], out: TextIO) -> None:
    """Print one JSON document. With NNSYNTH_CHECK_JSON set (the test suite sets it) it is first
    validated against the shipped schema (jsonschema, a test dependency)."""
    if os.environ.get("NNSYNTH_CHECK_JSON"):
        import jsonschema

        jsonschema.validate(document, json.loads(SCHEMA_FILE.read_text(encoding="utf-8")))
    out.write(json.dumps(document, indent=2, allow_nan=False) + "\n")


def diagnostic_json(exc: BaseException) -> dict:
    """A failure as --json prints it on standard output: its kind, exit code, code, message, position
    and hint (a limit also with its estimate and the knob that changes it)."""
    code = exit_code(exc)
    base = {"schema": DIAGNOSTIC_SCHEMA, "schema_version": JSON_SCHEMA_VERSION, "exit_code": code}
    if isinstance(exc, Diagnostic):
        kind = "usage" if isinstance(exc, UsageError) else "limit" if isinstance(exc, ResourceError) else "input"

        def one(d: Diagnostic) -> dict:
            return {"code": d.code, "message": d.message, "file": d.path, "line": d.line, "column": d.column,
                    "hint": d.hint}

        out = {**base, "kind": kind, **one(exc), "also": [one(d) for d in exc.also]}
        if isinstance(exc, ResourceError):
            out.update(needed=exc.needed, limit=exc.limit, unit=exc.unit, knob=exc.knob)
        return out
    if isinstance(exc, KeyboardInterrupt):
        from .entry import MESSAGE

        return {**base, "kind": "interrupted", "code": None, "message": MESSAGE, "file": None, "line": None,
                "column": None, "hint": None, "also": []}
    internal = InternalError(exc)
    return {**base, "kind": "internal", "code": None, "message": f"internal error: {internal}", "file": None,
            "line": None, "column": None, "hint": "this is a bug in nnsynth; run again with --debug for the "
                                                   "traceback and report it", "also": []}


def schema_text() -> str:
    return json.dumps(schema(), indent=2) + "\n"


if __name__ == "__main__":  # python -m nnsynth_spec.contract: write the shipped schema file
    SCHEMA_FILE.write_text(schema_text(), encoding="utf-8")
