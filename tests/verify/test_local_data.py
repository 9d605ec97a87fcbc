"""verify/checks/_local_data.py: decrease of V on the true closed loop proven from data (beyond the paper).

The closed-form case (conftest): V = 0.5 ||x||^2, f* = -x = the true f outside ||x||^2 < eps_proj,
so Vdot = -||x||^2. Exact data on a dense grid must prove decrease on most of X and a sublevel
set no larger than the largest one inside X (c = 0.5); data that contradict the model (xdot = +x)
must prove nothing. On a random model the bound of each cell must lie above the true Vdot
sampled in it.
"""
from __future__ import annotations

import copy
import dataclasses
from dataclasses import replace

import numpy as np
import pytest
import torch

import coils
from coils.data import Dataset
from coils.errors import InputError
from verify.arithmetic._extract import model_spec
from coils.systems import xu_box
from verify.bounds._lipschitz import true_lipschitz_on_boxes, true_system_lipschitz
from verify.bounds._cells import EXCLUDED, check_cells
from verify.bounds._data_decrease import DataDecreaseBound
from verify.checks._local_data import local_data_check
from verify._settings import VerifySettings
from conftest import decay_rhs, grid_data

#: a wide excluded ball (0.2): there -||x||^2 beats the data's spacing with a 3000-cell budget
LOCAL = VerifySettings(local_initial=16, local_max_cells=3000, max_boxes=800, excluded_fraction=0.2)


def repelling_core_rhs(x, u, m, p):
    """xdot = -x (||x||^2 - 0.09) + 0 u: decay outside ||x|| = 0.3, a repelling core inside it."""
    shrink = x[0] * x[0] + x[1] * x[1] - 0.09
    return [-x[0] * shrink + 0 * u[0], -x[1] * shrink]


def test_the_model_does_not_enter_the_bound(decay, decay_data):
    """Another nominal model f_hat (same V, same u*) gives the same bound on every cell: the data
    and L_f alone decide."""
    system, model, spec = decay
    data = decay_data["dense"](40)
    points = np.hstack([data.x, data.u])
    other = copy.deepcopy(model)
    with torch.no_grad():
        for parameter in other.g_f.parameters():
            parameter.fill_(0.1)
        x, u = torch.tensor([[0.5, -0.2]], dtype=torch.float64), torch.zeros(1, 1, dtype=torch.float64)
        assert not torch.allclose(other.f_hat(x, u), model.f_hat(x, u))
    lo = np.random.default_rng(0).uniform(-1, 0.8, (50, 2))
    hi = lo + 0.1
    bounds = [DataDecreaseBound(model_spec(m), system, points, data.xdot, 1.0, 4)(lo, hi) for m in (model, other)]
    for first, second in zip(bounds[0], bounds[1]):
        np.testing.assert_array_equal(first.hi, second.hi)


def test_the_check_chooses_the_smallest_radius_that_certifies(decay):
    """True f decays outside ||x|| = 0.3 and repels inside, so no ball of radius below 0.3 can be
    excluded; the check tries 0.1, 0.2, 0.4, 0.6 and keeps the smallest one that certifies, a
    radius the shorter list ending at 0.2 cannot certify."""
    _, model, spec = decay
    system = coils.System(name="core", formula="xdot = -x (|x|^2 - 0.09)", x_lb=(-1, -1), x_ub=(1, 1),
                          u_lim=(1.0,), rhs=repelling_core_rhs)
    data = grid_data(system, 60)
    settings = replace(LOCAL, excluded_fraction=0.1, local_radius_factors=(1.0, 2.0, 4.0, 6.0), local_max_cells=6000)
    check = local_data_check(model, spec, system, data, settings)
    radius = check.terms["excluded_radius"].value
    assert check.status == "pass" and radius in (0.4, 0.6) and "smallest" in check.terms["excluded_radius"].method
    smaller = [f for f in settings.local_radius_factors if f * 0.1 < radius]
    shorter = local_data_check(model, spec, system, data, replace(settings, local_radius_factors=tuple(smaller)))
    assert shorter.status == "inconclusive" and shorter.terms["level"].value is None
    assert shorter.details["cells_evaluated"] < settings.local_max_cells  # both radii tried, not cut short
    assert shorter.terms["excluded_radius"].value == max(smaller) * 0.1


def ring_rhs(x, u, m, p):
    """xdot = -x (||x||^2 - 0.04) + 0 u: every trajectory from 0 < ||x|| < 1 ends on the ring ||x|| = 0.2."""
    shrink = x[0] * x[0] + x[1] * x[1] - 0.04
    return [-x[0] * shrink + 0 * u[0], -x[1] * shrink]


def test_the_order_of_the_radius_factors_does_not_matter(decay):
    """Trajectories from inside the ring ||x|| = 0.2 never reach ||x|| <= 0.1, and X is thin
    enough (|x_2| <= 0.42) that the ball of radius 0.4 certifies nothing either. Trying 0.4 first
    must not leave the cells excluded by its ball unchecked when 0.1 is tried next (a false pass);
    either order is the documented one, smallest first."""
    _, model, spec = decay
    system = coils.System(name="ring", formula="xdot = -x (|x|^2 - 0.04)", x_lb=(-1, -0.42), x_ub=(1, 0.42),
                          u_lim=(1.0,), rhs=ring_rhs)
    data = grid_data(system, 60)
    settings = replace(LOCAL, excluded_fraction=0.1, local_max_cells=8000)
    larger_first, smaller_first = (local_data_check(model, spec, system, data, replace(settings, local_radius_factors=f))
                                   for f in ((4.0, 1.0), (1.0, 4.0)))
    assert larger_first.status != "pass" and larger_first.terms["level"].value is None, larger_first.summary
    assert larger_first.terms["excluded_radius"].value == smaller_first.terms["excluded_radius"].value
    assert larger_first.terms["excluded_radius"].method == smaller_first.terms["excluded_radius"].method


def test_radius_factors_whose_smallest_ball_leaves_x_make_the_check_not_applicable(decay):
    """Factors all above 1 whose smallest ball is not strictly inside X: the check fails as not
    applicable, saying so in one line (it used to stop with an exception); none is refused."""
    _, model, spec = decay
    system = coils.System(name="thin", formula="xdot = -x", x_lb=(-1, -0.12), x_ub=(1, 0.12), u_lim=(1.0,),
                          rhs=decay_rhs)
    check = local_data_check(model, spec, system, grid_data(system, 20),
                             replace(LOCAL, excluded_fraction=0.1, local_radius_factors=(2.0, 4.0)))
    assert check.status == "fail" and check.summary.startswith("not applicable: the excluded ball ||x|| <= 0.2 ")
    assert check.terms["excluded_radius"].method == "2 x 0.1 x half-width of X"
    with pytest.raises(ValueError, match="positive"):
        replace(LOCAL, local_radius_factors=())


def test_a_partition_is_continued_only_for_a_ball_no_smaller(decay):
    """A partition made for the ball of radius 0.4 has cells excluded, never classified, outside
    the ball of radius 0.1: continuing it there is refused; continuing it for a larger ball is not."""
    system, _, spec = decay
    cells = check_cells(spec, system, 0.4, target_level=np.inf, initial=8, max_cells=64)
    assert np.any(cells.state == EXCLUDED)
    with pytest.raises(ValueError, match="larger ball"):
        check_cells(spec, system, 0.1, target_level=np.inf, initial=8, max_cells=64, start=cells)
    check_cells(spec, system, 0.6, target_level=np.inf, initial=8, max_cells=64, start=cells)


def test_cells_far_from_the_data_need_data_and_the_check_says_where(decay, decay_data):
    """f known only through samples where x_1 > 0 and a stated L_f = 1: on the far side the
    nearest sample points the other way, so cells there cannot be proven even at their centre;
    they are counted, and listed lowest V first with u*(x), where to sample."""
    _, model, spec = decay
    system = _data_only_decay(lipschitz_bound=1.0)
    exact = decay_data["dense"](40)
    right = exact.x[:, 0] > 0
    check = local_data_check(model, spec, system, Dataset(exact.x[right], exact.u[right], exact.xdot[right]), LOCAL)
    details = check.details
    assert check.status == "inconclusive" and details["cells"]["need_data"] > 0
    wanted = np.asarray(details["data_wanted_at"])
    cells = np.asarray(details["unknown_cells"])
    assert len(wanted) == len(cells) and wanted.shape[1] == 3
    np.testing.assert_allclose(wanted[:, :2], 0.5 * (cells[:, :2] + cells[:, 2:]))
    np.testing.assert_array_equal(wanted[:, 2], 0.0)  # u*(x) of the closed form
    nearest = np.sqrt((np.clip(0, cells[:, :2], cells[:, 2:]) ** 2).sum(1))  # V's lower bound: 0.5 nearest^2
    assert np.all(np.diff(nearest) >= -1e-12)

def test_exact_data_prove_decrease_on_the_closed_form(decay, decay_data):
    system, model, spec = decay
    check = local_data_check(model, spec, system, decay_data["dense"](100), LOCAL)
    terms = check.terms
    assert terms["decrease_area_fraction"].value >= 0.9, check.summary
    level = terms["level"].value
    # {0.5 ||x||^2 <= c} lies inside X for c < 0.5; cells at the edge of X (16 per side) cost 0.117
    assert level is not None and 0.5 * (1 - 2 / 16) ** 2 * (1 - 1e-9) <= level < 0.5, check.summary
    assert terms["certified_area_fraction_lower"].value <= np.pi * 2 * level / 4  # area of the disc / area of X


def test_a_spent_cell_budget_is_never_a_pass(decay, decay_data):
    """Without data in the corner x > 0.7 of X its cells stay open and use up the cell budget: the
    sublevel set proven away from the corner is reported, but the check is inconclusive."""
    system, model, spec = decay
    exact = decay_data["dense"](100)
    keep = ~np.all(exact.x > 0.7, axis=1)
    check = local_data_check(model, spec, system, Dataset(exact.x[keep], exact.u[keep], exact.xdot[keep]), LOCAL)
    assert check.terms["level"].value is not None  # a region is proven ...
    assert check.status == "inconclusive" and "proven so far" in check.summary  # ... yet no pass


def test_contradicting_data_prove_nothing(decay, decay_data):
    """xdot = +x next to a model whose f* = -x: labels that are not f's values fail at once; taken
    as exact (no f to compare), every sample's error is 2 ||x||, far above the decrease."""
    system, model, spec = decay
    exact = decay_data["dense"](40)
    check = local_data_check(model, spec, system, Dataset(exact.x, exact.u, -exact.xdot), LOCAL)
    assert check.status == "fail" and "not samples of this system" in check.summary
    assert "level" not in check.terms and "decrease_area_fraction" not in check.terms  # no cell is computed
    unchecked = replace(system, rhs=None, lipschitz_bound=1.0)  # known through its data: nothing to compare
    check = local_data_check(model, spec, unchecked, Dataset(exact.x, exact.u, -exact.xdot), LOCAL)
    assert check.terms["decrease_area_fraction"].value == 0.0
    assert check.terms["level"].value is None and check.status != "pass"


@pytest.mark.parametrize("name", ["vanderpol", "pendulum", "bicycle"])
@pytest.mark.parametrize("on_loop", [True, False])
@pytest.mark.parametrize("formula", [True, False])
def test_cell_bounds_lie_above_the_true_decrease(make_model, name, on_loop, formula):
    """On a random model with data from the true system (on its closed loop up to a 1% jitter of
    u, or with u uniform in U), with f's formula (the closed-loop Jacobian bound) or only a stated
    L_f, each cell's bound is at least the true Vdot = gradV^T f(x, u*(x)) at 50 points in it, and
    the bound at the centre (where it is given) at least the true Vdot there; on the closed loop
    some cells are proven."""
    model = make_model(name, 4)
    spec = model_spec(model)
    system = model.system
    rng = np.random.default_rng(1)
    x = rng.uniform(system.x_lb, system.x_ub, (4000, 2))
    limit = np.asarray(system.u_lim)
    with torch.no_grad():
        u = model.u_star(torch.tensor(x)).numpy() if on_loop else rng.uniform(-limit, limit, (4000, 1))
    u = np.clip(u + (0.01 * limit * rng.normal(size=u.shape) if on_loop else 0.0), -limit, limit)
    data = coils.data.label(system, x, u, "test")
    lf = true_system_lipschitz(system, VerifySettings(max_boxes=2000)).bound.value
    given = system if formula else dataclasses.replace(system, rhs=None, torch_f=system.f, lipschitz_bound=lf)
    enclose = DataDecreaseBound(spec, given, np.hstack([data.x, data.u]), data.xdot, lf, 4)
    width = 0.01 * system.half_width
    centres = rng.uniform(np.asarray(system.x_lb) + width, np.asarray(system.x_ub) - width, (40, 2))
    lo, hi = centres - width, centres + width
    _, bound, at_centre = enclose(lo, hi)
    points = np.concatenate([lo[:, None, :] + (hi - lo)[:, None, :] * rng.uniform(size=(40, 50, 2)),
                             centres[:, None, :]], axis=1)
    xt = torch.tensor(points.reshape(-1, 2))
    with torch.no_grad():
        vdot = (model.grad_V(xt) * system.f(xt, model.u_star(xt))).sum(-1).numpy().reshape(40, 51)
    assert np.all(vdot.max(1) <= bound.hi[:, 0])
    given_centre = np.isfinite(at_centre.lo[:, 0])  # -inf where a sample lies in the cell (no need for data)
    assert np.all(vdot[given_centre, -1] <= at_centre.lo[given_centre, 0])
    if on_loop and formula:
        assert (bound.hi[:, 0] < 0).any()


def test_local_lipschitz_of_f_bounds_every_jacobian_in_its_box_and_shrinks_near_the_origin():
    """The bicycle's f (tan, cos, 1 / (1 - d_e)): the per-box bound lies above the Jacobian norm at
    every sampled point of its box, below the global L_f, and about ten times below it near the
    origin (where 1 / (1 - d_e)^2 is near 1 instead of 25)."""
    system = coils.get_system("bicycle")
    n = system.state_dim
    bound = true_lipschitz_on_boxes(system)
    lo, hi = xu_box(system)
    boxes_lo = np.array([lo, [-0.05, -0.05, -0.05]])
    boxes_hi = np.array([hi, [0.05, 0.05, 0.05]])
    bounds = bound(boxes_lo, boxes_hi)
    global_lf = true_system_lipschitz(system, VerifySettings(max_boxes=800)).bound.value
    assert bounds[1] < global_lf / 5
    rng = np.random.default_rng(0)
    for b in range(2):
        z = torch.tensor(rng.uniform(boxes_lo[b], boxes_hi[b], (200, n + 1)), requires_grad=True)
        jac = torch.autograd.functional.jacobian(lambda w: system.f(w[:, :n], w[:, n:]).sum(0), z)  # (n, B, n+1)
        norms = np.linalg.norm(jac.permute(1, 0, 2).numpy(), ord=2, axis=(1, 2))
        assert norms.max() <= bounds[b]
    assert true_lipschitz_on_boxes(coils.System(name="data only", formula="unknown", u_lim=(1.0,),
                                                torch_f=lambda x, u: -x, x_lb=(-1.0,), x_ub=(1.0,))) is None


def _data_only_decay(**stated) -> coils.System:
    return coils.System(name="decay, data only", formula="unknown", x_lb=(-1, -1), x_ub=(1, 1), u_lim=(1.0,),
                        torch_f=lambda x, u: -x, **stated)


def test_a_stated_per_box_lipschitz_bound_is_used_and_named_as_an_assumption(decay, decay_data):
    """A loose global L_f = 5 proves less than the same with a stated per-box bound of 1 (the
    true one); both rest on assumptions, and the certificate says which."""
    _, model, spec = decay
    data = decay_data["dense"](40)
    settings = replace(LOCAL, local_max_cells=20_000)
    loose = local_data_check(model, spec, _data_only_decay(lipschitz_bound=5.0), data, settings)
    stated = local_data_check(model, spec, _data_only_decay(lipschitz_bound=5.0,
                                                            local_lipschitz=lambda lo, hi: np.ones(len(lo))), data, settings)
    assert stated.terms["decrease_area_fraction"].value > loose.terms["decrease_area_fraction"].value
    assert stated.status == "pass_under_assumptions" and stated.terms["L_f"].kind == "assumption"
    assert "per box" in stated.details["bound"] and "per box" not in loose.details["bound"]


def test_a_per_box_bound_that_is_not_a_bound_is_refused(decay, decay_data):
    _, model, spec = decay
    system = _data_only_decay(lipschitz_bound=5.0, local_lipschitz=lambda lo, hi: np.full(len(lo), np.nan))
    with pytest.raises(InputError, match="local_lipschitz"):
        local_data_check(model, spec, system, decay_data["dense"](20), LOCAL)


@pytest.mark.slow
def test_the_local_data_figure_shows_the_grid_checks_set_beside_the_datas(decay, decay_data):
    from verify import certify
    from verify.report._figures import FigureInputs, region_portrait

    system, model, _ = decay
    certificate = certify(model, system, decay_data["dense"](40), settings=replace(LOCAL, local_max_cells=20_000),
                          checks=["grid", "local_data"])
    inputs = FigureInputs(certificate, model, system, 41, 5, 1.0, 1, 1.0)
    legend = lambda check: [t.get_text() for t in region_portrait(inputs, check, check).legends[0].get_texts()]
    grid_level = certificate.value("grid", "level")
    assert grid_level is not None and f"set certified by grid (V <= {grid_level!r})" in legend("local_data")
    assert not any("set certified by" in text for text in legend("grid"))


def test_the_proving_sample_is_the_least_bound_and_ties_go_to_the_lower_row(decay, decay_data):
    """Per box, the chosen sample's bound is the least of the k nearest (to 10 bits); a sample
    stored twice is chosen by its first row, whichever the KD-tree returns first."""
    system, _, spec = decay
    data = decay_data["dense"](20)
    points = np.vstack([np.hstack([data.x, data.u])] * 2)                 # every sample twice
    bound = DataDecreaseBound(spec, system, points, np.vstack([data.xdot] * 2), 1.0, 6)
    lo = np.random.default_rng(1).uniform(-0.9, 0.8, (200, 2))
    hi = lo + 0.05
    chosen = bound.proving_samples(lo, hi)
    assert np.all(chosen < len(data.x))
    _, each, _, index, _ = bound._evaluate(lo, hi)
    least = each.min(1)
    own = each[np.arange(len(lo)), np.argmax(index == chosen[:, None], axis=1)]
    assert np.all(own <= least + 1e-3 * np.abs(least))
    np.testing.assert_array_equal(bound(lo, hi)[1].hi[:, 0], least)
