"""What the two region checks (``grid`` and ``local_data``) share: their report claims, the
refusal where the excluded ball is not inside X, and the excluded radius's term."""
from __future__ import annotations

import time
from typing import Callable

from verify.bounds._cells import ball_inside_box
from verify.certificate._numbers import said, sentence
from verify.certificate._result import Check, Term, Verdict
from verify.checks._registry import Claims

def region_claims(title: str, basis: str) -> Callable[[object, Check], Claims]:
    """Claims of a check that certifies a sublevel set: on a pass, its claim (in the check's own
    words) and what it rests on (``basis``); otherwise where decrease was refuted or left open."""

    def claims(certificate, check: Check) -> Claims:
        if check.status == Verdict.PASS:
            return Claims(proven=(sentence(f"{(check.details.get('claim') or check.summary).rstrip('.')} ({basis})."),))
        if check.status == Verdict.PASS_UNDER_ASSUMPTIONS:
            return Claims(proven=(sentence(f"under the stated assumptions (listed as assumed): "
                                           f"{(check.details.get('claim') or check.summary).rstrip('.')} ({basis})."),))
        cells = check.details.get("cells") or {}
        parts = [f"refuted on {cells['fail']} cells" if "fail" in cells else "",
                 f"left unproven on {cells['unknown']} cells" if "unknown" in cells else ""]
        parts = [p for p in parts if p]
        extra = f" Decrease of V was {' and '.join(parts)} (see the figure)." if parts else ""
        return Claims(not_proven=(f"{title}: {check.summary}.{extra}".replace("..", "."),))

    return claims


def ball_outside_x(check: str, system, settings, start: float, factor: float = 1.0) -> Check | None:
    """The failed ``check`` where the region argument cannot apply, else None: it needs the
    closed excluded ball of ``factor`` times the default radius (and so the origin) strictly
    inside X."""
    excluded_radius = factor * settings.excluded_fraction * system.half_width
    if ball_inside_box(system.x_lb, system.x_ub, excluded_radius):
        return None
    return Check(check, "fail", {"excluded_radius": excluded_term(settings, excluded_radius, factor)},
                 f"not applicable: the excluded ball ||x|| <= {said(excluded_radius, 'exact')} is not strictly inside X "
                 f"(lower {list(system.x_lb)}, upper {list(system.x_ub)}), so no sublevel set around the origin "
                 "can be certified", {}, time.perf_counter() - start)


def excluded_term(settings, excluded_radius: float, factor: float = 1.0) -> Term:
    """The ``excluded_radius`` term of a region check."""
    scale = "" if factor == 1.0 else f"{factor:g} x "
    return Term(excluded_radius, "exact", f"{scale}{settings.excluded_fraction} x half-width of X")

