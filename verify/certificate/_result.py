"""What every check returns: terms (value, kind, method), a status, and the verdict of several.

Kinds (docs/design.md section 6): ``upper_bound`` and ``lower_bound`` hold mathematically
(rounding included); ``exact`` is computed without approximation beyond float64 evaluation of a
finite formula; ``estimate`` comes from sampling or a solver's unchecked output and never
decides a verdict; ``assumption`` is stated by the user and recorded as such. A term's value is
recorded rounded to the same precision on every CPU (:func:`verify.certificate._numbers.canonical`):
bounds outward, estimates to the nearest.
"""
from __future__ import annotations

import enum
from dataclasses import dataclass, field
from typing import Any, Iterable, Mapping

from coils.commandline import EXIT_USAGE
from verify.certificate._numbers import canonical

KINDS = ("upper_bound", "lower_bound", "exact", "estimate", "assumption")


class Verdict(str, enum.Enum):
    """Status of one check, and the verdict of a certificate (the required checks' status)."""

    PASS = "pass"
    #: proven if the stated assumptions hold (a user's Lipschitz bound, data labels taken as exact):
    #: valid under hypotheses, not valid
    PASS_UNDER_ASSUMPTIONS = "pass_under_assumptions"
    FAIL = "fail"
    INCONCLUSIVE = "inconclusive"

    def __str__(self) -> str:
        return self.value


class ExitCode(enum.IntEnum):
    """Exit codes of ``coils-verify`` and ``coils-refine`` (docs/design.md section 7)."""

    PASS = 0
    FAIL = 1
    USAGE = EXIT_USAGE
    INCONCLUSIVE = 3

    @classmethod
    def of(cls, verdict: Verdict | str, accept_assumptions: bool = False) -> "ExitCode":
        """The exit code of a verdict: never 0 unless every required check passed, or passed
        under assumptions that the user accepts explicitly (``--accept-assumptions``)."""
        verdict = Verdict(verdict)
        if verdict == Verdict.PASS_UNDER_ASSUMPTIONS:
            return cls.PASS if accept_assumptions else cls.INCONCLUSIVE
        return {Verdict.PASS: cls.PASS, Verdict.FAIL: cls.FAIL, Verdict.INCONCLUSIVE: cls.INCONCLUSIVE}[verdict]


STATUSES = tuple(v.value for v in Verdict)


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
            object.__setattr__(self, "value", canonical(float(self.value), self.kind))

    def to_json(self) -> dict[str, Any]:
        return {"value": self.value, "kind": self.kind, "method": self.method}


@dataclass(frozen=True)
class Check:
    """Outcome of one named check: status, terms, a sentence of what it shows, and details.

    ``seconds`` is reported under the certificate's timings, not in the check itself;
    ``attachments`` are files written beside the certificate (suffix -> bytes, such as a proof
    that an independent checker replays), each hashed in ``details``, never inside the JSON.
    """

    name: str
    status: Verdict
    terms: Mapping[str, Term]
    summary: str
    details: Mapping[str, Any] = field(default_factory=dict)
    seconds: float = 0.0
    attachments: Mapping[str, bytes] = field(default_factory=dict, compare=False, repr=False)

    def __post_init__(self) -> None:
        try:
            object.__setattr__(self, "status", Verdict(self.status))
        except ValueError:
            raise ValueError(f"unknown status {self.status!r}") from None

    def to_json(self) -> dict[str, Any]:
        return {"status": self.status.value, "summary": self.summary,
                "terms": {k: t.to_json() for k, t in self.terms.items()},
                "details": dict(self.details)}


def combine_status(statuses: Iterable[Verdict | str]) -> Verdict:
    """Verdict of several required checks: any fail -> fail, else any inconclusive ->
    inconclusive, else any pass under assumptions -> pass under assumptions, else pass."""
    statuses = [Verdict(s) for s in statuses]
    for verdict in (Verdict.FAIL, Verdict.INCONCLUSIVE, Verdict.PASS_UNDER_ASSUMPTIONS):
        if verdict in statuses:
            return verdict
    return Verdict.PASS
