"""The ``theorem2`` check: every term of Theorem 2 with its kind and method, and r_star (docs/design.md section 6)."""
from __future__ import annotations

import dataclasses
import math
import time
from typing import Callable, Sequence

from coils.data import Dataset
from coils.model import CoILSModel
from coils.systems import System
from verify.arithmetic._interval import round_up
from verify.bounds._data_terms import (data_density, data_error, label_check, sample_error_bounds, sample_errors,
                                      stated_assumptions)
from verify.bounds._enclosures import controller_bounds
from verify.arithmetic._extract import ModelSpec
from verify.bounds._gradient import gradient_floor, gradient_norm_partition
from verify.bounds._lipschitz import controller_lipschitz, projected_model_lipschitz, true_system_lipschitz
from verify.bounds._quotients import stated_bounds_check
from verify.arithmetic._partition import meets_outside_ball
from verify.certificate._numbers import said, sentence
from verify.certificate._result import Check, Term, Verdict
from verify.checks._registry import CheckContext, CheckDefinition, Claims, register
from verify.bounds._condition import candidate_radii, condition

Stage = Callable[[str], None]
NAME = "theorem2"
#: Why M_r and L_f* were left on their initial grids (see :func:`theorem2_check`).
HOPELESS = "the condition fails at every radius even with sampled values"
UNAVAILABLE = "a term of the condition is unavailable"
TERMS = {
    "r": "radius of the excluded ball N_r",
    "L_f": "Lipschitz constant of the true f on X × U",
    "L_f_sampled": "largest sampled Jacobian norm of f (below any bound)",
    "L_f_data_lower": "largest difference quotient of nearby samples: a lower bound of L_f that the data prove",
    "L_f_star": "Lipschitz constant of f* on {‖x‖ ≥ r − δ} × U",
    "L_f_star_sampled": "largest sampled Jacobian norm of f*",
    "L_u": "Lipschitz constant of the controller u* on X (inflates δ)",
    "L_u_sampled": "largest sampled Jacobian norm of u*",
    "delta": "δ: sup over X of the distance from (x, u*(x)) to the nearest sample",
    "delta_grid": "largest distance at the grid centres",
    "e": "max over the data of ‖f(y, v) − f*(y, v)‖ (not an MSE)",
    "e_p99": "99th percentile of the data error",
    "label_mismatch": "largest ‖xdot − f(x, u)‖ over the data: checked against f's formula, or "
                      "stated (label_noise) where f has none",
    "M_r": "sup of ‖∇V‖ over X \\ N_r",
    "M_r_sampled": "largest sampled ‖∇V‖ outside N_r",
    "lhs": "left-hand side (L_f + L_f*) δ + e",
    "rhs": "right-hand side α eps_pd r² / M_r",
    "ratio": "LHS / RHS (the condition needs < 1)",
    "r_star": "smallest radius for which the condition is proven",
    "grad_V_norm_min": "min of ‖∇V‖ outside N_r (Theorem 1 needs ≥ √eps_proj)",
    "lhs_with_sampled_values": "LHS with the sampled values of L_f, L_f*, δ and e",
}


def theorem2_check(model64: CoILSModel, spec: ModelSpec, system: System, data: Dataset, r: float,
                   settings, deadline: float | None = None, stage: Stage = lambda name: None,
                   always_refine: bool = False) -> Check:
    """Evaluate Theorem 2's condition at ``r`` and find r_star (docs/design.md section 6).

    e is bounded (interval arithmetic at every sample), M_r and L_f* are refined, and the floor
    checked, only where the condition could still hold with the sampled values, e among them
    (the float64 errors of ``model64`` at the samples; docs/checks.md); ``always_refine`` does all
    of it whatever the sampled values say (the baseline of ``bench/theorem2.py``)."""
    start = time.perf_counter()
    n = system.state_dim
    stage("L_f (true system)")
    lf = true_system_lipschitz(system, settings, deadline)
    stage("L_u (controller)")
    lu = controller_lipschitz(spec, system, settings, deadline)
    stage("delta (data density)")
    if lu.bound.value is None:
        density = None
        delta = Term(None, "estimate", "not applicable: u* is discontinuous, no Lipschitz inflation")
    else:
        density = data_density(system.x_lb, system.x_ub, system.u_lim, data.x, data.u,
                               lambda p: controller_bounds(spec, p), lu.bound.value, settings.density_cells)
        delta = density.delta
    stage("labels")
    labels = label_check(system, data.x, data.u, data.xdot)
    data_lower, contradicted = stated_bounds_check(system, lf.bound, data.x, data.u, data.xdot, labels.mismatch,
                                                   labels.assumed, samples=(settings.samples, settings.seed))
    plus = ", plus each label's error bound (label_mismatch, an assumption)" if labels.assumed else ""
    sampled_err = data_error(sample_errors(model64, data.x, data.u, data.xdot) + labels.mismatch, data.x, data.u,
                             plus, sound=False)
    radii = candidate_radii(r, system.half_width, settings.r_candidates)
    delta_value = 0.0 if delta.value is None else delta.value
    optimistic_delta = density.grid_max if density else delta

    def partitions(budgets):
        stage("M_r (gradient bound)")
        gradients = gradient_norm_partition(spec, system, float(radii[0]), budgets, deadline)
        stage("L_f* (projected model)")
        return gradients, projected_model_lipschitz(spec, system, max(r - delta_value, 0.0), budgets, deadline)

    def terms_at(radius: float, sampled: bool = False) -> tuple[Term, Term]:
        """M_r and L_f* outside N_radius: their bounds, or (``sampled``) their sampled values."""
        mask = meets_outside_ball(gradients.lo, gradients.hi, n, radius)
        m_r = (Term(gradients.lower_estimate_outside_ball(n, radius), "estimate", "sampled") if sampled
               else Term(gradients.upper_bound(mask), "upper_bound",
                         f"max of ||gradV|| enclosures over {int(mask.sum())} boxes meeting X minus N_r (order-2 jets)"
                         + refinement))
        if lfs.partition is None:
            return m_r, lfs.sampled if sampled else lfs.bound
        inner = max(radius - delta_value, 0.0)
        if sampled:
            return m_r, Term(lfs.partition.lower_estimate_outside_ball(n, inner), "estimate", "sampled")
        fmask = meets_outside_ball(lfs.partition.lo, lfs.partition.hi, n, inner)
        return m_r, Term(lfs.partition.upper_bound(fmask), lfs.bound.kind, lfs.bound.method + refinement)

    def optimistic_at(radius: float, m_r: Term, lfs_r: Term):
        """The condition with sampled values where there are: none is above the supremum its bound bounds."""
        return condition(_or(lf.sampled, lf.bound), lfs_r, optimistic_delta, sampled_err.e, m_r, spec.alpha,
                         spec.eps_pd, radius)

    # The bounds' initial grids first. The condition is monotone in every term, so where it fails at every
    # radius even with the sampled values (values in the region at each radius, so never above the suprema that
    # the bounds bound, and e's float64 values at the samples), no bound of e and no refinement of M_r or L_f*
    # can establish it.
    gradients, lfs = partitions(initial_grids_only(settings))
    optimistic_rows = [optimistic_at(float(radius), *terms_at(float(radius), sampled=True)) for radius in radii]
    left_coarse = "" if always_refine or any(row.holds for row in optimistic_rows) else (
        UNAVAILABLE if any(row.missing for row in optimistic_rows) else HOPELESS)
    refinement = f"; initial grid only: {left_coarse}" if left_coarse else ""
    if left_coarse:
        err = dataclasses.replace(sampled_err, e=dataclasses.replace(
            sampled_err.e, method=f"{sampled_err.e.method}; not bounded: {left_coarse}"))
    else:
        stage("e (data error)")
        err = data_error(round_up(sample_error_bounds(spec, data.x, data.u, data.xdot) + labels.mismatch), data.x,
                         data.u, plus)
        gradients, lfs = partitions(settings)

    rows = []
    for radius in radii:
        m_r, lfs_r = terms_at(float(radius))
        result = condition(lf.bound, lfs_r, delta, err.e, m_r, spec.alpha, spec.eps_pd, float(radius))
        rows.append((float(radius), result, m_r, lfs_r))
    at_r = next(row for row in rows if row[0] == r)
    _, result, m_r, lfs_r = at_r
    if not left_coarse:
        stage("eps_proj floor precondition")
    floor = gradient_floor(spec, system, r, settings, deadline) if not left_coarse else None

    def floor_proven(radius: float) -> bool:
        """Theorem 1's floor precondition on X minus N_radius (the region shrinks as radius grows)."""
        if radius >= r:
            return floor is not None and floor.status == "pass"
        return gradient_floor(spec, system, radius, settings, deadline).status == "pass"

    proven = [row[0] for row in rows if row[1].holds and row[1].sound and floor_proven(row[0])]
    r_star = Term(min(proven) if proven else None, "upper_bound" if proven else "estimate",
                  f"smallest of {len(radii)} log-spaced radii up to the half-width of X where the condition "
                  "and the eps_proj floor precondition hold"
                  + ("" if proven else " (none)"))
    gradient_sampled = Term(gradients.lower_estimate_outside_ball(n, r), "estimate",
                            "largest ||gradV|| sampled at box centres outside N_r")
    terms = {
        "r": Term(r, "exact", "radius checked"),
        "L_f": lf.bound, "L_f_sampled": lf.sampled, "L_f_data_lower": data_lower,
        "L_f_star": lfs_r, "L_f_star_sampled": lfs.sampled,
        "L_u": lu.bound, "L_u_sampled": lu.sampled,
        "delta": delta,
        "delta_grid": density.grid_max if density else Term(None, "estimate", "not applicable"),
        "e": err.e, "e_p99": err.p99, "label_mismatch": labels.term,
        "M_r": m_r, "M_r_sampled": gradient_sampled,
        "lhs": result.lhs, "rhs": result.rhs,
        "ratio": Term(result.ratio, "estimate" if not result.sound else "upper_bound", "lhs / rhs"),
        "r_star": r_star,
    }
    optimistic = optimistic_at(r, _or(gradient_sampled, m_r), _or(lfs.sampled, lfs_r))
    spent = any(p is not None and not p.converged for p in (lf.partition, lfs.partition, gradients))
    status, summary = _status(result, optimistic, floor, spent, r, labels, contradicted, refined=not left_coarse,
                              assumed=stated_assumptions(system, lf.bound, labels, per_box=False))
    terms["grad_V_norm_min"] = floor.lower if floor is not None else Term(None, "estimate", f"not computed: {left_coarse}")
    terms["lhs_with_sampled_values"] = Term(optimistic.lhs.value, "estimate",
                                            "LHS with sampled L_f, L_f*, delta and e: no bound can be below this")
    details = {
        "radii": [{"r": row[0], "lhs": row[1].lhs.value, "rhs": row[1].rhs.value, "holds": row[1].holds,
                   "M_r": row[2].value, "L_f_star": row[3].value} for row in rows],
        "worst_density_state": list(density.worst_state) if density else None,
        "worst_error_sample": list(err.worst_sample),
        "bounds_refined": not left_coarse,
        "partitions": {"L_f": _partition_info(lf.partition), "L_f_star": _partition_info(lfs.partition),
                       "M_r": _partition_info(gradients)},
    }
    return Check(NAME, status, terms, summary, details, time.perf_counter() - start)


def _status(result, optimistic, floor, budget_spent: bool, r: float, labels,
            contradicted: str | None, refined: bool = True, assumed: Sequence[str] = ()) -> tuple[str, str]:
    """pass only on a sound proof with Theorem 1's floor precondition proven (pass under
    assumptions where it rests on a stated L_f or on labels taken as exact); fail when the labels
    disagree with f's formula or the data contradict a stated bound of f's rate of change
    (``contradicted``: why), or the condition fails even with the sampled (optimistic) values
    or every bound converged; inconclusive when a term is missing or a spent budget leaves the
    question open; ``refined`` false: M_r and L_f* were left coarse because the condition fails
    at every radius even with the sampled values; ``assumed``: the stated assumptions in words."""
    if not labels.consistent:
        return "fail", labels.refusal
    if contradicted:
        return "fail", f"the stated assumptions do not hold for these data: {contradicted}"
    if result.missing:
        return "inconclusive", f"a term of Theorem 2 is unavailable: {result.lhs.method}"
    r_said = said(r, "exact")
    if floor is not None and floor.status == "fail":
        return "fail", (f"Theorem 2 does not apply at r = {r_said}: ||gradV||^2 < eps_proj somewhere outside N_r, "
                        "so the projection does not guarantee the decrease there")
    gap = (f"LHS {said(result.lhs.value, result.lhs.kind)} vs RHS {said(result.rhs.value, result.rhs.kind)}, "
           f"ratio {said(result.ratio, result.lhs.kind)}")
    proven = (f"the true Vdot < 0 on X outside the ball ||x|| <= {r_said}, so every true trajectory that stays "
              "in X reaches that ball")
    floor_pass = floor is not None and floor.status == "pass"
    if result.holds and (result.sound or result.assumed) and floor_pass and (
            labels.assumed or not result.sound):
        return "pass_under_assumptions", (f"Theorem 2's condition holds at r = {r_said} ({gap}) under the stated "
                                          f"assumptions ({'; '.join(assumed)}): if they hold, {proven}")
    if result.holds and result.sound and floor_pass:
        return "pass", f"Theorem 2's condition holds at r = {r_said} ({gap}): {proven}"
    if result.holds:
        why = "estimated terms" if not (result.sound or result.assumed) else "an unproven eps_proj floor precondition"
        return "inconclusive", f"the condition holds at r = {r_said} ({gap}) only with {why} (not a proof)"
    if budget_spent and optimistic.holds:
        return "inconclusive", (f"not established at r = {r_said} ({gap}); a bound did not converge within its "
                                "budget and tighter bounds could still satisfy the condition")
    if not refined:
        return "fail", (f"Theorem 2's condition is not established at r = {r_said}: it fails at every radius tried even "
                        f"with the sampled values (LHS about {said(optimistic.lhs.value, 'estimate')} at r, an estimate), "
                        f"so no sound bound can establish it (M_r and L_f* left on their initial grids: {gap})")
    return "fail", f"Theorem 2's condition is not established at r = {r_said}: {gap}"


def initial_grids_only(settings):
    """``settings`` with the box budgets of M_r and L_f* spent by their initial grids."""
    return dataclasses.replace(settings, max_boxes=1, fstar_max_boxes=1)


def _or(preferred: Term, fallback: Term) -> Term:
    return preferred if preferred.value is not None else fallback


def _partition_info(partition) -> dict | None:
    if partition is None:
        return None
    return {"boxes": int(len(partition.lo)), "converged": bool(partition.converged),
            "time_budget_spent": bool(partition.out_of_time)}


def _run(context: CheckContext) -> Check:
    return theorem2_check(context.model64, context.spec, context.system, context.dataset, context.r, context.settings,
                          context.deadline, context.stage)


def _claims(certificate, check: Check) -> Claims:
    """A pass in the check's own words; otherwise the factor by which the condition fails and
    whether any tighter bound could close the gap."""
    if check.status in (Verdict.PASS, Verdict.PASS_UNDER_ASSUMPTIONS):
        return Claims(proven=(sentence(check.summary),))
    value = lambda name: certificate.value(NAME, name)
    lhs, rhs, ratio, r, e = value("lhs"), value("rhs"), value("ratio"), value("r"), value("e")
    lines = []
    optimistic = value("lhs_with_sampled_values")
    if (check.details.get("bounds_refined") is False and check.status == Verdict.FAIL and optimistic is not None
            and rhs and rhs > 0):
        lines.append(f"Theorem 2's condition (L_f + L_f*) δ + e < α eps_pd r² / M_r is not established at "
                     f"r = {said(r, 'exact')}, and no sound bound can establish it at any radius tried: it fails at every "
                     "one even with the sampled values of L_f, L_f*, δ and M_r, values of these functions in the region, "
                     "never above the suprema that the bounds bound, and e's double-precision value at the samples. "
                     "So e was not bounded and M_r and L_f* were left on their initial grids (sound but not refined, "
                     f"so possibly loose): the computed LHS is about {said(lhs, 'estimate')} (an estimate, with e's "
                     f"double-precision value) and RHS = {said(rhs, 'lower_bound')}. Nothing is proven here about "
                     "true trajectories reaching N_r.")
    elif ratio is not None and lhs is not None and rhs is not None and math.isfinite(ratio) and ratio >= 1:
        lines.append(f"Theorem 2's condition (L_f + L_f*) δ + e < α eps_pd r² / M_r is not established at "
                     f"r = {said(r, 'exact')}: the computed LHS = {said(lhs, 'upper_bound')} is "
                     f"{said(ratio, 'upper_bound')} times the computed RHS = {said(rhs, 'lower_bound')}. Nothing is proven here about true trajectories "
                     "reaching N_r.")
    else:
        lines.append(sentence(check.summary))
    if value("r_star") is None:
        lines.append("No radius checked up to the half-width of X satisfies the condition together with "
                     "Theorem 1's eps_proj floor precondition (r_star: none).")
    m_r, m_r_sampled = value("M_r"), value("M_r_sampled")
    best_rhs = rhs * m_r / m_r_sampled if rhs and m_r and m_r_sampled and m_r_sampled > 0 else rhs
    if e is not None and rhs and rhs > 0 and best_rhs and e > best_rhs:
        e_said = (f"{said(e, 'estimate')} (its double-precision value, an estimate)" if check.terms["e"].kind == "estimate"
                  else f"{said(e, 'upper_bound')} (an upper bound)")
        lines.append(f"The data error e = {e_said} alone is about "
                     f"{said(e / rhs, 'estimate')} times the right-hand side, and still about "
                     f"{said(e / best_rhs, 'estimate')} times it with M_r at its sampled value: no tighter bound of "
                     "L_f, L_f*, δ or M_r can close the gap at this r; only a more accurate model can.")
    if optimistic is not None and rhs and rhs > 0 and optimistic > rhs:
        lines.append(f"Even with the sampled (optimistic) values of L_f, L_f*, δ and e the left-hand side would be "
                     f"{said(optimistic, 'estimate')} (an estimate), about {said(optimistic / rhs, 'estimate')} times "
                     "the right-hand side.")
    return Claims(not_proven=tuple(lines))


DEFINITION = register(CheckDefinition(
    name=NAME, title="Theorem 2 (data-driven, as in the paper)", run=_run, terms=TERMS, claims=_claims,
    needs_data=True, print_terms=True, cost=35.0))
