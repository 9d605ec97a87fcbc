"""Reshaping V: fine-tune g_V alone so that a larger sublevel set of V is a certifiable region.

The region the grid check certifies is the largest ``{V <= c}`` inside X on which the true V
decreases (paper Section IV, docs/design.md section 6). Training fits the dynamics and leaves the shape of
V free: a trained V often decreases along the true closed loop almost everywhere, but its level
sets are stretched, so the largest one inside X is small (measured: bench/RESULTS.md). With
the controller g_u and the nominal model g_f frozen -- so the true closed loop ``f(x, u*(x))``
does not change -- this fine-tunes g_V on

``L = w_fit l_11 / l_11(start) + w (D_true + D_nominal) - A``:

* ``l_11``: the loss of eq. (11) on a mini-batch of the data (``coils.loss.coils_loss``),
  relative to its value before reshaping (so the weight means the same for every system's
  scale of residuals): f* must still fit the data;
* ``D_true = mean relu(gradV(x_i)^T xdot_i / (V(x_i) + v_floor) + m alpha)^2`` (m = 1/2) over closed-loop
  samples ``(x_i, u*(x_i), xdot_i)`` with ``||x_i||`` beyond half the excluded radius: the true
  decrease, with margin, measured in the data (relative to V, so that the small values near the
  origin count);
* ``D_nominal``: the same with ``f_hat(x, u*(x))`` at fresh uniform states of X (no labels) and
  m = 1: V stays a Lyapunov function of the nominal closed loop at the model's rate, so
  the projection stays inactive (f* = f_hat, the fit is kept) and the decrease holds between
  the samples;
* ``A = mean sigmoid((c - V(x)) / (tau c))`` at fresh uniform states: a smooth share of X inside
  ``{V <= c}``, where ``c`` is a soft minimum of V over fresh states on the boundary of X, the
  level at which a sublevel set first touches that boundary.

Nothing here is a certificate: the reshaped model is verified like any other, and
``workflows.refine._refine`` keeps it only if its certificate is better.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import torch

from coils.data import Dataset
from coils.loss import coils_loss
from coils.model import CoILSModel
from coils.train import frozen_parameters, parameters_outside


@dataclass(frozen=True)
class ReshapeConfig:
    """Settings of :func:`reshape_lyapunov` (see the module docstring for the loss).

    ``nominal_margin = 1`` keeps the projection inactive on the nominal closed loop (f* = f_hat,
    so the fit is kept), and ``D_nominal`` keeps the decrease between the samples. Nothing here
    is a certificate: the reshaped model is verified like any other (measured:
    bench/RESULTS.md).
    """

    steps: int = 1000
    lr: float = 3e-4
    true_margin: float = 0.5     # D_true asks Vdot <= -true_margin alpha V of the true closed loop
    nominal_margin: float = 1.0  # D_nominal asks it of the nominal one: at 1 the projection stays off
    fit_weight: float = 1.0      # weight of l_11 divided by its value at the start
    states: int = 4000           # fresh uniform states per step (a quarter as many on the boundary)
    data_batch: int = 1000       # mini-batch of the data for the loss of eq. (11)
    decrease_weight: float = 10.0
    v_floor: float = 1e-4
    area_temperature: float = 0.1
    boundary_temperature: float = 0.05
    seed: int = 0


def boundary_states(lower: torch.Tensor, upper: torch.Tensor, n: int,
                    generator: torch.Generator) -> torch.Tensor:
    """``n`` states uniform on the faces of the box [lower, upper] (each face equally likely)."""
    dim = lower.shape[0]
    states = lower + (upper - lower) * torch.rand(n, dim, generator=generator, dtype=lower.dtype)
    face = torch.randint(0, 2 * dim, (n,), generator=generator)
    rows = torch.arange(n)
    states[rows, face // 2] = torch.where(face % 2 == 0, lower[face // 2], upper[face // 2])
    return states


def _relative_decrease(vdot: torch.Tensor, value: torch.Tensor, margin: float, v_floor: float,
                       weight: torch.Tensor) -> torch.Tensor:
    """``mean weight relu(vdot / (V + v_floor) + margin)^2`` (V's scale taken as a constant)."""
    return (weight * torch.relu(vdot / (value.detach() + v_floor) + margin) ** 2).mean()


def reshape_lyapunov(model: CoILSModel, closed_loop: Dataset, data: Dataset, excluded_radius: float,
                     config: ReshapeConfig = ReshapeConfig(),
                     progress: Callable[[], None] = lambda: None) -> float:
    """Fine-tune ``model.g_v`` in place on the loss of the module docstring; returns its last value.

    ``closed_loop`` holds samples with ``u = u*(x)`` of this model's controller (which is not
    changed); ``data`` is the training data of eq. (11); ``progress`` is called after each step.
    """
    system = model.system
    dtype = next(model.parameters()).dtype
    lower, upper = (torch.tensor(bound, dtype=dtype) for bound in (system.x_lb, system.x_ub))
    generator = torch.Generator().manual_seed(config.seed)
    x_cl, _, xdot_cl = closed_loop.tensors(dtype)
    x_data, u_data, xdot_data = data.tensors(dtype)
    lyapunov = list(model.g_v.parameters())
    others = parameters_outside(model, lyapunov)
    optimizer = torch.optim.Adam(lyapunov, lr=config.lr)
    loss = torch.tensor(math.nan)
    with torch.no_grad():
        start_fit = coils_loss(model, x_data[:config.data_batch * 4], u_data[:config.data_batch * 4],
                               xdot_data[:config.data_batch * 4])[0].clamp_min(1e-12)  # data fitted exactly
    with frozen_parameters(others):
        for _ in range(config.steps):
            pick = torch.randint(0, len(x_cl), (config.states,), generator=generator)
            states, rates = x_cl[pick], xdot_cl[pick]
            value, grad = model.lyapunov(states)
            far = (states.norm(dim=-1) > excluded_radius / 2).to(dtype)
            true_decrease = _relative_decrease((grad * rates).sum(-1), value, config.true_margin * model.config.alpha,
                                               config.v_floor, far)

            fresh = lower + (upper - lower) * torch.rand(config.states, len(lower), generator=generator, dtype=dtype)
            closed = model.evaluate(fresh)
            far = (fresh.norm(dim=-1) > excluded_radius / 2).to(dtype)
            nominal_decrease = _relative_decrease((closed.grad_V * closed.f_hat).sum(-1), closed.V,
                                                  config.nominal_margin * model.config.alpha, config.v_floor, far)

            on_boundary = model.V(boundary_states(lower, upper, config.states // 4, generator))
            tau = config.boundary_temperature * on_boundary.detach().mean()
            level = -tau * (torch.logsumexp(-on_boundary / tau, 0) - math.log(len(on_boundary)))
            area = torch.sigmoid((level - closed.V) / (config.area_temperature * level.detach())).mean()

            batch = torch.randint(0, len(x_data), (config.data_batch,), generator=generator)
            fit, _ = coils_loss(model, x_data[batch], u_data[batch], xdot_data[batch])
            loss = (config.fit_weight * fit / start_fit
                    + config.decrease_weight * (true_decrease + nominal_decrease) - area)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            progress()
    return float(loss.detach())
