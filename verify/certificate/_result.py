"""Result objects shared by every check: a term (value, kind, method) and a check's outcome.

Kinds (DESIGN section 6): ``upper_bound`` and ``lower_bound`` hold mathematically (rounding
included); ``exact`` is computed without approximation beyond float64 evaluation of a finite
formula; ``estimate`` comes from sampling or a solver's unchecked output and never decides a
verdict; ``assumption`` is stated by the user and recorded as such.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Mapping

KINDS = ("upper_bound", "lower_bound", "exact", "estimate", "assumption")
STATUSES = ("pass", "fail", "inconclusive")


@dataclass(frozen=True)
class Term:
    """A reported number with what it is and how it was obtained."""

    value: float | None
    kind: str
    method: str

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise ValueError(f"unknown term kind {self.kind!r}")
        if self.value is not None:
            object.__setattr__(self, "value", float(self.value))

    def to_json(self) -> dict[str, Any]:
        return {"value": self.value, "kind": self.kind, "method": self.method}


@dataclass(frozen=True)
class Check:
    """Outcome of one named check: status, terms, a sentence of what it shows, and details.

    ``seconds`` is reported under the certificate's timings, not in the check itself.
    """

    name: str
    status: str
    terms: Mapping[str, Term]
    summary: str
    details: Mapping[str, Any] = field(default_factory=dict)
    seconds: float = 0.0

    def __post_init__(self) -> None:
        if self.status not in STATUSES:
            raise ValueError(f"unknown status {self.status!r}")

    def to_json(self) -> dict[str, Any]:
        return {"status": self.status, "summary": self.summary,
                "terms": {k: t.to_json() for k, t in self.terms.items()},
                "details": dict(self.details)}


def combine_status(statuses: list[str]) -> str:
    """Verdict of several required checks: any fail -> fail, else any inconclusive -> inconclusive."""
    if "fail" in statuses:
        return "fail"
    if "inconclusive" in statuses:
        return "inconclusive"
    return "pass"
