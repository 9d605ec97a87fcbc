"""Point sets and cell counts that stay bounded in any state dimension (docs/design.md, "Dimensions
and scale").

Two helpers serve every check:

* :func:`estimate_points`, the points of a *sampled estimate* (never a bound, never a verdict):
  for ``n <= 2`` the regular ``k^n`` grid of X used so far; for ``n >= 3`` scrambled Sobol
  points (quasi-random, reproducible from the recorded seed), as many as a planar grid would
  have, whatever n.
* :func:`cells_per_dim`, the cells per dimension of a *cover* of a box (a sound bound's
  partition): the default where ``default^dims`` fits the budget, else the largest count that
  does. A cover with fewer cells is still a full cover, so the bounds stay sound, only coarser.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from coils.closed_loop import regular_grid
from coils.systems import System

#: From this state dimension on, sampled estimates use quasi-random points instead of a grid.
QUASI_RANDOM_FROM = 3


@dataclass(frozen=True)
class EstimatePoints:
    """The points of a sampled estimate.

    Attributes
    ----------
    points : numpy.ndarray
        The points, (N, n).
    axes : list of numpy.ndarray or None
        The grid's axes (the points are ``regular_grid(system, k)``), or None for quasi-random points.
    size : str
        How many and which points, for a term's method: ``"401^2"`` for a grid, ``"131072 scrambled
        Sobol points (seed 0)"`` for quasi-random points.
    """

    points: np.ndarray
    axes: list[np.ndarray] | None
    size: str

    @property
    def quasi_random(self) -> bool:
        """Whether the points are quasi-random (no grid structure)."""
        return self.axes is None


def quasi_random_count(k: int) -> int:
    """Points drawn in place of a planar ``k^2`` grid: the power of two nearest ``k^2`` (the sizes
    at which a Sobol sequence is balanced)."""
    return 2 ** round(math.log2(k * k))


def estimate_points(system: System, k: int, seed: int) -> EstimatePoints:
    """The points of a sampled estimate over X: the ``k^n`` grid for ``n < QUASI_RANDOM_FROM``,
    else :func:`quasi_random_count` ``(k)`` scrambled Sobol points of X drawn with ``seed``.

    Parameters
    ----------
    system : coils.System
        Its box X = [x_lb, x_ub].
    k : int
        Points per dimension of the grid (the planar budget ``k^2`` for quasi-random points).
    seed : int
        Seed of the Sobol scrambling (unused for a grid): the same seed gives the same points.

    Returns
    -------
    EstimatePoints
    """
    n = system.state_dim
    if n < QUASI_RANDOM_FROM:
        points, axes = regular_grid(system, k)
        return EstimatePoints(points, axes, f"{k}^{n}")
    from scipy.stats import qmc  # here: importing scipy.stats costs about a second at every start

    count = quasi_random_count(k)
    unit = qmc.Sobol(d=n, scramble=True, seed=seed).random_base2(int(math.log2(count)))
    points = qmc.scale(unit, system.x_lb, system.x_ub)
    return EstimatePoints(points, None, f"{count} scrambled Sobol points (seed {seed})")


def cells_per_dim(default: int, dims: int, budget: int | None = None) -> int:
    """Cells per dimension of a regular cover of a ``dims``-dimensional box within ``budget`` cells.

    Parameters
    ----------
    default : int
        The cells per dimension wanted.
    dims : int
        Dimensions split (``dims <= 0``: nothing is split, ``default`` is returned).
    budget : int, optional
        Largest total number of cells; default ``default**2`` (a planar cover's size), so that a
        two-dimensional cover keeps ``default`` cells per dimension.

    Returns
    -------
    int
        ``default`` if ``default**dims <= budget``, else the largest ``k >= 1`` with ``k**dims <= budget``.
    """
    budget = default * default if budget is None else budget
    if dims <= 0 or default**dims <= budget:
        return default
    k = max(1, int(round(budget ** (1.0 / dims))))
    while k > 1 and k**dims > budget:
        k -= 1
    while (k + 1) ** dims <= budget:
        k += 1
    return k
