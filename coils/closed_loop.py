"""Closed-loop error metrics of a trained model (what decides whether a certificate can hold).

Theorem 1 gives ``gradV^T f*(x, u*(x)) <= -alpha V(x)`` for the *model* (where ``||gradV||^2 >=
eps_proj``); for the true system
``Vdot = gradV^T f(x, u*(x)) <= -alpha V(x) + ||gradV(x)|| ||f - f*||(x, u*(x))``. So the true
decrease can fail only where the closed-loop residual ``||f - f*||`` along ``(x, u*(x))`` is at
least ``alpha V / ||gradV||``, and it is that residual, not the residual on uniformly drawn
``(x, u)``, that decides what a verifier can certify (``bench/RESULTS.md``, "Certificate
strength depends on training quality").

All numbers here are estimates on a regular grid of X (never a training point: the training data
are uniform random), labelled as such where they are reported.
"""
from __future__ import annotations

import copy

import numpy as np
import torch

from coils.model import CoILSModel
from coils.systems import System

#: Grid points over X used for the metrics (about; k per dimension with k^n <= this).
GRID_POINTS = 40_000
#: States closer to the origin than this many half-widths of X are left out of the Vdot share
#: (the grid check excludes the same ball; see verify._settings.VerifySettings).
EXCLUDED_FRACTION = 0.05


def regular_grid(system: System, k: int) -> tuple[np.ndarray, list[np.ndarray]]:
    """The ``k^n`` points of a regular grid of X (rows, first axis slowest) and its axes."""
    axes = [np.linspace(lo, hi, k) for lo, hi in zip(system.x_lb, system.x_ub)]
    return np.stack([m.ravel() for m in np.meshgrid(*axes, indexing="ij")], -1), axes


@torch.no_grad()
def closed_loop_metrics(model: CoILSModel, excluded_fraction: float = EXCLUDED_FRACTION) -> dict:
    """Estimates, in float64 on a regular grid of X, of how well the model fits the true system
    along its own closed loop (where the system has an f to evaluate: bundled, or the user's rhs
    or torch_f; for a system known only through its data ``residual`` and
    ``true_vdot_nonneg_fraction`` are None):

    * ``projection_active_fraction``: share of grid points where
      ``gradV^T f_hat(x, u*(x)) + alpha V(x) > 0`` (the projection of eq. (8) changes f_hat);
    * ``residual``: max and p99 of ``||f(x, u*(x)) - f*(x, u*(x))||``;
    * ``true_vdot_nonneg_fraction``: share of the grid points outside the ball of radius
      ``excluded_fraction`` half-widths of X (``excluded_radius``) where the true
      ``gradV^T f(x, u*(x)) >= 0``.
    """
    model64 = copy.deepcopy(model).double().eval()
    system = model64.system
    k = max(2, int(np.floor(GRID_POINTS ** (1.0 / system.state_dim) + 1e-9)))
    x = torch.as_tensor(regular_grid(system, k)[0])
    closed = model64.evaluate(x)  # V, gradV, u*, f_hat and f* along u = u*(x), in one pass
    metrics = {"grid_points": int(len(x)), "projection_active_fraction": float(closed.projection_active.double().mean()),
               "residual": None, "true_vdot_nonneg_fraction": None, "excluded_radius": excluded_fraction * system.half_width}
    if system.simulates:
        f_true = system.f(x, closed.u_star)
        residual = (f_true - closed.f_star).norm(dim=-1).numpy()
        outside = x.norm(dim=-1) > excluded_fraction * system.half_width
        vdot = (closed.grad_V * f_true).sum(-1)
        metrics["residual"] = {"max": float(residual.max()), "p99": float(np.quantile(residual, 0.99))}
        metrics["true_vdot_nonneg_fraction"] = float((vdot[outside] >= 0).double().mean())
    return metrics


def closed_loop_summary(metrics: dict) -> str:
    """One line for the training output: the metrics of :func:`closed_loop_metrics` in words."""
    residual = metrics["residual"]
    if residual is None:
        return (f"closed loop (grid of X): projection active on {100 * metrics['projection_active_fraction']:.1f}%; "
                "the true closed loop is not evaluated (the system is known only through its data)")
    return (f"closed loop (grid of X): residual ||f - f*||(x, u*(x)) max {residual['max']:.4g}, "
            f"p99 {residual['p99']:.4g}; projection active on {100 * metrics['projection_active_fraction']:.1f}%; "
            f"true Vdot >= 0 on {100 * metrics['true_vdot_nonneg_fraction']:.2f}% outside "
            f"||x|| <= {metrics['excluded_radius']:.3g}")
