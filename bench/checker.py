"""The independent checker against the prover, side by side in one run, on every bundled model.

    PYTHONPATH=. python bench/checker.py

For each reports/NAME/: the wall time of the grid check as coils-verify runs it (``--checks grid``,
one process) and of ``coils-check`` replaying the proof beside the bundled certificate, the
cells and the boxes the checker evaluated, and the lines of code of each side. The load average
is printed with every figure (times differ up to 2x between machines of the same size).
"""
from __future__ import annotations

import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _lines(folder: Path) -> int:
    return sum(len(path.read_text().splitlines()) for path in folder.rglob("*.py"))


def _timed(command: list[str]) -> tuple[float, str]:
    start = time.perf_counter()
    done = subprocess.run(command, cwd=ROOT, capture_output=True, text=True,
                          env={**os.environ, "PYTHONPATH": str(ROOT)})
    return time.perf_counter() - start, done.stdout.strip().splitlines()[-1] if done.stdout.strip() else done.stderr


def main() -> int:
    print(f"lines: checker/ {_lines(ROOT / 'checker')}, verify/ {_lines(ROOT / 'verify')}")
    for certificate in sorted(ROOT.glob("reports/*/certificate.json")):
        name = certificate.parent.name
        with tempfile.TemporaryDirectory() as scratch:
            prover, _ = _timed([sys.executable, "-m", "verify.commands._verify", str(certificate.parent / "model.pt"),
                                "--system", name, "--checks", "grid", "--workers", "1", "--quiet",
                                "--json", str(Path(scratch) / "c.json")])
        load = os.getloadavg()[0]
        checker, line = _timed([sys.executable, "-m", "checker._cli", str(certificate), "--quiet"])
        print(f"{name:<10} prover (grid check) {prover:6.1f} s   checker {checker:6.1f} s   "
              f"(load {load:.1f} / {os.getloadavg()[0]:.1f})   {line}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
