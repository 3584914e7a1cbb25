"""The shipped benchmarks, shared by the benchmark scripts: their model and spec files, loaded."""

from __future__ import annotations

import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from nnsynth_spec import load_model, load_spec  # noqa: E402

BENCHMARKS = {
    "robot2d": ("models/robot2d/robot2d.nnm", "models/robot2d/reach-avoid.ltl"),
    "room5d": ("models/room5d/room5d.nnm", "models/room5d/safety.ltl"),
    "traffic5d": ("models/traffic5d/traffic5d.nnm", "models/traffic5d/safety.ltl"),
    "thruster3d": ("models/thruster3d/thruster3d.nnm", "models/thruster3d/reach-avoid.ltl"),
    "double-integrator": ("models/double-integrator/double-integrator.nnm", "models/double-integrator/reach-avoid.ltl"),
    "unicycle": ("models/unicycle/unicycle.nnm", "models/unicycle/reach-avoid.ltl"),
}


def load(name: str):
    """(model, spec) of a shipped benchmark."""
    m, s = BENCHMARKS[name]
    model = load_model(ROOT / m)
    return model, load_spec(ROOT / s, model)
