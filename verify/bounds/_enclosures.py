"""Rigorous enclosures of the CoILS model's parts and of the true f over boxes.

Each function maps a :class:`verify.arithmetic._interval.Jet` of the box variables to a Jet of the
quantity, so value, gradient (and Hessian where needed) are enclosed for every point of every
box. These are the building blocks of L_f, L_f*, M_r, delta and the grid check.

Non-smooth steps use Clarke generalised derivatives (Clarke 1983, Thm. 2.6.5: the mean-value
inclusion ``F(b) - F(a) in co dF([a, b]) (b - a)`` for Lipschitz F): ``ReLU'`` and the slope of
``max(q, eps_proj)`` are enclosed by ``[0, 1]`` on boxes where the argument crosses the kink.
Such Jets carry a first-order gradient only, valid for Lipschitz bounds and mean-value forms.
"""
from __future__ import annotations

from typing import Sequence

import numpy as np

from coils.systems import ELEMENTARY, System
from verify.arithmetic._centered import CenteredJet
from verify.arithmetic._extract import ModelSpec
from verify.arithmetic._interval import Interval, Jet, mlp_interval, mlp_jet

AnyJet = Jet | CenteredJet


def point_jet(points: np.ndarray, order: int = 1) -> AnyJet:
    """Jet of the identity over degenerate boxes ``[p, p]`` (rigorous point evaluation)."""
    points = np.asarray(points, dtype=np.float64)
    return Jet.variables(points, points, order)


def _each(jet: AnyJet, fn) -> AnyJet:
    """Apply a Jet step to a plain jet, or to both parts of a centred jet."""
    return jet.map(fn) if isinstance(jet, CenteredJet) else fn(jet)


def stack(jets: Sequence[AnyJet | Interval]) -> AnyJet | Interval:
    """Stack scalar components (B, 1) into one jet (or interval) of shape (B, k)."""
    if isinstance(jets[0], Interval):
        return Interval.concatenate(list(jets), axis=1)
    return type(jets[0]).stack(list(jets))


def first_order(jet: AnyJet | Interval) -> AnyJet | Interval:
    """Drop the Hessian (an interval of values has none)."""
    if isinstance(jet, Interval):
        return jet
    return jet.first_order() if isinstance(jet, CenteredJet) else Jet(jet.val, jet.grad)


def components(jet: Jet | Interval) -> list[Jet | Interval]:
    """The scalar components (B, 1) of a jet or of an interval of values (B, k)."""
    if isinstance(jet, Interval):
        return [jet[:, i:i + 1] for i in range(jet.shape[1])]
    return [jet.component(i) for i in range(jet.shape[1])]


def _mlp(spec, z: AnyJet | Interval) -> AnyJet | Interval:
    """A network over boxes: a jet in, a jet out; an interval of values in, values out."""
    return mlp_interval(spec, z) if isinstance(z, Interval) else mlp_jet(spec, z)


def _sum(jets: Sequence[Jet]) -> AnyJet:
    total = jets[0]
    for j in jets[1:]:
        total = total + j
    return total


def kink_slope(lo: np.ndarray, hi: np.ndarray, at: float) -> Interval:
    """Clarke derivative of ``max(z, at)`` over [lo, hi]: 1 above the kink, 0 below, [0, 1] across."""
    return Interval((lo > at).astype(float), (hi > at).astype(float))


def relu(jet: AnyJet | Interval) -> AnyJet | Interval:
    """``ReLU`` of a scalar-component jet (first order, Clarke slope on kink-crossing boxes)."""
    return floor(jet, 0.0)


def _floor_values(z: Interval, at: float) -> Interval:
    return Interval(np.maximum(z.lo, at), np.maximum(z.hi, at))


def _floor(jet: Jet, at: float) -> AnyJet:
    slope = kink_slope(jet.val.lo, jet.val.hi, at)
    return Jet(_floor_values(jet.val, at), slope[..., None] * jet.grad)


def floor(jet: AnyJet | Interval, at: float) -> AnyJet | Interval:
    """``max(z, at)`` of a jet (first order) or of values: the eps_proj floor of eq. (15)."""
    if isinstance(jet, Interval):
        return _floor_values(jet, at)
    return _each(jet, lambda j: _floor(j, at))


def _constant_output(spec, point: np.ndarray) -> Interval:
    """Rigorous enclosure of a network's output at one point (shape (1, out))."""
    return mlp_interval(spec, Interval(point[None, :]))


def lyapunov(spec: ModelSpec, x: AnyJet) -> AnyJet:
    """``V(x) = sigma(g_V(x) - g_V(0)) + eps_pd ||x||^2`` with ``g_V = 10 tanh(MLP)`` (Sec. III).

    Pass an order-2 jet of x to obtain gradV's enclosure with its Jacobian (the Hessian of V).
    """
    g = spec.v_scale * mlp_jet(spec.g_v, x).tanh()
    g0 = spec.v_scale * _constant_output(spec.g_v, np.zeros(spec.state_dim)).tanh()
    quadratic = _sum([xi.square() for xi in components(x)])
    return (g - g0).smooth_relu(spec.d) + spec.eps_pd * quadratic


def _gradient(v: Jet, n: int) -> AnyJet:
    if v.hess is None:
        raise ValueError("gradient() needs an order-2 jet of V")
    return Jet(v.grad[:, 0, :n], v.hess[:, 0, :n, :])


def gradient(v: AnyJet, n: int) -> AnyJet:
    """gradV with respect to the first ``n`` variables, as a jet (needs ``v`` of order 2)."""
    return _each(v, lambda j: _gradient(j, n))


def controller(spec: ModelSpec, x: AnyJet | Interval) -> AnyJet | Interval:
    """``u*(x) = diag(u_lim) tanh(g_u(x))`` (general variant; the bang-bang u* has no jet)."""
    if spec.g_u is None:
        raise ValueError("the control-affine variant's bang-bang u* is discontinuous: no enclosure of its slope")
    return _mlp(spec.g_u, x).tanh() * spec.u_lim


def _bang_bang_values(spec: ModelSpec, x: Interval, grad_v: Sequence[Interval]) -> Interval:
    """Values of the bang-bang ``u*_j = -sign((gradV^T F2(x))_j) u_lim_j`` (Appendix A).

    Where the enclosure of the gain contains 0 the value is only known to lie in [-u_lim, u_lim].
    """
    n, m = spec.state_dim, spec.control_dim
    matrix = components(mlp_interval(spec.g_f2, x))
    gains = [_sum([grad_v[i] * matrix[i * m + j] for i in range(n)]) for j in range(m)]
    u_lim = np.asarray(spec.u_lim, float).reshape(-1)
    lo = np.hstack([np.where(g.hi < 0, u_lim[j], -u_lim[j]) for j, g in enumerate(gains)])
    hi = np.hstack([np.where(g.lo > 0, -u_lim[j], u_lim[j]) for j, g in enumerate(gains)])
    return Interval(lo, hi)


def controller_bounds(spec: ModelSpec, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rigorous bounds of u* at points (B, n)."""
    if spec.g_u is None:
        values = np.broadcast_to(spec.u_lim, (len(points), spec.control_dim))
        return -values, values
    box = Interval(np.asarray(points, float))
    u = mlp_interval(spec.g_u, box).tanh() * spec.u_lim
    return u.lo, u.hi


def _u_star_at_origin(spec: ModelSpec) -> Interval:
    return mlp_interval(spec.g_u, Interval(np.zeros((1, spec.state_dim)))).tanh() * spec.u_lim


def nominal(spec: ModelSpec, x: AnyJet | Interval, u: AnyJet | Interval) -> AnyJet | Interval:
    """``f_hat(x, u) = g_f(x, u) - g_f(0, u*(0))``; control-affine: ``g_f1(x) - g_f1(0) + F2(x) u``."""
    n, m = spec.state_dim, spec.control_dim
    if spec.variant == "general":
        offset_input = Interval.concatenate([Interval(np.zeros((1, n))), _u_star_at_origin(spec)], axis=1)
        offset = mlp_interval(spec.g_f, offset_input)
        return _mlp(spec.g_f, stack([x, u])) - offset
    drift = _mlp(spec.g_f1, x) - _constant_output(spec.g_f1, np.zeros(n))
    matrix = components(_mlp(spec.g_f2, x))
    u_parts = components(u)
    rows = [_sum([matrix[i * m + j] * u_parts[j] for j in range(m)]) for i in range(n)]
    return drift + stack(rows)


def projection_scale(spec: ModelSpec, grad_v: list, v, f_closed: list) -> tuple:
    """``(w, q, s)`` of eq. (9) with the floor of eq. (15): the violation
    ``w = gradV^T f_hat(x, u*(x)) + alpha V``, ``q = ||gradV||^2`` and the scale
    ``s = ReLU(w) / max(q, eps_proj)`` of the correction, from scalar components."""
    violation = _sum([g * f for g, f in zip(grad_v, f_closed)]) + spec.alpha * v
    q = _sum([g.square() for g in grad_v])
    return violation, q, relu(violation) / floor(q, spec.eps_proj)


def _correct(spec: ModelSpec, grad_v: list, v, f_closed: list, f_u: list):
    """``f* = f_hat(x, u) - gradV ReLU(gradV^T f_hat(x, u*(x)) + alpha V) / max(||gradV||^2, eps_proj)``."""
    scale = projection_scale(spec, grad_v, v, f_closed)[2]
    return stack([f - g * scale for f, g in zip(f_u, grad_v)])


def projected(spec: ModelSpec, x2: AnyJet, u: AnyJet | None = None, v2: AnyJet | None = None) -> AnyJet:
    """f*(x, u) (eq. (9), floor eq. (15)); ``x2`` an order-2 jet of x, ``u`` a jet of u.

    ``f* = f_hat(x, u) - gradV ReLU(gradV^T f_hat(x, u*(x)) + alpha V) / max(||gradV||^2, eps_proj)``.
    ``u = None`` is the closed loop ``u = u*(x)``, where f_hat(x, u) is the f_hat(x, u*(x)) of
    the correction (computed once); ``v2`` is ``lyapunov(spec, x2)`` if the caller has it.
    """
    n = spec.state_dim
    v2 = lyapunov(spec, x2) if v2 is None else v2
    grad_v = components(gradient(v2, n))
    x1 = first_order(x2)
    f_closed = components(nominal(spec, x1, controller(spec, x1)))
    f_u = f_closed if u is None else components(nominal(spec, x1, first_order(u)))
    return _correct(spec, grad_v, first_order(v2), f_closed, f_u)


def projected_at_points(spec: ModelSpec, x: np.ndarray, u: np.ndarray) -> Interval:
    """Rigorous enclosure of the values f*(x_i, u_i) at points (eq. (9), floor eq. (15)).

    Values only, so gradV needs V's first-order jet alone and the rest is interval arithmetic on
    degenerate boxes: the width is rounding (about 1e-10). The bang-bang u* of the
    control-affine variant enters through :func:`_bang_bang_values`.
    """
    box = Interval(np.asarray(x, dtype=np.float64))
    v = lyapunov(spec, point_jet(box.lo, order=1))
    grad_v = [v.grad[:, 0, i:i + 1] for i in range(spec.state_dim)]
    u_closed = controller(spec, box) if spec.g_u is not None else _bang_bang_values(spec, box, grad_v)
    f_closed = components(nominal(spec, box, u_closed))
    f_u = components(nominal(spec, box, Interval(np.asarray(u, dtype=np.float64))))
    return _correct(spec, grad_v, v.val, f_closed, f_u)


def true_dynamics(system: System, x: AnyJet, u: AnyJet) -> AnyJet:
    """The true f over boxes, from the system's component form (the formula the certificate prints)."""
    if system.rhs is None:
        raise ValueError(f"system {system.name} has no component form: no sound bounds of f")
    return stack(list(system.rhs(components(x), components(u), ELEMENTARY, system.params)))


def variables(lo: np.ndarray, hi: np.ndarray, order: int = 1, centred: bool = True) -> AnyJet:
    """Identity jets over boxes (B, p); centred (mean-value refined) unless asked otherwise."""
    return (CenteredJet if centred else Jet).variables(lo, hi, order)


def split_variables(lo: np.ndarray, hi: np.ndarray, n: int, order: int = 1,
                    centred: bool = True) -> tuple[AnyJet, AnyJet]:
    """Jets of x and u over boxes of (x, u) (B, n + m): the first n variables are x."""
    z = variables(lo, hi, order, centred)
    parts = components(z)
    return stack(parts[:n]), stack(parts[n:])
