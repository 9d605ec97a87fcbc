"""Soundness of verify/bounds/_enclosures.py: every enclosure contains the float64 torch value and the
autograd derivative of the same quantity at random points of random boxes.

The torch side is the coils model in float64 (``model.V``, ``model.grad_V``, ``model.u_star``,
``model.f_hat``, ``model.f_star``) and ``system.f``; derivatives are autograd Jacobians (the
Hessian of V is the autograd Jacobian of ``model.grad_V``). Enclosures are checked with both
plain :class:`verify.arithmetic._interval.Jet` variables and the centred (mean-value refined) ones.
"""
from __future__ import annotations

import numpy as np
import pytest
import torch

import coils
from autograd_reference import value_and_jacobian
from verify.bounds import _enclosures as enc
from verify.arithmetic._extract import model_spec

#: float64 evaluation error allowance of the torch side (a few hundred ulps of the magnitude)
SLACK = 1e-11

#: plain Jet variables and CenteredJet variables (enclosures.variables' default)
CENTRED = pytest.mark.parametrize("centred", [False, True], ids=["plain", "centred"])
variables, split_variables = enc.variables, enc.split_variables


def random_boxes(rng, lo, hi, count, max_fraction):
    """``count`` random sub-boxes of [lo, hi], side up to ``max_fraction`` of the box's side;
    one in eight is degenerate (a point)."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    width = rng.uniform(0, max_fraction, (count, lo.size)) * (hi - lo)
    width[:: 8] = 0.0
    a = lo + rng.uniform(0, 1, (count, lo.size)) * (hi - lo - width)
    return a, a + width


def points_in(rng, a, b, per_box):
    """``per_box`` points in each box (B, per_box, p): two corners, then uniform points."""
    t = rng.uniform(0, 1, (a.shape[0], per_box, a.shape[1]))
    t[:, 0], t[:, 1] = 0.0, 1.0
    return a[:, None, :] + t * (b - a)[:, None, :]


def assert_encloses(interval, values, what):
    """``values`` (B, k, ...) lie in ``interval`` (B, ...) broadcast over the k points of a box."""
    assert np.all(np.isfinite(interval.lo)) and np.all(np.isfinite(interval.hi)), f"{what}: unbounded enclosure"
    lo, hi = interval.lo[:, None], interval.hi[:, None]
    slack = SLACK * (1 + np.abs(values))
    below = values < lo - slack
    above = values > hi + slack
    bad = below | above
    if bad.any():
        index = np.argwhere(bad)[0]
        raise AssertionError(f"{what}: value {values[tuple(index)]!r} outside "
                             f"[{np.broadcast_to(lo, values.shape)[tuple(index)]!r}, "
                             f"{np.broadcast_to(hi, values.shape)[tuple(index)]!r}] at {tuple(index)} "
                             f"({int(bad.sum())} of {bad.size} entries)")


def reshape(values, boxes, per_box):
    return values.reshape((boxes, per_box) + values.shape[1:])


SYSTEM_MODELS = [("vanderpol", 0), ("pendulum", 1), ("bicycle", 2)]


@pytest.fixture(params=SYSTEM_MODELS, ids=[s for s, _ in SYSTEM_MODELS])
def model_and_spec(request, make_model):
    system, seed = request.param
    model = make_model(system, seed)
    with torch.no_grad():  # a strong nominal model, so that the projection is active only in places
        model.g_f.linears[-1].weight.mul_(8.0)
    return model, model_spec(model)


def _xu_box(system):
    u_lim = np.asarray(system.u_lim)
    return np.concatenate([system.x_lb, -u_lim]), np.concatenate([system.x_ub, u_lim])


# --- V, gradV, Hessian --------------------------------------------------------------------
@CENTRED
def test_lyapunov_encloses_value_gradient_and_hessian(model_and_spec, centred):
    model, spec = model_and_spec
    system, n = model.system, model.state_dim
    rng = np.random.default_rng(10)
    a, b = random_boxes(rng, system.x_lb, system.x_ub, 96, 0.3)
    a[1], b[1] = -0.05 * (np.asarray(system.x_ub) - system.x_lb), 0.05 * (np.asarray(system.x_ub) - system.x_lb)
    pts = points_in(rng, a, b, 12).reshape(-1, n)
    v_jet = enc.lyapunov(spec, variables(a, b, 2, centred))
    value, grad = value_and_jacobian(lambda x: model.V(x)[:, None], [pts])
    _, hess = value_and_jacobian(model.grad_V, [pts])
    with torch.no_grad():
        grad_model = model.grad_V(torch.tensor(pts)).numpy()
    np.testing.assert_allclose(grad[:, 0], grad_model, rtol=1e-9, atol=1e-12)  # the two gradients agree
    assert_encloses(v_jet.val, reshape(value, 96, 12), "V")
    assert_encloses(v_jet.grad, reshape(grad, 96, 12), "gradV (autograd)")
    assert_encloses(v_jet.hess, reshape(hess[:, None], 96, 12), "Hessian of V")


@CENTRED
def test_gradient_jet_encloses_grad_v_and_its_jacobian(model_and_spec, centred):
    model, spec = model_and_spec
    system, n = model.system, model.state_dim
    rng = np.random.default_rng(11)
    a, b = random_boxes(rng, system.x_lb, system.x_ub, 96, 0.2)
    pts = points_in(rng, a, b, 12).reshape(-1, n)
    g_jet = enc.gradient(enc.lyapunov(spec, variables(a, b, 2, centred)), n)
    value, jac = value_and_jacobian(model.grad_V, [pts])
    assert g_jet.shape == (96, n)
    assert_encloses(g_jet.val, reshape(value, 96, 12), "gradV")
    assert_encloses(g_jet.grad, reshape(jac, 96, 12), "Hessian (Jacobian of gradV)")


def test_gradient_needs_an_order_two_jet(model_and_spec):
    model, spec = model_and_spec
    x = enc.variables(np.zeros((1, 2)), np.ones((1, 2)) * 0.1, 1, centred=False)
    with pytest.raises(ValueError, match="order-2"):
        enc.gradient(enc.lyapunov(spec, x), 2)


# --- controller ----------------------------------------------------------------------------
@CENTRED
def test_controller_encloses_u_star_and_its_jacobian(model_and_spec, centred):
    model, spec = model_and_spec
    system, n = model.system, model.state_dim
    rng = np.random.default_rng(12)
    a, b = random_boxes(rng, system.x_lb, system.x_ub, 96, 0.3)
    pts = points_in(rng, a, b, 12).reshape(-1, n)
    u_jet = enc.controller(spec, variables(a, b, 1, centred))
    value, jac = value_and_jacobian(model.u_star, [pts])
    assert_encloses(u_jet.val, reshape(value, 96, 12), "u*")
    assert_encloses(u_jet.grad, reshape(jac, 96, 12), "du*/dx")
    assert np.all(u_jet.val.hi <= np.asarray(system.u_lim) + 1e-12)  # the enclosure respects the saturation


@pytest.mark.parametrize("variant", ["general", "control_affine"])
def test_controller_bounds_contain_u_star(make_model, variant):
    model = make_model("pendulum", 3, variant=variant)
    spec = model_spec(model)
    rng = np.random.default_rng(13)
    pts = rng.uniform(model.system.x_lb, model.system.x_ub, (400, 2))
    lo, hi = enc.controller_bounds(spec, pts)
    with torch.no_grad():
        u = model.u_star(torch.tensor(pts)).numpy()
    assert np.all(lo - SLACK * (1 + np.abs(u)) <= u) and np.all(u <= hi + SLACK * (1 + np.abs(u)))
    if variant == "general":  # rigorous point evaluation: tight
        assert np.max(hi - lo) < 1e-12


def test_bang_bang_controller_has_no_jet(make_model):
    spec = model_spec(make_model("vanderpol", 0, variant="control_affine"))
    with pytest.raises(ValueError, match="discontinuous"):
        enc.controller(spec, enc.variables(np.zeros((1, 2)), np.ones((1, 2))))


# --- nominal model, projected model, true dynamics -------------------------------------
@CENTRED
@pytest.mark.parametrize("variant", ["general", "control_affine"])
def test_nominal_encloses_f_hat_and_its_jacobian(make_model, centred, variant):
    model = make_model("vanderpol", 4, variant=variant)
    spec, system, n = model_spec(model), model.system, model.state_dim
    rng = np.random.default_rng(14)
    lo, hi = _xu_box(system)
    a, b = random_boxes(rng, lo, hi, 96, 0.3)
    pts = points_in(rng, a, b, 12).reshape(-1, lo.size)
    x, u = split_variables(a, b, n, 1, centred)
    f_jet = enc.nominal(spec, x, u)
    value, jac = value_and_jacobian(model.f_hat, [pts[:, :n], pts[:, n:]])
    assert_encloses(f_jet.val, reshape(value, 96, 12), "f_hat")
    assert_encloses(f_jet.grad, reshape(jac, 96, 12), "Jacobian of f_hat in (x, u)")


@CENTRED
def test_projected_encloses_f_star_and_its_jacobian(model_and_spec, centred):
    model, spec = model_and_spec
    system, n = model.system, model.state_dim
    rng = np.random.default_rng(15)
    lo, hi = _xu_box(system)
    a, b = random_boxes(rng, lo, hi, 64, 0.15)
    pts = points_in(rng, a, b, 10).reshape(-1, lo.size)
    x2, u = split_variables(a, b, n, 2, centred)
    f_jet = enc.projected(spec, x2, u)
    value, jac = value_and_jacobian(model.f_star, [pts[:, :n], pts[:, n:]])
    assert_encloses(f_jet.val, reshape(value, 64, 10), "f*")
    assert_encloses(f_jet.grad, reshape(jac, 64, 10), "Jacobian of f* in (x, u)")


def test_projected_sample_set_exercises_the_projection(model_and_spec):
    """The points of the f* test include active and inactive projections (else the test above
    would only check f_hat)."""
    model, _ = model_and_spec
    rng = np.random.default_rng(15)
    lo, hi = _xu_box(model.system)
    pts = rng.uniform(lo, hi, (640, lo.size))
    n = model.state_dim
    with torch.no_grad():
        active = model.evaluate(torch.tensor(pts[:, :n]), torch.tensor(pts[:, n:])).projection_active.numpy()
    assert 0 < active.sum() < active.size


@CENTRED
@pytest.mark.parametrize("name", ["vanderpol", "pendulum", "bicycle"])
def test_true_dynamics_encloses_f_and_its_jacobian(name, centred):
    system = coils.get_system(name)
    n = system.state_dim
    rng = np.random.default_rng(16)
    lo, hi = _xu_box(system)
    a, b = random_boxes(rng, lo, hi, 96, 0.3)
    pts = points_in(rng, a, b, 12).reshape(-1, lo.size)
    x, u = split_variables(a, b, n, 1, centred)
    f_jet = enc.true_dynamics(system, x, u)
    value, jac = value_and_jacobian(system.f, [pts[:, :n], pts[:, n:]])
    assert_encloses(f_jet.val, reshape(value, 96, 12), f"{name} f")
    assert_encloses(f_jet.grad, reshape(jac, 96, 12), f"{name} Jacobian of f in (x, u)")


@CENTRED
def test_true_dynamics_of_a_user_system_with_every_elementary_function(centred):
    """A component form using m.sin, m.cos, m.tan, m.tanh and m.exp is enclosed with its Jacobian."""
    def rhs(x, u, m, p):
        return [m.tan(0.3 * x[1]) + m.tanh(u[0]), -p["c"] * m.exp(0.5 * x[0]) * x[1] + m.sin(x[0]) * m.cos(u[0])]

    system = coils.System(name="elementary", formula="see rhs", x_lb=(-1, -1), x_ub=(1, 1), u_lim=(2.0,),
                          rhs=rhs, params={"c": 0.7})
    rng = np.random.default_rng(18)
    lo, hi = _xu_box(system)
    a, b = random_boxes(rng, lo, hi, 64, 0.3)
    pts = points_in(rng, a, b, 12).reshape(-1, lo.size)
    x, u = split_variables(a, b, 2, 1, centred)
    f_jet = enc.true_dynamics(system, x, u)
    value, jac = value_and_jacobian(system.f, [pts[:, :2], pts[:, 2:]])
    assert_encloses(f_jet.val, reshape(value, 64, 12), "f")
    assert_encloses(f_jet.grad, reshape(jac, 64, 12), "Jacobian of f in (x, u)")


def test_true_dynamics_refuses_a_system_without_component_form():
    system = coils.System(name="blackbox", formula="xdot = -x", x_lb=(-1,), x_ub=(1,), u_lim=(1.0,),
                          torch_f=lambda x, u: -x + u)
    x, u = enc.split_variables(np.zeros((1, 2)), np.ones((1, 2)), 1)
    with pytest.raises(ValueError, match="no component form"):
        enc.true_dynamics(system, x, u)


# --- point evaluations and the closed form --------------------------------------------------
def test_point_jets_are_tight_rigorous_evaluations(model_and_spec):
    model, spec = model_and_spec
    rng = np.random.default_rng(17)
    system, n = model.system, model.state_dim
    lo, hi = _xu_box(system)
    pts = rng.uniform(lo, hi, (200, lo.size))
    z = enc.point_jet(pts, 2)
    parts = enc.components(z)
    f_jet = enc.projected(spec, enc.stack(parts[:n]), enc.stack(parts[n:]))
    v_jet = enc.lyapunov(spec, enc.stack(parts[:n]))
    with torch.no_grad():
        f = model.f_star(torch.tensor(pts[:, :n]), torch.tensor(pts[:, n:])).numpy()
        v = model.V(torch.tensor(pts[:, :n])).numpy()
    assert_encloses(f_jet.val, f[:, None], "f* at points")
    assert_encloses(v_jet.val, v[:, None, None], "V at points")
    scale = 1 + np.abs(f)
    assert np.max((f_jet.val.hi - f_jet.val.lo) / scale) < 1e-9
    assert np.max(v_jet.val.hi[:, 0] - v_jet.val.lo[:, 0]) < 1e-9 * (1 + np.max(np.abs(v)))


@CENTRED
def test_zero_model_encloses_the_closed_form(decay, centred):
    """V = 0.5 ||x||^2 and gradV = x exactly; far from the origin f* = -x with Jacobian [-I, 0]."""
    system, _, spec = decay
    a = np.array([[0.5, 0.5, -0.2], [-0.9, 0.1, 0.3]])
    b = a + 0.05
    x2, u = split_variables(a, b, 2, 2, centred)
    v = enc.lyapunov(spec, x2)
    grad = enc.gradient(v, 2)
    np.testing.assert_allclose(grad.val.lo, a[:, :2], atol=1e-12)  # gradV = x: its enclosure is the box
    np.testing.assert_allclose(grad.val.hi, b[:, :2], atol=1e-12)
    np.testing.assert_allclose(v.val.lo[:, 0], 0.5 * np.minimum(a[:, :2] ** 2, b[:, :2] ** 2).sum(1), atol=1e-12)
    f = enc.projected(spec, x2, u)
    assert np.all(f.val.lo <= -b[:, :2] + 1e-12) and np.all(-a[:, :2] <= f.val.hi + 1e-12)
    jac_exact = np.broadcast_to(np.array([[-1.0, 0, 0], [0, -1.0, 0]]), (2, 2, 3))
    assert np.all(f.grad.contains(jac_exact))


@CENTRED
def test_projected_closed_loop_equals_projected_at_the_controller(model_and_spec, centred):
    """``projected(x2)`` (u = u*(x), f_hat evaluated once, V passed in) is exactly
    ``projected(x2, u*(x2))``, the enclosure the local-data check used before."""
    model, spec = model_and_spec
    rng = np.random.default_rng(4)
    a, b = random_boxes(rng, model.system.x_lb, model.system.x_ub, 32, 0.2)
    x2 = variables(a, b, 2, centred)
    general = enc.projected(spec, x2, enc.controller(spec, enc.first_order(x2)))
    closed = enc.projected(spec, x2, v2=enc.lyapunov(spec, x2))
    for part in ("val", "grad"):
        for end in ("lo", "hi"):
            np.testing.assert_array_equal(getattr(getattr(closed, part), end), getattr(getattr(general, part), end))
