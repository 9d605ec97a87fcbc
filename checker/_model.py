"""The certified quantities of a CoILS model over boxes, in the checker's own arithmetic.

From the model file's weights alone (read with ``torch.load(weights_only=True)``), over boxes
of the state space: V (natural extension intersected with the mean-value form), gradV, the
controller u* = u_lim tanh(g_u), the true f from the system's component form, and the true
Vdot = gradV . f(x, u*(x)). The definitions are those of the paper (Min, Richards, Azizan 2023):
V(x) = sigma(g_V(x) - g_V(0)) + eps_pd ||x||^2 with g_V = 10 tanh(MLP) and sigma the smoothed
ReLU of width d.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from checker._arith import Elementary, I, matmul, smooth_relu, smooth_relu_slope, stack, tanh, tanh_slope
from checker._jet import Jet, JetElementary

V_OUTPUT_SCALE = 10.0


@dataclass(frozen=True)
class Network:
    """Weights and biases (float64) and the hidden activation of one fully connected network."""

    layers: tuple[tuple[np.ndarray, np.ndarray], ...]
    activation: str
    d: float

    @classmethod
    def from_state(cls, state: dict, prefix: str, activation: str, d: float) -> "Network":
        layers, k = [], 0
        while f"{prefix}.linears.{k}.weight" in state:
            layers.append((state[f"{prefix}.linears.{k}.weight"].double().numpy(),
                           state[f"{prefix}.linears.{k}.bias"].double().numpy()))
            k += 1
        if not layers:
            raise ValueError(f"the model file has no network {prefix}")
        return cls(tuple(layers), activation, d)

    def _act(self, z: I) -> tuple[I, I]:
        if self.activation == "tanh":
            return tanh(z), tanh_slope(z)
        if self.activation == "smooth_relu":
            return smooth_relu(z, self.d), smooth_relu_slope(z, self.d)
        raise ValueError(f"unknown activation {self.activation}")

    def value(self, x: I) -> I:
        h = x
        for weight, bias in self.layers[:-1]:
            h = self._act(matmul(h, weight, bias))[0]
        weight, bias = self.layers[-1]
        return matmul(h, weight, bias)

    def value_and_jacobian(self, x: I) -> tuple[I, I]:
        """The network's values (B, m) and Jacobians (B, m, n) over the boxes ``x`` (forward mode:
        each layer's Jacobian is its slopes times its weight times the previous one's)."""
        b, n = x.lo.shape
        h, jac = x, I(np.broadcast_to(np.eye(n), (b, n, n)))
        for k, (weight, bias) in enumerate(self.layers):
            z = matmul(h, weight, bias)
            columns = matmul(jac.arrange(lambda a: np.swapaxes(a, 1, 2).reshape(b * n, -1)), weight)
            jac = columns.arrange(lambda a: np.swapaxes(a.reshape(b, n, -1), 1, 2))
            if k < len(self.layers) - 1:
                h, slope = self._act(z)
                jac = slope[:, :, None] * jac
        return z, jac

    def value_and_gradient(self, x: I) -> tuple[I, I]:
        """A scalar-output network's value (B,) and gradient (B, n) over the boxes ``x``."""
        h, slopes = x, []
        for weight, bias in self.layers[:-1]:
            h, slope = self._act(matmul(h, weight, bias))
            slopes.append(slope)
        weight, bias = self.layers[-1]
        out = matmul(h, weight, bias)
        grad = slopes[-1] * weight[0]
        for (weight, _), slope in zip(reversed(self.layers[1:-1]), reversed(slopes[:-1])):
            grad = matmul(grad, weight.T) * slope
        grad = matmul(grad, self.layers[0][0].T)
        return out[:, 0], grad


@dataclass(frozen=True)
class Model:
    """The parts of a general-variant CoILS model the true-system claim depends on."""

    g_v: Network
    g_u: Network
    u_lim: np.ndarray
    eps_pd: float

    @classmethod
    def from_payload(cls, payload: dict) -> "Model":
        config = payload["model_config"]
        if config.get("variant", "general") != "general":
            raise ValueError("the checker replays the general variant only (the bang-bang controller is "
                             "discontinuous: no grid proof is written for it)")
        state = payload["state_dict"]
        return cls(Network.from_state(state, "g_v", "smooth_relu", float(config["d"])),
                   Network.from_state(state, "g_u", config.get("activation_u", "tanh"), float(config["d"])),
                   np.asarray(payload["u_lim"], dtype=np.float64), float(config["eps_pd"]))

    def _v_and_gradient(self, x: I, offset: I) -> tuple[I, I]:
        out, grad_out = self.g_v.value_and_gradient(x)
        s = V_OUTPUT_SCALE * tanh(out) - offset
        grad_g = (V_OUTPUT_SCALE * tanh_slope(out))[:, None] * grad_out
        value = smooth_relu(s, self.g_v.d) + self.eps_pd * x.square().sum(axis=1)
        grad = smooth_relu_slope(s, self.g_v.d)[:, None] * grad_g + (2.0 * self.eps_pd) * x
        return value, grad

    def lyapunov(self, lo: np.ndarray, hi: np.ndarray) -> tuple[I, I]:
        """V and gradV over the boxes: V as the intersection of its natural enclosure and the
        mean-value form V(c) + gradV(box) . (x - c)."""
        n = lo.shape[1]
        zero = I(np.zeros((1, n)))
        offset = V_OUTPUT_SCALE * tanh(self.g_v.value(zero)[:, 0])
        offset = I(np.full(len(lo), offset.lo[0]), np.full(len(lo), offset.hi[0]))
        box = I(lo, hi)
        value, grad = self._v_and_gradient(box, offset)
        centre = 0.5 * (lo + hi)
        at_centre, _ = self._v_and_gradient(I(centre), offset)
        spread = (grad * (box - I(centre))).sum(axis=1)
        mean_value = at_centre + spread
        return I(np.maximum(value.lo, mean_value.lo), np.minimum(value.hi, mean_value.hi)), grad

    def controller(self, x: I) -> I:
        return self.u_lim * tanh(self.g_u.value(x))

    def closed_loop(self, system, lo: np.ndarray, hi: np.ndarray) -> tuple[I, I]:
        """The true ``F(x) = f(x, u*(x))`` (B, n) and its Jacobian (B, n, n) over the boxes."""
        out, jac = self.g_u.value_and_jacobian(I(lo, hi))
        u = self.u_lim * tanh(out)
        du = (self.u_lim * tanh_slope(out))[:, :, None] * jac
        controls = [Jet(u[:, j], du[:, j]) for j in range(u.lo.shape[1])]
        states = Jet.variables(lo, hi)
        f = [states[0]._lift(fi) for fi in system.rhs(states, controls, JetElementary, system.params)]
        return stack([fi.value for fi in f], 1), stack([fi.grad for fi in f], 1)

    def true_decrease(self, system, lo: np.ndarray, hi: np.ndarray) -> tuple[I, I]:
        """V and the true Vdot = gradV . f(x, u*(x)) over the boxes (B,)."""
        value, grad = self.lyapunov(lo, hi)
        x = I(lo, hi)
        u = self.controller(x)
        f = system.rhs([x[:, i] for i in range(lo.shape[1])], [u[:, j] for j in range(u.lo.shape[1])],
                       Elementary, system.params)
        vdot = grad[:, 0] * I.of(f[0])
        for i in range(1, lo.shape[1]):
            vdot = vdot + grad[:, i] * I.of(f[i])
        return value, vdot
