"""Training of a CoILS model on a dataset (paper Section III, loss eq. (11)).

Adam with a cosine learning-rate schedule and gradient-norm clipping (the paper clips but gives
no value), mini-batches drawn by a seeded permutation. Validation metrics are the residual
``||xdot - f*(x, u)||`` on held-out data: mean, 99th percentile and maximum.

**Keeping V alive.** ``V = sigma(s) + eps_pd ||x||^2`` with ``s(x) = g_V(x) - g_V(0)`` has no
gradient with respect to g_V wherever ``s(x) <= 0``: there V is the bare ``eps_pd ||x||^2``
("dead"), and nothing in eq. (11) can bring it back. Dead regions are fatal to the fit and to
the controller, because ``eps_pd ||x||^2`` cannot decrease along the closed loop where the
state velocity is orthogonal to x (zdot = 0 for Van der Pol, thetadot = 0 for the pendulum:
there Vdot = 0 > -alpha V), so the projection forces a residual of at least
``alpha V / ||gradV|| = alpha ||x|| / 2`` and u* gets no signal to move the state towards 0.
A random g_V is dead on a large part of X, and plain training leaves or makes dead regions
(measured: bench/RESULTS.md). Hence:

1. **warm start** (:func:`warm_start`, ``TrainConfig.warm_start_steps`` Adam steps): ``s(x)``
   is regressed onto the bowl ``v_warm_start_scale * sum_i (x_i / h_i)^2`` (h_i the half-size
   of X), so V starts alive on all of X, and f_hat onto the data by plain least squares, so the
   projection first acts on a meaningful model;
2. **ramp**: g_V's learning rate rises linearly from 0 over the first ``v_warmup_steps`` steps
   of eq. (11) while the other networks start at the full rate. Adam's first steps on a
   parameter are ``lr * sign(gradient)`` whatever the gradient's size, a large coherent change
   of all of g_V at once (measured: bench/RESULTS.md); during the ramp Adam's moment estimates
   accumulate;
3. **liveness term**: the training objective is eq. (11) plus ``v_live_weight * mean
   (relu(m q(x) - s(x)) / (m (q(x) + v_live_core)))^2`` on each batch, with ``q(x) = sum_i
   (x_i / h_i)^2`` and ``m = v_live_margin``. It is zero wherever ``s`` stays above a small
   bowl, and where it does not it pulls ``s`` back up, with a gradient that, unlike sigma's,
   does not vanish for ``s <= 0``. Dividing by ``m (q + v_live_core)`` makes the shortfall
   relative, so that V is kept alive also near the origin, where the absolute shortfall is of
   order q and was ignored (measured: bench/RESULTS.md). It adds the lower bound
   ``V(x) >= sigma(m q(x)) + eps_pd ||x||^2`` as a soft preference; it changes neither the
   model class nor what Theorem 1 guarantees. The recorded loss history is eq. (11) alone.

4. **local LQR** (``TrainConfig.local_lqr``, by default from 4 states on): eq. (11) charges the
   closed loop's linearization at the origin only ``O(||x||^2)`` and the projection does not
   act on it; with uniform samples, training left the origin of the cart-pole (4 states) and of
   the planar quadrotor (6) unstable (measured: bench/RESULTS.md). The data's local linear
   model and its LQR (:mod:`coils.lqr`) start the controller (the saturated LQR) and V (its
   Riccati form as the bowl), and three penalties of the training objective pull towards them:
   the controller towards the saturated LQR (:func:`lqr_imitation`), the data's linearization
   ``A + B du*/dx(0)`` towards a Hurwitz margin (:func:`linear_margin`), and V towards
   decreasing along the local linear model near the origin (:func:`local_decrease`, at states
   drawn once, or with ``TrainConfig.local_attack_steps`` redrawn every epoch and moved towards
   counterexamples by :func:`attacked_states`; off by default). They are preferences, not
   constraints: what the true closed loop does is measured after training and
   proven, or not, by coils-verify. Like the liveness term they shape training only.

The paper specifies neither initialisation nor schedule, and trains with eq. (11) only; these
choices are recorded in the checkpoint with the rest of the TrainConfig, and
``warm_start_steps = v_warmup_steps = v_live_weight = 0`` with ``local_lqr = "off"`` recovers plain training. ``epochs = 0``
skips all of it (the randomly initialised model is returned).

Training runs on one intra-op thread (:data:`TRAIN_THREADS`), restored afterwards. The networks
are small (at most 100 wide, batches of a few hundred rows), so a second thread gains little
even on an idle machine, while on a shared machine a contended OpenMP thread slows every
operation down by an order of magnitude (bench/train.py measures both). One thread also makes
results independent of the machine's core count.
"""
from __future__ import annotations

import contextlib
import math
import warnings
from dataclasses import dataclass, field
from typing import Callable, Iterator, NamedTuple

import numpy as np
import torch

from coils.closed_loop import closed_loop_metrics, linearization
from coils.config import LOCAL_INNER_RADIUS, ModelConfig, TrainConfig
from coils.data import Dataset
from coils.loss import coils_loss
from coils.lqr import LocalLQR, local_lqr
from coils.model import CoILSModel
from coils.systems import System

Progress = Callable[[int, int, float], None]  # (epoch, epochs, mean training loss)

#: Intra-op threads used by :func:`fit` and :func:`train` (see module docstring).
TRAIN_THREADS = 1

#: ``TrainConfig.local_lqr = "auto"`` starts from the local LQR from this many states on.
LQR_MIN_STATES = 4
#: Central-difference step of the controller's gain at the origin, in half-widths of X.
GAIN_STEP = 1e-3
#: Step of :func:`attacked_states` per axis, relative to the state's radius.
ATTACK_STEP = 0.05

#: Shortest run (optimizer steps) whose objective is compiled (:class:`TrainObjective`):
#: compilation costs a fixed time that only longer runs repay (measured: bench/RESULTS.md).
COMPILE_MIN_STEPS = 2000

#: TorchInductor options of the compiled objective. ``cpp.use_decompose_tanh`` writes tanh as
#: ``2 / (1 + exp(-2 z)) - 1`` (absolute error about 1e-7 in float32, like tanh's own rounding)
#: instead of Inductor's vectorised Sleef tanh, which is slower on this hardware (measured:
#: bench/RESULTS.md). The verifier never uses these rounded values: it bounds the exact tanh
#: of the saved weights.
COMPILE_OPTIONS = {"cpp.use_decompose_tanh": True}


@contextlib.contextmanager
def _threads(count: int | None):
    """Run the block with ``count`` torch intra-op threads (None: leave as is), then restore."""
    previous = torch.get_num_threads()
    if count is not None:
        torch.set_num_threads(count)
    try:
        yield
    finally:
        torch.set_num_threads(previous)


def _adam(parameters: list, lr: float) -> torch.optim.Optimizer:
    """Adam, fused into one kernel where this torch supports it on the parameters' device."""
    try:
        return torch.optim.Adam(parameters, lr=lr, fused=True)
    except (RuntimeError, ValueError, TypeError):
        return torch.optim.Adam(parameters, lr=lr, foreach=True)


@dataclass(frozen=True)
class TrainResult:
    """A trained model, its validation metrics and the per-epoch mean training loss."""

    model: CoILSModel
    metrics: dict
    loss_history: tuple[float, ...] = field(default_factory=tuple)


@torch.no_grad()
def residual_metrics(model: CoILSModel, data: Dataset, batch: int = 20_000) -> dict:
    """Mean, p99 and max of ``||xdot - f*(x, u)||`` over ``data`` (estimates of the fit)."""
    x, u, xdot = data.tensors(next(model.parameters()).dtype)
    norms = torch.cat([
        (xdot[i:i + batch] - model.f_star(x[i:i + batch], u[i:i + batch])).norm(dim=-1)
        for i in range(0, len(data), batch)
    ]).double().numpy()
    return {"residual_mean": float(norms.mean()), "residual_p99": float(np.quantile(norms, 0.99)),
            "residual_max": float(norms.max()), "n": int(len(data))}


def _learning_rate(config: TrainConfig, step: int, total: int) -> float:
    cosine = 0.5 * (1 + math.cos(math.pi * min(step / max(total, 1), 1.0)))
    return config.lr_final + (config.lr - config.lr_final) * cosine


def _batches(n: int, size: int, generator: torch.Generator) -> Iterator[torch.Tensor]:
    """Endless seeded mini-batches of indices, one permutation of range(n) after another."""
    while True:
        yield from torch.randperm(n, generator=generator).split(size)


def parameters_outside(model: torch.nn.Module, excluded: list[torch.nn.Parameter]) -> list[torch.nn.Parameter]:
    """``model``'s parameters, in order, except those in ``excluded``."""
    ids = {id(p) for p in excluded}
    return [p for p in model.parameters() if id(p) not in ids]


@contextlib.contextmanager
def frozen_parameters(parameters: list[torch.nn.Parameter], frozen: bool = True):
    """Exclude ``parameters`` from autograd (and so from Adam's step) while ``frozen``."""
    flags = [p.requires_grad for p in parameters]
    if frozen:
        for p in parameters:
            p.requires_grad_(False)
    try:
        yield
    finally:
        for p, flag in zip(parameters, flags):
            p.requires_grad_(flag)


@contextlib.contextmanager
def contiguous_parameters(groups: list[list[torch.nn.Parameter]]) -> Iterator[list[torch.nn.Parameter]]:
    """Store each group of parameters, and its gradients, in one flat tensor for the block.

    Inside the block every parameter is a view into its group's flat tensor
    (``torch.nn.utils.vector_to_parameters``) and its ``.grad`` a view into the group's flat
    gradient, into which backward passes accumulate in place (as DDP's
    ``gradient_as_bucket_view``); zero them with ``zero_grad(set_to_none=False)``. The yielded
    leaves, one per group, share these storages: given to Adam and to the clipping, they make one
    tensor per group instead of one per parameter, the same arithmetic with less overhead
    (measured: bench/RESULTS.md). Afterwards every parameter has storage of its own again and
    no gradient.
    """
    leaves = []
    for group in groups:
        flat = torch.nn.utils.parameters_to_vector(group).detach()
        gradient = torch.zeros_like(flat)
        torch.nn.utils.vector_to_parameters(flat, group)
        offset = 0
        for p in group:
            p.grad = gradient[offset:offset + p.numel()].view_as(p)
            offset += p.numel()
        leaf = torch.nn.Parameter(flat)
        leaf.grad = gradient
        leaves.append(leaf)
    try:
        yield leaves
    finally:
        for p in (p for group in groups for p in group):
            p.data, p.grad = p.data.clone(), None


def _half_widths(system: System, dtype: torch.dtype) -> torch.Tensor:
    """``h_i = max(|x_lb_i|, |x_ub_i|)``: the scale of each state component on X."""
    return torch.tensor([max(abs(lo), abs(hi)) for lo, hi in zip(system.x_lb, system.x_ub)],
                        dtype=dtype)


def _lyapunov_excess(model: CoILSModel, x: torch.Tensor) -> torch.Tensor:
    """``s(x) = g_V(x) - g_V(0)`` after g_V's output ``10 tanh`` (the argument of sigma in V)."""
    return model._lyapunov_terms(x)[0]


def _liveness(excess: torch.Tensor, x: torch.Tensor, half: torch.Tensor,
              config: TrainConfig) -> torch.Tensor:
    """``mean (relu(m q(x) - s(x)) / (m (q(x) + core)))^2`` for ``excess`` = s(x) at the states
    ``x``, ``q(x) = sum_i (x_i / h_i)^2``, ``m = config.v_live_margin``, ``core =
    config.v_live_core`` (without the division for core 0)."""
    bowl = ((x / half) ** 2).sum(-1)
    shortfall = torch.relu(config.v_live_margin * bowl - excess)
    if config.v_live_core:
        shortfall = shortfall / (config.v_live_margin * (bowl + config.v_live_core))
    return (shortfall ** 2).mean()


def uses_local_lqr(model: CoILSModel, config: TrainConfig) -> bool:
    """Whether training starts from the local LQR (``config.local_lqr``; the bang-bang controller
    of the control-affine variant has no gain to start from)."""
    if model.config.variant != "general" or config.local_lqr == "off":
        return False
    return config.local_lqr == "on" or model.state_dim >= LQR_MIN_STATES


def _lqr_bowl(lqr: LocalLQR, half: torch.Tensor) -> torch.Tensor:
    """The Riccati matrix scaled to the trace of today's bowl: ``P n / trace(P diag(h^2))``, so
    that ``x^T P x`` has the mean height of ``sum_i (x_i / h_i)^2`` over a box centred at 0."""
    p = torch.as_tensor(lqr.P, dtype=half.dtype)
    return p * len(half) / torch.trace(p * (half ** 2))


def warm_start(model: CoILSModel, train: Dataset, config: TrainConfig,
               generator: torch.Generator, lqr: LocalLQR | None = None) -> float:
    """Stage 1 of :func:`fit`, in place: a Lyapunov bowl for V and plain regression for f_hat.

    For ``config.warm_start_steps`` Adam steps (learning rate ``config.lr``) on mini-batches of
    ``train``, minimise ``mean (s(x) - c b(x))^2 + mean ||xdot - f_hat(x, u)||^2`` with ``s(x) =
    g_V(x) - g_V(0)`` (after g_V's output ``10 tanh``), ``c = config.v_warm_start_scale`` and the
    bowl ``b(x) = sum_i (x_i / h_i)^2``, ``h_i = max(|x_lb_i|, |x_ub_i|)``. The terms involve
    disjoint networks, so these are independent fits; the controller network is not changed.

    With ``lqr`` (the data's local LQR, :mod:`coils.lqr`) the bowl is its Riccati form ``x^T P x``
    scaled to the same trace (:func:`_lqr_bowl`), and the controller is fitted too, by
    ``mean ||g_u(x) - t(x)||^2`` with the target t of :func:`controller_target`: u* starts as
    the saturated LQR (the regression of f_hat then also reaches g_u, through f_hat's offset
    at ``(0, u*(0))``). Returns the final value of the objective.
    """
    x, u, xdot = train.tensors(next(model.parameters()).dtype)
    half = _half_widths(model.system, x.dtype)
    bowl_matrix = None if lqr is None else _lqr_bowl(lqr, half)
    controller = list(model.g_u.parameters()) if hasattr(model, "g_u") and lqr is None else []
    terms = None if lqr is None else LocalTerms.of(lqr, model.system, x.dtype)
    optimizer = _adam(parameters_outside(model, controller), config.lr)
    batches = _batches(len(x), config.batch_size, generator)
    objective = float("nan")
    with frozen_parameters(controller):
        for _ in range(config.warm_start_steps):
            batch = next(batches)
            states = x[batch]
            quadratic = (states / half) ** 2 if bowl_matrix is None else (states @ bowl_matrix) * states
            bowl = config.v_warm_start_scale * quadratic.sum(-1)
            loss = (((_lyapunov_excess(model, states) - bowl) ** 2).mean()
                    + ((xdot[batch] - model.f_hat(states, u[batch])) ** 2).sum(-1).mean())
            if terms is not None:
                loss = loss + ((model.g_u(states) - controller_target(terms, states)) ** 2).sum(-1).mean()
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            objective = loss.item()
    return objective


class LocalTerms(NamedTuple):
    """What training takes from the local LQR (:mod:`coils.lqr`), as tensors: the local linear
    model ``(A, B, c)``, the arguments of :func:`linear_margin` and :func:`local_decrease` (both
    ask for half the LQR's own rate of decrease, ``decay``) and the saturated LQR
    ``u_lim tanh(offset + gain x)``, which is ``u_eq + K x`` to first order at the origin (the
    controller's warm-start target, :func:`controller_target`, and what :func:`lqr_imitation`
    keeps it near)."""

    a: torch.Tensor
    b: torch.Tensor
    c: torch.Tensor
    cholesky_t: torch.Tensor
    cholesky_t_inv: torch.Tensor
    step: torch.Tensor
    decay: float
    offset: torch.Tensor
    gain: torch.Tensor

    @classmethod
    def of(cls, lqr: LocalLQR, system: System, dtype: torch.dtype) -> "LocalTerms":
        half = _half_widths(system, torch.float64)
        u_lim = torch.tensor(system.u_lim, dtype=torch.float64)
        ratio = torch.as_tensor(lqr.u_eq) / u_lim
        cholesky_t = torch.as_tensor(np.linalg.cholesky(lqr.P).T)
        values = (torch.as_tensor(lqr.A), torch.as_tensor(lqr.B), torch.as_tensor(lqr.c), cholesky_t,
                  torch.linalg.inv(cholesky_t), GAIN_STEP * half)
        return cls(*(v.to(dtype) for v in values), 0.5 * lqr.decay, torch.atanh(ratio).to(dtype),
                   (torch.as_tensor(lqr.K) / (u_lim * (1 - ratio ** 2)).unsqueeze(-1)).to(dtype))


def closed_loop_gain(model: CoILSModel, step: torch.Tensor) -> torch.Tensor:
    """``du*/dx`` at the origin (m, n) by central differences of width ``step`` (n,), a plain
    function of the parameters that one first-order backward pass differentiates."""
    offsets = torch.diag(step)
    values = model.u_star(torch.cat([offsets, -offsets]))
    return ((values[:len(step)] - values[len(step):]) / (2 * step).unsqueeze(-1)).T


def linear_margin(model: CoILSModel, terms: LocalTerms) -> torch.Tensor:
    """``relu(lambda_max(G + G^T) + decay)^2`` with ``G = L^T J L^-T``, ``J = A + B du*/dx(0)`` the
    closed loop of the data's local linear model under the model's controller (the gain by
    central differences of ``terms.step``) and ``P = L L^T`` the local LQR's Riccati matrix
    (:class:`LocalTerms`). ``G + G^T = L^-1 (J^T P + P J) L^-T``, so the term is zero exactly
    where ``d/dt x^T P x <= -decay x^T P x`` along J: the linearization at the origin is Hurwitz
    with that margin. Eq. (11) charges this linearization only ``O(||x||^2)``, and the projection
    of eq. (9) does not act on it (docs/design.md section 4.1)."""
    g = terms.cholesky_t @ (terms.a + terms.b @ closed_loop_gain(model, terms.step)) @ terms.cholesky_t_inv
    return torch.relu(torch.linalg.eigvalsh(g + g.T)[-1] + terms.decay) ** 2


def local_states(system: System, count: int, generator: torch.Generator, dtype: torch.dtype,
                 outer: float) -> torch.Tensor:
    """``count`` states ``h r w`` (h the half-widths of X) with w uniform on the unit sphere and r
    uniform on ``[LOCAL_INNER_RADIUS, outer]``: ellipsoidal shells scaled per axis, that contain
    the grid check's excluded ball (a Euclidean ball of radius 0.05 times the largest
    half-width) where X is a cube and straddle it otherwise; denser towards the origin than X's
    uniform samples, by ``r^(1-n)``."""
    directions = torch.randn(count, system.state_dim, generator=generator, dtype=torch.float64)
    inner = LOCAL_INNER_RADIUS
    radii = inner + (outer - inner) * torch.rand(count, 1, generator=generator, dtype=torch.float64)
    return (directions / directions.norm(dim=-1, keepdim=True) * radii * _half_widths(system, torch.float64)).to(dtype)


def local_decrease(model: CoILSModel, terms: LocalTerms, x: torch.Tensor) -> torch.Tensor:
    """``mean (relu(gradV(x)^T (A x + B u*(x) + c) + decay V(x)) / V(x))^2`` at states ``x`` near
    the origin (:func:`local_states`): the relative shortfall of V's decrease along the data's
    local linear model under the model's controller. :func:`linear_margin` makes that closed
    loop stable; this term makes V decrease along it where the grid check needs it, next to the
    excluded ball, which eq. (11) charges only ``O(||x||^2)``."""
    value, rate = _local_rate(model, terms, x)
    return (torch.relu(rate + terms.decay * value) / value).pow(2).mean()


def _local_rate(model: CoILSModel, terms: LocalTerms, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``V(x)`` and ``gradV(x)^T (A x + B u*(x) + c)``: V's rate along the local linear model."""
    value, grad = model.lyapunov(x)
    flow = x @ terms.a.T + model.u_star(x) @ terms.b.T + terms.c
    return value, (grad * flow).sum(-1)


def attacked_states(model: CoILSModel, terms: LocalTerms, x: torch.Tensor, steps: int,
                    outer: float) -> torch.Tensor:
    """``x`` moved by ``steps`` signed-gradient ascent steps of the relative shortfall
    ``(gradV^T (A x + B u*(x) + c) + decay V) / V`` of :func:`local_decrease`, each of
    :data:`ATTACK_STEP` times the state's radius per axis (in half-widths of X), and kept in the
    shells of :func:`local_states`: counterexamples along the data's local linear model, where
    V's decrease is thinnest (projected gradient ascent, as in adversarial training). The
    model's parameters get no gradient."""
    half = _half_widths(model.system, x.dtype)
    inner = LOCAL_INNER_RADIUS
    for _ in range(steps):
        x = x.detach().requires_grad_(True)
        value, rate = _local_rate(model, terms, x)
        (ascent,) = torch.autograd.grad(((rate + terms.decay * value) / value).sum(), x)
        scaled = x.detach() / half
        radius = scaled.norm(dim=-1, keepdim=True)
        moved = scaled + ATTACK_STEP * radius * ascent.sign()
        length = moved.norm(dim=-1, keepdim=True)
        x = moved / length * length.clamp(inner, outer) * half
    return x.detach()


def controller_target(terms: LocalTerms, x: torch.Tensor) -> torch.Tensor:
    """``offset + gain x``: the ``g_u(x)`` of the saturated LQR (:class:`LocalTerms`)."""
    return terms.offset + x @ terms.gain.T


def lqr_imitation(terms: LocalTerms, x: torch.Tensor, u_star: torch.Tensor, u_lim: torch.Tensor) -> torch.Tensor:
    """``mean ||(u*(x) - u_LQR(x)) / u_lim||^2`` at states ``x``, u_LQR the saturated LQR."""
    return ((u_star / u_lim - torch.tanh(controller_target(terms, x))) ** 2).sum(-1).mean()


@dataclass(frozen=True)
class FitResult:
    """What :func:`fit` did: the mean training loss of every epoch of eq. (11), whether the
    objective ran compiled by ``torch.compile`` (see :class:`TrainObjective`), and the local LQR
    training started from (:meth:`coils.lqr.LocalLQR.record`; None without)."""

    history: tuple[float, ...]
    compiled: bool
    local_lqr: dict | None


def fit(model: CoILSModel, train: Dataset, config: TrainConfig,
        progress: Progress | None = None) -> FitResult:
    """Warm-start V, then minimise the kernel-weighted loss in place (module docstring)."""
    with _threads(TRAIN_THREADS):
        return _fit(model, train, config, progress)


def training_objective(model: CoILSModel, x: torch.Tensor, u: torch.Tensor, xdot: torch.Tensor,
                       half: torch.Tensor, config: TrainConfig, local: LocalTerms | None = None,
                       near: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """The loss of eq. (11) on a batch, and the objective minimised: plus the liveness term and,
    with ``local``, the linearization's margin (:func:`linear_margin`), the imitation of the
    saturated LQR (:func:`lqr_imitation`) and V's decrease at the states ``near`` the origin
    (:func:`local_decrease`)."""
    loss, evaluation = coils_loss(model, x, u, xdot)
    objective = loss
    if config.v_live_weight:
        objective = objective + config.v_live_weight * _liveness(evaluation.lyapunov_excess, x, half, config)
    if local is not None:
        objective = (objective + config.local_weight * (linear_margin(model, local) + local_decrease(model, local, near))
                     + config.lqr_imitation * lqr_imitation(local, x, evaluation.u_star, model._u_lim(x)))
    return loss, objective


class TrainObjective:
    """:func:`training_objective`, compiled by ``torch.compile`` where that pays and works.

    Compiled (TorchInductor, with :data:`COMPILE_OPTIONS`) when ``config.compile`` and the run
    takes at least :data:`COMPILE_MIN_STEPS` steps: fusing the many small elementwise operations of the
    projection and of gradV halves the step time, but compilation itself takes seconds.
    gradV computed in the forward pass (:meth:`coils.networks.MLP.forward_with_gradient`) is
    what makes this possible at all: a double backward
    (``autograd.grad(create_graph=True)``) cannot be compiled. Before the first step the
    compiled objective and its backward pass run once on ``probe`` (gradients discarded,
    parameters unchanged); if that raises (no C++ compiler, an unsupported torch build) the
    failure is reported in a warning and training runs eagerly. Either way the result is
    recorded (``compiled``), since compiled and eager training round differently. Batches of
    another size than the probe's (the last one of an epoch when the batch size does not divide
    the data) run eagerly rather than trigger a second compilation.
    """

    def __init__(self, model: CoILSModel, half: torch.Tensor, config: TrainConfig, steps: int,
                 probe: tuple[torch.Tensor, ...], local: LocalTerms | None = None) -> None:
        self.model, self.half, self.config, self.local = model, half, config, local
        self.function = training_objective
        self.compiled = False
        self.batch_size = probe[0].shape[0]
        if config.compile and steps >= COMPILE_MIN_STEPS:
            compiled = torch.compile(training_objective, options=dict(COMPILE_OPTIONS))
            try:
                compiled(model, *probe[:3], half, config, local, *probe[3:])[1].backward()
            except Exception as error:  # noqa: BLE001 - any compiler failure means: train eagerly
                warnings.warn(f"torch.compile failed ({type(error).__name__}: {str(error).splitlines()[0]}); "
                              "training without compilation", RuntimeWarning, stacklevel=3)
            else:
                self.function, self.compiled = compiled, True
            finally:
                model.zero_grad(set_to_none=False)  # in place: the gradients may be views (contiguous_parameters)

    def __call__(self, x: torch.Tensor, u: torch.Tensor, xdot: torch.Tensor, *near: torch.Tensor
                 ) -> tuple[torch.Tensor, torch.Tensor]:
        """The objective on a batch (``near``: the batch's states of :func:`local_decrease`)."""
        function = self.function if x.shape[0] == self.batch_size else training_objective
        return function(self.model, x, u, xdot, self.half, self.config, self.local, *near)


def _fit(model: CoILSModel, train: Dataset, config: TrainConfig,
         progress: Progress | None) -> FitResult:
    if config.epochs == 0:
        return FitResult((), False, None)
    generator = torch.Generator().manual_seed(config.seed)
    if config.local_lqr == "on" and model.config.variant != "general":
        warnings.warn("local_lqr 'on' is ignored by the control-affine model: its bang-bang controller has no gain",
                      RuntimeWarning, stacklevel=3)
    lqr = local_lqr(train, model.system) if uses_local_lqr(model, config) else None
    if config.local_attack_steps and not uses_local_lqr(model, config):
        warnings.warn("local_attack_steps is ignored without the local LQR (local_lqr 'off', or 'auto' below "
                      f"{LQR_MIN_STATES} states, or the control-affine model)", RuntimeWarning, stacklevel=3)
    if uses_local_lqr(model, config) and lqr is None:
        warnings.warn("the data near the origin determine no stabilizing LQR gain (coils.lqr); training starts "
                      "without it", RuntimeWarning, stacklevel=3)
    warm_start(model, train, config, generator, lqr)
    x, u, xdot = train.tensors(next(model.parameters()).dtype)
    columns = (x.shape[1], u.shape[1], xdot.shape[1])
    parts, local = [x, u, xdot], None
    if lqr is not None:  # each sample gets a state near the origin (redrawn every epoch where attacked)
        local = LocalTerms.of(lqr, model.system, x.dtype)
        parts.append(local_states(model.system, len(x), generator, x.dtype, config.local_radius))
        columns += (x.shape[1],)
    rows = torch.cat(parts, 1)  # one gather per batch instead of three or four
    lyapunov = list(model.g_v.parameters())
    others = parameters_outside(model, lyapunov)
    steps_per_epoch = max(1, math.ceil(len(train) / config.batch_size))
    total, step, history = config.epochs * steps_per_epoch, 0, []
    probe = rows[:config.batch_size].split(columns, 1)
    with contiguous_parameters([others, lyapunov]) as leaves:
        optimizer = _adam([{"params": leaves[:1]}, {"params": leaves[1:]}], config.lr)
        others_group, lyapunov_group = optimizer.param_groups
        objective_of = TrainObjective(model, _half_widths(model.system, x.dtype), config, total, probe, local)
        for epoch in range(config.epochs):
            order = torch.randperm(len(train), generator=generator)
            running = torch.zeros((), dtype=torch.float64)
            if local is not None and config.local_attack_steps:  # fresh counterexamples every epoch
                fresh = local_states(model.system, len(x), generator, x.dtype, config.local_radius)
                rows[:, -x.shape[1]:] = attacked_states(model, local, fresh, config.local_attack_steps,
                                                        config.local_radius)
            for batch in order.split(config.batch_size):
                others_group["lr"] = _learning_rate(config, step, total)
                lyapunov_group["lr"] = others_group["lr"] * min(1.0, step / max(config.v_warmup_steps, 1))
                loss, objective = objective_of(*rows.index_select(0, batch).split(columns, 1))
                optimizer.zero_grad(set_to_none=False)
                objective.backward()
                torch.nn.utils.clip_grad_norm_(leaves, config.grad_clip, foreach=True)
                optimizer.step()
                running += loss.detach() * len(batch)
                step += 1
            history.append(running.item() / len(train))
            if progress is not None:
                progress(epoch + 1, config.epochs, history[-1])
    return FitResult(tuple(history), objective_of.compiled, None if lqr is None else lqr.record())


def train(system: System, dataset: Dataset, model_config: ModelConfig = ModelConfig(),
          train_config: TrainConfig = TrainConfig(), progress: Progress | None = None) -> TrainResult:
    """Build a model with seeded initialisation, fit it, and measure it on a held-out split.

    The metrics are the residual on the held-out split, the closed-loop metrics of
    :func:`coils.closed_loop.closed_loop_metrics` and the linearizations at the origin of
    :func:`coils.closed_loop.linearization` (with the training split's local linear model).
    ``train_config.epochs = 0`` returns the randomly initialised model (with its metrics).
    """
    torch.manual_seed(train_config.seed)
    model = CoILSModel(system, model_config)
    train_part, validation = dataset.split(train_config.val_fraction, train_config.seed)
    fitted = fit(model, train_part, train_config, progress)
    model.eval()
    with _threads(TRAIN_THREADS):
        metrics = {"validation": residual_metrics(model, validation),
                   "closed_loop": closed_loop_metrics(model),
                   "linearization": linearization(model, train_part),
                   "final_train_loss": fitted.history[-1] if fitted.history else None,
                   "compiled": fitted.compiled, "local_lqr": fitted.local_lqr}
    return TrainResult(model=model, metrics=metrics, loss_history=fitted.history)
