"""Fully connected networks, and a scalar network's input gradient computed in the forward pass.

The Lyapunov gradient gradV enters the projection (paper eq. (9)) and so the loss. Computing it
with ordinary tensor operations alongside the values (:meth:`MLP.forward_with_gradient`) keeps
training to one first-order backward pass instead of a double backward through
``torch.autograd.grad(create_graph=True)``, and lets ``torch.compile`` fuse it.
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

    def forward_with_gradient(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Values (B,) of a network with one output and their input gradients (B, in).

        The gradient is the reverse (adjoint) sweep written out as forward operations:
        ``a_L = W_L``, then ``a_(k-1) = (a_k * s'(z_k)) @ W_k`` down to the input, one ``(B, width)``
        product per layer. Being made of ordinary tensor operations, it is differentiated by the
        loss's first-order backward pass like the values. The forward-mode Jacobian it replaced
        carried one tangent per input, a ``(B * in, width)`` product per layer; *measured*
        (Van der Pol, batch 1000, compiled training steps, one thread, both versions alternating
        in one process): 8% more samples/s with the reverse sweep.
        """
        if self.linears[-1].out_features != 1:
            raise ValueError("forward_with_gradient needs a network with one output")
        h, pre_activations = x, []
        for layer in self.linears[:-1]:
            z = layer(h)
            pre_activations.append(z)
            h = self._act(z)
        adjoint = self.linears[-1].weight  # (1, width): d output / d h
        for layer, z in zip(reversed(self.linears[:-1]), reversed(pre_activations)):
            adjoint = (adjoint * self._slope(z)) @ layer.weight
        return self.linears[-1](h)[:, 0], adjoint.expand(x.shape[0], -1)
