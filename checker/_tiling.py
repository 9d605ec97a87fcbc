"""Whether boxes tile a box X, decided exactly on their float64 bounds in about N log N.

Boxes inside X tile it if and only if their interiors are pairwise disjoint and their volumes
add up to X's (then their union, closed and of full measure in X, is X). Both are decided
exactly, on the stored bounds, after a reduction that changes neither:

* :func:`merged` replaces two boxes that are equal in every dimension but one, where the first
  one's upper bound is the second one's lower bound (equal as floats), by their union. The
  two interiors are disjoint, the union is a box of the summed volume, and an open set meets
  the union's interior exactly where it meets one of the two interiors (the face between them
  has no interior); so the boxes after a merge tile X exactly when the boxes before it do,
  whichever pairs are merged. Which pairs are is a heuristic (:func:`_looks_halved`), chosen
  so that the cells of a regular grid refined by bisection or 2^n-section merge back, smallest
  first, to a few boxes (in the tests, to X itself where verify's 2^n-section refined a grid
  of a power of two cells per side).
* :func:`overlap` finds, with k-d trees over the boxes' centres, every pair of boxes whose
  interiors may meet (a superset: the comments above :func:`_radius`), and tests each pair
  exactly: interiors meet iff ``lo_a < hi_b`` and ``lo_b < hi_a`` in every dimension.
* :func:`volume` sums the volumes in integers (every float64 is a multiple of 2^-1074),
  measuring each distinct interval of each dimension once.

Nothing here trusts the boxes: any float64 bounds get the exact answer; bounds unlike a refined
grid's merge less and leave more to :func:`overlap`, which is slower on them but as exact.
"""
from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

#: Largest number of candidate pairs held at once.
_PAIRS = 1 << 22
_EXPONENT = 1074  # every float64 is an integer multiple of 2^-1074


def _ranks(lo: np.ndarray, hi: np.ndarray) -> tuple[list[np.ndarray], np.ndarray, np.ndarray]:
    """Per dimension the sorted distinct bounds, and every bound's index among them: integer
    coordinates that compare, and are equal, exactly where the floats do."""
    values, lo_rank, hi_rank = [], np.empty(lo.shape, np.int64), np.empty(hi.shape, np.int64)
    for d in range(lo.shape[1]):
        distinct, index = np.unique(np.concatenate([lo[:, d], hi[:, d]]), return_inverse=True)
        values.append(distinct)
        lo_rank[:, d], hi_rank[:, d] = index[:len(lo)], index[len(lo):]
    return values, lo_rank, hi_rank


def _code(columns: list[np.ndarray]) -> np.ndarray:
    """One int64 per row, ordered as the rows' (nonnegative integer) columns are, read left to
    right, so equal exactly where they are all equal; renumbered densely, in order, wherever
    the next column would overflow it."""
    code = np.zeros(len(columns[0]), np.int64)
    for column in columns:
        base = int(column.max()) + 1
        if (int(code.max()) + 1) * base >= 2**63:
            code = np.unique(code, return_inverse=True)[1].astype(np.int64)
        code = code * base + column
    return code


def _looks_halved(lo: np.ndarray, hi: np.ndarray, cut: np.ndarray, d: int, origin: float,
                  span: np.ndarray) -> np.ndarray:
    """Whether the boxes [lo, hi], cut at ``cut`` along ``d``, look like cells that refinement
    of a regular grid over a box of sides ``span`` from ``origin`` halved there: the cut near
    the middle, the box a whole number of its own widths from ``origin``, and no side (relative
    to ``span``) three times another or more. Only a choice among sound merges, made so that
    merging retraces the refinement: unions across its cells can leave boxes that no merge
    reduces (arranged as a pinwheel)."""
    with np.errstate(all="ignore"):
        width = hi[:, d] - lo[:, d]
        steps = (lo[:, d] - origin) / width
        sides = (hi - lo) / span
        return ((np.abs(2 * cut - lo[:, d] - hi[:, d]) < 0.25 * width) & (np.abs(steps - np.round(steps)) < 0.25)
                & (sides.max(1) < 3 * sides.min(1)))


def _pairs_along(lo: np.ndarray, hi: np.ndarray, d: int, values: list[np.ndarray]):
    """The integer boxes split into those left and the unions of pairs along ``d``: two boxes
    equal in the other dimensions, the first one's upper bound in ``d`` the second one's lower
    bound, that :func:`_looks_halved` (on the float bounds ``values``) takes for halves."""
    n = lo.shape[1]
    if len(lo) < 2:
        return lo, hi, lo[:0], hi[:0]
    others = [column for e in range(n) if e != d for column in (lo[:, e], hi[:, e])]
    group = _code(others) if others else np.zeros(len(lo), np.int64)
    order = np.argsort(_code([group, lo[:, d]]))
    group, start, end = group[order], lo[order, d], hi[order, d]
    position = np.flatnonzero((group[1:] == group[:-1]) & (end[:-1] == start[1:]))
    first, second = order[position], order[position + 1]
    union_lo, union_hi = lo[first], hi[first]
    union_hi[:, d] = hi[second, d]
    floats = [np.stack([values[e][box[:, e]] for e in range(n)], 1) for box in (union_lo, union_hi)]
    span = np.array([v[-1] - v[0] for v in values])
    take = _looks_halved(*floats, values[d][hi[first, d]], d, values[d][0], span)
    take[1:] &= ~(take[:-1] & (position[1:] == position[:-1] + 1))  # of three boxes in a row, the first two
    paired = np.zeros(len(lo), bool)
    paired[first[take]] = paired[second[take]] = True
    return lo[~paired], hi[~paired], union_lo[take], union_hi[take]


def _levels(lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """log2 of each box's volume relative to the bounding box's, rounded per side (NaN where
    that means nothing): the union of two halves is one level up."""
    with np.errstate(all="ignore"):
        return np.round(np.log2((hi - lo) / (hi.max(0) - lo.min(0)))).sum(1)


def merged(lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The boxes with pairs merged (module docstring), smallest first: the boxes of each level
    (:func:`_levels`) are paired along each dimension in turn, their unions join the next level,
    and what is left stays (each box is sorted n times at most). The result tiles X exactly
    when the boxes do; its bounds are bounds of the boxes (no arithmetic is done on them)."""
    if len(lo) < 2:
        return lo, hi
    values, lo_rank, hi_rank = _ranks(lo, hi)
    level = _levels(lo, hi)
    left = [(lo_rank[~np.isfinite(level)], hi_rank[~np.isfinite(level)])]
    pending = {int(k): (lo_rank[level == k], hi_rank[level == k]) for k in np.unique(level[np.isfinite(level)])}
    while pending:
        k = min(pending)
        a, b = pending.pop(k)
        unions = []
        for d in range(lo.shape[1]):
            a, b, union_lo, union_hi = _pairs_along(a, b, d, values)
            unions.append((union_lo, union_hi))
        left.append((a, b))
        above = [pending.pop(k + 1)] if k + 1 in pending else []
        up_lo, up_hi = (np.concatenate(parts) for parts in zip(*unions, *above))
        if len(up_lo):
            pending[k + 1] = (up_lo, up_hi)
    lo_rank, hi_rank = (np.concatenate(parts) for parts in zip(*left))
    return (np.stack([values[e][lo_rank[:, e]] for e in range(lo.shape[1])], 1),
            np.stack([values[e][hi_rank[:, e]] for e in range(lo.shape[1])], 1))


# Candidate pairs. Coordinates are scaled by powers of two (exact but for subnormal results:
# an error of at most 2^-1075); each box gets a float centre c and a half-width h rounded up so
# that the scaled box lies in [c - h, c + h] (up to that error). Boxes are grouped by the binary
# exponent of their largest h, and H is the largest h of a group in each dimension. If a box of
# group A and one of group B share a point (and so if their interiors meet), their centres are
# at most H_A + H_B + 2^-1074 apart in every dimension; the k-d tree computes the distance with
# a relative error of at most 2^-53, so the radius below, with its relative and absolute slack
# (and the relative error of H_A + H_B), finds every such pair; the tree prunes with the same
# rounded differences, which round monotonically, so it never prunes such a pair away.
def _radius(half_a: np.ndarray, half_b: np.ndarray) -> float:
    """The search radius for boxes of groups with largest half-widths ``half_a`` and ``half_b``."""
    return float((half_a + half_b).max()) * (1 + 1e-9) + 2.0**-1000


def _candidates(lo: np.ndarray, hi: np.ndarray):
    """Index arrays ``(a, b)``, batch by batch (at most :data:`_PAIRS` pairs at a time): a
    superset of the pairs of boxes that share a point (see above), each such pair found at
    least once, in one order or the other; pairs ``a[k] == b[k]`` included."""
    span = hi.max(0) / 2 - lo.min(0) / 2
    scale = np.ldexp(1.0, np.clip(-np.frexp(span)[1], -1000, 1000))
    a, b = lo * scale, hi * scale
    centre = a / 2 + b / 2
    half = np.nextafter(np.maximum(b - centre, centre - a), np.inf)
    group = np.frexp(half.max(1))[1]
    members = [np.flatnonzero(group == g) for g in np.unique(group)]  # smallest boxes first
    largest = [half[m].max(0) for m in members]
    for i, large in enumerate(members):
        tree = cKDTree(centre[large])
        for j, small in enumerate(members[:i + 1]):
            radius = _radius(largest[i], largest[j])
            counts = tree.query_ball_point(centre[small], radius, p=np.inf, return_length=True)
            batch = np.cumsum(counts) // _PAIRS
            for k in np.unique(batch):
                part = small[batch == k]
                near = cKDTree(centre[part]).sparse_distance_matrix(tree, radius, p=np.inf, output_type="ndarray")
                yield part[near["i"]], large[near["j"]]


def overlap(lo: np.ndarray, hi: np.ndarray) -> bool:
    """Whether the interiors of two of the (nonempty) boxes meet, decided exactly on the float
    bounds for every pair the k-d trees find near (all pairs that may meet: see above)."""
    if len(lo) < 2:
        return False
    return any(bool((np.all((lo[a] < hi[b]) & (lo[b] < hi[a]), axis=1) & (a != b)).any())
               for a, b in _candidates(lo, hi))


def touching_pairs(lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Every pair ``(i, j)``, ``i != j``, of boxes that share at least a point (closed boxes:
    ``lo_i <= hi_j`` and ``lo_j <= hi_i`` in every dimension), decided exactly on the float
    bounds for every pair the k-d trees find near; a pair may appear in both orders."""
    found = [np.zeros((0, 2), dtype=np.intp)]
    if len(lo) > 1:
        for a, b in _candidates(lo, hi):
            touch = np.all((lo[a] <= hi[b]) & (lo[b] <= hi[a]), axis=1) & (a != b)
            found.append(np.stack([a[touch], b[touch]], axis=1))
    return np.concatenate(found)


def _exact(value: float) -> int:
    """``value`` in units of 2^-1074, exactly."""
    numerator, denominator = value.as_integer_ratio()
    return numerator << (_EXPONENT - denominator.bit_length() + 1)


def volume(lo: np.ndarray, hi: np.ndarray) -> int:
    """The boxes' total volume in units of 2^(-1074 n), exactly: each distinct interval of each
    dimension is measured once in integers, and the boxes are counted per vector of widths."""
    values, lo_rank, hi_rank = _ranks(lo, hi)
    widths, width_index = [], []
    for d, distinct in enumerate(values):
        exact = [_exact(float(v)) for v in distinct]
        intervals, interval = np.unique(lo_rank[:, d] * len(distinct) + hi_rank[:, d], return_inverse=True)
        measured = [exact[i % len(distinct)] - exact[i // len(distinct)] for i in intervals.tolist()]
        kinds = sorted(set(measured))
        position = {w: k for k, w in enumerate(kinds)}
        widths.append(kinds)
        width_index.append(np.array([position[w] for w in measured], np.int64)[interval])
    classes, counts = np.unique(np.stack(width_index, 1), axis=0, return_counts=True)
    total = 0
    for row, count in zip(classes.tolist(), counts.tolist()):
        product = count
        for d, k in enumerate(row):
            product *= widths[d][k]
        total += product
    return total
