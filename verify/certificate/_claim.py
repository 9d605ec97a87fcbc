"""The stability claim: the strongest statement about the true closed loop that the checks prove.

A ladder, from the top:

* ``asymptotic``: a region check certified Omega_c = {V <= c} (every true trajectory starting in
  it stays in it and reaches the excluded ball), and a check registered as converging from it
  proved, on the same ball, a unique, locally exponentially stable equilibrium x_e whose
  invariant ellipsoid the trajectories reach: every true trajectory starting in Omega_c converges
  to x_e, and Omega_c lies in x_e's region of attraction.
* ``practical``: Omega_c is invariant and every true trajectory starting in it reaches the ball
  of radius r; nothing is claimed about convergence inside that ball.
* ``none``: no region is certified.

Of the passed region checks, the claim is the strongest: one that rests on no assumption first,
then the higher rung, then the larger certified share of X. It is derived from the checks and the
definitions of the region checks (:class:`ClaimRegion`, plain data the caller passes: this package
imports no check), like the verdict, and written into the certificate; a certificate whose
recorded claim is not the one its checks give is refused on reading
(:meth:`verify.certificate.Certificate.from_json`).
"""
from __future__ import annotations

import enum
from dataclasses import dataclass
from typing import Any, Mapping, Sequence

from verify.certificate._numbers import json_safe, said
from verify.certificate._result import Check, Verdict


class ClaimLevel(str, enum.Enum):
    """The rungs of the ladder, strongest first."""

    ASYMPTOTIC = "asymptotic"
    PRACTICAL = "practical"
    NONE = "none"

    def __str__(self) -> str:
        return self.value

    @property
    def rank(self) -> int:
        return {ClaimLevel.NONE: 0, ClaimLevel.PRACTICAL: 1, ClaimLevel.ASYMPTOTIC: 2}[self]

    @property
    def headline(self) -> str:
        return {ClaimLevel.ASYMPTOTIC: "asymptotically stable", ClaimLevel.PRACTICAL: "practically stable",
                ClaimLevel.NONE: "not certified"}[self]


PASSED = (Verdict.PASS, Verdict.PASS_UNDER_ASSUMPTIONS)


@dataclass(frozen=True)
class StabilityClaim:
    """What is proven about the true closed loop's stability, and on which checks it rests.

    ``area_fraction`` is the share of X in Omega_c (an estimate: grid points of a sublevel set
    that is itself proven), ``area_fraction_lower`` a lower bound of it; ``radius`` the radius
    of the ball reached (practical claims); ``limit`` says why the claim is not one rung higher.
    """

    level: ClaimLevel
    statement: str
    checks: tuple[str, ...] = ()
    area_fraction: float | None = None
    area_fraction_lower: float | None = None
    radius: float | None = None
    under_assumptions: bool = False
    limit: str = ""

    def to_json(self) -> dict[str, Any]:
        return json_safe({"level": self.level.value, "statement": self.statement, "checks": list(self.checks),
                          "area_fraction": self.area_fraction, "area_fraction_lower": self.area_fraction_lower,
                          "radius": self.radius, "under_assumptions": self.under_assumptions, "limit": self.limit})

    def meets(self, required: ClaimLevel | str) -> bool:
        """Whether this claim is at least ``required`` (and not only under assumptions)."""
        return self.level.rank >= ClaimLevel(required).rank and not self.under_assumptions

    @property
    def line(self) -> str:
        """One line for a terminal: the rung, the share of X, what it rests on."""
        if self.level == ClaimLevel.NONE:
            return f"NOT CERTIFIED: {self.limit}"
        assumed = " (under stated assumptions)" if self.under_assumptions else ""
        return (f"{self.level.headline.upper()}{assumed} on {said(self.area_fraction, 'estimate', percent=True)} of X "
                f"(at least {said(self.area_fraction_lower, 'lower_bound', percent=True)}), "
                f"by {' + '.join(self.checks)}: {self.statement}")


@dataclass(frozen=True)
class ClaimRegion:
    """A check that certifies a sublevel set, as the claim reads it: its name, the names of its
    terms that hold the level, the set's share of X and its lower bound, and the excluded ball's
    radius; and the checks that turn its "reaches the ball" into convergence (``converged_by``,
    each registered with ``converges_from`` naming it), in the order they are tried."""

    name: str
    level_term: str
    area_term: str
    area_lower_term: str
    radius_term: str
    converged_by: tuple[str, ...] = ()


def _value(check: Check, name: str) -> float | None:
    term = check.terms.get(name)
    return None if term is None else term.value


def stability_claim(checks: Mapping[str, Check], regions: Sequence[ClaimRegion]) -> StabilityClaim:
    """The strongest claim ``checks`` prove (module docstring), with ``regions`` the region
    checks in their order (of certificates and reports)."""
    regions = [d for d in regions if d.name in checks]
    passed = [d for d in regions if checks[d.name].status in PASSED]
    if not passed:
        why = "; ".join(f"{d.name}: {checks[d.name].summary}" for d in regions) or "no region check was run"
        return StabilityClaim(ClaimLevel.NONE, "nothing is proven about the true closed loop's stability", limit=why)

    def strength(claim: StabilityClaim):  # proven outright first, then the rung, then the share of X
        lower = claim.area_fraction_lower
        return (not claim.under_assumptions, claim.level.rank, lower if lower is not None else -1.0)

    return max((_claim_from(d, checks) for d in passed), key=strength)


def _claim_from(best: ClaimRegion, checks: Mapping[str, Check]) -> StabilityClaim:
    """The claim of the passed region check ``best``: asymptotic where a check upgrades its ball
    to convergence (``converged_by``), else practical."""
    region = checks[best.name]
    radius = _value(region, best.radius_term)
    area = _value(region, best.area_term)
    lower = _value(region, best.area_lower_term)
    practical = str(region.details.get("claim") or region.summary).rstrip(".")
    assumed = region.status == Verdict.PASS_UNDER_ASSUMPTIONS
    limit = f"no check proves convergence from the {best.name} check's ball"
    for upgrade in best.converged_by:
        found = checks.get(upgrade)
        if found is None:
            limit = f"the {upgrade} check was not run"
        elif found.status not in PASSED:
            limit = f"{upgrade}: {found.summary}"
        elif _value(found, best.radius_term) != radius:
            limit = f"the {upgrade} check proves convergence from another ball than the {best.name} check's"
        else:
            norm = _value(found, "equilibrium_norm")
            statement = (f"every true trajectory starting in {{V <= {said(_value(region, best.level_term), 'exact')}}} "
                         f"(component of the origin) stays in it and converges exponentially to the true closed "
                         f"loop's equilibrium x_e (||x_e|| <= {said(norm, 'upper_bound')}), which is unique nearby and locally "
                         "exponentially stable: this set lies in its region of attraction")
            return StabilityClaim(ClaimLevel.ASYMPTOTIC, statement, (best.name, upgrade), area, lower, None,
                                  assumed or found.status == Verdict.PASS_UNDER_ASSUMPTIONS, "")
    return StabilityClaim(ClaimLevel.PRACTICAL, practical, (best.name,), area, lower, radius, assumed, limit)
