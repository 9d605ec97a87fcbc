"""The CoILS model: nominal dynamics, saturated controller, Lyapunov function, projection.

Paper Section III and Appendix A (docs/design.md section 4):

* ``f_hat(x, u) = g_f(x, u) - g_f(0, u*(0))``, the offset recomputed in every pass;
* ``u*(x) = diag(u_lim) tanh(g_u(x))``;
* ``V(x) = sigma(g_V(x) - g_V(0)) + eps_pd ||x||^2`` with ``g_V = 10 tanh(MLP)`` and sigma the
  smoothed ReLU of width d, also the hidden activation of g_V;
* ``f*(x, u) = f_hat(x, u) - gradV ReLU(gradV^T f_hat(x, u*(x)) + alpha V) / max(||gradV||^2, eps_proj)``
  (eq. (9) with the floor of eq. (15)); the correction is evaluated at u*(x) and applied for
  every u, so ``gradV^T f*(x, u*(x)) <= -alpha V(x)`` wherever ``||gradV||^2 >= eps_proj``
  (Theorem 1).

The control-affine variant (Appendix A) uses ``f_hat = f1_hat(x) + f2_hat(x) u`` and the
bang-bang controller ``u*_i = -sign((gradV^T f2_hat)_i) u_lim_i``.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from coils.config import ModelConfig
from coils.networks import MLP, smooth_relu, smooth_relu_slope
from coils.systems import System

V_OUTPUT_SCALE = 10.0  # g_V = 10 tanh(.) (paper Appendix A)


@dataclass(frozen=True)
class Evaluation:
    """All model quantities at a batch of states ``x`` and inputs ``u``."""

    V: torch.Tensor          # (B,)
    lyapunov_excess: torch.Tensor  # (B,): s(x) = g_V(x) - g_V(0), the argument of sigma in V
    grad_V: torch.Tensor     # (B, n)
    u_star: torch.Tensor     # (B, m)
    f_hat: torch.Tensor      # (B, n), at (x, u)
    f_star: torch.Tensor     # (B, n), at (x, u)
    projection_active: torch.Tensor  # (B,) bool: gradV^T f_hat(x, u*(x)) + alpha V > 0


class CoILSModel(nn.Module):
    """CoILS model for ``system`` with hyperparameters ``config`` (alpha and beta resolved)."""

    def __init__(self, system: System, config: ModelConfig) -> None:
        super().__init__()
        self.system = system
        self.config = config.resolved(system.default_alpha, system.u_lim)
        n, m, c = system.state_dim, system.control_dim, self.config
        self.g_v = MLP(n, c.hidden_v, 1, "smooth_relu", c.d)
        if c.variant == "general":
            self.g_u = MLP(n, c.hidden_u, m, c.activation_u)
            self.g_f = MLP(n + m, c.hidden_f, n, c.activation_f)
        else:
            self.g_f1 = MLP(n, c.hidden_f, n, c.activation_f)
            self.g_f2 = MLP(n, c.hidden_f, n * m, c.activation_f)

    @property
    def state_dim(self) -> int:
        return self.system.state_dim

    def _u_lim(self, like: torch.Tensor) -> torch.Tensor:
        """u_lim in the dtype of ``like`` (made from the float64 values, never a rounded buffer)."""
        return torch.tensor(self.system.u_lim, dtype=like.dtype, device=like.device)

    @property
    def control_dim(self) -> int:
        return self.system.control_dim

    # --- Lyapunov function -------------------------------------------------------------
    def lyapunov(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``V(x)`` (B,) and ``gradV(x)`` (B, n), the gradient computed in the forward pass
        (:meth:`coils.networks.MLP.forward_with_gradient`)."""
        return self._lyapunov_terms(x)[1:]

    def _lyapunov_terms(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``s(x) = g_V(x) - g_V(0)``, ``V(x) = sigma(s(x)) + eps_pd ||x||^2`` and ``gradV(x)``;
        g_V runs once, on ``x`` and the origin together."""
        c = self.config
        out, grad_out = self.g_v.forward_with_gradient(torch.cat([x, x.new_zeros((1, x.shape[1]))]))
        squashed = torch.tanh(out)
        g = V_OUTPUT_SCALE * squashed
        s = g[:-1] - g[-1]
        grad_g = (V_OUTPUT_SCALE * (1 - squashed[:-1] ** 2)).unsqueeze(-1) * grad_out[:-1]
        value = smooth_relu(s, c.d) + c.eps_pd * (x * x).sum(-1)
        grad = smooth_relu_slope(s, c.d).unsqueeze(-1) * grad_g + 2 * c.eps_pd * x
        return s, value, grad

    def V(self, x: torch.Tensor) -> torch.Tensor:
        return self.lyapunov(x)[0]

    def grad_V(self, x: torch.Tensor) -> torch.Tensor:
        return self.lyapunov(x)[1]

    # --- controller and nominal model ---------------------------------------------------
    def _input_matrix(self, x: torch.Tensor) -> torch.Tensor:
        return self.g_f2(x).reshape(x.shape[0], self.state_dim, self.control_dim)

    def _u_star(self, x: torch.Tensor, grad_v: torch.Tensor | None = None) -> torch.Tensor:
        if self.config.variant == "general":
            return self._u_lim(x) * torch.tanh(self.g_u(x))
        if grad_v is None:
            grad_v = self.grad_V(x)
        gain = torch.einsum("bn,bnm->bm", grad_v, self._input_matrix(x))
        return -torch.sign(gain) * self._u_lim(x)

    def u_star(self, x: torch.Tensor) -> torch.Tensor:
        """The saturated controller u*(x) (B, m); ``|u*| <= u_lim`` by construction."""
        return self._u_star(x)

    def _u_star_and_origin(self, x: torch.Tensor, grad_v: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        """u*(x) and, for the general model, u*(0) (the input of f_hat's equilibrium offset), with
        g_u run once on ``x`` and the origin together; the affine model's offset needs no u*(0)."""
        if self.config.variant != "general":
            return self._u_star(x, grad_v), None
        both = self._u_star(torch.cat([x, torch.zeros_like(x[:1])]))
        return both[:-1], both[-1:]

    def _f_hat_pairs(self, x: torch.Tensor, inputs: list[torch.Tensor],
                     u_origin: torch.Tensor | None = None) -> list[torch.Tensor]:
        """f_hat at (x, u) for each u in ``inputs``, sharing the equilibrium offset (``u_origin``:
        u*(0) if already computed)."""
        zero = torch.zeros_like(x[:1])
        if self.config.variant == "general":
            u0 = self._u_star(zero) if u_origin is None else u_origin
            batch = torch.cat([torch.cat([x, u], -1) for u in inputs] + [torch.cat([zero, u0], -1)])
            out = self.g_f(batch)
            offset = out[-1:]
            return list((out[:-1] - offset).split([x.shape[0]] * len(inputs)))
        drift = self.g_f1(x) - self.g_f1(zero)
        matrix = self._input_matrix(x)
        return [drift + torch.einsum("bnm,bm->bn", matrix, u) for u in inputs]

    def f_hat(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """Nominal model f_hat(x, u) with f_hat(0, u*(0)) = 0."""
        return self._f_hat_pairs(x, [u])[0]

    # --- projected model ----------------------------------------------------------------
    def evaluate(self, x: torch.Tensor, u: torch.Tensor | None = None) -> Evaluation:
        """Everything at once; ``u=None`` evaluates the closed loop u = u*(x)."""
        excess, value, grad = self._lyapunov_terms(x)
        u_star, u_origin = self._u_star_and_origin(x, grad)
        if u is None:
            (f_closed,) = self._f_hat_pairs(x, [u_star], u_origin)
            f_at_u = f_closed
        else:
            f_at_u, f_closed = self._f_hat_pairs(x, [u, u_star], u_origin)
        violation = (grad * f_closed).sum(-1) + self.config.alpha * value
        denominator = torch.clamp((grad * grad).sum(-1), min=self.config.eps_proj)
        correction = grad * (torch.relu(violation) / denominator).unsqueeze(-1)
        return Evaluation(V=value, lyapunov_excess=excess, grad_V=grad, u_star=u_star, f_hat=f_at_u,
                          f_star=f_at_u - correction, projection_active=violation > 0)

    def f_star(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """Projected model f*(x, u) (eq. (9), floor eq. (15)), correction taken at u*(x)."""
        return self.evaluate(x, u).f_star

    def closed_loop(self, x: torch.Tensor) -> torch.Tensor:
        """Learned closed loop f*(x, u*(x))."""
        return self.evaluate(x).f_star
