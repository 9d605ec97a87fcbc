"""The 2-D slices of X on which the report draws its state-space figures (verify/report/_slices.py),
and the section of an ellipsoid by a slice (the stability figure)."""
from __future__ import annotations

import numpy as np
import pytest

from verify.report._figures import ellipse_points, ellipse_section
from verify.report._slices import SLICE_TRUTH, Slice, default_pairs, default_slices, state_labels


@pytest.mark.parametrize("n, pairs", [(1, ()), (2, ((0, 1),)), (3, ((0, 1), (1, 2))), (4, ((0, 1), (2, 3))),
                                      (5, ((0, 1), (2, 3), (3, 4)))])
def test_default_pairs(n, pairs):
    assert default_pairs(n) == pairs


def test_state_labels_are_the_names_only_when_there_is_one_for_each_coordinate():
    assert state_labels(("p", "v", "theta"), 3) == ("p", "v", "theta")
    assert state_labels(("p", "v"), 3) == ("x1", "x2", "x3")
    assert state_labels(None, 2) == ("x1", "x2")


def test_the_boxes_drawn_are_exactly_those_that_contain_the_slice():
    cut = Slice(0, 2, ("p", "v", "theta", "omega"))  # fixed: v (1) and omega (3)
    assert cut.fixed == (1, 3)
    #                  lo: p     v     theta omega  hi: p    v    theta omega
    boxes = np.array([[-1.0, -0.1, -1.0, -0.2, -0.5, 0.1, -0.5, 0.3],   # both fixed ranges hold 0: drawn
                      [-1.0, 0.0, -1.0, -0.2, -0.5, 0.1, -0.5, 0.0],    # 0 on the faces: drawn
                      [-1.0, 0.05, -1.0, -0.2, -0.5, 0.1, -0.5, 0.3],   # v above 0
                      [-1.0, -0.1, -1.0, -0.4, -0.5, 0.1, -0.5, -0.2],  # omega below 0
                      [2.0, -0.1, 3.0, -0.2, 2.5, 0.1, 3.5, 0.3]])      # far out in p, theta: drawn
    assert cut.meets(boxes).tolist() == [True, True, False, False, True]
    assert cut.extent(boxes[[0, 4]]).tolist() == [[-1.0, -1.0, -0.5, -0.5], [2.0, 3.0, 2.5, 3.5]]
    plane = Slice(0, 1, ("z", "zdot"))
    assert plane.meets(boxes[:, [0, 1, 4, 5]]).all()  # X's own plane: every cell


def test_keys_and_words_of_a_slice_and_of_the_plane():
    cut = default_slices(("p", "v", "theta", "omega"), 4)[0]
    assert (cut.i, cut.j, cut.key("stability")) == (0, 1, "stability_slice_0_1")
    assert cut.caption("Caption.", "On a slice.") == f"Slice theta = omega = 0 of X; axes p, v. On a slice. {SLICE_TRUTH}"
    assert cut.caption("Caption.") == f"Slice theta = omega = 0 of X; axes p, v. Caption. {SLICE_TRUTH}"
    assert cut.title("Title") == "Title\non the slice theta = omega = 0 of X"
    plane = default_slices(("z", "zdot"), 2)[0]
    assert (plane.key("stability"), plane.caption("Caption.", "On a slice."), plane.title("Title")) == \
        ("stability", "Caption.", "Title")
    assert cut.embed(np.array([1.0, 2.0]), np.array([3.0, 4.0])).tolist() == [[1, 3, 0, 0], [2, 4, 0, 0]]
    assert cut.project(np.arange(8.0).reshape(2, 4)).tolist() == [[0, 1], [4, 5]]


def test_the_section_of_an_ellipsoid_by_a_slice():
    rng = np.random.default_rng(3)
    root = rng.normal(size=(4, 4))
    p = root @ root.T + 4 * np.eye(4)
    centre, rho = np.array([0.1, -0.2, 0.15, 0.05]), 2.0
    cut = Slice(1, 3, ("a", "b", "c", "d"))
    matrix, level, middle = ellipse_section(p, rho, centre, cut)
    boundary = cut.embed(*ellipse_points(matrix, level, middle).T)
    offsets = boundary - centre
    assert np.allclose(np.einsum("ki,ij,kj->k", offsets, p, offsets), rho)  # on the ellipsoid, in the slice
    assert np.allclose(p[np.ix_([1, 3], [1, 3])], matrix)
    # a slice that misses the ellipsoid has no section
    assert ellipse_section(p, 1e-3, np.array([0.0, 0.0, 1.0, 0.0]), cut)[1] <= 0
    # two states: the ellipse itself, exactly
    planar = np.array([[2.0, 0.5], [0.5, 1.0]])
    same = ellipse_section(planar, 0.3, np.array([0.1, -0.2]), Slice(0, 1, ("z", "zdot")))
    assert same[1] == 0.3 and same[2].tolist() == [0.1, -0.2] and same[0].tolist() == planar.tolist()
