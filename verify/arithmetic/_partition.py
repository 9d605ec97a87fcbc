"""Branch and bound of a supremum over a box, keeping the final partition.

For a quantity with a sound per-box upper bound (``bound_fn``) and point values
(``sample_fn``), the maximum of the box bounds over boxes that cover a region is an upper bound
of the supremum over the region; the largest sampled value is a lower estimate. Boxes with the
largest bounds are bisected along their widest (domain-scaled) side until the two meet within
a relative tolerance or the box budget is spent; a bound may also name, per box, the side
to halve (where it knows which variables make it loose). The partition is returned so that the same
bounds answer queries on sub-regions (e.g. ``X`` minus balls of several radii) at no extra cost:
``max`` of the bounds over the boxes that meet a sub-region bounds the supremum over it.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Callable

import numpy as np

from verify._sampling import cells_per_dim
from verify.arithmetic._interval import round_down, round_up

BoxFn = Callable[[np.ndarray, np.ndarray], np.ndarray | tuple[np.ndarray, np.ndarray]]
PointFn = Callable[[np.ndarray], np.ndarray]
Relevance = Callable[[np.ndarray, np.ndarray], np.ndarray]

#: Most boxes of :func:`refine_max`'s initial grid: where the splits asked for exceed it (from
#: about four dimensions on), fewer per side are used (:func:`initial_splits`).
INITIAL_BOXES = 4096


@dataclass(frozen=True)
class Partition:
    """Boxes (lo, hi: (K, p)) covering the domain with upper bounds and centre samples."""

    lo: np.ndarray
    hi: np.ndarray
    upper: np.ndarray
    sampled: np.ndarray
    converged: bool
    out_of_time: bool
    boxes_evaluated: int
    #: with a target: "proved" (bound <= target), "refuted" (a sample > target) or "beyond_budget"
    #: (the boxes still above the target are too many for the budget left to prove it)
    decided: str = ""
    centre_relevant: np.ndarray | None = None  # whether each box's centre lies in the region

    def upper_bound(self, mask: np.ndarray | None = None) -> float:
        """Sound upper bound of the supremum over the union of the selected boxes."""
        values = self.upper if mask is None else self.upper[mask]
        return float(values.max()) if values.size else 0.0

    def lower_estimate_outside_ball(self, n: int, radius: float) -> float:
        """Largest value sampled at the centres of the boxes whose centre (its first n coordinates,
        x) lies in ``{||x|| >= radius}``: values of the function in X minus N_radius, so never above
        its supremum there, whatever region the partition was refined for."""
        centre = 0.5 * (self.lo[:, :n] + self.hi[:, :n])
        return self.lower_estimate(np.sqrt((centre**2).sum(1)) >= radius)

    def lower_estimate(self, mask: np.ndarray | None = None) -> float:
        """Largest value sampled at the centres of the selected boxes that lie in the region
        of interest (a lower estimate of the supremum there)."""
        keep = np.ones(len(self.sampled), bool) if mask is None else mask.copy()
        if self.centre_relevant is not None:
            keep &= self.centre_relevant
        values = self.sampled[keep]
        return float(values.max()) if values.size else 0.0


def grid_boxes(lo: np.ndarray, hi: np.ndarray, splits: int | tuple[int, ...]) -> tuple[np.ndarray, np.ndarray]:
    """A regular grid of boxes covering [lo, hi] (edges shared exactly, so the cover has no gaps)."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    counts = np.broadcast_to(np.asarray(splits), lo.shape)
    edges = [np.linspace(a, b, k + 1) for a, b, k in zip(lo, hi, counts)]
    lows = np.meshgrid(*[e[:-1] for e in edges], indexing="ij")
    highs = np.meshgrid(*[e[1:] for e in edges], indexing="ij")
    return (np.stack([g.ravel() for g in lows], -1), np.stack([g.ravel() for g in highs], -1))


def bisect(lo: np.ndarray, hi: np.ndarray, scale: np.ndarray,
           axis: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Split each box in two along ``axis`` (per box; ``-1`` or None: its widest side relative to
    ``scale``). The children share the cut."""
    widest = np.argmax((hi - lo) / scale, axis=1)
    axis = widest if axis is None else np.where(axis < 0, widest, axis)
    rows = np.arange(len(lo))
    cut = 0.5 * (lo[rows, axis] + hi[rows, axis])
    left_hi, right_lo = hi.copy(), lo.copy()
    left_hi[rows, axis] = cut
    right_lo[rows, axis] = cut
    return np.vstack([lo, right_lo]), np.vstack([left_hi, hi])


def volume_lower(lo: np.ndarray, hi: np.ndarray) -> float:
    """Lower bound of the summed volume of the boxes ``[lo, hi]`` (K, p); of the volume of their
    union where their interiors are disjoint (the cells of a partition).

    Each side is the float difference rounded down (:func:`round_down`: at most the exact side),
    each product of sides rounded down, and the sum (:func:`math.fsum`, correctly rounded)
    rounded down; every step is kept nonnegative, so the result is at most the exact sum.
    """
    sides = np.maximum(round_down(np.asarray(hi, float) - np.asarray(lo, float)), 0.0)
    volumes = sides[:, 0]
    for k in range(1, sides.shape[1]):
        volumes = np.maximum(round_down(volumes * sides[:, k]), 0.0)
    return max(float(round_down(math.fsum(volumes))), 0.0)


def share_lower(volume: float, lo, hi) -> float:
    """Lower bound of ``volume`` (at least 0) over the volume of the box ``[lo, hi]``: the quotient
    by an upper bound of that volume (each side and each product rounded up), rounded down."""
    sides = round_up(np.subtract(hi, lo, dtype=np.float64))
    whole = sides[0]
    for side in sides[1:]:
        whole = round_up(whole * side)
    return max(float(round_down(volume / whole)), 0.0)


def _evaluate(bound_fn: BoxFn, sample_fn: PointFn, lo: np.ndarray, hi: np.ndarray, chunk: int):
    """Bounds, split sides (-1: the default) and centre samples of boxes, ``chunk`` at a time."""
    results = [bound_fn(lo[i:i + chunk], hi[i:i + chunk]) for i in range(0, len(lo), chunk)]
    pairs = [r if isinstance(r, tuple) else (r, np.full(len(r), -1)) for r in results]
    upper = np.concatenate([p[0] for p in pairs])
    axes = np.concatenate([p[1] for p in pairs]).astype(int)
    upper = np.where(np.isnan(upper), np.inf, upper)  # a failed bound is no bound
    centres = 0.5 * (lo + hi)
    sampled = np.concatenate([sample_fn(centres[i:i + chunk]) for i in range(0, len(lo), chunk)])
    return upper, axes, sampled


def initial_splits(splits: int | tuple[int, ...], dims: int) -> int | tuple[int, ...]:
    """The splits per side of :func:`refine_max`'s initial grid of a ``dims``-dimensional box:
    ``splits`` itself where the grid has at most :data:`INITIAL_BOXES` boxes, else each side's
    split capped by :func:`verify._sampling.cells_per_dim` over the sides that are split."""
    counts = np.broadcast_to(np.asarray(splits), (dims,))
    if np.prod(counts, dtype=float) <= INITIAL_BOXES:
        return splits
    per_side = cells_per_dim(int(counts.max()), int((counts > 1).sum()), INITIAL_BOXES)
    return tuple(int(k) for k in np.minimum(counts, per_side))


def refine_max(bound_fn: BoxFn, sample_fn: PointFn, lo, hi, *, splits: int | tuple[int, ...] = 8,
               relevant: Relevance | None = None, rel_tol: float = 0.02, max_boxes: int = 200_000,
               batch: int = 512, chunk: int = 4096, deadline: float | None = None,
               target: float | None = None, split_weights: np.ndarray | None = None,
               progress: Callable[[int], None] | None = None) -> Partition:
    """Refine a partition of [lo, hi] until the bound over the relevant boxes is within
    ``rel_tol`` of the sampled maximum there, the box budget is spent, or ``deadline``
    (a ``time.monotonic()`` value) passes.

    ``relevant(lo, hi)`` marks boxes that meet the region of interest; irrelevant boxes stay in
    the partition (they still cover the domain) but are never refined. With a ``target``, the
    question is only whether the supremum is at most ``target``: refinement stops as soon as the
    bound proves it or a sampled value refutes it, and boxes already below it are not refined.
    It also stops once the proof no longer fits in the budget: every box still above the target
    must be halved at least once more (two evaluations), and a batch starts only while fewer than
    ``max_boxes`` boxes have been evaluated, so a proof ends below ``max_boxes + 2 batch``
    evaluations; when the evaluations so far plus two per open box reach that, no continuation
    within the budget could prove the target (only a later sample could still refute it).
    Boxes are halved along the side ``bound_fn`` names, if it returns ``(upper, axis)``
    (``axis[k] = -1``: no preference), else along ``argmax(width * split_weights)`` (default:
    width relative to the domain's). Which side is halved never affects soundness, only how
    fast the bound tightens. The initial grid has ``splits`` boxes per side, fewer where that
    would exceed :data:`INITIAL_BOXES` boxes (:func:`initial_splits`): still a cover of the box.
    """
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    scale = (hi - lo) if split_weights is None else 1.0 / np.asarray(split_weights, float)
    box_lo, box_hi = grid_boxes(lo, hi, initial_splits(splits, len(lo)))
    upper, axes, sampled = _evaluate(bound_fn, sample_fn, box_lo, box_hi, chunk)
    evaluated = len(box_lo)
    converged = out_of_time = False
    decided = ""

    def centre_in_region(a, b):
        centre = 0.5 * (a + b)
        return np.ones(len(a), bool) if relevant is None else relevant(centre, centre)

    centre_ok = centre_in_region(box_lo, box_hi)
    while True:
        mask = np.ones(len(box_lo), bool) if relevant is None else relevant(box_lo, box_hi)
        if not mask.any():
            converged = True
            break
        top_upper = upper[mask].max()
        in_region = mask & centre_ok
        best_sample = sampled[in_region].max() if in_region.any() else -np.inf
        if target is not None and (top_upper <= target or best_sample > target):
            converged, decided = True, "proved" if top_upper <= target else "refuted"
            break
        if target is not None:
            mask &= upper > target
            if evaluated + 2 * int(mask.sum()) >= max_boxes + 2 * batch:
                decided = "beyond_budget"
                break
        if top_upper <= best_sample + rel_tol * abs(best_sample):
            converged = True
            break
        if evaluated >= max_boxes:
            break
        if deadline is not None and time.monotonic() > deadline:
            out_of_time = True
            break
        candidates = np.flatnonzero(mask)
        take = candidates[np.argsort(-upper[candidates], kind="stable")[:batch]]  # ties: on every CPU alike
        child_lo, child_hi = bisect(box_lo[take], box_hi[take], scale, axes[take])
        child_upper, child_axes, child_sampled = _evaluate(bound_fn, sample_fn, child_lo, child_hi, chunk)
        keep = np.ones(len(box_lo), bool)
        keep[take] = False
        box_lo = np.vstack([box_lo[keep], child_lo])
        box_hi = np.vstack([box_hi[keep], child_hi])
        upper = np.concatenate([upper[keep], child_upper])
        axes = np.concatenate([axes[keep], child_axes])
        sampled = np.concatenate([sampled[keep], child_sampled])
        centre_ok = np.concatenate([centre_ok[keep], centre_in_region(child_lo, child_hi)])
        evaluated += len(child_lo)
        if progress is not None:
            progress(len(child_lo))
    return Partition(box_lo, box_hi, upper, sampled, converged, out_of_time, evaluated, decided, centre_ok)


def meets_outside_ball(lo: np.ndarray, hi: np.ndarray, n: int, radius: float) -> np.ndarray:
    """Whether each box's x-part (first n coordinates) meets {||x|| >= radius}.

    The farthest point of a box from the origin is the corner with the larger |coordinate| on
    each axis; the distance is rounded up slightly so that rounding can only keep more boxes.
    """
    far = np.maximum(np.abs(lo[:, :n]), np.abs(hi[:, :n]))
    return np.sqrt((far**2).sum(1)) * (1 + 1e-12) >= radius
