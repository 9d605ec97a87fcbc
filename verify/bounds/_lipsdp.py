"""Certified global Lipschitz bounds of an MLP: LipSDP (Neuron / Layer) and the spectral product.

LipSDP (Fazlyab, Robey, Hassani, Morari, Pappas, NeurIPS 2019, Theorem 2): for a network whose
hidden activations are slope restricted in ``[a, b] = [0, 1]`` (tanh and the smoothed ReLU
are), if for a diagonal ``T = diag(lambda) >= 0``

    M(rho, T) = [A; B]^T [[-2ab T, (a+b) T], [(a+b) T, -2 T]] [A; B]
                + blkdiag(-rho I, 0, ..., 0, W_L^T W_L)  <=  0,

with ``A = [blkdiag(W_1, ..., W_{L-1}), 0]`` and ``B = [0, I]``, then ``||y(x) - y(x')||_2 <=
sqrt(rho) ||x - x'||_2`` for all inputs. Only the Neuron form (one multiplier per neuron) and the
Layer form (one per layer) are used; the Network form with coupled multipliers is unsound.

The SDP solver's answer is a proposal, not a proof. From its multipliers (small ones nudged up)
the smallest ``rho`` is recomputed in float64 from the Schur complement of the hidden block of
``-M``, raised by a margin that exceeds the rounding in the proof, and ``-M(rho, T)`` is then
proven positive definite by :func:`verify.arithmetic._psd.certify_positive_definite` with an entrywise bound
on the rounding in assembling ``M``. The certified value is ``sqrt(rho)`` rounded up.

Assembly rounding (``u = 2**-53``, ``eta = 2**-1074``; Higham, Lemma 3.1): entries
``lambda_i W_ij`` carry at most ``u/(1-u) |fl| + eta <= 2u |fl| + eta``; the block
``2T - W_L^T W_L`` with ``m = out_L`` carries at most ``2u |fl| + gamma_{2m} fl(|W_L|^T |W_L|) +
3 (m + 1) eta``; ``rho`` and ``2 lambda`` are exact.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Callable

import numpy as np
import scipy.linalg

from verify.arithmetic._interval import ETA, U, gamma, round_up
from verify.arithmetic._network import MLPSpec
from verify.arithmetic._psd import certify_positive_definite

_SHIFT_TRIES = 5


@dataclass(frozen=True)
class LipSDPResult:
    """Certified LipSDP bound.

    ``value`` is a proven upper bound of the global Lipschitz constant (Euclidean norms) or
    None; ``solver_value`` is ``sqrt`` of the solver's ``rho`` (unverified, for comparison);
    ``status`` is ``'certified'`` or ``'inconclusive'`` (then ``value`` is None and
    ``message`` says why).
    """

    value: float | None
    solver_value: float | None
    status: str
    solver: str
    seconds: float
    method: str
    kind: str = "upper_bound"
    message: str = ""


@dataclass(frozen=True)
class SpectralBoundResult:
    """Product of certified spectral-norm bounds of the layers (an upper bound of L)."""

    value: float
    layer_norms: tuple[float, ...]
    method: str
    kind: str = "upper_bound"


def lipsdp_bound(
    spec: MLPSpec,
    *,
    form: str = "neuron",
    solver: str | Callable | None = None,
    clarabel_max_rows: int = 40,
    nudge: float = 1e-8,
) -> LipSDPResult:
    """Certified LipSDP upper bound of the global Lipschitz constant of ``spec``.

    Parameters
    ----------
    spec : MLPSpec
        Network with hidden activations slope restricted in [0, 1].
    form : {'neuron', 'layer'}
        Multiplier structure (Fazlyab et al. 2019, LipSDP-Neuron / LipSDP-Layer).
    solver : str or callable, optional
        cvxpy solver name (``'CLARABEL'``, ``'CVXOPT'``, ``'SCS'``), or a callable
        ``solver(problem)`` that solves the cvxpy problem in place (test hook). Default:
        clarabel up to ``clarabel_max_rows`` LMI rows, CVXOPT beyond. Clarabel factors a dense
        block of size ``(r(r+1)/2)^2`` per iteration (r LMI rows): measured here 13 s at 62
        rows and 40-210 s at 102 rows against about 1-3 s for CVXOPT, and it does not fit in
        memory at 203 rows (docs/design.md section 6); hence the low default.
    nudge : float
        Multipliers below ``nudge * max(lambda)`` are raised to it before certification.

    Returns
    -------
    LipSDPResult
        Never raises for solver trouble: any failure gives ``status='inconclusive'``.
    """
    start = time.perf_counter()
    if form not in ("neuron", "layer"):
        raise ValueError(f"form must be 'neuron' or 'layer', got {form!r}")
    method = f"LipSDP-{form.capitalize()} (Fazlyab et al. 2019, Thm 2, slopes [0,1]), re-certified by Rump (2006)"
    if not spec.hidden_widths:
        bound = _norm_bound(spec.weights[0])
        ok = bool(np.isfinite(bound))
        return LipSDPResult(bound if ok else None, float(np.linalg.norm(spec.weights[0], 2)),
                            "certified" if ok else "inconclusive", "none", time.perf_counter() - start,
                            "single affine layer: certified spectral norm (Rump 2006 PSD test)")
    rows = spec.input_dim + sum(spec.hidden_widths)
    name = solver if solver is not None else ("CLARABEL" if rows <= clarabel_max_rows else "CVXOPT")
    label = name if isinstance(name, str) else getattr(name, "__name__", "custom")

    def finish(value, solver_value, status, message=""):
        return LipSDPResult(value, solver_value, status, label, time.perf_counter() - start, method, message=message)

    try:
        lams, rho_solver = _solve(spec, form, name)
    except Exception as exc:  # any solver failure is inconclusive, never a pass
        return finish(None, None, "inconclusive", f"solver failed: {type(exc).__name__}: {exc}")
    solver_value = float(np.sqrt(max(rho_solver, 0.0))) if np.isfinite(rho_solver) else None
    if lams is None:
        return finish(None, solver_value, "inconclusive", "solver returned no multipliers")
    try:
        rho = _certify(spec, lams, nudge)
    except (ValueError, np.linalg.LinAlgError) as exc:  # e.g. non-finite multipliers
        return finish(None, solver_value, "inconclusive", f"certification failed: {exc}")
    if rho is None:
        return finish(None, solver_value, "inconclusive", "the multipliers could not be certified")
    return finish(float(round_up(np.sqrt(rho))), solver_value, "certified")


def spectral_product_bound(spec: MLPSpec) -> SpectralBoundResult:
    """Naive baseline ``L <= prod_k ||W_k||_2`` (activation slopes <= 1), each norm certified.

    Each ``||W_k||_2^2 <= s`` is proven by showing ``s I - W_k^T W_k`` positive definite
    (Rump 2006) with the rounding of ``W_k^T W_k`` bounded entrywise; products rounded up.
    """
    norms = tuple(_norm_bound(w) for w in spec.weights)
    value = 1.0
    for n in norms:
        value = float(round_up(value * n))
    return SpectralBoundResult(value, norms, "product of certified spectral norms (Rump 2006 PSD test)")


# --- solving ---------------------------------------------------------------------------
def _solve(spec: MLPSpec, form: str, solver) -> tuple[list[np.ndarray] | None, float]:
    import cvxpy as cp

    hidden = spec.hidden_widths
    rho = cp.Variable(nonneg=True)
    if form == "neuron":
        lam_vars = [cp.Variable(d, nonneg=True) for d in hidden]
        lam_exprs = lam_vars
    else:
        layer = cp.Variable(len(hidden), nonneg=True)
        lam_exprs = [layer[k] * np.ones(d) for k, d in enumerate(hidden)]
    sizes = (spec.input_dim,) + hidden
    blocks = [[np.zeros((r, c)) for c in sizes] for r in sizes]
    blocks[0][0] = -rho * np.eye(spec.input_dim)
    w_out = spec.weights[-1]
    for k in range(1, len(sizes)):
        tw = cp.diag(lam_exprs[k - 1]) @ spec.weights[k - 1]
        blocks[k][k - 1] = tw
        blocks[k - 1][k] = tw.T
        blocks[k][k] = -2 * cp.diag(lam_exprs[k - 1])
    blocks[-1][-1] = blocks[-1][-1] + w_out.T @ w_out
    problem = cp.Problem(cp.Minimize(rho), [cp.bmat(blocks) << 0])
    if callable(solver):
        solver(problem)
    else:
        problem.solve(solver=solver.upper())
    if problem.status not in ("optimal", "optimal_inaccurate") or rho.value is None:
        raise RuntimeError(f"solver status {problem.status}")
    if form == "neuron":
        lams = [None if v.value is None else np.asarray(v.value, dtype=np.float64) for v in lam_vars]
    else:
        lams = [None if layer.value is None else np.full(d, float(layer.value[k])) for k, d in enumerate(hidden)]
    return (None if any(v is None for v in lams) else lams), float(rho.value)


# --- certification ---------------------------------------------------------------------
def _certify(spec: MLPSpec, lams: list[np.ndarray], nudge: float) -> float | None:
    """Smallest certified ``rho`` for the (nudged, repaired) multipliers, or None.

    At the SDP optimum the hidden block ``-R`` of ``-M`` is typically singular, so a solver's
    multipliers often leave it slightly indefinite. They are repaired by mixing in a little of
    a strictly feasible ``T0`` (:func:`_interior_multipliers`): ``-R`` is affine in ``T``, so
    ``(1 - theta) T + theta T0`` has a definite hidden block for small ``theta``, at a cost
    of about ``theta (rho_0 - rho)`` in ``rho``.
    """
    flat = np.concatenate(lams)
    top = float(np.max(flat)) if flat.size and np.all(np.isfinite(flat)) else 0.0
    if top <= 0.0:
        return None
    lams = [np.maximum(l, nudge * top) for l in lams]
    interior = _interior_multipliers(spec)
    for theta in (0.0, 1e-9, 1e-8, 1e-7, 1e-6, 1e-5, 1e-4, 1e-3):
        mixed = [(1.0 - theta) * l + theta * l0 for l, l0 in zip(lams, interior)]
        rho = _certify_multipliers(spec, mixed)
        if rho is not None:
            return rho
    return None


def _interior_multipliers(spec: MLPSpec) -> list[np.ndarray]:
    """Layer multipliers with a definite hidden block: ``l_K = ||W_L||^2``, ``l_k = l_{k+1} ||W_{k+1}||^2``.

    By backward Schur complements each diagonal block keeps ``>= l_k I`` (with 2x slack).
    """
    hidden = spec.hidden_widths
    norms = [float(np.linalg.norm(w, 2)) ** 2 for w in spec.weights]
    level = norms[-1] if norms[-1] > 0 else 1.0
    out = [np.empty(0)] * len(hidden)
    for k in range(len(hidden) - 1, -1, -1):
        out[k] = np.full(hidden[k], level)
        level *= norms[k] if norms[k] > 0 else 1.0
    return out


def _certify_multipliers(spec: MLPSpec, lams: list[np.ndarray]) -> float | None:
    """Certified ``rho`` for fixed multipliers, or None.

    ``-M = [[rho I, -Q^T], [-Q, -R]]``; ``-M - sI >= 0`` iff ``-R - sI > 0`` and
    ``rho >= s + lambda_max(Q^T (-R - sI)^{-1} Q)``. Choosing ``s`` a few times above the
    shift that the definiteness proof needs makes the proof succeed; it is then done
    rigorously by :func:`certify_positive_definite`.
    """
    base, err = _assemble_negative_lmi(spec, lams)
    n0 = spec.input_dim
    hid, q = base[n0:, n0:], base[n0:, :n0]
    n = base.shape[0]
    err_norm = float(np.max(err.sum(axis=1)))
    shift = 0.0
    for _ in range(_SHIFT_TRIES):
        rho = _schur_rho(hid, q, shift)
        if rho is None:
            return None
        candidate = float(round_up(rho * (1.0 + 1e-9)))
        matrix = base.copy()
        matrix[np.arange(n0), np.arange(n0)] = candidate
        if certify_positive_definite(matrix, err).is_definite:
            return candidate
        trace = n0 * candidate + float(np.trace(hid))
        shift = max(4.0 * (2 * (n + 2) * U * trace + err_norm), 10.0 * shift)
    return None


def _schur_rho(hid: np.ndarray, q: np.ndarray, shift: float) -> float | None:
    """``shift + lambda_max(Q^T (H - shift I)^{-1} Q)`` in float64, or None if not definite."""
    try:
        chol = np.linalg.cholesky(hid - shift * np.eye(hid.shape[0]))
    except np.linalg.LinAlgError:
        return None
    y = scipy.linalg.solve_triangular(chol, q, lower=True)
    value = shift + float(np.max(np.linalg.eigvalsh(y.T @ y)))
    return value if np.isfinite(value) else None


def _assemble_negative_lmi(spec: MLPSpec, lams: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """``-M(0, T)`` assembled exactly symmetric, and an entrywise bound of its rounding error."""
    sizes = (spec.input_dim,) + spec.hidden_widths
    offsets = np.concatenate([[0], np.cumsum(sizes)])
    n = int(offsets[-1])
    mat = np.zeros((n, n))
    err = np.zeros((n, n))
    for k in range(1, len(sizes)):
        rows = slice(offsets[k], offsets[k + 1])
        cols = slice(offsets[k - 1], offsets[k])
        tw = -(lams[k - 1][:, None] * spec.weights[k - 1])
        tw_err = round_up(2 * U * np.abs(tw) + ETA)
        mat[rows, cols], mat[cols, rows] = tw, tw.T
        err[rows, cols], err[cols, rows] = tw_err, tw_err.T
        mat[rows, rows] = np.diag(2.0 * lams[k - 1])
    last = slice(offsets[-2], offsets[-1])
    block, block_err = _shifted_gram(spec.weights[-1], 0.0)
    block = block + mat[last, last]
    mat[last, last] = block
    err[last, last] = round_up(block_err + round_up(2 * U * np.abs(block)))
    return mat, err


def _shifted_gram(w: np.ndarray, s: float) -> tuple[np.ndarray, np.ndarray]:
    """``s I - fl(W^T W)`` (symmetrised) and the part of the error bound from ``W^T W``."""
    m = w.shape[0]
    gram = np.triu(w.T @ w)
    gram = gram + np.triu(gram, 1).T
    mag = np.abs(w).T @ np.abs(w)
    mag = np.maximum(mag, mag.T)
    err = round_up(round_up(gamma(2 * m) * mag) + 3 * (m + 1) * ETA)
    return s * np.eye(w.shape[1]) - gram, err


def _norm_bound(w: np.ndarray) -> float:
    """Certified upper bound of ``||W||_2``: ``s I - W^T W > 0`` proven for ``s`` slightly above."""
    if not np.any(w):
        return 0.0
    if w.shape[0] < w.shape[1]:
        w = w.T  # W W^T and W^T W share their nonzero eigenvalues; use the smaller Gram matrix
    est = float(np.linalg.norm(w, 2)) ** 2
    for margin in (1e-12, 1e-10, 1e-8, 1e-6, 1e-4, 1e-2):
        s = float(round_up(est * (1.0 + margin)))
        mat, gram_err = _shifted_gram(w, s)
        err = round_up(gram_err + round_up(2 * U * np.abs(mat)))
        if certify_positive_definite(mat, err).is_definite:
            return float(round_up(np.sqrt(s)))
    return float("inf")
