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

The paper specifies neither initialisation nor schedule, and trains with eq. (11) only; these
three choices are recorded in the checkpoint with the rest of the TrainConfig, and
``warm_start_steps = v_warmup_steps = v_live_weight = 0`` recovers plain training. ``epochs = 0``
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
from typing import Callable, Iterator

import numpy as np
import torch

from coils.closed_loop import closed_loop_metrics, linearization
from coils.config import ModelConfig, TrainConfig
from coils.data import Dataset
from coils.loss import coils_loss
from coils.model import CoILSModel
from coils.systems import System

Progress = Callable[[int, int, float], None]  # (epoch, epochs, mean training loss)

#: Intra-op threads used by :func:`fit` and :func:`train` (see module docstring).
TRAIN_THREADS = 1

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


def warm_start(model: CoILSModel, train: Dataset, config: TrainConfig,
               generator: torch.Generator) -> float:
    """Stage 1 of :func:`fit`, in place: a Lyapunov bowl for V and plain regression for f_hat.

    For ``config.warm_start_steps`` Adam steps (learning rate ``config.lr``) on mini-batches of
    ``train``, minimise ``mean (s(x) - c sum_i (x_i / h_i)^2)^2 + mean ||xdot - f_hat(x, u)||^2``
    with ``s(x) = g_V(x) - g_V(0)`` (after g_V's output ``10 tanh``), ``c =
    config.v_warm_start_scale`` and ``h_i = max(|x_lb_i|, |x_ub_i|)``. The two terms involve
    disjoint networks, so this is two independent fits; the controller network is not changed.
    Returns the final value of the objective.
    """
    x, u, xdot = train.tensors(next(model.parameters()).dtype)
    half = _half_widths(model.system, x.dtype)
    controller = list(model.g_u.parameters()) if hasattr(model, "g_u") else []
    optimizer = _adam(parameters_outside(model, controller), config.lr)
    batches = _batches(len(x), config.batch_size, generator)
    objective = float("nan")
    with frozen_parameters(controller):
        for _ in range(config.warm_start_steps):
            batch = next(batches)
            states = x[batch]
            bowl = config.v_warm_start_scale * ((states / half) ** 2).sum(-1)
            loss = (((_lyapunov_excess(model, states) - bowl) ** 2).mean()
                    + ((xdot[batch] - model.f_hat(states, u[batch])) ** 2).sum(-1).mean())
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            objective = loss.item()
    return objective


@dataclass(frozen=True)
class FitResult:
    """What :func:`fit` did: the mean training loss of every epoch of eq. (11), and whether the
    objective ran compiled by ``torch.compile`` (see :class:`TrainObjective`)."""

    history: tuple[float, ...]
    compiled: bool


def fit(model: CoILSModel, train: Dataset, config: TrainConfig,
        progress: Progress | None = None) -> FitResult:
    """Warm-start V, then minimise the kernel-weighted loss in place (module docstring)."""
    with _threads(TRAIN_THREADS):
        return _fit(model, train, config, progress)


def training_objective(model: CoILSModel, x: torch.Tensor, u: torch.Tensor, xdot: torch.Tensor,
                       half: torch.Tensor, config: TrainConfig) -> tuple[torch.Tensor, torch.Tensor]:
    """The loss of eq. (11) on a batch, and the objective minimised (plus the liveness term)."""
    loss, evaluation = coils_loss(model, x, u, xdot)
    if not config.v_live_weight:
        return loss, loss
    return loss, loss + config.v_live_weight * _liveness(evaluation.lyapunov_excess, x, half, config)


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
                 probe: tuple[torch.Tensor, torch.Tensor, torch.Tensor]) -> None:
        self.model, self.half, self.config = model, half, config
        self.function = training_objective
        self.compiled = False
        self.batch_size = probe[0].shape[0]
        if config.compile and steps >= COMPILE_MIN_STEPS:
            compiled = torch.compile(training_objective, options=dict(COMPILE_OPTIONS))
            try:
                compiled(model, *probe, half, config)[1].backward()
            except Exception as error:  # noqa: BLE001 - any compiler failure means: train eagerly
                warnings.warn(f"torch.compile failed ({type(error).__name__}: {str(error).splitlines()[0]}); "
                              "training without compilation", RuntimeWarning, stacklevel=3)
            else:
                self.function, self.compiled = compiled, True
            finally:
                model.zero_grad(set_to_none=False)  # in place: the gradients may be views (contiguous_parameters)

    def __call__(self, x: torch.Tensor, u: torch.Tensor, xdot: torch.Tensor
                 ) -> tuple[torch.Tensor, torch.Tensor]:
        function = self.function if x.shape[0] == self.batch_size else training_objective
        return function(self.model, x, u, xdot, self.half, self.config)


def _fit(model: CoILSModel, train: Dataset, config: TrainConfig,
         progress: Progress | None) -> FitResult:
    if config.epochs == 0:
        return FitResult((), False)
    generator = torch.Generator().manual_seed(config.seed)
    warm_start(model, train, config, generator)
    x, u, xdot = train.tensors(next(model.parameters()).dtype)
    columns = (x.shape[1], u.shape[1], xdot.shape[1])
    rows = torch.cat([x, u, xdot], 1)  # one gather per batch instead of three
    lyapunov = list(model.g_v.parameters())
    others = parameters_outside(model, lyapunov)
    steps_per_epoch = max(1, math.ceil(len(train) / config.batch_size))
    total, step, history = config.epochs * steps_per_epoch, 0, []
    probe = rows[:config.batch_size].split(columns, 1)
    with contiguous_parameters([others, lyapunov]) as leaves:
        optimizer = _adam([{"params": leaves[:1]}, {"params": leaves[1:]}], config.lr)
        others_group, lyapunov_group = optimizer.param_groups
        objective_of = TrainObjective(model, _half_widths(model.system, x.dtype), config, total, probe)
        for epoch in range(config.epochs):
            order = torch.randperm(len(train), generator=generator)
            running = torch.zeros((), dtype=torch.float64)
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
    return FitResult(tuple(history), objective_of.compiled)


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
                   "compiled": fitted.compiled}
    return TrainResult(model=model, metrics=metrics, loss_history=fitted.history)
