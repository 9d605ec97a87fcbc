"""What replaying the certified set's share of X costs coils-check, side by side in one run.

    PYTHONPATH=. python bench/share_replay.py [NAME ...]

For each bundled certificate reports/NAME/certificate.json whose claim rests on the grid check
(default: all of them) the checker's replay runs twice in this process: without the share step (the
baseline: :func:`checker._replay.share_replayed` replaced by one that proves nothing) and as
shipped. Printed: wall seconds, boxes evaluated, the share counted (rounded down) against the
certificate's claimed lower bound, and the load average with every figure (times differ up to
2x between machines of the same size).
"""
from __future__ import annotations

import contextlib
import io
import json
import os
import re
import sys
import time
from fractions import Fraction
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # the checker package, not bench/checker.py beside this file

from checker import _replay  # noqa: E402
from checker._cli import main as check  # noqa: E402
DEFAULT = ("vanderpol", "vanderpol/trained", "pendulum", "pendulum/trained", "bicycle", "bicycle/trained", "unicycle")


def _replayed(certificate: Path) -> tuple[int, float, str]:
    """Exit code, wall seconds and first printed line of coils-check on ``certificate``."""
    out = io.StringIO()
    start = time.perf_counter()
    with contextlib.redirect_stdout(out):
        code = check([str(certificate), "--quiet"])
    return code, time.perf_counter() - start, (out.getvalue().splitlines() or [""])[0]


def main(names: list[str]) -> int:
    shipped = _replay.share_replayed
    for name in names or DEFAULT:
        certificate = ROOT / "reports" / name / "certificate.json"
        claimed = json.loads(certificate.read_text())["claim"].get("area_fraction_lower")
        for label, share_step in (("without share", lambda *args, **kwargs: Fraction(0)), ("with share", shipped)):
            _replay.share_replayed = share_step
            code, seconds, line = _replayed(certificate)
            boxes = re.search(r"(\d+) boxes evaluated", line)
            share = re.search(r"at least ([0-9.]+%) of X\) stays", line) if share_step is shipped else None
            print(f"{name:<18} {label:<14} exit {code}  {seconds:6.1f} s  boxes {boxes.group(1) if boxes else '?':>8}  "
                  f"share {share.group(1) if share else '-':>7} (claimed {claimed})  load {os.getloadavg()[0]:.2f}",
                  flush=True)
    _replay.share_replayed = shipped
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
