"""The local-data check per bundled model, by what it knows of f besides the data, side by side in
one run:

* ``formula``: the bundled system (the interval Jacobian of the closed loop from f's formula on
  each hull: what ``coils-verify`` does for a bundled system);
* ``per-box L_f``: the same data and a system without formula whose user states the global L_f
  and, per box, the spectral-norm bound of f's interval Jacobian (the scalar bound only);
* ``global L_f``: a user who states only the global L_f (the baseline: what Theorem 2 assumes).

    PYTHONPATH=. python bench/local_data.py [--systems vanderpol pendulum bicycle] [--models data_only]

For each: status, the chosen excluded radius (in half-widths), the certified share of X (a lower
bound), the share where decrease is proven, the cells evaluated and the seconds of the check (its
L_f bound and label check included), on the committed ``reports/NAME/model.pt`` and its data, or
(``--models data_only``) on ``reports/NAME/data_only/model.pt``: the same weights with the samples
that ``coils-refine --data-only`` placed for a stated L_f (scripts/regenerate_reports.py).
The load average is printed before and after: measure on a quiet machine before quoting a figure.
"""
from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from coils.checkpoint import load_checkpoint  # noqa: E402
from coils.systems import System  # noqa: E402
from verify._certify import resolve_dataset  # noqa: E402
from verify._settings import VerifySettings  # noqa: E402
from verify.arithmetic import model_spec  # noqa: E402
from verify.bounds._lipschitz import true_lipschitz_on_boxes, true_system_lipschitz  # noqa: E402
from verify.certificate._numbers import said  # noqa: E402
from verify.checks._local_data import local_data_check  # noqa: E402

SYSTEMS = ("vanderpol", "pendulum", "bicycle")


def without_formula(system: System, lipschitz: float, per_box: bool) -> System:
    """The system as a user with only samples would give it: f as a torch function, L_f stated."""
    return dataclasses.replace(system, rhs=None, torch_f=system.f, lipschitz_bound=lipschitz,
                               local_lipschitz=true_lipschitz_on_boxes(system) if per_box else None)


def percent(term) -> str:
    """A share as a certificate prints it: a lower bound rounded down."""
    return said(term.value, term.kind, percent=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--systems", nargs="+", default=list(SYSTEMS), choices=SYSTEMS)
    parser.add_argument("--models", choices=("bundled", "data_only"), default="bundled",
                        help="reports/NAME/model.pt, or reports/NAME/data_only/model.pt")
    args = parser.parse_args()
    torch.set_num_threads(1)
    settings = VerifySettings()
    print(f"load average before: {os.getloadavg()}")
    print("| system | f known through | status | excluded radius (half-widths) | certified share of X | "
          "decrease proven on | cells | samples | seconds |")
    print("|---|---|---|---|---|---|---|---|---|")
    for name in args.systems:
        checkpoint = load_checkpoint(ROOT / "reports" / name / ("." if args.models == "bundled" else "data_only")
                                     / "model.pt", name)
        model = checkpoint.model.double()
        spec = model_spec(model)
        data, _ = resolve_dataset(checkpoint, None)
        system = model.system
        lf = true_system_lipschitz(system, settings).bound.value
        for label, variant in (("formula", system), ("per-box L_f", without_formula(system, lf, True)),
                               ("global L_f", without_formula(system, lf, False))):
            start = time.perf_counter()
            check = local_data_check(model, spec, variant, data, settings)
            seconds = time.perf_counter() - start
            terms = check.terms
            print(f"| {name} | {label} | {check.status.value} | "
                  f"{terms['excluded_radius'].value / system.half_width:.3g} | "
                  f"{percent(terms['certified_area_fraction_lower'])} | "
                  f"{percent(terms['decrease_area_fraction'])} | {check.details['cells_evaluated']} | "
                  f"{terms['samples_used'].value:.0f} | {seconds:.1f} |", flush=True)
    print(f"load average after: {os.getloadavg()}")


if __name__ == "__main__":
    main()
