"""Reference derivatives by autograd, shared by the enclosure and Theorem-2 tests of verify/."""
from __future__ import annotations

import torch


def value_and_jacobian(fn, inputs):
    """fn: list of (N, p_i) tensors -> (N, q); returns value (N, q) and Jacobian (N, q, sum p_i).

    Rows are independent (the model's shared offsets are evaluated at constants), so the
    Jacobian of row j is the gradient of the summed output component with respect to row j.
    """
    leaves = [torch.tensor(a, dtype=torch.float64, requires_grad=True) for a in inputs]
    out = fn(*leaves)
    rows = []
    for i in range(out.shape[1]):
        grads = torch.autograd.grad(out[:, i].sum(), leaves, retain_graph=True, allow_unused=True)
        rows.append(torch.cat([torch.zeros_like(l) if g is None else g for g, l in zip(grads, leaves)], -1))
    return out.detach().numpy(), torch.stack(rows, 1).detach().numpy()
