"""The ``model`` check: Theorem 1's preconditions on the trained model (docs/design.md section 6).

* ``V(0) = 0`` and ``f_hat(0, u*(0)) = 0``: hold by construction (the offsets are subtracted in
  every pass); their float64 values are reported.
* ``V(x) >= eps_pd ||x||^2``: holds by construction since the smoothed ReLU is nonnegative; the
  smallest sampled ``V(x) - eps_pd ||x||^2`` is reported as an estimate.
* ``|u*| <= u_lim``: by construction for the general variant (tanh saturation), checked with
  rigorous enclosures of u* over boxes covering X; the bang-bang controller takes the values
  +-u_lim (and 0).
* ``||gradV||^2 >= eps_proj`` on X minus N_r: rigorous lower bound of ||gradV|| over boxes
  covering the region (where it fails, eq. (15)'s floor is active and the projection no longer
  guarantees ``Vdot* <= -alpha V``).
"""
from __future__ import annotations

import time

import numpy as np
import torch

from coils.model import CoILSModel
from coils.systems import System
from verify.bounds._enclosures import controller
from verify.arithmetic._extract import ModelSpec
from verify.bounds._gradient import gradient_floor
from verify.arithmetic._interval import Interval
from verify.arithmetic._partition import grid_boxes
from verify.certificate._result import Check, Term, Verdict, combine_status
from verify.checks._registry import CheckContext, CheckDefinition, Claims, register
from verify._sampling import cells_per_dim


NAME = "model"
#: Boxes per state dimension over which u* is enclosed for |u*| <= u_lim (fewer from three
#: dimensions on, at most ``CONTROLLER_BOXES^2`` boxes in all: :func:`verify._sampling.cells_per_dim`).
CONTROLLER_BOXES = 64
TERMS = {
    "V_at_origin": "|V(0)|",
    "f_hat_at_equilibrium": "‖f̂(0, u*(0))‖",
    "V_minus_quadratic_min": "min of V(x) − eps_pd ‖x‖²",
    "u_star_over_u_lim": "max |u*| / u_lim",
    "grad_V_norm_min": "min of ‖∇V‖ outside N_r",
    "grad_V_norm_min_sampled": "smallest sampled ‖∇V‖ outside N_r",
    "grad_V_norm_needed": "√eps_proj, the floor ‖∇V‖ must clear",
}


def model_check(model64: CoILSModel, spec: ModelSpec, system: System, r: float, settings,
                deadline=None) -> Check:
    """Run every model check; ``model64`` is a float64 copy of the model."""
    start = time.perf_counter()
    n = system.state_dim
    rng = np.random.default_rng(settings.seed)
    points = rng.uniform(system.x_lb, system.x_ub, size=(settings.samples, n))
    with torch.no_grad():
        zero = torch.zeros(1, n, dtype=torch.float64)
        v0 = float(model64.V(zero)[0])
        u0 = model64.u_star(zero)
        f0 = float(model64.f_hat(zero, u0).norm())
        x = torch.as_tensor(points)
        margin = (model64.V(x) - spec.eps_pd * (x * x).sum(-1)).min().item()
    if spec.g_u is None:  # bang-bang: u* takes the values -u_lim, 0, u_lim
        u_ratio = 1.0
    else:
        boxes = cells_per_dim(CONTROLLER_BOXES, n)
        u_star = controller(spec, Interval(*grid_boxes(system.x_lb, system.x_ub, boxes)))
        u_ratio = float(np.max(u_star.mag() / spec.u_lim))
    floor = gradient_floor(spec, system, r, settings, deadline)
    statuses = {
        "V(0) = 0": "pass" if v0 == 0.0 else "fail",
        "f_hat(0, u*(0)) = 0": "pass" if f0 <= 1e-12 else "fail",
        "V >= eps_pd ||x||^2": "pass" if margin >= -1e-12 else "fail",
        "|u*| <= u_lim": "pass" if u_ratio <= 1.0 else "fail",
        "||gradV||^2 >= eps_proj outside N_r": floor.status,
    }
    terms = {
        "V_at_origin": Term(abs(v0), "exact", "float64 evaluation; zero by construction"),
        "f_hat_at_equilibrium": Term(f0, "exact", "||f_hat(0, u*(0))|| in float64; zero by construction"),
        "V_minus_quadratic_min": Term(margin, "estimate",
                                      f"smallest V(x) - eps_pd ||x||^2 over {settings.samples} samples; >= 0 by construction"),
        "u_star_over_u_lim": Term(u_ratio, "upper_bound", f"interval enclosure of u* over {boxes}^n boxes covering X"
                                  if spec.g_u is not None else "bang-bang u* = -sign(.) u_lim: exact"),
        "grad_V_norm_min": floor.lower,
        "grad_V_norm_min_sampled": floor.sampled,
        "grad_V_norm_needed": Term(floor.needed, "exact", "sqrt(eps_proj)"),
    }
    details = {"checks": statuses}
    if floor.weakest_box is not None:
        details["weakest_gradient_box"] = {"lo": floor.weakest_box[0], "hi": floor.weakest_box[1]}
    failed = [k for k, s in statuses.items() if s != "pass"]
    summary = ("Theorem 1 preconditions hold" if not failed else
               "Theorem 1 preconditions not all established: " + "; ".join(f"{k} ({statuses[k]})" for k in failed))
    return Check(NAME, combine_status(list(statuses.values())), terms, summary, details,
                 time.perf_counter() - start)


def _run(context: CheckContext) -> Check:
    return model_check(context.model64, context.spec, context.system, context.r, context.settings, context.deadline)


def _claims(certificate, check: Check) -> Claims:
    if check.status == Verdict.PASS:
        return Claims(proven=("Theorem 1's preconditions hold for this model (V(0) = 0, V ≥ eps_pd ‖x‖², "
                              "f̂(0, u*(0)) = 0, |u*| ≤ u_lim, ‖∇V‖² ≥ eps_proj outside N_r): by construction the "
                              "learned closed loop f*(x, u*(x)) satisfies V̇ ≤ −α V outside N_r (inside N_r, where "
                              "the eps_proj floor may be active, Theorem 1 promises nothing). This is a statement "
                              "about the learned model, not about the true system.",))
    failed = [k for k, s in (check.details.get("checks") or {}).items() if s != "pass"]
    return Claims(not_proven=("Theorem 1's preconditions are not all established"
                              + (f": {', '.join(failed)}." if failed else f": {check.summary}"),))


DEFINITION = register(CheckDefinition(
    name=NAME, title="Model checks (Theorem 1 preconditions)", run=_run, terms=TERMS, claims=_claims))
