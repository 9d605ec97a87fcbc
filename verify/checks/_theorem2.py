"""The ``theorem2`` check: every term of Theorem 2 with its kind and method, and r_star."""
from __future__ import annotations

import time
from typing import Callable

from coils.data import Dataset
from coils.systems import System
from verify.bounds._data_terms import data_density, data_error, sample_error_bounds
from verify.bounds._enclosures import controller_bounds
from verify.arithmetic._extract import ModelSpec
from verify.bounds._gradient import gradient_floor, gradient_norm_partition
from verify.bounds._lipschitz import controller_lipschitz, projected_model_lipschitz, true_system_lipschitz
from verify.arithmetic._partition import meets_outside_ball
from verify.certificate._result import Check, Term
from verify.bounds._condition import candidate_radii, condition

Stage = Callable[[str], None]


def theorem2_check(spec: ModelSpec, system: System, data: Dataset, r: float,
                   settings, deadline: float | None = None, stage: Stage = lambda name: None) -> Check:
    """Evaluate Theorem 2's condition at ``r`` and find r_star (DESIGN section 6)."""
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
    stage("e (data error)")
    err = data_error(sample_error_bounds(spec, data.x, data.u, data.xdot), data.x, data.u)
    radii = candidate_radii(r, system.half_width, settings.r_candidates)
    stage("M_r (gradient bound)")
    gradients = gradient_norm_partition(spec, system, float(radii[0]), settings, deadline)
    delta_value = 0.0 if delta.value is None else delta.value
    stage("L_f* (projected model)")
    lfs = projected_model_lipschitz(spec, system, max(r - delta_value, 0.0), settings, deadline)

    def terms_at(radius: float) -> tuple[Term, Term]:
        mask = meets_outside_ball(gradients.lo, gradients.hi, n, radius)
        m_r = Term(gradients.upper_bound(mask), "upper_bound",
                   f"max of ||gradV|| enclosures over {int(mask.sum())} boxes meeting X minus N_r (order-2 jets)")
        if lfs.partition is None:
            return m_r, lfs.bound
        inner = max(radius - delta_value, 0.0)
        fmask = meets_outside_ball(lfs.partition.lo, lfs.partition.hi, n, inner)
        return m_r, Term(lfs.partition.upper_bound(fmask), lfs.bound.kind, lfs.bound.method)

    rows = []
    for radius in radii:
        m_r, lfs_r = terms_at(float(radius))
        result = condition(lf.bound, lfs_r, delta, err.e, m_r, spec.alpha, spec.eps_pd, float(radius))
        rows.append((float(radius), result, m_r, lfs_r))
    at_r = next(row for row in rows if row[0] == r)
    _, result, m_r, lfs_r = at_r
    stage("eps_proj floor precondition")
    floor = gradient_floor(spec, system, r, settings, deadline)

    def floor_proven(radius: float) -> bool:
        """Theorem 1's floor precondition on X minus N_radius (the region shrinks as radius grows)."""
        if radius >= r:
            return floor.status == "pass"
        return gradient_floor(spec, system, radius, settings, deadline).status == "pass"

    proven = [row[0] for row in rows if row[1].holds and row[1].sound and floor_proven(row[0])]
    r_star = Term(min(proven) if proven else None, "upper_bound" if proven else "estimate",
                  f"smallest of {len(radii)} log-spaced radii up to the half-width of X where the condition "
                  "and the eps_proj floor precondition hold"
                  + ("" if proven else " (none)"))
    gradient_sampled = Term(gradients.lower_estimate(meets_outside_ball(gradients.lo, gradients.hi, n, r)),
                            "estimate", "largest ||gradV|| sampled at box centres outside N_r")
    terms = {
        "r": Term(r, "exact", "radius checked"),
        "L_f": lf.bound, "L_f_sampled": lf.sampled,
        "L_f_star": lfs_r, "L_f_star_sampled": lfs.sampled,
        "L_u": lu.bound, "L_u_sampled": lu.sampled,
        "delta": delta,
        "delta_grid": density.grid_max if density else Term(None, "estimate", "not applicable"),
        "e": err.e, "e_p99": err.p99,
        "M_r": m_r, "M_r_sampled": gradient_sampled,
        "lhs": result.lhs, "rhs": result.rhs,
        "ratio": Term(result.ratio, "estimate" if not result.sound else "upper_bound", "lhs / rhs"),
        "r_star": r_star,
    }
    optimistic = condition(_or(lf.sampled, lf.bound), _or(lfs.sampled, lfs_r),
                           density.grid_max if density else delta, err.e, _or(gradient_sampled, m_r),
                           spec.alpha, spec.eps_pd, r)
    spent = any(p is not None and not p.converged for p in (lf.partition, lfs.partition, gradients))
    status, summary = _status(result, optimistic, floor, spent, r)
    terms["grad_V_norm_min"] = floor.lower
    terms["lhs_with_sampled_values"] = Term(optimistic.lhs.value, "estimate",
                                            "LHS with sampled L_f, L_f*, delta: no bound can be below this")
    details = {
        "radii": [{"r": row[0], "lhs": row[1].lhs.value, "rhs": row[1].rhs.value, "holds": row[1].holds,
                   "M_r": row[2].value, "L_f_star": row[3].value} for row in rows],
        "worst_density_state": list(density.worst_state) if density else None,
        "worst_error_sample": list(err.worst_sample),
        "partitions": {"L_f": _partition_info(lf.partition), "L_f_star": _partition_info(lfs.partition),
                       "M_r": _partition_info(gradients)},
    }
    return Check("theorem2", status, terms, summary, details, time.perf_counter() - start)


def _status(result, optimistic, floor, budget_spent: bool, r: float) -> tuple[str, str]:
    """pass only on a sound proof with Theorem 1's floor precondition proven; fail when the
    condition fails even with the sampled (optimistic) values or every bound converged;
    inconclusive when a term is missing or a spent budget leaves the question open."""
    if result.missing:
        return "inconclusive", f"a term of Theorem 2 is unavailable: {result.lhs.method}"
    if floor.status == "fail":
        return "fail", (f"Theorem 2 does not apply at r = {r:.4g}: ||gradV||^2 < eps_proj somewhere outside N_r, "
                        "so the projection does not guarantee the decrease there")
    gap = f"LHS {result.lhs.value:.4g} vs RHS {result.rhs.value:.4g}, ratio {result.ratio:.3g}"
    if result.holds and result.sound and floor.status == "pass":
        return "pass", (f"Theorem 2's condition holds at r = {r:.4g} ({gap}): every true trajectory from X "
                        f"reaches the ball ||x|| <= {r:.4g}")
    if result.holds:
        why = "estimated or assumed terms" if not result.sound else "an unproven eps_proj floor precondition"
        return "inconclusive", f"the condition holds at r = {r:.4g} ({gap}) only with {why} (not a proof)"
    if budget_spent and optimistic.holds:
        return "inconclusive", (f"not established at r = {r:.4g} ({gap}); a bound did not converge within its "
                                "budget and tighter bounds could still satisfy the condition")
    return "fail", f"Theorem 2's condition is not established at r = {r:.4g}: {gap}"


def _or(preferred: Term, fallback: Term) -> Term:
    return preferred if preferred.value is not None else fallback


def _partition_info(partition) -> dict | None:
    if partition is None:
        return None
    return {"boxes": int(len(partition.lo)), "converged": bool(partition.converged),
            "time_budget_spent": bool(partition.out_of_time)}
