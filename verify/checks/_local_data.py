"""The ``local_data`` check: decrease of V on the true closed loop from data (beyond the paper).

Theorem 2's proof is pointwise: on a cell C, the true Vdot is bounded from a nearby sample
(y_i, v_i, xdot_i) of f and a bound on how fast f can change between the sample and C
(:mod:`verify.bounds._data_decrease`): the scalar L_f (stated by the user: an assumption; or the
interval Jacobian of f's formula on the hull of C and the sample), and, where f's formula is
known, the interval Jacobian of the true closed loop x -> f(x, u*(x)) on that hull, which keeps
the directions. The model f* does not enter. Local distances and local Lipschitz bounds replace
Theorem 2's global delta and L.

Near the origin the margin -Vdot / ||gradV|| shrinks like ||x||, and with it the distance to the
data that the bound tolerates: samples on the closed loop, denser toward the origin, are what it
needs (``coils-refine --data-only`` places them). The check therefore chooses its own excluded
ball: for radii growing from ``excluded_fraction`` half-widths (factors ``local_radius_factors``,
sorted), the cells limiting the certified level are split, lowest V first, until the level is
capped by a cell the data cannot prove even at its centre (listed as needing data), every cell
below it is decided, or the budget is spent; the smallest radius with a certified region is kept. The
region is then built exactly as in the ``grid`` check. Only a bound of f's rate of change is
needed (no formula of f); the formula, where known, gives it on each hull and checks the labels.
A pass writes a proof file, the cells and the dataset row of the sample that proves each
decrease cell, which ``coils-check`` replays from the data and the stated bounds alone
(:mod:`checker._data`).
"""
from __future__ import annotations

import time

import numpy as np
import torch

from coils.data import Dataset
from coils.model import CoILSModel
from coils.systems import System, in_xu
from verify.arithmetic._extract import ModelSpec
from verify.arithmetic._partition import share_lower, volume_lower
from verify.bounds._cells import (DECREASE, EXCLUDED, FAIL, UNKNOWN, ball_inside_box, certified_region,
                                  check_cells, listed_cells, proof_file, proof_record)
from verify.bounds._data_decrease import DataDecreaseBound
from verify.bounds._lipschitz import true_system_lipschitz
from verify.bounds._quotients import stated_bounds_check
from verify.bounds._data_terms import label_check, stated_assumptions
from verify.certificate._numbers import said
from verify.certificate._result import Check, Term
from verify.checks._registry import CheckContext, CheckDefinition, Region, register
from verify.checks._regions import ball_outside_x, region_claims


NAME = "local_data"
TITLE = "Local data-driven check"
TERMS = {
    "L_f": "Lipschitz constant of the true f on X × U",
    "L_f_data_lower": "largest difference quotient of nearby samples: a lower bound of L_f that the data prove",
    "decrease_area_fraction": "share of X where the data prove Vdot < 0",
    "level": "certified level c of {V ≤ c}, from the data",
    "certified_area_fraction_lower": "share of X covered by cells wholly inside the certified set",
    "excluded_radius": "radius of the excluded ball around the origin, chosen by the check",
    "label_mismatch": "largest ‖xdot − f(x, u)‖ over the data: checked against f's formula, or "
                      "stated (label_noise) where f has none",
    "samples_used": "samples inside X × U",
}
#: The proof file's suffix: ``NAME.local_data.proof.npy`` beside the certificate ``NAME.json``.
PROOF_SUFFIX = "proof.npy"


def radius_factors(settings) -> list[float]:
    """``local_radius_factors`` smallest first, in whatever order they were given: each radius
    continues the partition of the one before, which is sound only for a growing ball
    (:func:`verify.bounds._cells.check_cells`), and the first radius that certifies is then the
    smallest."""
    return sorted(settings.local_radius_factors)


def candidate_radii(system: System, settings) -> list[float]:
    """The excluded radii the check may try, smallest first (it stops at the first ball not
    strictly inside X)."""
    base = settings.excluded_fraction * system.half_width
    return [factor * base for factor in radius_factors(settings)]


def _radius_term(settings, radius: float, certified: bool, tried: int) -> Term:
    factors = ", ".join(f"{f:g}" for f in radius_factors(settings)[:tried])
    which = "smallest" if certified else "largest"
    outcome = "for which a region certifies" if certified else "tried; none certifies a region"
    return Term(radius, "exact", f"the {which} of the radii ({factors}) x {settings.excluded_fraction:g} "
                                 f"x half-width of X {outcome}")


def certify_from_data(spec: ModelSpec, system: System, enclose, settings, deadline=None):
    """The cells and the region at the smallest candidate radius with a certified region, else at
    the last radius tried (module docstring); returns ``(cells, region, radius, certified, tried)``.
    One partition serves every radius: each continues the refinement of the one before, a
    smaller ball (:func:`candidate_radii`)."""
    cells = region = None
    tried = 0
    for radius in candidate_radii(system, settings):
        if not ball_inside_box(system.x_lb, system.x_ub, radius):
            break
        cells = check_cells(spec, system, radius, target_level=np.inf, initial=settings.local_initial,
                            max_cells=settings.local_cells(system.state_dim), deadline=deadline, enclosure=enclose,
                            start=cells, stop_when_capped=True)
        region, tried = certified_region(cells, radius), tried + 1
        if region.level > region.inner_level and np.isfinite(region.level):
            return cells, region, radius, True, tried
        if cells.budget_spent:
            break
    return cells, region, radius, False, tried


def local_data_check(model64: CoILSModel, spec: ModelSpec, system: System, data: Dataset, settings,
                     deadline=None, stage=lambda name: None) -> Check:
    start = time.perf_counter()
    refused = ball_outside_x(NAME, system, settings, start, radius_factors(settings)[0])
    if refused is not None:
        return refused
    lf = true_system_lipschitz(system, settings, deadline).bound
    if lf.value is None or not spec.continuous_controller:
        why = "no bound of L_f" if lf.value is None else "the bang-bang controller is discontinuous"
        return Check(NAME, "inconclusive", {"L_f": lf}, f"local data check not applicable: {why}",
                     {}, time.perf_counter() - start)
    inside = in_xu(system, data.x, data.u)
    points = np.hstack([data.x, data.u])[inside]
    labels = label_check(system, data.x[inside], data.u[inside], data.xdot[inside])
    data_lower, contradicted = stated_bounds_check(system, lf, data.x[inside], data.u[inside], data.xdot[inside],
                                                   labels.mismatch, labels.assumed, rows=np.flatnonzero(inside),
                                                   samples=(settings.samples, settings.seed))
    if contradicted or not labels.consistent:  # nothing the cells could prove would stand
        return Check(NAME, "fail", {"L_f": lf, "L_f_data_lower": data_lower, "label_mismatch": labels.term},
                     labels.refusal if not labels.consistent else
                     f"the stated assumptions do not hold for these data: {contradicted}", {},
                     time.perf_counter() - start)
    stage("local_data: cells")
    enclose = DataDecreaseBound(spec, system, points, data.xdot[inside], lf.value, settings.local_neighbours,
                                labels.mismatch)
    cells, region, radius, certified, tried = certify_from_data(spec, system, enclose, settings, deadline)
    decrease = cells.state == DECREASE
    decrease_share = share_lower(volume_lower(cells.lo[decrease], cells.hi[decrease]), system.x_lb, system.x_ub)
    need_data = cells.state == FAIL            # not provable at the centre from these data
    open_cells = need_data | (cells.state == UNKNOWN)
    listed = np.asarray(listed_cells(cells, open_cells)).reshape(-1, 2 * system.state_dim)
    wanted = 0.5 * (listed[:, :system.state_dim] + listed[:, system.state_dim:])
    with torch.no_grad():
        wanted_u = model64.u_star(torch.as_tensor(wanted)).numpy()
    terms = {
        "L_f": lf,
        "L_f_data_lower": data_lower,
        "decrease_area_fraction": Term(decrease_share, "lower_bound",
                                       "area of cells where the data prove Vdot < 0, over the area of X, rounded down"),
        "level": Term(region.level if certified else None, "lower_bound" if certified else "estimate",
                      f"largest certified sublevel set from data (limited by: {_limit(region.limiting)})"),
        "certified_area_fraction_lower": Term(share_lower(region.area_lower, system.x_lb, system.x_ub)
                                              if certified else 0.0, "lower_bound",
                                              "area of cells with V <= c throughout, over the area of X, rounded down"),
        "excluded_radius": _radius_term(settings, radius, certified, tried),
        "label_mismatch": labels.term,
        "samples_used": Term(int(inside.sum()), "exact", "samples inside X x U"),
    }
    share = said(terms["decrease_area_fraction"].value, "lower_bound", percent=True)
    claim = (f"from {enclose.basis}: every true trajectory starting in {{V <= {said(region.level, 'exact')}}} "
             f"stays in it and reaches ||x|| <= {said(radius, 'exact')}; decrease proven on at least {share} of X")
    if certified and cells.budget_spent:  # the claim holds, but a spent budget is never a pass
        status, summary = "inconclusive", f"cell budget spent before every cell was decided; proven so far: {claim}"
    elif certified:
        assumed = stated_assumptions(system, lf, labels)
        status, summary = ("pass_under_assumptions", f"if the stated assumptions hold ({'; '.join(assumed)}): {claim}") \
            if assumed else ("pass", claim)
    else:  # the data refute nothing: more samples where they are wanted may still certify
        status = "inconclusive"
        spent = "; the cell budget was spent" if cells.budget_spent else ""
        summary = (f"not certified from these data: no sublevel set of V around the origin for any excluded "
                   f"radius up to {said(radius, 'exact')} (decrease proven on at least {share} of X); samples on the closed "
                   f"loop (x, u*(x)) in the {int(need_data.sum())} cells the data cannot prove would raise "
                   f"the level{spent}")
    details = {
        "cells": {"decrease": int(decrease.sum()), "unknown": int((cells.state == UNKNOWN).sum()),
                  "need_data": int(need_data.sum()), "excluded": int((cells.state == EXCLUDED).sum())},
        "cells_evaluated": int(cells.cells_evaluated),
        "level_capped_by_data": region.limiting in ("failing cell", "unproven cell"),
        "bound": enclose.basis,
        "data_wanted_at": np.hstack([wanted, wanted_u]).tolist(),
        "unknown_cells": listed.tolist(),
    }
    if status in ("pass", "pass_under_assumptions"):
        proof = proof_file(cells, _proving_rows(cells, enclose, np.flatnonzero(inside)))
        details["proof"] = proof_record(NAME, PROOF_SUFFIX, proof, cells, ("sample",))
        return Check(NAME, status, terms, summary, details, time.perf_counter() - start, {PROOF_SUFFIX: proof})
    return Check(NAME, status, terms, summary, details, time.perf_counter() - start)


def _proving_rows(cells, enclose: DataDecreaseBound, rows: np.ndarray) -> np.ndarray:
    """Per cell, the dataset row of the sample that proves its decrease (-1 where it is not a
    decrease cell): the proof file's ``sample`` column, which ``coils-check`` replays."""
    samples = np.full(len(cells.lo), -1, dtype=np.int64)
    decrease = cells.state == DECREASE
    samples[decrease] = rows[enclose.proving_samples(cells.lo[decrease], cells.hi[decrease])]
    return samples


def _limit(limiting: str) -> str:
    """What caps the level, in the local-data check's words (a ``fail`` cell refutes nothing here)."""
    return "a cell the data cannot prove" if limiting == "failing cell" else limiting


def _run(context: CheckContext) -> Check:
    return local_data_check(context.model64, context.spec, context.system, context.dataset, context.settings,
                            context.deadline, context.stage)


DEFINITION = register(CheckDefinition(
    name=NAME, title=TITLE, run=_run, terms=TERMS,
    claims=region_claims(TITLE, "local-data check, using only the data and bounds of f's rate of change"),
    needs_data=True, cost=20.0, claim_basis=True,
    region=Region(level_term="level", area_term="decrease_area_fraction",
                  set_area_term="certified_area_fraction_lower")))
