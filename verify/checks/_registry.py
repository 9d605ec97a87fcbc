"""The check registry: a check is one registered unit, and everything else reads it.

A :class:`CheckDefinition` holds everything about one check: its name and title, the terms it
reports (each term's label beside the code that computes its value and method), how it runs
(``run(context) -> Check``), the claims it contributes to the report, and what the orchestration
needs to know (does it read the data, how long does it usually take, does it certify a region
that guides refinement). ``certify``, the report, the index, refinement and ``coils-verify``
iterate :func:`registered`; adding a check means writing one module that calls :func:`register`
(and, for its figure, template or index columns, an entry in :mod:`verify.report._presentation`:
checks import nothing of the report). :func:`claim_of` is the stability claim of a certificate's
checks under the registered definitions, as certification writes it and as reading checks it.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Callable, Mapping

from verify.certificate._claim import ClaimAttractor, ClaimRegion, StabilityClaim, stability_claim

if TYPE_CHECKING:
    from coils.data import Dataset
    from coils.model import CoILSModel
    from coils.systems import System
    from verify._settings import VerifySettings
    from verify.arithmetic import ModelSpec
    from verify.certificate import Certificate, Check


@dataclass(frozen=True)
class CheckContext:
    """What a check's ``run`` receives: the float64 model and its export, the system, the data
    (None for checks that read none), the radius r of Theorem 2, the settings, the wall-clock
    deadline (``time.monotonic()`` seconds; a check past it ends inconclusive) and a callback
    that names the stage in progress."""

    model64: "CoILSModel"
    spec: "ModelSpec"
    system: "System"
    dataset: "Dataset | None"
    r: float
    settings: "VerifySettings"
    deadline: float | None = None
    stage: Callable[[str], None] = lambda name: None


@dataclass(frozen=True)
class Claims:
    """Plain-language statements a check contributes to the report: what its result proves and
    what it does not (each a full sentence)."""

    proven: tuple[str, ...] = ()
    not_proven: tuple[str, ...] = ()


@dataclass(frozen=True)
class Region:
    """A check that certifies a sublevel set {V <= c}: which of its terms hold the level and the
    certified share of X, and whether its failing and open cells (``details.failing_cells``,
    ``details.unknown_cells``) guide refinement; for the stability claim, the terms of the set's
    share of X (``set_area_term``, default ``area_term``) and its lower bound, and of the excluded
    ball's radius."""

    level_term: str
    area_term: str
    guides_refinement: bool = True
    area_lower_term: str = "certified_area_fraction_lower"
    radius_term: str = "excluded_radius"
    set_area_term: str | None = None  # the certified set's share of X, where area_term is another area

    @property
    def terms(self) -> tuple[str, ...]:
        """The names of the terms it refers to."""
        return tuple(t for t in (self.level_term, self.area_term, self.area_lower_term, self.radius_term,
                                 self.set_area_term) if t is not None)


@dataclass(frozen=True)
class Attraction:
    """A check that proves, on its own, a set in the region of attraction of a unique, locally
    exponentially stable equilibrium x_e (``stability``'s ellipsoid E): the terms of the set's
    share of X (an estimate) and of its lower bound, of an upper bound of ||x_e|| and of the
    radius of the ball around the origin it must lie in for the claim; where the set is proven,
    the check's ``details["attraction_claim"]`` states it."""

    area_term: str
    area_lower_term: str
    norm_term: str = "equilibrium_norm"
    radius_term: str = "excluded_radius"

    @property
    def terms(self) -> tuple[str, ...]:
        return (self.area_term, self.area_lower_term, self.norm_term, self.radius_term)


@dataclass(frozen=True)
class CheckDefinition:
    """Everything about one check (module docstring).

    Attributes
    ----------
    name, title : str
        Its name in certificates and on the command line, and its heading in the report.
    run : callable
        ``run(context: CheckContext) -> Check``.
    terms : mapping
        Every term it may report, name -> label (what the number is; its method is recorded with
        its value).
    claims : callable
        ``claims(certificate, check) -> Claims`` for the report's "proven / not proven" lists.
    needs_data : bool
        Whether ``run`` reads the dataset.
    cost : float
        Its usual seconds on a bundled model (measured: bench/RESULTS.md): on a cluster the
        checks are submitted longest first, so that the scheduler balances them over the workers.
    requires_formula : bool
        Only sound where f has a component form (the verifier's interval arithmetic bounds f).
    region : Region or None
        Its terms must be among ``terms``.
    print_terms : bool
        ``coils-verify`` prints every term of it, not only its status line.
    claim_basis : bool
        The stability claim may rest on it, so ``coils-verify`` requires it by default (among
        the checks that apply: those that use f's formula where it is known, the others where
        it is not).
    converges_from : str or None
        The region check whose "reaches the excluded ball" this check turns into convergence
        to a proven, locally exponentially stable equilibrium when both pass on the same ball
        (checked where the claim is computed, :func:`claim_regions`: it may be registered later).
    link_term : str or None
        Where it converges from a region check: the term it reports exactly where it proved that
        link (absent: its own result stands, the link is not proven); None: its pass is the link.
    attraction : Attraction or None
        It proves a region of attraction on its own: a rung of the stability claim where no
        region check's set does better. Its terms must be among ``terms``.
    """

    name: str
    title: str
    run: Callable[[CheckContext], "Check"]
    terms: Mapping[str, str]
    claims: Callable[["Certificate", "Check"], Claims]
    needs_data: bool = False
    cost: float = 1.0
    requires_formula: bool = False
    region: Region | None = None
    print_terms: bool = False
    claim_basis: bool = False
    converges_from: str | None = None
    link_term: str | None = None
    attraction: Attraction | None = None


_REGISTRY: dict[str, CheckDefinition] = {}


def register(definition: CheckDefinition) -> CheckDefinition:
    """Add a check to the registry (after those registered before it); its name must be new and
    its region's terms among its terms (ValueError)."""
    if definition.name in _REGISTRY:
        raise ValueError(f"a check named {definition.name!r} is already registered")
    for part, named in (("region", definition.region), ("attraction", definition.attraction)):
        unknown = [t for t in (named.terms if named else ()) if t not in definition.terms]
        if unknown:
            raise ValueError(f"check {definition.name!r}: its {part} names terms it does not report: "
                             f"{', '.join(unknown)}")
    _REGISTRY[definition.name] = definition
    return definition


def unregister(name: str) -> None:
    """Remove a check from the registry (tests add toy checks and remove them again)."""
    del _REGISTRY[name]


def registered() -> tuple[CheckDefinition, ...]:
    """Every registered check, in registration order (the order of certificates and reports)."""
    return tuple(_REGISTRY.values())


def names() -> tuple[str, ...]:
    return tuple(_REGISTRY)


def definition(name: str) -> CheckDefinition | None:
    """The registered check ``name``, or None (a certificate may hold checks of another version)."""
    return _REGISTRY.get(name)


def region_checks() -> tuple[CheckDefinition, ...]:
    """The registered checks that certify a sublevel set of V."""
    return tuple(d for d in _REGISTRY.values() if d.region is not None)


def stability_basis(checks, formula_known: bool) -> tuple[str, ...]:
    """Of ``checks``, those the stability claim rests on: the ``claim_basis`` checks that use
    f's formula where it is known, the others where it is not."""
    return tuple(name for name in checks if (found := _REGISTRY.get(name)) is not None and found.claim_basis
                 and found.requires_formula == formula_known)


def label(check: str, term: str) -> str:
    """The label of ``term`` of ``check`` ("" where the check or the term is unknown)."""
    found = _REGISTRY.get(check)
    return "" if found is None else found.terms.get(term, "")


def claim_regions() -> tuple[ClaimRegion, ...]:
    """The registered region checks as the stability claim reads them
    (:class:`verify.certificate.ClaimRegion`), each with the checks that converge from it.

    Raises ValueError where a check's ``converges_from`` names no registered region check.
    """
    regions = {d.name for d in region_checks()}
    dangling = [f"{d.name} -> {d.converges_from}" for d in _REGISTRY.values()
                if d.converges_from is not None and d.converges_from not in regions]
    if dangling:
        raise ValueError(f"converges_from names no registered region check: {', '.join(dangling)}")

    def upgrades(d: CheckDefinition) -> list[CheckDefinition]:
        return [u for u in _REGISTRY.values() if u.converges_from == d.name]

    return tuple(ClaimRegion(d.name, d.region.level_term, d.region.set_area_term or d.region.area_term,
                             d.region.area_lower_term, d.region.radius_term,
                             tuple(u.name for u in upgrades(d)), tuple(u.link_term for u in upgrades(d)))
                 for d in region_checks())


def claim_attractors() -> tuple[ClaimAttractor, ...]:
    """The registered checks that prove a region of attraction on their own, as the stability
    claim reads them (:class:`verify.certificate.ClaimAttractor`)."""
    return tuple(ClaimAttractor(d.name, d.attraction.area_term, d.attraction.area_lower_term, d.attraction.norm_term,
                                d.attraction.radius_term)
                 for d in _REGISTRY.values() if d.attraction is not None)


def claim_of(checks: Mapping[str, "Check"]) -> StabilityClaim:
    """The stability claim ``checks`` prove under the registered definitions: what certification
    writes, and what :meth:`verify.certificate.Certificate.from_json` compares on reading."""
    return stability_claim(checks, claim_regions(), claim_attractors())
