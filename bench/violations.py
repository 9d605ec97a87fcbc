"""Where a trained model's V stops decreasing along the true closed loop: a search, not a proof.

For a model file and its system, prints estimates (never bounds) of what the grid check will
meet, in a few minutes instead of a verification's quarter of an hour. Two searches of
projected signed-gradient ascent of ``Vdot / V`` along the true closed loop, kept in X and
outside the grid check's excluded ball (radius 0.05 x the half-width of X, as coils-verify's
default): 30 steps from 200,000 states at 1-1.6 times the ball's radius, and 40 steps from 50,000
states at 0.05-1 half-widths of X per axis (denser inwards), the last 25 also descending
``log V``. Every state met with the true ``Vdot >= 0`` (in float64, at one point: a violation
of the size of rounding counts too) is a violation; printed:

* the smallest V at a violation within 2 ball radii of the origin (``next to the ball``) and
  beyond (``farther``), with the distance where it lies;
* the largest V sampled on the ball's sphere (200,000 states).

The grid check certifies no level at or above the smallest V at a violation, and needs a level
above V's bound on the ball: where a smallest V is below ``V on ball`` no certificate can follow.
None found proves nothing.

Usage::

    PYTHONPATH=. python bench/violations.py reports/cartpole/model.pt --system cartpole
"""
from __future__ import annotations

import argparse
import math

import torch

from coils.checkpoint import load_model
from coils.closed_loop import EXCLUDED_FRACTION
from coils.train import _half_widths

NEAR = 2.0                # "next to the ball": within this many ball radii of the origin
OUTSIDE = 1.0001          # states are kept at least this many ball radii from the origin


def _search(model, starts: torch.Tensor, steps: int, step: torch.Tensor, ball: float, box,
            generator: torch.Generator, found: dict, descend_after: int | None = None) -> None:
    """Ascend from ``starts``; into ``found`` (near: bool) -> [smallest V, its distance, count],
    the states met with the true Vdot >= 0."""
    system = model.system
    x = starts
    for k in range(steps):
        x = x.detach().requires_grad_(True)
        value, grad = model.lyapunov(x)
        objective = (grad * system.f(x, model.u_star(x))).sum(-1) / value
        if descend_after is not None and k >= descend_after:
            objective = objective - 2.0 * torch.log(value)
        (ascent,) = torch.autograd.grad(objective.sum(), x)
        x = x.detach() + step * ascent.sign() * torch.rand(len(x), 1, generator=generator, dtype=x.dtype)
        norm = x.norm(dim=1, keepdim=True)
        x = torch.where(norm < ball * OUTSIDE, x / norm * ball * OUTSIDE, x).clamp(*box)
        with torch.no_grad():
            value, grad = model.lyapunov(x)
            bad = (grad * system.f(x, model.u_star(x))).sum(-1) >= 0
            distance = x.norm(dim=1) / ball
        for near in (True, False):
            where = bad & ((distance < NEAR) == near)
            if where.any():
                entry = found.setdefault(near, [math.inf, math.nan, 0])
                k = int(torch.argmin(torch.where(where, value, torch.inf)))
                if float(value[k]) < entry[0]:
                    entry[:2] = float(value[k]), float(distance[k])
                entry[2] += int(where.sum())


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("model")
    p.add_argument("--system", help="the system (default: the one recorded in the model file)")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    model = load_model(args.model, args.system).double()
    for parameter in model.parameters():
        parameter.requires_grad_(False)
    system, n = model.system, model.state_dim
    half = _half_widths(system, torch.float64)
    box = (torch.as_tensor(system.x_lb, dtype=torch.float64), torch.as_tensor(system.x_ub, dtype=torch.float64))
    ball = EXCLUDED_FRACTION * system.half_width
    generator = torch.Generator().manual_seed(args.seed)

    def directions(count: int) -> torch.Tensor:
        d = torch.randn(count, n, generator=generator, dtype=torch.float64)
        return d / d.norm(dim=1, keepdim=True)

    near = directions(200_000) * ball * (OUTSIDE + 0.6 * torch.rand(200_000, 1, generator=generator,
                                                                      dtype=torch.float64))
    found: dict = {}
    _search(model, near.clamp(*box), 30, torch.tensor(0.04 * ball), ball, box, generator, found)
    radii = 0.05 + 0.95 * torch.rand(50_000, 1, generator=generator, dtype=torch.float64) ** 2
    far = (directions(50_000) * radii * half).clamp(*box)
    _search(model, far, 40, 0.01 * half, ball, box, generator, found, descend_after=15)
    with torch.no_grad():
        on_ball = float(model.V(directions(200_000) * ball).max())
    print(f"{args.model} ({system.name}), estimates (ball radius {ball:g}):")
    for near, label in ((True, f"next to the ball (< {NEAR:g} radii)"), (False, "farther")):
        if near in found:
            v, distance, count = found[near]
            print(f"  {label}: smallest V at a violation {v:.4g}, at {distance:.3g} ball radii "
                  f"({count} violations met, counted per step)")
        else:
            print(f"  {label}: no violation met")
    print(f"  V on ball: largest sampled {on_ball:.4g}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
