"""Sound Lipschitz bounds of a network restricted to a box, by branch and bound.

For a C1 map ``g`` on a convex box ``Z``, ``||g(z) - g(z')|| <= sup_{Z} ||J_g||_2 ||z - z'||``
(mean value inequality), so an upper bound of ``sup_Z ||J_g(z)||_2`` is a Lipschitz constant of
``g`` on ``Z``. With 2-3 inputs this is far tighter than any global bound (docs/design.md section 6: 4.06 vs
LipSDP 10.4 on a trained Van der Pol model).

Bound on a sub-box: a first-order Taylor model ``J(c + d) in P + sum_l Q_l d_l + R``
(:func:`taylor_jacobian_model`) or, for any composite function, an interval Jacobian from a
centred jet (:class:`~verify.arithmetic._centered.CenteredJet`). Two norm bounds are taken and the
smaller kept: (i) the largest spectral norm over the entrywise interval hull, attained at one
of its corner matrices (the norm is convex in the entries and a convex function attains its
maximum over a polytope at a vertex); for at most 8 entries every corner's norm is evaluated in
interval arithmetic from the closed form of the largest eigenvalue of a 1x1 or 2x2 Gram matrix,
larger matrices use ``||J||_2 <= min(sqrt(||M||_1 ||M||_inf), ||M||_F)`` with ``M`` the entrywise
magnitude; (ii) the affine part ``P + sum_l Q_l d_l`` maximised over the corners of the box
(convex in ``d``) plus the Frobenius norm of the remainder.
"""

from __future__ import annotations

import time
from dataclasses import dataclass


import numpy as np

from verify.arithmetic import _interval as iv
from verify.arithmetic._partition import refine_max
from verify.arithmetic._interval import Interval, round_up, sqrt
from verify.arithmetic._network import MLPSpec

_MAX_CORNER_ENTRIES = 8
_MAX_OFFSET_CORNER_DIM = 6


@dataclass(frozen=True)
class DomainLipschitzResult:
    """Upper bound of ``sup_Z ||J_g||_2``, i.e. a Lipschitz constant of ``g`` on the box ``Z``."""

    upper: float
    lower_estimate: float
    boxes: int
    converged: bool
    seconds: float
    method: str
    kind: str = "upper_bound"


def domain_lipschitz_bound(
    spec: MLPSpec,
    lo,
    hi,
    *,
    rel_tol: float = 0.02,
    max_boxes: int = 2_000_000,
    max_seconds: float = 60.0,
    batch_boxes: int = 512,
) -> DomainLipschitzResult:
    """Sound upper bound of ``sup_{z in [lo, hi]} ||J_g(z)||_2`` for the network ``g = spec``.

    Branch and bound (:func:`verify.arithmetic._partition.refine_max`) over first-order Taylor models of the
    Jacobian (:func:`taylor_jacobian_norm_bound`); boxes are split along the side that moves
    the first-layer pre-activations most (``width_j ||W_1[:, j]||``). The lower estimate is
    the largest float64 Jacobian norm sampled at sub-box centres.
    """

    def bound_fn(los, his):
        return taylor_jacobian_norm_bound(spec, los, his)

    def sample_fn(points):
        return np.linalg.norm(spec.jacobian(points), 2, axis=(1, 2))

    start = time.perf_counter()
    weights = np.linalg.norm(spec.weights[0], axis=0) + 1e-12
    res = refine_max(bound_fn, sample_fn, lo, hi, splits=1, rel_tol=rel_tol, max_boxes=max_boxes,
                     batch=batch_boxes, deadline=time.monotonic() + max_seconds, split_weights=weights)
    method = ("first-order Taylor models of the Jacobian (outward rounding), max spectral norm over "
              "corner matrices, branch and bound over the box")
    return DomainLipschitzResult(res.upper_bound(), res.lower_estimate(), res.boxes_evaluated, res.converged,
                                 time.perf_counter() - start, method)


def taylor_jacobian_model(spec: MLPSpec, lo: np.ndarray, hi: np.ndarray) -> tuple[Interval, ...]:
    """First-order Taylor model of the Jacobian of an MLP over boxes.

    Returns ``P`` [B, m, n], ``Q`` [B, m, n, n], ``R`` [B, m, n] and ``D`` [B, n] with
    ``J(c + d) in P + sum_l Q[..., l] d_l + R`` for every ``d`` in ``D`` (``c`` the box centre).

    Every quantity ``v(c + d)`` is carried as ``p + sum_l q_l d_l + r`` with thin intervals
    ``p, q`` (rounding only) and an interval remainder ``r`` (Berz and Makino's Taylor models,
    first order). Affine maps act exactly on the coefficients, so the cancellations that
    interval matrix products lose are kept; only the second-order remainder meets ``|W|``.
    Activations use Taylor's theorem with Lagrange remainder about the float point ``p*``:
    ``s(z) = s(p*) + s'(p*)(z - p*) + s''(xi)(z - p*)**2 / 2`` for values and the same one
    order higher for slopes (tanh); the smoothed ReLU's slope, only Lipschitz, gets the
    mean-value form ``s'(z) - s'(p*) in [s''(Z)] (z - p*)`` (Clarke). ``Z`` encloses ``z``
    over the box and ``p*``, hence every intermediate point ``xi``. Plain interval enclosures are propagated alongside; wherever one is
    narrower than a model's remainder, the model is replaced by it (``q = 0``), which keeps
    large boxes, where the remainders blow up, about as good as interval arithmetic.
    """
    c = 0.5 * (lo + hi)
    offset = Interval(lo, hi) - c
    b, n = lo.shape
    eye = np.broadcast_to(np.eye(n), (b, n, n))
    value = (_thin(c), _thin(eye), _thin(np.zeros((b, n))))
    jac = (_thin(eye), _thin(np.zeros((b, n, n, n))), _thin(np.zeros((b, n, n))))
    value_box, jac_box = Interval(lo, hi), _thin(eye)
    d = spec.smooth_relu_width
    for w, bias in zip(spec.weights[:-1], spec.biases[:-1]):
        p, q, r = value[0].matmul_point(w) + bias, _matmul_axis(value[1], w, 1), value[2].matmul_point(w)
        jac = tuple(_matmul_axis(t, w, 1) for t in jac)
        jac_box = _matmul_axis(jac_box, w, 1)
        centre = p.mid
        rt = r + (p - centre)
        z = iv.intersect(_model_range(p, q, r, offset), value_box.matmul_point(w) + bias)
        e = iv.intersect((q * offset[:, None, :]).sum(axis=-1) + rt, z - centre)  # range of z - p*
        point = _thin(centre)
        between = z.hull(point)  # every xi between p* and z(x)
        if spec.activation == "tanh":
            s0, s1, s2 = iv.tanh(point), iv.tanh_d1(point), iv.tanh_d2(point)
            slope = (s1, s2[..., None] * q, s2 * rt + 0.5 * iv.tanh_d3(between) * e.square())
            value = (s0, s1[..., None] * q, s1 * rt + 0.5 * iv.tanh_d2(between) * e.square())
            value_box, slope_box = iv.tanh(z), iv.tanh_d1(z)
        else:
            s0, s1 = iv.smooth_relu(point, d), iv.smooth_relu_d1(point, d)
            curv = iv.smooth_relu_d2(between, d)
            slope = (s1, _thin(np.zeros(q.shape)), curv * e)
            value = (s0, s1[..., None] * q, s1 * rt + 0.5 * curv * e.square())
            value_box, slope_box = iv.smooth_relu(z, d), iv.smooth_relu_d1(z, d)
        value, value_box = _tighter(value, value_box, offset)
        slope, slope_box = _tighter(slope, slope_box, offset)
        jac = _scale_rows(slope, jac, offset)
        jac_box = slope_box[..., None] * jac_box
        jac, jac_box = _tighter(jac, jac_box, offset)
    w = spec.weights[-1]
    pj, qj, rj = (_matmul_axis(t, w, 1) for t in jac)
    return pj, qj, rj, offset


def _model_range(p: Interval, q: Interval, r: Interval, offset: Interval) -> Interval:
    """Range of ``p + sum_l q_l d_l + r`` over ``d`` in ``offset`` (``q``'s last axis is ``l``)."""
    d = offset.moveaxis(0, -1)[(None,) * (q.ndim - 2)].moveaxis(-1, 0)  # [B, 1, ..., n]
    return p + (q * d).sum(axis=-1) + r


def _tighter(model: tuple, box: Interval, offset: Interval) -> tuple[tuple, Interval]:
    """Per entry, replace a model by the interval ``box`` where its remainder alone is wider.

    (A model wider than the box can still be better downstream, where affine maps cancel its
    linear parts; a remainder wider than the box cannot.) The box is then intersected with the
    model's range.
    """
    p, q, r = model
    narrower = box.width < r.width
    if not np.any(narrower):
        return model, box
    box = iv.intersect(box, _model_range(p, q, r, offset))
    m = box.mid
    offset_rad = box - m
    p = Interval._raw(np.where(narrower, m, p.lo), np.where(narrower, m, p.hi))
    q = Interval._raw(np.where(narrower[..., None], 0.0, q.lo), np.where(narrower[..., None], 0.0, q.hi))
    r = Interval._raw(np.where(narrower, offset_rad.lo, r.lo), np.where(narrower, offset_rad.hi, r.hi))
    return (p, q, r), box


def _scale_rows(slope: tuple, jac: tuple, offset: Interval) -> tuple:
    """Model of ``diag(s) J`` from models of the slopes ``s`` [B, d] and of ``J`` [B, d, n].

    ``(s0 + Ls + rs)(P + LJ + R) = s0 P + (s0 LJ + Ls P) + [Ls LJ + s0 R + rs (P + LJ + R) + Ls R]``
    with ``Ls``, ``LJ`` the linear parts (bracket: ranges, the new remainder).
    """
    s0, sq, sr = slope
    pj, qj, rj = jac
    ls = (sq * offset[:, None, :]).sum(axis=-1)[..., None]
    outer = sq[:, :, None, :] * pj[..., None]
    if iv.is_zero(qj) and iv.is_zero(rj):  # first layer: J = W_1 exactly
        return s0[..., None] * pj, outer, sr[..., None] * pj
    lj = (qj * offset[:, None, None, :]).sum(axis=-1)
    rj = ls * lj + s0[..., None] * rj + sr[..., None] * (pj + lj + rj) + ls * rj
    return s0[..., None] * pj, s0[..., None, None] * qj + outer, rj


def taylor_jacobian_norm_bound(spec: MLPSpec, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Upper bounds of ``sup_box ||J(x)||_2`` per box from :func:`taylor_jacobian_model`."""
    return taylor_model_norm_bound(taylor_jacobian_model(spec, lo, hi))


def taylor_model_norm_bound(model: tuple[Interval, ...], minus: Interval | None = None) -> np.ndarray:
    """Upper bounds of ``sup ||J(x) - S||_2`` per box, from a model ``(P, Q, R, D)`` of
    :func:`taylor_jacobian_model` and ``S`` ranging over the interval matrix ``minus`` [B, m, n]
    (none: ``S = 0``).

    The smaller of the corner bound of the entrywise hull and the second-order form of
    :func:`_taylor_norm_bound` (affine part maximised over the corners of the box). ``S`` joins
    the remainder ``R``: the difference of two interval matrices is an interval matrix, so the
    hull's corners stay exact.
    """
    pj, qj, rj, offset = model
    if minus is not None:
        rj = rj - minus
    hull = pj + (qj * offset[:, None, None, :]).sum(axis=-1) + rj
    return np.minimum(interval_spectral_norm_bound(hull), _taylor_norm_bound(pj + rj, qj, offset))


def _thin(a: np.ndarray) -> Interval:
    return Interval._raw(a, a)


def _matmul_axis(x: Interval, w: np.ndarray, axis: int) -> Interval:
    """Enclosure of ``W`` applied along ``axis`` of ``x`` (``x.moveaxis(axis, -1) @ W.T``)."""
    if iv.is_zero(x):  # W 0 = 0 exactly
        shape = list(x.shape)
        shape[axis] = w.shape[0]
        return _thin(np.zeros(shape))
    return x.moveaxis(axis, -1).matmul_point(w).moveaxis(-1, axis)


def _taylor_norm_bound(jc: Interval, hess: Interval, offset: Interval) -> np.ndarray:
    """``sup ||J(x)||_2`` over ``x = c + d``, ``d`` in ``offset``, from ``J(c)`` and ``H`` on the box.

    ``J(x) = J(c) + sum_l H_l(xi) d_l`` (mean value theorem), ``H_l(xi) = Hm_l + e_l`` with
    ``|e_l| <= Hr_l`` (midpoint and radius of the interval Hessian). The affine part
    ``J(c) + sum_l Hm_l d_l`` has a norm convex in ``d``, maximal at a corner of the offset box;
    the rest is bounded entrywise by ``R = sum_l Hr_l |d_l| + rad J(c)`` and
    ``||R||_2 <= ||R||_F``. This keeps the correlation between entries that an entrywise hull
    loses. Returns +inf (no bound) above 6 box dimensions.
    """
    b, m, n = jc.shape
    if n > _MAX_OFFSET_CORNER_DIM:
        return np.full(b, np.inf)
    bits = ((np.arange(2**n)[:, None] >> np.arange(n)) & 1).astype(bool)
    d = np.where(bits[None], offset.hi[:, None, :], offset.lo[:, None, :])  # [B, C, n]
    jm, hm = jc.mid, hess.mid
    point = Interval._raw(jm, jm)[:, None] + (Interval._raw(hm, hm)[:, None] * d[:, :, None, None, :]).sum(axis=-1)
    c = point.shape[1]
    mids = point.mid.reshape(b * c, m, n)
    small = min(m, n) <= 2
    affine = (_small_matrix_norm_bound(mids) if small else _magnitude_norm_bound(np.abs(mids))).reshape(b, c)
    affine = np.max(round_up(affine + _frobenius_bound(point.rad.reshape(b * c, m, n)).reshape(b, c)), axis=1)
    rest = (Interval._raw(hess.rad, hess.rad) * offset.mag()[:, None, None, :]).sum(axis=-1) + jc.rad
    return round_up(affine + _frobenius_bound(rest.hi))


def interval_spectral_norm_bound(jac: Interval) -> np.ndarray:
    """Upper bounds of ``max ||J||_2`` over interval matrices ``jac`` [B, m, n] -> [B].

    Exact maximum over the corner matrices (up to outward rounding) when ``m n <= 8``,
    otherwise ``min(sqrt(||M||_1 ||M||_inf), ||M||_F)`` of the magnitude matrix ``M``.
    """
    b, m, n = jac.shape
    if m * n > _MAX_CORNER_ENTRIES:
        return _magnitude_norm_bound(jac.mag())
    e = m * n
    bits = ((np.arange(2**e)[:, None] >> np.arange(e)) & 1).astype(bool)
    corners = np.where(bits[None], jac.hi.reshape(b, 1, e), jac.lo.reshape(b, 1, e))
    norms = _small_matrix_norm_bound(corners.reshape(b * 2**e, m, n))
    return norms.reshape(b, 2**e).max(axis=1)


def _small_matrix_norm_bound(a: np.ndarray) -> np.ndarray:
    """Upper bounds of ``||A||_2`` for point matrices [K, m, n] with ``min(m, n) <= 2``.

    ``||A||_2^2 = lambda_max(G)`` with ``G`` the smaller Gram matrix: ``sum a_i^2`` (1 row) or
    ``(p + r)/2 + sqrt(((p - r)/2)^2 + q^2)`` for ``G = [[p, q], [q, r]]``, in interval arithmetic.
    """
    if a.shape[1] > a.shape[2]:
        a = np.swapaxes(a, 1, 2)
    rows = Interval._raw(a, a)
    if a.shape[1] == 1:
        lam = _nonneg(rows[:, 0, :].square().sum(axis=-1))
    else:
        p = rows[:, 0, :].square().sum(axis=-1)
        r = rows[:, 1, :].square().sum(axis=-1)
        q = (rows[:, 0, :] * rows[:, 1, :]).sum(axis=-1)
        disc = _nonneg((0.5 * (p - r)).square() + q.square())
        lam = _nonneg(0.5 * (p + r) + sqrt(disc))
    return sqrt(lam).hi


def _magnitude_norm_bound(mag: np.ndarray) -> np.ndarray:
    """``min(sqrt(max col sum * max row sum), sqrt(sum of squares))`` of ``mag`` [B, m, n], rounded up."""
    m = Interval._raw(mag, mag)
    row = m.sum(axis=2).hi.max(axis=1)
    col = m.sum(axis=1).hi.max(axis=1)
    holder = sqrt(Interval._raw(row, row) * Interval._raw(col, col)).hi
    return np.minimum(holder, _frobenius_bound(mag))


def _frobenius_bound(mag: np.ndarray) -> np.ndarray:
    """Upper bound of ``||M||_F`` (hence of ``||M||_2``) for nonnegative ``mag`` [B, m, n]."""
    m = Interval._raw(mag, mag)
    return sqrt(_nonneg(m.square().sum(axis=2).sum(axis=1))).hi


def _nonneg(x: Interval) -> Interval:
    """Intersect with ``[0, inf)``: for quantities known to be nonnegative (sums of squares)."""
    return Interval._raw(np.maximum(x.lo, 0.0), np.maximum(x.hi, 0.0))


