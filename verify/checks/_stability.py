"""The ``stability`` check: the true closed loop's equilibrium, proven to exist and to be unique
near the origin, its local exponential stability, and the link to the grid check's ball.

The grid check proves practical stability: every true trajectory starting in its certified set
Omega_c reaches the excluded ball B. This check proves, for the true closed loop
``F(x) = f(x, u*(x))`` (:mod:`verify.bounds._equilibrium`):

1. exactly one equilibrium x_e in a small box (Krawczyk), and the learned closed loop's
   equilibrium at the origin (by construction; its enclosure checked);
2. an ellipsoid ``E = {(x - x_e)^T P (x - x_e) <= rho}`` that is invariant and on which every
   trajectory converges to x_e exponentially (a quadratic Lyapunov function of the Jacobian);
3. a ball ``||x|| <= r'`` inside E; where ``r'`` is smaller than B's radius, the true ``Vdot < 0`` on
   the shell between the two balls (cells in interval arithmetic), so that trajectories of
   Omega_c reach the smaller ball too;
4. E's share of X: an estimate, and a lower bound from cells proven inside E.

With the grid check passed on the same ball, every true trajectory starting in Omega_c then
converges exponentially to x_e, which is locally exponentially stable: Omega_c lies in its
region of attraction (the stability claim, :mod:`verify.certificate._claim`). Where no larger
set certifies, E itself is that set: every true trajectory starting in E converges to x_e.
"""
from __future__ import annotations

import hashlib
import json
import math
import time

import numpy as np

from coils.model import CoILSModel
from coils.systems import System
from verify.arithmetic._extract import ModelSpec
from verify.arithmetic._interval import Jet
from verify.bounds import _enclosures as enc
from verify.bounds._cells import shell_cells
from verify.bounds._equilibrium import (CONTRACTION_STEP, KRAWCZYK_RADIUS, PROPOSAL_DIGITS, RATE_FRACTION,
                                        CertifiedEllipsoid, EquilibriumBox, bounding_box, cover_splits,
                                        ellipsoid_cover, ellipsoid_share_lower, jacobian_at, krawczyk, newton_point,
                                        quantized, share_cells_per_side, stable_ellipsoid)
from verify.certificate._numbers import round_to_multiple, said
from verify.certificate._result import Check, Term
from verify.checks._registry import Attraction, CheckContext, CheckDefinition, Claims, register
from verify.checks._grid import SAMPLING_GRID, points_of_x
from verify.checks._regions import ball_outside_x, excluded_term
from verify._sampling import estimate_points

NAME = "stability"
#: The proof file's suffix: ``NAME.stability.proof.json`` beside the certificate ``NAME.json``.
PROOF_SUFFIX = "proof.json"
#: The proof file's ``format`` field (a reader refuses any other).
PROOF_FORMAT = "coils-stability-proof-1"
#: Resolution of the recorded bound of ``||f*(0, u*(0))||``, which is 0 up to rounding noise.
RESIDUAL_STEP = "1e-9"
TITLE = "Equilibrium and local exponential stability of the true closed loop"
TERMS = {
    "equilibrium_norm": "‖x_e‖ of the true closed loop's equilibrium",
    "equilibrium_box_width": "side of the box proven to hold exactly one equilibrium",
    "krawczyk_contraction": "half-width of K(X) / half-width of X (below 1: proven)",
    "learned_equilibrium_residual": "‖f*(0, u*(0))‖∞ of the learned closed loop",
    "spectral_abscissa": "largest real part of the Jacobian's eigenvalues at x_e",
    "decay_rate": "β, a proven lower bound of the decay rate (not the loop's speed): W(x(t)) ≤ e^(−2βt) W(x(0)) on E",
    "ellipsoid_level": "level ρ of E = {(x − x_e)ᵀ P (x − x_e) ≤ ρ}",
    "ellipsoid_extent": "largest |x_i − x_e,i| on E",
    "ellipsoid_ball_radius": "radius of a ball around the origin inside E",
    "ellipsoid_area_fraction": "share of X inside E",
    "ellipsoid_area_fraction_lower": "share of X covered by cells wholly inside E",
    "excluded_radius": "radius of the excluded ball of the grid check",
    "driven_radius": "radius of the ball inside E that trajectories of the grid's set reach",
}


def closed_loop_jets(spec: ModelSpec, system: System):
    """``closed_loop(lo, hi) -> Jet`` of the true ``F(x) = f(x, u*(x))`` over boxes (first order:
    values and Jacobians enclosed)."""

    def closed_loop(lo: np.ndarray, hi: np.ndarray) -> Jet:
        x = Jet.variables(lo, hi, 1)
        return enc.true_dynamics(system, x, enc.controller(spec, x))

    return closed_loop


def learned_residual(spec: ModelSpec) -> float:
    """Upper bound of ``||f*(0, u*(0))||_inf``: 0 exactly by construction (f_hat's offset, and
    ``gradV(0) = 0``), enclosed in interval arithmetic as a check."""
    value = enc.projected(spec, enc.point_jet(np.zeros((1, spec.state_dim)), order=2)).val
    if not np.all(value.contains(0.0)):
        return float("inf")  # the construction is broken: the check fails
    return float(np.max(value.mag()))


def proof_file(box: EquilibriumBox, ellipsoid: CertifiedEllipsoid, excluded: float, driven: float | None) -> bytes:
    """What the stability proof rests on, as JSON data (deterministic bytes; floats written so
    that they read back exactly): the Krawczyk box X with its midpoint m and preconditioner Y;
    P with the shifts s_i and the bound lambda_max of its definiteness proofs; the level rho, the
    rate beta and the cover of E's bounding box on whose Jacobian enclosures the decrease is
    proven, and the box and cells per side of the grid on which E's share of X is counted; the
    excluded and the driven radius (null where E is not linked to it). coils-check proves it all
    again (docs/checks.md)."""
    cover_lo, cover_hi = ellipsoid_cover(ellipsoid.lyapunov, box, ellipsoid.rho)
    share_lo, share_hi = bounding_box(ellipsoid.lyapunov, box, ellipsoid.rho)
    lyapunov = ellipsoid.lyapunov
    document = {
        "format": PROOF_FORMAT,
        "krawczyk": {"lo": box.lo.tolist(), "hi": box.hi.tolist(), "midpoint": box.centre.tolist(),
                     "preconditioner": box.preconditioner.tolist()},
        "lyapunov": {"matrix": lyapunov.p.tolist(), "shifts": lyapunov.shifts.tolist(),
                     "lambda_max": lyapunov.lambda_max},
        "ellipsoid": {"level": ellipsoid.rho, "decay_rate": ellipsoid.beta,
                      "cover": {"lo": cover_lo.tolist(), "hi": cover_hi.tolist()},
                      "share": {"lo": share_lo.tolist(), "hi": share_hi.tolist(),
                                "cells_per_side": share_cells_per_side(len(box.lo))}},
        "balls": {"excluded_radius": excluded, "driven_radius": driven},
    }
    return (json.dumps(document, sort_keys=True, allow_nan=False) + "\n").encode()


def _passed(terms: dict, details: dict, start: float, box, ellipsoid, excluded: float, driven: float | None) -> Check:
    """The pass (E proven; ``driven`` None where its link to the excluded ball is not), with its
    proof file attached and hashed in ``details``."""
    proof = proof_file(box, ellipsoid, excluded, driven)
    details["proof"] = {"file": f"CERTIFICATE.{NAME}.{PROOF_SUFFIX} (beside CERTIFICATE.json)",
                        "sha256": hashlib.sha256(proof).hexdigest(), "format": PROOF_FORMAT,
                        "replay": "coils-check CERTIFICATE.json"}
    return Check(NAME, "pass", terms, details["claim"], details, time.perf_counter() - start, {PROOF_SUFFIX: proof})


def _fail(status: str, summary: str, terms: dict, details: dict, start: float) -> Check:
    return Check(NAME, status, terms, summary, details, time.perf_counter() - start)


def stability_check(model64: CoILSModel, spec: ModelSpec, system: System, settings, deadline=None,
                    stage=lambda name: None) -> Check:
    start = time.perf_counter()
    excluded = settings.excluded_fraction * system.half_width
    refused = ball_outside_x(NAME, system, settings, start)
    if refused is not None:
        return refused
    terms = {"excluded_radius": excluded_term(settings, excluded)}
    if system.rhs is None or not spec.continuous_controller:
        why = ("the system has no component form, so f has no sound bounds" if system.rhs is None
               else "the bang-bang controller is discontinuous")
        return _fail("inconclusive", f"not sound here: {why}", terms, {}, start)
    closed_loop = closed_loop_jets(spec, system)
    residual = learned_residual(spec)
    terms["learned_equilibrium_residual"] = Term(round_to_multiple(residual, RESIDUAL_STEP, "up"), "upper_bound",
                                                 "interval enclosure of f*(0, u*(0)), which is 0 by construction "
                                                 f"(rounded up to a multiple of {RESIDUAL_STEP}: below, rounding noise)")
    if not np.isfinite(residual):
        return _fail("fail", "BUG: the enclosure of f*(0, u*(0)) excludes 0, which the construction guarantees",
                     terms, {}, start)

    stage("stability: equilibrium")
    guess = newton_point(closed_loop, np.zeros(spec.state_dim))
    if guess is None:
        return _fail("fail", "no equilibrium of the true closed loop found near the origin (Newton's iteration "
                     "from the origin did not settle)", terms, {}, start)
    radius = KRAWCZYK_RADIUS * max(1.0, float(np.max(np.abs(guess))))
    box = krawczyk(closed_loop, guess, radius)
    terms["krawczyk_contraction"] = Term(box.contraction, "upper_bound",
                                         "half-widths of the Krawczyk operator K(X) = m − Y F(m) + (I − Y J(X))(X − m), "
                                         "enclosed in interval arithmetic (Y the inverse of J's midpoint), over those "
                                         f"of X, rounded up to a multiple of {CONTRACTION_STEP}; the test compares the "
                                         "enclosure's bounds with X's")
    details = {"equilibrium_box": {"lo": box.lo.tolist(), "hi": box.hi.tolist()},
               "equilibrium_estimate": guess.tolist()}
    if not box.proven:
        return _fail("fail", f"no equilibrium proven: the Krawczyk operator does not map the box around Newton's "
                     f"point {np.round(guess, 6).tolist()} into itself (contraction {said(terms['krawczyk_contraction'].value, 'upper_bound')}, must be < 1)",
                     terms, details, start)
    terms["equilibrium_norm"] = Term(box.norm_upper, "upper_bound", "largest ||x|| over the Krawczyk box")
    terms["equilibrium_box_width"] = Term(box.width, "exact",
                                          f"box of half-width {KRAWCZYK_RADIUS:g} x max(1, ||x_e||_inf) around Newton's "
                                          "point, its corners rounded outward to a dyadic grid (so that each side is "
                                          "a float, computed exactly), proven to hold exactly one zero of f(x, u*(x)) "
                                          "(Krawczyk)")

    stage("stability: ellipsoid")
    jacobian = jacobian_at(closed_loop, guess)
    abscissa = float(quantized(np.max(np.linalg.eigvals(jacobian).real), PROPOSAL_DIGITS["matrix"]))
    terms["spectral_abscissa"] = Term(abscissa, "estimate", "eigenvalues of the float Jacobian at Newton's point "
                                      f"(LAPACK, {PROPOSAL_DIGITS['matrix']} significant digits)")
    ellipsoid = stable_ellipsoid(closed_loop, box, system.x_lb, system.x_ub, excluded)
    if ellipsoid is None:
        return _fail("fail", "x_e is not proven exponentially stable: no positive definite P gives an ellipsoid "
                     "around it on which (x - x_e)^T P (x - x_e) is proven to decrease (largest real part of the "
                     f"Jacobian's eigenvalues {said(terms['spectral_abscissa'].value, 'estimate')}, an estimate)", terms, details, start)
    details["lyapunov_matrix"] = ellipsoid.lyapunov.p.tolist()
    method = (f"{ellipsoid.method}; P A + A^T P + 2 beta P proven negative definite (Rump) for every A in the "
              f"Jacobian enclosures of a {cover_splits(spec.state_dim)}^n cover of E's bounding box")
    terms["decay_rate"] = Term(ellipsoid.beta, "lower_bound",
                               f"{RATE_FRACTION:g} x the linearisation's rate 1 / (2 lambda_max(P)); {method}")
    terms["ellipsoid_level"] = Term(ellipsoid.rho, "exact", f"largest level found at which {method}")
    terms["ellipsoid_extent"] = Term(float(np.max(ellipsoid.extent)), "upper_bound",
                                     "sqrt(rho / s_i), P - s_i e_i e_i^T proven positive definite")
    terms["ellipsoid_ball_radius"] = (
        Term(ellipsoid.ball_radius, "lower_bound", "sqrt(rho / lambda_max(P)) - ||x_e||, lambda_max(P) bounded by a "
             "definiteness proof") if ellipsoid.ball_radius > 0 else
        Term(None, "estimate", "none proven: sqrt(rho / lambda_max(P)) does not exceed the bound of ||x_e||, so E "
             "may not hold the origin"))
    details["ellipsoid_extent"] = ellipsoid.extent.tolist()
    stage("stability: E's share of X")
    terms.update(_share_terms(system, settings, box, ellipsoid, guess))
    stated = _stated(terms)
    details["attraction_claim"] = _attracted(terms)
    if 0 < excluded <= ellipsoid.ball_radius:  # a ball of radius 0 would claim the origin in E unproven
        terms["driven_radius"] = Term(excluded, "exact", "the excluded ball lies inside E")
        details["claim"] = f"{stated}; E contains the excluded ball ||x|| <= {said(excluded, 'exact')}"
        return _passed(terms, details, start, box, ellipsoid, excluded, excluded)

    stage("stability: shell")
    details["proven_locally"] = stated  # a result even where the link to the excluded ball fails
    driven, why_not, spent = _shell_link(spec, system, ellipsoid.ball_radius, excluded, details, deadline)
    if driven is not None:
        terms["driven_radius"] = Term(driven, "exact", "the ball inside E; Vdot < 0 proven on the shell up to the "
                                      "excluded ball (interval jets of the true closed loop on cells)")
        details["claim"] = (f"{stated}; it contains the ball ||x|| <= {said(driven, 'exact')}, and the true Vdot < 0 "
                            f"on the shell {said(driven, 'exact')} <= ||x|| <= {said(excluded, 'exact')}")
        return _passed(terms, details, start, box, ellipsoid, excluded, driven)
    details["link_not_proven"] = why_not
    if not box.norm_upper <= excluded:  # E attracts to a point the controller was not trained for
        return _fail("fail", f"{stated}; but x_e is not proven inside the excluded ball (||x_e|| <= "
                     f"{said(box.norm_upper, 'upper_bound')}, the ball's radius {said(excluded, 'exact')}), and E's "
                     f"link to that ball is not proven: {why_not}", terms, details, start)
    if spent:  # a spent budget is never a pass
        return _fail("inconclusive", f"{stated}; but E's link to the grid check's ball is not proven: {why_not}",
                     terms, details, start)
    details["claim"] = f"{stated}; its link to the grid check's ball is not proven: {why_not}"
    return _passed(terms, details, start, box, ellipsoid, excluded, None)


def _shell_link(spec: ModelSpec, system: System, inner: float, excluded: float, details: dict,
                deadline) -> tuple[float | None, str | None, bool]:
    """Whether every true trajectory that reaches the excluded ball also reaches the ball
    ``||x|| <= inner`` inside E: the true Vdot < 0 proven on the shell between them (cells, their
    counts in ``details``). ``(inner, None, False)`` where proven, else ``(None, why not, whether a
    budget was spent)``. Without a ball inside E (``inner`` 0: E may not hold the origin) nothing
    links them, and no shell is tried."""
    if inner <= 0:
        return None, ("no ball around the origin is proven inside E (sqrt(rho / lambda_max(P)) does not exceed the "
                      "bound of ||x_e||), so a trajectory that reaches the excluded ball need not enter E"), False
    shell = shell_cells(spec, system, inner, excluded, deadline=deadline)
    details["shell_cells"] = {**shell.state_counts, "evaluated": shell.cells_evaluated}
    if shell.proven:
        return inner, None, False
    shortfall = (f"the largest ball proven inside E has radius {said(inner, 'lower_bound')} < "
                 f"{said(excluded, 'exact')} (the excluded ball)")
    if shell.state_counts["fail"]:
        why = f"refuted on {shell.state_counts['fail']} cells of the shell between them"
    else:
        why = ("not proven on the shell between them: " +
               ("the time budget was spent" if shell.out_of_time else "the cell budget was spent"
                if shell.cell_budget_spent else f"it stays unproven on {shell.state_counts['unknown']} of the smallest cells"))
    return None, f"{shortfall}, and the decrease of V is {why}", shell.out_of_time or shell.cell_budget_spent


def _share_terms(system: System, settings, box: EquilibriumBox, ellipsoid: CertifiedEllipsoid,
                 guess: np.ndarray) -> dict[str, Term]:
    """E's share of X: an estimate (E's volume over X's, in floats, where E's bounding box lies in
    X, as the search for rho keeps it; else the sampled points of X in E around Newton's point)
    and a lower bound (cells proven inside E for every x_e of the Krawczyk box)."""
    n, per_side = system.state_dim, share_cells_per_side(system.state_dim)
    x_lb, x_ub = np.asarray(system.x_lb, float), np.asarray(system.x_ub, float)
    lo, hi = bounding_box(ellipsoid.lyapunov, box, ellipsoid.rho)
    if np.all(lo >= x_lb) and np.all(hi <= x_ub):
        ball = math.pi ** (n / 2) / math.gamma(n / 2 + 1)
        volume = ball * ellipsoid.rho ** (n / 2) / math.sqrt(np.linalg.det(ellipsoid.lyapunov.p))
        estimate, how = volume / float(np.prod(x_ub - x_lb)), ("E's volume omega_n rho^(n/2) / sqrt(det P) over "
                                                               "X's (floats; E lies in X)")
    else:
        samples = estimate_points(system, SAMPLING_GRID, settings.seed)
        offset = samples.points - guess
        inside = np.einsum("bi,ij,bj->b", offset, ellipsoid.lyapunov.p, offset) <= ellipsoid.rho
        estimate, how = float(inside.mean()), f"share of {points_of_x(samples)} in E around Newton's point"
    lower = ellipsoid_share_lower(ellipsoid, box, system.x_lb, system.x_ub)
    return {"ellipsoid_area_fraction": Term(estimate, "estimate", how),
            "ellipsoid_area_fraction_lower": Term(lower, "lower_bound",
                                                  f"area of the cells of a {per_side}^{n} grid over E's bounding box "
                                                  "that lie in X and, for every x_e in the Krawczyk box, in E (centred "
                                                  "form of (x - x_e)^T P (x - x_e) in interval arithmetic), over the "
                                                  "area of X, rounded down")}


def _attracted(terms: dict[str, Term]) -> str:
    """E as a region of attraction, the stability claim's words where it rests on E alone."""
    value = {name: term.value for name, term in terms.items()}
    return (f"every true trajectory starting in the ellipsoid E = {{(x - x_e)^T P (x - x_e) <= "
            f"{said(value['ellipsoid_level'], 'exact')}}} (about {said(value['ellipsoid_area_fraction'], 'estimate', percent=True)} "
            f"of X) stays in it and converges exponentially to the true closed loop's equilibrium x_e (||x_e|| <= "
            f"{said(value['equilibrium_norm'], 'upper_bound')}), which is unique in E and locally exponentially "
            "stable: E lies in its region of attraction")


def _stated(terms: dict[str, Term]) -> str:
    """What the equilibrium and ellipsoid steps prove, every number on its proven side (the box's
    side and E's level exactly, ||x_e|| and E's extent rounded up, the decay rate rounded down)."""
    value = {name: term.value for name, term in terms.items()}
    return (f"the true closed loop has exactly one equilibrium x_e with ||x_e|| <= "
            f"{said(value['equilibrium_norm'], 'upper_bound')} in a box of side "
            f"{said(value['equilibrium_box_width'], 'exact')}, and it is locally exponentially stable: the ellipsoid "
            f"E = {{(x - x_e)^T P (x - x_e) <= {said(value['ellipsoid_level'], 'exact')}}} (|x_i - x_e,i| <= "
            f"{said(value['ellipsoid_extent'], 'upper_bound')}) is invariant and W(x(t)) <= e^(-k t) W(x(0)) on it "
            f"with k = {said(2 * value['decay_rate'], 'lower_bound')} (a proven lower bound of the decay rate, "
            "not the loop's speed)")


def _claims(certificate, check: Check) -> Claims:
    """A pass in its own words; where E is proven but its link to the grid check's ball is not,
    the proven part under "proven" and only the link under "not proven"."""
    method = "(interval Newton and a quadratic Lyapunov function, using the true system's formula)"
    link = check.details.get("link_not_proven")
    if link and check.status == "pass":
        return Claims(proven=(f"{TITLE}: {check.details['proven_locally']} {method}.",),
                      not_proven=(f"{TITLE}: E's link to the grid check's excluded ball: {link}.",))
    if link:  # E proven, but around an x_e outside the excluded ball, or the shell's budget spent
        return Claims(proven=(f"{TITLE}: {check.details['proven_locally']} {method}.",),
                      not_proven=(f"{TITLE}: {check.summary.split('; but ', 1)[-1]}.",))
    if check.status == "pass":
        return Claims(proven=(f"{TITLE}: {check.summary} {method}.",))
    return Claims(not_proven=(f"{TITLE}: {check.summary}.",))


def _run(context: CheckContext) -> Check:
    return stability_check(context.model64, context.spec, context.system, context.settings, context.deadline,
                           context.stage)


DEFINITION = register(CheckDefinition(
    name=NAME, title=TITLE, run=_run, terms=TERMS, claims=_claims, requires_formula=True, claim_basis=True,
    converges_from="grid", link_term="driven_radius", cost=4.0,
    attraction=Attraction(area_term="ellipsoid_area_fraction", area_lower_term="ellipsoid_area_fraction_lower")))
