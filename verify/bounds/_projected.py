"""The Jacobian of the projected model f* over boxes of (x, u), for L_f* (Theorem 2).

For the general variant, eq. (9) with the floor of eq. (15) reads

    f*(x, u) = g_f(x, u) - g_f(0, u*(0)) - c(x),   c(x) = g s,   s = ReLU(w) / Q,

with ``g = gradV(x)``, ``f = f_hat(x, u*(x))``, ``w = g^T f + alpha V``, ``q = ||g||^2`` and
``Q = max(q, eps_proj)``. The correction ``c`` depends on x alone, so the Jacobian is
``J_f* = J_gf(x, u) - [C(x), 0]`` with ``C = Dc``. Its parts are enclosed separately, each on
what it depends on: ``J_gf`` over the (x, u) box by the first-order Taylor model of the network's
Jacobian (:func:`verify.bounds._domain_lipschitz.taylor_jacobian_model`) and by centred jets,
``C`` over the box's x-part by interval enclosures (order-2 jets of V, so H = Dg is enclosed).
The difference of the two interval matrices is again an interval matrix, whose spectral norm
is bounded at its corners.

``C`` by the chain rule, with Clarke slopes ``lambda`` of ReLU at ``w`` and ``mu`` of the floor
at ``q`` (1 above the kink, 0 below, [0, 1] across; Clarke 1983, Thm. 2.6.5 and 2.6.6), is
``C = s H + g grad(s)^T`` with ``grad(s) = lambda grad(w) / Q - ReLU(w) mu grad(q) / Q^2``,
``grad(w) = H^T f + J^T g + alpha g`` (``J = Df``) and ``grad(q) = 2 H^T g``. Expanded with the
unit-gradient projector ``Pi = g g^T / q`` (entries in [-1, 1]), ``rho = ReLU(w) / Q``,
``theta = q / Q`` in (0, 1] and ``kappa = mu theta``, the same matrix is

    C = rho (H - 2 kappa Pi H) + lambda (theta Pi (J + alpha I) + (g / Q) (f^T H)).

In this form no ``1 / Q^2`` is enclosed on its own: where ``||g||`` is small, the quotients
``ReLU(w) / Q`` and ``g g^T / Q`` are bounded although their factors' enclosures are not, and the
interval chain rule's ``ReLU(w) grad(q) / Q^2`` loses that correlation. Both enclosures are
computed and intersected (each contains every Clarke Jacobian of c on the box). Where ``w < 0``
is proven on a box, ``rho = lambda = 0``: ``C = 0`` and ``f*`` is ``f_hat`` there.
"""
from __future__ import annotations

import numpy as np

from verify.arithmetic._extract import ModelSpec
from verify.arithmetic._interval import Interval, intersect, sqrt
from verify.bounds import _enclosures as enc
from verify.bounds._domain_lipschitz import interval_spectral_norm_bound, taylor_jacobian_model, taylor_model_norm_bound


def correction_jacobian(spec: ModelSpec, lo: np.ndarray, hi: np.ndarray,
                        centred: bool = True) -> tuple[Interval, Interval]:
    """Enclosure [B, n, n] of every (Clarke) Jacobian of ``c(x) = gradV ReLU(w) / Q`` over x-boxes.

    Parameters
    ----------
    spec : ModelSpec
        A general-variant model (u* continuous).
    lo, hi : ndarray
        Corners of the boxes of x, shape (B, n).
    centred : bool
        Mean-value refined jets (for boxes; plain jets suffice at points, ``lo = hi``).

    Returns
    -------
    correction : Interval
        ``C[b, i, j]`` encloses ``d c_i / d x_j`` on box ``b``: the intersection of the interval
        chain rule (centred jets) and the expanded form of the module docstring.
    w : Interval
        (B,) the enclosure of ``w = gradV^T f_hat(x, u*(x)) + alpha V`` on each box (the
        projection is inactive where ``w < 0``, active where ``w > 0``).
    """
    n = spec.state_dim
    x2 = enc.variables(lo, hi, 2, centred)
    v2 = enc.lyapunov(spec, x2)
    grad_v = enc.components(enc.gradient(v2, n))
    x1 = enc.first_order(x2)
    f_closed = enc.nominal(spec, x1, enc.controller(spec, x1))
    w, q, scale = enc.projection_scale(spec, grad_v, enc.first_order(v2), enc.components(f_closed))
    chain = Interval.concatenate([(g * scale).grad for g in grad_v], axis=1)
    g = enc.stack(grad_v)
    expanded = _expanded(spec, g.val, g.grad, f_closed.val, f_closed.grad, w.val[:, 0],
                         _nonneg(q.val[:, 0]), scale.val[:, 0])
    both = intersect(chain, expanded)
    inactive = (w.val.hi[:, 0] < 0)[:, None, None]  # c = 0 on the whole box: C = 0 exactly
    return Interval._raw(np.where(inactive, 0.0, both.lo), np.where(inactive, 0.0, both.hi)), w.val[:, 0]


def _expanded(spec: ModelSpec, g: Interval, h: Interval, f: Interval, jac: Interval, w: Interval,
              q: Interval, rho: Interval) -> Interval:
    """``rho (H - 2 kappa Pi H) + lambda (theta Pi (J + alpha I) + (g / Q) (f^T H))`` (module docstring).

    ``g``, ``f`` [B, n]; ``h`` (H = Dg), ``jac`` (J = Df) [B, n, n]; ``w``, ``q``, ``rho`` [B].
    """
    n = g.shape[1]
    eps = spec.eps_proj
    slope_relu = enc.kink_slope(w.lo, w.hi, 0.0)
    slope_floor = enc.kink_slope(q.lo, q.hi, eps)
    floored = enc.floor(q, eps)
    theta = intersect(q / floored, Interval(0.0, 1.0))
    kappa = slope_floor * theta
    pi = _projector(g, q)
    pi_h = (pi[:, :, :, None] * h[:, None, :, :]).sum(axis=2)
    pi_j = (pi[:, :, :, None] * (jac + np.eye(n) * spec.alpha)[:, None, :, :]).sum(axis=2)
    f_h = (f[:, :, None] * h).sum(axis=1)
    along = (g / floored[:, None])[:, :, None] * f_h[:, None, :]
    first = rho[:, None, None] * (h - 2.0 * kappa[:, None, None] * pi_h)
    return first + slope_relu[:, None, None] * (theta[:, None, None] * pi_j + along)


def _projector(g: Interval, q: Interval) -> Interval:
    """Enclosure [B, n, n] of ``Pi = g g^T / ||g||^2`` (every entry in [-1, 1], the diagonal in
    [0, 1]; any such matrix where ``g`` may vanish, as ``g g^T = q Pi`` then holds for all)."""
    positive = q.lo > 0
    safe = Interval._raw(np.where(positive, q.lo, 1.0), np.where(positive, q.hi, 1.0))
    unit = g / sqrt(safe)[:, None]
    unit = intersect(Interval._raw(np.where(positive[:, None], unit.lo, -1.0),
                                   np.where(positive[:, None], unit.hi, 1.0)), Interval(-1.0, 1.0))
    pi = unit[:, :, None] * unit[:, None, :]
    diagonal = np.arange(g.shape[1])
    square = unit.square()
    pi.lo[:, diagonal, diagonal] = square.lo
    pi.hi[:, diagonal, diagonal] = square.hi
    return intersect(pi, Interval(-1.0, 1.0))


def _nonneg(x: Interval) -> Interval:
    return Interval._raw(np.maximum(x.lo, 0.0), np.maximum(x.hi, 0.0))


def projected_jacobian_bound(spec: ModelSpec, lo: np.ndarray, hi: np.ndarray,
                             x_scale: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Upper bounds of ``sup ||J_f*||_2`` over boxes of (x, u), and the side of each box to halve.

    Parameters
    ----------
    spec : ModelSpec
        A general-variant model.
    lo, hi : ndarray
        Corners of the boxes, shape (B, n + m), x first.
    x_scale : ndarray
        Widths of X (n,): the x side to halve is the widest relative to them.

    Returns
    -------
    upper : ndarray
        (B,) bounds of the spectral norm of ``J_gf - [C, 0]`` (module docstring), every Clarke
        Jacobian of f* on the box included.
    axis : ndarray
        (B,) the side whose halving should tighten the bound most: an x side where the width
        of C's enclosure exceeds the variation of J_gf along every side, else the side along
        which J_gf varies most (its Taylor coefficient times the width).

    Notes
    -----
    J_gf is enclosed both by the Taylor model of g_f's Jacobian (``[C, 0]`` joins its remainder)
    and by centred jets; the smaller bound is kept (each is sound, neither is always smaller).
    """
    n = spec.state_dim
    x_boxes, index = np.unique(np.hstack([lo[:, :n], hi[:, :n]]), axis=0, return_inverse=True)
    correction = correction_jacobian(spec, x_boxes[:, :n], x_boxes[:, n:])[0][index.reshape(-1)]
    b, p = lo.shape
    zero = np.zeros((b, n, p - n))
    minus = Interval.concatenate([correction, Interval._raw(zero, zero)], axis=2)
    model = taylor_jacobian_model(spec.g_f, lo, hi)
    x, u = enc.split_variables(lo, hi, n)
    jets = enc.nominal(spec, x, u).grad  # centred jets: at times tighter than the Taylor model
    upper = np.minimum(taylor_model_norm_bound(model, minus), interval_spectral_norm_bound(jets - minus))
    variation = np.sqrt((model[1].mag() ** 2).sum(axis=(1, 2))) * (hi - lo)
    spread = 2.0 * np.sqrt((correction.rad ** 2).sum(axis=(1, 2)))
    widest_x = np.argmax((hi[:, :n] - lo[:, :n]) / x_scale, axis=1)
    axis = np.where(spread > variation.max(axis=1), widest_x, np.argmax(variation, axis=1))
    return upper, axis


def projected_jacobian_norm(spec: ModelSpec, points: np.ndarray) -> np.ndarray:
    """``||J_f*||_2`` at points (B, n + m) in float64 (an estimate): g_f's Jacobian minus the
    midpoint of the correction's Jacobian enclosure at the point's x."""
    n = spec.state_dim
    x, index = np.unique(points[:, :n], axis=0, return_inverse=True)
    correction = correction_jacobian(spec, x, x, centred=False)[0].mid[index.reshape(-1)]
    jac = spec.g_f.jacobian(points)
    jac[:, :, :n] -= correction
    return np.linalg.norm(jac, ord=2, axis=(-2, -1))
