"""First-order forward-mode derivatives in the checker's interval arithmetic.

A :class:`Jet` encloses a function over boxes and its gradient: for every x of box b, the value
lies in ``value[b]`` and the gradient in ``grad[b]``. Each rule is the chain rule with every
factor enclosed over the box (the interval extension of the derivative, Moore, *Interval
Analysis*, 1966), so it holds for the C^1 functions a system's component form and the networks
build: the mean-value inclusion ``F(y) - F(x) in J(X) (y - x)`` of the Krawczyk test and of the
ellipsoid's decrease then uses these enclosures J(X).
"""
from __future__ import annotations

import numpy as np

from checker._arith import I, cos, exp, sin, sqrt, tan, tanh, tanh_slope


class Jet:
    """A value enclosure (B,) and a gradient enclosure (B, n), with outward-rounded rules."""

    __array_priority__ = 1001  # numpy scalars on the left defer to Jet's operators

    def __init__(self, value: I, grad: I):
        self.value, self.grad = value, grad

    @staticmethod
    def variables(lo: np.ndarray, hi: np.ndarray) -> list["Jet"]:
        """The coordinates x_i over the boxes [lo, hi] (B, n), gradients e_i."""
        n = lo.shape[1]
        return [Jet(I(lo[:, i], hi[:, i]), I(np.broadcast_to(np.eye(n)[i], lo.shape))) for i in range(n)]

    def _lift(self, other) -> "Jet":
        if isinstance(other, Jet):
            return other
        constant = I.of(other)
        shape = self.value.lo.shape
        return Jet(I(np.broadcast_to(constant.lo, shape), np.broadcast_to(constant.hi, shape)),
                   I(np.zeros(self.grad.lo.shape)))

    def _chain(self, value: I, slope: I) -> "Jet":
        """``g(self)`` from ``g``'s value and its derivative's enclosure over ``self.value``."""
        return Jet(value, slope[:, None] * self.grad)

    def __add__(self, other):
        other = self._lift(other)
        return Jet(self.value + other.value, self.grad + other.grad)

    __radd__ = __add__

    def __neg__(self):
        return Jet(-self.value, -self.grad)

    def __sub__(self, other):
        return self + (-self._lift(other))

    def __rsub__(self, other):
        return self._lift(other) - self

    def __mul__(self, other):
        other = self._lift(other)
        return Jet(self.value * other.value, self.grad * other.value[:, None] + other.grad * self.value[:, None])

    __rmul__ = __mul__

    def __truediv__(self, other):
        """``(a / b)' = (a' - (a / b) b') / b``."""
        other = self._lift(other)
        quotient = self.value / other.value
        return Jet(quotient, (self.grad - other.grad * quotient[:, None]) / other.value[:, None])

    def __rtruediv__(self, other):
        return self._lift(other) / self

    def __pow__(self, power: int):
        if power != 2:
            raise ArithmeticError("the checker supports x**2 only")
        return self._chain(self.value.square(), 2.0 * self.value)


class JetElementary:
    """The functions of a system's component form (``m.sin`` and so on) on jets."""

    @staticmethod
    def sin(x: Jet) -> Jet:
        return x._chain(sin(x.value), cos(x.value))

    @staticmethod
    def cos(x: Jet) -> Jet:
        return x._chain(cos(x.value), -sin(x.value))

    @staticmethod
    def tan(x: Jet) -> Jet:
        value = tan(x.value)
        return x._chain(value, 1.0 + value.square())

    @staticmethod
    def tanh(x: Jet) -> Jet:
        return x._chain(tanh(x.value), tanh_slope(x.value))

    @staticmethod
    def exp(x: Jet) -> Jet:
        value = exp(x.value)
        return x._chain(value, value)

    @staticmethod
    def sqrt(x: Jet) -> Jet:
        value = sqrt(x.value)
        return x._chain(value, 1.0 / (2.0 * value))  # a divisor containing 0 raises (no derivative at 0)
