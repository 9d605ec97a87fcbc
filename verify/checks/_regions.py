"""What the two region checks (``grid`` and ``local_data``) share: their report claims."""
from __future__ import annotations

from typing import Callable

from verify.certificate._numbers import sentence
from verify.certificate._result import Check, Verdict
from verify.checks._registry import Claims


def region_claims(title: str, basis: str) -> Callable[[object, Check], Claims]:
    """Claims of a check that certifies a sublevel set: on a pass, its claim (in the check's own
    words) and what it rests on (``basis``); otherwise where decrease was refuted or left open."""

    def claims(certificate, check: Check) -> Claims:
        if check.status == Verdict.PASS:
            return Claims(proven=(sentence(f"{(check.details.get('claim') or check.summary).rstrip('.')} ({basis})."),))
        cells = check.details.get("cells") or {}
        parts = [f"refuted on {cells['fail']} cells" if "fail" in cells else "",
                 f"left unproven on {cells['unknown']} cells" if "unknown" in cells else ""]
        parts = [p for p in parts if p]
        extra = f" Decrease of V was {' and '.join(parts)} (see the figure)." if parts else ""
        return Claims(not_proven=(f"{title}: {check.summary}.{extra}".replace("..", "."),))

    return claims
