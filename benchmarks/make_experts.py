"""Expert trajectories for the three benchmarks, from simple heuristic controllers.

Deterministic: fixed initial states or a seeded generator, and seeded noise. Writes
``models/<system>/expert.csv`` with the columns ``traj,t,<states>,<inputs>`` (the guide block's
``expert`` file). Counts: the paper's 121 trajectories for the robot and 935 for the room; 500 for
the traffic network (the paper gives none); 200 for the thruster (ours).

- robot2d: head for the goal centre (6, 6) at the largest step the inputs allow (|step| <= 2), through
  a corner of the obstacle inflated by 1 when the straight line would cross it; initial states on an
  11 x 11 grid over [-9, 9]^2; noiseless; 16 steps.
- room5d: a proportional thermostat in the heated rooms, u = clip(0.5 + 0.3 (20.8 - T), 0, 1): the
  heated rooms run warm so that their unheated neighbours stay in the safe set (the gains were chosen
  by evaluating a few thermostats with the engine's policy evaluation: as a controller this one keeps
  the rooms safe with V_avg 0.88); 935 initial states uniform in the safe set (seed 935); the model's
  noise (std 0.01, seed 1); 8 steps.
- traffic5d: the entry flows that bring cells 1 and 3 back to 5 vehicles in one step, clipped to the
  input range; 500 initial states uniform in [0, 10]^5 (seed 500); the model's noise (std 0.7, seed 2);
  7 steps, a trajectory ending when it leaves the state space.
- thruster3d: solve g M u = (target - p) and scale u into [-1, 1]^3, the target the goal centre (4, 4, 4),
  or, when the straight line would cross the obstacle inflated by 1, the nearer of three corners
  around it; 200 initial states uniform outside the goal and the obstacle (seed 200); the model's
  noise (std 0.25, seed 3); 10 steps, a trajectory ending in the goal or outside the state space.

    python benchmarks/make_experts.py
"""

from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent


def write(system: str, names: list[str], rows: list[list[float]]) -> None:
    path = ROOT / "models" / system / "expert.csv"
    with path.open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["traj", "t", *names])
        for r in rows:
            w.writerow([int(r[0]), int(r[1])] + [f"{v:.6f}" for v in r[2:]])
    print(f"{path.relative_to(ROOT)}: {len({r[0] for r in rows})} trajectories, {len(rows)} rows")


def robot() -> None:
    goal = np.array([6.0, 6.0])

    def crosses_obstacle(a: np.ndarray, b: np.ndarray) -> bool:
        s = np.linspace(0, 1, 41)[:, None]
        p = a + s * (b - a)
        return bool(np.any(np.all(np.abs(p) <= 3.0, axis=1)))

    def action(x: np.ndarray) -> tuple[float, float]:
        target = goal
        if crosses_obstacle(x, goal):
            corners = [np.array([-3.2, 3.2]), np.array([3.2, -3.2])]
            target = min(corners, key=lambda c: np.linalg.norm(c - x) + np.linalg.norm(goal - c))
        d = target - x
        length = min(2.0, float(np.linalg.norm(d)))
        theta = math.atan2(d[1], d[0])
        best = None
        for sign, angle in ((1.0, theta), (-1.0, math.atan2(math.sin(theta - math.pi), math.cos(theta - math.pi)))):
            u2 = float(np.clip(angle, -1.0, 1.0))
            u1 = sign * length / 2
            step = np.array([2 * u1 * math.cos(u2), 2 * u1 * math.sin(u2)])
            err = float(np.linalg.norm(step - d * (length / max(1e-12, np.linalg.norm(d)))))
            if best is None or err < best[0]:
                best = (err, u1, u2)
        return best[1], best[2]

    rows = []
    starts = [np.array([a, b]) for a in np.linspace(-9, 9, 11) for b in np.linspace(-9, 9, 11)]
    for k, x in enumerate(starts):
        for t in range(16):
            u1, u2 = action(x)
            rows.append([k, t, x[0], x[1], u1, u2])
            x = np.clip(x + np.array([2 * u1 * math.cos(u2), 2 * u1 * math.sin(u2)]), -10, 10)
    write("robot2d", ["x1", "x2", "u1", "u2"], rows)


def room() -> None:
    eta, beta, gamma, te, th = 0.3, 0.022, 0.05, -1.0, 50.0
    starts = np.random.default_rng(935).uniform(18.8, 21.2, size=(935, 5))
    noise = np.random.default_rng(1)
    rows = []
    for k, T in enumerate(starts):
        for t in range(8):
            u = np.clip(0.5 + 0.3 * (20.8 - T[[0, 2]]), 0.0, 1.0)
            rows.append([k, t, *T, *u])
            nxt = np.empty(5)
            for i in range(5):
                w = T[i - 1] + T[(i + 1) % 5]
                heat = {0: u[0], 2: u[1]}.get(i)
                if heat is None:
                    nxt[i] = (1 - 2 * eta - beta) * T[i] + eta * w + beta * te
                else:
                    nxt[i] = (1 - 2 * eta - beta - gamma * heat) * T[i] + gamma * th * heat + eta * w + beta * te
            T = nxt + 0.01 * noise.standard_normal(5)
    write("room5d", ["T1", "T2", "T3", "T4", "T5", "u1", "u2"], rows)


def traffic() -> None:
    r, q = 0.0018 * 100 / 0.5, 0.25
    starts = np.random.default_rng(500).uniform(0, 10, size=(500, 5))
    noise = np.random.default_rng(2)
    rows = []
    for k, x in enumerate(starts):
        for t in range(7):
            u1 = float(np.clip((5 - ((1 - r) * x[0] + r * x[4])) / 6, 0.005, 0.995))
            u2 = float(np.clip((5 - ((1 - r) * x[2] + r * x[1])) / 8, 0.005, 0.995))
            rows.append([k, t, *x, u1, u2])
            x = np.array([(1 - r) * x[0] + r * x[4] + 6 * u1, (1 - r - q) * x[1] + r * x[0],
                          (1 - r) * x[2] + r * x[1] + 8 * u2, (1 - r - q) * x[3] + r * x[2],
                          (1 - r) * x[4] + r * x[3]]) + 0.7 * noise.standard_normal(5)
            if np.any(x < 0) or np.any(x > 10):
                break
    write("traffic5d", ["x1", "x2", "x3", "x4", "x5", "u1", "u2"], rows)


def thruster() -> None:
    g = 1.5
    M = np.array([[0.8, -0.4, -0.4], [0.2, 0.7, -0.6], [0.5, 0.5, 0.5]])
    inverse = np.linalg.inv(g * M)
    goal = np.array([4.0, 4.0, 4.0])

    def crosses_obstacle(a: np.ndarray, b: np.ndarray) -> bool:
        s = np.linspace(0, 1, 41)[:, None]
        return bool(np.any(np.all(np.abs(a + s * (b - a)) <= 2.5, axis=1)))

    def action(x: np.ndarray) -> np.ndarray:
        target = goal
        if crosses_obstacle(x, goal):  # round the obstacle (inflated by 1) by the nearer of two corners
            corners = [np.array([-3.0, 3.0, 3.0]), np.array([3.0, -3.0, 3.0]), np.array([3.0, 3.0, -3.0])]
            target = min(corners, key=lambda c: np.linalg.norm(c - x) + np.linalg.norm(goal - c))
        u = inverse @ (target - x)
        return u / max(1.0, float(np.abs(u).max()))  # the largest step the inputs allow, towards it

    rng = np.random.default_rng(200)
    starts = []
    while len(starts) < 200:  # outside the goal and the obstacle
        x = rng.uniform(-5, 5, size=3)
        if not (np.all((x >= 3) & (x <= 5)) or np.all(np.abs(x) <= 1.5)):
            starts.append(x)
    noise = np.random.default_rng(3)
    rows = []
    for k, x in enumerate(starts):
        for t in range(10):
            u = action(x)
            rows.append([k, t, *x, *u])
            x = x + g * M @ u + 0.25 * noise.standard_normal(3)
            if np.any(np.abs(x) > 5) or np.all((x >= 3) & (x <= 5)):
                break
    write("thruster3d", ["p1", "p2", "p3", "u1", "u2", "u3"], rows)


if __name__ == "__main__":
    robot()
    room()
    traffic()
    thruster()
