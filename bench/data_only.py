"""Certified share of X (a lower bound) against the number of samples, from data and a stated
Lipschitz bound alone: the data-only models of ``reports/NAME/data_only/`` under the systems of
``docs/examples/data_only.py`` (f a torch function, no formula), side by side in one run:

* ``placed``: the rounds of ``coils-refine --data-only`` that built the model's data, each adding
  closed-loop samples where the local-data check needed them (``reports/NAME/data_only/refine.json``:
  each round's certificate, as recorded);
* ``random subset``: the ``local_data`` check on random subsets of the model's final data (the
  baseline: as many samples without the placement), of 1/16 to all of them and of each round's size.

    PYTHONPATH=. python bench/data_only.py [--systems vanderpol pendulum bicycle] [--figure bench/data_only.png]

Prints one row per point (status, share, excluded radius in half-widths, samples, seconds of the
check) and the load average before and after, and draws the figure.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from coils.checkpoint import load_checkpoint  # noqa: E402
from coils.systems import get_system  # noqa: E402
from verify._certify import resolve_dataset  # noqa: E402
from verify._settings import VerifySettings  # noqa: E402
from verify.arithmetic import model_spec  # noqa: E402
from verify.certificate._numbers import said  # noqa: E402
from verify.checks._local_data import local_data_check  # noqa: E402

SYSTEMS = {"vanderpol": "VANDERPOL", "pendulum": "PENDULUM", "bicycle": "BICYCLE"}
FRACTIONS = (1 / 16, 1 / 8, 1 / 4, 1 / 2, 1.0)


def placed_rounds(folder: Path) -> list[tuple[int, float, str]]:
    """(samples, certified share, status) of each recorded data-only round (none without refine.json)."""
    record = folder / "refine.json"
    if not record.is_file():
        return []
    rows = []
    for entry in json.loads(record.read_text())["rounds"]:
        result = entry.get("local_data") or {}
        rows.append((entry["samples_total"], result.get("certified_area_fraction_lower") or 0.0, result.get("status")))
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--systems", nargs="+", default=list(SYSTEMS), choices=list(SYSTEMS))
    parser.add_argument("--figure", type=Path, default=ROOT / "bench" / "data_only.png")
    args = parser.parse_args()
    torch.set_num_threads(1)
    sys.path.insert(0, str(ROOT / "docs" / "examples"))
    import data_only  # the systems as their user gives them

    settings = VerifySettings()
    print(f"load average before: {os.getloadavg()}")
    print("| system | data | status | certified share of X | excluded radius (half-widths) | samples | seconds |")
    print("|---|---|---|---|---|---|---|")
    curves = {}
    for name in args.systems:
        folder = ROOT / "reports" / name / "data_only"
        system = getattr(data_only, SYSTEMS[name])
        checkpoint = load_checkpoint(folder / "model.pt", system)
        model = checkpoint.model.double()
        spec = model_spec(model)
        data, _ = resolve_dataset(checkpoint, None)
        order = np.random.default_rng(0).permutation(len(data))
        placed = placed_rounds(folder)
        sizes = sorted({round(fraction * len(data)) for fraction in FRACTIONS} | {n for n, _, _ in placed})
        subset = []
        for size in sizes:
            rows = order[:size]
            start = time.perf_counter()
            check = local_data_check(model, spec, system, data.subset(np.sort(rows), f"{size} of {len(data)}"), settings)
            seconds = time.perf_counter() - start
            share = check.terms["certified_area_fraction_lower"].value
            subset.append((len(rows), share))
            radius = check.terms["excluded_radius"].value / get_system(name).half_width
            print(f"| {name} | random subset | {check.status.value} | {said(share, 'lower_bound', percent=True)} | "
                  f"{radius:.3g} | {len(rows)} | {seconds:.1f} |", flush=True)
        for samples, share, status in placed:
            print(f"| {name} | placed (a refine round) | {status} | {said(share, 'lower_bound', percent=True)} | | "
                  f"{samples} | |")
        curves[name] = (subset, [(samples, share) for samples, share, _ in placed])
    print(f"load average after: {os.getloadavg()}")
    _figure(curves, args.figure)
    print(f"figure: {args.figure}")


def _figure(curves, path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 4.0))
    for (name, (subset, placed)), colour in zip(curves.items(), ("C0", "C1", "C2")):
        ax.plot(*zip(*subset), "o--", color=colour, label=f"{name}: random subsets of its data")
        if placed:
            ax.plot(*zip(*placed), "s-", color=colour, label=f"{name}: coils-refine --data-only rounds")
    ax.set_xscale("log")
    ax.yaxis.set_major_formatter(matplotlib.ticker.PercentFormatter(1.0))
    ax.set_xlabel("samples")
    ax.set_ylabel("certified share of X (lower bound)")
    ax.set_title("local_data from the data and stated bounds of f alone\n(the bicycle: a global and a per-box bound)", fontsize=10)
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)


if __name__ == "__main__":
    main()
