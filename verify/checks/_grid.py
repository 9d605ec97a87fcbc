"""The ``grid`` check as a certificate entry: the certified region, the sampled level and the
simulated basin of the true closed loop, side by side."""
from __future__ import annotations

import time
from dataclasses import dataclass
from decimal import Decimal

import numpy as np
import torch
from scipy import ndimage
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from coils.model import CoILSModel
from coils.simulate import rollout, true_closed_loop
from coils.systems import System
from verify.arithmetic._extract import ModelSpec
from verify.arithmetic._partition import share_lower
from verify._cell_pool import cell_pool
from verify.bounds._cells import (BALL_POINTS, DECREASE, EXCLUDED, FAIL, UNKNOWN, ball_value_lower, certified_region,
                                  check_cells, listed_cells, proof_file, proof_record, refine_area, refutation)
from verify.certificate._numbers import said
from verify.certificate._result import Check, Term
from verify.checks._registry import CheckContext, CheckDefinition, Region, register
from verify.checks._regions import ball_outside_x, excluded_term, region_claims
from verify._sampling import EstimatePoints, estimate_points


NAME = "grid"
#: The proof file's suffix: ``NAME.grid.proof.npy`` beside the certificate ``NAME.json``.
PROOF_SUFFIX = "proof.npy"
#: Points per dimension of the regular grids of the sampled level and the certified area (estimates;
#: from three state dimensions on, as many quasi-random points as the planar grid has:
#: :func:`verify._sampling.estimate_points`).
SAMPLING_GRID = 401
TITLE = "Grid check of the true closed loop"
TERMS = {
    "level": "certified level c of the sublevel set {V ≤ c}",
    "sampled_level": "largest c that dense sampling cannot refute",
    "level_over_sampled": "certified level / sampled level",
    "inner_level": "max of V over the excluded ball",
    "inner_level_lower": "max of V over the excluded ball, from below (where a counterexample lies under it)",
    "counterexample_level": "V at a proven counterexample outside the excluded ball, below max of V over the ball",
    "excluded_radius": "radius of the excluded ball around the origin",
    "certified_area_fraction": "share of X inside the certified set",
    "sampled_area_fraction": "share of X inside {V ≤ sampled level}: about the most a certificate of this V could reach",
    "certified_area_fraction_lower": "share of X covered by cells wholly inside the certified set",
    "simulated_basin_fraction": "share of X from which simulation converges",
    "certified_over_basin": "certified area / simulated basin area",
    "certified_starts_leaving_region": "certified starts whose simulation leaves the region (must be 0)",
    "certified_starts_not_yet_converged": "certified starts not yet near the origin when the simulation ends",
}


@torch.no_grad()
def true_decrease_samples(model64: CoILSModel, system: System, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """V and the true Vdot = gradV^T f(x, u*(x)) at points, in float64 (estimates)."""
    x = torch.as_tensor(points)
    value, grad = model64.lyapunov(x)
    vdot = (grad * system.f(x, model64.u_star(x))).sum(-1)
    return value.numpy(), vdot.numpy()


def sampled_level(model64: CoILSModel, system: System, excluded_radius: float, k: int = SAMPLING_GRID,
                  seed: int = 0) -> float:
    """Largest c that dense sampling cannot refute: min of V over sampled boundary points of X and
    over sampled points outside the excluded ball where the true Vdot >= 0 (an estimate).

    The points are :func:`verify._sampling.estimate_points` ``(system, k, seed)``; a grid's
    boundary points are its own, quasi-random points are also projected onto the nearest face of X."""
    samples = estimate_points(system, k, seed)
    points = samples.points
    lo, hi = np.asarray(system.x_lb), np.asarray(system.x_ub)
    value, vdot = true_decrease_samples(model64, system, points)
    if samples.quasi_random:
        boundary_value, _ = true_decrease_samples(model64, system, _onto_boundary(points, lo, hi))
    else:
        boundary_value = value[np.any(np.isclose(points, lo) | np.isclose(points, hi), axis=1)]
    bad = (vdot >= 0) & (np.linalg.norm(points, axis=1) > excluded_radius)
    return float(min(boundary_value.min(), value[bad].min() if bad.any() else np.inf))


def _onto_boundary(points: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Each point moved onto the face of the box [lo, hi] nearest to it (relative to the box's widths)."""
    gap_lo, gap_hi = (points - lo) / (hi - lo), (hi - points) / (hi - lo)
    rows = np.arange(len(points))
    axis = np.argmin(np.minimum(gap_lo, gap_hi), axis=1)
    moved = points.copy()
    moved[rows, axis] = np.where(gap_lo[rows, axis] <= gap_hi[rows, axis], lo[axis], hi[axis])
    return moved


def region_mask(model64: CoILSModel, system: System, level: float, k: int,
                seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Points of :func:`verify._sampling.estimate_points` ``(system, k, seed)`` in the component of
    {V <= level} that contains the origin (an estimate).

    On a grid, components are those of the grid's neighbours (:func:`scipy.ndimage.label`); on
    quasi-random points, those of the graph linking each point below the level to its ``2n``
    nearest such points within twice the mean spacing (X scaled to the unit cube), and the origin's
    component is that of the point nearest to the origin."""
    points, (mask,) = region_masks(model64, system, [level], k, seed)
    return points, mask


def region_masks(model64: CoILSModel, system: System, levels, k: int,
                 seed: int = 0) -> tuple[np.ndarray, list[np.ndarray]]:
    """:func:`region_mask` for each of ``levels``, V evaluated once."""
    samples = estimate_points(system, k, seed)
    value, _ = true_decrease_samples(model64, system, samples.points)
    return samples.points, [_origin_mask(samples, system, value <= level, k) for level in levels]


def _origin_mask(samples: EstimatePoints, system: System, below: np.ndarray, k: int) -> np.ndarray:
    """Which of ``samples`` below a level lie in the component of the origin (:func:`region_mask`)."""
    if samples.quasi_random:
        return _origin_component(samples, system, below)
    below = below.reshape([k] * system.state_dim)
    labels, _ = ndimage.label(below)
    origin = tuple(int(np.argmin(np.abs(a))) for a in samples.axes)
    mask = (labels == labels[origin]) & below if below[origin] else np.zeros_like(below)
    return mask.ravel()


def _origin_component(samples: EstimatePoints, system: System, below: np.ndarray) -> np.ndarray:
    """Which quasi-random points below the level are linked to the one nearest the origin (see
    :func:`region_mask`)."""
    lo, hi = np.asarray(system.x_lb), np.asarray(system.x_ub)
    unit = (samples.points - lo) / (hi - lo)
    mask = np.zeros(len(unit), bool)
    nearest = int(np.argmin(np.linalg.norm(samples.points, axis=1)))
    if not below[nearest]:
        return mask
    n = system.state_dim
    index = np.flatnonzero(below)
    spacing = len(unit) ** (-1.0 / n)
    distance, neighbour = cKDTree(unit[index]).query(unit[index], k=min(2 * n + 1, len(index)),
                                                     distance_upper_bound=2.0 * spacing)
    linked = np.isfinite(distance)
    rows = np.broadcast_to(np.arange(len(index))[:, None], neighbour.shape)[linked]
    graph = coo_matrix((np.ones(len(rows)), (rows, neighbour[linked])), shape=(len(index), len(index)))
    _, labels = connected_components(graph, directed=False)
    mask[index] = labels == labels[int(np.searchsorted(index, nearest))]
    return mask


#: Initial states per dimension, simulated seconds and RK4 step of the simulated basin. The
#: basin is a simulation, an estimate that never decides a verdict (except a certified start
#: seen to leave the region, which fails the check as a BUG) (measured: bench/RESULTS.md).
BASIN_GRID = 61
BASIN_SECONDS = 10.0
BASIN_STEP = 0.025
#: Radius, in half-widths of X, that a simulated trajectory must end within to count as converged.
BASIN_RADIUS_FRACTION = 0.1
#: Spacing in seconds of the states at which V is read along each simulated trajectory.
PEAK_V_SPACING = 0.1


def simulate_convergence(model64: CoILSModel, system: System, points: np.ndarray, radius: float,
                         t_final: float = BASIN_SECONDS):
    """The true closed loop simulated from each of ``points`` (RK4, step :data:`BASIN_STEP`,
    escaped outside ``system.escape_box()``) and whether it ends within ``radius`` of the origin
    after ``t_final`` without escaping (an estimate): ``(rollout, converged)``."""
    result = rollout(true_closed_loop(system, model64), points, t_final, dt=BASIN_STEP, bound=system.escape_box())
    return result, (np.linalg.norm(result.final, axis=1) <= radius) & ~result.escaped


def simulated_basin(model64: CoILSModel, system: System, radius: float, k: int = BASIN_GRID,
                    t_final: float = BASIN_SECONDS, return_peak_v: bool = False, seed: int = 0):
    """Initial states in X (:func:`verify._sampling.estimate_points` ``(system, k, seed)``: a k^n
    grid, or quasi-random points from three dimensions on) and whether the true closed loop from
    each ends within ``radius`` of the origin after ``t_final`` (simulation: an estimate of the
    basin); with ``return_peak_v`` also the largest V along each trajectory, read every
    :data:`PEAK_V_SPACING` seconds (inf where it escaped)."""
    points = estimate_points(system, k, seed).points
    result, converged = simulate_convergence(model64, system, points, radius, t_final)
    if not return_peak_v:
        return points, converged
    every = max(1, round(PEAK_V_SPACING / BASIN_STEP))
    with torch.no_grad():
        peak = np.max([model64.V(torch.as_tensor(x)).numpy() for x in result.x[::every]], axis=0)
    return points, converged, np.where(result.escaped, np.inf, peak)


@dataclass(frozen=True)
class _Simulated:
    """What the simulated basin says (None: not simulated, the time budget was spent): the share
    of starts that converge, and of the certified starts those that leave the region (a
    contradiction) and those not yet converged (slow)."""

    basin_fraction: float | None = None
    diverged: int | None = None
    slow: int | None = None


def grid_check(model64: CoILSModel, spec: ModelSpec, system: System, settings, deadline=None,
               stage=lambda name: None) -> Check:
    """The grid check (module docstring): the certified region, the sampled level and the
    simulated basin of the true closed loop."""
    start = time.perf_counter()
    excluded = settings.excluded_fraction * system.half_width
    refused = ball_outside_x(NAME, system, settings, start)
    if refused is not None:
        return refused
    if system.rhs is None or not spec.continuous_controller:
        return _estimate_only(model64, system, spec, settings, excluded, stage, start)
    stage("grid: sampled level")
    target = sampled_level(model64, system, excluded, seed=settings.seed)
    budget = settings.grid_cells(system.state_dim)
    stage(f"grid: cells (budget {budget})")
    floor = ball_value_lower(spec, excluded)
    with cell_pool() as pool:
        progress = cells_progress(stage, budget)
        cells = check_cells(spec, system, excluded, target_level=target, max_cells=budget, deadline=deadline,
                            pool=pool, progress=progress, ball_floor=floor)
        cells = refine_area(spec, system, cells, excluded, max_cells=budget, deadline=deadline, pool=pool,
                            progress=progress)
    region = certified_region(cells, excluded)
    certified = region.level > region.inner_level and np.isfinite(region.level)
    _, (inside, inside_sampled) = region_masks(model64, system, [region.level if certified else -np.inf, target],
                                               SAMPLING_GRID, settings.seed)
    area_fraction = float(inside.mean()) if certified else 0.0
    simulated = _Simulated()
    if not cells.out_of_time:  # a spent time budget makes the check inconclusive: no 10 s simulation more
        stage("grid: simulated basin")
        simulated = _simulate(model64, system, settings, region.level, certified)
    refuted = refutation(cells.state, cells.v_lo, cells.v_hi, floor)
    terms = {**_terms(system, settings, region, certified, target, (area_fraction, float(inside_sampled.mean())),
                      simulated), **_refuted_terms(refuted)}
    claim = (f"every true trajectory starting in {{V <= {said(region.level, 'exact')}}} (component of the origin, "
             f"about {said(terms['certified_area_fraction'].value, 'estimate', percent=True)} of X) stays in it and "
             f"reaches the ball ||x|| <= {said(excluded, 'exact')}")
    status, summary = _verdict(cells, region, certified, target, simulated.diverged, claim, refuted)
    details, proof = _details(cells, claim if status == "pass" else None)
    return Check(NAME, status, terms, summary, details, time.perf_counter() - start, {PROOF_SUFFIX: proof})


def _estimate_only(model64: CoILSModel, system: System, spec: ModelSpec, settings, excluded: float, stage,
                   start: float) -> Check:
    """The inconclusive check where its argument is not sound (f without a component form, or a
    discontinuous controller): only the sampled level, an estimate (none where f cannot be
    evaluated at all)."""
    why = ("the system has no component form, so f has no sound bounds" if system.rhs is None
           else "the bang-bang controller is discontinuous")
    stage("grid (estimate only)")
    sampled = (Term(sampled_level(model64, system, excluded, seed=settings.seed), "estimate",
                    "dense sampling of the true Vdot (not a proof)") if system.simulates
               else Term(None, "estimate", "not sampled: the system is known only through its data"))
    reported = "only a sampled estimate is reported" if system.simulates else "f cannot be evaluated, so nothing is sampled"
    return Check(NAME, "inconclusive", {"level": Term(None, "estimate", f"not certified: {why}"), "sampled_level": sampled},
                 f"grid check not sound here: {why}; {reported}", {}, time.perf_counter() - start)


def _simulate(model64: CoILSModel, system: System, settings, level: float, certified: bool) -> _Simulated:
    """The simulated basin, and the certified starts that leave {V <= level} or are slow."""
    basin_radius = BASIN_RADIUS_FRACTION * system.half_width
    _, converged, peak_v = simulated_basin(model64, system, basin_radius, return_peak_v=True, seed=settings.seed)
    _, start_inside = region_mask(model64, system, level if certified else -np.inf, BASIN_GRID, settings.seed)
    # a certified start contradicts the certificate if its trajectory escapes or leaves {V <= c}
    # (V must not increase along it); slow convergence within the simulated time does not
    tolerance = 1e-6 * max(abs(level), 1e-12)
    diverged = int((start_inside & (peak_v > level + tolerance)).sum()) if certified else 0
    return _Simulated(float(converged.mean()), diverged, int((start_inside & ~converged).sum()))


def _terms(system: System, settings, region, certified: bool, target: float, shares: tuple[float, float],
           simulated: _Simulated) -> dict[str, Term]:
    """The check's terms (:data:`TERMS`), each with its method; ``shares`` are the sampled shares of
    X in the components of {V <= c} and of {V <= the sampled level}."""
    area_fraction, sampled_fraction = shares
    excluded = settings.excluded_fraction * system.half_width
    basin_radius = BASIN_RADIUS_FRACTION * system.half_width  # "reaches the neighbourhood": the learned equilibrium may sit off the origin
    basin_fraction, diverged, slow = simulated.basin_fraction, simulated.diverged, simulated.slow
    sampling = estimate_points(system, SAMPLING_GRID, settings.seed)  # only for the terms' methods
    basin = estimate_points(system, BASIN_GRID, settings.seed)
    basin_starts = (f"{basin.size} of X as initial states" if basin.quasi_random
                    else f"a {BASIN_GRID}^n grid of initial states")
    not_simulated = " (not simulated: the time budget was spent)" if basin_fraction is None else ""
    return {
        "level": Term(region.level if certified else None, "lower_bound" if certified else "estimate",
                      f"largest c with {{V <= c}} inside X and Vdot < 0 proven on every cell meeting it outside the "
                      f"excluded ball (limited by: {region.limiting}); interval jets of the true closed loop"),
        "sampled_level": Term(target, "estimate", f"largest c that dense sampling ({sampling.size}) of the true Vdot cannot refute"),
        "level_over_sampled": Term(region.level / target if certified and target > 0 else None, "estimate",
                                   "certified level / sampled level"),
        "inner_level": Term(region.inner_level, "upper_bound", "max of V over the excluded ball"),
        "excluded_radius": excluded_term(settings, excluded),
        "certified_area_fraction": Term(area_fraction, "estimate",
                                        f"share of {points_of_x(sampling)} in the component of {{V <= c}} at the origin"),
        "sampled_area_fraction": Term(sampled_fraction, "estimate",
                                      f"share of {points_of_x(sampling)} in the component of {{V <= sampled level}} at "
                                      "the origin: what a certificate of this V could reach, as far as sampling sees; "
                                      "the certified share falls short of it by what the bounds and the budget left "
                                      "unproven"),
        "certified_area_fraction_lower": Term(share_lower(region.area_lower, system.x_lb, system.x_ub)
                                              if certified else 0.0, "lower_bound",
                                              "area of cells with V <= c throughout, over the area of X, rounded down"),
        "simulated_basin_fraction": Term(basin_fraction, "estimate",
                                         f"share of {basin_starts} from which the true closed loop "
                                         f"ends within {BASIN_RADIUS_FRACTION:g} x half-width of X ({said(basin_radius, 'exact')}) after {BASIN_SECONDS:g} s "
                                         f"(RK4, step {BASIN_STEP:g} s)"
                                         + not_simulated),
        "certified_over_basin": Term(area_fraction / basin_fraction if basin_fraction else None, "estimate",
                                     "certified area / simulated basin area" + not_simulated),
        "certified_starts_leaving_region": Term(diverged, "exact" if diverged is not None else "estimate",
                                                "certified initial states whose simulated trajectory escapes or leaves "
                                                "{V <= c} (must be 0)" + not_simulated),
        "certified_starts_not_yet_converged": Term(slow, "exact" if slow is not None else "estimate",
                                                   f"certified initial states not within the basin radius after {BASIN_SECONDS:g} s "
                                                   "(slow, not a contradiction)" + not_simulated),
    }


def _refuted_terms(refuted: tuple[float, float] | None) -> dict[str, Term]:
    """The two bounds of a refutation (:func:`verify.bounds._cells.refutation`), none without one."""
    if refuted is None:
        return {}
    return {"counterexample_level": Term(refuted[0], "upper_bound",
                                         "upper bound of V over the failing cell (the true Vdot >= 0 proven at its centre, "
                                         "outside the excluded ball) with the lowest such bound"),
            "inner_level_lower": Term(refuted[1], "lower_bound",
                                      f"the largest rigorous lower bound of V at {BALL_POINTS} points of the excluded "
                                      "ball (seed 0) or over a cell inside it")}


def _verdict(cells, region, certified: bool, target: float, diverged: int | None, claim: str,
             refuted: tuple[float, float] | None) -> tuple[str, str]:
    """The status and summary: a contradiction seen in simulation fails; a spent budget is never a
    pass; ``refuted`` (:func:`refutation`) says why no refinement could certify a set."""
    if diverged:  # None (not simulated) or 0: no contradiction seen
        return "fail", (f"BUG: {diverged} simulated trajectories from inside the certified region leave it; "
                        "the certificate contradicts the simulation and must not be trusted")
    if certified and cells.budget_spent:  # the claim holds, but a spent budget is never a pass
        unfinished = ("before the check completed" if cells.out_of_time  # in the refinement or the area pass
                      else f"before the sampled level {said(target, 'estimate')} (an estimate) was reached")
        return "inconclusive", f"{_spent(cells)} {unfinished}; proven so far: {claim}"
    if certified:
        return "pass", claim
    if refuted is not None:
        upper, lower = _apart(*refuted)
        return "fail", (f"no sublevel set can be certified: the true Vdot >= 0 at a point outside the excluded ball "
                        f"(a cell's centre) where V <= {upper}, while V >= {lower} at a point of the ball, so every "
                        "sublevel set {V <= c} that holds the ball holds that point")
    if cells.budget_spent:
        return "inconclusive", f"{_spent(cells)} before a region could be certified"
    return "fail", (f"no sublevel set certified: the decrease of V is refuted or unproven at level "
                    f"{said(region.level, 'exact')} <= {said(region.inner_level, 'exact')} "
                    "(an upper bound of V on the excluded ball)")


def _apart(upper: float, lower: float) -> tuple[str, str]:
    """``upper`` rounded up and ``lower`` rounded down (``upper < lower``), with as many significant
    digits as the printed upper bound needs to lie below the printed lower bound."""
    for digits in range(4, 18):
        shown = said(upper, "upper_bound", digits), said(lower, "lower_bound", digits)
        if Decimal(shown[0]) < Decimal(shown[1]):
            break
    return shown


def _details(cells, claim: str | None) -> tuple[dict, bytes]:
    """The details (cell counts, the listed failing and open cells, the claim of a pass, the
    proof file's record) and the proof file's bytes."""
    counts = {name: int((cells.state == code).sum())
              for name, code in (("decrease", DECREASE), ("fail", FAIL), ("unknown", UNKNOWN), ("excluded", EXCLUDED))}
    details = {
        "cells": counts, "cells_evaluated": cells.cells_evaluated, "time_budget_spent": cells.out_of_time,
        "cell_budget_spent": cells.cell_budget_spent,
        "failing_cells": listed_cells(cells, cells.state == FAIL),
        "unknown_cells": listed_cells(cells, cells.state == UNKNOWN),
        "claim": claim,
    }
    proof = proof_file(cells)
    details["proof"] = proof_record(NAME, PROOF_SUFFIX, proof, cells)
    return details, proof


def cells_progress(stage, budget: int, every: float = 1.0):
    """A progress callback of :func:`check_cells` that reports the cells evaluated as a stage,
    at most once every ``every`` seconds."""
    count, shown = 0, time.monotonic()

    def progress(cells: int) -> None:
        nonlocal count, shown
        count += cells
        if time.monotonic() - shown >= every:
            shown = time.monotonic()
            stage(f"grid: {count} of at most {budget} cells")
    return progress


def points_of_x(samples: EstimatePoints) -> str:
    """The sampled points of X in a term's method: "a 401^2 grid of X" or "N scrambled Sobol points of X"."""
    return f"{samples.size} of X" if samples.quasi_random else f"a {samples.size} grid of X"


def _spent(cells) -> str:
    return "time budget spent" if cells.out_of_time else f"cell budget ({cells.cells_evaluated} cells) spent"


def _run(context: CheckContext) -> Check:
    return grid_check(context.model64, context.spec, context.system, context.settings, context.deadline,
                      context.stage)


DEFINITION = register(CheckDefinition(
    name=NAME, title=TITLE, run=_run, terms=TERMS,
    claims=region_claims(TITLE, "grid check, using the true system's formula shown below"),
    cost=25.0, requires_formula=True, claim_basis=True,
    region=Region(level_term="level", area_term="certified_area_fraction")))
