"""Enclosure tests of verify.arithmetic._interval: every enclosure must contain the exact value."""

from fractions import Fraction

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from verify.arithmetic import _interval as iv
from verify.arithmetic._centered import CenteredJet
from verify.arithmetic._interval import Interval, Jet, mlp_interval, mlp_jet
from verify.arithmetic._network import MLPSpec

import mpmath  # noqa: E402  (a declared test dependency: these tests must never skip)
mpmath.mp.prec = 200

finite = st.floats(-1e3, 1e3, allow_nan=False, allow_infinity=False)
FAST = settings(max_examples=60, deadline=None)


def _interval_and_point(data, lo_hi=finite):
    a, b = sorted((data.draw(lo_hi), data.draw(lo_hi)))
    t = data.draw(st.floats(0, 1))
    x = min(max(a + t * (b - a), a), b)
    return Interval(a, b), x


def _contains_exact(res: Interval, exact) -> bool:
    lo, hi = float(res.lo), float(res.hi)
    return (lo == -np.inf or Fraction(lo) <= exact) and (hi == np.inf or exact <= Fraction(hi))


# --- rounding ------------------------------------------------------------------------
def test_round_up_down_bracket_next_floats():
    rng = np.random.default_rng(0)
    x = rng.normal(size=20000) * 10.0 ** rng.integers(-320, 300, 20000)
    x = np.concatenate([x, [0.0, -0.0, 5e-324, -5e-324, 2.0**-1022, -(2.0**-1022), 1.0, -1.0, 1.7e308, -1.7e308]])
    assert np.all(iv.round_up(x) >= np.nextafter(x, np.inf))
    assert np.all(iv.round_down(x) <= np.nextafter(x, -np.inf))


def test_rounding_of_special_values_and_no_subnormal_results():
    """Unbounded and NaN ends widen to the whole line; rounding never leaves a result in the
    subnormal range, where arithmetic is many times slower (thin enclosures start from 0)."""
    special = np.array([-np.inf, np.inf, np.nan])
    assert iv.round_up(special).tolist() == [np.inf, np.inf, np.inf]
    assert iv.round_down(special).tolist() == [-np.inf, -np.inf, -np.inf]
    tiny = np.finfo(np.float64).tiny
    x = np.array([0.0, -0.0, 5e-324, -5e-324, tiny, -tiny])
    assert np.all(np.abs(iv.round_up(x)) >= tiny) and np.all(np.abs(iv.round_down(x)) >= tiny)
    point = Interval(np.random.default_rng(0).normal(size=(50, 3)))
    product = point.matmul_point(np.ones((4, 3)))
    assert np.all(product.hi - product.lo >= tiny)
    assert float(iv.round_up(0.0)) == iv.ROUNDING_FLOOR and iv.ROUNDING_FLOOR >= iv.ETA


@pytest.mark.parametrize(
    "name, fn, ref",
    [("tanh", np.tanh, mpmath.tanh), ("sin", np.sin, mpmath.sin), ("cos", np.cos, mpmath.cos),
     ("tan", np.tan, mpmath.tan), ("exp", np.exp, mpmath.exp), ("cosh", np.cosh, mpmath.cosh)],
)
def test_library_functions_within_the_documented_widening(name, fn, ref):
    """The 8-ulp widening assumes library errors of at most 4 ulp; check 2 ulp here."""
    rng = np.random.default_rng(1)
    x = np.concatenate([rng.uniform(-3, 3, 300), rng.uniform(-30, 30, 100), np.arange(1, 60) * np.pi / 2])
    if name in ("exp", "cosh"):
        x = x[np.abs(x) < 700]
    y = fn(x)
    for xi, yi in zip(x, y):
        exact = ref(mpmath.mpf(float(xi)))
        assert abs(mpmath.mpf(float(yi)) - exact) <= 2 * np.spacing(abs(float(exact))) + 1e-300


# --- arithmetic ----------------------------------------------------------------------
@FAST
@given(st.data())
def test_arithmetic_contains_exact_results(data):
    a, x = _interval_and_point(data)
    b, y = _interval_and_point(data)
    fx, fy = Fraction(x), Fraction(y)
    assert _contains_exact(a + b, fx + fy)
    assert _contains_exact(a - b, fx - fy)
    assert _contains_exact(a * b, fx * fy)
    assert _contains_exact(-a, -fx)
    assert _contains_exact(a.square(), fx * fx)
    assert _contains_exact(a**3, fx**3)
    assert _contains_exact(1.5 - a, Fraction(1.5) - fx)
    assert _contains_exact(a * 0.1, fx * Fraction(0.1))
    if b.lo > 0 or b.hi < 0:
        assert _contains_exact(a / b, fx / fy)
        assert _contains_exact(2.0 / b, 2 / fy)


def test_division_by_an_interval_containing_zero_raises():
    with pytest.raises(ZeroDivisionError):
        Interval(1.0, 2.0) / Interval(-1.0, 1.0)


def test_invalid_interval_raises():
    with pytest.raises(ValueError):
        Interval(2.0, 1.0)


@FAST
@given(st.data())
def test_matmul_point_and_sum_contain_exact(data):
    k = data.draw(st.integers(1, 6))
    m = data.draw(st.integers(1, 4))
    pairs = [_interval_and_point(data) for _ in range(k)]
    x = Interval([p[0].lo for p in pairs], [p[0].hi for p in pairs])
    pts = [Fraction(p[1]) for p in pairs]
    w = np.array(data.draw(st.lists(st.lists(finite, min_size=k, max_size=k), min_size=m, max_size=m)))
    out = x.matmul_point(w)
    for j in range(m):
        exact = sum(Fraction(float(w[j, i])) * pts[i] for i in range(k))
        assert _contains_exact(out[j], exact)
    assert _contains_exact(x.sum(axis=0), sum(pts))


# --- elementary functions ------------------------------------------------------------
def _check_function(box: Interval, x: float, enclosure: Interval, exact) -> None:
    assert mpmath.mpf(float(enclosure.lo)) <= exact <= mpmath.mpf(float(enclosure.hi)), (box, x, enclosure)


@FAST
@given(st.data())
def test_elementary_functions_contain_exact_values(data):
    box, x = _interval_and_point(data, st.floats(-8, 8))
    mx = mpmath.mpf(x)
    _check_function(box, x, iv.sin(box), mpmath.sin(mx))
    _check_function(box, x, iv.cos(box), mpmath.cos(mx))
    _check_function(box, x, iv.exp(box), mpmath.exp(mx))
    _check_function(box, x, iv.tanh(box), mpmath.tanh(mx))
    sech2 = 1 / mpmath.cosh(mx) ** 2
    _check_function(box, x, iv.tanh_d1(box), sech2)
    _check_function(box, x, iv.tanh_d2(box), -2 * mpmath.tanh(mx) * sech2)
    _check_function(box, x, iv.tanh_d3(box), (6 * mpmath.tanh(mx) ** 2 - 2) * sech2)


@FAST
@given(st.data())
def test_tan_contains_exact_values_on_a_branch(data):
    k = data.draw(st.integers(-3, 3))
    a, b = sorted(data.draw(st.floats(-1.5, 1.5)) for _ in range(2))
    box = Interval(a + k * np.pi, b + k * np.pi)
    x = float(box.lo + data.draw(st.floats(0, 1)) * (box.hi - box.lo))
    x = min(max(x, float(box.lo)), float(box.hi))
    _check_function(box, x, iv.tan(box), mpmath.tan(mpmath.mpf(x)))


def test_tan_rejects_a_pole():
    with pytest.raises(ValueError):
        iv.tan(Interval(1.0, 2.0))


@FAST
@given(st.data(), st.sampled_from([0.005, 0.5]))
def test_smooth_relu_enclosures_contain_exact_values(data, d):
    box, x = _interval_and_point(data, st.floats(-2 * d - 0.1, 3 * d + 0.1))
    fx, fd = Fraction(x), Fraction(d)
    value = 0 if fx <= 0 else (fx * fx / (2 * fd) if fx < fd else fx - fd / 2)
    slope = min(max(fx / fd, Fraction(0)), Fraction(1))
    curv = Fraction(0) if (fx < 0 or fx > fd) else 1 / fd
    assert _contains_exact(iv.smooth_relu(box, d), value)
    assert _contains_exact(iv.smooth_relu_d1(box, d), slope)
    assert _contains_exact(iv.smooth_relu_d2(box, d), curv)
    if 0 < x < d:
        assert _contains_exact(iv.smooth_relu_d2(box, d), 1 / fd)


def test_extrema_inside_intervals_are_included():
    assert iv.sin(Interval(1.0, 2.0)).hi == 1.0
    assert iv.cos(Interval(3.0, 3.5)).lo == -1.0
    assert iv.sin(Interval(-100.0, 100.0)).lo == -1.0
    assert iv.tanh_d1(Interval(-0.1, 0.2)).hi == 1.0
    crit = 0.6584789484624084
    assert iv.tanh_d2(Interval(crit - 0.1, crit + 0.1)).lo <= -0.7698003589195010
    assert iv.tanh_d3(Interval(1.1, 1.2)).hi >= 2 / 3  # maximum at tanh^2 = 2/3, z = 1.146...
    assert iv.tanh_d3(Interval(-0.1, 0.1)).lo == -2.0


# --- jets ----------------------------------------------------------------------------
@st.composite
def networks(draw, max_depth=3):
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    n_in = draw(st.integers(1, 3))
    depth = draw(st.integers(1, max_depth))
    sizes = [n_in] + [draw(st.integers(1, 5)) for _ in range(depth - 1)] + [draw(st.integers(1, 2))]
    activation = draw(st.sampled_from(["tanh", "smooth_relu"]))
    weights = tuple(rng.normal(size=(sizes[i + 1], sizes[i])) for i in range(depth))
    biases = tuple(rng.normal(size=sizes[i + 1]) * 0.3 for i in range(depth))
    return MLPSpec(weights, biases, activation, smooth_relu_width=draw(st.sampled_from([0.005, 0.3])))


def _boxes(rng, n, count, width):
    lo = rng.uniform(-1.5, 1.5, (count, n))
    return lo, lo + width * rng.uniform(0.05, 1.0, (count, n))


def _inside(rng, lo, hi, margin):
    t = rng.uniform(0, 1, lo.shape)
    return lo + margin + t * (hi - lo - 2 * margin)


def _fd_hessian(spec, x, h):
    """Central differences of the Jacobian: the average of the Hessian on a segment."""
    n = x.shape[1]
    cols = [(spec.jacobian(x + h * np.eye(n)[j]) - spec.jacobian(x - h * np.eye(n)[j])) / (2 * h) for j in range(n)]
    return np.stack(cols, axis=-1)  # [B, out, n, n]


def _assert_contains(enclosure: Interval, values: np.ndarray, rtol: float) -> None:
    tol = rtol * (1.0 + np.abs(values))
    assert np.all(enclosure.lo <= values + tol) and np.all(values - tol <= enclosure.hi)


@settings(max_examples=40, deadline=None)
@given(networks(), st.integers(0, 2**32 - 1), st.sampled_from([0.02, 0.3, 1.5]), st.booleans())
def test_mlp_jet_contains_values_gradients_and_hessians(spec, seed, width, centred):
    rng = np.random.default_rng(seed)
    lo, hi = _boxes(rng, spec.input_dim, 4, width)
    jet = mlp_jet(spec, (CenteredJet if centred else Jet).variables(lo, hi, order=2))
    value = mlp_interval(spec, Interval(lo, hi))
    h = 1e-6
    for _ in range(8):
        x = _inside(rng, lo, hi, 2 * h)
        _assert_contains(jet.val, spec.forward(x), 1e-12)
        _assert_contains(value, spec.forward(x), 1e-12)
        _assert_contains(jet.grad, spec.jacobian(x), 1e-12)
        _assert_contains(jet.hess, _fd_hessian(spec, x, h), 1e-6)


@settings(max_examples=20, deadline=None)
@given(networks(), st.integers(0, 2**32 - 1))
def test_jet_widths_shrink_with_the_box(spec, seed):
    """The gradient enclosure narrows linearly once the box is small against the activation's
    curvature scale: 1 for tanh, d for the smoothed ReLU (whose slope goes from 0 to 1 over a
    width d, so a box of half-width 0.004 around a kink can still enclose all of [0, 1])."""
    rng = np.random.default_rng(seed)
    centre = rng.uniform(-1, 1, (1, spec.input_dim))
    scale = spec.smooth_relu_width if spec.activation == "smooth_relu" else 1.0
    widths = []
    for w in (0.4 * scale, 0.04 * scale, 0.004 * scale):
        jet = mlp_jet(spec, CenteredJet.variables(centre - w, centre + w, order=2))
        widths.append(float(np.max(jet.grad.width)))
    assert widths[2] <= widths[1] <= widths[0]
    assert widths[2] <= 0.2 * widths[0] + 1e-12


def _system(x):
    """Dynamics written once for torch tensors and Jets (component lists, method calls)."""
    z, zd, u = x[0], x[1], x[2]
    return [zd, u - z + 1.0 * (1 - z.square()) * zd, 2.0 * z.sin() * zd - z.cos() / (2 + z**2),
            (0.3 * u).tan() - zd.exp() * 0.5 + z.tanh()]


def test_system_expressions_match_torch_autograd():
    torch = pytest.importorskip("torch")
    rng = np.random.default_rng(3)
    lo, hi = _boxes(rng, 3, 6, 0.4)
    jet = Jet.variables(lo, hi, order=2)
    comps = _system([jet.component(i) for i in range(3)])
    out = Jet.stack(comps)
    for _ in range(10):
        x = _inside(rng, lo, hi, 0.0)
        for b in range(x.shape[0]):
            xt = torch.tensor(x[b], dtype=torch.float64)
            f = lambda v: torch.stack(_system([v[0], v[1], v[2]]))  # noqa: E731
            val = f(xt).numpy()
            jac = torch.autograd.functional.jacobian(f, xt).numpy()
            hes = np.stack([torch.autograd.functional.hessian(lambda v, i=i: f(v)[i], xt).numpy() for i in range(4)])
            _assert_contains(out.val[b], val, 1e-12)
            _assert_contains(out.grad[b], jac, 1e-12)
            _assert_contains(out.hess[b], hes, 1e-10)


def test_python_numbers_on_both_sides_of_a_jet():
    jet = Jet.variables(np.array([[0.5]]), np.array([[1.0]]), order=1)
    for expr, lo, hi in [(1 - jet, 0.0, 0.5), (jet * 2.0, 1.0, 2.0), (2.0 * jet, 1.0, 2.0),
                         (jet + 1, 1.5, 2.0), (jet / 2, 0.25, 0.5), (1 / jet, 1.0, 2.0), (jet**2, 0.25, 1.0)]:
        assert expr.val.lo[0, 0] <= lo and expr.val.hi[0, 0] >= hi
        assert expr.val.lo[0, 0] >= lo - 1e-12 and expr.val.hi[0, 0] <= hi + 1e-12
