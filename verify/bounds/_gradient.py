"""Bounds of ||gradV|| over X minus a ball: M_r (Theorem 2) and the eps_proj floor check.

``M_r = sup_{x in X, ||x|| >= r} ||gradV(x)||`` is bounded above by the maximum, over boxes that
meet that region, of the largest norm in the box's gradV enclosure (order-2 jets of V, so the
enclosure of gradV is mean-value refined by the Hessian enclosure). The same enclosures give a
lower bound of ``min ||gradV||`` over the region: the distance from the origin to each box's
gradV enclosure, used to check ``||gradV||^2 >= eps_proj`` (eq. (15)'s floor inactive).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from coils.systems import System
from verify.bounds import _enclosures as enc
from verify.arithmetic._extract import ModelSpec
from verify.arithmetic._partition import Partition, meets_outside_ball, refine_max
from verify.certificate._numbers import said
from verify.certificate._result import Term


def _gradient_jet(spec: ModelSpec, box_lo, box_hi, centred: bool = True):
    x = enc.variables(box_lo, box_hi, 2, centred)
    return enc.gradient(enc.lyapunov(spec, x), spec.state_dim)


def gradient_norm_partition(spec: ModelSpec, system: System, radius: float, settings,
                            deadline=None) -> Partition:
    """Partition of X with upper bounds of ||gradV|| per box, refined on {||x|| >= radius}."""
    n = spec.state_dim

    def bound(a, b):
        g = _gradient_jet(spec, a, b).val
        return np.nextafter(np.sqrt((np.maximum(np.abs(g.lo), np.abs(g.hi)) ** 2).sum(-1)) * (1 + 1e-12), np.inf)

    def sample(points):
        return np.linalg.norm(_gradient_jet(spec, points, points, centred=False).val.mid, axis=-1)

    return refine_max(bound, sample, np.asarray(system.x_lb), np.asarray(system.x_ub), splits=16,
                      relevant=lambda a, b: meets_outside_ball(a, b, n, radius),
                      rel_tol=settings.lipschitz_rel_tol, max_boxes=settings.max_boxes, deadline=deadline)


def gradient_floor_partition(spec: ModelSpec, system: System, radius: float, settings,
                             deadline=None) -> Partition:
    """Partition of X with upper bounds of ``-||gradV||`` per box (so ``-upper`` bounds the minimum),
    refined only until ``||gradV|| >= sqrt(eps_proj)`` is proved or a sample refutes it."""
    n = spec.state_dim

    def bound(a, b):
        g = _gradient_jet(spec, a, b).val
        gap = np.where(g.lo > 0, g.lo, np.where(g.hi < 0, -g.hi, 0.0))  # distance of 0 to the interval
        return -np.nextafter(np.sqrt((gap**2).sum(-1)) * (1 - 1e-12), 0.0)

    def sample(points):
        return -np.linalg.norm(_gradient_jet(spec, points, points, centred=False).val.mid, axis=-1)

    return refine_max(bound, sample, np.asarray(system.x_lb), np.asarray(system.x_ub), splits=16,
                      relevant=lambda a, b: meets_outside_ball(a, b, n, radius),
                      rel_tol=settings.lipschitz_rel_tol, max_boxes=settings.max_boxes // 4, deadline=deadline,
                      target=-float(np.sqrt(spec.eps_proj)))


@dataclass(frozen=True)
class FloorResult:
    """Whether ``||gradV||^2 >= eps_proj`` holds on X minus N_r, with the bounds behind it."""

    status: str            # pass (proved), fail (a sample refutes it), inconclusive (budget)
    lower: Term            # lower bound of min ||gradV|| on the region
    sampled: Term          # smallest ||gradV|| sampled at box centres in the region
    needed: float          # sqrt(eps_proj)
    weakest_box: tuple[list[float], list[float]] | None


def gradient_floor(spec: ModelSpec, system: System, r: float, settings, deadline=None) -> FloorResult:
    """Check the precondition of Theorem 1's decrease (eq. (15)'s floor inactive) outside N_r."""
    boxes = gradient_floor_partition(spec, system, r, settings, deadline)
    region = meets_outside_ball(boxes.lo, boxes.hi, spec.state_dim, r)
    lower = -boxes.upper_bound(region)
    sampled = -boxes.lower_estimate(region)
    needed = float(np.sqrt(spec.eps_proj))
    status = "pass" if lower >= needed else ("fail" if boxes.decided == "refuted" else "inconclusive")
    worst = None
    if region.any():
        k = np.flatnonzero(region)[np.argmax(boxes.upper[region])]
        worst = (boxes.lo[k].tolist(), boxes.hi[k].tolist())
    stop = ("; refinement stopped where the box budget left could no longer prove the floor"
            if boxes.decided == "beyond_budget" else "")
    return FloorResult(status,
                       Term(lower, "lower_bound", f"interval enclosures of gradV on {int(region.sum())} boxes "
                                                  f"meeting X minus N_r, r = {said(r, 'exact')}{stop}"),
                       Term(sampled, "estimate", "smallest ||gradV|| sampled at box centres outside N_r"),
                       needed, worst)
