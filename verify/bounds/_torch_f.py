"""Calling a user's ``torch_f`` from the data checks (docs/design.md section 6.7, "Stated bounds
and labels that torch_f refutes").

A system given as a torch function is asked for its values at the samples and for its Jacobian
at random points. The call is made in float64 and, where torch_f cannot compute in it (a learned
simulator with float32 weights), again in float32. Whatever else it does - raises, returns
something that is not a real floating-point tensor of shape (B, n) - is one clear input error, never a silent skip:
a check that could not ask torch_f must not read as one that did.
"""
from __future__ import annotations

import numpy as np
import torch

from coils.errors import InputError
from coils.systems import System


def torch_f_at(system: System, points: np.ndarray, grad: bool = False) -> tuple[torch.Tensor, torch.Tensor]:
    """``(z, torch_f(z[:, :n], z[:, n:]))`` with ``z`` the points (B, n + m) as a tensor, in
    float64 or else float32 (``grad``: z requires grad, for autograd). Raises InputError (one
    line) where torch_f fails in both or returns no real floating-point tensor of shape (B, n)."""
    n = system.state_dim
    failures = []
    for dtype in (torch.float64, torch.float32):
        z = torch.tensor(np.asarray(points, dtype=np.float64), dtype=dtype, requires_grad=grad)
        try:
            with torch.set_grad_enabled(grad):
                values = system.torch_f(z[:, :n], z[:, n:])
        except Exception as exc:  # noqa: BLE001 - a user's function may raise anything
            failures.append(f"{dtype}: {type(exc).__name__}: {' '.join(str(exc).split())[:120]}")
            continue
        if (not isinstance(values, torch.Tensor) or tuple(values.shape) != (len(z), n)
                or not values.is_floating_point()):
            shape = f"{tuple(values.shape)} of {values.dtype}" if isinstance(values, torch.Tensor) else \
                type(values).__name__
            raise InputError(f"the system's torch_f must return a real floating-point torch tensor of shape (B, {n}); "
                             f"on {len(z)} samples it returned {shape}")
        return z, values
    raise InputError(f"the system's torch_f cannot be evaluated on the samples ({'; '.join(failures)})")
