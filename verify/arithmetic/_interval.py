"""Rigorous vectorised interval arithmetic and Taylor jets in float64 with outward rounding.

Rounding model (IEEE 754 binary64, round to nearest, unit roundoff ``u = 2**-53``, smallest
subnormal ``eta = 2**-1074``):

* ``+ - * /`` and ``sqrt`` are correctly rounded, so the exact result of one operation lies
  between the neighbouring floats of the computed ``fl(r)``. Every rounded operation below is
  followed by an outward step of at least one float (:func:`round_down`, :func:`round_up`).
* Dot products of length ``k``, evaluated in any order (BLAS, blocking, FMA), satisfy
  ``|fl(x.y) - x.y| <= gamma_k |x|.|y| + k eta`` with ``gamma_k = k u / (1 - k u)``
  (Higham, *Accuracy and Stability of Numerical Algorithms*, 2nd ed., Lemma 3.1 and Sec. 3.1;
  the ``k eta`` term covers gradual underflow). :meth:`Interval.matmul_point` derives its
  radius from this bound.
* Library functions (``np.tanh``, ``np.sin``, ``np.cos``, ``np.tan``, ``np.exp``, ``np.cosh``; SIMD
  SVML kernels with a documented error of at most 4 ulp) are widened by ``8 ulp`` relative
  (``8 * 2**-52 * |y|``) plus ``8 eta`` absolute, twice the documented error (measured on this
  machine against mpmath: at most 1.13 ulp), then clipped to the function's known range.
* Every absolute ``eta`` term above is applied as :data:`ROUNDING_FLOOR` (``2**-400``), larger and
  therefore still sound, which keeps enclosures out of the slow subnormal range.

Enclosures of non-monotone functions use their critical points; a critical point is taken as
present whenever the interval meets a ``1e-9`` neighbourhood of it, which only adds the (global)
extreme value and is therefore always sound.

A :class:`Jet` encloses, over a box, the value, gradient and optionally Hessian of a vector
function (forward-mode automatic differentiation on intervals). At the kinks of the smoothed
ReLU, ``sigma''`` is enclosed by ``[0, 1/d]``, the Clarke generalised derivative of the
Lipschitz ``sigma'``; the Hessian enclosure is therefore valid for mean-value arguments on
gradients (Clarke, *Optimization and Nonsmooth Analysis*, Thm. 2.6.5).
"""

from __future__ import annotations

import numbers

import numpy as np

U = 2.0**-53
ETA = 2.0**-1074
#: Absolute part of every outward rounding step, in place of ``eta``: larger, hence still an
#: outward step, and far above the subnormal range, so that thin enclosures (radius 0 rounded
#: up) never carry subnormal radii: a multiplication with a subnormal operand or result is 15
#: times slower on this machine (*measured*), and thin point evaluations were 3-6x slower for
#: it. 2**-400 (1e-120) stays normal through products of two such numbers.
ROUNDING_FLOOR = 2.0**-400
_LIB_REL = 8 * 2.0**-52
_LIB_ABS = 8 * ROUNDING_FLOOR
_BIG = 1.7e308
_FUZZ = 1e-9
_TRIG_MAX_ARG = 1e6
_TANH_D2_CRIT = 0.6584789484624084  # atanh(1/sqrt(3)), the extrema of tanh''
_TANH_D2_MAX = 0.7698003589195012  # >= 4 / (3 sqrt(3)) = max |tanh''|
_TANH_D3_MAX = 0.6666666666666667  # >= 2/3, the maximum of the third derivative of tanh


def round_up(x):
    """An upper bound, at least the next float above ``x``, of any real that rounds to ``x``.

    ``fl(x + fl(fl(|x| 2**-52) + f))`` with ``f`` = :data:`ROUNDING_FLOOR` ``>= eta``: for
    normal ``x`` the offset is at least the gap ``2**(e-52)`` to the next float (a power of two,
    so the rounded product is not below it), for subnormal ``x`` at least ``eta``; rounding is
    monotone, so the rounded sum is at least the next float. ``-inf`` (where the sum is
    ``-inf + inf``) and NaN map to ``+inf``. One array, updated in place.
    """
    y = np.abs(x, dtype=np.float64)
    y *= 2.0**-52
    y += ROUNDING_FLOOR
    with np.errstate(over="ignore", invalid="ignore"):
        y += x
    return _nan_to(y, np.inf) if np.isnan(y).any() else y


def round_down(x):
    """A lower bound, at most the next float below ``x``, of any real that rounds to ``x``
    (``+inf`` and NaN map to ``-inf``)."""
    y = np.abs(x, dtype=np.float64)
    y *= -(2.0**-52)
    y -= ROUNDING_FLOOR
    with np.errstate(over="ignore", invalid="ignore"):
        y += x
    return _nan_to(y, -np.inf) if np.isnan(y).any() else y


def gamma(k: int) -> float:
    """Upper bound (rounded up) of ``gamma_k = k u / (1 - k u)`` (Higham, eq. 3.8)."""
    ku = k * U
    if not 0 <= ku < 0.5:
        raise ValueError(f"gamma_k needs k u < 1/2, got k = {k}")
    return float(round_up(ku / round_down(1.0 - ku)))


def _nan_to(x: np.ndarray, value: float) -> np.ndarray:
    return np.where(np.isnan(x), value, x)


def _lib_lo(y: np.ndarray) -> np.ndarray:
    """Lower bound of the true value of a library function whose float result is ``y``."""
    with np.errstate(invalid="ignore"):  # inf - inf where y = +inf, replaced below
        lo = round_down(y - (np.abs(y) * _LIB_REL + _LIB_ABS))
    return np.where(np.isposinf(y), _BIG, lo)


def _lib_hi(y: np.ndarray) -> np.ndarray:
    """Upper bound of the true value of a library function whose float result is ``y``."""
    with np.errstate(invalid="ignore"):  # -inf + inf where y = -inf, replaced below
        hi = round_up(y + (np.abs(y) * _LIB_REL + _LIB_ABS))
    return np.where(np.isneginf(y), -_BIG, hi)


def _sum_with_error(x: np.ndarray, axis: int) -> tuple[np.ndarray, np.ndarray]:
    """``fl(sum x)`` and an upper bound of its error: ``gamma_{2n} fl(sum |x|)``, rounded up.

    With ``S = sum x`` and ``A = sum |x|``: ``|fl(S) - S| <= gamma_{n-1} A`` and
    ``A <= fl(A) / (1 - gamma_{n-1})``; ``gamma_{n-1} / (1 - gamma_{n-1}) <= gamma_{2n}``.
    Additions are exact in the subnormal range, so no underflow term is needed.
    """
    n = x.shape[axis]
    s = np.sum(x, axis=axis)
    err = round_up(np.sum(np.abs(x), axis=axis) * gamma(2 * max(n, 1)))
    return s, _nan_to(err, np.inf)


class Interval:
    """Array of closed intervals ``[lo, hi]`` (float64, broadcasting like numpy arrays).

    Every operation returns an enclosure of the exact real result for all arguments in the
    operand intervals (inclusion isotonicity), with outward rounding. Python numbers and
    float64 arrays are taken as exact point values.
    """

    __slots__ = ("lo", "hi")
    __array_ufunc__ = None

    def __init__(self, lo, hi=None) -> None:
        lo = np.asarray(lo, dtype=np.float64)
        hi = lo if hi is None else np.asarray(hi, dtype=np.float64)
        lo, hi = (np.array(a) for a in np.broadcast_arrays(lo, hi))
        if np.any(np.isnan(lo)) or np.any(np.isnan(hi)) or np.any(lo > hi):
            raise ValueError("an interval needs lo <= hi and no NaN")
        self.lo = lo
        self.hi = hi

    @classmethod
    def _raw(cls, lo: np.ndarray, hi: np.ndarray) -> "Interval":
        obj = object.__new__(cls)
        obj.lo = lo
        obj.hi = hi
        return obj

    # --- structure -------------------------------------------------------------------
    @property
    def shape(self) -> tuple[int, ...]:
        return self.lo.shape

    @property
    def ndim(self) -> int:
        return self.lo.ndim

    def __getitem__(self, key) -> "Interval":
        return Interval._raw(self.lo[key], self.hi[key])

    def __repr__(self) -> str:
        return f"Interval(lo={self.lo!r}, hi={self.hi!r})"

    def moveaxis(self, source: int, destination: int) -> "Interval":
        """Interval view with an axis moved (numpy ``moveaxis``)."""
        return Interval._raw(np.moveaxis(self.lo, source, destination), np.moveaxis(self.hi, source, destination))

    @staticmethod
    def concatenate(parts: list["Interval"], axis: int = 0) -> "Interval":
        """Concatenate intervals along an existing axis."""
        return Interval._raw(np.concatenate([p.lo for p in parts], axis), np.concatenate([p.hi for p in parts], axis))

    # --- descriptors -----------------------------------------------------------------
    @property
    def mid(self) -> np.ndarray:
        """Float midpoint (finite where both ends are; 0 elsewhere). Not a bound."""
        c = 0.5 * self.lo + 0.5 * self.hi
        return c if np.isfinite(np.sum(c)) else np.where(np.isfinite(c), c, 0.0)

    @property
    def rad(self) -> np.ndarray:
        """Upper bound ``r`` with ``[lo, hi]`` inside ``[mid - r, mid + r]``."""
        return self.mid_rad()[1]

    def mid_rad(self) -> tuple[np.ndarray, np.ndarray]:
        """``(mid, rad)`` with the midpoint computed once."""
        c = self.mid
        return c, round_up(np.maximum(self.hi - c, c - self.lo))  # exact <= next float above max

    @property
    def width(self) -> np.ndarray:
        """Upper bound of ``hi - lo``."""
        return round_up(self.hi - self.lo)

    def mag(self) -> np.ndarray:
        """``max |x|`` over the interval (exact)."""
        return np.maximum(np.abs(self.lo), np.abs(self.hi))

    def contains(self, x) -> np.ndarray:
        """Elementwise ``lo <= x <= hi``."""
        x = np.asarray(x, dtype=np.float64)
        return (self.lo <= x) & (x <= self.hi)

    def hull(self, other: "Interval") -> "Interval":
        """Smallest interval containing both operands."""
        other = _as_interval(other)
        return Interval._raw(np.minimum(self.lo, other.lo), np.maximum(self.hi, other.hi))

    # --- arithmetic ------------------------------------------------------------------
    def __neg__(self) -> "Interval":
        return Interval._raw(-self.hi, -self.lo)

    def __add__(self, other) -> "Interval":
        other = _as_interval(other)
        if other is NotImplemented:
            return other
        return Interval._raw(round_down(self.lo + other.lo), round_up(self.hi + other.hi))

    __radd__ = __add__

    def __sub__(self, other) -> "Interval":
        other = _as_interval(other)
        if other is NotImplemented:
            return other
        return Interval._raw(round_down(self.lo - other.hi), round_up(self.hi - other.lo))

    def __rsub__(self, other) -> "Interval":
        other = _as_interval(other)
        if other is NotImplemented:
            return other
        return other - self

    def __mul__(self, other) -> "Interval":
        other = _as_interval(other)
        if other is NotImplemented:
            return other
        if self.lo.size <= other.lo.size and np.all(self.lo >= 0):
            return _mul_nonneg(self, other)
        if other.lo.size < self.lo.size and np.all(other.lo >= 0):
            return _mul_nonneg(other, self)
        p1, p2, p3, p4 = (self.lo * other.lo, self.lo * other.hi, self.hi * other.lo, self.hi * other.hi)
        # A NaN product is 0 * inf from an unbounded end: the exact set product there is
        # attained by another product (0 or +-inf), so fmin / fmax may ignore it.
        lo = np.fmin(np.fmin(p1, p2), np.fmin(p3, p4))
        hi = np.fmax(np.fmax(p1, p2), np.fmax(p3, p4))
        if np.isnan(lo).any() or np.isnan(hi).any():  # all four NaN: [0, 0] times [-inf, inf]
            lo, hi = _nan_to(lo, 0.0), _nan_to(hi, 0.0)
        return Interval._raw(round_down(lo), round_up(hi))

    __rmul__ = __mul__

    def __truediv__(self, other) -> "Interval":
        other = _as_interval(other)
        if other is NotImplemented:
            return other
        if np.any((other.lo <= 0.0) & (other.hi >= 0.0)):
            raise ZeroDivisionError("interval divisor contains 0")
        with np.errstate(over="ignore"):  # an overflow to +-inf is still an enclosure
            quotients = (self.lo / other.lo, self.lo / other.hi, self.hi / other.lo, self.hi / other.hi)
        q1, q2, q3, q4 = quotients
        lo = _nan_to(np.minimum(np.minimum(q1, q2), np.minimum(q3, q4)), -np.inf)
        hi = _nan_to(np.maximum(np.maximum(q1, q2), np.maximum(q3, q4)), np.inf)
        return Interval._raw(round_down(lo), round_up(hi))

    def __rtruediv__(self, other) -> "Interval":
        other = _as_interval(other)
        if other is NotImplemented:
            return other
        return other / self

    def __pow__(self, p) -> "Interval":
        return _integer_power(self, p)

    def square(self) -> "Interval":
        """``{x**2}``: tighter than ``x * x`` when the interval contains 0."""
        lo2 = self.lo * self.lo
        hi2 = self.hi * self.hi
        lo = np.where(self.lo >= 0, lo2, np.where(self.hi <= 0, hi2, 0.0))
        hi = np.where(self.lo >= 0, hi2, np.where(self.hi <= 0, lo2, np.maximum(lo2, hi2)))
        return Interval._raw(np.maximum(round_down(lo), 0.0), round_up(hi))

    def reciprocal(self) -> "Interval":
        """``1 / x`` for an interval that excludes 0."""
        return 1.0 / self

    def sum(self, axis: int = -1) -> "Interval":
        """Enclosure of the sum along ``axis`` (error bound of :func:`_sum_with_error`)."""
        s_lo, e_lo = _sum_with_error(self.lo, axis)
        s_hi, e_hi = _sum_with_error(self.hi, axis)
        return Interval._raw(round_down(s_lo - e_lo), round_up(s_hi + e_hi))

    def matmul_point(self, w: np.ndarray) -> "Interval":
        """Enclosure of ``x @ W.T`` for intervals ``x`` [..., k] and a point matrix ``W`` [m, k].

        Midpoint-radius form: with ``c = mid``, ``r = rad``, the exact set lies in
        ``W c +- |W| r``. The computed ``M = fl(c W^T)`` and ``T = fl(r |W|^T)`` satisfy
        ``|M - W c| <= gamma_k |W||c| + k eta`` and ``|W| r <= (T + k eta) / (1 - gamma_k)``
        (Higham, Lemma 3.1, any summation order). With ``g = max_i (|c_i| + r_i)`` and
        ``n_j = sum_i |W_ji|`` (``|W|(|c| + r) <= n g``), the radius
        ``T + gamma_{2k} (1 + gamma_k) n g + 3 k eta`` (each operation rounded up) encloses
        everything, using ``gamma_k / (1 - gamma_k) <= gamma_{2k}`` and
        ``T <= (1 + gamma_k) |W| r + k eta``. For thin inputs (radii at rounding level) ``T``
        is replaced by the upper bound ``max(r) n`` of ``|W| r``, which saves a product.
        """
        w = np.asarray(w, dtype=np.float64)
        out_dim, k = w.shape
        lead = self.shape[:-1]
        flat = Interval._raw(self.lo.reshape(-1, k), self.hi.reshape(-1, k))  # contiguous for BLAS
        c, r = flat.mid_rad()
        aw = np.abs(w)
        m = c @ w.T
        # exact row sums <= fl (1 + gamma_2k); the extra (1 + gamma_k) from T: factor 1 + 4 gamma_2k
        row_sums = round_up(aw.sum(axis=1) * round_up(1.0 + 4.0 * gamma(2 * k)))
        r_max = np.max(r, axis=1, keepdims=True, initial=0.0)
        if np.all(r_max <= 2.0**-40 * np.max(np.abs(c), axis=1, keepdims=True, initial=0.0)):
            t = round_up(r_max * row_sums)  # thin inputs: |W| r <= max(r) n, no second product
        else:
            t = r @ aw.T
            if not np.all(np.isfinite(r)):
                t = _nan_to(t, np.inf)  # inf * 0 from an unbounded input
        scale = round_up(np.max(np.abs(c) + r, axis=1, keepdims=True, initial=0.0))
        slack = round_up(round_up(gamma(2 * k) * round_up(scale * row_sums)) + 3 * k * ROUNDING_FLOOR)
        rad = round_up(t + slack)
        shape = lead + (out_dim,)
        return Interval._raw(round_down(m - rad).reshape(shape), round_up(m + rad).reshape(shape))

    # --- elementwise functions (see the module functions) -----------------------------
    def sin(self) -> "Interval":
        return sin(self)

    def cos(self) -> "Interval":
        return cos(self)

    def tan(self) -> "Interval":
        return tan(self)

    def tanh(self) -> "Interval":
        return tanh(self)

    def exp(self) -> "Interval":
        return exp(self)

    def sqrt(self) -> "Interval":
        return sqrt(self)


def _mul_nonneg(a: Interval, x: Interval) -> Interval:
    """``a * x`` for ``a >= 0``: the extremes of the bilinear product pick ``a``'s end by the sign of ``x``."""
    lo = x.lo * np.where(x.lo >= 0, a.lo, a.hi)
    hi = x.hi * np.where(x.hi >= 0, a.hi, a.lo)
    if np.isnan(lo).any() or np.isnan(hi).any():  # 0 * inf: the exact set product there is 0
        lo, hi = _nan_to(lo, 0.0), _nan_to(hi, 0.0)
    return Interval._raw(round_down(lo), round_up(hi))


def _as_interval(x):
    """Interval operand, or NotImplemented for types handled elsewhere (e.g. Jet)."""
    if isinstance(x, Interval):
        return x
    if isinstance(x, numbers.Integral) and not isinstance(x, bool) and float(x) != x:
        v = float(x)
        return Interval._raw(np.asarray(round_down(v)), np.asarray(round_up(v)))
    if isinstance(x, (numbers.Real, np.ndarray)):
        a = np.asarray(x, dtype=np.float64)
        return Interval._raw(a, a)
    return NotImplemented


def _integer_power(x, p):
    """``x**p`` for a positive integer ``p``; odd powers of intervals use monotonicity."""
    if not isinstance(p, numbers.Integral) or isinstance(p, bool) or p < 1:
        raise ValueError(f"only positive integer powers are supported, got {p!r}")
    if isinstance(x, Interval) and p % 2 == 1:
        lo = _power_chain(Interval._raw(x.lo, x.lo), p).lo
        hi = _power_chain(Interval._raw(x.hi, x.hi), p).hi
        return Interval._raw(lo, hi)
    result = _power_chain(x, p)
    if isinstance(x, Interval) and p % 2 == 0:
        return Interval._raw(np.maximum(result.lo, 0.0), result.hi)
    return result


def _power_chain(x, p):
    result = x.square() if p % 2 == 0 else x
    for _ in range((p - 1) // 2 if p % 2 else p // 2 - 1):
        result = result * x.square()
    return result


# --- elementary functions --------------------------------------------------------------
def exp(x: Interval) -> Interval:
    """Enclosure of ``exp`` (increasing)."""
    with np.errstate(over="ignore"):  # exp overflows to +inf: still an upper bound
        return Interval._raw(np.maximum(_lib_lo(np.exp(x.lo)), 0.0), _lib_hi(np.exp(x.hi)))


def sqrt(x: Interval) -> Interval:
    """Enclosure of ``sqrt`` (correctly rounded by IEEE 754) for ``x >= 0``."""
    if np.any(x.lo < 0):
        raise ValueError("sqrt of an interval with negative values")
    return Interval._raw(np.maximum(round_down(np.sqrt(x.lo)), 0.0), round_up(np.sqrt(x.hi)))


def euclidean_norm(x: Interval, axis: int = -1) -> Interval:
    """Enclosure of ``||x||_2`` along ``axis``: the root of the enclosed sum of squares, whose
    lower end is clipped at 0 first (the rounding terms of the sum may take it below 0 where every
    square is 0 or tiny; a sum of squares never is)."""
    squares = x.square().sum(axis=axis)
    return sqrt(Interval._raw(np.maximum(squares.lo, 0.0), squares.hi))


def tanh(x: Interval) -> Interval:
    """Enclosure of ``tanh`` (increasing, range [-1, 1])."""
    return Interval._raw(np.maximum(_lib_lo(np.tanh(x.lo)), -1.0), np.minimum(_lib_hi(np.tanh(x.hi)), 1.0))


def _sech2_bounds(z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Bounds of ``sech(z)**2 = 1 / cosh(z)**2`` at points ``z``."""
    with np.errstate(over="ignore"):  # cosh overflows to +inf for |z| > 710: sech^2 in [0, tiny]
        c = np.cosh(z)
        c_lo, c_hi = np.maximum(_lib_lo(c), 1.0), _lib_hi(c)
        lo = round_down(1.0 / round_up(c_hi * c_hi))
        hi = round_up(1.0 / round_down(c_lo * c_lo))
    return np.clip(lo, 0.0, 1.0), np.clip(hi, 0.0, 1.0)


def tanh_d1(x: Interval) -> Interval:
    """Enclosure of ``tanh' = 1 - tanh**2 = sech**2``: even, decreasing in ``|z|``, max 1 at 0."""
    near = np.where((x.lo <= 0) & (x.hi >= 0), 0.0, np.minimum(np.abs(x.lo), np.abs(x.hi)))
    far = x.mag()
    return Interval._raw(_sech2_bounds(far)[0], _sech2_bounds(near)[1])


def _tanh_d2_point(z: np.ndarray) -> Interval:
    t = tanh(Interval._raw(z, z))
    s_lo, s_hi = _sech2_bounds(z)
    return -2.0 * t * Interval._raw(s_lo, s_hi)


def tanh_d2(x: Interval) -> Interval:
    """Enclosure of ``tanh'' = -2 tanh (1 - tanh**2)``.

    Odd; increasing on ``(-inf, -z*]``, decreasing on ``[-z*, z*]``, increasing on ``[z*, inf)``
    with ``z* = atanh(1/sqrt(3))`` and extreme values ``-+4/(3 sqrt 3)``.
    """
    ends = _tanh_d2_point(x.lo).hull(_tanh_d2_point(x.hi))
    meets_pos = (x.lo <= _TANH_D2_CRIT + _FUZZ) & (x.hi >= _TANH_D2_CRIT - _FUZZ)
    meets_neg = (x.lo <= -_TANH_D2_CRIT + _FUZZ) & (x.hi >= -_TANH_D2_CRIT - _FUZZ)
    lo = np.where(meets_pos, -_TANH_D2_MAX, ends.lo)
    hi = np.where(meets_neg, _TANH_D2_MAX, ends.hi)
    return Interval._raw(np.maximum(lo, -_TANH_D2_MAX), np.minimum(hi, _TANH_D2_MAX))


def tanh_d3(x: Interval) -> Interval:
    """Enclosure of the third derivative of tanh: ``(6 t**2 - 2)(1 - t**2) = g(t**2)``.

    ``g(v) = -6 v**2 + 8 v - 2`` is concave on [0, 1] with maximum ``2/3`` at ``v = 2/3`` and
    minimum ``-2`` at ``v = 0``.
    """
    v = tanh(x).square()
    v = Interval._raw(np.clip(v.lo, 0.0, 1.0), np.clip(v.hi, 0.0, 1.0))

    def g(end):
        pt = Interval._raw(end, end)
        return pt * (8.0 - 6.0 * pt) - 2.0

    ends = g(v.lo).hull(g(v.hi))
    meets = (v.lo <= 2.0 / 3.0 + _FUZZ) & (v.hi >= 2.0 / 3.0 - _FUZZ)
    hi = np.where(meets, _TANH_D3_MAX, ends.hi)
    return Interval._raw(np.maximum(ends.lo, -2.0), np.minimum(hi, _TANH_D3_MAX))


def _meets_lattice(x: Interval, phase: float) -> np.ndarray:
    """Whether ``[lo, hi]`` may contain a point ``phase + 2 k pi`` (never a false negative)."""
    q_lo = (x.lo - phase) / (2 * np.pi)
    q_hi = (x.hi - phase) / (2 * np.pi)
    return np.floor(q_hi + _FUZZ) >= np.ceil(q_lo - _FUZZ)


def _periodic(x: Interval, f, max_phase: float, min_phase: float) -> Interval:
    a, b = f(x.lo), f(x.hi)
    lo = np.maximum(np.minimum(_lib_lo(a), _lib_lo(b)), -1.0)
    hi = np.minimum(np.maximum(_lib_hi(a), _lib_hi(b)), 1.0)
    wide = (round_up(x.hi - x.lo) >= 2 * np.pi) | (x.mag() > _TRIG_MAX_ARG)
    lo = np.where(wide | _meets_lattice(x, min_phase), -1.0, lo)
    hi = np.where(wide | _meets_lattice(x, max_phase), 1.0, hi)
    return Interval._raw(lo, hi)


def sin(x: Interval) -> Interval:
    """Enclosure of ``sin`` (endpoints, plus +-1 where ``pi/2 + 2k pi`` / ``-pi/2 + 2k pi`` lie)."""
    return _periodic(x, np.sin, 0.5 * np.pi, -0.5 * np.pi)


def cos(x: Interval) -> Interval:
    """Enclosure of ``cos`` (endpoints, plus +-1 where ``2k pi`` / ``pi + 2k pi`` lie)."""
    return _periodic(x, np.cos, 0.0, np.pi)


def tan(x: Interval) -> Interval:
    """Enclosure of ``tan`` on one branch ``(-pi/2, pi/2) + k pi`` (increasing there).

    Raises
    ------
    ValueError
        If an interval may contain a pole ``pi/2 + k pi`` (1e-9 relative safety band).
    """
    k = np.round(x.mid / np.pi)
    inside = ((x.lo / np.pi - k) > -0.5 + _FUZZ) & ((x.hi / np.pi - k) < 0.5 - _FUZZ) & (x.mag() < _TRIG_MAX_ARG)
    if not np.all(inside):
        raise ValueError("tan: an interval is not inside one branch (-pi/2, pi/2) + k pi")
    return Interval._raw(_lib_lo(np.tan(x.lo)), _lib_hi(np.tan(x.hi)))


def smooth_relu(x: Interval, d: float) -> Interval:
    """Enclosure of the smoothed ReLU of width ``d`` (nondecreasing; see ``network.smooth_relu``)."""

    def bounds(z):
        q = z * z
        quad_lo, quad_hi = round_down(round_down(q) / (2.0 * d)), round_up(round_up(q) / (2.0 * d))
        lin_lo, lin_hi = round_down(z - 0.5 * d), round_up(z - 0.5 * d)
        lo = np.where(z <= 0, 0.0, np.where(z < d, quad_lo, lin_lo))
        hi = np.where(z <= 0, 0.0, np.where(z < d, quad_hi, lin_hi))
        return np.maximum(lo, 0.0), hi

    return Interval._raw(bounds(x.lo)[0], bounds(x.hi)[1])


def smooth_relu_d1(x: Interval, d: float) -> Interval:
    """Enclosure of ``sigma' = clip(z/d, 0, 1)`` (nondecreasing)."""
    return Interval._raw(np.clip(round_down(x.lo / d), 0.0, 1.0), np.clip(round_up(x.hi / d), 0.0, 1.0))


def smooth_relu_d2(x: Interval, d: float) -> Interval:
    """Enclosure of ``sigma''``: ``1/d`` on ``(0, d)``, 0 off ``[0, d]``, ``[0, 1/d]`` otherwise."""
    inv_lo, inv_hi = round_down(1.0 / d), round_up(1.0 / d)
    inside = (x.lo > 0) & (x.hi < d)
    outside = (x.hi < 0) | (x.lo > d)
    lo = np.where(inside, inv_lo, 0.0)
    hi = np.where(outside, 0.0, inv_hi)
    return Interval._raw(lo, hi)


_ACTIVATION_ENCLOSURES = {
    "tanh": (lambda x, d: tanh(x), lambda x, d: tanh_d1(x), lambda x, d: tanh_d2(x)),
    "smooth_relu": (smooth_relu, smooth_relu_d1, smooth_relu_d2),
}


# --- jets ------------------------------------------------------------------------------
class Jet:
    """Enclosure over a box of a vector function's value, gradient and (optionally) Hessian.

    ``val`` is an Interval [B, k], ``grad`` [B, k, n] and ``hess`` [B, k, n, n] or None, with
    respect to the ``n`` box variables, for a batch of ``B`` boxes. For every point ``x`` of
    box ``b``, the exact value, gradient and Hessian of component ``i`` lie in
    ``val[b, i]``, ``grad[b, i]``, ``hess[b, i]``. Operations follow the chain and product
    rules on intervals, so the same code can be written for torch tensors and Jets:
    Python numbers are accepted on either side and ``**2`` is :meth:`square`. The mean-value
    (centred) refinement is :class:`verify.arithmetic._centered.CenteredJet`, a pair of Jets.
    """

    __slots__ = ("val", "grad", "hess")
    __array_ufunc__ = None

    def __init__(self, val: Interval, grad: Interval, hess: Interval | None = None) -> None:
        if val.ndim != 2 or grad.ndim != 3 or grad.shape[:2] != val.shape:
            raise ValueError(f"jet shapes do not match: val {val.shape}, grad {grad.shape}")
        if hess is not None and hess.shape != grad.shape + grad.shape[-1:]:
            raise ValueError(f"jet Hessian shape {hess.shape} does not match grad {grad.shape}")
        self.val, self.grad, self.hess = val, grad, hess

    @classmethod
    def variables(cls, lo, hi, order: int = 2) -> "Jet":
        """Jet of the identity map over boxes ``[lo, hi]`` ([B, n]): gradient I, Hessian 0."""
        if order not in (1, 2):
            raise ValueError(f"jet order must be 1 or 2, got {order}")
        val = Interval(lo, hi)
        if val.ndim != 2:
            raise ValueError(f"box bounds must have shape (B, n), got {val.shape}")
        b, n = val.shape
        eye = np.broadcast_to(np.eye(n), (b, n, n))
        grad = Interval._raw(eye, eye)
        hess = _zeros((b, n, n, n)) if order == 2 else None
        return cls(val, grad, hess)

    @property
    def order(self) -> int:
        return 1 if self.hess is None else 2

    @property
    def shape(self) -> tuple[int, int]:
        """``(B, k)``: boxes and components."""
        return self.val.shape

    def component(self, i: int) -> "Jet":
        """Component ``i`` as a jet with ``k = 1``."""
        sl = (slice(None), slice(i, i + 1))
        return Jet(self.val[sl], self.grad[sl], None if self.hess is None else self.hess[sl])

    @staticmethod
    def stack(jets: list["Jet"]) -> "Jet":
        """Concatenate jets along the component axis (order = the smallest order)."""
        hess = None
        if all(j.hess is not None for j in jets):
            hess = Interval.concatenate([j.hess for j in jets], axis=1)
        return Jet(Interval.concatenate([j.val for j in jets], axis=1),
                   Interval.concatenate([j.grad for j in jets], axis=1), hess)

    # --- linear maps -----------------------------------------------------------------
    def affine(self, w: np.ndarray, b: np.ndarray | None = None) -> "Jet":
        """Jet of ``W y + b`` for a point matrix ``W`` [m, k] and bias ``b`` [m]."""
        val = self.val.matmul_point(w)
        if b is not None:
            val = val + np.asarray(b, dtype=np.float64)
        grad = self.grad.moveaxis(1, -1).matmul_point(w).moveaxis(-1, 1)
        hess = None
        if self.hess is not None and is_zero(self.hess):
            hess = _zeros(grad.shape + grad.shape[-1:])  # W 0 = 0 exactly
        elif self.hess is not None:
            hess = self.hess.moveaxis(1, -1).matmul_point(w).moveaxis(-1, 1)
        return Jet(val, grad, hess)

    # --- elementwise maps (chain rule) -----------------------------------------------
    def _chain(self, f0: Interval, f1: Interval, f2) -> "Jet":
        """``y = s(z)``, ``y' = s'(z) z'``, ``y'' = s''(z) z' z'^T + s'(z) z''``.

        ``f0``, ``f1`` enclose ``s``, ``s'`` over ``val``; ``f2()`` encloses ``s''`` (lazy).
        """
        grad = f1[..., None] * self.grad
        hess = None
        if self.hess is not None:
            hess = f2()[..., None, None] * _outer(self.grad)
            if not is_zero(self.hess):
                hess = hess + f1[..., None, None] * self.hess
        return Jet(f0, grad, hess)

    def activation(self, name: str, d: float = 0.005) -> "Jet":
        """Hidden activation ``'tanh'`` or ``'smooth_relu'`` (width ``d``)."""
        s0, s1, s2 = _ACTIVATION_ENCLOSURES[name]
        return self._chain(s0(self.val, d), s1(self.val, d), lambda: s2(self.val, d))

    def tanh(self) -> "Jet":
        return self.activation("tanh")

    def smooth_relu(self, d: float = 0.005) -> "Jet":
        return self.activation("smooth_relu", d)

    def sin(self) -> "Jet":
        s = sin(self.val)
        return self._chain(s, cos(self.val), lambda: -s)

    def cos(self) -> "Jet":
        c = cos(self.val)
        return self._chain(c, -sin(self.val), lambda: -c)

    def tan(self) -> "Jet":
        t = tan(self.val)
        sec2 = 1.0 + t.square()
        return self._chain(t, sec2, lambda: 2.0 * t * sec2)

    def exp(self) -> "Jet":
        e = exp(self.val)
        return self._chain(e, e, lambda: e)

    def square(self) -> "Jet":
        return self._chain(self.val.square(), 2.0 * self.val, lambda: Interval(2.0))

    def reciprocal(self) -> "Jet":
        """``1 / z`` for values that exclude 0: ``-1/z**2``, ``2/z**3``."""
        r = self.val.reciprocal()
        r2 = r.square()
        return self._chain(r, -r2, lambda: 2.0 * r * r2)

    def __pow__(self, p) -> "Jet":
        return _integer_power(self, p)

    # --- arithmetic ------------------------------------------------------------------
    def _scale(self, c: Interval) -> "Jet":
        hess = None if self.hess is None else c[..., None, None] * self.hess
        return Jet(c * self.val, c[..., None] * self.grad, hess)

    def _shift(self, c: Interval) -> "Jet":
        return Jet(self.val + c, self.grad, self.hess)

    def __neg__(self) -> "Jet":
        return Jet(-self.val, -self.grad, None if self.hess is None else -self.hess)

    def __add__(self, other) -> "Jet":
        if isinstance(other, Jet):
            return Jet(self.val + other.val, self.grad + other.grad,
                       _both(self.hess, other.hess, lambda a, b: a + b))
        c = _constant(other)
        return c if c is NotImplemented else self._shift(c)

    __radd__ = __add__

    def __sub__(self, other) -> "Jet":
        if isinstance(other, Jet):
            return self + (-other)
        c = _constant(other)
        return c if c is NotImplemented else self._shift(-c)

    def __rsub__(self, other) -> "Jet":
        return (-self) + other

    def __mul__(self, other) -> "Jet":
        if isinstance(other, Jet):
            return _product(self, other)
        c = _constant(other)
        return c if c is NotImplemented else self._scale(c)

    __rmul__ = __mul__

    def __truediv__(self, other) -> "Jet":
        if isinstance(other, Jet):
            return _product(self, other.reciprocal())
        c = _constant(other)
        return c if c is NotImplemented else self._scale(1.0 / c)

    def __rtruediv__(self, other) -> "Jet":
        c = _constant(other)
        return c if c is NotImplemented else self.reciprocal()._scale(c)


def _constant(x):
    """A constant operand of a jet (number, array or Interval, broadcast over [B, k])."""
    if isinstance(x, Jet):
        return NotImplemented
    return _as_interval(x)


def _both(a, b, op):
    return None if a is None or b is None else op(a, b)


def is_zero(x: Interval) -> bool:
    """Whether an interval array is exactly 0 (e.g. the Hessian of the box variables)."""
    return not (x.lo.any() or x.hi.any())


def _zeros(shape: tuple[int, ...]) -> Interval:
    zero = np.zeros(shape)
    return Interval._raw(zero, zero)


def intersect(a: Interval, b: Interval) -> Interval:
    """Intersection of two enclosures of the same quantity (never empty if both are sound)."""
    lo, hi = np.maximum(a.lo, b.lo), np.minimum(a.hi, b.hi)
    if np.any(lo > hi):
        raise RuntimeError("disjoint enclosures of one quantity: an enclosure is unsound")
    return Interval._raw(lo, hi)


def _outer(g: Interval) -> Interval:
    """``g g^T`` per component ([B, k, n] -> [B, k, n, n]), squares on the diagonal."""
    out = g[..., :, None] * g[..., None, :]
    n = g.shape[-1]
    idx = np.arange(n)
    sq = g.square()
    out.lo[..., idx, idx] = sq.lo
    out.hi[..., idx, idx] = sq.hi
    return out


def _product(a: Jet, b: Jet) -> Jet:
    """Product rule: ``(ab)' = a b' + b a'``, ``(ab)'' = a b'' + b a'' + a' b'^T + b' a'^T``."""
    val = a.val * b.val
    grad = a.val[..., None] * b.grad + b.val[..., None] * a.grad
    hess = None
    if a.hess is not None and b.hess is not None:
        cross = a.grad[..., :, None] * b.grad[..., None, :]
        hess = (
            a.val[..., None, None] * b.hess
            + b.val[..., None, None] * a.hess
            + cross
            + cross.moveaxis(-1, -2)
        )
    return Jet(val, grad, hess)


def mlp_interval(spec, box: Interval) -> Interval:
    """Enclosure of the outputs of an ``MLPSpec`` over boxes ([B, in] -> [B, out])."""
    x = box
    activation = _ACTIVATION_ENCLOSURES[spec.activation][0]
    for w, b in zip(spec.weights[:-1], spec.biases[:-1]):
        x = activation(x.matmul_point(w) + b, spec.smooth_relu_width)
    return x.matmul_point(spec.weights[-1]) + spec.biases[-1]


def mlp_jet(spec, jet: Jet) -> Jet:
    """Push a jet through an ``MLPSpec``: enclosures of value, Jacobian (and Hessian)."""
    for w, b in zip(spec.weights[:-1], spec.biases[:-1]):
        jet = jet.affine(w, b).activation(spec.activation, spec.smooth_relu_width)
    return jet.affine(spec.weights[-1], spec.biases[-1])
