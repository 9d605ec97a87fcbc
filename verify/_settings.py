"""Settings of a verification run (recorded in every certificate)."""
from __future__ import annotations

from dataclasses import dataclass

from coils.closed_loop import EXCLUDED_FRACTION

#: The most cells :meth:`VerifySettings.grid_cells` gives the grid check for any number of
#: states (3,000,000 cells of four states take about 400 MB).
GRID_CELLS_MOST = 3_000_000


@dataclass(frozen=True)
class VerifySettings:
    """What ``coils-verify`` computes and with which budgets.

    Budgets are counts (boxes, cells), so a run is reproducible; ``time_budget`` is a wall-clock
    safety net: when it is spent, the affected check ends *inconclusive*, never passed.

    Attributes
    ----------
    r : float or None
        Radius of the excluded ball N_r of Theorem 2; None means 0.1 x half-width of X.
    density_cells : int
        Grid cells per state dimension for the delta bound; from three state dimensions on fewer,
        at most ``density_cells^2`` cells in all (:func:`verify._sampling.cells_per_dim`).
    lipschitz_rel_tol : float
        Branch and bound stops when (upper - sampled) / sampled is below this.
    max_boxes : int
        Box budget of each branch and bound.
    network_max_boxes : int
        Box budget of each network's domain Lipschitz bound in the ``networks`` check (a count,
        not seconds, so that the bound is the same on every machine). The bound is an upper
        bound whatever the budget; a larger budget only tightens it (measured: bench/RESULTS.md).
    fstar_max_boxes : int
        Box budget of the L_f* branch and bound (boxes evaluated, parents included). The result
        is an upper bound of L_f* at any budget (a larger one usually tightens it). Per box, the
        Jacobian of g_f and that of the projection's correction (a function of x alone) are
        enclosed separately (verify/bounds/_projected.py). The bound stays loose where
        g_V's smoothed-ReLU bands (Hessian of V up to about 1/d times larger) cross boxes on which
        the sign of the projection's argument is not yet decided; the true Jacobian of f* is
        itself large where such a band meets the active set (measured: bench/RESULTS.md).
    lipsdp_solver : str
        ``auto`` (clarabel for small LMIs, CVXOPT for large), or a cvxpy solver name.
    samples : int
        Random points for the sampled (lower) estimates shown beside each bound.
    r_candidates : int
        Radii tried, log-spaced up to the half-width of X, for r_star.
    excluded_fraction : float
        Radius of the ball around the origin that the grid check excludes (the smallest the
        local-data check tries), in half-widths of X (default 0.05,
        :data:`coils.closed_loop.EXCLUDED_FRACTION`). Near the origin no CoILS model can be
        expected to decrease strictly: where ``s = g_V - g_V(0) < d``
        the smoothed ReLU makes ``V ~ eps_pd ||x||^2`` (for Van der Pol ``||x||^2`` has
        ``Vdot = 0`` on the z-axis under any controller); where ``||gradV||^2 < eps_proj``
        Theorem 1 promises nothing (with ``V = eps_pd ||x||^2`` on Van der Pol that is
        ``||x|| < 0.032 = 0.024`` half-widths); and any error in ``u*(0)`` moves the true
        equilibrium off the origin. The region checks need the closed ball strictly inside X
        (else they fail, "not applicable"), and claim nothing inside it (measured:
        bench/RESULTS.md).
    grid_max_cells : int
        Cell budget of the grid check for two states; ten times as many for each further state,
        at most :data:`GRID_CELLS_MOST` (:meth:`grid_cells`).
    local_neighbours, local_initial, local_max_cells : int
        Samples used per cell, initial cells per dimension (from three state dimensions on fewer,
        at most ``local_initial^2`` cells: :func:`verify._sampling.cells_per_dim`) and cell
        budget of the local-data check for two states (:meth:`local_cells`).
        A spent cell budget ends the check inconclusive, never passed; the share of X where
        decrease is proven is a lower bound at any budget. The bundled models certify from their
        data and f's formula within 8,000-23,000 cells; from their data and a stated L_f alone
        the pendulum's certificate took 66,184 (40,000 had left it at 28.5% of X, the budget
        spent, where 100,000 certify 41.4% from the same data: measured, bench/RESULTS.md).
    local_radius_factors : tuple of float
        Excluded radii the local-data check tries, in units of ``excluded_fraction``
        half-widths, smallest first whatever their order here: it keeps the smallest that
        certifies a region.
    time_budget : float
        Seconds for the whole run of a two-state system; twice as many for each further state
        (:meth:`seconds`).
    seed : int
        Seed of every random sample drawn by verification.
    """

    r: float | None = None
    density_cells: int = 256
    lipschitz_rel_tol: float = 0.02
    max_boxes: int = 400_000
    network_max_boxes: int = 20_000
    fstar_max_boxes: int = 8_192
    lipsdp_solver: str = "auto"
    samples: int = 20_000
    r_candidates: int = 12
    excluded_fraction: float = EXCLUDED_FRACTION
    grid_max_cells: int = 100_000
    local_neighbours: int = 4
    local_initial: int = 32
    local_max_cells: int = 100_000
    local_radius_factors: tuple[float, ...] = (1.0, 1.5, 2.0, 3.0, 4.0, 6.0)
    time_budget: float = 900.0
    seed: int = 0

    def __post_init__(self) -> None:
        if not self.local_radius_factors or min(self.local_radius_factors) <= 0:
            raise ValueError(f"local_radius_factors must be positive numbers, got {self.local_radius_factors!r}")

    def grid_cells(self, dims: int) -> int:
        """The grid check's cell budget for ``dims`` states: ``grid_max_cells`` for one or two,
        ten times as many for each further state (the cells a region needs grow about that fast:
        bench/cells.py), at most :data:`GRID_CELLS_MOST` or ``grid_max_cells`` if larger."""
        scaled = self.grid_max_cells * 10 ** max(dims - 2, 0)
        return max(min(scaled, GRID_CELLS_MOST), self.grid_max_cells)

    def local_cells(self, dims: int) -> int:
        """The local-data check's cell budget for ``dims`` states: ``local_max_cells`` for one or
        two, two fifths as many for each further state, about the same seconds (a cell of three
        states cost about 2.2 times one of two: the bundled unicycle's 107,670 cells took 302 s,
        the data-only pendulum's 46,368 took 58 s, both at load about 2; bench/RESULTS.md)."""
        return max(1, round(self.local_max_cells * 0.4 ** max(dims - 2, 0)))

    def seconds(self, dims: int) -> float:
        """The run's time budget for ``dims`` states: ``time_budget`` for one or two, twice as
        much for each further state (15 minutes, 30 for three states, an hour for four)."""
        return self.time_budget * 2.0 ** max(dims - 2, 0)
