"""The paper's Tables I, IV and V, measured on this machine.

- Table I: the three benchmarks, guided (end to end: imitation, the loop's rounds, synthesis) against
  exhaustive, in the same run: V_avg, time, speed-up.
- Table IV: robot and room with I x I = 4, 16, 49, 100 local actions, each from the same network
  (trained on the expert data, one Project-by-Synth round, no lifting) so that only I changes: the
  windows are nested, so V_avg cannot decrease with I.
- Table V: the robot with one round of 250 expert epochs against five rounds of 50 epochs with
  lifting (the same 250 expert epochs in all).

    python benchmarks/guided.py            # all tables (traffic exhaustive takes minutes)
    python benchmarks/guided.py --quick    # Table I without traffic
"""

from __future__ import annotations

import platform
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from shipped import BENCHMARKS, load  # noqa: E402

# shipped puts this checkout's package first on sys.path, before nnsynth_spec loads
# isort: split
from nnsynth_spec.engine import Problem, synthesize  # noqa: E402
from nnsynth_spec.guide import DEFAULTS, PolicyNet, guided_synthesis, imitate, load_expert, project  # noqa: E402


def agreement(g) -> str:
    return ", ".join(f"{100 * r.lift_agreement:.1f}%" for r in g.rounds if r.lift_agreement is not None) or "-"


def table_one(names):
    print("Table I: guided (end to end) against exhaustive, same machine, same run")
    print("| benchmark | cells x inputs | I | guided V_avg | guided s | exhaustive V_avg | exhaustive s | "
          "speed-up | rounds | best round | lift agreement |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for name in names:
        model, spec = load(name)
        t0 = time.perf_counter()
        g = guided_synthesis(model, spec)
        guided_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        ex = synthesize(model, spec, "exhaustive", problem=Problem(model, spec))
        ex_s = time.perf_counter() - t0
        print(f"| {name} | {model.n_cells} x {model.n_inputs} | {g.settings['local_actions']} | {g.v_avg:.4f} | "
              f"{guided_s:.2f} | {ex.v_avg:.4f} | {ex_s:.2f} | {ex_s / guided_s:.1f}x | {len(g.rounds)} | "
              f"{g.best_round} | {agreement(g)} |", flush=True)
    print("(guided s: imitation + every round's lift, update and synthesis + the problem build; "
          "exhaustive s: the problem build + the DP)\n")


def table_four():
    print("Table IV: local actions I x I, one projection of the same imitation-trained network")
    print("| benchmark | I x I = 4 | 16 | 49 | 100 |")
    print("|---|---|---|---|---|")
    for name in ("robot2d", "room5d"):
        model, spec = load(name)
        problem = Problem(model, spec)
        g = model.guide_settings
        torch.manual_seed(0)
        net = PolicyNet(model, spec.horizon, 1, g.get("hidden", DEFAULTS["hidden"]))
        data = load_expert(g["expert"], model)
        imitate(net, model, data, epochs=g.get("epochs", DEFAULTS["epochs"]), batch_size=DEFAULTS["batch_size"],
                learning_rate=DEFAULTS["learning_rate"], seed=0)
        cells = []
        for I in (2, 4, 7, 10):
            t0 = time.perf_counter()
            cand, proposal = project(net, problem, I)
            r = synthesize(model, spec, "local", candidates=cand, preferred=proposal, problem=problem)
            cells.append(f"{r.v_avg:.4f} ({time.perf_counter() - t0:.2f} s)")
        print(f"| {name} | " + " | ".join(cells) + " |", flush=True)
    print()


def table_five():
    print("Table V: robot, one round of 250 epochs against five rounds of 50 epochs with lifting")
    model, spec = load("robot2d")
    one = guided_synthesis(model, spec, iterations=1, epochs=250)
    five = guided_synthesis(model, spec, iterations=5, epochs=50)
    print("| setting | V_avg per round | best V_avg | lift agreement per round | seconds |")
    print("|---|---|---|---|---|")
    for label, g in (("1 round x 250 epochs", one), ("5 rounds x 50 epochs, lifting", five)):
        hist = ", ".join(f"{r.v_avg:.4f}" for r in g.rounds)
        agree = agreement(g)
        print(f"| {label} | {hist} | {g.v_avg:.4f} | {agree} | {g.seconds:.2f} |")
    print()


if __name__ == "__main__":
    print(f"# guided benchmarks on {platform.node()}: {platform.machine()}, {torch.get_num_threads()} torch threads, "
          f"torch {torch.__version__}, CPU; the DP in float64, the network in float32\n")
    quick = "--quick" in sys.argv
    table_one(["robot2d", "room5d"] if quick else list(BENCHMARKS))
    table_four()
    table_five()
