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

from coils.data import Dataset
from coils.model import CoILSModel
from coils.systems import System

#: Grid points over X used for the metrics (about; k per dimension with k^n <= this).
GRID_POINTS = 40_000
#: States closer to the origin than this many half-widths of X are left out of the Vdot share
#: (the grid check excludes the same ball; see verify._settings.VerifySettings).
EXCLUDED_FRACTION = 0.05
#: The data's local linear model is fitted on the samples nearest the origin (relative to X's
#: half-widths), this many per unknown of a row (n + m + 1).
LOCAL_SAMPLES_PER_UNKNOWN = 10


def regular_grid(system: System, k: int) -> tuple[np.ndarray, list[np.ndarray]]:
    """The ``k^n`` points of a regular grid of X (rows, first axis slowest) and its axes."""
    axes = [np.linspace(lo, hi, k) for lo, hi in zip(system.x_lb, system.x_ub)]
    return np.stack([m.ravel() for m in np.meshgrid(*axes, indexing="ij")], -1), axes


def spectral_abscissa(matrix: np.ndarray) -> float:
    """Largest real part of the eigenvalues (LAPACK, an estimate); below 0: Hurwitz."""
    return float(np.max(np.linalg.eigvals(matrix).real))


def _jacobian_at_origin(function, n: int) -> np.ndarray | None:
    """d function / dx at x = 0 (autograd, float64) of ``function: (B, n) -> (B, k)``; None where
    autograd cannot give it (an output that does not depend on x through autograd, a function
    that leaves torch, a Jacobian that is not finite)."""
    try:
        jacobian = torch.autograd.functional.jacobian(lambda x: function(x[None])[0],
                                                      torch.zeros(n, dtype=torch.float64), strict=True).numpy()
    except (RuntimeError, TypeError, ValueError, ArithmeticError):
        return None
    return jacobian if np.all(np.isfinite(jacobian)) else None


def local_linear_model(data: Dataset, system: System, u_origin: np.ndarray
                       ) -> tuple[np.ndarray, np.ndarray, np.ndarray, int] | None:
    """``(A, B, c, k)``: the least-squares fit ``xdot = A x + B u + c`` on the k samples nearest
    ``(0, u_origin)`` (distances in half-widths of X and in u_lim;
    ``k = LOCAL_SAMPLES_PER_UNKNOWN (n + m + 1)``, or all samples): the data's estimate of the
    true system's linearization at the origin. None where those samples do not determine the
    fit (fewer than n + m + 1 independent rows)."""
    n, m = data.x.shape[1], data.u.shape[1]
    half = 0.5 * (np.asarray(system.x_ub, float) - np.asarray(system.x_lb, float))
    scaled = np.hstack([data.x / half, (data.u - u_origin) / np.asarray(system.u_lim, float)])
    k = min(len(data), LOCAL_SAMPLES_PER_UNKNOWN * (n + m + 1))
    nearest = np.argsort(np.linalg.norm(scaled, axis=1), kind="stable")[:k]
    rows = np.hstack([data.x[nearest], data.u[nearest], np.ones((k, 1))])
    if np.linalg.matrix_rank(rows) < n + m + 1:
        return None
    coefficients = np.linalg.lstsq(rows, data.xdot[nearest], rcond=None)[0]
    return coefficients[:n].T, coefficients[n:n + m].T, coefficients[n + m], k


def linearization(model: CoILSModel, data: Dataset | None = None) -> dict:
    """Spectral abscissas (estimates) of closed loops linearized at the origin, with the
    controller's gain ``K = du*/dx(0)``: the learned nominal model's ``f_hat(x, u*(x))``
    (``learned``; f*'s projection is inactive to first order at the origin, where
    ``gradV^T f_hat + alpha V`` vanishes), the true ``f(x, u*(x))`` where f can be evaluated
    (``true``), and ``A + B K`` of the data's local linear model (``data``,
    :func:`local_linear_model`) where data are given; and which of them decides (``decides``:
    the true closed loop where known, else the data's) and whether that one is Hurwitz. The
    bang-bang controller of the control-affine variant has no linearization: all None."""
    model64 = copy.deepcopy(model).double().eval()
    system, n = model64.system, model64.state_dim
    if model64.config.variant != "general":
        return {"learned": None, "true": None, "data": None, "local_samples": None, "decides": None, "hurwitz": None}
    gain = _jacobian_at_origin(model64.u_star, n)
    learned = _jacobian_at_origin(lambda x: model64.f_hat(x, model64.u_star(x)), n)
    result = {"learned": None if learned is None else spectral_abscissa(learned), "true": None, "data": None,
              "local_samples": None}
    if system.simulates:
        true = _jacobian_at_origin(lambda x: system.f(x, model64.u_star(x)), n)
        result["true"] = None if true is None else spectral_abscissa(true)
    fit = None
    if data is not None and len(data) and gain is not None:
        with torch.no_grad():
            u_origin = model64.u_star(torch.zeros(1, n, dtype=torch.float64))[0].numpy()
        fit = local_linear_model(data, system, u_origin)
    if fit is not None:
        a, b, _, k = fit
        result["data"], result["local_samples"] = spectral_abscissa(a + b @ gain), k
    result["decides"] = "true" if result["true"] is not None else "data" if result["data"] is not None else None
    decisive = result[result["decides"]] if result["decides"] else None
    result["hurwitz"] = None if decisive is None else bool(decisive < 0)
    return result


def linearization_summary(lin: dict) -> str:
    """One line for the training output: the abscissas of :func:`linearization` in words."""
    if lin.get("learned") is None and lin.get("true") is None and lin.get("data") is None:
        return "linearization at the origin: none (a bang-bang controller, or autograd cannot differentiate the model)"
    parts = [f"{name} {lin[key]:+.3g}" for key, name in (("true", "true closed loop"), ("data", (
        f"the data's local linear model ({lin['local_samples']} samples nearest the origin)")),
        ("learned", "learned f_hat")) if lin.get(key) is not None]
    return ("linearization at the origin, largest real part of the eigenvalues (estimates; below 0: Hurwitz): "
            + "; ".join(parts))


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
