"""The data terms of Theorem 2: the density delta and the data error e.

* ``delta = sup_{x in X} dist((x, u*(x)), D)``: how far the closed loop strays from the data.
  Upper bound: on a grid of cells covering X, for x in a cell with centre c and half-diagonal
  rho, ``||(x, u*(x)) - (c, u*(c))|| <= rho sqrt(1 + L_u^2)`` (L_u a Lipschitz bound of u* on X),
  so by the triangle inequality ``dist((x, u*(x)), D) <= dist((c, u*(c)), D) + rho sqrt(1 + L_u^2)``.
* ``e = max_i ||f(y_i, v_i) - f*(y_i, v_i)||`` over the dataset (the paper's e; not an MSE):
  a finite maximum, bounded above by enclosing f* at each sample in interval arithmetic (a
  float64 evaluation alone carries no bound of its rounding error: :func:`sample_errors` is an
  estimate, which the theorem2 check reports only where no sound bound could change its verdict).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np
import torch
from scipy.spatial import cKDTree

from coils.data import LABEL_TOLERANCE, stated_label_noise, within_rounding
from coils.systems import in_xu
from verify.bounds import _enclosures as enc
from verify.bounds._torch_f import torch_f_at
from verify.arithmetic._extract import ModelSpec
from verify.arithmetic._interval import Interval, round_up
from verify.certificate._numbers import said
from verify.certificate._result import Term
from verify import _sampling

#: relative allowance for the rounding of a float64 Euclidean distance in a few dimensions
#: (at most (n + 2) unit roundoffs, n <= 10 here; 1e-12 covers it with room to spare)
DISTANCE_ROUNDING = 1e-12

#: samples per interval evaluation in :func:`sample_error_bounds` (fastest on this machine)
ERROR_BOUND_BATCH = 1000

Enclosure = Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]]


@dataclass(frozen=True)
class DensityResult:
    """delta (upper bound), its grid part (estimate), the inflation, and where it peaks."""

    delta: Term
    grid_max: Term
    inflation: float
    worst_state: tuple[float, ...]
    cells_per_dim: int
    n_data_in_domain: int


def cell_centres(x_lb: np.ndarray, x_ub: np.ndarray, cells_per_dim: int) -> tuple[np.ndarray, np.ndarray]:
    """Centres of a regular grid of ``cells_per_dim**n`` cells covering the box, and the cell size."""
    x_lb, x_ub = np.asarray(x_lb, float), np.asarray(x_ub, float)
    size = (x_ub - x_lb) / cells_per_dim
    axes = [lo + size_j * (np.arange(cells_per_dim) + 0.5) for lo, size_j in zip(x_lb, size)]
    return np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, len(x_lb)), size


def data_density(x_lb, x_ub, u_lim, data_x: np.ndarray, data_u: np.ndarray,
                 u_star_enclosure: Enclosure, u_lipschitz: float, cells_per_dim: int = 256
                 ) -> DensityResult:
    """Upper bound of delta on X (Theorem 2), from a grid and a Lipschitz bound of u*.

    The grid has ``cells_per_dim`` cells per dimension where ``cells_per_dim^n <= cells_per_dim^2``
    (n <= 2), else fewer: at most ``cells_per_dim^2`` cells in all (:func:`verify._sampling.cells_per_dim`;
    still a cover of X, so the bound stays sound, only coarser).

    Parameters
    ----------
    u_star_enclosure : callable
        Maps states (B, n) to rigorous bounds (lo, hi) of u* at those points.
    u_lipschitz : float
        Upper bound of the Lipschitz constant of u* on X (for the inflation term).

    Only samples in X x U enter: the proof moves along the segment between (x, u*(x)) and the
    nearest sample, and its Lipschitz constants are bounded on X x U only.
    """
    x_lb, x_ub, u_lim = (np.asarray(a, float) for a in (x_lb, x_ub, u_lim))
    cells_per_dim = _sampling.cells_per_dim(cells_per_dim, len(x_lb))
    inside = (np.all((data_x >= x_lb) & (data_x <= x_ub), axis=1)
              & np.all(np.abs(data_u) <= u_lim, axis=1))
    if not inside.any():
        return DensityResult(Term(np.inf, "upper_bound", "no data inside X x U"), Term(None, "estimate", "none"),
                             np.inf, tuple(x_lb), cells_per_dim, 0)
    tree = cKDTree(np.hstack([data_x[inside], data_u[inside]]))
    centres, size = cell_centres(x_lb, x_ub, cells_per_dim)
    lo, hi = u_star_enclosure(centres)
    mid = 0.5 * (lo + hi)
    radius = 0.5 * np.sqrt(((hi - lo) ** 2).sum(-1))  # >= ||u*(c) - mid||
    distance, _ = tree.query(np.hstack([centres, mid]))
    upper_at_centre = (distance + radius) * (1 + DISTANCE_ROUNDING)
    half_diagonal = 0.5 * float(np.sqrt((size**2).sum()))
    inflation = float(np.nextafter(half_diagonal * np.sqrt(1 + u_lipschitz**2) * (1 + DISTANCE_ROUNDING), np.inf))
    worst = int(np.argmax(upper_at_centre))
    value = float(np.nextafter(upper_at_centre[worst] + inflation, np.inf))
    method = (f"KD-tree distance from (c, u*(c)) at {cells_per_dim}^{len(x_lb)} cell centres to the data in "
              f"X x U, plus half-diagonal {said(half_diagonal, 'exact')} x sqrt(1 + L_u^2), L_u = {said(u_lipschitz, 'upper_bound')}")
    return DensityResult(
        delta=Term(value, "upper_bound", method),
        grid_max=Term(float(distance.max()), "estimate", "largest distance at the grid centres (a lower estimate of delta)"),
        inflation=inflation, worst_state=tuple(float(v) for v in centres[worst]),
        cells_per_dim=cells_per_dim, n_data_in_domain=int(inside.sum()))


def sample_error_bounds(spec: ModelSpec, x: np.ndarray, u: np.ndarray, xdot: np.ndarray,
                        batch: int = ERROR_BOUND_BATCH) -> np.ndarray:
    """Upper bounds of ``||xdot_i - f*(x_i, u_i)||`` at every sample (B,).

    f* is enclosed at each sample by interval arithmetic (:func:`verify.bounds._enclosures.projected_at_points`),
    and the difference, squares, sum and square root are taken in outward-rounded intervals, so
    each bound holds for the exact f*, not only for its float64 evaluation.
    """
    bounds = np.empty(len(x))
    for start in range(0, len(x), batch):
        part = slice(start, start + batch)
        f_star = enc.projected_at_points(spec, x[part], u[part])
        gap = Interval(np.asarray(xdot[part], np.float64)) - f_star
        bounds[part] = round_up(np.sqrt(gap.square().sum(axis=1).hi))  # sqrt is correctly rounded
    return bounds


@dataclass(frozen=True)
class LabelCheck:
    """Whether the data labels are values of the system's f, and by how much they may differ.

    ``term`` is the largest ``||xdot_i - f(x_i, u_i)||`` (an upper bound, f enclosed in interval
    arithmetic at each sample) where f has a formula; else the named assumption that the labels
    are exact values of f, or within the system's stated ``label_noise`` of them. ``mismatch``
    (one bound per sample) is added to each sample's error bound, so the data terms stay sound
    whatever the labels' rounding or noise; ``consistent`` says the labels are within rounding
    of the formula (within the stated ``label_noise`` plus rounding, where one is stated).
    """

    term: Term
    mismatch: np.ndarray
    consistent: bool
    assumed: bool
    #: Why the labels are not samples of this system (where not ``consistent``): the sentence of a failed check.
    refusal: str = ""


#: How far a label may lie from ``torch_f``'s value before it is refused, relative to 1 + ||xdot_i||:
#: a black-box function's own precision is unknown (one that computes in float32 rounds at 1e-7).
TORCH_F_TOLERANCE = 1e-6


def _torch_f_gaps(system, x: np.ndarray, u: np.ndarray, xdot: np.ndarray) -> np.ndarray:
    """``||xdot_i - torch_f(x_i, u_i)||`` per sample inside X x U (0 outside X x U: not compared;
    inf where torch_f's value is not finite, which no finite label is), torch_f evaluated by
    :func:`verify.bounds._torch_f.torch_f_at` (an InputError where it cannot be)."""
    inside = in_xu(system, x, u)
    gaps = np.zeros(len(x))
    if inside.any():
        values = torch_f_at(system, np.hstack([x[inside], u[inside]]))[1].detach().to(torch.float64).numpy()
        found = np.linalg.norm(np.asarray(xdot[inside], np.float64) - values, axis=1)
        gaps[inside] = np.where(np.isfinite(found), found, np.inf)
    return gaps


def _torch_f_label_check(system, x: np.ndarray, u: np.ndarray, xdot: np.ndarray, noise) -> LabelCheck:
    """:func:`label_check` for a system without formula: the labels stay an assumption (exact, or
    within the stated label_noise), compared with ``torch_f`` where there is one. A label further
    from torch_f's value than :data:`TORCH_F_TOLERANCE` (1 + ||xdot_i||) plus its noise is refused;
    each sample's error bound is at least its distance from torch_f's value (rounded up), so labels
    rounded within the tolerance (a CSV, a float32 simulator) refute no true bound."""
    stated = np.zeros(len(x)) if noise is None else noise
    gaps = np.zeros(len(x)) if system.torch_f is None else _torch_f_gaps(system, x, u, xdot)
    labelled = np.all(np.isfinite(xdot), axis=1)
    with np.errstate(invalid="ignore"):  # inf - inf where a label is not finite: refused below in any case
        excess = np.where(labelled, gaps - (TORCH_F_TOLERANCE * (1 + np.linalg.norm(xdot, axis=1)) + stated), np.inf)
    consistent = not np.any(excess > 0)
    worst = int(np.argmax(excess)) if len(x) else 0
    refusal = "" if consistent else (
        "a data label is not finite: the labels are not samples of any f" if not labelled[worst] else
        "the system's torch_f is not finite at a sample inside X x U where its label is: the labels are not samples "
        "of this system" if np.isinf(gaps[worst]) else
        f"the data labels differ from the system's torch_f (inside X x U) by up to {float(gaps[worst]):.6g} at a "
        f"sample, {float(excess[worst]):.6g} more than " + ("" if noise is None else "its stated label_noise plus ")
        + f"{TORCH_F_TOLERANCE:g} (1 + ||xdot||) for torch_f's own rounding: they are not samples of this system "
        "(a noisy plant needs label_noise)")
    finite = np.where(np.isfinite(gaps), gaps, 0.0)  # a distance of 0 is exact: the label is torch_f's value
    distance = np.where(finite > 0, round_up(finite * (1 + DISTANCE_ROUNDING)), 0.0)
    mismatch = np.maximum(stated, distance)
    compared = "" if system.torch_f is None else (
        f"; compared with torch_f: each sample's error bound is at least its label's distance from torch_f's value "
        f"(largest {said(float(distance.max(initial=0.0)), 'upper_bound')})")
    if noise is None:
        return LabelCheck(Term(None, "assumption", "data labels taken as exact values of f: the system has no "
                                                   f"formula to check them against{compared}"),
                          mismatch, consistent, True, refusal)
    return LabelCheck(Term(float(noise.max(initial=0.0)), "assumption",
                           f"stated bound of the labels' error ||xdot - f(x, u)|| (label_noise), largest over the "
                           f"{len(x)} samples; not checked against a formula (f has none); added to each sample's error "
                           f"bound{compared}"), mismatch, consistent, True, refusal)


def label_check(system, x: np.ndarray, u: np.ndarray, xdot: np.ndarray, batch: int = ERROR_BOUND_BATCH) -> LabelCheck:
    """Check the labels against f's formula where there is one, else against ``torch_f`` where
    there is one (in float64: beyond :data:`coils.data.LABEL_TOLERANCE` relative rounding, plus
    the stated label_noise, the labels are not of this f); :class:`LabelCheck`."""
    noise = stated_label_noise(system, x, u)
    if system.rhs is None:
        return _torch_f_label_check(system, x, u, xdot, noise)
    gaps = np.empty(len(x))
    for start in range(0, len(x), batch):
        part = slice(start, start + batch)
        points = np.hstack([x[part], u[part]])
        jx, ju = enc.split_variables(points, points, x.shape[1], order=1, centred=False)
        gap = Interval(np.asarray(xdot[part], np.float64)) - enc.true_dynamics(system, jx, ju).val
        gaps[part] = round_up(np.sqrt(gap.square().sum(axis=1).hi))
    worst = float(gaps.max(initial=0.0))
    beyond = worst if noise is None else float(np.maximum(gaps - noise, 0.0).max(initial=0.0))
    allowed = "" if noise is None else " plus the stated label_noise"
    term = Term(worst, "upper_bound", f"largest ||xdot - f(x, u)|| over the {len(x)} samples, f enclosed "
                f"by interval arithmetic from its formula (within rounding: <= {LABEL_TOLERANCE:g} "
                f"(1 + max ||xdot||){allowed}); added to every sample's error bound")
    return LabelCheck(term, np.full(len(x), worst), within_rounding(beyond, xdot), False,
                      f"the data labels differ from the formula of f by up to {said(term.value, term.kind)}, beyond "
                      "rounding: they are not samples of this system")


def stated_assumptions(system, lf: Term, labels: LabelCheck, per_box: bool = True) -> list[str]:
    """The stated assumptions a data check rests on, in words with their values (empty: none);
    ``per_box``: whether the check uses a stated ``local_lipschitz``."""
    words = []
    if lf.kind == "assumption":
        words.append(f"L_f <= {said(lf.value, 'assumption')} on X x U (lipschitz_bound)")
    if per_box and system.rhs is None and system.local_lipschitz is not None:
        words.append("the stated per-box bounds of f's Lipschitz constant (local_lipschitz)")
    if labels.assumed:
        words.append("the labels exact values of f" if labels.term.value is None else
                     f"every label within its stated error bound of f, at most {said(labels.term.value, 'assumption')} "
                     "(label_noise)")
    return words


@dataclass(frozen=True)
class DataErrorResult:
    """e (an upper bound, or an estimate from float64 values), the 99th percentile of the samples'
    values (for scale), the worst sample."""

    e: Term
    p99: Term
    worst_index: int
    worst_sample: tuple[float, ...]


def data_error(values: np.ndarray, x: np.ndarray, u: np.ndarray, plus: str = "", sound: bool = True) -> DataErrorResult:
    """``e = max_i ||f(y_i, v_i) - f*(y_i, v_i)||`` (Theorem 2) from sound upper bounds at the
    samples (:func:`sample_error_bounds` plus each label's error bound; ``plus`` says how that
    was found where it is not exact), or (``sound`` false) from float64 values, an estimate
    (:func:`sample_errors`)."""
    worst = int(np.argmax(values))
    how = ("f* enclosed by interval arithmetic at each sample" if sound
           else "f* evaluated in float64 at each sample (an estimate: no rounding error bound)")
    return DataErrorResult(
        e=Term(float(values[worst]), "upper_bound" if sound else "estimate",
               f"maximum over the {len(values)} samples of ||xdot - f*(x, u)||, {how}{plus}"),
        p99=Term(float(np.quantile(values, 0.99)), "estimate",
                 "99th percentile of the samples' errors (for scale; not the theorem's e)"),
        worst_index=worst, worst_sample=tuple(float(v) for v in np.concatenate([x[worst], u[worst]])))


@torch.no_grad()
def sample_errors(model, x: np.ndarray, u: np.ndarray, xdot: np.ndarray) -> np.ndarray:
    """``||xdot_i - f*(x_i, u_i)||`` at every sample (B,), f* evaluated by the torch model in its
    dtype (float64 for verification): estimates, a few rounding errors from the exact values."""
    dtype = next(model.parameters()).dtype
    f_star = model.f_star(torch.tensor(x, dtype=dtype), torch.tensor(u, dtype=dtype)).double().numpy()
    return np.linalg.norm(np.asarray(xdot, np.float64) - f_star, axis=1)
