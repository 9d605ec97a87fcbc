"""Record the rounds: what each printed and scored, and the files a refinement leaves."""
from __future__ import annotations

import io
import json
from pathlib import Path
from typing import Sequence

import numpy as np

from coils.files import write_text_atomic
from coils.systems import System
from verify import checks as registry
from verify.certificate import Certificate, Verdict, combine_status, json_safe, said


def verdict_over(certificate: Certificate, required: Sequence[str]) -> Verdict:
    """The verdict of refinement's own required checks (a certificate's may require others)."""
    return combine_status(certificate.checks[name].status for name in required)


def round_summary(certificate: Certificate, required: Sequence[str]) -> dict:
    """Verdict over ``required``, and status and certified set's share of X of each region check (what each round prints)."""
    summary = {"verdict": verdict_over(certificate, required).value}
    for found in registry.region_checks():
        if found.name in certificate.checks:
            area = found.region.set_area_term or found.region.area_term
            summary[found.name] = {"status": certificate.checks[found.name].status.value,
                                   area: certificate.value(found.name, area)}
    return summary


def score(certificate: Certificate, required: Sequence[str]) -> tuple:
    """Required checks passed, then the shares of X of the certified sets in registry order (larger is better)."""
    passed = sum(certificate.checks[name].status == Verdict.PASS for name in required)
    return (passed, *(certificate.value(d.name, d.region.set_area_term or d.region.area_term) or 0.0
                      for d in registry.region_checks()))


def describe(index: int, summary: dict, added: int, total: int, seconds: float) -> str:
    """One line of the refinement's log."""
    parts = [f"round {index}: verdict {summary['verdict']}"]
    for found in registry.region_checks():
        if found.name in summary:
            entry = summary[found.name]
            area = entry[found.region.set_area_term or found.region.area_term]
            parts.append(f"{found.name} {entry['status']} " + ("n/a" if area is None else f"about {said(area, 'estimate', percent=True)} of X"))
    parts.append(f"+{added} samples ({total} in all), {seconds:.0f} s")
    return ", ".join(parts)


def write_needed_states(path: Path, states: np.ndarray, controls: np.ndarray, system: System) -> None:
    """The states and controls where a user must measure xdot (``--measure``), as CSV."""
    names = [*system.state_names, *(f"u{i + 1}" for i in range(system.control_dim))]
    buffer = io.StringIO()
    np.savetxt(buffer, np.hstack([states, controls]), delimiter=",", header=",".join(names), comments="")
    write_text_atomic(path, buffer.getvalue())


def write_record(path: Path, result: dict) -> None:
    """``refine.json``: the settings, every round and the best one."""
    write_text_atomic(path, json.dumps(json_safe(result), indent=2, allow_nan=False) + "\n")
