"""Wall time of a full ``coils-verify`` per bundled model: one process (the baseline, ``--workers 1``)
against a local Dask cluster of two workers (the default on 2 cores), with each check's seconds,
in the same run.

    PYTHONPATH=. python bench/verify.py [--systems vanderpol pendulum bicycle]

Each run is a fresh ``coils-verify`` process (imports, model loading and the cluster's start
included), on the committed model ``reports/NAME/model.pt``. The load average is printed
before and after: measure on a quiet machine before quoting a figure.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SYSTEMS = ("vanderpol", "pendulum", "bicycle")


def run(name: str, workers: int, folder: Path) -> tuple[float, dict]:
    """Seconds of wall time of one coils-verify run, and the certificate's timings."""
    path = folder / f"{name}.{workers}.json"
    command = [sys.executable, "-m", "verify.commands._verify", str(ROOT / "reports" / name / "model.pt"),
               "--system", name, "--json", str(path), "--workers", str(workers), "--quiet"]
    start = time.perf_counter()
    done = subprocess.run(command, cwd=ROOT, env={**os.environ, "PYTHONPATH": str(ROOT)})
    wall = time.perf_counter() - start
    if done.returncode not in (0, 1, 3):
        raise SystemExit(f"coils-verify failed for {name} (exit code {done.returncode})")
    timings = json.loads(path.read_text())["timings"]
    timings.pop("versions", None)
    return wall, timings


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--systems", nargs="+", default=list(SYSTEMS), choices=SYSTEMS)
    args = parser.parse_args()
    print(f"load average before: {' '.join(f'{v:.2f}' for v in os.getloadavg())}, cores: {os.cpu_count()}")
    with tempfile.TemporaryDirectory() as scratch:
        for name in args.systems:
            for workers in (1, 2):
                wall, timings = run(name, workers, Path(scratch))
                checks = ", ".join(f"{k[6:]} {v:.1f}" for k, v in timings.items() if k.startswith("check."))
                print(f"{name:<10} workers {workers}: {wall:6.1f} s wall  ({checks})", flush=True)
    print(f"load average after: {' '.join(f'{v:.2f}' for v in os.getloadavg())}")


if __name__ == "__main__":
    main()
