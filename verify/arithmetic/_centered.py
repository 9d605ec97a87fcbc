"""Mean-value (centred) refinement of interval jets.

Plain interval propagation through a wide layer over-estimates its range by up to the ratio of
``sum_j |W_ij| |r_j|`` to the true variation (the wrapping effect), and the excess compounds
layer by layer; the slopes enclosed from those loose pre-activations then loosen every
Jacobian bound. The mean-value theorem gives a second enclosure that is tight for small boxes:
for every node F of the computation and every x in the box with centre c,

    F(x) = F(c) + grad F(xi) . (x - c)   for some xi in the box
         in  F(c) + grad_box . [lo - c, hi - c],

and likewise ``gradF(x) in gradF(c) + hess_box . [lo - c, hi - c]`` where a Hessian is carried.
(For the Lipschitz but non-smooth steps, ReLU and the eps_proj floor, the Clarke mean-value
inclusion gives the same; Clarke 1983, Thm. 2.6.5.) :class:`CenteredJet` evaluates every node
on the box and at the centre and keeps the intersection of both enclosures after every step,
so the refinement feeds the next layer's slope enclosures.
"""
from __future__ import annotations

from typing import Callable

import numpy as np

from verify.arithmetic._interval import Interval, Jet, intersect, round_down, round_up


class CenteredJet:
    """A box jet and the jet at the box centre, refined against each other after every step.

    ``box`` and ``centre`` are :class:`Jet` objects over the same variables; ``offset``
    (Interval [B, n]) encloses ``x - c`` for every x of the box.
    """

    __slots__ = ("box", "centre", "offset")
    __array_ufunc__ = None

    def __init__(self, box: Jet, centre: Jet, offset: Interval, refine: bool = True) -> None:
        self.box, self.centre, self.offset = box, centre, offset
        if refine:
            self.box = self._refined(box)

    @classmethod
    def variables(cls, lo: np.ndarray, hi: np.ndarray, order: int = 1) -> "CenteredJet":
        """Identity jets over boxes [lo, hi] (B, n)."""
        lo, hi = np.asarray(lo, np.float64), np.asarray(hi, np.float64)
        c = 0.5 * lo + 0.5 * hi  # lies in [lo, hi]; the offset below is rigorous whatever c is
        offset = Interval(round_down(lo - c), round_up(hi - c))
        return cls(Jet.variables(lo, hi, order), Jet.variables(c, c, order), offset, refine=False)

    # --- refinement ------------------------------------------------------------------
    def _mean_value(self, centre_part: Interval, slope: Interval) -> Interval:
        """``centre + slope . offset`` over the last axis of ``slope``."""
        shape = (self.offset.shape[0],) + (1,) * (slope.ndim - 2) + (self.offset.shape[1],)
        offset = Interval(self.offset.lo.reshape(shape), self.offset.hi.reshape(shape))
        return centre_part + (slope * offset).sum(-1)

    def _refined(self, box: Jet) -> Jet:
        val = intersect(box.val, self._mean_value(self.centre.val, box.grad))
        grad = box.grad
        if box.hess is not None and self.centre.grad is not None:
            grad = intersect(grad, self._mean_value(self.centre.grad, box.hess))
        return Jet(val, grad, box.hess)

    # --- structure -------------------------------------------------------------------
    @property
    def val(self) -> Interval:
        return self.box.val

    @property
    def grad(self) -> Interval:
        return self.box.grad

    @property
    def hess(self) -> Interval | None:
        return self.box.hess

    @property
    def shape(self) -> tuple[int, int]:
        return self.box.shape

    def map(self, fn: Callable[[Jet], Jet]) -> "CenteredJet":
        """Apply a Jet-to-Jet step to both parts and refine."""
        return CenteredJet(fn(self.box), fn(self.centre), self.offset)

    def component(self, i: int) -> "CenteredJet":
        return CenteredJet(self.box.component(i), self.centre.component(i), self.offset, refine=False)

    @staticmethod
    def stack(jets: list["CenteredJet"]) -> "CenteredJet":
        return CenteredJet(Jet.stack([j.box for j in jets]), Jet.stack([j.centre for j in jets]),
                           jets[0].offset, refine=False)

    def first_order(self) -> "CenteredJet":
        return CenteredJet(Jet(self.box.val, self.box.grad), Jet(self.centre.val, self.centre.grad),
                           self.offset, refine=False)

    # --- operations (each is a Jet operation on both parts) ---------------------------
    def affine(self, w, b=None) -> "CenteredJet":
        return self.map(lambda j: j.affine(w, b))

    def activation(self, name: str, d: float = 0.005) -> "CenteredJet":
        return self.map(lambda j: j.activation(name, d))

    def smooth_relu(self, d: float = 0.005) -> "CenteredJet":
        return self.map(lambda j: j.smooth_relu(d))

    def tanh(self) -> "CenteredJet":
        return self.map(Jet.tanh)

    def sin(self) -> "CenteredJet":
        return self.map(Jet.sin)

    def cos(self) -> "CenteredJet":
        return self.map(Jet.cos)

    def tan(self) -> "CenteredJet":
        return self.map(Jet.tan)

    def exp(self) -> "CenteredJet":
        return self.map(Jet.exp)

    def square(self) -> "CenteredJet":
        return self.map(Jet.square)

    def reciprocal(self) -> "CenteredJet":
        return self.map(Jet.reciprocal)

    def __pow__(self, p) -> "CenteredJet":
        return self.map(lambda j: j**p)

    def __neg__(self) -> "CenteredJet":
        return self.map(Jet.__neg__)

    def _binary(self, other, op) -> "CenteredJet":
        if isinstance(other, CenteredJet):
            return CenteredJet(op(self.box, other.box), op(self.centre, other.centre), self.offset)
        return self.map(lambda j: op(j, other))

    def __add__(self, other):
        return self._binary(other, lambda a, b: a + b)

    def __radd__(self, other):
        return self._binary(other, lambda a, b: b + a)

    def __sub__(self, other):
        return self._binary(other, lambda a, b: a - b)

    def __rsub__(self, other):
        return self._binary(other, lambda a, b: b - a)

    def __mul__(self, other):
        return self._binary(other, lambda a, b: a * b)

    def __rmul__(self, other):
        return self._binary(other, lambda a, b: b * a)

    def __truediv__(self, other):
        return self._binary(other, lambda a, b: a / b)

    def __rtruediv__(self, other):
        return self._binary(other, lambda a, b: b / a)
