"""Theorem 2 (verify/bounds/_condition.py, _lipschitz.py, _gradient.py; verify/checks/_theorem2.py,
_model.py).

* Every box of every branch-and-bound partition (L_f, L_u, L_f*, M_r, the gradV floor) bounds
  the autograd value at random points of that box.
* The condition's arithmetic, its soundness flag and the radii it tries.
* A closed-form case solved by hand: xdot = -x on [-1, 1]^2 with the all-zero CoILS model
  (V = 0.5 ||x||^2, u* = 0, f_hat = 0, alpha = 2), where, outside ||x||^2 < eps_proj,
  f* = -x = f. By hand: L_f = 1, L_f* = 1 on ||x|| >= r - delta (when that exceeds
  sqrt(eps_proj)), M_r = 2 eps_pd max_X ||x|| = sqrt(2), e = 0, so the condition reads
  2 delta < alpha eps_pd r^2 / M_r = r^2 / sqrt(2).
"""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

import coils
import verify
from autograd_reference import value_and_jacobian
from verify.arithmetic._extract import model_spec
from verify.bounds._gradient import gradient_floor_partition, gradient_norm_partition
from verify.bounds._lipschitz import controller_lipschitz, projected_model_lipschitz, true_system_lipschitz
from verify.checks._model import model_check
from verify.arithmetic._partition import meets_outside_ball
from verify.certificate._result import KINDS, STATUSES, Check, Term
from verify.certificate._numbers import canonical
from verify._settings import VerifySettings
from verify.bounds._condition import candidate_radii, condition
from verify.checks._theorem2 import theorem2_check

SQRT2 = math.sqrt(2.0)


# --- helpers ----------------------------------------------------------------------------------
def points_per_box(partition, per_box, seed, mask=None):
    """Random points in the (selected) boxes, with the index of the box of each point."""
    index = np.flatnonzero(np.ones(len(partition.lo), bool) if mask is None else mask)
    rng = np.random.default_rng(seed)
    t = rng.uniform(0, 1, (len(index), per_box, partition.lo.shape[1]))
    t[:, 0] = rng.integers(0, 2, (len(index), partition.lo.shape[1]))  # a corner of each box
    lo, hi = partition.lo[index], partition.hi[index]
    pts = lo[:, None] + t * (hi - lo)[:, None]
    return pts.reshape(-1, lo.shape[1]), np.repeat(index, per_box)


def spectral(jac):
    return np.linalg.norm(jac, 2, axis=(-2, -1))


def assert_below(values, bounds, what, per_box=None, tightness=None):
    """values <= bounds; with ``tightness``, the median over boxes of (largest sampled value in the
    box) / (box bound) is at least that (so the check is not vacuous)."""
    bad = values > bounds * (1 + 1e-10) + 1e-12
    assert not bad.any(), f"{what}: {int(bad.sum())} sampled values above their box's bound, e.g. " \
                          f"{values[bad][0]!r} > {bounds[bad][0]!r}"
    if tightness is not None:
        ratio = values.reshape(-1, per_box).max(1) / bounds.reshape(-1, per_box)[:, 0]
        assert np.median(ratio) >= tightness, f"{what}: median sampled / bound {np.median(ratio):.3g}"


@pytest.fixture(scope="module", params=[("vanderpol", 0), ("pendulum", 1)], ids=["vanderpol", "pendulum"])
def random_model(request):
    torch.manual_seed(request.param[1])
    system = coils.get_system(request.param[0])
    config = coils.ModelConfig(hidden_f=(8, 8), hidden_u=(8, 8), hidden_v=(8, 8))
    model = coils.CoILSModel(system, config).double()
    return system, model, model_spec(model)


SMALL = VerifySettings(density_cells=32, max_boxes=2000, fstar_max_boxes=512, samples=500, r_candidates=4)


# --- per-box soundness of the Lipschitz and gradient partitions ------------------------------
def test_true_system_lipschitz_boxes_bound_the_jacobian(random_model):
    system, _, _ = random_model
    result = true_system_lipschitz(system, SMALL)
    assert result.bound.kind == "upper_bound"
    pts, box = points_per_box(result.partition, 3, 0)
    n = system.state_dim
    norms = spectral(value_and_jacobian(system.f, [pts[:, :n], pts[:, n:]])[1])
    assert_below(norms, result.partition.upper[box], "L_f", 3, 0.5)
    assert norms.max() <= result.bound.value
    assert result.sampled.value <= result.bound.value


def test_true_system_lipschitz_is_exact_for_a_linear_system(decay):
    system, _, _ = decay
    result = true_system_lipschitz(system, SMALL)
    assert 1.0 <= result.bound.value <= canonical(1.0 + 1e-9, "upper_bound")  # ||[-I, 0]||_2 = 1
    assert result.sampled.value == pytest.approx(1.0, abs=1e-12)
    assert result.partition.converged


def test_a_simulator_autograd_cannot_follow_is_not_sampled():
    from verify.bounds._lipschitz import sampled_jacobian_norm

    through_numpy = lambda x, u: torch.as_tensor(-x.numpy())  # .numpy() of a tensor that needs grad raises
    system = coils.System(name="numpy-bb", formula="xdot = -x", x_lb=(-1, -1), x_ub=(1, 1), u_lim=(1.0,),
                          torch_f=through_numpy, lipschitz_bound=1.0)
    sampled = sampled_jacobian_norm(system, 100, 0)
    assert sampled.value is None and "not differentiable by autograd" in sampled.method


def test_true_system_lipschitz_without_a_component_form():
    kwargs = dict(name="blackbox", formula="xdot = -x", x_lb=(-1,), x_ub=(1,), u_lim=(1.0,), torch_f=lambda x, u: -x)
    stated = true_system_lipschitz(coils.System(**kwargs, lipschitz_bound=2.5), SMALL)
    assert stated.bound.kind == "assumption" and stated.bound.value == 2.5
    assert stated.sampled.value == pytest.approx(1.0, abs=1e-12) and stated.sampled.kind == "estimate"
    unknown = true_system_lipschitz(coils.System(**kwargs), SMALL)
    assert unknown.bound.value is None and unknown.bound.kind == "estimate"
    assert unknown.sampled.value == pytest.approx(1.0, abs=1e-12)  # sampled even where nothing is stated


def test_controller_lipschitz_boxes_bound_the_jacobian(random_model):
    system, model, spec = random_model
    result = controller_lipschitz(spec, system, SMALL)
    pts, box = points_per_box(result.partition, 4, 1)
    norms = spectral(value_and_jacobian(model.u_star, [pts])[1])
    assert_below(norms, result.partition.upper[box], "L_u", 4, 0.5)
    assert result.bound.value >= norms.max()


@pytest.mark.parametrize("fraction", [0.0, 0.3])
def test_projected_lipschitz_boxes_bound_the_jacobian(random_model, fraction):
    system, model, spec = random_model
    inner = fraction * system.half_width
    result = projected_model_lipschitz(spec, system, inner, SMALL)
    n = system.state_dim
    relevant = meets_outside_ball(result.partition.lo, result.partition.hi, n, inner)
    pts, box = points_per_box(result.partition, 4, 2, relevant)
    norms = spectral(value_and_jacobian(model.f_star, [pts[:, :n], pts[:, n:]])[1])
    assert_below(norms, result.partition.upper[box], "L_f*")
    region = np.linalg.norm(pts[:, :n], axis=1) >= inner
    assert result.bound.value >= norms[region].max()
    assert result.bound.value == canonical(result.partition.upper_bound(relevant), "upper_bound")


def test_projected_lipschitz_boxes_on_a_small_box(random_model):
    """The same per-box property on a small X x U (0.15 of X per side, |u| <= 0.5), where the
    boxes are small enough for the bounds to be close to the sampled norms."""
    system, model, spec = random_model
    lo, width = np.asarray(system.x_lb), np.asarray(system.x_ub) - np.asarray(system.x_lb)
    small = coils.System(name="small", formula=system.formula, x_lb=tuple(lo + 0.6 * width),
                         x_ub=tuple(lo + 0.75 * width), u_lim=(0.5,), rhs=system.rhs, params=system.params)
    result = projected_model_lipschitz(spec, small, 0.0, SMALL)
    n = system.state_dim
    pts, box = points_per_box(result.partition, 4, 5)
    norms = spectral(value_and_jacobian(model.f_star, [pts[:, :n], pts[:, n:]])[1])
    assert_below(norms, result.partition.upper[box], "L_f* (small box)", 4, 0.2)


def test_bang_bang_controller_has_no_lipschitz_terms():
    torch.manual_seed(0)
    system = coils.get_system("vanderpol")
    model = coils.CoILSModel(system, coils.ModelConfig(variant="control_affine", hidden_f=(8, 8), hidden_v=(8, 8)))
    spec = model_spec(model.double())
    for result in (controller_lipschitz(spec, system, SMALL), projected_model_lipschitz(spec, system, 0.1, SMALL)):
        assert result.bound.value is None and result.partition is None
        assert "discontinuous" in result.bound.method


def test_gradient_norm_boxes_bound_grad_v(random_model):
    system, model, spec = random_model
    radius = 0.2 * system.half_width
    partition = gradient_norm_partition(spec, system, radius, SMALL)
    pts, box = points_per_box(partition, 4, 3)
    with torch.no_grad():
        norms = model.grad_V(torch.tensor(pts)).norm(dim=1).numpy()
    assert_below(norms, partition.upper[box], "||gradV||", 4, 0.5)
    mask = meets_outside_ball(partition.lo, partition.hi, system.state_dim, radius)
    outside = np.linalg.norm(pts, axis=1) >= radius
    assert partition.upper_bound(mask) >= norms[outside].max()  # M_r


def test_gradient_floor_boxes_bound_the_minimum(random_model):
    system, model, spec = random_model
    radius = 0.2 * system.half_width
    partition = gradient_floor_partition(spec, system, radius, SMALL)
    pts, box = points_per_box(partition, 4, 4)
    with torch.no_grad():
        norms = model.grad_V(torch.tensor(pts)).norm(dim=1).numpy()
    lower = -partition.upper[box]  # lower bounds of ||gradV|| per box
    bad = norms < lower * (1 - 1e-10) - 1e-12
    assert not bad.any(), f"||gradV|| below its box's lower bound: {norms[bad][:3]} < {lower[bad][:3]}"
    assert np.mean(lower > 0) > 0.5  # not vacuous: most boxes have a positive lower bound


# --- the condition ------------------------------------------------------------------------------
def _terms(l_f=2.0, l_fs=3.0, delta=0.1, e=0.05, m_r=4.0, kind="upper_bound"):
    return (Term(l_f, kind, "t"), Term(l_fs, "upper_bound", "t"), Term(delta, "upper_bound", "t"),
            Term(e, "exact", "t"), Term(m_r, "upper_bound", "t"))


def test_condition_arithmetic_by_hand():
    result = condition(*_terms(), alpha=1.0, eps_pd=0.5, r=1.2)
    lhs, rhs = (2 + 3) * 0.1 + 0.05, 1.0 * 0.5 * 1.44 / 4.0  # 0.55 and 0.18
    assert lhs <= result.lhs.value <= canonical(lhs * (1 + 1e-14), "upper_bound")
    assert canonical(rhs * (1 - 1e-14), "lower_bound") <= result.rhs.value <= rhs
    assert not result.holds and result.sound
    assert result.ratio == pytest.approx(result.lhs.value / result.rhs.value, rel=1e-13)
    assert (result.lhs.kind, result.rhs.kind) == ("upper_bound", "lower_bound")
    passing = condition(*_terms(delta=0.01, e=0.0), alpha=5.0, eps_pd=0.5, r=1.2)  # 0.05 < 0.9
    assert passing.holds and passing.sound


def test_condition_with_an_assumed_term_is_not_a_proof():
    """Bounds and an assumption: a proof only if the assumption holds (``assumed``), never ``sound``."""
    result = condition(*_terms(delta=0.01, e=0.0, kind="assumption"), alpha=5.0, eps_pd=0.5, r=1.2)
    assert result.holds and not result.sound and result.assumed
    assert "assumptions" in result.lhs.method
    estimated = condition(*_terms(delta=0.01, e=0.0, kind="estimate"), alpha=5.0, eps_pd=0.5, r=1.2)
    assert not estimated.sound and not estimated.assumed
    assert estimated.lhs.kind == "estimate" and estimated.rhs.kind == "lower_bound"  # M_r is still a bound


def test_the_right_side_is_a_lower_bound_exactly_when_m_r_is_an_upper_bound():
    """alpha eps_pd r^2 / M_r rests on M_r alone: a lower bound where M_r is an upper bound (or
    exact), whatever the left side's terms are; an estimate where M_r is one."""
    for kind in ("upper_bound", "exact"):
        *left, m_r = _terms(kind="estimate")
        assert condition(*left, Term(m_r.value, kind, "t"), alpha=1.0, eps_pd=0.5, r=1.2).rhs.kind == "lower_bound"
    *left, m_r = _terms()
    sampled = condition(*left, Term(m_r.value, "estimate", "sampled"), alpha=1.0, eps_pd=0.5, r=1.2)
    assert sampled.rhs.kind == "estimate" and not sampled.sound


def test_condition_with_a_missing_term():
    terms = list(_terms())
    terms[1] = Term(None, "estimate", "not applicable")
    result = condition(*terms, alpha=1.0, eps_pd=0.5, r=0.5)
    assert not result.holds and not result.sound and result.lhs.value == math.inf
    assert "L_f*" in result.lhs.method


def test_condition_is_strict_at_equality():
    # (1 + 1) * 0.25 = 0.5 = 2 * 0.5 * 1 / 2
    result = condition(*_terms(l_f=1.0, l_fs=1.0, delta=0.25, e=0.0, m_r=2.0), alpha=2.0, eps_pd=0.5, r=1.0)
    assert not result.holds


def test_candidate_radii():
    radii = candidate_radii(0.37, 2.0, 6)
    assert 0.37 in radii and radii.max() == pytest.approx(2.0) and radii.min() == pytest.approx(0.02)
    assert np.all(np.diff(radii) > 0) and len(radii) == 7
    logs = np.log(np.delete(radii, np.flatnonzero(radii == 0.37)))
    np.testing.assert_allclose(np.diff(logs), np.diff(logs)[0])


# --- model checks ---------------------------------------------------------------------------------
def test_model_checks_of_a_random_model(random_model):
    system, model, spec = random_model
    check = model_check(model, spec, system, 0.1 * system.half_width, SMALL)
    statuses = check.details["checks"]
    for name in ("V(0) = 0", "f_hat(0, u*(0)) = 0", "V >= eps_pd ||x||^2", "|u*| <= u_lim"):
        assert statuses[name] == "pass", name  # hold by construction
    assert check.terms["V_at_origin"].value == 0.0
    assert check.terms["u_star_over_u_lim"].value <= 1.0
    assert check.terms["grad_V_norm_min"].value <= check.terms["grad_V_norm_min_sampled"].value
    assert check.terms["grad_V_norm_min"].kind == "lower_bound"


def test_model_checks_of_the_closed_form(decay):
    """gradV = x: min ||gradV|| over X minus N_r is r >= sqrt(eps_proj) for r = 0.5."""
    system, model, spec = decay
    check = model_check(model, spec, system, 0.5, SMALL)
    assert check.status == "pass", check.summary
    assert 0.5 * 0.7 <= check.terms["grad_V_norm_min"].value <= 0.5
    assert check.terms["V_minus_quadratic_min"].value == pytest.approx(0.0, abs=1e-15)


def test_model_check_floor_is_not_failed_by_a_point_inside_the_ball(decay):
    system, model, spec = decay
    check = model_check(model, spec, system, 0.04, SMALL)
    assert check.details["checks"]["||gradV||^2 >= eps_proj outside N_r"] != "fail", (
        f"sampled min {check.terms['grad_V_norm_min_sampled'].value:.4f} is from a point inside N_r")


# --- the theorem2 check on a random model --------------------------------------------------------
@pytest.fixture(scope="module")
def vanderpol_model():
    torch.manual_seed(0)
    system = coils.get_system("vanderpol")
    model = coils.CoILSModel(system, coils.ModelConfig(hidden_f=(8, 8), hidden_u=(8, 8), hidden_v=(8, 8))).double()
    return system, model, model_spec(model)


@pytest.fixture(scope="module")
def random_check(vanderpol_model):
    system, model, spec = vanderpol_model
    data = coils.sample_dataset(system, 1500, 0)
    r = 0.5 * system.half_width
    return r, theorem2_check(model, spec, system, data, r, SMALL)


def test_untrained_model_fails_with_consistent_terms(random_check, vanderpol_model):
    r, check = random_check
    system, _, spec = vanderpol_model
    assert isinstance(check, Check) and check.status == "fail"
    assert check.terms["r_star"].value is None
    t = {k: v.value for k, v in check.terms.items()}
    for name in ("L_f", "L_f_star", "L_u", "delta", "M_r"):
        assert check.terms[name].kind == "upper_bound", name
        assert t[name] >= t[f"{name}_sampled" if name != "delta" else "delta_grid"], name
    # hopeless even with the sampled values: e is its float64 maximum, not bounded, so LHS is an estimate
    assert check.terms["e"].kind == "estimate" and "not bounded" in check.terms["e"].method
    assert check.terms["e_p99"].value <= t["e"] and check.terms["lhs"].kind == "estimate"
    lhs = (t["L_f"] + t["L_f_star"]) * t["delta"] + t["e"]
    rhs = spec.alpha * spec.eps_pd * r * r / t["M_r"]
    assert lhs <= t["lhs"] <= canonical(lhs * (1 + 1e-12), "upper_bound")
    assert canonical(rhs * (1 - 1e-12), "lower_bound") <= t["rhs"] <= rhs
    assert t["lhs"] >= t["rhs"]
    assert t["ratio"] == pytest.approx(t["lhs"] / t["rhs"], rel=1e-5)  # each recorded to 6 digits
    for term in check.terms.values():
        assert term.kind in KINDS and isinstance(term.method, str) and term.method


def test_a_condition_that_fails_even_with_sampled_values_leaves_the_bounds_unrefined(random_check, vanderpol_model):
    """The untrained model's condition fails at every radius with the sampled values, which are below any
    bound (the condition is monotone in each term): M_r and L_f* stay on their initial grids, still upper
    bounds of their samples, and no floor is computed; its fail says so."""
    r, check = random_check
    system, _, spec = vanderpol_model
    t = {k: v.value for k, v in check.terms.items()}
    assert check.details["bounds_refined"] is False and check.status == "fail"
    assert check.details["partitions"]["M_r"]["boxes"] == 16 ** 2  # the initial grid of gradient_norm_partition
    assert "initial grid only" in check.terms["M_r"].method and "initial grid only" in check.terms["L_f_star"].method
    assert t["M_r"] >= t["M_r_sampled"] and t["L_f_star"] >= t["L_f_star_sampled"]
    assert t["grad_V_norm_min"] is None and "not computed" in check.terms["grad_V_norm_min"].method
    sampled = [check.terms[name] for name in ("L_f_sampled", "L_f_star_sampled", "delta_grid", "e", "M_r_sampled")]
    # the sampled M_r and L_f* outside N_r are at most their values outside a smaller ball: at radii up to r
    # this condition is at least as optimistic as the one the check evaluated, and it fails too
    radii = [row["r"] for row in check.details["radii"] if row["r"] <= r]
    assert len(radii) >= 2 and not any(condition(*sampled, spec.alpha, spec.eps_pd, x).holds for x in radii)


def test_always_refining_the_hopeless_condition_gives_the_same_verdict(random_check, vanderpol_model):
    """The baseline of bench/theorem2.py: refined bounds and the floor, and still the same fail."""
    r, check = random_check
    system, model, spec = vanderpol_model
    always = theorem2_check(model, spec, system, coils.sample_dataset(system, 1500, 0), r, SMALL, always_refine=True)
    assert always.details["bounds_refined"] is True and always.status == check.status == "fail"
    # e's bound at every sample lies within rounding above its float64 value (each recorded to 6 digits)
    bound, estimate = always.terms["e"], check.terms["e"]
    assert bound.kind == "upper_bound" and estimate.kind == "estimate"
    assert estimate.value * (1 - 1e-5) <= bound.value <= estimate.value * (1 + 1e-5)
    assert always.terms["grad_V_norm_min"].kind == "lower_bound"
    assert always.details["partitions"]["M_r"]["boxes"] > check.details["partitions"]["M_r"]["boxes"]
    assert "no sound bound can establish it" in check.summary and "initial grids" not in always.summary


def _tent_model(system, centre: float):
    """The zero model (alpha 2, eps_pd 0.5, V = ||x||^2 / 2 on 1-D X) with a steep tent added to g_V
    at ``centre``: gradV about 430 in (centre - 0.008, centre + 0.008), exactly x elsewhere."""
    model = coils.CoILSModel(system, coils.ModelConfig(alpha=2.0, eps_pd=0.5, hidden_f=(8, 8), hidden_u=(8, 8),
                                                       hidden_v=(8, 8)))
    with torch.no_grad():
        for p in model.parameters():
            p.zero_()
        first, second, last = model.g_v.linears
        first.weight[:3, 0] = 100.0
        first.bias[:3] = torch.tensor([-100.0 * (centre - 0.008), -100.0 * centre, -100.0 * (centre + 0.008)])
        second.weight[0, :3] = torch.tensor([1.0, -2.0, 1.0])
        last.weight[0, 0] = 0.5
    return model.double()


def test_a_sample_inside_the_excluded_ball_of_a_larger_radius_does_not_hide_a_proof():
    """Found by a skeptic's review: M_r's initial grid is built for the smallest radius, and its box centred
    at 0.9375, where gradV peaks, meets X outside N_0.99 while its centre lies inside. Taken as a sample of
    M_r at r = 0.99 it made the condition fail 'even with sampled values', and the check failed without
    refining, where refining proves it. Samples are now taken only at centres inside each radius' region."""
    def rhs(x, u, m, p):
        return [-x[0] + 0 * u[0]]

    system = coils.System(name="decay1", formula="xdot = -x", x_lb=(-1,), x_ub=(1,), u_lim=(1.0,), rhs=rhs)
    tent = _tent_model(system, 0.94)
    spec = model_spec(tent)
    x = np.linspace(-1, 1, 2001)[:, None]
    x = x[(np.abs(x[:, 0]) >= 0.0317) & ~((x[:, 0] > 0.925) & (x[:, 0] < 0.955))]  # no data on the tent
    data = coils.data.Dataset(x, np.zeros((len(x), 1)), -x)
    settings = VerifySettings(density_cells=128, max_boxes=2000, fstar_max_boxes=512, samples=500, r_candidates=4)
    default = theorem2_check(tent, spec, system, data, 0.99, settings)
    always = theorem2_check(tent, spec, system, data, 0.99, settings, always_refine=True)
    assert always.status == "pass" and always.terms["r_star"].value == 0.99
    assert default.status == always.status and default.terms["r_star"].value == always.terms["r_star"].value
    assert default.terms["M_r_sampled"].value <= 1.0  # gradV = x at |x| >= 0.99: no sample from the tent


def test_a_condition_that_could_hold_refines_its_bounds(closed_form_checks):
    """Where the sampled values satisfy the condition, M_r and L_f* are refined and the floor is checked."""
    for name in ("dense", "sparse"):
        check = closed_form_checks[name]
        assert check.details["bounds_refined"] is True, name
        assert check.terms["grad_V_norm_min"].kind == "lower_bound", name
        assert "initial grid only" not in check.terms["M_r"].method


def test_radii_rows_are_monotone(random_check):
    """Larger r: M_r over a smaller region (not larger), L_f* over a smaller region, larger RHS."""
    _, check = random_check
    rows = check.details["radii"]
    assert [row["r"] for row in rows] == sorted(row["r"] for row in rows)
    for a, b in zip(rows, rows[1:]):
        assert b["M_r"] <= a["M_r"] and b["L_f_star"] <= a["L_f_star"] and b["lhs"] <= a["lhs"]
        assert b["rhs"] >= a["rhs"]
    assert not any(row["holds"] for row in rows)


def test_control_affine_model_is_inconclusive():
    torch.manual_seed(2)
    system = coils.get_system("vanderpol")
    model = coils.CoILSModel(system, coils.ModelConfig(variant="control_affine", hidden_f=(8, 8),
                                                       hidden_v=(8, 8))).double()
    check = theorem2_check(model, model_spec(model), system, coils.sample_dataset(system, 500, 0), 0.3, SMALL)
    assert check.status == "inconclusive"
    for name in ("delta", "L_u", "L_f_star"):
        assert check.terms[name].value is None and check.terms[name].kind == "estimate"
        assert "not applicable" in check.terms[name].method


def test_black_box_system_with_a_stated_bound_passes_only_under_assumptions(decay, decay_data, closed_form_settings):
    """The closed form, passing with the component form, only passes under assumptions when L_f
    is a stated assumption and the labels cannot be checked (torch_f system with lipschitz_bound
    = 1): exit 3 unless the user accepts assumptions."""
    _, model, spec = decay
    system = coils.System(name="decay-bb", formula="xdot = -x", x_lb=(-1, -1), x_ub=(1, 1), u_lim=(1.0,),
                          torch_f=lambda x, u: -x, lipschitz_bound=1.0)
    check = theorem2_check(model, spec, system, decay_data["dense"](), 0.9, closed_form_settings)
    assert check.terms["L_f"].kind == "assumption"
    assert check.terms["L_f_sampled"].value == pytest.approx(1.0, abs=1e-12)  # torch_f's Jacobian, by autograd
    assert check.status == "pass_under_assumptions" and check.terms["lhs"].value < check.terms["rhs"].value
    assert check.terms["label_mismatch"].kind == "assumption" and check.terms["r_star"].value is None
    assert verify.ExitCode.of(check.status) == 3 and verify.ExitCode.of(check.status, accept_assumptions=True) == 0


# --- the closed-form case ---------------------------------------------------------------------------
R = 0.9
DENSE_TRUE_DELTA = math.hypot(3 / 128, 3 / 128)  # the origin to the nearest sample (3/128, 3/128)
SPARSE_TRUE_DELTA = 0.25 * SQRT2  # half-diagonal of the 0.5-spaced grid


def hand_condition(delta, r):
    """Hand LHS, RHS of Theorem 2 for the closed form: (1 + 1) delta + 0 < 2 * 0.5 r^2 / sqrt(2)."""
    return 2 * delta, r * r / SQRT2


def test_closed_form_dense_data_pass_with_hand_terms(closed_form_checks):
    check = closed_form_checks["dense"]
    t = {k: v.value for k, v in check.terms.items()}
    # L_f = ||[-I, 0]|| = 1: exact for a linear map
    assert 1.0 <= t["L_f"] <= canonical(1.0 + 1e-9, "upper_bound") and t["L_f_sampled"] == pytest.approx(1.0, abs=1e-12)
    # u* = 0: L_u = 0
    assert 0.0 <= t["L_u"] <= 1e-50 and t["L_u_sampled"] == 0.0  # rounding floor 2**-400, square-rooted
    # delta: above the true value, and tight here (see test_data_terms)
    assert DENSE_TRUE_DELTA <= t["delta"] <= canonical(DENSE_TRUE_DELTA * (1 + 1e-6), "upper_bound")
    # e = 0: every sample is outside ||x||^2 < eps_proj, where f* = f exactly (up to rounding, bounded)
    assert 0.0 <= t["e"] <= 1e-13 and check.terms["e"].kind == "upper_bound"
    # M_r = max_X ||gradV|| = max_X ||x|| = sqrt(2), exact (gradV's enclosure is the box itself)
    m_r_above = canonical(SQRT2 * (1 + 1e-9), "upper_bound")  # recorded to 6 digits, rounded up
    assert SQRT2 <= t["M_r"] <= m_r_above
    assert all(SQRT2 <= row["M_r"] <= m_r_above for row in check.details["radii"])
    # L_f* = 1 on ||x|| >= r - delta = 0.87: the sampled value is exact, the bound above it
    assert t["L_f_star_sampled"] == pytest.approx(1.0, abs=1e-9)
    assert t["L_f_star"] >= 1.0 and math.isfinite(t["L_f_star"])
    hand_lhs, hand_rhs = hand_condition(DENSE_TRUE_DELTA, R)
    assert hand_lhs < hand_rhs  # by hand: 0.0663 < 0.5728
    assert t["lhs"] >= hand_lhs and t["rhs"] <= hand_rhs
    assert t["rhs"] == pytest.approx(hand_rhs, rel=2e-5)  # alpha eps_pd r^2 / M_r, M_r and rhs to 6 digits
    lhs = (t["L_f"] + t["L_f_star"]) * t["delta"] + t["e"]
    assert lhs <= t["lhs"] <= canonical(lhs * (1 + 1e-12), "upper_bound")
    assert check.status == "pass", check.summary
    assert check.terms["lhs"].kind == "upper_bound" and check.terms["rhs"].kind == "lower_bound"


def test_closed_form_dense_r_star_is_sound(closed_form_checks):
    """By hand the condition needs r^2 > 2 sqrt(2) delta; no proven radius may be below that."""
    check = closed_form_checks["dense"]
    r_star = check.terms["r_star"]
    assert r_star.kind == "upper_bound" and r_star.value is not None
    assert math.sqrt(2 * SQRT2 * DENSE_TRUE_DELTA) <= r_star.value <= R
    for row in check.details["radii"]:
        hand_lhs, hand_rhs = hand_condition(DENSE_TRUE_DELTA, row["r"])
        if row["holds"]:
            assert hand_lhs < hand_rhs
        assert row["lhs"] >= hand_lhs and row["rhs"] <= hand_rhs * (1 + 1e-12)


def test_closed_form_sparse_data_fail(closed_form_checks):
    check = closed_form_checks["sparse"]
    t = {k: v.value for k, v in check.terms.items()}
    hand_lhs, hand_rhs = hand_condition(SPARSE_TRUE_DELTA, R)
    assert hand_lhs > hand_rhs  # by hand: 0.7071 > 0.5728
    assert SPARSE_TRUE_DELTA <= t["delta"] <= canonical(SPARSE_TRUE_DELTA * (1 + 1e-6), "upper_bound")
    assert 0.0 <= t["e"] <= 1e-13 and SQRT2 <= t["M_r"] <= canonical(SQRT2 * (1 + 1e-9), "upper_bound")
    assert t["lhs"] >= hand_lhs and not t["lhs"] < t["rhs"]
    assert check.status == "fail", check.summary
    assert check.terms["r_star"].value is None
    assert not any(row["holds"] for row in check.details["radii"])  # by hand: 2 delta >= r^2 / sqrt(2) for r <= 1


@pytest.mark.slow
def test_closed_form_projected_bound_tightens_with_budget(decay):
    """L_f* on ||x|| >= 0.85 is 1 by hand; the bound stays above 1 and does not loosen as the
    branch and bound gets more boxes (the bound is loose: the quotient in f* is enclosed
    without the cancellation ReLU(||x||^2) / ||x||^2 = 1)."""
    system, _, spec = decay
    coarse = projected_model_lipschitz(spec, system, 0.85, VerifySettings(fstar_max_boxes=512))
    fine = projected_model_lipschitz(spec, system, 0.85, VerifySettings(fstar_max_boxes=1500))
    assert 1.0 <= fine.bound.value <= coarse.bound.value
    assert fine.sampled.value == pytest.approx(1.0, abs=1e-9)


def test_check_serialises_with_known_kinds_and_statuses(closed_form_checks):
    for check in closed_form_checks.values():
        payload = check.to_json()
        assert payload["status"] in STATUSES
        for term in payload["terms"].values():
            assert set(term) == {"value", "kind", "method"} and term["kind"] in KINDS


# --- Theorem 2 needs Theorem 1's precondition ----------------------------------------------------------
def _rk4_min_norm(system, x0, t_final=150.0, dt=0.05):
    """Smallest ||x(t)|| along an RK4 trajectory of the true system (u = 0 enters with weight 0)."""
    x = torch.tensor(x0, dtype=torch.float64)
    u = torch.zeros(len(x), 1, dtype=torch.float64)
    f = lambda y: system.f(y, u)
    smallest = x.norm(dim=1)
    for _ in range(int(t_final / dt)):
        k1 = f(x)
        k2 = f(x + 0.5 * dt * k1)
        k3 = f(x + 0.5 * dt * k2)
        k4 = f(x + dt * k3)
        x = x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        smallest = torch.minimum(smallest, x.norm(dim=1))
    return smallest.numpy()


def test_ring_counterexample_by_hand(ring):
    """The facts the next test rests on: f = f* on the data, the eps_proj floor is active on all
    of X, the true V increases on 0 < ||x|| < 0.44, and true trajectories from ||x0|| = 0.4 stay
    out of ||x|| <= 0.35."""
    system, model, _, make_data = ring
    data = make_data(64)
    with torch.no_grad():
        f_star = model.f_star(torch.tensor(data.x), torch.tensor(data.u)).numpy()
        grad = model.grad_V(torch.tensor(data.x)).numpy()
    assert np.abs(f_star - data.xdot).max() < 1e-8
    assert (grad**2).sum(1).max() < model.config.eps_proj
    rng = np.random.default_rng(0)
    angle, radius = rng.uniform(0, 2 * np.pi, 2000), rng.uniform(0.3, 0.44, 2000)
    x = np.stack([radius * np.cos(angle), radius * np.sin(angle)], 1)
    with torch.no_grad():
        vdot = (model.grad_V(torch.tensor(x)) * system.f(torch.tensor(x), torch.zeros(2000, 1, dtype=torch.float64))).sum(1)
    assert (vdot > 0).all()
    starts = 0.4 * np.stack([np.cos(np.linspace(0, 2 * np.pi, 12)), np.sin(np.linspace(0, 2 * np.pi, 12))], 1)
    assert _rk4_min_norm(system, starts).min() >= 0.4 - 1e-9


def test_theorem2_does_not_pass_when_the_projection_floor_is_active(ring):
    system, model, spec, make_data = ring
    settings = VerifySettings(density_cells=256, max_boxes=2000, fstar_max_boxes=512, samples=500, r_candidates=4)
    check = theorem2_check(model, spec, system, make_data(256), 0.35, settings)
    floor = model_check(model, spec, system, 0.35, SMALL)
    assert floor.details["checks"]["||gradV||^2 >= eps_proj outside N_r"] == "fail"  # correctly flagged here
    assert check.status != "pass", check.summary
    assert check.terms["r_star"].value is None


def test_labels_that_are_not_values_of_f_fail_both_data_checks(decay, decay_data, closed_form_settings):
    """Labels are checked against the formula of f: exact labels give a mismatch within rounding;
    labels off by 1e-3 are not samples of this system, and theorem2 and local_data fail."""
    from coils.data import Dataset
    from verify.checks._local_data import local_data_check

    system, model, spec = decay
    exact = decay_data["dense"]()
    check = theorem2_check(model, spec, system, exact, 0.9, closed_form_settings)
    assert check.terms["label_mismatch"].kind == "upper_bound"
    assert check.terms["label_mismatch"].value <= 1e-9 * (1 + abs(exact.xdot).max())
    shifted = Dataset(exact.x, exact.u, exact.xdot + 1e-3)
    wrong = theorem2_check(model, spec, system, shifted, 0.9, closed_form_settings)
    assert wrong.status == "fail" and "not samples of this system" in wrong.summary
    assert wrong.terms["label_mismatch"].value >= 1e-3
    local = local_data_check(model, spec, system, shifted, closed_form_settings)
    assert local.status == "fail" and local.terms["label_mismatch"].value >= 1e-3
