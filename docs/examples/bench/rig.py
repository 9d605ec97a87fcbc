"""The bench rig standing in for the plant: it measures xdot at the states and inputs asked for.

    python rig.py needed_states.csv measured.csv     # measure where coils-refine asks
    python rig.py --random 20000 first.csv           # a first campaign, uniform on X x U

Inside it is a Van der Pol oscillator with mu = 1 (whose Jacobian norm on X x U is at most
4.55) and measurement noise of norm below 1e-3; nothing of that is told to the toolkit
(plant.py states only X, U and the two bounds). Seeded: the same call measures the same noise.
"""
import argparse
import csv

import numpy as np


def measure(x: np.ndarray, u: np.ndarray, rng) -> np.ndarray:
    z, zdot = x[:, 0], x[:, 1]
    xdot = np.stack([zdot, u[:, 0] - z + (1 - z * z) * zdot], axis=1)
    noise = rng.normal(size=xdot.shape)
    noise *= 0.999e-3 * rng.uniform(size=(len(x), 1)) / np.linalg.norm(noise, axis=1, keepdims=True)
    return xdot + noise


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("states", nargs="?", help="CSV with columns x0, x1, u0")
    parser.add_argument("out")
    parser.add_argument("--random", type=int, help="measure this many uniform states and inputs instead")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    rng = np.random.default_rng(args.seed)
    if args.random:
        x = rng.uniform(-1.3, 1.3, (args.random, 2))
        u = rng.uniform(-5.0, 5.0, (args.random, 1))
    else:
        with open(args.states, newline="") as handle:
            rows = list(csv.DictReader(handle))
        x = np.array([[float(r["x0"]), float(r["x1"])] for r in rows])
        u = np.array([[float(r["u0"])] for r in rows])
    xdot = measure(x, u, rng)
    with open(args.out, "w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(["x0", "x1", "u0", "xdot0", "xdot1"])
        writer.writerows(np.hstack([x, u, xdot]).tolist())
    print(f"measured {len(x)} states -> {args.out}")


if __name__ == "__main__":
    main()
