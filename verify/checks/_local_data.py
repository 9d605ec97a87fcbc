"""The ``local_data`` check: decrease of V on the true closed loop from data (beyond the paper).

Theorem 2's proof is pointwise. For x in a cell C, with z = (x, u*(x)) and a sample
z_i = (y_i, v_i) with known xdot_i = f(z_i),

    ||f(z) - f*(z)|| <= ||xdot_i - f*(z_i)|| + (L_f(H) + L_f*(H)) ||z - z_i||,

where L_f*(H) bounds the Jacobian of f* on a box H containing the segment [z, z_i] (here: the
hull of the cell's graph box C x u*(C) and the sample), and L_f(H) that of f: the interval
Jacobian of f's formula on H where there is one (near the origin far below the global bound),
else the global L_f (stated by the user: an assumption). Hence

    Vdot(x) = gradV^T f*(z) + gradV^T (f - f*)(z)
            <= max_C gradV^T f*(x, u*(x)) + max_C ||gradV|| min_i [e_i + (L_f(H_i) + L_f*(H_i)) max_z ||z - z_i||],

all terms enclosed rigorously over C (interval jets), the minimum taken over the k samples
nearest the graph box, each e_i bounded by enclosing f*(z_i) in interval arithmetic. Local
distances, local Lipschitz bounds and the nearest samples' errors replace the global delta, L
and e of Theorem 2. The certified region is then built exactly as
in the ``grid`` check. Only an L_f bound of the true system is needed (no formula of f); the
formula, where known, only tightens L_f locally.
"""
from __future__ import annotations

import time

import numpy as np
import torch
from scipy.spatial import cKDTree

from coils.data import Dataset
from coils.model import CoILSModel
from coils.systems import System
from verify.bounds import _enclosures as enc
from verify.arithmetic._extract import ModelSpec
from verify.bounds._cells import LISTED_CELLS, DECREASE, EXCLUDED, UNKNOWN, certified_region, check_cells, listed_cells
from verify.arithmetic._interval import Interval, round_up
from verify.bounds._lipschitz import true_lipschitz_on_boxes, true_system_lipschitz
from verify.bounds._domain_lipschitz import interval_spectral_norm_bound
from verify.bounds._data_terms import label_check, sample_error_bounds
from verify.certificate._result import Check, Term
from verify.checks._registry import CheckContext, CheckDefinition, Figure, IndexColumn, Region, register
from verify.checks._regions import ball_outside_x, excluded_term, portrait, region_claims


NAME = "local_data"
TITLE = "Local data-driven check"
TERMS = {
    "L_f": "Lipschitz constant of the true f on X × U",
    "decrease_area_fraction": "share of X where the data prove Vdot < 0",
    "r_local": "radius outside which the data prove Vdot < 0 everywhere",
    "level": "certified level c of {V ≤ c}, from the data",
    "certified_area_fraction_lower": "share of X covered by cells wholly inside the certified set",
    "excluded_radius": "radius of the excluded ball around the origin",
    "label_mismatch": "largest ‖xdot − f(x, u)‖ over the data: the labels checked against f's formula",
    "samples_used": "samples inside X × U",
    "samples_enclosed": "samples whose error was bounded in interval arithmetic (the cells' nearest)",
}


def local_enclosure(spec: ModelSpec, points: np.ndarray, errors: "SampleErrorBounds", lf: float, k: int,
                    local_lf=None):
    """``(lo, hi) -> (V, upper bound of the true Vdot, None)`` over boxes, from data; ``local_lf``
    (:func:`true_lipschitz_on_boxes`, or None) bounds L_f on each hull, else the global ``lf``."""
    n = spec.state_dim
    tree = cKDTree(points)

    def enclose(lo: np.ndarray, hi: np.ndarray):
        x2 = enc.variables(lo, hi, 2)
        v2 = enc.lyapunov(spec, x2)
        grad = enc.components(enc.gradient(v2, n))
        u = enc.controller(spec, enc.first_order(x2))
        f_star = enc.components(enc.projected(spec, x2, v2=v2))  # the closed loop u = u*(x)
        model_decrease = grad[0] * f_star[0]
        for g_i, f_i in zip(grad[1:], f_star[1:]):
            model_decrease = model_decrease + g_i * f_i
        grad_norm = round_up(np.sqrt(sum(np.maximum(np.abs(g.val.lo), np.abs(g.val.hi))[:, 0] ** 2 for g in grad)))
        box_lo = np.hstack([lo, u.val.lo])
        box_hi = np.hstack([hi, u.val.hi])
        _, index = tree.query(0.5 * (box_lo + box_hi), k=k)
        index = index.reshape(len(lo), -1)
        samples = points[index]                                      # (B, k, n + m)
        hull_lo = np.minimum(box_lo, samples.min(1))
        hull_hi = np.maximum(box_hi, samples.max(1))
        hx, hu = enc.split_variables(hull_lo, hull_hi, n, order=2)
        lipschitz = interval_spectral_norm_bound(enc.projected(spec, hx, hu).grad)  # L_f* on the hull
        true_lf = lf if local_lf is None else np.minimum(lf, local_lf(hull_lo, hull_hi))  # L_f there
        far = np.sqrt((np.maximum(np.abs(box_lo[:, None, :] - samples),
                                  np.abs(box_hi[:, None, :] - samples)) ** 2).sum(-1))
        error_bound = (errors[index] + round_up(true_lf + lipschitz)[:, None] * far).min(1)
        bound = round_up(model_decrease.val.hi[:, 0] + round_up(grad_norm * round_up(error_bound * (1 + 1e-12))))
        return v2.val, Interval(np.full_like(bound, -np.inf), bound)[:, None], None

    return enclose


class SampleErrorBounds:
    """Upper bounds of ``||xdot_i - f*(z_i)||`` (:func:`verify.bounds._data_terms.sample_error_bounds`),
    computed on first use: the cells query the nearest samples only, a fraction of the data."""

    def __init__(self, spec: ModelSpec, points: np.ndarray, xdot: np.ndarray, mismatch: float = 0.0) -> None:
        self._spec, self._points, self._xdot, self._mismatch = spec, points, xdot, mismatch
        self._bounds = np.zeros(len(points))
        self._known = np.zeros(len(points), dtype=bool)

    def __getitem__(self, index: np.ndarray) -> np.ndarray:
        missing = np.unique(index[~self._known[index]])
        if missing.size:
            n = self._spec.state_dim
            z = self._points[missing]
            bounds = sample_error_bounds(self._spec, z[:, :n], z[:, n:], self._xdot[missing])
            self._bounds[missing] = round_up(bounds + self._mismatch)  # the label's own error, if any
            self._known[missing] = True
        return self._bounds[index]

    @property
    def computed(self) -> int:
        return int(self._known.sum())


def local_data_check(model64: CoILSModel, spec: ModelSpec, system: System, data: Dataset, settings,
                     deadline=None, stage=lambda name: None) -> Check:
    start = time.perf_counter()
    hw = system.half_width
    excluded = settings.excluded_fraction * hw
    refused = ball_outside_x(NAME, system, settings, start)
    if refused is not None:
        return refused
    lf = true_system_lipschitz(system, settings, deadline).bound
    if lf.value is None or not spec.continuous_controller:
        why = "no bound of L_f" if lf.value is None else "the bang-bang controller is discontinuous"
        return Check(NAME, "inconclusive", {"L_f": lf}, f"local data check not applicable: {why}",
                     {}, time.perf_counter() - start)
    inside = (np.all((data.x >= system.x_lb) & (data.x <= system.x_ub), axis=1)
              & np.all(np.abs(data.u) <= np.asarray(system.u_lim), axis=1))
    points = np.hstack([data.x, data.u])[inside]
    labels = label_check(system, data.x[inside], data.u[inside], data.xdot[inside])
    errors = SampleErrorBounds(spec, points, data.xdot[inside], labels.mismatch)
    stage("local_data: cells")
    enclose = local_enclosure(spec, points, errors, lf.value, settings.local_neighbours, true_lipschitz_on_boxes(system))
    cells = check_cells(spec, system, excluded, target_level=np.inf, initial=settings.local_initial,
                        max_cells=settings.local_max_cells, deadline=deadline, enclosure=enclose,
                        largest_first=True)
    region = certified_region(cells, excluded)
    certified = region.level > region.inner_level and np.isfinite(region.level)
    area = np.prod(cells.hi - cells.lo, axis=1)
    x_area = float(np.prod(np.subtract(system.x_ub, system.x_lb)))
    decrease = cells.state == DECREASE
    open_cells = (cells.state != DECREASE) & (cells.state != EXCLUDED)
    far = np.sqrt((np.maximum(np.abs(cells.lo), np.abs(cells.hi)) ** 2).sum(1))
    r_local = float(round_up(far[open_cells].max())) if open_cells.any() else excluded
    listed = np.asarray(listed_cells(cells, open_cells, largest_first=True)).reshape(-1, 2 * system.state_dim)
    wanted = 0.5 * (listed[:, :system.state_dim] + listed[:, system.state_dim:])
    with torch.no_grad():
        wanted_u = model64.u_star(torch.as_tensor(wanted)).numpy()
    terms = {
        "L_f": lf,
        "decrease_area_fraction": Term(float(area[decrease].sum()) / x_area, "lower_bound",
                                       "area of cells where the data prove Vdot < 0, over the area of X"),
        "r_local": Term(r_local if r_local < np.inf else None, "upper_bound",
                        "radius outside which the data prove Vdot < 0 on every cell"),
        "level": Term(region.level if certified else None, "lower_bound" if certified else "estimate",
                      f"largest certified sublevel set from data (limited by: {region.limiting})"),
        "certified_area_fraction_lower": Term(region.area_lower / x_area if certified else 0.0, "lower_bound",
                                              "area of cells with V <= c throughout, over the area of X"),
        "excluded_radius": excluded_term(settings, excluded),
        "label_mismatch": labels.term,
        "samples_used": Term(int(inside.sum()), "exact", "samples inside X x U"),
        "samples_enclosed": Term(errors.computed, "exact",
                                 "samples whose error was bounded by interval arithmetic (the cells' nearest)"),
    }
    share = 100 * float(area[decrease].sum()) / x_area
    claim = (f"from the data and L_f alone: every true trajectory starting in {{V <= {region.level:.4g}}} "
             f"stays in it and reaches ||x|| <= {excluded:.3g}; decrease proven on {share:.1f}% of X")
    if certified and cells.budget_spent:  # the claim holds, but a spent budget is never a pass
        status, summary = "inconclusive", f"cell budget spent before every cell was decided; proven so far: {claim}"
    elif certified:
        assumed = [name for name, term in (("L_f", lf), ("label_mismatch", labels.term)) if term.kind == "assumption"]
        status, summary = ("pass_under_assumptions", f"if the stated assumptions ({', '.join(assumed)}) hold: {claim}") \
            if assumed else ("pass", claim)
    else:
        status = "inconclusive" if cells.budget_spent else "fail"
        summary = (f"the data prove decrease on {share:.1f}% of X, but no sublevel set of V around the origin; "
                   f"samples along (x, u*(x)) in the {int(open_cells.sum())} open cells would shrink the gap")
    if not labels.consistent:
        status, summary = "fail", (f"the data labels differ from the formula of f by up to {labels.mismatch:.4g}, "
                                   "beyond rounding: they are not samples of this system")
    details = {
        "cells": {"decrease": int(decrease.sum()), "unknown": int((cells.state == UNKNOWN).sum()),
                  "excluded": int((cells.state == EXCLUDED).sum())},
        "data_wanted_at": np.hstack([wanted, wanted_u]).tolist(),
        "unknown_cells": listed.tolist(),
    }
    return Check(NAME, status, terms, summary, details, time.perf_counter() - start)


def _run(context: CheckContext) -> Check:
    return local_data_check(context.model64, context.spec, context.system, context.dataset, context.settings,
                            context.deadline, context.stage)


DEFINITION = register(CheckDefinition(
    name=NAME, title=TITLE, run=_run, terms=TERMS,
    claims=region_claims(TITLE, "local-data check, using only the data and the bound on L_f"),
    figure=Figure("local_data", "Region certified from the data and the L_f bound alone: green, the certified "
                  f"sublevel set; orange, cells the data leave open (the certificate lists at most {LISTED_CELLS}, "
                  "largest first); purple crosses, where new samples (x, u*(x)) would help most; dashed blue, the "
                  "simulated basin (an estimate).",
                  "Local-data figure not drawn (it needs a two-state system and the model file).",
                  portrait(NAME, "True closed loop: region certified from data (local-data check)")),
    needs_data=True, second_process=True, claim_basis=True,
    region=Region(level_term="level", area_term="decrease_area_fraction", line_style="dashed",
                  set_area_term="certified_area_fraction_lower"),
    index_columns=(IndexColumn("local_area", "local_data decrease area", "decrease_area_fraction", percent=True,
                               table="refinement"),)))
