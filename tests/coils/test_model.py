"""The CoILS construction (docs/design.md section 4) on random untrained models."""
from __future__ import annotations

import itertools
import math

import pytest
import torch

from coils import CoILSModel, InputError, ModelConfig, get_system

VARIANTS = ["general", "control_affine"]
SYSTEMS = ["vanderpol", "pendulum", "bicycle"]
DTYPES = [torch.float32, torch.float64]


def sigma(z, d):
    """Smoothed ReLU written out from docs/design.md section 4 (independent of coils.networks)."""
    return torch.where(z <= 0, 0 * z, torch.where(z < d, z**2 / (2 * d), z - d / 2))


@pytest.mark.parametrize("variant", VARIANTS)
@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("system_name", SYSTEMS)
def test_equilibrium_and_positive_definiteness(make_model, sample_x, variant, dtype, system_name):
    system = get_system(system_name)
    for seed in range(5):
        model = make_model(system_name, seed, dtype, variant=variant)
        zero = torch.zeros(1, system.state_dim, dtype=dtype)
        with torch.no_grad():
            u0 = model.u_star(zero)
            assert torch.all(model.f_hat(zero, u0).abs() <= 1e-12)
            assert torch.all(model.V(zero).abs() <= 1e-12)
            x = sample_x(system, 2000, seed, dtype)
            V = model.V(x)
            u = model.u_star(x)
        assert V.dtype == dtype and u.dtype == dtype
        assert V.shape == (2000,) and u.shape == (2000, system.control_dim)
        # V(x) >= eps_pd ||x||^2 (and so V > 0 away from the origin)
        bound = model.config.eps_pd * (x * x).sum(-1)
        assert torch.all(V >= bound * (1 - 1e-6))
        assert torch.all(V > 0)
        # |u*| <= u_lim
        u_lim = torch.tensor(system.u_lim, dtype=dtype)
        assert torch.all(u.abs() <= u_lim * (1 + 1e-7))


def test_controller_saturates_at_u_lim_per_component(three_state_system, sample_x):
    torch.manual_seed(3)
    model = CoILSModel(three_state_system, ModelConfig(hidden_f=(8,), hidden_u=(8,), hidden_v=(8,)))
    with torch.no_grad():
        model.g_u.linears[-1].weight.mul_(1e3)  # drive tanh into saturation
        u = model.u_star(sample_x(three_state_system, 500, 0, torch.float32))
    u_lim = torch.tensor([1.0, 2.0])
    assert torch.all(u.abs() <= u_lim)
    # both bounds are reached (component-wise saturation), not one common bound
    assert torch.allclose(u.abs().amax(0), u_lim, rtol=1e-4)


@pytest.mark.parametrize("variant", VARIANTS)
def test_float64_controller_never_exceeds_u_lim(make_model, sample_x, variant):
    # |u*| <= u_lim must hold exactly in the model's own precision: verify evaluates the true
    # system at u*(x) and the data domain U = [-u_lim, u_lim].
    system = get_system("bicycle")
    model = make_model("bicycle", 0, torch.float64, variant=variant)
    if variant == "general":
        with torch.no_grad():
            model.g_u.linears[-1].weight.mul_(1e4)  # saturate tanh
    with torch.no_grad():
        u = model.u_star(sample_x(system, 1000, 0))
    assert u.abs().max().item() > 0.4 * 3.14159  # saturated, so the bound is what is tested
    assert u.abs().max().item() <= 0.4 * math.pi


@pytest.mark.parametrize("variant", VARIANTS)
@pytest.mark.parametrize("d", [0.005, 0.5])
def test_grad_V_matches_autograd(make_model, sample_x, variant, d):
    system = get_system("pendulum")
    for seed in range(4):
        model = make_model("pendulum", seed, torch.float64, variant=variant, d=d)
        x = sample_x(system, 500, seed).requires_grad_(True)
        (reference,) = torch.autograd.grad(model.V(x).sum(), x)
        torch.testing.assert_close(model.grad_V(x.detach()), reference, rtol=1e-10, atol=1e-12)


def test_V_is_the_design_formula(make_model, sample_x):
    system = get_system("vanderpol")
    model = make_model("vanderpol", 7, torch.float64, d=0.3)
    x = sample_x(system, 1000, 1)
    with torch.no_grad():
        g = 10 * torch.tanh(model.g_v(x)[:, 0])
        g0 = 10 * torch.tanh(model.g_v(torch.zeros(1, 2, dtype=torch.float64))[:, 0])
        expected = sigma(g - g0, 0.3) + 0.5 * (x * x).sum(-1)
        torch.testing.assert_close(model.V(x), expected, rtol=1e-12, atol=1e-12)
        # the smooth part is active somewhere, so the check involves g_V
        assert torch.any(g - g0 > 0.3)


def test_general_variant_is_the_design_formula(make_model, sample_x, sample_u):
    system = get_system("vanderpol")
    u_lim = torch.tensor(system.u_lim, dtype=torch.float64)
    active_counts = []
    for seed in range(10):
        model = make_model("vanderpol", seed, torch.float64)
        x, u = sample_x(system, 500, seed), sample_u(system, 500, seed)
        alpha, eps_proj = model.config.alpha, model.config.eps_proj
        with torch.no_grad():
            u_star = u_lim * torch.tanh(model.g_u(x))
            torch.testing.assert_close(model.u_star(x), u_star)
            zero = torch.zeros(1, 2, dtype=torch.float64)
            u_star0 = u_lim * torch.tanh(model.g_u(zero))
            offset = model.g_f(torch.cat([zero, u_star0], -1))
            f_hat = model.g_f(torch.cat([x, u], -1)) - offset
            torch.testing.assert_close(model.f_hat(x, u), f_hat, rtol=1e-12, atol=1e-12)
            # f* of eq. (9) with the eps_proj floor, correction evaluated at u*(x)
            grad = model.grad_V(x)
            V = model.V(x)
            f_closed = model.g_f(torch.cat([x, u_star], -1)) - offset
            violation = (grad * f_closed).sum(-1) + alpha * V
            denominator = torch.clamp((grad**2).sum(-1), min=eps_proj)
            f_star = f_hat - grad * (torch.relu(violation) / denominator)[:, None]
            torch.testing.assert_close(model.f_star(x, u), f_star, rtol=1e-10, atol=1e-10)
            ev = model.evaluate(x, u)
            assert torch.equal(ev.projection_active, violation > 0)
            active_counts.append(int(ev.projection_active.sum()))
    # both branches of the ReLU were exercised by these models
    assert any(0 < c < 500 for c in active_counts), active_counts


@pytest.mark.parametrize("variant", VARIANTS)
def test_correction_is_the_same_for_every_input(make_model, sample_x, sample_u, variant):
    system = get_system("vanderpol")
    model = make_model("vanderpol", 5, torch.float64, variant=variant)
    x = sample_x(system, 600, 3)
    with torch.no_grad():
        corrections = [model.f_star(x, u) - model.f_hat(x, u)
                       for u in (sample_u(system, 600, s) for s in range(3))]
        ev = model.evaluate(x)
    for c in corrections[1:]:
        torch.testing.assert_close(c, corrections[0], rtol=1e-9, atol=1e-9)
    # where the projection is inactive, f* = f_hat; where active, the correction is along -gradV
    inactive = ~ev.projection_active
    assert torch.all(corrections[0][inactive].abs() <= 1e-12)
    active = ev.projection_active
    along = (corrections[0][active] * ev.grad_V[active]).sum(-1)
    assert torch.all(along < 0)
    cosine = along.abs() / (corrections[0][active].norm(dim=-1) * ev.grad_V[active].norm(dim=-1))
    torch.testing.assert_close(cosine, torch.ones_like(cosine))


@pytest.mark.parametrize("variant", VARIANTS)
def test_evaluate_without_u_is_the_closed_loop(make_model, sample_x, variant):
    system = get_system("pendulum")
    model = make_model("pendulum", 2, torch.float64, variant=variant)
    x = sample_x(system, 300, 4)
    with torch.no_grad():
        closed = model.evaluate(x)
        explicit = model.evaluate(x, closed.u_star)
        torch.testing.assert_close(closed.f_star, explicit.f_star, rtol=1e-12, atol=1e-12)
        torch.testing.assert_close(model.closed_loop(x), closed.f_star)
        torch.testing.assert_close(closed.f_hat, model.f_hat(x, closed.u_star), rtol=1e-12, atol=1e-12)


def test_control_affine_structure(three_state_system, sample_x, sample_u):
    torch.manual_seed(0)
    config = ModelConfig(hidden_f=(16, 16), hidden_u=(8,), hidden_v=(16, 16), variant="control_affine")
    model = CoILSModel(three_state_system, config).double()
    assert not hasattr(model, "g_u") and not hasattr(model, "g_f")
    x = sample_x(three_state_system, 400, 0)
    u1, u2 = sample_u(three_state_system, 400, 1), sample_u(three_state_system, 400, 2)
    with torch.no_grad():
        # f_hat is affine in u: f_hat(x, a u1 + (1 - a) u2) = a f_hat(x, u1) + (1 - a) f_hat(x, u2)
        a = 0.3
        torch.testing.assert_close(model.f_hat(x, a * u1 + (1 - a) * u2),
                                   a * model.f_hat(x, u1) + (1 - a) * model.f_hat(x, u2))
        # bang-bang: u*_i = -sign((gradV^T f2_hat)_i) u_lim_i with f2_hat's columns recovered
        # as f_hat(x, e_i) - f_hat(x, 0)
        zero_u = torch.zeros(400, 2, dtype=torch.float64)
        columns = torch.stack([model.f_hat(x, torch.eye(2, dtype=torch.float64)[i].expand(400, 2))
                               - model.f_hat(x, zero_u) for i in range(2)], -1)
        gain = torch.einsum("bn,bnm->bm", model.grad_V(x), columns)
        expected = -torch.sign(gain) * torch.tensor([1.0, 2.0], dtype=torch.float64)
        assert torch.equal(model.u_star(x), expected)
        # f1_hat(0) = 0: f_hat(0, 0) = 0 (u*(0) = 0 because gradV(0) = 0)
        zero = torch.zeros(1, 3, dtype=torch.float64)
        assert torch.all(model.grad_V(zero) == 0)
        assert torch.all(model.u_star(zero) == 0)
        assert torch.all(model.f_hat(zero, torch.zeros(1, 2, dtype=torch.float64)).abs() <= 1e-12)


def test_config_resolution_and_validation():
    vdp, bike = get_system("vanderpol"), get_system("bicycle")
    model = CoILSModel(bike, ModelConfig(hidden_f=(4,), hidden_u=(4,), hidden_v=(4,)))
    assert model.config.alpha == bike.default_alpha
    assert model.config.beta == pytest.approx(5 / (0.4 * torch.pi))  # Table I: beta = 5 / u_lim
    model = CoILSModel(vdp, ModelConfig(alpha=5.0, beta=0.25, hidden_f=(4,), hidden_u=(4,),
                                        hidden_v=(4,)))
    assert (model.config.alpha, model.config.beta) == (5.0, 0.25)
    defaults = ModelConfig()
    assert (defaults.eps_pd, defaults.eps_proj, defaults.d, defaults.weight_decay) == (0.5, 1e-3, 0.005, 0)
    assert defaults.hidden_u == (50, 50) and defaults.hidden_v == (50, 50)
    for bad in [dict(variant="affine"), dict(eps_pd=0.0), dict(eps_proj=-1.0), dict(d=0.0)]:
        with pytest.raises(InputError):
            ModelConfig(**bad)


@pytest.mark.parametrize("variant,dtype", list(itertools.product(VARIANTS, DTYPES)))
def test_outputs_keep_dtype(make_model, sample_x, sample_u, variant, dtype):
    system = get_system("vanderpol")
    model = make_model("vanderpol", 0, dtype, variant=variant)
    ev = model.evaluate(sample_x(system, 10, 0, dtype), sample_u(system, 10, 0, dtype))
    for tensor in (ev.V, ev.grad_V, ev.u_star, ev.f_hat, ev.f_star):
        assert tensor.dtype == dtype


def test_empty_batch(make_model):
    model = make_model("vanderpol", 0, torch.float64)
    x, u = torch.zeros(0, 2, dtype=torch.float64), torch.zeros(0, 1, dtype=torch.float64)
    ev = model.evaluate(x, u)
    assert ev.V.shape == (0,) and ev.f_star.shape == (0, 2) and ev.u_star.shape == (0, 1)
