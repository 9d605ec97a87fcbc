"""Every check on a three-state system, in bounded memory (docs/design.md, "Dimensions and scale").

* The two helpers of verify/_sampling.py: for n = 2 they give exactly the grids used so far; for
  n >= 3 the points of a sampled estimate are scrambled Sobol points (as many as a planar grid's,
  reproducible from the seed) and covers have fewer cells per dimension, within a budget.
* ``LINEAR3``: ``xdot = A x + B u`` on X = [-1, 1]^3 with |u| <= 1, where A's symmetric part is -I.
  With the all-zero model (V = eps_pd ||x||^2, u* = 0) the true Vdot = -2 eps_pd ||x||^2, so the
  grid check's level is at most eps_pd (the inscribed ball) and its certified set is a ball.
* With a seeded untrained tiny model, every check runs to completion and every sound term lies
  on its side of values sampled independently (Sobol points, float64, autograd).
"""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch
from scipy.spatial import cKDTree
from scipy.stats import qmc

import coils
import verify.checks._grid as grid_check_module
from coils.closed_loop import regular_grid
from coils.data import sample_dataset
from grid_fixtures import EPS_PD, zero_model
from verify import certify
from verify._sampling import cells_per_dim, estimate_points, quasi_random_count
from verify._settings import VerifySettings
from verify.arithmetic._extract import model_spec
from verify.arithmetic._partition import INITIAL_BOXES, grid_boxes, initial_splits
from verify.certificate._numbers import canonical
from verify.bounds._cells import EXCLUDED, check_cells
from verify.checks._grid import SAMPLING_GRID, grid_check, sampled_level, true_decrease_samples
from verify.checks._model import CONTROLLER_BOXES

A = np.array([[-1.0, 0.5, 0.0], [-0.5, -1.0, 0.3], [0.0, -0.3, -1.0]])


def linear3_rhs(x, u, m, p):
    return [-x[0] + 0.5 * x[1], -0.5 * x[0] - x[1] + 0.3 * x[2] + u[0], -0.3 * x[1] - x[2]]


LINEAR3 = coils.System(name="linear3", formula="xdot = A x + B u, A + A^T = -2 I, B = e_2",
                       x_lb=(-1, -1, -1), x_ub=(1, 1, 1), u_lim=(1.0,), rhs=linear3_rhs)

#: small budgets: the whole certificate of a tiny model in about ten seconds
SETTINGS = VerifySettings(density_cells=32, max_boxes=2000, fstar_max_boxes=512, samples=500, r_candidates=4,
                          grid_max_cells=500, local_max_cells=5000, network_max_boxes=2000, time_budget=300)


@pytest.fixture(autouse=True)
def coarse_rollouts(monkeypatch):
    """The grid check's simulated basin (an estimate, not part of any claim) with RK4 step 0.1."""
    monkeypatch.setattr(grid_check_module, "BASIN_STEP", 0.1)


def box_system(n: int) -> coils.System:
    return coils.System(name=f"box{n}", formula="xdot = -x", x_lb=(-1.0,) * n, x_ub=(2.0,) * n, u_lim=(1.0,),
                        torch_f=lambda x, u: -x)


# --- the helpers ------------------------------------------------------------------------------
@pytest.mark.parametrize("k", [SAMPLING_GRID, 61, 41])
def test_estimate_points_of_a_planar_system_are_the_grid_used_so_far(k):
    system = box_system(2)
    samples = estimate_points(system, k, seed=7)
    points, axes = regular_grid(system, k)
    assert not samples.quasi_random and samples.size == f"{k}^2"
    assert np.array_equal(samples.points, points)
    assert all(np.array_equal(a, b) for a, b in zip(samples.axes, axes))


def test_estimate_points_from_three_dimensions_are_scrambled_sobol_points():
    k = SAMPLING_GRID
    three, four = estimate_points(box_system(3), k, seed=0), estimate_points(box_system(4), k, seed=0)
    assert three.quasi_random and four.quasi_random
    assert len(three.points) == len(four.points) == quasi_random_count(k) == 2**17  # independent of n
    assert "scrambled Sobol points (seed 0)" in three.size
    assert np.all((three.points >= -1.0) & (three.points <= 2.0))
    # reproducible: the same seed gives the same points, scipy's own scrambled Sobol points
    unit = qmc.Sobol(d=3, scramble=True, seed=0).random_base2(17)
    assert np.array_equal(three.points, qmc.scale(unit, [-1.0] * 3, [2.0] * 3))
    assert np.array_equal(estimate_points(box_system(3), k, seed=0).points, three.points)
    assert not np.array_equal(estimate_points(box_system(3), k, seed=1).points, three.points)
    # quasi-random, not a grid: nearly every coordinate value is distinct
    assert len(np.unique(three.points[:, 0])) == len(three.points)


@pytest.mark.parametrize("default", [CONTROLLER_BOXES, 256, 32, 16, 8])
def test_cells_per_dim_keeps_the_planar_covers(default):
    assert cells_per_dim(default, 1) == default
    assert cells_per_dim(default, 2) == default


@pytest.mark.parametrize("default, dims, expected", [(64, 3, 16), (256, 3, 40), (32, 3, 10), (16, 3, 6),
                                                     (64, 4, 8), (32, 6, 3), (8, 30, 1)])
def test_cells_per_dim_is_the_largest_count_within_the_budget(default, dims, expected):
    k = cells_per_dim(default, dims)
    assert k == expected
    assert k**dims <= default**2 and (k == 1 or (k + 1) ** dims > default**2)


def test_initial_splits_keep_every_grid_of_the_planar_systems():
    for splits, dims in ((16, 2), (8, 3), ((8, 8, 1), 3), (1, 3), (16, 3), (8, 4), ((8, 8, 8, 1), 4)):
        assert initial_splits(splits, dims) is splits  # exactly today's argument, at most INITIAL_BOXES boxes
    capped = initial_splits((8, 8, 8, 8, 8, 1), 6)
    assert capped == (5, 5, 5, 5, 5, 1) and np.prod(capped) <= INITIAL_BOXES
    assert np.prod(initial_splits(16, 4)) <= INITIAL_BOXES


@pytest.mark.parametrize("n", [3, 5])
def test_a_reduced_cover_still_covers_the_box(n):
    lo, hi = np.full(n, -1.0), np.full(n, 2.0)
    box_lo, box_hi = grid_boxes(lo, hi, cells_per_dim(32, n))
    assert len(box_lo) <= 32**2
    assert np.array_equal(box_lo.min(0), lo) and np.array_equal(box_hi.max(0), hi)
    assert np.isclose(np.prod(box_hi - box_lo, axis=1).sum(), 3.0**n)  # no gaps, no overlaps
    points = qmc.scale(qmc.Sobol(d=n, seed=3).random(1024), lo, hi)
    inside = np.all((points[:, None] >= box_lo) & (points[:, None] <= box_hi), axis=2)
    assert inside.any(axis=1).all()


# --- the checks on a three-state system -----------------------------------------------------
def test_grid_cells_of_a_three_state_model_bound_the_sampled_true_decrease():
    torch.manual_seed(1)
    model = coils.CoILSModel(LINEAR3, coils.ModelConfig(hidden_f=(8, 8), hidden_u=(8, 8), hidden_v=(8, 8))).double()
    cells = check_cells(model_spec(model), LINEAR3, 0.05, target_level=np.inf, max_cells=3000)
    assert len(cells.lo) >= 10**3 and cells.lo.min() == -1.0 and cells.hi.max() == 1.0  # 10^3 initial cells
    rng = np.random.default_rng(0)
    keep = np.flatnonzero(cells.state != EXCLUDED)
    pick = rng.choice(keep, size=min(400, len(keep)), replace=False)
    t = rng.uniform(size=(len(pick), 8, 3))
    points = (cells.lo[pick, None] + t * (cells.hi[pick, None] - cells.lo[pick, None])).reshape(-1, 3)
    value, vdot = true_decrease_samples(model, LINEAR3, points)
    owner = np.repeat(pick, 8)
    assert np.all(vdot <= cells.vdot_hi[owner])
    assert np.all((cells.v_lo[owner] <= value) & (value <= cells.v_hi[owner]))


@pytest.mark.slow
def test_the_grid_check_of_the_closed_form_three_state_case():
    model = zero_model(LINEAR3)
    check = grid_check(model, model_spec(model), LINEAR3, replace(SETTINGS, grid_max_cells=3_000))
    level = check.terms["level"].value
    assert check.status in ("pass", "inconclusive")  # inconclusive: the cell budget is spent near c = eps_pd
    assert check.terms["level"].kind == "lower_bound" and 0.45 < level <= EPS_PD
    assert level <= check.terms["sampled_level"].value == pytest.approx(EPS_PD, rel=1e-4)  # min of V on X's faces
    # the certified component is the ball ||x||^2 <= level / eps_pd: its share of X
    ball = 4.0 / 3.0 * np.pi * (level / EPS_PD) ** 1.5 / 8.0
    assert check.terms["certified_area_fraction"].value == pytest.approx(ball, abs=0.01)
    assert check.terms["certified_area_fraction_lower"].value <= ball
    assert check.terms["simulated_basin_fraction"].value == 1.0
    assert check.terms["certified_starts_leaving_region"].value == 0
    assert "scrambled Sobol points (seed 0)" in check.terms["sampled_level"].method
    again = sampled_level(model, LINEAR3, 0.05, seed=0)  # reproducible, recorded to 6 digits
    assert canonical(again, "estimate") == check.terms["sampled_level"].value


def jacobian_norms(function, z: torch.Tensor) -> np.ndarray:
    """Spectral norms of the Jacobians of ``function`` (batched, float64 autograd) at the rows of z."""
    z = z.clone().requires_grad_(True)
    out = function(z)
    rows = [torch.autograd.grad(out[:, i].sum(), z, retain_graph=True)[0] for i in range(out.shape[1])]
    return np.linalg.norm(torch.stack(rows, 1).detach().numpy(), ord=2, axis=(1, 2))


@pytest.mark.slow
def test_every_check_runs_on_a_three_state_system_and_every_bound_holds():
    torch.manual_seed(0)
    model = coils.CoILSModel(LINEAR3, coils.ModelConfig(hidden_f=(8, 8), hidden_u=(8, 8), hidden_v=(8, 8))).double()
    data = sample_dataset(LINEAR3, 2000, 0)
    certificate = certify(model, LINEAR3, data, settings=SETTINGS)
    assert set(certificate.checks) == {"model", "networks", "theorem2", "grid", "stability", "local_data"}
    assert all(c.status in ("pass", "fail", "inconclusive") for c in certificate.checks.values())
    value = certificate.value

    # the sound terms against their own sampled estimates
    for upper, sampled in (("L_f", "L_f_sampled"), ("L_f_star", "L_f_star_sampled"), ("L_u", "L_u_sampled"),
                           ("M_r", "M_r_sampled"), ("delta", "delta_grid")):
        assert value("theorem2", upper) >= value("theorem2", sampled)
    for name in ("g_v", "g_u", "g_f"):
        assert value("networks", f"{name}_tightest") >= value("networks", f"{name}_sampled")
    assert value("model", "grad_V_norm_min") <= value("model", "grad_V_norm_min_sampled")

    # ... and against values sampled here, at scrambled Sobol points of X x U
    unit = qmc.Sobol(d=4, scramble=True, seed=5).random_base2(12)
    xu = torch.as_tensor(qmc.scale(unit, [-1.0] * 3 + [-1.0], [1.0] * 3 + [1.0]))
    x = xu[:, :3]
    assert jacobian_norms(lambda z: LINEAR3.f(z[:, :3], z[:, 3:]), xu).max() <= value("theorem2", "L_f")
    assert np.linalg.norm(np.hstack([A, [[0.0], [1.0], [0.0]]]), 2) <= value("theorem2", "L_f") * (1 + 1e-12)
    assert jacobian_norms(model.u_star, x).max() <= value("theorem2", "L_u")
    with torch.no_grad():
        u_star = model.u_star(x).numpy()
        grad_norm = model.grad_V(x).norm(dim=-1).numpy()
        errors = torch.tensor(data.xdot) - model.f_star(torch.tensor(data.x), torch.tensor(data.u))
    assert np.abs(u_star).max() <= value("model", "u_star_over_u_lim")
    outside = x.norm(dim=-1).numpy() >= value("theorem2", "r")
    assert value("model", "grad_V_norm_min") <= grad_norm[outside].min()
    assert grad_norm[outside].max() <= value("theorem2", "M_r")
    e, largest = certificate.checks["theorem2"].terms["e"], errors.norm(dim=-1).max().item()
    if e.kind == "estimate":  # not bounded where the condition fails even with it: its float64 value, to nearest
        assert "not bounded" in e.method and abs(largest - e.value) <= 5e-6 * largest
    else:
        assert largest <= e.value * (1 + 1e-12)
    # delta bounds the distance of (x, u*(x)) to the data at any x in X
    distance, _ = cKDTree(np.hstack([data.x, data.u])).query(np.hstack([x.numpy(), u_star]))
    assert distance.max() <= value("theorem2", "delta")
    assert "10^3 cell centres" in certificate.checks["theorem2"].terms["delta"].method
    assert "16^n boxes" in certificate.checks["model"].terms["u_star_over_u_lim"].method

    # the grid check's estimates come from the seeded Sobol points
    grid = certificate.checks["grid"]
    for term in ("sampled_level", "certified_area_fraction", "simulated_basin_fraction"):
        assert "scrambled Sobol points (seed 0)" in grid.terms[term].method
    again = sampled_level(model, LINEAR3, value("grid", "excluded_radius"), seed=0)
    assert canonical(again, "estimate") == value("grid", "sampled_level")

    # the report draws the planar figures on the slices x3 = 0 and x1 = 0
    from verify.report import render_report

    page = render_report(certificate, model, LINEAR3)
    assert "<html" in page.lower()
    for i, j in ((0, 1), (1, 2)):
        assert f'aria-label="phase portrait slice {i} {j}"' in page and f'aria-label="lyapunov slice {i} {j}"' in page


def test_the_grid_cell_budget_grows_tenfold_per_state_beyond_the_plane():
    settings = VerifySettings()
    assert [settings.grid_cells(n) for n in (1, 2, 3, 4, 5)] == [100_000, 100_000, 1_000_000, 3_000_000, 3_000_000]
    assert VerifySettings(grid_max_cells=500).grid_cells(3) == 5_000
    assert VerifySettings(grid_max_cells=5_000_000).grid_cells(4) == 5_000_000  # never below what was asked


def test_the_time_budget_doubles_per_state_beyond_the_plane():
    assert [VerifySettings(time_budget=900).seconds(n) for n in (2, 3, 4)] == [900, 1800, 3600]
