"""Observations of the robot's unknown drift for models/robot2d-gp/ (deterministic, seeded).

Ground truth (models/robot2d-gp/robot2d-truth.nnm): the robot of models/robot2d/ pushed by a drift
that depends on the position,

    g1(x) = 0.3 sin(x2 / 3),    g2(x) = -0.3 cos(x1 / 4),

which the learned model (robot2d-gp.nnm) does not know: it declares the robot's own dynamics and
learns g from 300 observations (x, u, x' - f(x, u)) at uniform random states and inputs, measured
with a noise of standard deviation 0.02.

    python benchmarks/make_gp_data.py        # writes models/robot2d-gp/robot2d_error.csv
"""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
ROWS, SEED, MEASUREMENT_STD = 300, 2026, 0.02


def drift(x: np.ndarray) -> np.ndarray:
    return np.stack([0.3 * np.sin(x[:, 1] / 3), -0.3 * np.cos(x[:, 0] / 4)], axis=1)


def main() -> None:
    rng = np.random.default_rng(SEED)
    x = rng.uniform(-10, 10, size=(ROWS, 2))
    u = rng.uniform(-1, 1, size=(ROWS, 2))
    g = drift(x) + MEASUREMENT_STD * rng.standard_normal((ROWS, 2))
    out = ROOT / "models" / "robot2d-gp" / "robot2d_error.csv"
    with out.open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["x1", "x2", "u1", "u2", "g_x1", "g_x2"])
        for row in np.concatenate([x, u, g], axis=1):
            w.writerow([f"{v:.6f}" for v in row])
    print(f"wrote {out} ({ROWS} rows)")


if __name__ == "__main__":
    main()
