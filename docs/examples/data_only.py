"""The bundled planar systems as a user without their equations would give them: f as a torch
function (a simulator), X, U and a stated global Lipschitz bound of f on X x U - no formula.

``coils-verify reports/NAME/data_only/model.pt --system docs/examples/data_only.py:NAME --checks
local_data`` certifies a region from the model's data and the stated bound alone
(``pass_under_assumptions``, naming the bound); docs/checks.md, "The local data check".

Each stated global bound is the formula's sound bound of ||df/d(x, u)|| on X x U (the interval
Jacobian's spectral norm, maximised over X x U: 4.54805, 33.2141 and 162.629), rounded up; a lab
would state what it knows of its plant. The bicycle's rate of change varies twentyfold over X x U
(1 / (1 - d_e) and 1 / cos(u)^2 grow toward the edges), so its user states a bound per box as well
(``local_lipschitz``, derived by hand below), without which its data certify nothing. The torch
functions are written here as a simulator's author would, not taken from the toolkit.
"""
import math

import numpy as np
import torch

from coils import System


def _vanderpol(x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
    z, zdot = x[..., 0], x[..., 1]
    return torch.stack([zdot, u[..., 0] - z + (1 - z * z) * zdot], -1)


def _pendulum(x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
    m, g, l, b = 0.15, 9.81, 0.5, 0.1
    theta, thetadot = x[..., 0], x[..., 1]
    return torch.stack([thetadot, (m * g * l * torch.sin(theta) + u[..., 0] - b * thetadot) / (m * l * l)], -1)


def _bicycle(x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
    v, wheelbase = 6.0, 1.0
    d_e, theta_e = x[..., 0], x[..., 1]
    return torch.stack([v * torch.sin(theta_e),
                        v * torch.tan(u[..., 0]) / wheelbase - v * torch.cos(theta_e) / (1 - d_e)], -1)


def _bicycle_local_lipschitz(lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """An upper bound of ||df/d(x, u)||_2 on each box [lo, hi] of (d_e, theta_e, u) (rows of
    corners): with J's rows r1 = v (0, cos t, 0) and r2 = v (-cos t / (1 - d)^2, sin t / (1 - d),
    1 / (L cos^2 u)), ||J||^2 = lambda_max(J J^T) <= (a + c) / 2 + sqrt(((a - c) / 2)^2 + b^2) for
    a >= |r1|^2, c >= |r2|^2, b >= |r1 . r2| (lambda_max grows with each); boxes inside
    d_e < 1, |theta_e| < pi / 2 and |u| < pi / 2, as X x U is. Widened by 1e-9 relative for the
    rounding of this float arithmetic."""
    v, wheelbase = 6.0, 1.0
    d_hi, t_lo, t_hi = hi[:, 0], lo[:, 1], hi[:, 1]
    u = np.maximum(np.abs(lo[:, 2]), np.abs(hi[:, 2]))  # the largest |u| on the box
    cos_max = np.where((t_lo <= 0) & (t_hi >= 0), 1.0, np.cos(np.minimum(np.abs(t_lo), np.abs(t_hi))))
    sin_max = np.sin(np.maximum(np.abs(t_lo), np.abs(t_hi)))
    gain = 1.0 / (1.0 - d_hi)  # the largest 1 / (1 - d) on the box
    a = (v * cos_max) ** 2
    c = v ** 2 * (cos_max ** 2 * gain ** 4 + sin_max ** 2 * gain ** 2 + 1.0 / (wheelbase * np.cos(u) ** 2) ** 2)
    b = v ** 2 * cos_max * sin_max * gain
    return np.sqrt((a + c) / 2 + np.sqrt(((a - c) / 2) ** 2 + b ** 2)) * (1 + 1e-9)


VANDERPOL = System(name="vanderpol_data", formula="unknown: a simulator of the Van der Pol oscillator",
                   x_lb=(-1.3, -1.3), x_ub=(1.3, 1.3), u_lim=(5.0,), torch_f=_vanderpol,
                   lipschitz_bound=4.55, state_names=("z", "zdot"))

PENDULUM = System(name="pendulum_data", formula="unknown: a simulator of the inverted pendulum",
                  x_lb=(-4.0, -4.0), x_ub=(4.0, 4.0), u_lim=(5.0,), torch_f=_pendulum,
                  lipschitz_bound=33.22, state_names=("theta", "thetadot"))

BICYCLE = System(name="bicycle_data", formula="unknown: a simulator of the bicycle's path-tracking error",
                 x_lb=(-0.8, -0.8), x_ub=(0.8, 0.8), u_lim=(0.4 * math.pi,), torch_f=_bicycle,
                 lipschitz_bound=162.63, local_lipschitz=_bicycle_local_lipschitz, state_names=("d_e", "theta_e"),
                 valid_ub=(1.0, math.inf))
