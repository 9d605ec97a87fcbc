"""Rigorous floating-point proof that a symmetric matrix is positive definite.

Rump, "Verification of positive definiteness", BIT 46:433-452 (2006), Corollary 2.4, in the
form machine-checked in Coq by Roux and Martin-Dorel (ValidSDP,
``corollary_2_4_with_c_upper_bound``): for a symmetric float matrix ``A`` of order ``n`` with
nonnegative diagonal, if

    c >= gamma_{2(n+1)} / 2 * tr(A) + 4 eta n (2 (n + 1) + max_i a_ii)

and the floating-point Cholesky factorisation (round to nearest, dot products in any order) of
a matrix ``A~`` with the off-diagonal of ``A`` and ``a~_ii <= a_ii - c`` runs to completion with
a positive diagonal, then ``A`` is positive definite. We use the slightly larger constant
``gamma_{n+1} / (1 - 2 gamma_{n+1}) >= gamma_{2(n+1)} / 2``.

Uncertainty in the matrix itself (``|A_true - A| <= E`` entrywise, ``A_true`` symmetric) is
absorbed by first shifting by an upper bound of ``||A_true - A||_2``: for symmetric ``D`` with
``|D| <= E``, ``||D||_2 = rho(D) <= min(||E||_inf, ||E||_1)`` (max row / column sum).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from verify.arithmetic._interval import ETA, gamma, round_down, round_up


@dataclass(frozen=True)
class DefinitenessResult:
    """Outcome of :func:`certify_positive_definite`.

    ``is_definite`` True is a proof that the (true) matrix is positive definite; False only
    means that no proof was found (the matrix may still be definite, e.g. nearly singular).
    ``shift`` is the total diagonal shift that the floating-point Cholesky factorisation
    survived (error-norm bound plus Rump's rounding shift); ``inf`` if none was tried.
    """

    is_definite: bool
    shift: float
    method: str
    kind: str = "exact"


_METHOD = "Rump (2006) Cor. 2.4: fl-Cholesky of A - cI, c = gamma_{n+1}/(1-2gamma_{n+1}) tr A + underflow term"


def certify_positive_definite(a: np.ndarray, error_bound: np.ndarray | None = None) -> DefinitenessResult:
    """Prove that a symmetric float64 matrix is positive definite (Rump 2006).

    Parameters
    ----------
    a : ndarray, shape (n, n)
        Exactly symmetric, finite float64 matrix.
    error_bound : ndarray, shape (n, n), optional
        Entrywise bound ``E >= |A_true - a|`` for a symmetric ``A_true`` that ``a``
        approximates (e.g. assembly rounding); the proof then holds for every such ``A_true``.

    Returns
    -------
    DefinitenessResult
        ``is_definite`` is True only when positive definiteness is proven.

    Raises
    ------
    ValueError
        If ``a`` is not square, symmetric and finite, or ``error_bound`` is malformed.
    """
    a = np.asarray(a, dtype=np.float64)
    if a.ndim != 2 or a.shape[0] != a.shape[1] or a.shape[0] == 0:
        raise ValueError(f"need a nonempty square matrix, got shape {a.shape}")
    if not np.all(np.isfinite(a)) or not np.array_equal(a, a.T):
        raise ValueError("matrix must be finite and exactly symmetric")
    n = a.shape[0]
    e_norm = 0.0 if error_bound is None else _symmetric_norm_bound(error_bound, n)
    diag = round_down(np.diag(a) - e_norm)  # A' = A - ||E|| I, diagonal rounded down
    if not np.all(diag > 0) or not math.isfinite(e_norm):
        return DefinitenessResult(False, math.inf, _METHOD)
    c = _rump_shift(diag, n)
    shifted = a.copy()
    shifted[np.diag_indices(n)] = round_down(diag - c)
    total = float(round_up(e_norm + c))
    return DefinitenessResult(_cholesky_succeeds(shifted), total, _METHOD)


def _rump_shift(diag: np.ndarray, n: int) -> float:
    """``gamma_{n+1}/(1-2 gamma_{n+1}) tr + 4 eta n (2(n+1) + max diag)``, rounded up."""
    g = gamma(n + 1)
    alpha = round_up(g / round_down(1.0 - 2.0 * g))
    trace = round_up(math.fsum(diag))  # fsum is correctly rounded
    underflow = round_up(4.0 * ETA * round_up(n * round_up(2.0 * (n + 1) + float(np.max(diag)))))
    return float(round_up(round_up(alpha * trace) + underflow))


def _symmetric_norm_bound(error_bound: np.ndarray, n: int) -> float:
    """Upper bound of ``||D||_2`` over symmetric ``|D| <= E``: min of max row/column sums."""
    e = np.asarray(error_bound, dtype=np.float64)
    if e.shape != (n, n) or np.any(np.isnan(e)) or np.any(e < 0):
        raise ValueError(f"error bound must be a nonnegative ({n}, {n}) array")
    grow = round_up(1.0 + gamma(2 * n))  # sum of n nonnegatives: exact <= fl / (1 - gamma_{n-1})
    rows = float(np.max(e.sum(axis=1)))
    cols = float(np.max(e.sum(axis=0)))
    return float(round_up(min(rows, cols) * grow))


def _cholesky_succeeds(m: np.ndarray) -> bool:
    """Floating-point Cholesky (LAPACK potrf) runs to completion with a positive diagonal."""
    try:
        factor = np.linalg.cholesky(m)
    except np.linalg.LinAlgError:
        return False
    return bool(np.all(np.isfinite(factor)) and np.all(np.diag(factor) > 0))
