"""Exported models checked by Storm (stormpy) against our DP, measured on this machine: the model
sizes, our DP's time, the export's, Storm's build and check times, and the largest difference per
initial cell. The tiny 1-d model of the tests and the robot coarsened to 20 x 20 cells and 3 x 3
inputs (the full robot's MDP has 1.4 x 10^9 transitions).

    python benchmarks/storm.py
"""

from __future__ import annotations

import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from nnsynth_spec import model_from_text, spec_from_text  # noqa: E402
from nnsynth_spec.engine import Problem, evaluate_policy, synthesize  # noqa: E402
from nnsynth_spec.export import build, write  # noqa: E402

LINE = ("model line\nstate x in [0, 4] step 1\ninput u in [-1, 1] step 0.5\n"
        "dynamics { x' = 0.8 * x + u + 0.3 }\nnoise gaussian std 0.6\ncutoff probability 1e-3\n")
LINE_SPEC = "region a = x in [3, 4]\nregion b = x in [0, 1]\nrequire !b U[0,3] a\nprobability >= 0.5\n"


def cases():
    m = model_from_text(LINE)
    yield "line (4 cells x 5 inputs)", m, spec_from_text(LINE_SPEC, m)
    text = (ROOT / "models/robot2d/robot2d.nnm").read_text().replace("step 0.5", "step 1").replace("step 0.1", "step 1")
    m = model_from_text(text.split("guide {")[0])
    yield "robot coarsened (400 cells x 9 inputs)", m, spec_from_text(
        (ROOT / "models/robot2d/reach-avoid.ltl").read_text(), m)


def _stormpy():
    """stormpy, the optional extra nnsynth[storm], imported where it is used."""
    try:
        import stormpy
    except ImportError:
        sys.exit("benchmarks/storm.py needs stormpy, the optional extra: pip install 'nnsynth[storm]'")
    return stormpy


def main() -> None:
    stormpy = _stormpy()
    print(f"# Storm {stormpy.__version__} against nnsynth on {platform.node()} ({platform.machine()})\n")
    print("| model | what | states | choices | transitions | our DP s | export s | format | Storm build s | "
          "Storm check s | max difference |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    with tempfile.TemporaryDirectory() as tmp:
        for name, model, spec in cases():
            problem = Problem(model, spec)
            t0 = time.perf_counter()
            ours = synthesize(model, spec, problem=problem)
            dp_mdp = time.perf_counter() - t0
            t0 = time.perf_counter()
            _, v_chain = evaluate_policy(problem, ours.controller)
            dp_chain = time.perf_counter() - t0
            for what, kwargs, dp_s, ref in (("MDP, every input", {}, dp_mdp, ours.v_init),
                                            ("the optimal controller's DTMC", {"controller": ours.controller},
                                             dp_chain, v_chain)):
                t0 = time.perf_counter()
                ex = build(model, spec, **kwargs)
                export_s = time.perf_counter() - t0
                for fmt in ("drn", "prism"):
                    t0 = time.perf_counter()
                    paths = write(ex, Path(tmp) / ("m.drn" if fmt == "drn" else "m"), fmt)
                    write_s = time.perf_counter() - t0
                    t0 = time.perf_counter()
                    built = (stormpy.build_model_from_drn(str(paths[0])) if fmt == "drn"
                             else stormpy.build_model_from_explicit(str(paths[0]), str(paths[1])))
                    build_s = time.perf_counter() - t0
                    t0 = time.perf_counter()
                    res = stormpy.model_checking(built, stormpy.parse_properties(ex.property)[0],
                                                 only_initial_states=False)
                    check_s = time.perf_counter() - t0
                    values = np.array(res.get_value_vector())
                    cells = np.flatnonzero(ex.cell_state >= 0)
                    diff = float(np.abs(values[ex.cell_state[cells]] - ref[cells]).max())
                    print(f"| {name} | {what} | {ex.n_states} | {ex.n_choices} | {ex.n_transitions} | {dp_s:.3f} | "
                          f"{export_s + write_s:.2f} | {fmt} | {build_s:.2f} | {check_s:.3f} | {diff:.1e} |",
                          flush=True)


if __name__ == "__main__":
    main()
