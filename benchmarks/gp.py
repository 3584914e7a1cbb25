"""The learned model error on models/robot2d-gp/, measured on this machine: the GP fit, the
synthesis with the learned model against the known-model run (the ground truth written out as
robot2d-truth.nnm), and the certificates.

    python benchmarks/gp.py
"""

from __future__ import annotations

import platform
import sys
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from nnsynth_spec import load_model, load_spec  # noqa: E402
from nnsynth_spec.abstraction import refined  # noqa: E402
from nnsynth_spec.certificate import certify  # noqa: E402
from nnsynth_spec.document import to_json  # noqa: E402
from nnsynth_spec.gp import fitted  # noqa: E402
from nnsynth_spec.synthesis import Outcome, synthesize  # noqa: E402

GP_DIR = ROOT / "models" / "robot2d-gp"


def main() -> None:
    print(f"# GP model error on {platform.node()}: {platform.machine()}, {torch.get_num_threads()} torch threads, "
          f"torch {torch.__version__}\n")
    truth = load_model(GP_DIR / "robot2d-truth.nnm")
    t0 = time.perf_counter()
    learned = fitted(load_model(GP_DIR / "robot2d-gp.nnm"))  # the run's fit stage: once, attached to the model
    gp = learned.error_fit
    print(f"GP fit: {gp.rows} rows, {len(gp.dims)} dimensions, {time.perf_counter() - t0:.2f} s "
          f"(restarts per dimension: 4); length scales " +
          "; ".join(f"g_{n}: " + ", ".join(f"{v:.3g}" for v in d.lengthscales)
                    for n, d in zip(learned.state_names, gp.dims)))
    print()
    print("| model | mode | V_avg | synthesis s | V_lo avg (refine 2) | certificate s | Monte Carlo 99% |")
    print("|---|---|---|---|---|---|---|")
    for label, model in (("ground truth (known f + g)", truth), ("learned (f + GP)", learned)):
        spec = load_spec(GP_DIR / "reach-avoid.ltl", model)
        for mode in ("exhaustive", "guided"):
            fine_model, fine_spec = refined(model, spec, 2)  # synthesised and certified on the grid refined 2x
            t0 = time.perf_counter()
            r = synthesize(fine_model, fine_spec, mode)
            synth = time.perf_counter() - t0
            t0 = time.perf_counter()
            c = to_json(certify(Outcome(fine_model, fine_spec, r, refine=2), samples=10_000).document)
            cert = time.perf_counter() - t0
            mc = c["monte_carlo"]
            print(f"| {label} | {mode} | {c['v_avg']:.5f} | {synth:.2f} | "
                  f"{c['interval']['v_lo_avg']:.4f} | {cert:.2f} | "
                  f"[{mc['ci_low']:.4f}, {mc['ci_high']:.4f}] |", flush=True)
    print("\n(The learned model's V and V_lo are relative to the GP posterior model; its Monte Carlo simulates "
          "that model. Synthesis times include the GP's predictions for every pair searched.)")


if __name__ == "__main__":
    main()
