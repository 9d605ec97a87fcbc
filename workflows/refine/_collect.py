"""Collect a round's samples: states in the cells a certificate left open, controls on the closed loop."""
from __future__ import annotations

import copy

import numpy as np
import torch

from coils.systems import System
from workflows.refine._plan import RefineSettings, RoundPlan


def whole_domain(system: System) -> np.ndarray:
    """X as one cell ``[[*lo, *hi]]``."""
    return np.asarray([[*system.x_lb, *system.x_ub]], dtype=np.float64)


def states_in_cells(cells: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """``n`` states uniform in the boxes: half chosen by box area, half equally per box."""
    dim = cells.shape[1] // 2
    lo, hi = cells[:, :dim], cells[:, dim:]
    area = np.prod(hi - lo, axis=1)
    by_area = rng.choice(len(cells), size=n // 2, p=area / area.sum())
    equal = rng.integers(0, len(cells), size=n - n // 2)
    box = np.concatenate([by_area, equal])
    return lo[box] + rng.uniform(size=(n, dim)) * (hi[box] - lo[box])


def states_around_origin(system: System, inner_radius: float, n: int, rng: np.random.Generator) -> np.ndarray:
    """``n`` states at radii log-uniform between ``inner_radius`` and X's largest half-width, in
    uniformly random directions, clipped to X: as many samples in every ring ``[r, 2r]`` around
    the excluded ball, where V and its decrease are smallest, as in the outermost one."""
    directions = rng.normal(size=(n, system.state_dim))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    radii = np.exp(rng.uniform(np.log(inner_radius), np.log(system.half_width), size=(n, 1)))
    return np.clip(radii * directions, system.x_lb, system.x_ub)


@torch.no_grad()
def closed_loop_controls(model, states: np.ndarray, jitter: float, rng: np.random.Generator) -> np.ndarray:
    """``u*(x) + N(0, (jitter u_lim)^2)``, clipped to U, at each state."""
    limit = np.asarray(model.system.u_lim)
    u = copy.deepcopy(model).double().u_star(torch.as_tensor(states)).numpy()
    return np.clip(u + rng.normal(size=u.shape) * jitter * limit, -limit, limit)


def grid_in_cells(cells: np.ndarray, n: int) -> np.ndarray:
    """About ``n`` states (never more) on a regular sub-grid of each box: ``s^d`` points per box at
    the centres of its ``s^d`` equal sub-boxes, ``s = floor((n / boxes)^(1/d))`` (at least 1, and
    then only the first ``n`` boxes), so that no point of a box is farther than its half-diagonal
    over ``s`` from a state."""
    dim = cells.shape[1] // 2
    per_side = max(1, int(np.floor((n / len(cells)) ** (1 / dim) + 1e-9)))
    cells = cells[: n if per_side == 1 else None]
    lo, hi = cells[:, :dim], cells[:, dim:]
    offsets = (np.stack(np.meshgrid(*[np.arange(per_side)] * dim, indexing="ij"), -1).reshape(-1, dim) + 0.5) / per_side
    return (lo[:, None, :] + offsets[None] * (hi - lo)[:, None, :]).reshape(-1, dim)


def collect_for_local_data(cells: np.ndarray, model, excluded_radius: float, settings: RefineSettings,
                           rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """A data-only round's states and controls, all on the closed loop (``u = u*(x)`` exactly, the
    graph the local-data bound measures distances to): half on regular sub-grids of the cells the
    check left open (:func:`grid_in_cells`; its cells near the origin are the smallest, so the
    density grows toward the origin as the bound needs), half at log-uniform radii around the
    excluded ball (:func:`states_around_origin`)."""
    half = settings.samples_per_round // 2
    states = np.concatenate([grid_in_cells(cells, half),
                             states_around_origin(model.system, excluded_radius, settings.samples_per_round - half, rng)])
    return states, closed_loop_controls(model, states, 0.0, rng)


def collect(plan: RoundPlan, cells: np.ndarray, model, excluded_radius: float, settings: RefineSettings,
            rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """The round's states and controls: in ``cells`` with jittered closed-loop controls, then (for
    reshaping) ``plan.on_loop`` exactly on the closed loop, half uniform over X and half around
    the excluded ball. The last ``plan.on_loop`` rows are the closed-loop samples."""
    system = model.system
    states = states_in_cells(cells, settings.samples_per_round - plan.on_loop, rng)
    controls = closed_loop_controls(model, states, settings.control_jitter, rng)
    if plan.on_loop:
        loop_states = np.concatenate([states_in_cells(whole_domain(system), plan.on_loop - plan.on_loop // 2, rng),
                                      states_around_origin(system, excluded_radius, plan.on_loop // 2, rng)])
        states = np.concatenate([states, loop_states])
        controls = np.concatenate([controls, closed_loop_controls(model, loop_states, 0.0, rng)])
    return states, controls
