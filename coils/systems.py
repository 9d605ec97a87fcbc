"""Dynamical systems ``xdot = f(x, u)``: the paper's three benchmarks, three with more states, and
user systems.

Bundled (``BUNDLED``):

* ``vanderpol``, ``pendulum``, ``bicycle``: the paper's (Min, Richards and Azizan 2023, Table I).
* ``cartpole``: the cart-pole of Barto, Sutton and Anderson, "Neuronlike adaptive elements that
  can solve difficult learning control problems", IEEE SMC 13(5), 1983, with its parameters
  (cart 1 kg, pole 0.1 kg of half-length 0.5 m, g = 9.8 m/s^2, force up to 10 N: the same as
  OpenAI Gym's CartPole), frictionless, upright at theta = 0. X (position +-1 m, speeds +-1 m/s
  and +-1 rad/s, angle +-0.5 rad) is where a force of 10 N still catches the pole; u_lim is
  the benchmark's force.
* ``quadrotor``: the planar quadrotor of Yang, Dai, Zhu, Wen, Xu and Zhang, "Lyapunov-stable
  Neural Control for State and Output Feedback: A Novel Formulation", ICML 2024 (after Tedrake's
  Underactuated Robotics), with its parameters: mass 0.486 kg, rotor arm 0.25 m, inertia
  0.00383 kg m^2, g = 9.81 m/s^2. The state is (x, y, theta) and their rates; the inputs are the
  two rotors' thrusts *minus the hovering thrust* m g / 2, each within +-m g / 2, so that each
  thrust lies in [0, m g] (a symmetric part of the benchmark's [0, 1.25 m g]) and f(0, 0) = 0.
  X (positions +-0.75 m, angle +-pi/4, speeds +-2 m/s and +-2 rad/s) keeps the benchmark's
  positions, halves its angle and linear speeds and takes 2 of its 3 rad/s (its box: +-0.75,
  +-0.75, +-pi/2, +-4, +-4, +-3), inside which that paper
  certifies a sublevel set rather than the box: from the whole of its box those thrusts cannot
  always catch the quadrotor (a saturated LQR converges from 98.5% of 1000 simulated starts
  there, from all of them in X).
* ``unicycle``: tracking of a reference moving at v_r = 1 m/s along a line (omega_r = 0) by a
  unicycle, in the error coordinates of Kanayama, Kimura, Miyazaki and Noguchi, "A stable
  tracking control method for an autonomous mobile robot", ICRA 1990; the inputs are the
  deviations of the robot's speed (+-1 m/s) and turn rate (+-2 rad/s) from the reference's, so
  that f(0, 0) = 0. X = [-1, 1]^3 (metres and radians).

A system writes its right-hand side once, in *component form*: ``rhs(x, u, m, p)`` receives the
lists of state and control components, a namespace ``m`` of elementary functions
(``m.sin``, ``m.cos``, ``m.tan``, ``m.tanh``, ``m.exp``) and the parameter mapping ``p``, and returns the
list of state derivatives. The same code then
runs on torch tensors (training, simulation) and on the interval jets of ``verify`` (sound bounds
of f and of its Jacobian over boxes), so the certificate always uses the formula it prints.
"""
from __future__ import annotations

import importlib.util
import math
import types
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np
import torch

from coils.errors import InputError

ComponentRhs = Callable[[Sequence[Any], Sequence[Any], Any, Mapping[str, float]], Sequence[Any]]

#: Elementary functions for component-form right-hand sides. They call methods, so one
#: namespace serves torch tensors and any array-like type with ``sin``/``cos``/``tan`` methods.
ELEMENTARY = types.SimpleNamespace(
    sin=lambda a: a.sin(),
    cos=lambda a: a.cos(),
    tan=lambda a: a.tan(),
    exp=lambda a: a.exp(),
    tanh=lambda a: a.tanh(),
)


@dataclass(frozen=True, eq=False)
class System:
    """A control system ``xdot = f(x, u)`` on the box ``X = [x_lb, x_ub]`` with ``|u_i| <= u_lim_i``.

    Parameters
    ----------
    name : str
        Identifier printed in certificates.
    formula : str
        The exact equations, printed in every certificate (docs/design.md section 5).
    x_lb, x_ub : sequence of float
        Corners of the state domain X.
    u_lim : sequence of float
        Input bounds; U = [-u_lim, u_lim].
    rhs : callable, optional
        Component form ``rhs(x, u, m, p) -> list`` (see module docstring). Systems given this way
        admit sound interval bounds of f in ``verify``.
    torch_f : callable, optional
        Batched ``f(x, u) -> xdot`` on tensors, for user systems that cannot be written in
        component form. The verifier then has no bound of f from a formula: the checks that
        need one (``theorem2``, ``local_data``) rest on the stated ``lipschitz_bound`` or
        ``local_lipschitz`` and on the data's labels taken as exact values of f (or within the
        stated ``label_noise`` of them), and pass only
        under these named assumptions (``pass_under_assumptions``: exit code 3, or 0 with
        ``--accept-assumptions``), never with a plain pass; the checks that bound the true f
        itself (``grid``, ``stability``) are inconclusive. With neither ``rhs`` nor
        ``torch_f`` the system is known only through its data (X, U, the stated bounds and a
        data file): it trains on the data and is verified as a torch-function system is, except
        that nothing is simulated or sampled (``f`` refuses to be evaluated).
    params : mapping
        Physical parameters, recorded in certificates.
    default_alpha : float
        Decay rate alpha used when training does not override it.
    lipschitz_bound : float, optional
        A user-stated Lipschitz constant of f on X x U; recorded as an *assumption*.
    local_lipschitz : callable, optional
        For a system without component form: a user-stated bound of f's Lipschitz constant on
        boxes of (x, u), ``local_lipschitz(lo, hi) -> (B,)`` for corners ``(B, n + m)``, used by
        the local-data check (never above ``lipschitz_bound``, which it needs too); an
        *assumption*, like ``lipschitz_bound``.
    label_noise : float or callable, optional
        A stated bound of the data labels' error ``||xdot_i - f(y_i, v_i)||`` (measurement
        noise): one number for every sample, or ``label_noise(x, u) -> (B,)`` one bound per sample
        (numpy arrays ``(B, n)``, ``(B, m)``; it is called with the samples a check uses, so it
        must depend on the sample, not on its row). Where f has no formula it is an *assumption*, added
        to every sample's error bound by the checks that use the data (``theorem2``,
        ``local_data``) and named in their claims; without it the labels are taken as exact values
        of f. Where f has a formula the labels are checked against it: they may differ from it
        by up to this bound (without it, by rounding only), and the checks use the difference
        they find, not the stated bound.
    spec : mapping
        How to find this system again (stored in checkpoints).
    state_names : tuple of str
        Names of the state components (figure labels).
    valid_lb, valid_ub : tuple of float, optional
        Open box where the equations are defined (e.g. the bicycle's 1 / (1 - d_e) needs
        d_e < 1); simulation marks trajectories that leave it as escaped.
    """

    name: str
    formula: str
    x_lb: tuple[float, ...]
    x_ub: tuple[float, ...]
    u_lim: tuple[float, ...]
    rhs: ComponentRhs | None = None
    torch_f: Callable[[torch.Tensor, torch.Tensor], torch.Tensor] | None = None
    params: Mapping[str, float] = field(default_factory=dict)
    default_alpha: float = 1.0
    lipschitz_bound: float | None = None
    local_lipschitz: Callable[[Any, Any], Any] | None = None
    label_noise: float | Callable[[Any, Any], Any] | None = None
    spec: Mapping[str, str] = field(default_factory=dict)
    state_names: tuple[str, ...] = ()
    valid_lb: tuple[float, ...] | None = None
    valid_ub: tuple[float, ...] | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "x_lb", tuple(float(v) for v in self.x_lb))
        object.__setattr__(self, "x_ub", tuple(float(v) for v in self.x_ub))
        object.__setattr__(self, "u_lim", tuple(float(v) for v in self.u_lim))
        if self.rhs is not None and self.torch_f is not None:
            raise InputError(f"system {self.name!r} must define at most one of rhs or torch_f")
        if len(self.x_lb) != len(self.x_ub) or not self.x_lb:
            raise InputError(f"system {self.name!r}: x_lb and x_ub must have the same nonzero length")
        if any(lo >= hi for lo, hi in zip(self.x_lb, self.x_ub)):
            raise InputError(f"system {self.name!r}: every x_lb must be below x_ub")
        if not self.u_lim or any(not (v > 0 and math.isfinite(v)) for v in self.u_lim):
            raise InputError(f"system {self.name!r}: u_lim must be positive and finite")
        if not (self.lipschitz_bound is None or _finite_bound(self.lipschitz_bound)):
            raise InputError(f"system {self.name!r}: lipschitz_bound must be a finite bound >= 0")
        if not (self.label_noise is None or callable(self.label_noise) or _finite_bound(self.label_noise)):
            raise InputError(f"system {self.name!r}: label_noise must be a finite bound >= 0 or a function of (x, u)")

    @property
    def state_dim(self) -> int:
        return len(self.x_lb)

    @property
    def control_dim(self) -> int:
        return len(self.u_lim)

    @property
    def has_component_form(self) -> bool:
        """Whether ``rhs`` exists, so that ``verify`` can bound f soundly over boxes."""
        return self.rhs is not None

    def escape_box(self, factor: float = 10.0) -> tuple[tuple[float, ...], tuple[float, ...]]:
        """Box outside which a simulated trajectory counts as escaped: ``factor`` times the
        extent of X, cut to the region where the equations are defined."""
        extent = [factor * max(abs(lo), abs(hi)) for lo, hi in zip(self.x_lb, self.x_ub)]
        lower = tuple(-e for e in extent) if self.valid_lb is None else tuple(max(-e, v) for e, v in zip(extent, self.valid_lb))
        upper = tuple(extent) if self.valid_ub is None else tuple(min(e, v) for e, v in zip(extent, self.valid_ub))
        return lower, upper

    @property
    def half_width(self) -> float:
        """Largest half-width of X (the unit of the radii of the excluded balls)."""
        return max((hi - lo) / 2 for lo, hi in zip(self.x_lb, self.x_ub))

    @property
    def simulates(self) -> bool:
        """Whether f can be evaluated (``rhs`` or ``torch_f``); a system with neither is known only
        through its data."""
        return self.rhs is not None or self.torch_f is not None

    def f(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """Batched true dynamics: ``x`` (B, n), ``u`` (B, m) -> ``xdot`` (B, n), same dtype."""
        if not self.simulates:
            raise InputError(f"system {self.name!r} has no f to evaluate (no rhs, no torch_f): it is known only "
                             "through its data")
        if self.torch_f is not None:
            return self.torch_f(x, u)
        xs = list(x.unbind(-1))
        us = list(u.unbind(-1))
        return torch.stack(list(self.rhs(xs, us, ELEMENTARY, self.params)), -1)

    def bounds(self, dtype: torch.dtype = torch.float32) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``x_lb``, ``x_ub`` and ``u_lim`` as tensors."""
        return (torch.tensor(self.x_lb, dtype=dtype), torch.tensor(self.x_ub, dtype=dtype),
                torch.tensor(self.u_lim, dtype=dtype))


def xu_box(system: System) -> tuple[np.ndarray, np.ndarray]:
    """Corners of X x U."""
    return (np.concatenate([system.x_lb, -np.asarray(system.u_lim)]),
            np.concatenate([system.x_ub, system.u_lim]))


def in_xu(system: System, x: np.ndarray, u: np.ndarray) -> np.ndarray:
    """Which samples ``(x, u)`` lie in X x U (the region every data term and stated bound is about)."""
    return (np.all((x >= system.x_lb) & (x <= system.x_ub), axis=1)
            & np.all(np.abs(u) <= np.asarray(system.u_lim), axis=1))


def label_noise_record(system: System) -> str | float | None:
    """How a certificate records the system's stated ``label_noise`` (None: none stated)."""
    noise = system.label_noise
    if noise is None:
        return None
    return "a function of (x, u), one bound per sample" if callable(noise) else float(noise)


def _finite_bound(value) -> bool:
    """Whether ``value`` is a real number (not a bool) >= 0 that is finite as a float64."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return False
    try:
        return value >= 0 and math.isfinite(float(value))
    except OverflowError:
        return False


def _vanderpol_rhs(x, u, m, p):
    z, zd = x
    return [zd, u[0] - z + p["mu"] * (1 - z * z) * zd]


def _pendulum_rhs(x, u, m, p):
    theta, thetad = x
    inertia = p["m"] * p["l"] ** 2
    return [thetad, (p["m"] * p["g"] * p["l"] * m.sin(theta) + u[0] - p["b"] * thetad) / inertia]


def _bicycle_rhs(x, u, m, p):
    d_e, theta_e = x
    return [p["v"] * m.sin(theta_e),
            p["v"] * m.tan(u[0]) / p["L"] - p["v"] * m.cos(theta_e) / (1 - d_e)]


def _cartpole_rhs(x, u, m, p):
    _, v, theta, omega = x
    total = p["m_c"] + p["m_p"]
    sin, cos = m.sin(theta), m.cos(theta)
    push = (u[0] + p["m_p"] * p["l"] * omega * omega * sin) / total
    alpha = (p["g"] * sin - cos * push) / (p["l"] * (4.0 / 3.0 - p["m_p"] * cos * cos / total))
    return [v, push - p["m_p"] * p["l"] * alpha * cos / total, omega, alpha]


def _quadrotor_rhs(x, u, m, p):
    _, _, theta, vx, vy, omega = x
    accel = p["g"] + (u[0] + u[1]) / p["m"]  # total thrust m g + u_1 + u_2, per unit mass
    return [vx, vy, omega, -m.sin(theta) * accel, m.cos(theta) * accel - p["g"], p["l"] / p["I"] * (u[0] - u[1])]


def _unicycle_rhs(x, u, m, p):
    x_e, y_e, theta_e = x
    turn = p["omega_r"] + u[1]
    return [turn * y_e - u[0] + p["v_r"] * (m.cos(theta_e) - 1.0), -turn * x_e + p["v_r"] * m.sin(theta_e), -u[1]]


BUNDLED: dict[str, System] = {
    "vanderpol": System(
        name="vanderpol",
        formula="x = [z, zdot];  zddot = u - z + mu (1 - z^2) zdot",
        x_lb=(-1.3, -1.3), x_ub=(1.3, 1.3), u_lim=(5.0,),
        rhs=_vanderpol_rhs, params={"mu": 1.0}, default_alpha=1.0,
        spec={"kind": "bundled", "name": "vanderpol"}, state_names=("z", "zdot"),
    ),
    "pendulum": System(
        name="pendulum",
        formula="x = [theta, thetadot];  thetaddot = (m g l sin(theta) + u - b thetadot) / (m l^2)",
        x_lb=(-4.0, -4.0), x_ub=(4.0, 4.0), u_lim=(5.0,),
        rhs=_pendulum_rhs, params={"m": 0.15, "g": 9.81, "l": 0.5, "b": 0.1}, default_alpha=1.0,
        spec={"kind": "bundled", "name": "pendulum"}, state_names=("theta", "thetadot"),
    ),
    "bicycle": System(
        name="bicycle",
        formula=("x = [d_e, theta_e];  d_e' = v sin(theta_e);  "
                 "theta_e' = v tan(u) / L - v cos(theta_e) / (1 - d_e)"),
        x_lb=(-0.8, -0.8), x_ub=(0.8, 0.8), u_lim=(0.4 * math.pi,),
        rhs=_bicycle_rhs, params={"v": 6.0, "L": 1.0}, default_alpha=1.0,
        spec={"kind": "bundled", "name": "bicycle"}, state_names=("d_e", "theta_e"),
        valid_lb=(-math.inf, -math.inf), valid_ub=(1.0, math.inf),
    ),
    "cartpole": System(
        name="cartpole",
        formula=("x = [p, v, theta, omega];  push = (u + m_p l omega^2 sin(theta)) / (m_c + m_p);  "
                 "omega' = (g sin(theta) - cos(theta) push) / (l (4/3 - m_p cos(theta)^2 / (m_c + m_p)));  "
                 "p' = v;  v' = push - m_p l omega' cos(theta) / (m_c + m_p);  theta' = omega"),
        x_lb=(-1.0, -1.0, -0.5, -1.0), x_ub=(1.0, 1.0, 0.5, 1.0), u_lim=(10.0,),
        rhs=_cartpole_rhs, params={"m_c": 1.0, "m_p": 0.1, "l": 0.5, "g": 9.8}, default_alpha=1.0,
        spec={"kind": "bundled", "name": "cartpole"}, state_names=("p", "v", "theta", "omega"),
    ),
    "quadrotor": System(
        name="quadrotor",
        formula=("x = [x, y, theta, xdot, ydot, thetadot], thrusts m g / 2 + u_1 and m g / 2 + u_2;  "
                 "xddot = -sin(theta) (g + (u_1 + u_2) / m);  yddot = cos(theta) (g + (u_1 + u_2) / m) - g;  "
                 "thetaddot = l (u_1 - u_2) / I"),
        x_lb=(-0.75, -0.75, -math.pi / 4, -2.0, -2.0, -2.0), x_ub=(0.75, 0.75, math.pi / 4, 2.0, 2.0, 2.0),
        u_lim=(0.486 * 9.81 / 2, 0.486 * 9.81 / 2),
        rhs=_quadrotor_rhs, params={"m": 0.486, "l": 0.25, "I": 0.00383, "g": 9.81}, default_alpha=1.0,
        spec={"kind": "bundled", "name": "quadrotor"},
        state_names=("x", "y", "theta", "xdot", "ydot", "thetadot"),
    ),
    "unicycle": System(
        name="unicycle",
        formula=("x = [x_e, y_e, theta_e] (tracking error in the reference frame), v = v_r + u_1, "
                 "omega = omega_r + u_2;  x_e' = omega y_e - u_1 + v_r (cos(theta_e) - 1);  "
                 "y_e' = -omega x_e + v_r sin(theta_e);  theta_e' = -u_2"),
        x_lb=(-1.0, -1.0, -1.0), x_ub=(1.0, 1.0, 1.0), u_lim=(1.0, 2.0),
        rhs=_unicycle_rhs, params={"v_r": 1.0, "omega_r": 0.0}, default_alpha=1.0,
        spec={"kind": "bundled", "name": "unicycle"}, state_names=("x_e", "y_e", "theta_e"),
    ),
}


def _load_from_file(path_text: str, object_name: str) -> System:
    path = Path(path_text)
    if not path.is_file():
        raise InputError(f"system file not found: {path}")
    module_spec = importlib.util.spec_from_file_location(f"coils_user_system_{path.stem}", path)
    if module_spec is None or module_spec.loader is None:
        raise InputError(f"cannot import system file {path}")
    module = importlib.util.module_from_spec(module_spec)
    try:
        module_spec.loader.exec_module(module)
    except Exception as exc:  # the user's file: report its error in one line
        raise InputError(f"system file {path} failed to import: {type(exc).__name__}: {exc}") from None
    system = getattr(module, object_name, None)
    if not isinstance(system, System):
        raise InputError(f"{path} has no coils.System named {object_name!r}")
    spec = {"kind": "file", "path": str(path.resolve()), "object": object_name}
    return System(**{**{f: getattr(system, f) for f in system.__dataclass_fields__}, "spec": spec})


def system_names_in(path: Path) -> list[str]:
    """The names a Python file assigns a ``System(...)`` call to at its top level, read from its
    syntax tree (the file is not run)."""
    import ast

    try:
        tree = ast.parse(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, SyntaxError, ValueError):
        return []

    def builds_system(value: ast.AST | None) -> bool:
        func = value.func if isinstance(value, ast.Call) else None
        return (isinstance(func, ast.Name) and func.id == "System") or (
            isinstance(func, ast.Attribute) and func.attr == "System")

    names = []
    for node in tree.body:
        if isinstance(node, ast.Assign) and builds_system(node.value):
            names += [target.id for target in node.targets if isinstance(target, ast.Name)]
        elif isinstance(node, ast.AnnAssign) and builds_system(node.value) and isinstance(node.target, ast.Name):
            names.append(node.target.id)
    return names


def _name_the_object(path_text: str) -> str:
    """The message for a system file named without the System object in it."""
    path = Path(path_text)
    if not path.is_file():
        return f"system file not found: {path} (a system file is named as path/to/file.py:NAME)"
    found = system_names_in(path)
    listed = (f"; it defines {', '.join(found)}: e.g. {path_text}:{found[0]}" if found
              else "; no top-level NAME = System(...) was found in it")
    return f"name the coils.System object in the file too, as {path_text}:NAME{listed}"


def get_system(name_or_spec: str | Mapping[str, str] | System) -> System:
    """Return a system by bundled name, by ``"path/to/file.py:NAME"``, or by a stored spec.

    Raises
    ------
    InputError
        For an unknown name, a missing file or a file without a ``coils.System`` of that name.
    """
    if isinstance(name_or_spec, System):
        return name_or_spec
    if isinstance(name_or_spec, Mapping):
        kind = name_or_spec.get("kind")
        if kind == "bundled":
            return get_system(str(name_or_spec.get("name")))
        if kind == "file":
            return _load_from_file(str(name_or_spec.get("path")), str(name_or_spec.get("object")))
        raise InputError(f"unknown system spec {dict(name_or_spec)!r}")
    text = str(name_or_spec)
    if text in BUNDLED:
        return BUNDLED[text]
    if ":" in text and text.rsplit(":", 1)[0].endswith(".py"):
        path_text, object_name = text.rsplit(":", 1)
        if not object_name:
            raise InputError(_name_the_object(path_text))
        return _load_from_file(path_text, object_name)
    if text.endswith(".py"):
        raise InputError(_name_the_object(text))
    raise InputError(
        f"unknown system {text!r}: use one of {', '.join(BUNDLED)} or path/to/file.py:NAME")
