"""Theorem 2 check benchmark: refinement only where it can matter, against always refining, in one run.

For each bundled model ``reports/NAME/model.pt`` (with the data it records, as coils-verify reads them,
and the default ``VerifySettings``), :func:`verify.checks._theorem2.theorem2_check` twice in this
process, single-threaded as coils-verify's workers are:

* ``always``  -- the baseline (``always_refine=True``): e bounded at every sample, M_r and L_f*
  refined to their box budgets and Theorem 1's floor checked, whatever the sampled values say;
* ``default`` -- all of that only where the condition could still hold at some radius with the
  sampled values (docs/checks.md, "Refinement only where it can matter").

Each row: seconds of each, the speed-up, both statuses (they must agree) and both ratios LHS / RHS
(upper bounds for ``always``; for the default estimates where it left e unbounded and the bounds
on their initial grids). The
load average is printed before and after: measure on a quiet machine before quoting a figure.

    PYTHONPATH=. python bench/theorem2.py [--systems vanderpol pendulum bicycle unicycle cartpole]
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import coils  # noqa: E402
from coils.checkpoint import load_checkpoint  # noqa: E402
from coils.commandline import single_threaded  # noqa: E402
from verify._certify import resolve_dataset  # noqa: E402
from verify._settings import VerifySettings  # noqa: E402
from verify.arithmetic._extract import model_spec  # noqa: E402
from verify.checks._theorem2 import theorem2_check  # noqa: E402

SYSTEMS = ("vanderpol", "pendulum", "bicycle", "unicycle")


def timed(model64, spec, system, data, r: float, always_refine: bool):
    start = time.perf_counter()
    check = theorem2_check(model64, spec, system, data, r, VerifySettings(), always_refine=always_refine)
    return time.perf_counter() - start, check


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--systems", nargs="+", default=list(SYSTEMS), choices=SYSTEMS + ("cartpole",))
    args = parser.parse_args()
    single_threaded()
    print(f"load average before: {' '.join(f'{v:.2f}' for v in os.getloadavg())}, cores: {os.cpu_count()}")
    print(f"{'system':<10} {'always s':>9} {'default s':>10} {'speed-up':>9}  status (both)   "
          f"{'ratio always':>13} {'ratio default':>14}  bounds refined")
    for name in args.systems:
        system = coils.get_system(name)
        checkpoint = load_checkpoint(ROOT / "reports" / name / "model.pt", system)
        model64 = checkpoint.model.double().eval()
        spec = model_spec(model64)
        data, _ = resolve_dataset(checkpoint, None)  # the data coils-verify uses (training data and added samples)
        r = 0.1 * system.half_width
        always_s, always = timed(model64, spec, system, data, r, True)
        default_s, default = timed(model64, spec, system, data, r, False)
        statuses = always.status.value if always.status == default.status else f"{always.status.value} != {default.status.value}"
        print(f"{name:<10} {always_s:9.1f} {default_s:10.1f} {always_s / default_s:8.1f}x  {statuses:<15} "
              f"{always.terms['ratio'].value:13.4g} {default.terms['ratio'].value:14.4g}  "
              f"{default.details['bounds_refined']}", flush=True)
    print(f"load average after: {' '.join(f'{v:.2f}' for v in os.getloadavg())}")


if __name__ == "__main__":
    main()
