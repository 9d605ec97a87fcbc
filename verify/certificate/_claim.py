"""The stability claim: the strongest statement about the true closed loop that the checks prove.

A ladder, from the top:

* ``asymptotic``: a region check certified Omega_c = {V <= c} (every true trajectory starting in
  it stays in it and reaches the excluded ball), and a check registered as converging from it
  proved, on the same ball, a unique, locally exponentially stable equilibrium x_e whose
  invariant ellipsoid the trajectories reach: every true trajectory starting in Omega_c converges
  to x_e, and Omega_c lies in x_e's region of attraction.
  Or, where no region check's set does better: a check that proves such an equilibrium and an
  invariant set around it on which every true trajectory converges to it (``stability``'s
  ellipsoid E, :class:`ClaimAttractor`): that set lies in x_e's region of attraction.
* ``practical``: Omega_c is invariant and every true trajectory starting in it reaches the ball
  of radius r; nothing is claimed about convergence inside that ball.
* ``none``: no region is certified and no attractor's set is proven.

Of the passed region checks and attractors, the claim is the strongest: one that rests on no
assumption first, then the higher rung, then the larger certified share of X (its lower bound).
It is derived from the checks and the definitions of the region checks and attractors
(:class:`ClaimRegion`, :class:`ClaimAttractor`: plain data the caller passes: this package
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
    each registered with ``converges_from`` naming it), in the order they are tried, with for
    each the term it reports exactly where it proved that link (``link_terms``; None: its pass
    is the link)."""

    name: str
    level_term: str
    area_term: str
    area_lower_term: str
    radius_term: str
    converged_by: tuple[str, ...] = ()
    link_terms: tuple[str | None, ...] = ()


@dataclass(frozen=True)
class ClaimAttractor:
    """A check that proves on its own a set in the region of attraction of a unique, locally
    exponentially stable equilibrium x_e, as the claim reads it: its name, the names of its terms
    that hold the set's share of X and its lower bound, of an upper bound of ||x_e|| and of the
    radius of the ball around the origin that x_e must lie in (the region checks' excluded
    ball: the claim is about the equilibrium the controller was trained for), and the key of its
    details that states the set (present where the set is proven)."""

    name: str
    area_term: str
    area_lower_term: str
    norm_term: str = "equilibrium_norm"
    radius_term: str = "excluded_radius"
    statement_key: str = "attraction_claim"


def _value(check: Check, name: str) -> float | None:
    term = check.terms.get(name)
    return None if term is None else term.value


def stability_claim(checks: Mapping[str, Check], regions: Sequence[ClaimRegion],
                    attractors: Sequence[ClaimAttractor] = ()) -> StabilityClaim:
    """The strongest claim ``checks`` prove (module docstring), with ``regions`` the region
    checks in their order (of certificates and reports) and ``attractors`` the checks that prove
    a region of attraction on their own."""
    regions = [d for d in regions if d.name in checks]
    passed = [d for d in regions if checks[d.name].status in PASSED]
    candidates = [_claim_from(d, checks) for d in passed]
    outcomes = [_attracted(a, checks) for a in attractors]
    attracted = [c for c in outcomes if isinstance(c, StabilityClaim)]
    if not candidates and not attracted:
        why = "; ".join([f"{d.name}: {checks[d.name].summary}" for d in regions]
                        + [c for c in outcomes if isinstance(c, str)]) or "no region check was run"
        return StabilityClaim(ClaimLevel.NONE, "nothing is proven about the true closed loop's stability", limit=why)
    best = max(candidates + attracted, key=_strength)
    if not any(best is c for c in attracted):
        return best
    larger = [c for c in candidates if _share(c) > _share(best)]
    why = "; ".join(f"{' + '.join(c.checks)} proves a larger set only {c.level.headline}"
                    + (" under stated assumptions" if c.under_assumptions else "") + f" ({c.limit or c.statement})"
                    for c in larger)
    if not why:
        why = "; ".join(f"{d.name}: {checks[d.name].summary}" for d in regions if d not in passed)
    return StabilityClaim(best.level, best.statement, best.checks, best.area_fraction, best.area_fraction_lower,
                          None, best.under_assumptions, why and f"no larger set: {why}")


def _share(claim: StabilityClaim) -> float:
    return claim.area_fraction_lower if claim.area_fraction_lower is not None else -1.0


def _strength(claim: StabilityClaim):
    """Proven outright first, then the rung, then the certified share of X."""
    return (not claim.under_assumptions, claim.level.rank, _share(claim))


def _attracted(attractor: ClaimAttractor, checks: Mapping[str, Check]) -> StabilityClaim | str | None:
    """The asymptotic claim of a passed attractor whose set is proven around an equilibrium in
    the ball; else why not, where it passed (None where it was not run or did not pass: its
    summary is its own)."""
    found = checks.get(attractor.name)
    if found is None or found.status not in PASSED:
        return None
    lower, norm, radius = (_value(found, t) for t in (attractor.area_lower_term, attractor.norm_term,
                                                        attractor.radius_term))
    if not found.details.get(attractor.statement_key) or lower is None:
        return f"{attractor.name}: it states no set in the region of attraction"
    if norm is None or radius is None or not norm <= radius:
        return f"{attractor.name}: its equilibrium is not proven inside the excluded ball"
    return StabilityClaim(ClaimLevel.ASYMPTOTIC, str(found.details[attractor.statement_key]), (attractor.name,),
                          _value(found, attractor.area_term), lower, None,
                          found.status == Verdict.PASS_UNDER_ASSUMPTIONS)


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
    links = best.link_terms or (None,) * len(best.converged_by)
    for upgrade, link in zip(best.converged_by, links):
        found = checks.get(upgrade)
        if found is None:
            limit = f"the {upgrade} check was not run"
        elif found.status not in PASSED:
            limit = f"{upgrade}: {found.summary}"
        elif _value(found, best.radius_term) != radius:
            limit = f"the {upgrade} check proves convergence from another ball than the {best.name} check's"
        elif link is not None and link not in found.terms:
            limit = f"{upgrade}: {found.summary}"
        else:
            norm = _value(found, "equilibrium_norm")
            statement = (f"every true trajectory starting in {{V <= {said(_value(region, best.level_term), 'exact')}}} "
                         f"(component of the origin) stays in it and converges exponentially to the true closed "
                         f"loop's equilibrium x_e (||x_e|| <= {said(norm, 'upper_bound')}), which is unique nearby and locally "
                         "exponentially stable: this set lies in its region of attraction")
            return StabilityClaim(ClaimLevel.ASYMPTOTIC, statement, (best.name, upgrade), area, lower, None,
                                  assumed or found.status == Verdict.PASS_UNDER_ASSUMPTIONS, "")
    return StabilityClaim(ClaimLevel.PRACTICAL, practical, (best.name,), area, lower, radius, assumed, limit)
