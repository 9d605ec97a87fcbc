"""Lower bounds of f's Lipschitz constants that the data prove, against the bounds a user states.

For two samples ``z_i = (y_i, v_i)``, ``z_j`` whose labels differ from f by at most ``m_i``, ``m_j``
(the labels' mismatch with f's formula; where f has none, the stated ``label_noise``, or 0 where
the labels are taken as exact values of f),
``||xdot_i - xdot_j|| - m_i - m_j <= ||f(z_i) - f(z_j)|| <= L ||z_i - z_j||`` for every Lipschitz
constant L of f on a convex set holding both. So each difference quotient is a lower bound of
L_f on X x U, and of a stated per-box bound on every box that holds both samples. A stated bound
below one is contradicted by the data (or the labels are not values of f): a check that rests on
it fails, naming both numbers, rather than pass under assumptions that cannot both hold.

Only near pairs are compared (each sample with its nearest neighbours in (x, u)): a quotient is
largest where the samples are close, and the count stays linear in the samples.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np
import torch
from scipy.spatial import cKDTree

from verify.arithmetic._interval import Interval, euclidean_norm, round_down, round_up
from coils.systems import in_xu, xu_box
from coils.data import LABEL_TOLERANCE, rounding_allowance
from verify.bounds._data_terms import TORCH_F_TOLERANCE
from verify.bounds._lipschitz import jacobian_norms, sample_points, true_lipschitz_on_boxes
from verify.bounds._torch_f import torch_f_at
from verify.certificate._numbers import said
from verify.certificate._result import Term

#: Nearest neighbours of each sample whose quotients are computed.
NEIGHBOURS = 4


@dataclass(frozen=True)
class Quotients:
    """The pairs compared (indices into the samples, i < j), their boxes' corners and their
    difference quotients, each rounded down (a lower bound of any Lipschitz constant of f on a
    convex set holding both samples)."""

    i: np.ndarray
    j: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    lower: np.ndarray

    @property
    def largest(self) -> int | None:
        """Index of the pair with the largest quotient (None: no pair)."""
        return int(np.argmax(self.lower)) if len(self.lower) else None


def difference_quotients(points: np.ndarray, xdot: np.ndarray, mismatch=0.0,
                         neighbours: int = NEIGHBOURS) -> Quotients:
    """``(||xdot_i - xdot_j|| - m_i - m_j) / ||z_i - z_j||`` over each sample's nearest
    neighbours in ``points`` (rows z = (x, u)), ``mismatch`` the labels' error bounds (one for
    all, or one per sample), numerator rounded down and denominator rounded up (interval
    arithmetic), so each quotient is a lower bound (module docstring)."""
    z, labels = np.asarray(points, dtype=np.float64), np.asarray(xdot, dtype=np.float64)
    error = round_up(np.broadcast_to(np.asarray(mismatch, dtype=np.float64), (len(z),)))
    k = min(neighbours + 1, len(z))
    if k < 2:
        empty = np.zeros(0, dtype=np.int64)
        return Quotients(empty, empty, z[:0], z[:0], np.zeros(0))
    _, index = cKDTree(z).query(z, k=k)
    i = np.repeat(np.arange(len(z)), k - 1)
    j = index[:, 1:].reshape(-1)
    pairs = np.unique(np.sort(np.stack([i, j], axis=1), axis=1), axis=0)
    i, j = pairs[:, 0], pairs[:, 1]
    gap = euclidean_norm(Interval(labels[i]) - Interval(labels[j]), axis=1)
    distance = euclidean_norm(Interval(z[i]) - Interval(z[j]), axis=1)
    both = np.where(error[i] == error[j], 2.0 * error[i], round_up(error[i] + error[j]))  # doubling is exact
    numerator = np.maximum(round_down(gap.lo - both), 0.0)
    apart = np.any(z[i] != z[j], axis=1)  # at the same (x, u), labels further apart than their errors fit no f
    with np.errstate(divide="ignore", invalid="ignore"):
        lower = np.where(apart, np.maximum(round_down(numerator / distance.hi), 0.0),
                         np.where(numerator > 0, np.inf, 0.0))
    return Quotients(i, j, np.minimum(z[i], z[j]), np.maximum(z[i], z[j]), lower)


def data_lower_term(quotients: Quotients, labels_assumed: bool) -> Term:
    """The largest quotient as the term ``L_f_data_lower``."""
    distinct = quotients.lower[np.any(quotients.lo != quotients.hi, axis=1)]  # pairs at one point: no quotient
    value = float(distinct.max()) if len(distinct) else None
    basis = ("less the two labels' stated error bounds (label_noise, where stated; else the labels taken as exact "
             f"values of f) and their rounding ({LABEL_TOLERANCE:g} (1 + max ||xdot||) each), an assumption: f has "
             "no formula" if labels_assumed
             else "less twice the labels' mismatch with f's formula")
    return Term(value, "lower_bound", f"largest difference quotient ||xdot_i - xdot_j|| / ||z_i - z_j|| over "
                f"{len(distinct)} pairs of nearest samples in (x, u), rounded down, {basis}")


def contradiction(quotients: Quotients, rows: np.ndarray, stated_global: float | None,
                  stated_per_box: Callable[[np.ndarray, np.ndarray], np.ndarray] | None) -> str | None:
    """Why the stated bounds of f's rate of change contradict the data, or None: the stated
    L_f below the largest quotient, or a stated per-box bound below the quotient of a pair on the
    smallest box holding both samples. The sentence names both numbers and the two samples by
    their ``rows`` in the data (counted from 0)."""
    where = quotients.largest
    if where is None:
        return None
    samples = lambda k: f"rows {rows[quotients.i[k]]} and {rows[quotients.j[k]]} of the data, counted from 0"
    if np.isinf(quotients.lower[where]):
        return (f"two samples ({samples(where)}) lie at the same (x, u) with labels further apart than their errors "
                "allow: no f takes both values, whatever its Lipschitz constant")
    if stated_global is not None and stated_global < quotients.lower[where]:
        return (f"the stated L_f = {said(stated_global, 'assumption')} is below "
                f"{said(float(quotients.lower[where]), 'lower_bound')}, a lower bound of L_f that the data prove "
                f"(the difference quotient of {samples(where)})")
    if stated_per_box is not None:
        stated = np.asarray(stated_per_box(quotients.lo, quotients.hi), dtype=np.float64).reshape(-1)
        below = np.flatnonzero(stated < quotients.lower)
        if len(below):
            k = below[np.argmax(quotients.lower[below] - stated[below])]
            return (f"the stated per-box bound {said(float(stated[k]), 'assumption')} on the smallest box holding "
                    f"{samples(k)} is below {said(float(quotients.lower[k]), 'lower_bound')}, their difference "
                    "quotient, a lower bound of f's Lipschitz constant there")
    return None


#: How far above a stated bound torch_f's Jacobian norm at a point must be to refute it, relative:
#: the Jacobian's rounding (a torch_f that computes in float32 rounds at 1e-7).
JACOBIAN_TOLERANCE = 1e-6


def sampled_rates(system, count: int, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, str] | None:
    """Where and how fast ``torch_f`` is seen to change: small boxes of (x, u) (``lo``, ``hi``),
    a lower bound (up to rounding) of every Lipschitz constant of f on each, and how they were
    found; None without torch_f. At the points of
    :func:`verify.bounds._lipschitz.sample_points` ``(system, count, seed)``: the Jacobian norm by
    autograd on a box of 1e-6 of X x U's widths around each; where autograd cannot differentiate
    torch_f (a simulator through numpy), the difference quotient of torch_f's values between the
    point and one 1e-3 of the widths away, less their rounding as the label check allows it
    (:data:`verify.bounds._data_terms.TORCH_F_TOLERANCE`), on the box holding both."""
    if system.torch_f is None or count < 1:
        return None
    points = sample_points(system, count, seed)
    lo, hi = xu_box(system)
    norms = jacobian_norms(system, points)
    if not isinstance(norms, str):
        known = np.isfinite(norms)
        step = 1e-6 * (hi - lo)
        return (np.maximum(points[known] - step, lo), np.minimum(points[known] + step, hi), norms[known],
                f"by autograd at {count} random points of X x U (seed {seed}), an estimate of L_f from below")
    other = np.clip(points + 1e-3 * (hi - lo) * np.random.default_rng(seed + 1).uniform(-1, 1, points.shape), lo, hi)
    values = [torch_f_at(system, z)[1].detach().to(torch.float64).numpy() for z in (points, other)]
    size = lambda v: np.linalg.norm(v, axis=1)
    rounding = TORCH_F_TOLERANCE * (2 + size(values[0]) + size(values[1]))
    distance = size(points - other) * (1 + 1e-12)
    with np.errstate(invalid="ignore", divide="ignore"):
        rates = (size(values[0] - values[1]) - rounding) / distance
    known = np.isfinite(rates) & (distance > 0)
    return (np.minimum(points, other)[known], np.maximum(points, other)[known], rates[known],
            f"by difference quotients of torch_f's values at {count} random pairs of points of X x U 1e-3 of its "
            f"widths apart (seed {seed}; autograd: {norms}), lower bounds of L_f")


def sampled_contradiction(system, stated_global: float | None, count: int, seed: int) -> str | None:
    """Why the stated bounds of f's rate of change are below what ``torch_f`` itself shows, or
    None: a rate of :func:`sampled_rates` above the stated L_f, or above the stated per-box bound
    on its box, by more than :data:`JACOBIAN_TOLERANCE` relative. A Jacobian norm at a point,
    or a difference quotient, is a lower bound of f's Lipschitz constant on every convex set
    around the point (or holding both points)."""
    if stated_global is None and system.local_lipschitz is None:
        return None
    found = sampled_rates(system, count, seed)
    if found is None or not len(found[2]):
        return None
    box_lo, box_hi, rates, where = found
    tolerance = 1.0 + JACOBIAN_TOLERANCE
    kind = "Jacobian norm" if where.startswith("by autograd") else "rate of change"
    if stated_global is not None and rates.max() > stated_global * tolerance:
        return (f"the stated L_f = {said(stated_global, 'assumption')} is below {float(rates.max()):.9g}, "
                f"the largest {kind} of torch_f {where}")
    per_box = true_lipschitz_on_boxes(system)
    if per_box is not None:
        stated = per_box(box_lo, box_hi)
        over = np.flatnonzero(rates > stated * tolerance)
        if len(over):
            k = over[np.argmax(rates[over] - stated[over])]
            centre = np.array2string(0.5 * (box_lo[k] + box_hi[k]), precision=4)
            return (f"the stated per-box bound {said(float(stated[k]), 'assumption')} on a box of at most 1e-3 of "
                    f"X x U's widths around the point {centre} is below {float(rates[k]):.9g}, the {kind} of "
                    f"torch_f there {where}")
    return None


def stated_bounds_check(system, lf: Term, x: np.ndarray, u: np.ndarray, xdot: np.ndarray, mismatch,
                        labels_assumed: bool, rows: np.ndarray | None = None,
                        samples: tuple[int, int] = (0, 0)) -> tuple[Term, str | None]:
    """The term ``L_f_data_lower`` from the samples inside X x U (``mismatch``: the labels'
    error bounds, one for all or one per sample; ``rows``: the samples' rows in the data file, default their
    order), and why the stated bounds of f's rate of change (a stated L_f, a stated
    ``local_lipschitz``) contradict the data, or else ``torch_f``'s Jacobian at ``samples``
    = (count, seed) random points (:func:`sampled_contradiction`), or None."""
    inside = in_xu(system, x, u)
    rows = np.arange(len(x)) if rows is None else np.asarray(rows)
    error = np.broadcast_to(np.asarray(mismatch, dtype=np.float64), (len(x),))
    if labels_assumed:  # a label taken as f's value is still its rounding: two a few ulps apart refute nothing
        error = round_up(error + rounding_allowance(xdot))
    quotients = difference_quotients(np.hstack([x, u])[inside], xdot[inside], error[inside])
    stated = lf.value if lf.kind == "assumption" else None
    per_box = true_lipschitz_on_boxes(system) if system.rhs is None else None  # the stated one, checked
    return (data_lower_term(quotients, labels_assumed),
            contradiction(quotients, rows[inside], stated, per_box) or sampled_contradiction(system, stated, *samples))
