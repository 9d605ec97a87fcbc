"""The check registry: a check is one registered unit, and everything else reads it.

A :class:`CheckDefinition` holds everything about one check: its name and title, the terms it
reports (each term's label beside the code that computes its value and method), how it runs
(``run(context) -> Check``), the claims it contributes to the report, its figure, the index
columns it fills, and what the orchestration needs to know (does it read the data, may it run
how long does it usually take, does it certify a region that guides refinement). ``certify``, the
report, the index, refinement and ``coils-verify`` iterate :func:`registered`; adding a check
means writing one module that calls :func:`register`.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Callable, Mapping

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
class Figure:
    """A check's figure in the report.

    ``draw(inputs)`` returns a matplotlib figure or None (see :class:`verify.report.FigureInputs`).
    ``planar`` figures are drawn from the model in a plane of X: X itself for two states, with
    ``caption``; from three states on each default 2-D slice through the origin
    (:mod:`verify.report._slices`), one figure per slice, with ``slice_caption`` (what the figure
    shows on a slice; default ``caption``) led by which slice it is and followed by what a slice
    leaves out (:meth:`verify.report._slices.Slice.caption`).
    """

    name: str
    caption: str
    missing: str
    draw: Callable[[Any], Any]
    planar: bool = True
    slice_caption: str | None = None


@dataclass(frozen=True)
class Region:
    """A check that certifies a sublevel set {V <= c}: which of its terms hold the level and the
    certified share of X, the line style of its level in the figure of V, and whether its failing
    and open cells (``details.failing_cells``, ``details.unknown_cells``) guide refinement; for
    the stability claim, the terms of the set's share of X (``set_area_term``, default
    ``area_term``) and its lower bound, and of the excluded ball's radius."""

    level_term: str
    area_term: str
    line_style: str = "solid"
    guides_refinement: bool = True
    area_lower_term: str = "certified_area_fraction_lower"
    radius_term: str = "excluded_radius"
    set_area_term: str | None = None  # the certified set's share of X, where area_term is another area


@dataclass(frozen=True)
class IndexColumn:
    """A column of ``reports/index.html`` filled from one term of a check.

    ``table`` is ``systems`` (one row per system), ``refinement`` (before and after
    ``coils-refine``) or ``both``.
    """

    key: str
    header: str
    term: str
    note: str = ""
    percent: bool = False
    table: str = "systems"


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
    figure : Figure or None
    template : str or None
        A partial template (under ``verify/report/templates/``) shown in its section, with the
        mapping ``view(certificate)`` as ``view``.
    needs_data : bool
        Whether ``run`` reads the dataset.
    cost : float
        Its usual seconds on a bundled model (measured: bench/RESULTS.md): on a cluster the
        checks are submitted longest first, so that the scheduler balances them over the workers.
    requires_formula : bool
        Only sound where f has a component form (the verifier's interval arithmetic bounds f).
    region : Region or None
    index_columns : tuple of IndexColumn
    print_terms : bool
        ``coils-verify`` prints every term of it, not only its status line.
    claim_basis : bool
        The stability claim may rest on it, so ``coils-verify`` requires it by default (among
        the checks that apply: those that use f's formula where it is known, the others where
        it is not).
    converges_from : str or None
        The region check whose "reaches the excluded ball" this check turns into convergence
        to a proven, locally exponentially stable equilibrium when both pass on the same ball.
    """

    name: str
    title: str
    run: Callable[[CheckContext], "Check"]
    terms: Mapping[str, str]
    claims: Callable[["Certificate", "Check"], Claims]
    figure: Figure | None = None
    template: str | None = None
    view: Callable[["Certificate"], Mapping[str, Any]] | None = None
    needs_data: bool = False
    cost: float = 1.0
    requires_formula: bool = False
    region: Region | None = None
    index_columns: tuple[IndexColumn, ...] = field(default_factory=tuple)
    print_terms: bool = False
    claim_basis: bool = False
    converges_from: str | None = None


_REGISTRY: dict[str, CheckDefinition] = {}


def register(definition: CheckDefinition) -> CheckDefinition:
    """Add a check to the registry (after those registered before it); its name must be new."""
    if definition.name in _REGISTRY:
        raise ValueError(f"a check named {definition.name!r} is already registered")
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
