"""Fully connected networks as plain float64 arrays, the input of every network bound.

The verification code never touches torch: a trained ``g_f``, ``g_u`` or ``g_V`` is exported
to an :class:`MLPSpec` (weights and biases as float64 arrays) and every bound is computed from
that object. Point evaluations here are ordinary floating-point computations; they give
*estimates* (sampled maxima, lower bounds of suprema), never bounds.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

ACTIVATIONS = ("tanh", "smooth_relu")


def smooth_relu(z: np.ndarray, d: float) -> np.ndarray:
    """Smoothed ReLU of width ``d`` (CoILS, Appendix / Table I, ``d = 0.005``).

    ``sigma(z) = 0`` for ``z <= 0``, ``z**2 / (2 d)`` for ``0 < z < d`` and ``z - d/2``
    for ``z >= d``; it is C1, nondecreasing, with slope in [0, 1].
    """
    z = np.asarray(z, dtype=np.float64)
    return np.where(z <= 0.0, 0.0, np.where(z < d, z * z / (2.0 * d), z - 0.5 * d))


def smooth_relu_d1(z: np.ndarray, d: float) -> np.ndarray:
    """Derivative of :func:`smooth_relu`: ``clip(z / d, 0, 1)``."""
    return np.clip(np.asarray(z, dtype=np.float64) / d, 0.0, 1.0)


def activation_point(name: str, z: np.ndarray, d: float) -> np.ndarray:
    """Point value of a hidden activation (float64, an estimate)."""
    return np.tanh(z) if name == "tanh" else smooth_relu(z, d)


def activation_slope(name: str, z: np.ndarray, d: float) -> np.ndarray:
    """Point value of the derivative of a hidden activation (float64, an estimate)."""
    if name == "tanh":
        return 1.0 / np.cosh(z) ** 2
    return smooth_relu_d1(z, d)


@dataclass(frozen=True)
class MLPSpec:
    """Fully connected network y = W_L s(... s(W_1 x + b_1) ...) + b_L in float64.

    Parameters
    ----------
    weights : tuple of ndarray
        ``W_k`` of shape ``(out_k, in_k)``; stored as read-only float64 copies.
    biases : tuple of ndarray
        ``b_k`` of shape ``(out_k,)``.
    activation : {'tanh', 'smooth_relu'}
        Activation of every hidden layer; the output layer is linear. Both are slope
        restricted in [0, 1] (the LipSDP hypothesis, Fazlyab et al. 2019).
    smooth_relu_width : float
        Width ``d`` of the smoothed ReLU (CoILS Table I: 0.005).

    Raises
    ------
    ValueError
        If shapes do not chain, values are not finite, or the activation is unknown.
    """

    weights: tuple[np.ndarray, ...]
    biases: tuple[np.ndarray, ...]
    activation: str
    smooth_relu_width: float = 0.005

    def __post_init__(self) -> None:
        weights = tuple(_frozen_array(w) for w in self.weights)
        biases = tuple(_frozen_array(b) for b in self.biases)
        _validate(weights, biases, self.activation, self.smooth_relu_width)
        object.__setattr__(self, "weights", weights)
        object.__setattr__(self, "biases", biases)
        object.__setattr__(self, "smooth_relu_width", float(self.smooth_relu_width))

    @property
    def input_dim(self) -> int:
        """Number of inputs ``in_1``."""
        return int(self.weights[0].shape[1])

    @property
    def output_dim(self) -> int:
        """Number of outputs ``out_L``."""
        return int(self.weights[-1].shape[0])

    @property
    def hidden_widths(self) -> tuple[int, ...]:
        """Widths of the hidden layers (empty for a single affine layer)."""
        return tuple(int(w.shape[0]) for w in self.weights[:-1])

    def forward(self, x: np.ndarray) -> np.ndarray:
        """Float64 point evaluation, ``x`` of shape ``(B, in)`` -> ``(B, out)`` (an estimate)."""
        a = _batch(x, self.input_dim)
        for w, b in zip(self.weights[:-1], self.biases[:-1]):
            a = activation_point(self.activation, a @ w.T + b, self.smooth_relu_width)
        return a @ self.weights[-1].T + self.biases[-1]

    def jacobian(self, x: np.ndarray) -> np.ndarray:
        """Float64 Jacobian ``dy/dx`` at points ``x`` (B, in) -> (B, out, in) (an estimate).

        Chain rule ``J = W_L diag(s'(z_{L-1})) W_{L-1} ... diag(s'(z_1)) W_1``.
        """
        a = _batch(x, self.input_dim)
        jac = np.broadcast_to(np.eye(self.input_dim), (a.shape[0],) + (self.input_dim,) * 2)
        for w, b in zip(self.weights[:-1], self.biases[:-1]):
            z = a @ w.T + b
            slope = activation_slope(self.activation, z, self.smooth_relu_width)
            jac = slope[:, :, None] * (w @ jac)
            a = activation_point(self.activation, z, self.smooth_relu_width)
        return self.weights[-1] @ jac


def _frozen_array(a: np.ndarray) -> np.ndarray:
    out = np.array(a, dtype=np.float64, copy=True)
    out.setflags(write=False)
    return out


def _batch(x: np.ndarray, dim: int) -> np.ndarray:
    a = np.asarray(x, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] != dim:
        raise ValueError(f"expected inputs of shape (B, {dim}), got {a.shape}")
    return a


def _validate(weights: tuple, biases: tuple, activation: str, width: float) -> None:
    if activation not in ACTIVATIONS:
        raise ValueError(f"activation must be one of {ACTIVATIONS}, got {activation!r}")
    if not (np.isfinite(width) and width > 0.0):
        raise ValueError(f"smooth_relu_width must be positive and finite, got {width}")
    if len(weights) == 0 or len(weights) != len(biases):
        raise ValueError(f"need as many biases as weights (>= 1), got {len(weights)} and {len(biases)}")
    fan_in = None
    for k, (w, b) in enumerate(zip(weights, biases)):
        if w.ndim != 2 or b.shape != (w.shape[0],):
            raise ValueError(f"layer {k}: weight {w.shape} and bias {b.shape} do not match")
        if fan_in is not None and w.shape[1] != fan_in:
            raise ValueError(f"layer {k}: expects {w.shape[1]} inputs but the previous layer gives {fan_in}")
        if not (np.all(np.isfinite(w)) and np.all(np.isfinite(b))):
            raise ValueError(f"layer {k}: weights or biases are not finite")
        fan_in = w.shape[0]
