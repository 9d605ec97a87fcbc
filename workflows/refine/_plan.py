"""Plan a refinement round: its budgets, whether it fine-tunes or reshapes V, where it samples."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

from coils.errors import InputError
from coils.reshape import ReshapeConfig
from verify import checks as registry
from verify.certificate import Certificate, Verdict, combine_status


@dataclass(frozen=True)
class RefineSettings:
    """Budgets of :func:`workflows.refine.refine` (recorded in ``refine.json``)."""

    rounds: int = 5
    samples_per_round: int = 20_000
    epochs: int = 3
    lr: float = 1e-3
    control_jitter: float = 0.02
    budget_seconds: float = 900.0
    seed: int = 0
    data_only: bool = False
    measure: bool = False
    reshape_steps: int = ReshapeConfig().steps

    def __post_init__(self) -> None:
        if self.rounds < 0 or self.samples_per_round < 2 or self.epochs < 1 or self.reshape_steps < 0:
            raise InputError("rounds and reshaping steps must be >= 0, samples per round >= 2 and epochs >= 1")
        if not (self.lr > 0 and self.control_jitter >= 0 and self.budget_seconds > 0):
            raise InputError("lr and the time budget must be positive, the control jitter >= 0")


def guiding_checks() -> tuple[str, ...]:
    """The registered region checks whose failing and open cells guide the sampling."""
    return tuple(d.name for d in registry.region_checks() if d.region.guides_refinement)


def default_required(sound_bounds_of_f: bool, data_only: bool = False) -> list[str]:
    """The guiding checks that apply: those that need f's formula only where it has one; with
    ``data_only`` (the model is kept) only those that read the data, the others cannot change."""
    return [name for name in guiding_checks() if (sound_bounds_of_f or not registry.definition(name).requires_formula)
            and (registry.definition(name).needs_data or not data_only)]


def guiding_cells(certificate: Certificate, required: Sequence[str]) -> np.ndarray:
    """Boxes ``[*lo, *hi]`` listed as failing or unproven by the failed required guiding checks."""
    rows = []
    for name in required:
        check = certificate.checks.get(name)
        if name in guiding_checks() and check is not None and check.status != Verdict.PASS:
            rows += list(check.details.get("failing_cells") or []) + list(check.details.get("unknown_cells") or [])
    return np.asarray(rows, dtype=np.float64)


def finished(certificate: Certificate, required: Sequence[str], settings: RefineSettings) -> bool:
    """Whether refinement stops: every required check passes (outright, or under the system's
    stated assumptions, which no sample can remove), and with ``data_only`` none of their levels
    is capped by cells that need data (more samples would still enlarge the set)."""
    if combine_status(certificate.checks[name].status for name in required) not in (
            Verdict.PASS, Verdict.PASS_UNDER_ASSUMPTIONS):
        return False
    return not settings.data_only or not any(certificate.checks[name].details.get("level_capped_by_data")
                                             for name in required)


@dataclass(frozen=True)
class RoundPlan:
    """What one round does: ``reshape`` V, ``fine_tune`` all networks, or neither (data only),
    and how many of its samples lie on the closed loop (``u = u*(x)`` exactly, for reshaping)."""

    reshape: bool
    fine_tune: bool
    on_loop: int


def plan_round(best: Certificate, required: Sequence[str], previous_fine_tuned: bool,
               settings: RefineSettings) -> RoundPlan:
    """Reshape V once the required region checks of the true system pass, and right after a
    fine-tuning round that left one failing (so that while it fails the rounds alternate);
    otherwise fine-tune. ``data_only`` does neither (the round only adds data); ``reshape_steps = 0``
    never reshapes."""
    if settings.data_only:
        return RoundPlan(False, False, 0)
    formula_checks = [name for name in required if name in guiding_checks()
                      and registry.definition(name).requires_formula]
    certified = bool(formula_checks) and all(best.checks[name].status == Verdict.PASS for name in formula_checks)
    reshape = (settings.reshape_steps > 0
               and (certified or (previous_fine_tuned and bool(formula_checks))))
    fine_tune = not certified and not reshape
    return RoundPlan(reshape, fine_tune, settings.samples_per_round // 2 if reshape else 0)
