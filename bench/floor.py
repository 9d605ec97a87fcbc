"""The model check's gradient floor (``||gradV||^2 >= eps_proj`` outside N_r, Theorem 1's
precondition) per bundled model: seconds, the status and the lower bound of ``min ||gradV||``
with its method (the boxes it rests on, and why the refinement stopped), for this checkout and, side by side in the same run, for a
baseline checkout of the toolkit (another commit's work tree).

    git worktree add /tmp/baseline COMMIT
    PYTHONPATH=. python bench/floor.py --baseline /tmp/baseline [--systems cartpole quadrotor]

Each measurement is a fresh single-threaded process that imports the toolkit from the checkout
it measures, on the committed model ``reports/NAME/model.pt`` (this checkout's) and the
verifier's default settings. The load average is printed with every row: measure on a quiet
machine before quoting a figure.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SYSTEMS = ("cartpole", "quadrotor", "unicycle")

MEASURE = """
import json, sys, time
from coils.commandline import single_threaded
single_threaded()
import coils
from verify._certify import _checks_asked
from verify._settings import VerifySettings
from verify.arithmetic._extract import model_spec
from verify.bounds._gradient import gradient_floor
path, name = sys.argv[1], sys.argv[2]
model = coils.load_model(path, name).double().eval()
system, settings = model.system, VerifySettings()
radius = _checks_asked(system, settings, ["model"], None)[0]  # r, as coils-verify sets it
start = time.perf_counter()
floor = gradient_floor(model_spec(model), system, radius, settings)
print(json.dumps({"seconds": time.perf_counter() - start, "status": floor.status, "lower": floor.lower.value,
                  "method": floor.lower.method, "needed": floor.needed}))
"""


def load() -> str:
    return "load " + " ".join(f"{v:.2f}" for v in os.getloadavg())


def measure(checkout: Path, name: str) -> dict:
    """The floor's refinement of one bundled model with the toolkit of ``checkout``."""
    done = subprocess.run([sys.executable, "-c", MEASURE, str(ROOT / "reports" / name / "model.pt"), name],
                          cwd=checkout, env={**os.environ, "PYTHONPATH": str(checkout)},
                          capture_output=True, text=True, check=True)
    return json.loads(done.stdout.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--systems", nargs="+", default=list(SYSTEMS))
    parser.add_argument("--baseline", type=Path, help="a work tree of the toolkit to compare with")
    args = parser.parse_args()
    print(f"cores: {os.cpu_count()}; {load()}")
    checkouts = ([("baseline", args.baseline)] if args.baseline else []) + [("this checkout", ROOT)]
    for name in args.systems:
        for label, checkout in checkouts:
            row = measure(checkout, name)
            print(f"{name:10s} {label:14s}: {row['seconds']:7.1f} s  {row['status']:12s} "
                  f"min ||gradV|| >= {row['lower']:.4g} (needed {row['needed']:.4g}; {row['method']})  ({load()})",
                  flush=True)


if __name__ == "__main__":
    main()
