"""verify/checks/_local_data.py: decrease of V on the true closed loop proven from data (beyond the paper).

The closed-form case (conftest): V = 0.5 ||x||^2, f* = -x = the true f outside ||x||^2 < eps_proj,
so Vdot = -||x||^2. Exact data on a dense grid must prove decrease on most of X and a sublevel
set no larger than the largest one inside X (c = 0.5); data that contradict the model (xdot = +x)
must prove nothing. On a random model the bound of each cell must lie above the true Vdot
sampled in it.
"""
from __future__ import annotations

import numpy as np
import torch

import coils
from coils.data import Dataset
from verify.bounds._data_terms import sample_error_bounds
from verify.arithmetic._extract import model_spec
from verify.bounds._lipschitz import true_lipschitz_on_boxes, true_system_lipschitz, xu_box
from verify.checks._local_data import SampleErrorBounds, local_data_check, local_enclosure
from verify._settings import VerifySettings

#: a wide excluded ball (0.2): there -||x||^2 beats the data's spacing with a 3000-cell budget
LOCAL = VerifySettings(local_initial=16, local_max_cells=3000, max_boxes=800, excluded_fraction=0.2)


def test_error_bounds_are_computed_on_first_use_and_equal_the_full_computation(make_model):
    model = make_model("vanderpol", 2)
    spec = model_spec(model)
    data = coils.sample_dataset(model.system, 3000, 1)
    points = np.hstack([data.x, data.u])
    lazy = SampleErrorBounds(spec, points, data.xdot)
    index = np.random.default_rng(0).integers(0, len(points), (40, 4))
    values = lazy[index]
    assert lazy.computed == len(np.unique(index))
    full = sample_error_bounds(spec, data.x, data.u, data.xdot)
    np.testing.assert_allclose(values, full[index], rtol=1e-12)
    np.testing.assert_array_equal(lazy[index[:5]], values[:5])  # cached, not recomputed
    assert lazy.computed == len(np.unique(index))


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
    """xdot = +x next to a model whose f* = -x: every sample's error is 2 ||x||, far above the decrease."""
    system, model, spec = decay
    exact = decay_data["dense"](40)
    check = local_data_check(model, spec, system, Dataset(exact.x, exact.u, -exact.xdot), LOCAL)
    assert check.terms["decrease_area_fraction"].value == 0.0
    assert check.terms["level"].value is None and check.status != "pass"


def test_cell_bounds_lie_above_the_true_decrease(make_model):
    """On a random model with data from the true Van der Pol system, each cell's bound is at least
    the true Vdot = gradV^T f(x, u*(x)) at 50 points in it."""
    model = make_model("vanderpol", 4)
    spec = model_spec(model)
    system = model.system
    data = coils.sample_dataset(system, 4000, 2)
    points = np.hstack([data.x, data.u])
    enclose = local_enclosure(spec, points, SampleErrorBounds(spec, points, data.xdot), 10.0, 4)
    rng = np.random.default_rng(1)
    centres = rng.uniform(system.x_lb, system.x_ub, (30, 2))
    lo, hi = centres - 0.02, centres + 0.02
    _, bound, _ = enclose(lo, hi)
    x = lo[:, None, :] + (hi - lo)[:, None, :] * rng.uniform(size=(30, 50, 2))
    xt = torch.tensor(x.reshape(-1, 2))
    with torch.no_grad():
        u = model.u_star(xt)
        vdot = (model.grad_V(xt) * system.f(xt, u)).sum(-1).numpy().reshape(30, 50)
    assert np.all(vdot.max(1) <= bound.hi[:, 0])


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
