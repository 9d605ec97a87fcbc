"""The ``grid`` check (verify/bounds/_cells.py, verify/checks/_grid.py): sound decrease of V along the TRUE
closed loop on an adaptive partition of X, and the certified region of attraction {V <= c}.

The systems and models are closed-form (tests/verify/grid_fixtures.py): user systems in component
form (so f has sound interval bounds) and CoILS models whose weights are zero except a few set by
hand, so that V = eps_pd ||x||^2 (up to a small random g_V in the property tests) and the true
Vdot is known in closed form:

* a decrease that fails only in a disc much smaller than the initial grid spacing is found;
* a stabilising controller passes and the same controller with its sign flipped fails;
* xdot = -x with V = eps_pd ||x||^2 on [-1, 1]^2 certifies c -> eps_pd (the inscribed disc);
* no certified initial state diverges in simulation, and V never exceeds c along it;
* cells at and around the origin give no NaN, and cells inside the excluded ball are EXCLUDED;
* every cell's bounds hold at random points of the cell (random untrained models);
* grid_check's terms, claim and its "BUG" branch.
"""
from __future__ import annotations

import json
import math
import re
import time
import warnings
from dataclasses import replace
from fractions import Fraction

import numpy as np
import pytest
import torch

import verify.checks._grid as grid_check_module
import coils
from coils.simulate import rollout, true_closed_loop
from grid_fixtures import (EPS_PD, bump_failing_point, bump_system, core_positive_radius, core_system,
                           linear_system, negate_last_layer, random_cubic_system, random_model, refuted_model,
                           saddle_system, stabilising_model, zero_model)
from verify.arithmetic._extract import model_spec
from verify.arithmetic._interval import Interval
from verify.certificate._numbers import canonical
from verify.bounds._cells import (BALL_POINTS, DECREASE, EXCLUDED, FAIL, UNKNOWN, ball_value_lower, certified_region,
                                  check_cells, decrease_enclosure, refine_area, refutation)
from verify.checks._grid import grid_check, region_mask, sampled_level, true_decrease_samples
from verify.checks._local_data import local_data_check
from verify.certificate._result import KINDS
from verify._sampling import estimate_points
from verify._settings import VerifySettings

#: a small cell budget for grid_check (its initial grid is 32 x 32 = 1024 cells)
GRID_SETTINGS = VerifySettings(grid_max_cells=2000)


def cells_and_region(model, system, radius, *, target, initial=8, max_cells=3000, **kwargs):
    cells = check_cells(model_spec(model), system, radius, target_level=target, initial=initial,
                        max_cells=max_cells, **kwargs)
    return cells, certified_region(cells, radius)


def true_vdot(model, system, points):
    return true_decrease_samples(model, system, np.atleast_2d(np.asarray(points, float)))[1]


def far_corner_norm(cells):
    return np.linalg.norm(np.maximum(np.abs(cells.lo), np.abs(cells.hi)), axis=1)


@pytest.fixture
def coarse_rollouts(monkeypatch):
    """grid_check's simulated basin with RK4 step 0.1 instead of 0.025 (same 61^2 starts, same
    horizon): four times fewer steps. The closed loops here have Lipschitz constants of a few units,
    well inside RK4's stability region at this step, and decay smoothly."""
    monkeypatch.setattr(grid_check_module, "BASIN_STEP", 0.1)


# --- 1. a decrease failure much smaller than the grid spacing ------------------------------------
@pytest.mark.parametrize("target", ["sampled", "bump-free"])
def test_failure_in_a_disc_smaller_than_the_grid_spacing_is_not_certified(target):
    """xdot = -x + 2 sech^2(||x - (0.5, 0)||^2 / 0.02^2) e_1, V = 0.5 ||x||^2: Vdot >= 0 only in a
    disc of radius ~0.023 around (0.5, 0), a vertex of the initial 8 x 8 grid (spacing 0.25)."""
    system = bump_system((0.5, 0.0), 0.02)
    model = zero_model(system)
    bad = bump_failing_point(system)
    assert true_vdot(model, system, bad)[0] >= 0 and 0.45 < bad[0] < 0.5
    # the initial grid cannot see it: at the centres of the four cells meeting (0.5, 0), Vdot < 0
    centres = [(0.375, 0.125), (0.625, 0.125), (0.375, -0.125), (0.625, -0.125)]
    assert (true_vdot(model, system, centres) < 0).all()
    # "bump-free": steer the refinement to the level the system would have without the bump
    level_target = sampled_level(model, system, 0.02) if target == "sampled" else EPS_PD
    cells, region = cells_and_region(model, system, 0.02, target=level_target, initial=8, max_cells=1000)
    v_bad = EPS_PD * float(bad @ bad)
    assert region.level < v_bad, f"certified {{V <= {region.level}}} contains a state with Vdot >= 0 (V = {v_bad})"
    assert region.level > 0.8 * EPS_PD * 0.45**2  # not vacuous: nearly all of {V < V(bump)} is certified
    assert region.level > region.inner_level
    assert region.limiting in ("failing cell", "unproven cell")
    failing = cells.state == FAIL
    if failing.any():  # every reported counterexample is one
        centres = 0.5 * (cells.lo[failing] + cells.hi[failing])
        assert (true_vdot(model, system, centres) >= -1e-12).all()
        assert (np.linalg.norm(centres - [0.5, 0.0], axis=1) < 0.05).all()


def test_failure_missed_by_dense_sampling_is_still_found():
    """A bump of radius 0.001 centred between the 401^2 sampling points: the sampled level sees no
    failure (it reports the bump-free c = 0.5), the cell bounds do."""
    system = bump_system((0.5025, 0.0025), 0.001)
    model = zero_model(system)
    bad = bump_failing_point(system)
    assert true_vdot(model, system, bad)[0] >= 0
    target = sampled_level(model, system, 0.02)
    assert target == pytest.approx(EPS_PD)  # sampling misses the failure
    cells, region = cells_and_region(model, system, 0.02, target=target, initial=8, max_cells=1000)
    v_bad = EPS_PD * float(bad @ bad)
    assert region.level < v_bad
    assert region.level > 0.9 * v_bad  # nearly all of {V < V(bump)} is still certified


def test_spent_time_budget_keeps_the_level_sound():
    system = bump_system((0.5, 0.0), 0.02)
    model = zero_model(system)
    cells, region = cells_and_region(model, system, 0.02, target=EPS_PD, initial=8,
                                     deadline=time.monotonic() - 1.0)
    assert cells.out_of_time and cells.cells_evaluated == 64
    bad = bump_failing_point(system)
    assert region.level < EPS_PD * float(bad @ bad)


# --- 2. a sign-flipped controller ---------------------------------------------------------------
def test_stabilising_controller_passes_and_its_sign_flip_fails(coarse_rollouts):
    """xdot = [[-1, .5], [-.5, 1]] x + e_2 u is a saddle without control; u* = -3 tanh^3(x_2)
    makes V = 0.5 ||x||^2 decrease on X \\ {0}; with the last layer of g_u negated it increases
    near the x_2 axis arbitrarily close to the origin."""
    system = saddle_system()
    good = stabilising_model(system)
    bad = negate_last_layer(good)
    x = torch.tensor([[0.0, 0.5]], dtype=torch.float64)
    with torch.no_grad():
        assert good.u_star(x).item() < 0 < bad.u_star(x).item()
    assert true_vdot(good, system, [[0.0, 0.5]])[0] < 0 < true_vdot(bad, system, [[0.0, 0.5]])[0]

    passed = grid_check(good, model_spec(good), system, GRID_SETTINGS)
    assert passed.status == "pass", passed.summary
    assert passed.terms["level"].kind == "lower_bound"
    assert 0.45 < passed.terms["level"].value <= EPS_PD  # limited by the boundary of X only

    failed = grid_check(bad, model_spec(bad), system, GRID_SETTINGS)
    assert failed.status == "fail", failed.summary
    assert failed.terms["level"].value is None and failed.terms["level"].kind == "estimate"
    assert failed.details["claim"] is None
    assert failed.terms["certified_area_fraction"].value == 0.0
    assert failed.details["cells"]["fail"] > 0 and failed.details["failing_cells"]
    assert "no sublevel set certified" in failed.summary


@pytest.mark.parametrize("radius", [0.05, 0.3])
def test_the_ball_value_lower_bound_lies_below_the_maximum_of_v_on_the_ball(radius):
    """V = eps_pd ||x||^2 (the zero model): max_B V = eps_pd r^2 exactly, and the lower bound from
    points just inside the ball is at most that and within a relative 1e-5 of it. For a random
    model it is below V at the documented points (seed 0, radius (1 - 1e-6) r), and within 1e-9
    of their largest V: a rigorous and tight bound at those points."""
    system = linear_system()
    bound = ball_value_lower(model_spec(zero_model(system)), radius)
    assert EPS_PD * radius**2 * (1 - 1e-5) < bound <= EPS_PD * radius**2
    directions = np.random.default_rng(0).normal(size=(BALL_POINTS, 2))
    points = directions * ((1 - 1e-6) * radius / np.linalg.norm(directions, axis=1, keepdims=True))
    exact = max(Fraction(EPS_PD) * (Fraction(p) ** 2 + Fraction(q) ** 2) for p, q in points)
    assert Fraction(bound) <= exact  # below V's exact value at one of the points (V there: no rounding)
    assert all(Fraction(p) ** 2 + Fraction(q) ** 2 <= Fraction(radius) ** 2 for p, q in points)
    # no point, and so no bound, for a radius whose squares underflow
    assert ball_value_lower(model_spec(zero_model(system)), 1e-320) == -np.inf
    model = random_model(random_cubic_system(3), seed=3)
    with torch.no_grad():  # g_V's output weights 0.3, not 1e-3: V far from quadratic
        model.g_v.linears[-1].weight.mul_(300.0)
    bound = ball_value_lower(model_spec(model), radius)
    with torch.no_grad():
        largest = model.V(torch.as_tensor(points)).max().item()
    assert largest - 1e-9 < bound <= largest


class _Bounds:
    """An interval column: what an enclosure returns for V, Vdot and Vdot at the centres."""

    def __init__(self, lo, hi):
        self.lo, self.hi = np.asarray(lo, float)[:, None], np.asarray(hi, float)[:, None]


def _refuted_near(point, radius=0.2):
    """An enclosure for :func:`check_cells`: V = x_1^2 + 4 x_2^2 (exact bounds), Vdot < 0 proven
    except on cells within 0.05 of ``point`` (unknown), refuted (Vdot >= 0 at the centre) where
    the centre lies within 0.01 of it."""
    point = np.asarray(point, float)

    def enclosure(lo, hi):
        low = np.where((lo <= 0) & (hi >= 0), 0.0, np.minimum(lo**2, hi**2))
        high = np.maximum(lo**2, hi**2)
        near = np.linalg.norm(np.clip(point, lo, hi) - point, axis=1) < 0.05
        refuted = np.linalg.norm(0.5 * (lo + hi) - point, axis=1) < 0.01
        return (_Bounds(low[:, 0] + 4 * low[:, 1], high[:, 0] + 4 * high[:, 1]),
                _Bounds(np.full(len(lo), -2.0), np.where(near, 1.0, -1.0)),
                _Bounds(np.where(refuted, 0.0, -1.0), np.where(refuted, 1.0, -1.0)))

    return enclosure


def test_a_counterexample_below_v_on_the_excluded_ball_stops_the_refinement():
    """V = x_1^2 + 4 x_2^2 with a counterexample near (0.265, 0.015), where V is about 0.071, while V
    reaches 0.16 on the excluded ball of radius 0.2 (on the x_2 axis): every sublevel set that
    holds the ball holds the counterexample. :func:`refutation` shows it from the cells (V's upper
    bound on a failing cell below its lower bound on a cell inside the ball), and given a
    ``ball_floor`` the refinement stops at once; without it, it goes on splitting the
    unproven cells below the counterexample's V, and certifies nothing either."""
    system, radius = linear_system(), 0.2
    spec = model_spec(zero_model(system))
    runs = {floor: check_cells(spec, system, radius, target_level=1.0, initial=64, max_cells=20000,
                              enclosure=_refuted_near((0.265, 0.015)), ball_floor=floor) for floor in (None, 0.0)}
    for cells in runs.values():
        region = certified_region(cells, radius)
        assert not region.level > region.inner_level
    assert runs[0.0].cells_evaluated == 64 * 64 < runs[None].cells_evaluated / 2
    upper, lower = refutation(runs[0.0].state, runs[0.0].v_lo, runs[0.0].v_hi, 0.0)
    assert 0.265**2 < upper < lower <= 4 * radius**2
    failing = (runs[0.0].state == FAIL) & (runs[0.0].v_hi == upper)
    centre = 0.5 * (runs[0.0].lo[failing] + runs[0.0].hi[failing])[0]
    assert np.linalg.norm(centre - [0.265, 0.015]) < 0.01 and np.linalg.norm(centre) > radius
    inside = (runs[0.0].state == EXCLUDED) & (runs[0.0].v_lo == lower)
    assert (far_corner_norm(runs[0.0])[inside] <= radius).all()
    # no refutation where no failing cell lies below V on a cell inside the ball
    assert refutation(np.array([FAIL, EXCLUDED]), np.array([0.3, 0.1]), np.array([0.4, 0.2]), 0.0) is None
    assert refutation(np.array([UNKNOWN, EXCLUDED]), np.array([0.0, 0.1]), np.array([0.01, 0.2]), 0.0) is None
    # a floor given alone stops it too: here V on the failing cell (about 0.12) exceeds V on every
    # cell inside the ball (below 0.1), but not a lower bound 0.15 of max_B V = 0.16
    alone = {floor: check_cells(spec, system, radius, target_level=1.0, initial=64, max_cells=20000,
                                enclosure=_refuted_near((0.33, 0.015)), ball_floor=floor) for floor in (0.0, 0.15)}
    assert alone[0.15].cells_evaluated == 64 * 64 < alone[0.0].cells_evaluated
    assert refutation(alone[0.15].state, alone[0.15].v_lo, alone[0.15].v_hi, 0.0) is None
    assert refutation(alone[0.15].state, alone[0.15].v_lo, alone[0.15].v_hi, 0.15)[1] == 0.15
    # NaN bounds claim nothing
    assert refutation(np.array([FAIL, EXCLUDED]), np.array([0.0, np.nan]), np.array([0.01, 0.2]), 0.0) is None
    assert refutation(np.array([FAIL, EXCLUDED]), np.array([0.0, 0.1]), np.array([np.nan, 0.2]), 0.5) is None
    assert refutation(np.array([FAIL, EXCLUDED]), np.array([0.0, 0.1]), np.array([0.01, 0.2]), np.nan) is None
    # the floor given (V's lower bound at points of the ball) counts as a cell inside it does
    assert refutation(np.array([FAIL, EXCLUDED]), np.array([0.3, 0.1]), np.array([0.4, 0.2]), 0.5) == (0.4, 0.5)


def test_the_grid_check_says_when_a_counterexample_lies_below_v_on_the_excluded_ball():
    """A random controller, negated, with a steep random g_V: V is far from radial, and the true
    Vdot >= 0 at a cell's centre outside the ball where V is below its values on the ball. The
    check fails saying so, its two numbers printed on their safe sides and apart, and the
    counterexample it names is one."""
    system = random_cubic_system(3)
    model = refuted_model(system)
    spec = model_spec(model)
    check = grid_check(model, spec, system, GRID_SETTINGS)
    assert check.status == "fail" and check.summary.startswith("no sublevel set can be certified"), check.summary
    upper, lower = (float(word) for word in re.findall(r"V [<>]= ([0-9.e+-]+)", check.summary))
    assert upper < lower
    excluded = GRID_SETTINGS.excluded_fraction * system.half_width
    cells = check_cells(spec, system, excluded, target_level=sampled_level(model, system, excluded),
                        max_cells=GRID_SETTINGS.grid_cells(2), ball_floor=ball_value_lower(spec, excluded))
    a, b = refutation(cells.state, cells.v_lo, cells.v_hi, ball_value_lower(spec, excluded))
    assert a <= upper and lower <= b
    failing = np.flatnonzero((cells.state == FAIL) & (cells.v_hi == a))[0]
    centre = 0.5 * (cells.lo[failing] + cells.hi[failing])
    assert np.linalg.norm(centre) > excluded and true_vdot(model, system, centre)[0] >= 0
    with torch.no_grad():
        assert model.V(torch.as_tensor(centre[None])).item() <= a


# --- 3. a linear system: the inscribed disc -------------------------------------------------------
@pytest.mark.parametrize("w", [0.0, 2.0], ids=["decay", "spiral"])
def test_linear_system_certifies_the_inscribed_disc(w):
    """xdot = [[-1, w], [-w, -1]] x, V = 0.5 ||x||^2 on [-1, 1]^2: Vdot = -||x||^2 < 0 off the
    origin, so the region is limited by X alone: c -> eps_pd * 1^2 (the disc touching the sides),
    whose area is pi c / eps_pd, a fraction pi c / (4 eps_pd) -> pi / 4 of X."""
    system = linear_system(1.0, w)
    model = zero_model(system)
    c = EPS_PD * 1.0**2
    cells, region = cells_and_region(model, system, 0.02, target=c, initial=8)
    assert 0.95 * c <= region.level <= c
    assert region.limiting == "boundary of X"
    assert not (cells.state == FAIL).any() and not (cells.state == UNKNOWN).any()
    exact_fraction = math.pi * region.level / EPS_PD / 4
    assert exact_fraction == pytest.approx(math.pi / 4, rel=0.05)
    assert region.area_lower / 4 <= exact_fraction  # a lower bound of the area of {V <= c}
    assert region.area_lower / 4 >= 0.75 * exact_fraction
    _, inside = region_mask(model, system, region.level, 401)
    assert inside.mean() == pytest.approx(exact_fraction, abs=0.01)
    # an upper bound of V on the whole ball (max eps_pd r^2), from the cells that meet it
    assert EPS_PD * 0.02**2 <= region.inner_level <= 4 * EPS_PD * 0.02**2


# --- 4. certified starts converge in simulation ---------------------------------------------------
CASES = [("saddle", None), ("cubic", 4), ("cubic", 5)]


@pytest.mark.parametrize("kind,seed", CASES, ids=[f"{k}{'' if s is None else s}" for k, s in CASES])
def test_certified_region_contains_no_diverging_start(kind, seed):
    """States of the certified component of {V <= c}, simulated on the true closed loop, never
    leave {V <= c} and all reach the excluded ball (seeds 4 and 5: c is limited by failing cells)."""
    if kind == "saddle":
        system = saddle_system()
        model = stabilising_model(system)
    else:
        system = random_cubic_system(seed)
        model = random_model(system, seed)
    radius = 0.02 * system.half_width
    target = sampled_level(model, system, radius, k=101)
    cells, region = cells_and_region(model, system, radius, target=target, initial=16, max_cells=3000)
    assert region.level > region.inner_level, "this case is chosen to certify a region"
    points, inside = region_mask(model, system, region.level, 41)
    starts = points[inside]
    starts = starts[:: max(1, len(starts) // 100)]
    assert len(starts) >= 20
    result = rollout(true_closed_loop(system, model), starts, 15.0, dt=0.05, bound=system.escape_box())
    assert not result.escaped.any()
    with torch.no_grad():
        v = model.V(torch.tensor(result.x.reshape(-1, system.state_dim))).numpy().reshape(result.x.shape[:2])
    assert v.max() <= region.level * (1 + 1e-9), "a certified trajectory left {V <= c}"
    reached = (np.linalg.norm(result.x, axis=-1) <= radius).any(0)
    assert reached.all(), f"{int((~reached).sum())} certified starts never reached the excluded ball"


# --- 5. cells at the origin -----------------------------------------------------------------------
@pytest.mark.parametrize("initial", [8, 9], ids=["corner-at-origin", "centre-at-origin"])
@pytest.mark.parametrize("radius", [0.02, 1e-9, 0.0])
def test_cells_at_the_origin_give_no_nan(initial, radius):
    system = linear_system(1.0)
    model = zero_model(system)
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)
        cells, region = cells_and_region(model, system, radius, target=EPS_PD, initial=initial,
                                         max_cells=1200 if radius else 600)
    for name in ("lo", "hi", "v_lo", "v_hi", "vdot_hi"):
        assert np.isfinite(getattr(cells, name)).all(), name
    assert np.isfinite([region.level, region.inner_level, region.area_lower]).all()
    assert set(np.unique(cells.state)) <= {DECREASE, FAIL, UNKNOWN, EXCLUDED}
    far = far_corner_norm(cells)
    excluded = cells.state == EXCLUDED
    assert (far[excluded] <= radius).all()  # only cells inside the ball are excluded ...
    assert excluded[far < radius * (1 - 1e-9)].all()  # ... and every such cell is
    at_origin = np.all((cells.lo <= 0) & (cells.hi >= 0), axis=1)
    assert at_origin.any()
    # the origin's cells are never proven decreasing (Vdot(0) = 0) and never a counterexample there
    assert not (cells.state[at_origin] == DECREASE).any()
    if radius == 0.02:
        assert excluded[at_origin].all() and region.level > region.inner_level
    else:  # no ball to exclude: nothing can be certified, and nothing is claimed
        assert region.level <= region.inner_level


def test_random_model_cells_at_the_origin_give_no_nan(make_model):
    system_model = make_model("vanderpol", 3)
    system = system_model.system
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)
        cells, region = cells_and_region(system_model, system, 1e-9, target=1.0, initial=8, max_cells=800)
    for name in ("lo", "hi", "v_lo", "v_hi", "vdot_hi"):
        assert np.isfinite(getattr(cells, name)).all(), name
    assert not np.isnan([region.level, region.inner_level, region.area_lower]).any()


# --- per-cell soundness ---------------------------------------------------------------------------
def assert_cell_bounds_hold(model, system, cells, seed):
    """v_lo <= V <= v_hi and Vdot <= vdot_hi at random points, a corner and the centre of every
    cell; DECREASE cells sample Vdot < 0; FAIL centres Vdot >= 0."""
    rng = np.random.default_rng(seed)
    k, n = len(cells.lo), system.state_dim
    t = rng.uniform(0, 1, (k, 4, n))
    t[:, 0] = rng.integers(0, 2, (k, n))  # a corner
    t[:, 1] = 0.5  # the centre
    points = (cells.lo[:, None] + t * (cells.hi - cells.lo)[:, None]).reshape(-1, n)
    v, vdot = true_decrease_samples(model, system, points)
    v, vdot = v.reshape(k, 4), vdot.reshape(k, 4)
    tol = lambda b: 1e-9 * np.abs(b)[:, None] + 1e-12
    assert (v >= cells.v_lo[:, None] - tol(cells.v_lo)).all()
    assert (v <= cells.v_hi[:, None] + tol(cells.v_hi)).all()
    checked = cells.state != EXCLUDED
    assert (vdot[checked] <= (cells.vdot_hi[:, None] + tol(cells.vdot_hi))[checked]).all()
    assert (vdot[cells.state == DECREASE] < 0).all()
    assert (vdot[cells.state == FAIL, 1] >= -1e-12).all()


@pytest.mark.parametrize("name,seed", [("vanderpol", 0), ("pendulum", 1), ("bicycle", 2)])
def test_cell_bounds_hold_at_random_points(make_model, name, seed):
    """The bounds of every cell of the final partition of a random untrained model hold at
    random points of it (:func:`assert_cell_bounds_hold`)."""
    model = make_model(name, seed)
    system = model.system
    radius = 0.02 * system.half_width
    cells, _ = cells_and_region(model, system, radius, target=1e9, initial=8, max_cells=600)
    assert_cell_bounds_hold(model, system, cells, seed)


# --- the area pass ----------------------------------------------------------------------------
def test_the_area_pass_raises_the_certified_area_toward_the_exact_disc_and_keeps_the_level():
    """With V = eps_pd ||x||^2 the certified set {V <= c} is the disc of radius sqrt(c / eps_pd)
    (inside X): its area is known, so the lower bound must stay below it while the pass, splitting
    the cells across the level, closes most of the gap; the level and V's bound on the ball stay."""
    system = linear_system(a=1.0)
    model = zero_model(system)
    spec, radius = model_spec(model), 0.05
    cells = check_cells(spec, system, radius, target_level=EPS_PD, initial=8, max_cells=3000)
    before = certified_region(cells, radius)
    refined = refine_area(spec, system, cells, radius, max_cells=20_000)
    after = certified_region(refined, radius)
    exact = np.pi * after.level / EPS_PD
    assert after.level == before.level and after.inner_level <= before.inner_level
    assert before.area_lower < after.area_lower <= exact
    assert exact - after.area_lower < 0.3 * (exact - before.area_lower)  # measured: 2.61 -> 3.00 of 3.12
    assert cells.cells_evaluated < refined.cells_evaluated <= 2 * cells.cells_evaluated
    assert_cell_bounds_hold(model, system, refined, seed=3)


def test_the_area_pass_keeps_every_cells_bounds_sound_on_a_network_v(make_model):
    """A random model whose V is a network: after the pass every cell's bounds of V and of Vdot
    still hold at random points (a child keeps the tighter of its own and its parent's bounds,
    both sound on it), and nothing is changed where no level is certified."""
    system = random_cubic_system(4)
    model = random_model(system, 4)
    spec, radius = model_spec(model), 0.1
    cells = check_cells(spec, system, radius, target_level=1e9, initial=8, max_cells=3000)
    before = certified_region(cells, radius)
    assert before.level > before.inner_level
    refined = refine_area(spec, system, cells, radius, max_cells=20_000)
    after = certified_region(refined, radius)
    assert after.level == before.level and after.area_lower > before.area_lower
    assert_cell_bounds_hold(model, system, refined, seed=4)
    uncertified = check_cells(spec, system, 0.5, target_level=1e9, initial=4, max_cells=16)
    assert refine_area(spec, system, uncertified, 0.5, max_cells=20_000) is uncertified


def test_the_area_pass_children_keep_their_parents_proof_where_their_own_enclosure_is_looser():
    """An enclosure sound but far looser on the children (V widened by 1, Vdot's bound raised by
    10: no child proves its own decrease): every child keeps its parent's decrease and bounds of
    V, so the partition stays sound, the level stays, and no area is gained from bounds that
    did not tighten."""
    system = linear_system(a=1.0)
    model = zero_model(system)
    spec, radius = model_spec(model), 0.05
    cells = check_cells(spec, system, radius, target_level=EPS_PD, initial=8, max_cells=3000)

    def looser(lo, hi):
        v, vdot, _, axes = decrease_enclosure(spec, system, lo, hi)
        return Interval(v.lo - 1.0, v.hi + 1.0), Interval(vdot.lo, vdot.hi + 10.0), None, axes

    refined = refine_area(spec, system, cells, radius, max_cells=20_000, enclosure=looser)
    old = {(tuple(a), tuple(b)) for a, b in zip(cells.lo, cells.hi)}
    child = np.array([(tuple(a), tuple(b)) not in old for a, b in zip(refined.lo, refined.hi)])
    assert child.sum() > 0
    assert (refined.state[child] == DECREASE).all() and (refined.vdot_hi[child] < 0).all()
    assert (refined.v_hi[child] - refined.v_lo[child] < 1.0).all()  # the parents' V bounds, not the widened ones
    before, after = certified_region(cells, radius), certified_region(refined, radius)
    assert after.level == before.level and after.area_lower == before.area_lower
    assert_cell_bounds_hold(model, system, refined, seed=5)


def test_a_time_budget_spent_during_the_area_pass_keeps_the_refinements_partition_out_of_time(monkeypatch):
    """The pass is dropped, not cut short, and the result says the time budget was spent: a
    partition that depended on where the clock stopped, or a pass silently dropped, would make the
    certificate depend on the machine's speed without saying so. Also when the clock passes the
    deadline during the pass's last round."""
    import verify.bounds._cells as cells_module

    system = linear_system(a=1.0)
    model = zero_model(system)
    spec, radius = model_spec(model), 0.05
    cells = check_cells(spec, system, radius, target_level=EPS_PD, initial=8, max_cells=3000)
    assert not cells.out_of_time
    complete = refine_area(spec, system, cells, radius, max_cells=20_000)
    assert complete.cells_evaluated > cells.cells_evaluated and not complete.out_of_time
    late = refine_area(spec, system, cells, radius, max_cells=20_000, deadline=time.monotonic() - 1.0)
    asked = []  # the clock in time whenever the pass asks: how often it asks
    monkeypatch.setattr(cells_module, "_past", lambda deadline: asked.append(deadline) or False)
    assert refine_area(spec, system, cells, radius, max_cells=20_000, deadline=1.0).lo.shape == complete.lo.shape
    assert len(asked) > 2  # rounds, each asked at its start, and once at the end
    answers = iter([False] * (len(asked) - 1) + [True])  # in time at every round's start, late at the end
    monkeypatch.setattr(cells_module, "_past", lambda deadline: next(answers))
    last_round_late = refine_area(spec, system, cells, radius, max_cells=20_000, deadline=1.0)
    for dropped in (late, last_round_late):
        assert dropped.out_of_time and dropped.budget_spent
        assert dropped.cells_evaluated == cells.cells_evaluated
        assert (dropped.lo == cells.lo).all() and (dropped.v_hi == cells.v_hi).all()


# --- grid_check: terms, claim, BUG branch ---------------------------------------------------------
EXPECTED_TERMS = {"level", "sampled_level", "level_over_sampled", "inner_level", "excluded_radius",
                  "certified_area_fraction", "sampled_area_fraction", "certified_area_fraction_lower", "simulated_basin_fraction",
                  "certified_over_basin", "certified_starts_leaving_region", "certified_starts_not_yet_converged"}


def test_grid_check_terms_and_claim(coarse_rollouts):
    system = linear_system(1.0)
    model = zero_model(system)
    check = grid_check(model, model_spec(model), system, GRID_SETTINGS)
    assert check.status == "pass", check.summary
    assert set(check.terms) == EXPECTED_TERMS
    assert all(term.kind in KINDS for term in check.terms.values())
    kinds = {name: term.kind for name, term in check.terms.items()}
    assert kinds["level"] == "lower_bound" and kinds["inner_level"] == "upper_bound"
    assert kinds["certified_area_fraction_lower"] == "lower_bound" and kinds["sampled_level"] == "estimate"
    level = check.terms["level"].value
    assert 0.95 * EPS_PD <= level <= check.terms["sampled_level"].value <= EPS_PD * (1 + 1e-12)
    assert check.terms["certified_area_fraction"].value == pytest.approx(math.pi * level / EPS_PD / 4, abs=0.01)
    assert check.terms["certified_area_fraction_lower"].value <= math.pi * level / EPS_PD / 4
    sampled_share = check.terms["sampled_area_fraction"]
    assert sampled_share.kind == "estimate"
    assert sampled_share.value == pytest.approx(math.pi * check.terms["sampled_level"].value / EPS_PD / 4, abs=0.01)
    assert sampled_share.value >= check.terms["certified_area_fraction"].value  # a larger level's component
    assert check.terms["simulated_basin_fraction"].value == 1.0
    assert check.terms["certified_starts_leaving_region"].value == 0
    assert check.terms["excluded_radius"].value == pytest.approx(GRID_SETTINGS.excluded_fraction * system.half_width)
    claim = check.details["claim"]
    assert claim == check.summary and "stays in it and reaches the ball" in claim and f"{level:.4g}" in claim
    counts = check.details["cells"]
    assert counts["fail"] == 0 and counts["unknown"] == 0 and counts["decrease"] > 0
    json.dumps(check.to_json())  # serialisable as it goes into certificate.json


def test_grid_check_reports_a_bug_when_a_certified_start_diverges(monkeypatch):
    """If simulation shows a certified start leaving the certified region, the certificate
    contradicts itself: status fail, a "BUG" summary, no claim."""
    def nothing_converges(model64, system, radius, k=61, t_final=20.0, return_peak_v=False, seed=0):
        points = estimate_points(system, k, seed).points
        return points, np.zeros(len(points), bool), np.full(len(points), np.inf)

    monkeypatch.setattr(grid_check_module, "simulated_basin", nothing_converges)
    system = linear_system(1.0)
    model = zero_model(system)
    check = grid_check(model, model_spec(model), system, GRID_SETTINGS)
    assert check.status == "fail"
    assert check.summary.startswith("BUG")
    assert check.details["claim"] is None
    _, inside = region_mask(model, system, check.terms["level"].value, 61)
    assert check.terms["certified_starts_leaving_region"].value == inside.sum() > 0
    assert check.terms["simulated_basin_fraction"].value == 0.0


def test_grid_check_without_component_form_is_inconclusive():
    import coils

    system = coils.System(name="blackbox", formula="xdot = -x", x_lb=(-1, -1), x_ub=(1, 1), u_lim=(1.0,),
                          torch_f=lambda x, u: -x)
    model = zero_model(system)
    check = grid_check(model, model_spec(model), system, GRID_SETTINGS)
    assert check.status == "inconclusive"
    assert check.terms["level"].value is None and check.terms["level"].kind == "estimate"
    assert check.terms["sampled_level"].value == pytest.approx(EPS_PD)


# --- regressions of bugs found here -------------------------------------------------------------------------------------
def test_vdot_positive_inside_the_excluded_ball_is_no_counterexample():
    """xdot = -x (1 - 4 sech^2(||x||^2 / 0.015^2)): Vdot > 0 exactly on 0 < ||x|| < 0.0172, inside
    the excluded ball of radius 0.02, and Vdot < 0 on the rest of X: the claim "Vdot < 0 on
    {V <= c} outside the ball" holds for every c < 0.5. Before the fix (verify/bounds/_cells.py, evaluate in
    check_cells), the cell [0, 0.0156]^2 (centre at ||.|| = 0.011, inside the ball) was FAIL, FAIL
    cells are not refined, and the level was -1.5e-323 ('failing cell')."""
    system = core_system(0.015, 4.0)
    model = zero_model(system)
    assert 0.017 < core_positive_radius(system) < 0.02
    assert true_vdot(model, system, [[0.011, 0.0]])[0] > 0 > true_vdot(model, system, [[0.0175, 0.0]])[0]
    cells, region = cells_and_region(model, system, 0.02, target=EPS_PD, initial=8, max_cells=3000)
    failing = cells.state == FAIL
    centres = 0.5 * (cells.lo[failing] + cells.hi[failing])
    assert not (np.linalg.norm(centres, axis=1) < 0.02).any(), \
        f"FAIL cells centred inside the excluded ball: {np.c_[cells.lo[failing], cells.hi[failing]][:4]}"
    assert region.level > region.inner_level


def test_slow_but_certified_convergence_is_not_reported_as_a_bug(coarse_rollouts):
    """xdot = -0.1 x, V = 0.5 ||x||^2: Vdot = -0.1 ||x||^2 < 0 and every start converges
    (||x(t)|| = e^{-0.1 t} ||x0||), but after 20 s only starts with ||x0|| <= 0.1 e^2 = 0.74 are within
    the basin radius 0.1. Before the fix (verify/checks/_grid.py), the check reported status fail, 'BUG:
    1252 initial states inside the certified region did not converge in simulation; the certificate
    contradicts the simulation and must not be trusted'. The slow starts are still counted, apart."""
    system = linear_system(0.1)
    model = zero_model(system)
    check = grid_check(model, model_spec(model), system, GRID_SETTINGS)
    assert check.terms["level"].value is not None and check.terms["level"].value > 0.45
    assert not check.summary.startswith("BUG"), check.summary
    assert check.status == "pass"
    assert check.terms["certified_starts_leaving_region"].value == 0
    assert check.terms["certified_starts_not_yet_converged"].value > 0  # reported, not hidden


def test_a_spent_time_budget_is_inconclusive_and_skips_the_simulation():
    """Past its deadline the grid check reports the region proven so far as inconclusive and does
    not spend another 10 s simulating the basin (those terms say so instead of giving a number)."""
    system = saddle_system()
    model = stabilising_model(system)
    check = grid_check(model, model_spec(model), system, GRID_SETTINGS, deadline=time.monotonic() - 1.0)
    assert check.status == "inconclusive" and check.details["time_budget_spent"]
    assert "time budget spent" in check.summary
    for name in ("simulated_basin_fraction", "certified_over_basin", "certified_starts_leaving_region"):
        term = check.terms[name]
        assert term.value is None and "not simulated" in term.method, name


def test_a_time_budget_spent_in_the_area_pass_is_inconclusive_with_the_region_proven(monkeypatch):
    """The check certified a level, then its area pass ran out of time: not a pass (a spent
    budget never is), the region the refinement proved as what is proven so far, no simulation."""
    system = saddle_system()
    model = stabilising_model(system)
    real = grid_check_module.refine_area
    monkeypatch.setattr(grid_check_module, "refine_area",
                        lambda *args, **kwargs: real(*args, **{**kwargs, "deadline": time.monotonic() - 1.0}))
    check = grid_check(model, model_spec(model), system, GRID_SETTINGS)
    assert check.status == "inconclusive" and check.details["time_budget_spent"]
    assert "time budget spent before the check completed; proven so far: every true trajectory" in check.summary
    assert check.terms["level"].value > check.terms["inner_level"].value
    assert check.terms["simulated_basin_fraction"].value is None


@pytest.mark.slow
def test_a_spent_cell_budget_is_never_a_pass():
    """The closed-form saddle certifies with the default budget; with a budget smaller than the
    partition needs, the region proven so far is reported (a lower bound), but the check is
    inconclusive, and says why."""
    system = saddle_system()
    model = stabilising_model(system)
    full = grid_check(model, model_spec(model), system, GRID_SETTINGS)
    assert full.status == "pass" and not full.details["cell_budget_spent"]
    assert full.details["cells_evaluated"] > 1500  # so a budget of 1500 cells stops it early
    short = grid_check(model, model_spec(model), system, replace(GRID_SETTINGS, grid_max_cells=1500))
    assert short.status == "inconclusive" and short.details["cell_budget_spent"]
    assert "cell budget" in short.summary and short.details["claim"] is None
    level = short.terms["level"]
    assert level.kind == "lower_bound" and level.value <= full.terms["level"].value


@pytest.mark.parametrize("x_lb, x_ub", [((0.5, 0.5), (1.5, 1.5)),      # the origin outside X
                                        ((0.0, -1.0), (1.0, 1.0)),     # the origin on the boundary of X
                                        ((-1.0, -0.04), (1.0, 0.04))])  # X thinner than the excluded ball
def test_no_region_is_certified_unless_the_excluded_ball_is_strictly_inside_x(x_lb, x_ub):
    """x1' = x1 + 0.01 u, x2' = x2 with an untrained model: every cell is a counterexample or the
    argument does not apply, and neither region check may pass (a false pass before the fix)."""
    system = coils.System(name="shifted", formula="x1' = x1 + 0.01 u; x2' = x2", x_lb=x_lb, x_ub=x_ub,
                          u_lim=(1.0,), rhs=lambda x, u, m, p: [x[0] + 0.01 * u[0], x[1]], params={})
    torch.manual_seed(0)
    model = coils.CoILSModel(system, coils.ModelConfig(hidden_f=(8,), hidden_u=(8,), hidden_v=(8,))).double()
    settings = VerifySettings(excluded_fraction=0.1, grid_max_cells=2000, local_max_cells=500)
    check = grid_check(model, model_spec(model), system, settings)
    assert check.status == "fail" and "level" not in check.terms or check.terms["level"].value is None
    data = coils.sample_dataset(system, 500, 0)
    local = local_data_check(model, model_spec(model), system, data, settings)
    assert local.status != "pass"


def test_region_counts_the_origins_component_and_bounds_v_on_the_whole_ball():
    """8 x 8 cells of width 0.5 on [-2, 2]^2, all proven decreasing: V <= 0.1 on the 2 x 2 centre,
    V up to 3 on the ring around it, V <= 1 on the next ring (a second component of {V <= c}),
    V >= 2 on the boundary. The area lower bound counts the centre only (the origin's component),
    and inner_level bounds V on every cell that meets the ball, also those not inside it."""
    from verify.bounds._cells import GridCells

    edges = np.linspace(-2.0, 2.0, 9)
    i, j = np.meshgrid(np.arange(8), np.arange(8), indexing="ij")
    i, j = i.ravel(), j.ravel()
    lo = np.stack([edges[i], edges[j]], 1)
    hi = np.stack([edges[i + 1], edges[j + 1]], 1)
    ring = np.maximum(np.abs(i - 3.5), np.abs(j - 3.5)) + 0.5  # 1 centre, 2, 3, 4 boundary
    v_lo = np.select([ring == 1, ring == 2, ring == 3], [0.0, 0.5, 0.5], 2.0)
    v_hi = np.select([ring == 1, ring == 2, ring == 3], [0.1, 3.0, 1.0], 3.0)
    cells = GridCells(lo=lo, hi=hi, v_lo=v_lo, v_hi=v_hi, vdot_hi=np.full(64, -1.0),
                      state=np.full(64, DECREASE), on_boundary=ring == 4, out_of_time=False, cells_evaluated=64)
    region = certified_region(cells, 0.3)
    assert region.level == canonical(np.nextafter(2.0, 0.0), "lower_bound") and region.level < 2.0  # rounded down
    assert region.area_lower == pytest.approx(4 * 0.25)  # the centre alone, not the outer ring's 20 cells
    assert region.inner_level >= 0.1  # the centre cells meet the ball ||x|| <= 0.3 though none lies inside it
    assert certified_region(cells, 2.5).level == -np.inf  # a ball wider than X: nothing is certified


def test_the_certified_area_is_a_lower_bound_of_the_exact_area_of_its_cells():
    """X = [-1, 1]^2 in 30 x 30 cells, V = 1 on the boundary cells and at most 0.5 inside: the
    certified cells are the 28 x 28 inner ones, whose float areas sum to above their exact area
    (3.4844444444444456 > 3.48444...); the recorded area, and its share of X, are at most the
    exact values (computed in rationals) and within 1e-12 of them."""
    from fractions import Fraction

    from verify.arithmetic._partition import grid_boxes, share_lower
    from verify.bounds._cells import GridCells

    lo, hi = grid_boxes(np.array([-1.0, -1.0]), np.array([1.0, 1.0]), 30)
    boundary = np.any((lo <= -1.0) | (hi >= 1.0), axis=1)
    cells = GridCells(lo=lo, hi=hi, v_lo=np.where(boundary, 1.0, 0.0), v_hi=np.where(boundary, 1.0, 0.5),
                      vdot_hi=np.full(len(lo), -1.0), state=np.full(len(lo), DECREASE), on_boundary=boundary,
                      out_of_time=False, cells_evaluated=len(lo))
    region = certified_region(cells, 0.05)
    exact = sum((Fraction(b[0]) - Fraction(a[0])) * (Fraction(b[1]) - Fraction(a[1]))
                for a, b in zip(lo[~boundary], hi[~boundary]))
    assert exact * (1 - Fraction(1, 10**12)) <= Fraction(region.area_lower) <= exact
    share = share_lower(region.area_lower, [-1.0, -1.0], [1.0, 1.0])
    assert exact / 4 * (1 - Fraction(1, 10**12)) <= Fraction(share) <= exact / 4
