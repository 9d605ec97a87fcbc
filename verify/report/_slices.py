"""The planes of X in which the report draws its state-space figures.

A two-state X is its own plane. With three or more states each such figure is drawn on 2-D
slices: the plane through the origin spanned by two state coordinates i and j, every other
coordinate fixed at 0 (:func:`default_pairs` chooses which). The figures
(:mod:`verify.report._figures`) and the page (:mod:`verify.report._html`: figure keys and
captions) both read this module, which needs no matplotlib.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

#: What every caption of a slice adds: the picture is not all of X.
SLICE_TRUTH = ("A slice shows only the part of X, and of each set, that lies in this plane; the shares of X in the "
               "certificate (certified area fractions) are over all of X, not over this slice.")


def state_labels(names: Sequence[str] | None, n: int) -> tuple[str, ...]:
    """The names of the ``n`` state coordinates: ``names`` if there are ``n`` of them, else x1..xn."""
    names = tuple(names or ())
    return names if len(names) == n else tuple(f"x{k + 1}" for k in range(n))


def default_pairs(n: int) -> tuple[tuple[int, int], ...]:
    """The coordinate pairs of the default slices of an ``n``-state X: consecutive pairs
    (0, 1), (2, 3), ..., an odd last coordinate paired with the one before it (n = 3: (0, 1)
    and (1, 2)); for n = 2 the single pair (0, 1), X itself; none for n = 1."""
    pairs = [(k, k + 1) for k in range(0, n - 1, 2)]
    if n % 2 and n > 1:
        pairs.append((n - 2, n - 1))
    return tuple(pairs)


@dataclass(frozen=True)
class Slice:
    """The plane through the origin spanned by state coordinates ``i`` and ``j`` (the others 0).

    ``names`` are the names of all n coordinates (:func:`state_labels`). For n = 2 the slice is
    X's plane itself: its figure keys and captions are those of the planar figures.
    """

    i: int
    j: int
    names: tuple[str, ...]

    @property
    def fixed(self) -> tuple[int, ...]:
        """The coordinates fixed at 0 on the slice (none for a two-state X)."""
        return tuple(k for k in range(len(self.names)) if k not in (self.i, self.j))

    @property
    def axes(self) -> tuple[str, str]:
        """The names of the horizontal and the vertical axis."""
        return self.names[self.i], self.names[self.j]

    def key(self, name: str) -> str:
        """The figure key of figure ``name`` on this slice: ``name`` for X's own plane, else
        ``name_slice_i_j``."""
        return f"{name}_slice_{self.i}_{self.j}" if self.fixed else name

    def where(self) -> str:
        """Which slice, in words: "slice theta = omega = 0 of X" ("" for X's own plane)."""
        return f"slice {' = '.join(self.names[k] for k in self.fixed)} = 0 of X" if self.fixed else ""

    def title(self, title: str) -> str:
        """A figure's title, on a slice with the slice as a second line."""
        return f"{title}\non the {self.where()}" if self.fixed else title

    def caption(self, caption: str, slice_caption: str | None = None) -> str:
        """A figure's caption: ``caption`` on X's own plane; on a slice ``slice_caption`` (default
        ``caption``), led by which slice it is ("Slice theta = omega = 0 of X; axes p, v.") and
        followed by :data:`SLICE_TRUTH`."""
        if not self.fixed:
            return caption
        lead = f"{self.where()[0].upper()}{self.where()[1:]}; axes {', '.join(self.axes)}."
        return f"{lead} {slice_caption or caption} {SLICE_TRUTH}"

    def embed(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """The states (N, n) of the slice with coordinate i = ``a`` and j = ``b`` (the others 0)."""
        points = np.zeros((len(a), len(self.names)))
        points[:, self.i], points[:, self.j] = a, b
        return points

    def project(self, states: np.ndarray) -> np.ndarray:
        """States (..., n) projected onto the slice's two coordinates (..., 2)."""
        return np.asarray(states)[..., [self.i, self.j]]

    def meets(self, boxes: np.ndarray) -> np.ndarray:
        """Which of the boxes, rows ``[*lo, *hi]`` (N, 2n), contain the slice's part of them:
        ``lo_k <= 0 <= hi_k`` for every fixed coordinate k."""
        n = len(self.names)
        fixed = list(self.fixed)
        return np.all((boxes[:, fixed] <= 0.0) & (boxes[:, [n + k for k in fixed]] >= 0.0), axis=1)

    def extent(self, boxes: np.ndarray) -> np.ndarray:
        """The boxes, rows ``[*lo, *hi]`` (N, 2n), as rectangles ``(lo_i, lo_j, hi_i, hi_j)`` of the slice."""
        n = len(self.names)
        return boxes[:, [self.i, self.j, n + self.i, n + self.j]]


def default_slices(names: Sequence[str] | None, n: int) -> tuple[Slice, ...]:
    """The default slices (:func:`default_pairs`) of an ``n``-state X whose coordinates are ``names``."""
    labels = state_labels(names, n)
    return tuple(Slice(i, j, labels) for i, j in default_pairs(n))
