"""Frozen configurations of the CoILS model and of training, with the paper's defaults.

Paper Table I fixes alpha, beta = 5 / u_lim, lambda = 0, eps_pd = 0.5, eps_proj = 1e-3,
d = 0.005, the widths (100, 50, 50 hidden units) and N = 1e5 samples. What the paper leaves open
is chosen here and recorded in every checkpoint (see README, "Choices the paper leaves open").
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, fields
from typing import Any, Mapping

from coils.errors import InputError

#: Inner radius, in half-widths of X, of the states near the origin where training charges V's
#: decrease along the local linear model (``coils.train.local_states``; the outer radius is
#: ``TrainConfig.local_radius``).
LOCAL_INNER_RADIUS = 0.02


@dataclass(frozen=True)
class ModelConfig:
    """Hyperparameters of the CoILS construction (paper Section III, Appendix A).

    Attributes
    ----------
    alpha : float or None
        Exponential decay rate in the projection (eq. (9)); None takes the system's default.
    beta : float or None
        Kernel width of the loss weight k(u, u') = 1 + exp(-beta ||u - u'||^2); None gives
        ``5 / max(u_lim)`` (Table I).
    eps_pd : float
        V(x) >= eps_pd ||x||^2.
    eps_proj : float
        Floor of ||gradV||^2 in the projection denominator.
    d : float
        Width of the smoothed ReLU (activation of g_V and outer function of V).
    hidden_f, hidden_u, hidden_v : tuple of int
        Hidden widths of g_f, g_u, g_V (two hidden layers each: "3-layer" read as three linear maps).
    activation_f, activation_u : str
        Activations of g_f and g_u (the paper does not state them): ``tanh``.
    variant : {"general", "control_affine"}
        ``control_affine`` is Appendix A's f_hat = f1_hat(x) + f2_hat(x) u with bang-bang u*.
    weight_decay : float
        lambda of the loss.
    """

    alpha: float | None = None
    beta: float | None = None
    eps_pd: float = 0.5
    eps_proj: float = 1e-3
    d: float = 0.005
    hidden_f: tuple[int, ...] = (100, 100)
    hidden_u: tuple[int, ...] = (50, 50)
    hidden_v: tuple[int, ...] = (50, 50)
    activation_f: str = "tanh"
    activation_u: str = "tanh"
    variant: str = "general"
    weight_decay: float = 0.0

    def __post_init__(self) -> None:
        if self.variant not in ("general", "control_affine"):
            raise InputError(f"unknown model variant {self.variant!r}: use general or control_affine")
        for name in ("eps_pd", "eps_proj", "d"):
            if not getattr(self, name) > 0:
                raise InputError(f"{name} must be positive")
        for name in ("hidden_f", "hidden_u", "hidden_v"):
            object.__setattr__(self, name, tuple(int(w) for w in getattr(self, name)))

    def resolved(self, default_alpha: float, u_lim: tuple[float, ...]) -> "ModelConfig":
        """A copy with alpha and beta filled in from the system (Table I: beta = 5 / u_lim)."""
        alpha = default_alpha if self.alpha is None else self.alpha
        beta = 5.0 / max(u_lim) if self.beta is None else self.beta
        return ModelConfig(**{**asdict(self), "alpha": float(alpha), "beta": float(beta)})


@dataclass(frozen=True)
class TrainConfig:
    """Training settings the paper leaves open (README documents the choices).

    Attributes
    ----------
    epochs, batch_size, lr : training length, mini-batch size and Adam's learning rate
    lr_final : learning rate reached at the end by a cosine schedule
    grad_clip : clipping of the gradient norm (the paper clips; it does not say at what)
    n_samples : dataset size N when the data are sampled from a bundled system
    val_fraction : held-out share of the data for the residual metrics
    seed : seeds data sampling, initialisation and batching
    warm_start_steps : Adam steps, before the loss of eq. (11), that fit ``g_V(x) - g_V(0)`` to
        ``v_warm_start_scale * sum_i (x_i / h_i)^2`` (h = half-size of X), so that V starts
        without regions where its learned part has no gradient, and f_hat to the data by plain
        least squares (see coils.train)
    v_warm_start_scale : height of that bowl
    v_warmup_steps : g_V's learning rate rises linearly from 0 over these first steps of eq. (11)
    v_live_weight, v_live_margin : weight and bowl height of the training-only liveness term
        ``mean relu(margin * q(x) - (g_V(x) - g_V(0)))^2``, ``q(x) = sum_i (x_i / h_i)^2``, added
        to eq. (11) (0 disables it)
    v_live_core : if positive, each shortfall is divided by ``margin * (q(x) + v_live_core)``, so
        that a state near the origin whose V has gone dead counts as much as one far away (the
        absolute shortfall there is of order q, negligible); 0 keeps the absolute form. The
        default 0.0025 is the square of the excluded ball's radius in half-widths (0.05)
    local_lqr : ``"auto"``, ``"on"`` or ``"off"``: start the controller and V from the LQR of the
        data's local linear model at the origin, and penalise a linearization there that is not
        Hurwitz with a margin (:mod:`coils.lqr`, :func:`coils.train.linear_margin`). ``"auto"`` turns it on for
        the general model of a system with at least ``coils.train.LQR_MIN_STATES`` states, where
        training without it leaves the origin unstable (docs/design.md section 4.1)
    local_weight : weight of the linearization's margin and of V's decrease near the origin
        along the local linear model in the training objective
    lqr_imitation : weight of the term that keeps the controller near the saturated LQR
    local_radius : outer radius, in half-widths of X, of the states near the origin where V's
        decrease along the local linear model is charged (``coils.train.local_states``)
    local_attack_steps : every epoch those states are drawn afresh and moved this many
        signed-gradient ascent steps up their shortfall of decrease, towards counterexamples
        (``coils.train.attacked_states``); 0 draws them once and leaves them
    compile : compile the training objective with ``torch.compile`` for runs of at least
        ``coils.train.COMPILE_MIN_STEPS`` steps, falling back to eager execution if compilation
        fails (the model's metrics record which one ran)
    """

    epochs: int = 15
    batch_size: int = 250
    lr: float = 3e-3
    lr_final: float = 1e-5
    grad_clip: float = 1.0
    n_samples: int = 100_000
    val_fraction: float = 0.1
    seed: int = 0
    warm_start_steps: int = 300
    v_warm_start_scale: float = 5.0
    v_warmup_steps: int = 1000
    v_live_weight: float = 1.0
    v_live_margin: float = 0.5
    v_live_core: float = 0.0025
    local_lqr: str = "auto"
    local_weight: float = 10.0
    lqr_imitation: float = 1.0
    local_radius: float = 0.3
    local_attack_steps: int = 0
    compile: bool = True

    def __post_init__(self) -> None:
        if self.epochs < 0 or self.batch_size < 1 or self.n_samples < 2:
            raise InputError("epochs must be >= 0, batch size >= 1 and n_samples >= 2")
        if self.warm_start_steps < 0 or self.v_warmup_steps < 0 or not self.v_warm_start_scale > 0:
            raise InputError("warm-start and warm-up steps must be >= 0 and the warm-start scale positive")
        if not (self.v_live_weight >= 0 and self.v_live_margin >= 0):
            raise InputError("v_live_weight and v_live_margin must be >= 0")
        if self.local_lqr not in ("auto", "on", "off"):
            raise InputError(f"local_lqr must be auto, on or off, not {self.local_lqr!r}")
        if not (self.local_weight >= 0 and self.lqr_imitation >= 0):
            raise InputError("local_weight and lqr_imitation must be >= 0")
        if not LOCAL_INNER_RADIUS < self.local_radius <= 1:
            raise InputError(f"local_radius must lie in ({LOCAL_INNER_RADIUS}, 1] (half-widths of X)")
        if not (isinstance(self.local_attack_steps, int) and self.local_attack_steps >= 0):
            raise InputError("local_attack_steps must be an integer >= 0")
        if not 0 < self.val_fraction < 1:
            raise InputError("val_fraction must lie in (0, 1)")


def config_from_dict(cls: type, values: Mapping[str, Any], strict: bool = True):
    """Rebuild a config dataclass from a checkpoint dict.

    Unknown keys are an input error when ``strict`` (the model's own configuration defines the
    networks); otherwise they are dropped (training settings are a record of how the file was
    made, and settings of other toolkit versions must not make a model unreadable).
    """
    names = {f.name for f in fields(cls)}
    unknown = set(values) - names
    if unknown and strict:
        raise InputError(f"unknown {cls.__name__} fields in file: {', '.join(sorted(unknown))}")
    values = {k: v for k, v in values.items() if k in names}
    return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in values.items()})
