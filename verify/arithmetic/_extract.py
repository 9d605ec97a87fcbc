"""Export a trained :class:`coils.CoILSModel` to plain float64 arrays for verification.

Every bound in ``verify`` is computed from this export, never from the torch module, so that
verification arithmetic is float64 numpy whatever precision the model was trained in.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from coils.model import V_OUTPUT_SCALE, CoILSModel
from coils.networks import MLP
from verify.arithmetic._network import MLPSpec


def mlp_spec(mlp: MLP) -> MLPSpec:
    """The float64 :class:`MLPSpec` of a :class:`coils.networks.MLP`."""
    return MLPSpec(
        weights=tuple(layer.weight.detach().double().cpu().numpy() for layer in mlp.linears),
        biases=tuple(layer.bias.detach().double().cpu().numpy() for layer in mlp.linears),
        activation=mlp.activation, smooth_relu_width=mlp.d)


@dataclass(frozen=True, eq=False)
class ModelSpec:
    """The parts of a CoILS model (docs/design.md section 4) as float64 networks and constants.

    ``g_f`` maps (x, u) to R^n (general variant); ``g_f1``, ``g_f2`` are the control-affine
    parts; ``g_u`` is None for the control-affine variant (its u* is bang-bang).
    """

    variant: str
    g_v: MLPSpec
    g_u: MLPSpec | None
    g_f: MLPSpec | None
    g_f1: MLPSpec | None
    g_f2: MLPSpec | None
    u_lim: np.ndarray
    alpha: float
    eps_pd: float
    eps_proj: float
    d: float
    v_scale: float = V_OUTPUT_SCALE

    @property
    def state_dim(self) -> int:
        return self.g_v.input_dim

    @property
    def control_dim(self) -> int:
        return int(self.u_lim.shape[0])

    @property
    def continuous_controller(self) -> bool:
        """False for the bang-bang control-affine controller: Lipschitz arguments do not apply."""
        return self.variant == "general"


def model_spec(model: CoILSModel) -> ModelSpec:
    """Export ``model``; its configuration supplies alpha, eps_pd, eps_proj and d."""
    c = model.config
    general = c.variant == "general"
    return ModelSpec(
        variant=c.variant, g_v=mlp_spec(model.g_v),
        g_u=mlp_spec(model.g_u) if general else None,
        g_f=mlp_spec(model.g_f) if general else None,
        g_f1=None if general else mlp_spec(model.g_f1),
        g_f2=None if general else mlp_spec(model.g_f2),
        u_lim=np.asarray(model.system.u_lim, dtype=np.float64), alpha=float(c.alpha),
        eps_pd=float(c.eps_pd), eps_proj=float(c.eps_proj), d=float(c.d))
