"""Record the rounds: what each printed and scored, and the files a refinement leaves."""
from __future__ import annotations

import copy
import io
import json
from pathlib import Path
from typing import Sequence

import numpy as np
import torch

from coils.files import write_text_atomic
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


def write_needed_states(path: Path, states: np.ndarray, controls: np.ndarray, model) -> None:
    """The states and controls where a user must measure xdot (``--measure``), as CSV headed
    like a dataset (``x0, ..., u0, ...``: with the measured ``xdot0, ...`` columns added, the file
    is one ``--measured`` and ``--data`` read), rows by the model's V, lowest first: a level is
    capped by the open cell of lowest V, so the first rows are those that can raise it first."""
    n, m = states.shape[1], controls.shape[1]
    with torch.no_grad():
        value = copy.deepcopy(model).double().V(torch.as_tensor(states, dtype=torch.float64)).numpy()
    order = np.argsort(value, kind="stable")
    buffer = io.StringIO()
    np.savetxt(buffer, np.hstack([states, controls])[order], delimiter=",", comments="",
               header=",".join([*(f"x{i}" for i in range(n)), *(f"u{i}" for i in range(m))]))
    write_text_atomic(path, buffer.getvalue())


def write_record(path: Path, result: dict) -> None:
    """``refine.json``: the settings, every round and the best one."""
    write_text_atomic(path, json.dumps(json_safe(result), indent=2, allow_nan=False) + "\n")
