"""Fully connected networks with their input Jacobian computed in the forward pass.

The Lyapunov gradient gradV enters the projection (paper eq. (9)) and so the loss. Computing it
by forward-mode differentiation alongside the values keeps training to one first-order
backward pass instead of a double backward through ``torch.autograd.grad(create_graph=True)``;
for 2-3 input dimensions the forward-mode Jacobian is a few small batched matrix products.
"""
from __future__ import annotations

import torch
from torch import nn


def smooth_relu(z: torch.Tensor, d: float) -> torch.Tensor:
    """Smoothed ReLU of width ``d`` (paper Appendix A): 0, z^2/(2d) on (0, d), z - d/2 beyond.

    Written as ``c (z - c/2) / d`` with ``c = clip(z, 0, d)``: the same three pieces in four
    elementwise operations instead of a nested ``where``, and autograd's derivative of this form
    is exactly the slope ``c / d`` (the term in ``dc/dz`` vanishes: ``z - c = 0`` where c moves).
    """
    c = torch.clamp(z, 0.0, d)
    return c * (z - 0.5 * c) / d


def smooth_relu_slope(z: torch.Tensor, d: float) -> torch.Tensor:
    """Derivative of :func:`smooth_relu`: ``clip(z / d, 0, 1)``."""
    return torch.clamp(z / d, 0.0, 1.0)


def _activation(name: str, d: float):
    if name == "tanh":
        return torch.tanh, lambda z: 1 - torch.tanh(z) ** 2
    if name == "smooth_relu":
        return (lambda z: smooth_relu(z, d)), (lambda z: smooth_relu_slope(z, d))
    raise ValueError(f"unknown activation {name!r}")


class MLP(nn.Module):
    """``y = W_L s(... s(W_1 x + b_1) ...) + b_L`` with slope-restricted activation ``s``.

    Parameters
    ----------
    in_dim, out_dim : int
    hidden : tuple of int
        Hidden widths (the paper's "3-layer" networks: two hidden layers, three linear maps).
    activation : {"tanh", "smooth_relu"}
    d : float
        Width of the smoothed ReLU.
    """

    def __init__(self, in_dim: int, hidden: tuple[int, ...], out_dim: int, activation: str,
                 d: float = 0.005) -> None:
        super().__init__()
        widths = (in_dim, *hidden, out_dim)
        self.linears = nn.ModuleList(nn.Linear(a, b) for a, b in zip(widths[:-1], widths[1:]))
        self.activation = activation
        self.d = d
        self._act, self._slope = _activation(activation, d)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = x
        for layer in self.linears[:-1]:
            h = self._act(layer(h))
        return self.linears[-1](h)

    def forward_with_jacobian(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Values (B, out) and input Jacobians (B, out, in) by forward-mode differentiation.

        The tangents are carried as ``(B, in, width)``, so each layer maps them with one
        matrix product ``tangents @ W^T`` over all ``B * in`` rows, the same product as the
        values' (a ``W @ J`` with ``J`` of shape ``(B, width, in)`` would broadcast ``W`` to
        ``B`` copies, in the forward and in the backward pass).
        """
        h = x
        tangents = None  # (B, in, width): d h / d x, transposed
        for layer in self.linears[:-1]:
            z = layer(h)
            slope = self._slope(z).unsqueeze(1)
            mapped = layer.weight.T if tangents is None else tangents @ layer.weight.T
            tangents = slope * mapped
            h = self._act(z)
        last = self.linears[-1]
        if tangents is None:
            return last(h), last.weight.expand(x.shape[0], -1, -1)
        return last(h), (tangents @ last.weight.T).transpose(1, 2)
