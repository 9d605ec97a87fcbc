"""verify/arithmetic/_partition.py: branch and bound of a supremum over a box, and the ball filter.

The functions here have known maxima and sound box bounds built independently of the code
under test (interval arithmetic of verify.arithmetic._interval, or a Lipschitz constant), so every claim
of ``refine_max`` can be checked against the truth: the bound is above the function on a
dense sample, the partition tiles the box exactly, and ``target`` decisions are correct.
"""
from __future__ import annotations

from fractions import Fraction

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from verify.arithmetic._interval import Interval
from verify.arithmetic._partition import bisect, grid_boxes, meets_outside_ball, refine_max, share_lower, volume_lower

LO, HI = np.array([-1.0, -1.5]), np.array([2.0, 1.0])


def wave(x):
    """sin(3 x0) cos(2 x1) + 0.5 x0 x1: many local maxima on [LO, HI]."""
    return np.sin(3 * x[:, 0]) * np.cos(2 * x[:, 1]) + 0.5 * x[:, 0] * x[:, 1]


def wave_bound(a, b):
    x0, x1 = Interval(a[:, 0], b[:, 0]), Interval(a[:, 1], b[:, 1])
    return ((x0 * 3).sin() * (x1 * 2).cos() + x0 * x1 * 0.5).hi


def bump(x):
    """1 - ||x - (0.3, -0.2)||^2, maximum exactly 1."""
    return 1 - ((x - PEAK) ** 2).sum(1)


PEAK = np.array([0.3, -0.2])


def bump_bound(a, b):
    """Exact maximum over the box: 1 - (distance from the peak to the box)^2, rounded up."""
    gap = np.maximum(np.maximum(a - PEAK, PEAK - b), 0.0)
    return np.nextafter(1 - (gap**2).sum(1), np.inf)


def lipschitz_bound(fn, lipschitz):
    """f(centre) + L * half-diagonal: a sound (loose) box bound for an L-Lipschitz f."""
    def bound(a, b):
        return fn(0.5 * (a + b)) + lipschitz * 0.5 * np.sqrt(((b - a) ** 2).sum(1)) * (1 + 1e-12)
    return bound


def dense_grid(lo, hi, k=301):
    axes = [np.linspace(a, b, k) for a, b in zip(lo, hi)]
    return np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, len(lo))


def assert_tiles(partition, lo, hi):
    """The boxes lie in [lo, hi], their volumes add up to its volume, and every random point is
    in at least one box (so, with the volumes, the boxes do not overlap)."""
    assert np.all(partition.lo >= lo) and np.all(partition.hi <= hi) and np.all(partition.lo < partition.hi)
    volume = np.prod(partition.hi - partition.lo, axis=1).sum()
    assert volume == pytest.approx(np.prod(hi - lo), rel=1e-12)
    points = np.random.default_rng(0).uniform(lo, hi, (3000, len(lo)))
    inside = np.all((points[:, None] >= partition.lo) & (points[:, None] <= partition.hi), axis=2)
    assert np.all(inside.sum(1) >= 1)
    assert np.sum(inside.sum(1) > 1) <= 3  # ties only on shared faces (measure zero)


@pytest.mark.parametrize("fn,bound,rel_tol", [(wave, wave_bound, 0.02), (bump, bump_bound, 0.01),
                                              (bump, lipschitz_bound(bump, 7.5), 0.05)],
                         ids=["wave", "bump", "bump-lipschitz"])
def test_upper_bound_is_above_the_dense_sample_maximum(fn, bound, rel_tol):
    partition = refine_max(bound, fn, LO, HI, splits=4, rel_tol=rel_tol, max_boxes=20_000, batch=64)
    sample_max = fn(dense_grid(LO, HI)).max()
    assert partition.upper_bound() >= sample_max
    assert partition.lower_estimate() <= sample_max + 1e-12  # centres are points of the box
    assert partition.converged and not partition.out_of_time
    assert partition.upper_bound() <= partition.lower_estimate() + rel_tol * abs(partition.lower_estimate())
    assert partition.boxes_evaluated >= len(partition.lo)
    assert_tiles(partition, LO, HI)


def test_bump_bound_brackets_the_known_maximum():
    partition = refine_max(bump_bound, bump, LO, HI, splits=4, rel_tol=1e-3, max_boxes=50_000)
    assert partition.converged
    assert partition.lower_estimate() <= 1.0 <= partition.upper_bound() <= 1.0 + 1.1e-3


@pytest.mark.parametrize("bound", [wave_bound, lipschitz_bound(wave, 3 * np.sqrt(1 + 4) + 0.5 * np.hypot(2, 1.5))],
                         ids=["wave-arith", "wave-lipschitz"])
def test_every_box_bound_holds_on_its_own_box(bound):
    partition = refine_max(bound, wave, LO, HI, splits=3, rel_tol=0.0, max_boxes=800, batch=32)
    assert not partition.converged  # the budget ended it
    rng = np.random.default_rng(1)
    t = rng.uniform(0, 1, (len(partition.lo), 20, 2))
    pts = partition.lo[:, None] + t * (partition.hi - partition.lo)[:, None]
    values = wave(pts.reshape(-1, 2)).reshape(len(partition.lo), 20)
    assert np.all(values <= partition.upper[:, None])
    np.testing.assert_array_equal(partition.sampled, wave(0.5 * (partition.lo + partition.hi)))
    assert_tiles(partition, LO, HI)


def test_relevant_region_bound_covers_the_region():
    """Refined for {||x|| >= 1.2}: the bound over boxes meeting it covers the function there, and
    the boxes not meeting it lie inside the ball (they were left as coarse as their parents)."""
    relevant = lambda a, b: meets_outside_ball(a, b, 2, 1.2)
    partition = refine_max(wave_bound, wave, LO, HI, splits=8, relevant=relevant, rel_tol=0.01,
                           max_boxes=20_000)
    assert_tiles(partition, LO, HI)
    mask = relevant(partition.lo, partition.hi)
    assert partition.converged and mask.any() and (~mask).any()
    assert partition.upper_bound(mask) <= partition.lower_estimate(mask) * 1.01 + 1e-12
    pts = dense_grid(LO, HI)
    region = pts[np.linalg.norm(pts, axis=1) >= 1.2]
    assert partition.upper_bound(mask) >= wave(region).max()


def test_target_proves_and_refutes_correctly():
    # sup of bump is 1 (at (0.3, -0.2), not a grid centre)
    proved = refine_max(bump_bound, bump, LO, HI, splits=4, rel_tol=0.0, max_boxes=50_000, target=1.01)
    assert proved.decided == "proved" and proved.converged
    assert proved.upper_bound() <= 1.01
    refuted = refine_max(bump_bound, bump, LO, HI, splits=4, rel_tol=0.0, max_boxes=50_000, target=0.999)
    assert refuted.decided == "refuted" and refuted.converged
    assert refuted.lower_estimate() > 0.999  # a point value above the target: a true counterexample
    assert_tiles(proved, LO, HI)
    assert_tiles(refuted, LO, HI)


def test_target_refines_only_boxes_above_it():
    partition = refine_max(bump_bound, bump, LO, HI, splits=4, rel_tol=0.0, max_boxes=50_000, target=1.01)
    # a box whose initial bound was already below the target is never split
    first_lo, first_hi = grid_boxes(LO, HI, 4)
    low = bump_bound(first_lo, first_hi) <= 1.01
    for a, b in zip(first_lo[low], first_hi[low]):
        assert np.any(np.all(partition.lo == a, axis=1) & np.all(partition.hi == b, axis=1))


def test_target_undecided_when_the_budget_is_spent():
    partition = refine_max(lipschitz_bound(bump, 7.5), bump, LO, HI, splits=4, rel_tol=0.0, max_boxes=64,
                           target=1.0 + 1e-9)
    assert partition.decided == "" and not partition.converged
    assert partition.upper_bound() > 1.0 + 1e-9


def test_target_stops_once_the_budget_left_cannot_prove_it_and_never_earlier():
    """Every box above the target must be halved once more, so with fewer than two evaluations per
    open box left no continuation proves the target; the stop must not cost a proof that the
    budget allows. The proof with a generous budget fixes the refinement's path (the budget only
    decides where it ends): its last batch starts at ``started``, so any budget above that proves."""
    bound, target, batch = lipschitz_bound(bump, 7.5), 1.02, 16
    batches = []
    run = lambda budget: refine_max(bound, bump, LO, HI, splits=4, rel_tol=0.0, max_boxes=budget, batch=batch,
                                    target=target, progress=batches.append)
    generous = run(10**6)
    assert generous.decided == "proved" and generous.boxes_evaluated > 500
    started = generous.boxes_evaluated - batches[-1]
    just_enough = run(started + 1)
    assert just_enough.decided == "proved"
    assert just_enough.boxes_evaluated == generous.boxes_evaluated
    short = run(generous.boxes_evaluated // 3)
    assert short.decided == "beyond_budget" and not short.converged
    assert short.boxes_evaluated < generous.boxes_evaluated // 3  # it stopped before spending the budget
    assert short.upper_bound() > target  # not proved, and it says so
    open_boxes = int((short.upper > target).sum())
    assert short.boxes_evaluated + 2 * open_boxes >= generous.boxes_evaluated // 3 + 2 * batch


def test_target_with_a_region_is_not_refuted_by_a_point_outside_it():
    """min ||x|| over {x in [-1, 1]^2 : ||x|| >= 0.5} is 0.5, so sup(-||x||) = -0.5 <= -0.4 there:
    refine_max(target=-0.4, relevant=outside the 0.5-ball) must never say "refuted"."""
    neg_norm = lambda x: -np.linalg.norm(x, axis=1)

    def bound(a, b):  # -(distance from 0 to the box): exact upper bound of -||x|| on the box
        near = np.where(a > 0, a, np.where(b < 0, -b, 0.0))
        return -np.linalg.norm(near, axis=1)

    lo, hi = -np.ones(2), np.ones(2)
    relevant = lambda a, b: meets_outside_ball(a, b, 2, 0.5)
    partition = refine_max(bound, neg_norm, lo, hi, splits=8, relevant=relevant, rel_tol=0.0,
                           max_boxes=20_000, target=-0.4)
    assert partition.decided != "refuted", (
        "refuted by the centre of a box that meets the region but lies outside it "
        f"(lower_estimate {partition.lower_estimate(relevant(partition.lo, partition.hi)):.4f} > -0.4)")


# --- the ball filter --------------------------------------------------------------------
boxes = st.integers(0, 2**32 - 1).map(np.random.default_rng)


@settings(max_examples=200, deadline=None, database=None)
@given(boxes, st.integers(1, 3), st.integers(0, 2))
def test_meets_outside_ball_keeps_every_box_with_a_far_point(rng, n, extra):
    """A box containing a point with ||x|| >= radius (x = first n coordinates) is kept, even
    when that point is exactly on the sphere; the extra (u) coordinates do not count."""
    p = n + extra
    a = rng.uniform(-2, 2, (50, p))
    b = a + rng.uniform(0, 1.5, (50, p)) * rng.integers(0, 2, (50, p))  # some degenerate sides
    t = rng.uniform(0, 1, (50, p))
    t[:10] = rng.integers(0, 2, (10, p))  # corners
    point = a + t * (b - a)
    norm = np.linalg.norm(point[:, :n], axis=1)
    scale = rng.choice([1.0, 0.5, 1 - 1e-15], size=50)
    radius = norm * scale
    kept = np.array([meets_outside_ball(a[i:i + 1], b[i:i + 1], n, radius[i])[0] for i in range(50)])
    assert kept.all()


@settings(max_examples=100, deadline=None, database=None)
@given(boxes, st.integers(1, 3))
def test_meets_outside_ball_drops_boxes_inside_the_ball(rng, n):
    a = rng.uniform(-1, 1, (50, n))
    b = a + rng.uniform(0, 0.5, (50, n))
    far = np.sqrt((np.maximum(np.abs(a), np.abs(b)) ** 2).sum(1))
    extra_lo, extra_hi = np.full((50, 1), -100.0), np.full((50, 1), 100.0)  # huge u-part: ignored
    result = meets_outside_ball(np.hstack([a, extra_lo]), np.hstack([b, extra_hi]), n, 1.0)
    np.testing.assert_array_equal(result[far < 1 - 1e-9], False)
    np.testing.assert_array_equal(result[far >= 1], True)


def test_meets_outside_ball_on_boxes_around_the_origin():
    a, b = np.array([[-0.1, -0.1], [0.6, -0.1], [-0.5, -0.5]]), np.array([[0.1, 0.1], [0.8, 0.1], [0.5, 0.5]])
    np.testing.assert_array_equal(meets_outside_ball(a, b, 2, 0.5), [False, True, True])
    np.testing.assert_array_equal(meets_outside_ball(a, b, 2, 0.71), [False, True, False])


# --- grids and bisection ------------------------------------------------------------------
def test_grid_boxes_tile_with_shared_edges():
    lo, hi = grid_boxes(np.array([0.0, -1.0, 2.0]), np.array([1.0, 1.0, 3.0]), (2, 3, 4))
    assert lo.shape == hi.shape == (24, 3)
    assert np.prod(hi - lo, axis=1).sum() == pytest.approx(2.0, rel=1e-14)
    # each upper face is exactly some box's lower face or the domain's edge (no gaps from rounding)
    for axis, top in zip(range(3), (1.0, 1.0, 3.0)):
        assert set(np.unique(hi[:, axis])) <= set(np.unique(lo[:, axis])) | {top}


def test_bisect_splits_the_widest_scaled_side_exactly():
    a, b = np.array([[0.0, 0.0], [0.0, 0.0]]), np.array([[1.0, 3.0], [2.0, 1.0]])
    child_lo, child_hi = bisect(a, b, scale=np.array([1.0, 10.0]))
    # scaled widths: box 0 (1, 0.3) -> axis 0; box 1 (2, 0.1) -> axis 0
    np.testing.assert_array_equal(child_hi[:2], [[0.5, 3.0], [1.0, 1.0]])
    np.testing.assert_array_equal(child_lo[2:], [[0.5, 0.0], [1.0, 0.0]])
    np.testing.assert_array_equal(child_hi[:2, 0], child_lo[2:, 0])  # children share the cut
    child_lo, child_hi = bisect(a, b, scale=np.array([1.0, 1.0]))
    np.testing.assert_array_equal(child_hi[0], [1.0, 1.5])  # box 0's widest side is now axis 1
    child_lo, child_hi = bisect(a, b, scale=np.array([1.0, 1.0]), axis=np.array([0, -1]))
    np.testing.assert_array_equal(child_hi[:2], [[0.5, 3.0], [1.0, 1.0]])  # as named; -1: the widest


def test_refine_max_halves_the_side_the_bound_names():
    """A bound that names axis 1 for every box: only that side is ever halved, the cover stays a
    tiling and the bound still converges (bump's bound is exact, the peak is found along x1 too)."""
    def bound(a, b):
        return bump_bound(a, b), np.ones(len(a), int)

    partition = refine_max(bound, bump, LO, HI, splits=4, rel_tol=1e-3, max_boxes=4000)
    assert_tiles(partition, LO, HI)
    assert np.all(partition.hi[:, 0] - partition.lo[:, 0] == pytest.approx((HI[0] - LO[0]) / 4))
    assert partition.upper_bound() >= 1.0


def _exact_volume(lo, hi) -> Fraction:
    return sum((np.prod([Fraction(b) - Fraction(a) for a, b in zip(low, high)]) for low, high in zip(lo, hi)),
               Fraction(0))


@settings(max_examples=60, deadline=None)
@given(st.lists(st.floats(-3.0, -0.01), min_size=2, max_size=3), st.floats(0.01, 3.0), st.integers(1, 12))
def test_volume_and_share_are_lower_bounds_of_the_exact_ones(lows, reach, splits):
    """On a grid of boxes of X (awkward bounds, 2 or 3 dimensions) the summed volume and its share
    of X are at most the exact rational values, and within 1e-12 of them (the share of the whole
    grid is at most 1, which the plain float sum is not always)."""
    x_lb = np.array(lows)
    x_ub = x_lb + reach + np.arange(len(lows))
    lo, hi = grid_boxes(x_lb, x_ub, splits)
    exact = _exact_volume(lo, hi)
    volume = volume_lower(lo, hi)
    assert exact * (1 - Fraction(1, 10**12)) <= Fraction(volume) <= exact
    whole = _exact_volume(x_lb[None], x_ub[None])
    assert (exact / whole) * (1 - Fraction(1, 10**12)) <= Fraction(share_lower(volume, x_lb, x_ub)) <= exact / whole
