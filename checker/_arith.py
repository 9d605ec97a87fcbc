"""The checker's own interval arithmetic: independent of ``verify`` by design.

Intervals are pairs of float64 arrays. Every basic operation is computed in round-to-nearest and
then widened outward by one ulp (``np.nextafter``): IEEE 754 rounds +, -, * and / correctly, so
the exact result lies inside. Library functions (tanh, exp, sin, cos, tan) are trusted only to
:data:`LIBM_ULPS` ulps and widened by that much. A matrix product uses the midpoint-radius form
with the a-priori bound ``gamma_n`` of a floating-point dot product (Higham, *Accuracy and
Stability of Numerical Algorithms*, eq. 3.4) added to the radius.
"""
from __future__ import annotations

import decimal

import numpy as np

#: Ulps of error allowed to a library function (glibc and numpy document at most 1-4).
LIBM_ULPS = 8
_U = 2.0**-53
_TINY = 2.0**-1000  # absolute slack: dwarfs every subnormal rounding error, below anything that matters


_SIGN = np.int64(-(2**63))
_MAGNITUDE = np.int64(2**63 - 1)
_INF_KEY = np.float64(np.inf).view(np.int64)


def _step(x, ulps: int):
    """``x`` moved by ``ulps`` floats (up for ulps > 0), the same as ``ulps`` calls of
    ``np.nextafter`` (saturating at +-inf; -0 and +0 are one float), in one pass for ulps > 1:
    float64 bit patterns, read as signed integers with the negative ones reflected, are ordered
    like the floats they encode and consecutive for consecutive floats (the sign bit and the
    magnitude: a negative float's key is minus its magnitude)."""
    x = np.asarray(x, dtype=np.float64)
    if abs(ulps) == 1:
        return np.nextafter(x, np.inf if ulps > 0 else -np.inf)
    bits = x.copy().view(np.int64)  # a copy is contiguous, and keeps a 0-d shape
    key = np.clip(np.where(bits < 0, -(bits & _MAGNITUDE), bits) + ulps, -_INF_KEY, _INF_KEY)
    return np.where(key < 0, (-key) | _SIGN, key).view(np.float64)


def _down(x, ulps: int = 1):
    return _step(x, -ulps)


def _up(x, ulps: int = 1):
    return _step(x, ulps)


class I:
    """An interval array ``[lo, hi]`` (broadcasting like numpy) with outward-rounded operations."""

    __array_priority__ = 1000  # numpy scalars on the left defer to I's operators

    def __init__(self, lo, hi=None):
        self.lo = np.asarray(lo, dtype=np.float64)
        self.hi = np.asarray(lo if hi is None else hi, dtype=np.float64)
        if np.any(np.isnan(self.lo) | np.isnan(self.hi)) or np.any(self.lo > self.hi):
            raise ArithmeticError("an enclosure lost its meaning (NaN or lo > hi)")

    @staticmethod
    def of(value) -> "I":
        return value if isinstance(value, I) else I(value, value)

    def __getitem__(self, index) -> "I":
        return I(self.lo[index], self.hi[index])

    def __add__(self, other):
        other = I.of(other)
        return I(_down(self.lo + other.lo), _up(self.hi + other.hi))

    __radd__ = __add__

    def __neg__(self):
        return I(-self.hi, -self.lo)

    def __sub__(self, other):
        return self + (-I.of(other))

    def __rsub__(self, other):
        return I.of(other) - self

    def __mul__(self, other):
        other = I.of(other)
        products = np.stack([self.lo * other.lo, self.lo * other.hi, self.hi * other.lo, self.hi * other.hi])
        products = np.where(np.isnan(products), 0.0, products)  # 0 * inf: the factor 0 is exact
        return I(_down(products.min(0)), _up(products.max(0)))

    __rmul__ = __mul__

    def __truediv__(self, other):
        other = I.of(other)
        if np.any((other.lo <= 0) & (other.hi >= 0)):
            raise ZeroDivisionError("a divisor's enclosure contains 0")
        quotients = np.stack([self.lo / other.lo, self.lo / other.hi, self.hi / other.lo, self.hi / other.hi])
        return I(_down(quotients.min(0)), _up(quotients.max(0)))

    def __rtruediv__(self, other):
        return I.of(other) / self

    def square(self) -> "I":
        low = np.where((self.lo <= 0) & (self.hi >= 0), 0.0, np.minimum(self.lo**2, self.hi**2))
        return I(np.maximum(_down(low), 0.0), _up(np.maximum(self.lo**2, self.hi**2)))  # squares are >= 0

    def __pow__(self, power: int):
        if power != 2:
            raise ArithmeticError("the checker supports x**2 only")
        return self.square()

    def arrange(self, shape_only) -> "I":
        """Both bounds rearranged by ``shape_only`` (a transpose or reshape: no arithmetic)."""
        return I(shape_only(self.lo), shape_only(self.hi))

    def sum(self, axis: int) -> "I":
        """Outward sum along ``axis`` (each partial sum widened)."""
        total = self[(slice(None),) * (axis % self.lo.ndim) + (0,)]
        for k in range(1, self.lo.shape[axis]):
            total = total + self[(slice(None),) * (axis % self.lo.ndim) + (k,)]
        return total


def matmul(x: I, weight: np.ndarray, bias: np.ndarray | None = None) -> I:
    """``x @ weight.T + bias`` for interval rows ``x`` (B, n) and a float matrix (m, n)."""
    weight = np.asarray(weight, dtype=np.float64)
    mid = 0.5 * (x.lo + x.hi)
    rad = _up(np.maximum(x.hi - mid, mid - x.lo))
    centre = mid @ weight.T
    spread = rad @ np.abs(weight).T
    gamma = 2 * (weight.shape[1] + 2) * _U  # covers both products and the bias addition
    error = gamma * (np.abs(mid) @ np.abs(weight).T + spread + (0.0 if bias is None else np.abs(bias)))
    if bias is not None:
        centre = centre + bias
    spread = _up(_up(spread + error) + _TINY, 2)
    return I(_down(centre - spread), _up(centre + spread))


def stack(parts: list, axis: int) -> I:
    """Intervals (or floats) stacked along a new ``axis``, as ``np.stack``."""
    parts = [I.of(part) for part in parts]
    return I(np.stack(np.broadcast_arrays(*[p.lo for p in parts]), axis),
             np.stack(np.broadcast_arrays(*[p.hi for p in parts]), axis))


def positive_definite(m: I) -> np.ndarray:
    """Whether every symmetric matrix in each interval matrix of ``m`` (..., n, n) is positive
    definite (a proof where True). Taking ``m``'s symmetric part ``[m] ∩ [m]^T`` with midpoint C
    and radius R, every such A = C + D has ``|D| <= R``, so ``lambda_min(A) >= lambda_min(C) - r``
    with ``r >= ||R||_F >= ||D||_2`` (Weyl; Rump 2006 proves definiteness the same way); and
    ``C - r I`` is positive definite where its Cholesky factorisation in interval arithmetic
    meets only positive pivots (Alefeld and Mayer 1993: each point matrix's factors lie in the
    interval ones)."""
    lo = np.maximum(m.lo, np.swapaxes(m.lo, -1, -2))
    hi = np.minimum(m.hi, np.swapaxes(m.hi, -1, -2))
    if np.any(lo > hi):
        return np.zeros(m.lo.shape[:-2], dtype=bool)  # no symmetric matrix inside: nothing to prove
    centre = 0.5 * lo + 0.5 * hi
    radius = I(_up(np.maximum(hi - centre, centre - lo)))
    n = lo.shape[-1]
    squares = radius.square().arrange(lambda a: a.reshape(*a.shape[:-2], n * n)).sum(axis=-1)
    r = sqrt(I(squares.hi)).hi
    return _cholesky_positive(I(centre) - I(r)[..., None, None] * np.eye(n))


def _cholesky_positive(t: I) -> np.ndarray:
    """Whether the interval Cholesky factorisation of the (..., n, n) matrices ``t`` (read from
    the lower triangle) meets only pivots with positive lower bounds."""
    n = t.lo.shape[-1]
    ok = np.ones(t.lo.shape[:-2], dtype=bool)
    factor = {}
    for j in range(n):
        pivot = t[..., j, j]
        for k in range(j):
            pivot = pivot - factor[j, k].square()
        ok &= pivot.lo > 0
        factor[j, j] = sqrt(I(np.where(ok, pivot.lo, 1.0), np.where(ok, pivot.hi, 1.0)))  # failed: any value
        for i in range(j + 1, n):
            entry = t[..., i, j]
            for k in range(j):
                entry = entry - factor[i, k] * factor[j, k]
            factor[i, j] = entry / factor[j, j]
    return ok


def _libm(function, lo, hi) -> I:
    """A monotone nondecreasing library function on [lo, hi], widened by :data:`LIBM_ULPS`."""
    return I(_down(function(lo), LIBM_ULPS) - _TINY, _up(function(hi), LIBM_ULPS) + _TINY)


def tanh(x: I) -> I:
    out = _libm(np.tanh, x.lo, x.hi)
    return I(np.maximum(out.lo, -1.0), np.minimum(out.hi, 1.0))


def exp(x: I) -> I:
    out = _libm(np.exp, x.lo, x.hi)
    return I(np.maximum(out.lo, 0.0), out.hi)


def sqrt(x: I) -> I:
    if np.any(x.lo < 0):
        raise ArithmeticError("sqrt of an enclosure with negative values")
    return I(_down(np.sqrt(x.lo)), _up(np.sqrt(x.hi)))  # sqrt is correctly rounded


def tanh_slope(x: I) -> I:
    """``1 - tanh^2`` on [lo, hi]: largest at the point nearest 0, smallest at the farthest."""
    near = np.where((x.lo <= 0) & (x.hi >= 0), 0.0, np.minimum(np.abs(x.lo), np.abs(x.hi)))
    far = np.maximum(np.abs(x.lo), np.abs(x.hi))
    t_near, t_far = tanh(I(near, near)), tanh(I(far, far))
    return I(np.maximum(_down(1.0 - t_far.hi**2, 2), 0.0), np.minimum(_up(1.0 - t_near.lo**2, 2), 1.0))


def smooth_relu(x: I, d: float) -> I:
    """``0`` below 0, ``z^2 / (2 d)`` on (0, d), ``z - d/2`` above: nondecreasing."""
    def value(z):
        return np.where(z <= 0.0, 0.0, np.where(z < d, z * z / (2.0 * d), z - 0.5 * d))
    return I(np.maximum(_down(value(x.lo), 3) - _TINY, 0.0), _up(value(x.hi), 3) + _TINY)


def smooth_relu_slope(x: I, d: float) -> I:
    """``clip(z / d, 0, 1)``: nondecreasing."""
    return I(np.clip(_down(x.lo / d), 0.0, 1.0), np.clip(_up(x.hi / d), 0.0, 1.0))


def _periodic(x: I, peaks: float, function) -> I:
    """sin or cos on [lo, hi]: the endpoint values, and +-1 wherever a peak ``peaks + k pi``
    (a maximum for even k) may lie inside (tested with slack, so a near miss counts as inside)."""
    values = np.stack([function(x.lo), function(x.hi)])
    lo, hi = _down(values.min(0), LIBM_ULPS) - _TINY, _up(values.max(0), LIBM_ULPS) + _TINY
    first = np.ceil((x.lo - peaks) / np.pi - 1e-9)
    last = np.floor((x.hi - peaks) / np.pi + 1e-9)
    has_peak = last >= first
    has_max = has_peak & ((last > first) | (np.mod(first, 2) == 0))
    has_min = has_peak & ((last > first) | (np.mod(first, 2) == 1))
    return I(np.where(has_min, -1.0, np.maximum(lo, -1.0)), np.where(has_max, 1.0, np.minimum(hi, 1.0)))


def sin(x: I) -> I:
    return _periodic(x, np.pi / 2, np.sin)


def cos(x: I) -> I:
    return _periodic(x, 0.0, np.cos)


def tan(x: I) -> I:
    """tan on [lo, hi] inside one branch: a pole within (or within 1e-9 of) it is refused."""
    first = np.ceil((x.lo - np.pi / 2) / np.pi - 1e-9)
    last = np.floor((x.hi - np.pi / 2) / np.pi + 1e-9)
    if np.any(last >= first):
        raise ArithmeticError("tan: an enclosure may contain a pole")
    return _libm(np.tan, x.lo, x.hi)


class Elementary:
    """The functions a system's component-form right-hand side calls (``m.sin`` and so on)."""

    sin, cos, tan, tanh, exp, sqrt = staticmethod(sin), staticmethod(cos), staticmethod(tan), \
        staticmethod(tanh), staticmethod(exp), staticmethod(sqrt)


def printed(value: float, side: str, digits: int = 6) -> str:
    """``value`` for a sentence on its proven side: rounded ``"up"`` or ``"down"`` to ``digits``
    significant digits on its exact binary value, or ``"exact"``ly (the shortest decimal that
    reads back as the same float)."""
    if side == "exact" or not np.isfinite(value):
        return repr(float(value))
    mode = decimal.ROUND_CEILING if side == "up" else decimal.ROUND_FLOOR
    rounded = decimal.Context(prec=digits, rounding=mode).plus(decimal.Decimal(float(value))).normalize()
    return format(rounded, "f" if rounded == 0 or 1e-4 <= abs(rounded) < 1e6 else "e")
