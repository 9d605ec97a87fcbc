"""Closed-form systems and hand-set CoILS models for the grid check's tests (tests/verify/test_grid.py)
and benchmark (bench/grid.py).

Every system is a user ``coils.System`` in component form, so verify bounds f soundly over
cells; every model starts from the all-zero CoILS model (g_V = g_u = g_f = 0), for which exactly
``V = eps_pd ||x||^2``, ``gradV = 2 eps_pd x`` and ``u* = 0`` (tests/verify/conftest.py), and then
sets a few weights by hand:

* ``linear_system``: ``xdot = [[-a, w], [-w, -a]] x``: ``Vdot = -2 a eps_pd ||x||^2``, so the
  region is limited by X alone (c -> eps_pd for X = [-1, 1]^2, the inscribed disc).
* ``bump_system``: ``xdot = -x + k sech^2(||x - c||^2 / r^2) e_1``. With V = eps_pd ||x||^2,
  ``Vdot / (2 eps_pd) = -||x||^2 + k x_1 sech^2(.)``, negative except in a disc of radius about
  ``1.15 r`` around c (for k = 2 and c = (0.5, 0)), where the bump pushes outward.
* ``core_system``: ``xdot = -x (1 - k sech^2(||x||^2 / r^2))``: ``Vdot > 0`` exactly on
  ``0 < ||x|| < r sqrt(acosh(sqrt(k)))`` and < 0 beyond; with k = 4, r = 0.015 that is
  ``||x|| < 0.0172``, inside an excluded ball of radius 0.02.
* ``saddle_system``: ``xdot = A x + B u`` with ``A = [[-1, a], [-a, 1]]`` (a saddle: det A < 0),
  ``B = e_2``, ``|u| <= 3``. ``stabilising_model`` sets ``g_u(x) = -tanh(tanh(x_2))``, so
  ``u* = -3 tanh(tanh(tanh(x_2)))`` and ``Vdot / (2 eps_pd) = -x_1^2 + x_2^2 - 3 x_2 tanh^3(x_2)``
  (tanh^3 the threefold composition): < 0 on X minus the origin (3 tanh^3(1) = 1.70 > 1).
  ``negate_last_layer`` flips u*: then Vdot > 0 near the x_2 axis arbitrarily close to the origin.
* ``shear_system``: ``xdot = [[-1, k], [0, -1]] x``: Hurwitz, but with V = eps_pd ||x||^2,
  ``Vdot / (2 eps_pd) = -x_1^2 + k x_1 x_2 - x_2^2 > 0`` on the cone where ``|x_1 x_2|`` is large
  (k > 2): the grid check is refuted, while a quadratic ``(x^T P x)`` of the Lyapunov equation
  proves an ellipsoid E around the origin in its region of attraction.
* ``fragile_system``: ``xdot = -x (1 - ||x||^2 / r^2)``: the origin is exponentially stable and
  its region of attraction is the open disc of radius r; beyond it trajectories diverge.
* ``random_cubic_system`` / ``random_model``: ``x_1' = -a_0 x_1 + s x_2 + c_0 x_1 x_2^2``,
  ``x_2' = -s x_1 + a_1 x_2 + c_1 x_1^2 x_2 + u`` with a linear-ish controller of gain k > a_1
  plus small random weights in g_u (zeroed at the origin) and a small random g_V.
"""
from __future__ import annotations

import numpy as np
import torch

import coils

TINY = dict(hidden_f=(8, 8), hidden_u=(8, 8), hidden_v=(8, 8))
EPS_PD = 0.5


def zero_model(system: coils.System, alpha: float = 2.0, eps_pd: float = EPS_PD) -> coils.CoILSModel:
    """float64 CoILS model with every parameter zero: V = eps_pd ||x||^2, u* = 0 exactly."""
    model = coils.CoILSModel(system, coils.ModelConfig(alpha=alpha, eps_pd=eps_pd, **TINY))
    with torch.no_grad():
        for parameter in model.parameters():
            parameter.zero_()
    return model.double()


def _box(half: float = 1.0) -> dict:
    return dict(x_lb=(-half, -half), x_ub=(half, half))


def linear_system(a: float = 1.0, w: float = 0.0, half: float = 1.0) -> coils.System:
    """``xdot = [[-a, w], [-w, -a]] x`` (u unused): V = eps_pd ||x||^2 decreases at rate 2a."""
    def rhs(x, u, m, p):
        return [-p["a"] * x[0] + p["w"] * x[1] + 0 * u[0], -p["w"] * x[0] - p["a"] * x[1]]

    return coils.System(name=f"linear_a{a:g}_w{w:g}", formula="xdot = [[-a, w], [-w, -a]] x", u_lim=(1.0,),
                        rhs=rhs, params={"a": a, "w": w}, **_box(half))


def shear_system(k: float = 4.0) -> coils.System:
    """``xdot = [[-1, k], [0, -1]] x`` (u unused): stable, and ``||x||^2`` increases on part of X."""
    def rhs(x, u, m, p):
        return [-x[0] + p["k"] * x[1] + 0 * u[0], -x[1]]

    return coils.System(name=f"shear_k{k:g}", formula="xdot = [[-1, k], [0, -1]] x", u_lim=(1.0,), rhs=rhs,
                        params={"k": k}, **_box())


def fragile_system(radius: float = 0.03) -> coils.System:
    """``xdot = -x (1 - ||x||^2 / r^2)`` (u unused): attracting only within radius r of the origin."""
    def rhs(x, u, m, p):
        shrink = 1.0 - (x[0] * x[0] + x[1] * x[1]) / (p["r"] * p["r"])
        return [-x[0] * shrink + 0 * u[0], -x[1] * shrink]

    return coils.System(name=f"fragile_r{radius:g}", formula="xdot = -x (1 - ||x||^2 / r^2)", u_lim=(1.0,), rhs=rhs,
                        params={"r": radius}, **_box())


def bump_system(centre=(0.5, 0.0), radius: float = 0.02, gain: float = 2.0) -> coils.System:
    """``xdot = -x + gain sech^2(||x - centre||^2 / radius^2) e_1`` (tanh-only, interval-boundable)."""
    def rhs(x, u, m, p):
        s = ((x[0] - p["c0"]) * (x[0] - p["c0"]) + (x[1] - p["c1"]) * (x[1] - p["c1"])) * (1.0 / p["r"] ** 2)
        t = m.tanh(s)
        return [-x[0] + p["k"] * (1 - t * t) + 0 * u[0], -x[1]]

    return coils.System(name="bump", formula="xdot = -x + k sech^2(||x - c||^2 / r^2) e_1", u_lim=(1.0,),
                        rhs=rhs, params={"c0": centre[0], "c1": centre[1], "r": radius, "k": gain}, **_box())


def bump_failing_point(system: coils.System) -> np.ndarray:
    """The point closest to the origin, on the ray through the bump's centre, where the true
    Vdot = 2 eps_pd x . f(x, 0) is >= 0 (found on a fine line, evaluated with the system's f)."""
    p = system.params
    centre = np.array([p["c0"], p["c1"]])
    norm = np.linalg.norm(centre)
    t = np.linspace(norm - 5 * p["r"], norm + 5 * p["r"], 100_001)
    x = torch.tensor(t[:, None] * (centre / norm)[None, :])
    with torch.no_grad():
        vdot = (x * system.f(x, torch.zeros(len(x), 1, dtype=x.dtype))).sum(-1).numpy()
    return x[np.flatnonzero(vdot >= 0)[0]].numpy()


def core_system(radius: float = 0.015, gain: float = 4.0) -> coils.System:
    """``xdot = -x (1 - gain sech^2(||x||^2 / radius^2))``: Vdot > 0 only near the origin."""
    def rhs(x, u, m, p):
        t = m.tanh((x[0] * x[0] + x[1] * x[1]) * (1.0 / p["r"] ** 2))
        push = 1 - p["k"] * (1 - t * t)
        return [-x[0] * push + 0 * u[0], -x[1] * push]

    return coils.System(name="core", formula="xdot = -x (1 - k sech^2(||x||^2 / r^2))", u_lim=(1.0,),
                        rhs=rhs, params={"r": radius, "k": gain}, **_box())


def core_positive_radius(system: coils.System) -> float:
    """Vdot > 0 exactly on 0 < ||x|| < r sqrt(acosh(sqrt(k)))."""
    return system.params["r"] * float(np.sqrt(np.arccosh(np.sqrt(system.params["k"]))))


def saddle_system(a: float = 0.5, u_lim: float = 3.0) -> coils.System:
    """``xdot = [[-1, a], [-a, 1]] x + [0, 1]^T u``: open-loop unstable (det = -1 + a^2 < 0)."""
    def rhs(x, u, m, p):
        return [-x[0] + p["a"] * x[1], -p["a"] * x[0] + x[1] + u[0]]

    return coils.System(name="saddle", formula="xdot = [[-1, a], [-a, 1]] x + [0, 1]^T u", u_lim=(u_lim,),
                        rhs=rhs, params={"a": a}, **_box())


def stabilising_model(system: coils.System) -> coils.CoILSModel:
    """Zero model with ``g_u(x) = -tanh(tanh(x_2))``, so u* = -u_lim tanh(tanh(tanh(x_2)))."""
    model = zero_model(system)
    with torch.no_grad():
        first, second, last = model.g_u.linears
        first.weight[0, 1] = 1.0
        second.weight[0, 0] = 1.0
        last.weight[0, 0] = -1.0
    return model


def negate_last_layer(model: coils.CoILSModel) -> coils.CoILSModel:
    """A copy of ``model`` with the last linear layer of g_u negated (u* flips sign)."""
    import copy

    flipped = copy.deepcopy(model)
    with torch.no_grad():
        flipped.g_u.linears[-1].weight.neg_()
        flipped.g_u.linears[-1].bias.neg_()
    return flipped


def random_cubic_system(seed: int, half: float = 1.5) -> coils.System:
    rng = np.random.default_rng(seed)
    p = dict(a0=rng.uniform(0.3, 1.5), s=rng.normal(0, 1), a1=rng.uniform(-0.5, 1.0),
             c0=rng.normal(0, 4), c1=rng.normal(0, 4))
    p["k"] = p["a1"] + rng.uniform(0.5, 2.0)

    def rhs(x, u, m, p):
        return [-p["a0"] * x[0] + p["s"] * x[1] + p["c0"] * x[0] * x[1] * x[1] + 0 * u[0],
                -p["s"] * x[0] + p["a1"] * x[1] + p["c1"] * x[0] * x[0] * x[1] + u[0]]

    return coils.System(name=f"cubic{seed}", formula="x1' = -a0 x1 + s x2 + c0 x1 x2^2; "
                        "x2' = -s x1 + a1 x2 + c1 x1^2 x2 + u", u_lim=(2.0,), rhs=rhs,
                        params={k: float(v) for k, v in p.items()}, **_box(half))


def random_model(system: coils.System, seed: int) -> coils.CoILSModel:
    """Small random g_V (output weights 1e-3) and g_u = hand-set gain k / u_lim on x_2 plus 0.1-scaled
    random weights, shifted so that g_u(0) = 0 (u*(0) = 0, the origin stays the equilibrium)."""
    model = zero_model(system)
    g = torch.Generator().manual_seed(seed)

    def randn(shape, scale):
        return scale * torch.randn(shape, generator=g, dtype=torch.float64)

    with torch.no_grad():
        for layer in model.g_v.linears:
            layer.weight.copy_(randn(layer.weight.shape, 1.0))
            layer.bias.copy_(randn(layer.bias.shape, 0.1))
        model.g_v.linears[-1].weight.mul_(1e-3)
        for layer in model.g_u.linears:
            layer.weight.copy_(randn(layer.weight.shape, 0.1))
            layer.bias.copy_(randn(layer.bias.shape, 0.05))
        first, second, last = model.g_u.linears
        first.weight[0, 1] += system.params["k"] / system.u_lim[0]
        second.weight[0, 0] += 1.0
        last.weight[0, 0] -= 1.0
        last.bias.sub_(model.g_u(torch.zeros(1, system.state_dim, dtype=torch.float64))[0])
    return model


def refuted_model(system: coils.System) -> coils.CoILSModel:
    """:func:`random_model` (seed 3) with its controller negated and g_V's output weights 0.3, not
    1e-3: V far from radial, and on ``random_cubic_system(3)`` the true Vdot >= 0 at points outside
    the excluded ball where V is below its values on the ball (a refuted grid check)."""
    model = negate_last_layer(random_model(system, seed=3))
    with torch.no_grad():
        model.g_v.linears[-1].weight.mul_(300.0)
    return model
