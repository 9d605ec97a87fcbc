"""The Jacobian bound of the projected model f* (verify/bounds/_projected.py), against autograd.

On boxes where the projection is provably inactive (w < 0: f* = f_hat), provably active
(w > 0) and straddling the ReLU's kink, on two random models: one whose projection is active
almost everywhere (untrained), one with a strongly stable f_hat (a linear -3 x added to the
random g_f) so that all three kinds of boxes occur.

* Every box's bound is at least the autograd Jacobian norm of f* at random points and a corner
  of the box, and at least the Lipschitz quotients ||f*(z) - f*(z')|| / ||z - z'|| of pairs of
  points of the box (finite differences: no Jacobian needed where f* has kinks).
* The enclosure of the correction's Jacobian contains the autograd Jacobian of
  f_hat(x, u) - f*(x, u).
* Where the projection is provably inactive, the correction's enclosure is exactly 0 and the
  bound is at most the network bound of g_f alone.
* The bound is never above the previous one (the spectral-norm bound of the interval Jacobian
  of f* from centred order-2 jets) on the same box.
"""
from __future__ import annotations

import numpy as np
import pytest
import torch

import coils
from autograd_reference import value_and_jacobian
from verify.arithmetic._extract import model_spec
from verify.bounds import _enclosures as enc
from verify.bounds._domain_lipschitz import interval_spectral_norm_bound, taylor_jacobian_norm_bound
from coils.systems import xu_box
from verify.bounds._projected import correction_jacobian, projected_jacobian_bound, projected_jacobian_norm

KINDS = ("inactive", "straddling", "active")


def _random_model(stable: bool):
    torch.manual_seed(3)
    system = coils.get_system("vanderpol")
    model = coils.CoILSModel(system, coils.ModelConfig(hidden_f=(8, 8), hidden_u=(8, 8), hidden_v=(8, 8))).double()
    if stable:  # g_f's units 0 and 1 carry tanh(tanh(0.1 x_i)) ~ 0.1 x_i, read out as -3 x
        first, second, last = model.g_f.linears
        with torch.no_grad():
            for layer in (first, second, last):
                layer.weight[:2] = 0.0
                layer.bias[:2] = 0.0
            second.weight[:, :2] = 0.0
            last.weight[:, :2] = 0.0
            first.weight[0, 0] = first.weight[1, 1] = 0.1
            second.weight[0, 0] = second.weight[1, 1] = 1.0
            last.weight *= 0.3
            last.weight[0, 0] = last.weight[1, 1] = -30.0
    return system, model, model_spec(model)


@pytest.fixture(scope="module", params=[False, True], ids=["active", "stable"])
def model(request):
    return _random_model(request.param)


def _boxes(system, count, width, seed):
    """Random boxes of (x, u) inside X x U, sides ``width`` times those of X x U."""
    lo, hi = xu_box(system)
    rng = np.random.default_rng(seed)
    centre = lo + (hi - lo) * rng.random((count, lo.size))
    half = 0.5 * width * (hi - lo)
    return np.maximum(centre - half, lo), np.minimum(centre + half, hi)


def _kind(spec, lo, hi):
    """inactive / straddling / active per box, from the enclosure of w over its x-part."""
    n = spec.state_dim
    x2 = enc.variables(lo[:, :n], hi[:, :n], 2)
    v2 = enc.lyapunov(spec, x2)
    x1 = enc.first_order(x2)
    w = enc.projection_scale(spec, enc.components(enc.gradient(v2, n)), enc.first_order(v2),
                             enc.components(enc.nominal(spec, x1, enc.controller(spec, x1))))[0].val[:, 0]
    return np.where(w.hi < 0, 0, np.where(w.lo > 0, 2, 1))


def _points(lo, hi, per_box, seed, corner=True):
    rng = np.random.default_rng(seed)
    t = rng.random((len(lo), per_box, lo.shape[1]))
    if corner:
        t[:, 0] = rng.integers(0, 2, t[:, 0].shape)
    return lo[:, None] + t * (hi - lo)[:, None]


def _cases(system, spec):
    """Boxes of three sizes with their kinds; every kind that occurs is returned."""
    lo, hi = zip(*(_boxes(system, 150, w, k) for k, w in enumerate((0.2, 0.05, 0.01))))
    lo, hi = np.vstack(lo), np.vstack(hi)
    return lo, hi, _kind(spec, lo, hi)


@pytest.fixture(scope="module")
def cases(model):
    system, _, spec = model
    return _cases(system, spec)


def test_all_three_kinds_of_box_occur():
    kinds = set()
    for stable in (False, True):
        system, _, spec = _random_model(stable)
        kinds |= set(_cases(system, spec)[2].tolist())
    assert kinds == {0, 1, 2}, f"kinds of box covered: {[KINDS[k] for k in sorted(kinds)]}"


def test_bound_is_above_autograd_jacobian_norms(model, cases):
    system, torch_model, spec = model
    lo, hi, kind = cases
    upper, axis = projected_jacobian_bound(spec, lo, hi, np.ones(spec.state_dim))
    assert np.all((axis >= 0) & (axis < lo.shape[1]))
    pts = _points(lo, hi, 6, 0)
    flat = pts.reshape(-1, lo.shape[1])
    n = spec.state_dim
    norms = np.linalg.norm(value_and_jacobian(torch_model.f_star, [flat[:, :n], flat[:, n:]])[1], 2,
                           axis=(-2, -1)).reshape(len(lo), -1)
    for k in set(kind.tolist()):
        sel = kind == k
        bad = norms[sel].max(1) > upper[sel] * (1 + 1e-10)
        assert not bad.any(), f"{KINDS[k]} boxes: sampled norm above the bound"
    # the float estimate beside the bound is the autograd norm
    assert np.allclose(projected_jacobian_norm(spec, flat), norms.reshape(-1), rtol=1e-9, atol=1e-9)
    # not vacuous: on the smallest boxes the bound is close to the sampled norms
    small = slice(300, 450)
    assert np.median(norms[small].max(1) / upper[small]) > 0.5


def test_bound_is_above_lipschitz_quotients(model, cases):
    system, torch_model, spec = model
    lo, hi, _ = cases
    upper, _ = projected_jacobian_bound(spec, lo, hi, np.ones(spec.state_dim))
    a, b = _points(lo, hi, 4, 1), _points(lo, hi, 4, 2, corner=False)
    n = spec.state_dim
    with torch.no_grad():
        fa, fb = (torch_model.f_star(torch.tensor(p.reshape(-1, lo.shape[1])[:, :n]),
                                     torch.tensor(p.reshape(-1, lo.shape[1])[:, n:])).numpy() for p in (a, b))
    quotient = np.linalg.norm(fa - fb, axis=1) / np.linalg.norm((a - b).reshape(-1, lo.shape[1]), axis=1)
    assert np.all(quotient.reshape(len(lo), -1).max(1) <= upper * (1 + 1e-8) + 1e-9)


def test_correction_enclosure_contains_the_autograd_jacobian(model, cases):
    system, torch_model, spec = model
    lo, hi, kind = cases
    n = spec.state_dim
    enclosure, w = correction_jacobian(spec, lo[:, :n], hi[:, :n])
    assert np.array_equal(np.where(w.hi < 0, 0, np.where(w.lo > 0, 2, 1)), kind)
    if (kind == 0).any():
        assert np.all(enclosure.lo[kind == 0] == 0) and np.all(enclosure.hi[kind == 0] == 0)
    pts = _points(lo, hi, 4, 3)
    flat = pts.reshape(-1, lo.shape[1])
    gap = lambda x, u: torch_model.f_hat(x, u) - torch_model.f_star(x, u)
    jac = value_and_jacobian(gap, [flat[:, :n], flat[:, n:]])[1].reshape(len(lo), 4, n, -1)
    tol = 1e-9 * (1 + np.abs(jac[..., :n]))
    assert np.all(jac[..., :n] >= enclosure.lo[:, None] - tol) and np.all(jac[..., :n] <= enclosure.hi[:, None] + tol)
    assert np.all(np.abs(jac[..., n:]) <= 1e-12)  # the correction does not depend on u


def test_inactive_boxes_get_at_most_the_network_bound_of_g_f():
    """On every provably inactive box of both random models (there are some: the kinds test)."""
    checked = 0
    for stable in (False, True):
        system, _, spec = _random_model(stable)
        lo, hi, kind = _cases(system, spec)
        inactive = kind == 0
        if inactive.any():
            upper, _ = projected_jacobian_bound(spec, lo[inactive], hi[inactive], np.ones(spec.state_dim))
            assert np.all(upper <= taylor_jacobian_norm_bound(spec.g_f, lo[inactive], hi[inactive]))
            checked += int(inactive.sum())
    assert checked > 0


def test_bound_is_not_above_the_interval_jet_bound(model, cases):
    """The previous per-box bound: the interval Jacobian of f* from centred order-2 jets."""
    _, _, spec = model
    lo, hi, _ = cases
    n = spec.state_dim
    upper, _ = projected_jacobian_bound(spec, lo, hi, np.ones(n))
    parts = enc.components(enc.variables(lo, hi, 2))
    previous = interval_spectral_norm_bound(enc.projected(spec, enc.stack(parts[:n]), enc.stack(parts[n:])).grad)
    assert np.all(upper <= previous)


def test_an_unconverged_bound_says_where_it_is_attained(model):
    from verify._settings import VerifySettings
    from verify.bounds._lipschitz import projected_model_lipschitz

    system, _, spec = model
    result = projected_model_lipschitz(spec, system, 0.1, VerifySettings(fstar_max_boxes=256))
    assert not result.partition.converged
    assert result.bound.value >= result.sampled.value
    assert "the largest box bound is on x in a box centred at" in result.bound.method
    assert any(state in result.bound.method for state in ("inactive", "active", "undecided"))
