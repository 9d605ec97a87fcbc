"""LQR from the data's local linear model: where training starts, and what it keeps near the origin.

The loss of eq. (11) charges a wrong closed loop near the origin only ``O(||x||^2)``, and the
projection of eq. (9) cannot repair it there: with ``||gradV||^2 < eps_proj`` its correction is of
second order, so the learned closed loop's linearization at the origin is f_hat's, whatever the
data say. On the cart-pole, with 1e5 uniform samples in the 5-D ``(x, u)`` space, training alone
leaves that linearization unstable (docs/design.md section 4.1). The data hold it nonetheless: a
least-squares fit ``xdot = A x + B u + c`` on the samples nearest the origin
(:func:`coils.closed_loop.local_linear_model`) recovers the true ``(A, B)``. This module turns
that fit into a linear-quadratic regulator, which :mod:`coils.train` uses to start the controller
and V and to keep the closed loop decreasing V near the origin (``TrainConfig.local_lqr``).

The weights are ``Q = diag(1 / h_i^2)`` (h the half-widths of X) and
``R = diag(1 / (LQR_INPUT_SHARE u_lim_i)^2)``: a state at the edge of X costs as much as a tenth
of the input's range, so that the gain stays within the saturation over much of X.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg

from coils.closed_loop import local_linear_model, spectral_abscissa
from coils.data import Dataset
from coils.systems import System

#: Share of u_lim that costs as much as a state at the edge of X (the LQR weight R).
LQR_INPUT_SHARE = 0.1
#: The holding input must lie within this share of u_lim for the saturated LQR to hold the origin.
HOLDING_SHARE = 0.9


@dataclass(frozen=True)
class LocalLQR:
    """The data's local linear model ``xdot = A x + B u + c`` near ``(0, u_eq)``, its holding input
    ``u_eq`` (``B' u_eq + c' = 0`` in least squares for the fit ``(B', c')`` near ``(0, 0)``, so
    ``B u_eq + c`` is near, not exactly, 0), the LQR gain ``K`` (``u = u_eq
    + K x``), the Riccati solution ``P`` and the rate ``decay`` at which ``x^T P x`` decreases
    along ``A + B K`` (``d/dt x^T P x = -x^T (Q + K^T R K) x <= -decay x^T P x``); all estimates
    from ``samples`` data points."""

    A: np.ndarray
    B: np.ndarray
    c: np.ndarray
    u_eq: np.ndarray
    K: np.ndarray
    P: np.ndarray
    decay: float
    samples: int

    @property
    def abscissa(self) -> float:
        """Largest real part of the eigenvalues of ``A + B K`` (below 0: Hurwitz)."""
        return spectral_abscissa(self.A + self.B @ self.K)

    def record(self) -> dict:
        """What the model file records (lists of floats)."""
        return {"A": self.A.tolist(), "B": self.B.tolist(), "c": self.c.tolist(), "u_eq": self.u_eq.tolist(),
                "K": self.K.tolist(), "P": self.P.tolist(), "decay": self.decay, "samples": self.samples,
                "abscissa": self.abscissa, "input_share": LQR_INPUT_SHARE}


def local_lqr(data: Dataset, system: System) -> LocalLQR | None:
    """The LQR of the data's local linear model (module docstring), or None where the data do
    not determine the fit, the holding input is not inside :data:`HOLDING_SHARE` of u_lim (the
    saturated LQR could not hold the origin), or ``(A, B)`` admits no stabilizing LQR gain with a
    positive definite Riccati solution.

    The fit is taken twice: near ``(0, 0)``, which gives the holding input ``u_eq``, then near
    ``(0, u_eq)``.
    """
    u_lim = np.asarray(system.u_lim, float)
    near_zero = local_linear_model(data, system, np.zeros(len(u_lim)))
    if near_zero is None:
        return None
    u_eq = -np.linalg.lstsq(near_zero[1], near_zero[2], rcond=None)[0]
    if not np.all(np.abs(u_eq) < HOLDING_SHARE * u_lim):
        return None
    near_eq = local_linear_model(data, system, u_eq)
    if near_eq is None:
        return None
    a, b, c, samples = near_eq
    half = np.maximum(np.abs(system.x_lb), np.abs(system.x_ub))
    q, r = np.diag(1.0 / half ** 2), np.diag(1.0 / (LQR_INPUT_SHARE * u_lim) ** 2)
    try:
        p = scipy.linalg.solve_continuous_are(a, b, q, r)
    except (np.linalg.LinAlgError, ValueError):
        return None
    k = -np.linalg.solve(r, b.T @ p)
    if not (np.all(np.isfinite(p)) and spectral_abscissa(a + b @ k) < 0):
        return None
    p = 0.5 * (p + p.T)
    if not np.linalg.eigvalsh(p)[0] > 0:  # P must be positive definite: V = x^T P x, and its Cholesky factor
        return None
    decay = float(np.min(scipy.linalg.eigvalsh(q + k.T @ r @ k, p)))
    return LocalLQR(A=a, B=b, c=c, u_eq=u_eq, K=k, P=p, decay=decay, samples=samples)

