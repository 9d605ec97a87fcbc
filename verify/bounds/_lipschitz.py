"""Lipschitz constants on the domain: of the true f (L_f), of f* (L_f*), of u* (L_u).

Every bound is the maximum, over boxes covering the region, of an upper bound of the spectral
norm of the Jacobian enclosure on the box (mean-value refined interval jets; for f*, the
structured enclosure of verify/bounds/_projected.py; for the non-smooth ReLU and eps_proj floor
of f*, Clarke generalised Jacobians, Clarke 1983 Thm. 2.6.5). Since a
function whose (generalised) Jacobian norm is at most L on a convex set is L-Lipschitz there,
these are upper bounds of the joint Lipschitz constants in (x, u) (docs/design.md section 6). The
sampled maximum of the Jacobian norm at the box centres is reported beside each bound as a
lower estimate, so the looseness is visible.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np
import torch

from coils.errors import InputError
from coils.systems import System, xu_box
from verify.bounds import _enclosures as enc
from verify.arithmetic._extract import ModelSpec
from verify.bounds._domain_lipschitz import interval_spectral_norm_bound
from verify.bounds._torch_f import torch_f_at
from verify.bounds._projected import correction_jacobian, projected_jacobian_bound, projected_jacobian_norm
from verify.arithmetic._partition import Partition, meets_outside_ball, refine_max
from verify.certificate._numbers import said
from verify.certificate._result import Term

JacobianFn = Callable[[object, object], object]


@dataclass(frozen=True)
class LipschitzResult:
    """A Lipschitz bound, the sampled lower estimate, and the partition that produced them."""

    bound: Term
    sampled: Term
    partition: Partition | None


def _jacobian_norm_max(jacobian: Callable, lo, hi, *, order: int, relevant=None, settings,
                       max_boxes: int | None = None, deadline=None, progress=None) -> Partition:
    def bound(box_lo, box_hi):
        return interval_spectral_norm_bound(jacobian(enc.variables(box_lo, box_hi, order)).grad)

    def sample(points):
        grads = jacobian(enc.point_jet(points, order)).grad.mid
        return np.linalg.norm(grads, ord=2, axis=(-2, -1))

    return refine_max(bound, sample, lo, hi, relevant=relevant, rel_tol=settings.lipschitz_rel_tol,
                      max_boxes=max_boxes or settings.max_boxes, deadline=deadline, progress=progress)


_JETS_METHOD = "mean-value refined jets"
_FSTAR_BATCH = 128  # boxes halved per round of the L_f* branch and bound: a few thousand in all
_FSTAR_METHOD = ("Taylor model or centred jets of g_f's Jacobian minus the Clarke Jacobian enclosure of the "
                 "projection's correction on the box's x-part")


def _result(partition: Partition, mask, what: str, how: str = _JETS_METHOD) -> LipschitzResult:
    status = "converged" if partition.converged else ("time budget spent" if partition.out_of_time else "box budget spent")
    method = (f"max over {len(partition.lo)} boxes of the spectral-norm bound of the interval Jacobian of {what} "
              f"({how}, branch and bound, {status})")
    return LipschitzResult(Term(partition.upper_bound(mask), "upper_bound", method),
                           Term(partition.lower_estimate(mask), "estimate",
                                "largest Jacobian norm sampled at box centres (a lower estimate)"),
                           partition)


def _true_dynamics_of(system: System) -> JacobianFn:
    """The true f as a function of a jet of z = (x, u)."""
    n = system.state_dim

    def jacobian(z):
        x, u = enc.stack(enc.components(z)[:n]), enc.stack(enc.components(z)[n:])
        return enc.true_dynamics(system, x, u)

    return jacobian


def true_system_lipschitz(system: System, settings, deadline=None, progress=None) -> LipschitzResult:
    """L_f on X x U: sound for systems in component form, else the user's assumption or an estimate.

    Without a component form, the largest Jacobian norm of ``torch_f`` at random points of X x U
    (:func:`sampled_jacobian_norm`) stands beside the stated bound: an estimate from below, so a
    stated L_f under it is visibly wrong."""
    if system.rhs is None:
        sampled = sampled_jacobian_norm(system, settings.samples, settings.seed)
        if system.lipschitz_bound is not None:
            return LipschitzResult(Term(system.lipschitz_bound, "assumption", "stated by the user's system file"),
                                   sampled, None)
        return LipschitzResult(Term(None, "estimate", "no component form and no stated bound: L_f unknown"),
                               sampled, None)
    lo, hi = xu_box(system)
    partition = _jacobian_norm_max(_true_dynamics_of(system), lo, hi, order=1, settings=settings, deadline=deadline,
                                   progress=progress)
    return _result(partition, None, "the true f over X x U")


def sample_points(system: System, count: int, seed: int) -> np.ndarray:
    """``count`` uniform random points of X x U (seeded)."""
    lo, hi = xu_box(system)
    return np.random.default_rng(seed).uniform(lo, hi, size=(count, len(lo)))


def jacobian_norms(system: System, points: np.ndarray) -> np.ndarray | str:
    """The spectral norm of the Jacobian of ``system.torch_f`` in (x, u) at each of ``points``
    (B, n + m), by autograd (in float64, or float32 where torch_f computes only in it:
    :func:`verify.bounds._torch_f.torch_f_at`), NaN where it is not finite; or why there is none
    (no torch_f, or one autograd cannot follow)."""
    if system.torch_f is None:
        return "the system has no function of f to differentiate"
    n = system.state_dim
    try:
        z, xdot = torch_f_at(system, points, grad=True)
        rows = [torch.autograd.grad(xdot[:, i].sum(), z, retain_graph=i < n - 1)[0] for i in range(n)]
        jacobian = torch.stack(rows, dim=1).to(torch.float64)  # samples are independent: row i of each
    except Exception as exc:  # noqa: BLE001 - a user's function; autograd may fail on it in any way
        return f"torch_f is not differentiable by autograd ({type(exc).__name__})"
    finite = torch.isfinite(jacobian).all(dim=(1, 2))
    norms = torch.full((len(points),), float("nan"), dtype=torch.float64)
    norms[finite] = torch.linalg.matrix_norm(jacobian[finite], ord=2)
    if not finite.any():
        return "torch_f's Jacobian by autograd is not finite at any point"
    return norms.numpy()  # NaN where the Jacobian is not finite: no estimate there


def sampled_jacobian_norm(system: System, count: int, seed: int) -> Term:
    """The largest spectral norm of the Jacobian of ``system.torch_f`` in (x, u), by autograd in
    float64, at ``count`` uniform random points of X x U (seeded): an estimate, below L_f."""
    norms = jacobian_norms(system, sample_points(system, count, seed))
    if isinstance(norms, str):
        return Term(None, "estimate", f"not sampled: {norms}")
    return Term(float(np.nanmax(norms)), "estimate",
                f"largest Jacobian norm of torch_f by autograd at {count} random points of X x U (seed {seed})")


def true_lipschitz_on_boxes(system: System):
    """``(lo, hi) -> L_f`` on each box of (x, u) (B,): the spectral-norm bound of the interval
    Jacobian of the true f there, from its formula; where f has none, the user's stated
    ``local_lipschitz`` (an assumption; its values checked to be finite and >= 0), or None.
    Near the origin it is far below the global L_f (the bicycle's 1 / (1 - d_e)^2 peaks at the
    edge of X)."""
    if system.rhs is None:
        return None if system.local_lipschitz is None else _checked(system.local_lipschitz, *xu_box(system))
    jacobian = _true_dynamics_of(system)
    return lambda lo, hi: interval_spectral_norm_bound(jacobian(enc.variables(lo, hi, 1, centred=False)).grad)


def _checked(stated, box_lo: np.ndarray, box_hi: np.ndarray):
    """The user's per-box bound, asked on each box's part within X x U (``box_lo``, ``box_hi``:
    the stated bound is about X x U, where the segments between samples and cells lie; an
    enclosure of u* may overhang U by a rounding), and refused (one clear error) where it is not
    one finite bound >= 0 per box, or where it raises."""
    def bound(lo, hi):
        try:
            values = np.asarray(stated(np.clip(lo, box_lo, box_hi), np.clip(hi, box_lo, box_hi)),
                                dtype=np.float64).reshape(-1)
        except Exception as exc:  # noqa: BLE001 - a user's function may raise anything
            raise InputError(f"the system's local_lipschitz(lo, hi) failed on {len(lo)} boxes "
                             f"({type(exc).__name__}: {' '.join(str(exc).split())[:120]})") from None
        if values.shape != (len(lo),) or not np.all(np.isfinite(values) & (values >= 0)):
            raise InputError("the system's local_lipschitz(lo, hi) must return one finite bound >= 0 per box")
        return values
    return bound


def projected_model_lipschitz(spec: ModelSpec, system: System, inner_radius: float, settings,
                              deadline=None, progress=None) -> LipschitzResult:
    """L_f* on {x in X : ||x|| >= inner_radius} x U (Theorem 2 needs inner_radius = r - delta).

    Each box's bound is :func:`verify.bounds._projected.projected_jacobian_bound`: g_f's
    Jacobian over the box minus the enclosure of the correction's Jacobian on the box's x-part;
    it also names the side to halve. The initial grid does not split U (the correction does not
    depend on u), and the box budget is ``settings.fstar_max_boxes``.
    """
    if not spec.continuous_controller:
        return LipschitzResult(Term(None, "estimate", "not applicable: the bang-bang controller is discontinuous"),
                               Term(None, "estimate", "not applicable"), None)
    n = spec.state_dim
    lo, hi = xu_box(system)
    x_scale = hi[:n] - lo[:n]
    relevant = lambda a, b: meets_outside_ball(a, b, n, inner_radius)
    partition = refine_max(lambda a, b: projected_jacobian_bound(spec, a, b, x_scale),
                           lambda points: projected_jacobian_norm(spec, points), lo, hi,
                           splits=(8,) * n + (1,) * (len(lo) - n), batch=_FSTAR_BATCH, relevant=relevant,
                           rel_tol=settings.lipschitz_rel_tol, max_boxes=settings.fstar_max_boxes, deadline=deadline,
                           progress=progress)
    mask = relevant(partition.lo, partition.hi)
    result = _result(partition, mask, f"f* over {{||x|| >= {said(inner_radius, 'exact')}}} x U", _FSTAR_METHOD)
    if partition.converged or not mask.any():
        return result
    return LipschitzResult(Term(result.bound.value, result.bound.kind,
                                result.bound.method + "; " + _worst_box(spec, partition, mask)),
                           result.sampled, partition)


def _worst_box(spec: ModelSpec, partition: Partition, mask: np.ndarray) -> str:
    """Where an unconverged L_f* bound is attained, and whether the projection is decided there."""
    n = spec.state_dim
    k = np.flatnonzero(mask)[np.argmax(partition.upper[mask])]
    w = correction_jacobian(spec, partition.lo[k:k + 1, :n], partition.hi[k:k + 1, :n])[1]
    state = ("inactive (f* = f_hat)" if w.hi[0] < 0 else "active" if w.lo[0] > 0 else
             "undecided (the enclosure of gradV^T f_hat + alpha V contains 0: both sides' Jacobians are hulled)")
    centre = ", ".join(said(v, "estimate") for v in 0.5 * (partition.lo[k, :n] + partition.hi[k, :n]))
    width = ", ".join(said(v, "estimate") for v in partition.hi[k, :n] - partition.lo[k, :n])
    return (f"the largest box bound is on x in a box centred at about ({centre}) of sides about ({width}), where the "
            f"projection is {state}")


def controller_lipschitz(spec: ModelSpec, system: System, settings, deadline=None) -> LipschitzResult:
    """L_u, the Lipschitz constant of u* on X (enters the delta bound)."""
    if not spec.continuous_controller:
        return LipschitzResult(Term(None, "estimate", "not applicable: the bang-bang controller is discontinuous"),
                               Term(None, "estimate", "not applicable"), None)
    partition = _jacobian_norm_max(lambda x: enc.controller(spec, x), np.asarray(system.x_lb),
                                   np.asarray(system.x_ub), order=1, settings=settings, deadline=deadline)
    return _result(partition, None, "u* over X")
