"""Inline SVG figures of the HTML report (:mod:`verify.report._html`).

The certificate holds the numbers; the pictures need a little more: V on a grid, the simulated
basin and a few trajectories of the true closed loop, computed from the model and the system.
:func:`verify.report._presentation.build_figures` draws every figure of a report with these
functions and returns ``{name: svg}`` for :func:`verify.report._html.render_report`.
The state-space figures are drawn in X's plane for two states, and on each default 2-D slice
through the origin (:mod:`verify.report._slices`) for three or more.

Every figure is drawn on a :class:`matplotlib.figure.Figure` (no pyplot state) and written with
the SVG backend: text kept as text (``svg.fonttype = none``), no date, a fixed hash salt (the
same inputs give the same bytes), and with the XML prolog, the DTD link and the namespace
attributes stripped, so the page holds no URL of another host. Element ids get a per-figure
prefix so that several figures can share one HTML page.

Simulations are estimates, never proofs; the figures say so in their legends.
"""
from __future__ import annotations

import copy
import io
import math
import re
from typing import Any, Mapping

import matplotlib
import numpy as np
import torch
from matplotlib.backends.backend_svg import FigureCanvasSVG
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Circle, Patch, Rectangle
from matplotlib.ticker import NullFormatter
from scipy import ndimage

from coils.model import CoILSModel
from coils.simulate import rollout, true_closed_loop
from coils.systems import System
from verify import checks as registry
from verify.certificate import Certificate, number, said
from verify.checks._grid import BASIN_RADIUS_FRACTION, BASIN_STEP, simulate_convergence
from verify.report._slices import Slice, default_slices

PASS, FAIL, AMBER = "#1a7f37", "#cf222e", "#e08a00"
SET_FILL, BASIN, EXCLUDED = "#2da44e", "#0969da", "#6e7781"
#: RK4 step of the figures' true trajectories: the simulated basin's. They are drawings, not
#: checks: the bundled planar and unicycle ones lie within 1e-7 half-widths of X of those of a
#: 0.01 s step, which took about a fifth of a planar report's time.
TRAJECTORY_STEP = BASIN_STEP
_RC = {"svg.fonttype": "none", "svg.hashsalt": "coils-report", "font.size": 9.0}
_METADATA = {"Date": None, "Creator": None, "Format": None, "Type": None}


# --- SVG text ---------------------------------------------------------------------------------
def svg_text(figure: Figure, prefix: str) -> str:
    """``figure`` as an inline ``<svg>`` element without prolog, DTD or namespace URLs.

    Ids and the references to them (``href="#id"``, ``url(#id)``) get ``prefix`` so that the
    ids of several figures in one page never collide. matplotlib names clip paths and markers by
    a hash of their coordinates, whose last bits may differ from run to run while the drawing
    does not: they are numbered in order of appearance instead, so that one figure is one text.
    """
    FigureCanvasSVG(figure)
    buffer = io.StringIO()
    with matplotlib.rc_context(_RC):
        figure.savefig(buffer, format="svg", metadata=_METADATA)
    text = buffer.getvalue()
    text = text[text.index("<svg"):]
    text = _numbered_ids(text)
    text = re.sub(r'\s+xmlns(:\w+)?="[^"]*"', "", text, count=0)
    text = re.sub(r'\bid="([^"]+)"', rf'id="{prefix}-\1"', text)
    text = re.sub(r'href="#([^"]+)"', rf'href="#{prefix}-\1"', text)
    text = re.sub(r"url\(#([^)]+)\)", rf"url(#{prefix}-\1)", text)
    text = re.sub(r'\bd="[^"]*"', _round_path, text)
    text = re.sub(r'<svg\s+width="[^"]*"\s+height="[^"]*"', f'<svg class="figure" role="img" '
                  f'aria-label="{prefix.replace("_", " ")}"', text, count=1)
    return text.strip()


def _numbered_ids(text: str) -> str:
    """matplotlib's hashed ids of clip paths (``p`` and 10 hex digits) and markers (``m``) as
    ``p0, p1, ...`` and ``m0, m1, ...`` in order of appearance, with every reference to them."""
    numbered, counts = {}, {"p": 0, "m": 0}
    for name in dict.fromkeys(re.findall(r'\bid="([pm][0-9a-f]{10})"', text)):
        numbered[name] = f"{name[0]}{counts[name[0]]}"
        counts[name[0]] += 1
    return re.sub(r"\b[pm][0-9a-f]{10}\b", lambda found: numbered.get(found.group(0), found.group(0)), text)


def _round_path(match: re.Match) -> str:
    """Path coordinates to 0.01 pt (invisible at any zoom; shrinks contour paths severalfold)."""
    return re.sub(r"(\d+\.\d\d)\d+", r"\1", match.group(0))


def _figure(width: float, height: float) -> Figure:
    with matplotlib.rc_context(_RC):
        return Figure(figsize=(width, height), layout="constrained")


# --- certificate access -----------------------------------------------------------------------
def _cells(certificate: Certificate, check: str, key: str, cut: Slice) -> tuple[np.ndarray, int, np.ndarray]:
    """The cells ``details[key]`` of ``check`` (rows ``[*lo, *hi]``) whose boxes contain the
    slice ``cut``, as its rectangles ``(lo_i, lo_j, hi_i, hi_j)``; how many cells the certificate
    lists; and which of them are drawn (mask)."""
    found = certificate.checks.get(check)
    array = np.asarray((found.details.get(key) if found is not None else None) or [], dtype=float)
    width = 2 * len(cut.names)
    boxes = array.reshape(-1, width) if array.size and array.shape[-1] == width else np.zeros((0, width))
    drawn = cut.meets(boxes)
    return cut.extent(boxes[drawn]), len(boxes), drawn


# --- computations (estimates for display) -----------------------------------------------------
def _slice_grid(system: System, cut: Slice, k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The k x k grid of the slice ``cut`` of X: its axes and its states (k * k, n), first axis slowest."""
    xs = np.linspace(system.x_lb[cut.i], system.x_ub[cut.i], k)
    ys = np.linspace(system.x_lb[cut.j], system.x_ub[cut.j], k)
    mesh = np.meshgrid(xs, ys, indexing="ij")
    return xs, ys, cut.embed(mesh[0].ravel(), mesh[1].ravel())


class _Plane:
    """V on a k x k grid of the slice ``cut`` of X (indexing ``values[i, j] = V(xs[i], ys[j])``)."""

    def __init__(self, model64: CoILSModel, system: System, k: int, cut: Slice):
        self.xs, self.ys, points = _slice_grid(system, cut, k)
        with torch.no_grad():
            self.values = model64.V(torch.as_tensor(points)).numpy().reshape(k, k)

    def component(self, level: float) -> np.ndarray:
        """Mask of the component of {V <= level} that contains the origin (as the grid check)."""
        below = self.values <= level
        labels, _ = ndimage.label(below)
        origin = (int(np.argmin(np.abs(self.xs))), int(np.argmin(np.abs(self.ys))))
        return (labels == labels[origin]) & below if below[origin] else np.zeros_like(below)


def _trajectories(model64: CoILSModel, system: System, cut: Slice, n: int, t_final: float,
                  seed: int = 0) -> np.ndarray:
    """States (T + 1, n, 2) of ``n`` true closed-loop trajectories from seeded uniform starts on
    the slice ``cut`` of X, projected onto the slice (they leave it from three states on)."""
    axes = [cut.i, cut.j]
    start = np.random.default_rng(seed).uniform(np.asarray(system.x_lb)[axes], np.asarray(system.x_ub)[axes], (n, 2))
    result = rollout(true_closed_loop(system, model64), cut.embed(start[:, 0], start[:, 1]), t_final,
                     dt=TRAJECTORY_STEP, bound=system.escape_box())
    return cut.project(result.x)


# --- drawing ----------------------------------------------------------------------------------
def _rectangles(ax, cells: np.ndarray, colour: str, alpha: float) -> None:
    for lo0, lo1, hi0, hi1 in cells:
        ax.add_patch(Rectangle((lo0, lo1), hi0 - lo0, hi1 - lo1, facecolor=colour, edgecolor=colour,
                               linewidth=0.3, alpha=alpha, zorder=3))


def _frame(ax, system: System, cut: Slice, title: str, reach: float | None = None) -> None:
    """The slice ``cut`` of X (or, with ``reach``, the square ``[-reach, reach]^2`` of it), its
    axes' names, the title (with the slice's fixed coordinates), the origin."""
    ax.set_xlim(*((-reach, reach) if reach else (system.x_lb[cut.i], system.x_ub[cut.i])))
    ax.set_ylim(*((-reach, reach) if reach else (system.x_lb[cut.j], system.x_ub[cut.j])))
    ax.set_aspect("equal", adjustable="box")
    x_label, y_label = cut.axes
    ax.set_xlabel(x_label)
    ax.set_ylabel(y_label)
    ax.set_title(cut.title(title), fontsize=10)
    ax.plot([0.0], [0.0], marker="+", color="black", markersize=8, zorder=6)


def _v_lines(ax, plane: _Plane, count: int = 12) -> None:
    top = float(np.quantile(plane.values, 0.98))
    if top > 0:
        levels = top * np.linspace(0.0, 1.0, count + 1)[1:] ** 2
        ax.contour(plane.xs, plane.ys, plane.values.T, levels=levels, colors="#8c959f",
                   linewidths=0.5, zorder=1)


def _region(ax, plane: _Plane, level: float | None, colour: str = SET_FILL) -> bool:
    if level is None or not math.isfinite(level):
        return False
    mask = plane.component(level).astype(float)
    if not mask.any():
        return False
    ax.contourf(plane.xs, plane.ys, mask.T, levels=[0.5, 1.5], colors=[colour], alpha=0.35, zorder=2)
    ax.contour(plane.xs, plane.ys, mask.T, levels=[0.5], colors=[colour], linewidths=1.4, zorder=4)
    return True


class FigureInputs:
    """What a check's figure is drawn from: the certificate, the system, the slice of X it is
    drawn on (``cut``; default the first default slice, X's plane for two states) and (computed
    on first use, once for every figure of that slice) V on a grid of the slice, the simulated
    basin and a few true trajectories. Simulations are estimates."""

    def __init__(self, certificate: Certificate, model64: CoILSModel, system: System, grid: int, basin_grid: int,
                 basin_t_final: float, trajectories: int, trajectory_t_final: float, cut: Slice | None = None) -> None:
        self.certificate, self.model64, self.system = certificate, model64, system
        self.slice = cut if cut is not None else next(iter(default_slices(system.state_names, system.state_dim)), None)
        self._options = (grid, basin_grid, basin_t_final, trajectories, trajectory_t_final)
        self._plane = self._basin = self._paths = None
        self._simulated = False

    @property
    def plane(self) -> "_Plane":
        if self._plane is None:
            self._plane = _Plane(self.model64, self.system, self._options[0], self.slice)
        return self._plane

    def _simulate(self) -> None:
        if self._simulated or not self.system.simulates:
            return
        self._simulated = True
        _, basin_grid, basin_t_final, trajectories, trajectory_t_final = self._options
        xs, ys, starts = _slice_grid(self.system, self.slice, basin_grid)
        radius = BASIN_RADIUS_FRACTION * self.system.half_width  # the certificate's simulated_basin_fraction's
        _, converged = simulate_convergence(self.model64, self.system, starts, radius, basin_t_final)
        self._basin = (xs, ys, converged.reshape(basin_grid, basin_grid))
        if trajectories:
            self._paths = _trajectories(self.model64, self.system, self.slice, trajectories, trajectory_t_final)

    @property
    def basin(self) -> tuple | None:
        self._simulate()
        return self._basin

    @property
    def paths(self) -> np.ndarray | None:
        self._simulate()
        return self._paths


def region_portrait(inputs: FigureInputs, check: str, title: str) -> Figure:
    """Certified sublevel set of ``check``, its failing and unknown cells, excluded ball,
    simulated basin and true trajectories over V's level lines, on the slice of ``inputs``
    (the cells whose boxes contain it; trajectories from it, projected onto it)."""
    figure = _figure(6.6, 5.6)
    ax = figure.subplots()
    handles = _portrait_levels(ax, inputs, check) + _portrait_cells(ax, inputs, check)
    radius = inputs.certificate.value(check, "excluded_radius")
    if radius:
        handles.append(_excluded_ball(ax, radius))
    handles += _portrait_simulations(ax, inputs.basin, inputs.paths)
    _frame(ax, inputs.system, inputs.slice, title)
    figure.legend(handles=handles, loc="outside lower center", ncols=2, fontsize=7.5, frameon=False)
    return figure


def _portrait_levels(ax, inputs: FigureInputs, check: str) -> list:
    """V's level lines, the set certified by ``check``, beside a data check's set those certified
    from f's formula, and the sampled level; their legend entries."""
    certificate, plane = inputs.certificate, inputs.plane
    _v_lines(ax, plane)
    level = certificate.value(check, registry.definition(check).region.level_term)
    handles = [Line2D([], [], color="#8c959f", lw=0.6, label="level lines of V")]
    if _region(ax, plane, level):
        handles.append(Patch(facecolor=SET_FILL, alpha=0.5, edgecolor=SET_FILL,
                             label=f"certified {{V <= {said(level, 'exact')}}}"))
    compare = registry.region_checks() if registry.definition(check).needs_data else ()
    for other in compare:  # beside the data's set, the sets certified from f's formula
        other_level = certificate.value(other.name, other.region.level_term) if other.name != check else None
        if other_level is not None and other.name in certificate.checks and plane.component(other_level).any():
            ax.contour(plane.xs, plane.ys, plane.component(other_level).astype(float).T, levels=[0.5],
                       colors=["#1f6feb"], linewidths=1.0, zorder=4)
            handles.append(Line2D([], [], color="#1f6feb", lw=1.0,
                                  label=f"set certified by {other.name} (V <= {said(other_level, 'exact')})"))
    sampled = certificate.value(check, "sampled_level")
    if sampled is not None and sampled > 0:
        mask = plane.component(sampled).astype(float)
        if mask.any():
            ax.contour(plane.xs, plane.ys, mask.T, levels=[0.5], colors=[PASS], linewidths=0.9,
                       linestyles="dotted", zorder=4)
            handles.append(Line2D([], [], color=PASS, lw=0.9, ls="dotted",
                                  label=f"sampled level {said(sampled, 'estimate')} (estimate)"))
    return handles


def _portrait_cells(ax, inputs: FigureInputs, check: str) -> list:
    """The failing and unknown cells ``check`` lists that meet the slice, and where it wants
    data; their legend entries (with how many cells there are)."""
    certificate = inputs.certificate
    failing, failing_listed, _ = _cells(certificate, check, "failing_cells", inputs.slice)
    unknown, unknown_listed, unknown_drawn = _cells(certificate, check, "unknown_cells", inputs.slice)
    _rectangles(ax, failing, FAIL, 0.75)
    _rectangles(ax, unknown, AMBER, 0.6)
    details = certificate.checks[check].details
    counts = details.get("cells") or {}
    handles = []
    if failing_listed:
        label = _shown("decrease refuted", len(failing), counts.get("fail", failing_listed))
        handles.append(Patch(color=FAIL, alpha=0.75, label=label))
    if unknown_listed:
        total = counts.get("unknown", 0) + counts.get("need_data", 0)  # the local-data check lists both
        handles.append(Patch(color=AMBER, alpha=0.6, label=_shown("inconclusive", len(unknown), total)))
    wanted = details.get("data_wanted_at") or []
    if wanted:  # the centres of the listed unknown cells, in their order: those of the cells drawn
        points = inputs.slice.project(np.asarray(wanted, dtype=float)[:, :inputs.system.state_dim][unknown_drawn])
        ax.scatter(points[:, 0], points[:, 1], marker="x", s=10, color="#6639ba", linewidths=0.7, zorder=5)
        handles.append(Line2D([], [], ls="none", marker="x", color="#6639ba", label="data wanted at (x, u*(x))"))
    return handles


def _excluded_ball(ax, radius: float, zorder: int = 5) -> Patch:
    """The excluded ball ``||x|| <= radius``, drawn; its legend entry."""
    ax.add_patch(Circle((0.0, 0.0), radius, facecolor=EXCLUDED, edgecolor="black", lw=0.5, alpha=0.6, zorder=zorder))
    return Patch(facecolor=EXCLUDED, alpha=0.6, label=f"excluded ball ||x|| <= {said(radius, 'exact')}")


def _portrait_simulations(ax, basin: tuple | None, paths: np.ndarray | None) -> list:
    """The simulated basin (hatched, its boundary dashed) and the true trajectories (estimates);
    their legend entries."""
    handles = []
    if basin is not None:
        xs, ys, converged = basin
        if converged.any():
            ax.contourf(xs, ys, converged.T.astype(float), levels=[0.5, 1.5], colors="none", hatches=["...."],
                        zorder=2)
            ax.contour(xs, ys, converged.T.astype(float), levels=[0.5], colors=[BASIN], linewidths=1.2,
                       linestyles="dashed", zorder=4)
        handles.append(Line2D([], [], color=BASIN, lw=1.2, ls="dashed",
                              label=f"simulated basin, {said(float(converged.mean()), 'estimate', percent=True)} of starts (estimate)"))
    if paths is not None:
        for j in range(paths.shape[1]):
            ax.plot(paths[:, j, 0], paths[:, j, 1], color="black", lw=1.0, zorder=6)
            ax.plot(paths[0, j, 0], paths[0, j, 1], marker="o", color="black", markersize=3.5, zorder=6)
            ax.plot(paths[-1, j, 0], paths[-1, j, 1], marker="s", color="black", markerfacecolor="white",
                    markersize=3.5, zorder=6)
        handles.append(Line2D([], [], color="black", lw=1.0, marker="o", markersize=3.5,
                              label=f"{paths.shape[1]} true trajectories (simulated)"))
    return handles


def ellipse_section(p: np.ndarray, rho: float, centre: np.ndarray, cut: Slice) -> tuple[np.ndarray, float, np.ndarray]:
    """The section of the ellipsoid ``(x - centre)^T P (x - centre) <= rho`` by the slice ``cut``:
    ``(A, level, y0)`` with the section ``(y - y0)^T A (y - y0) <= level`` in the slice's two
    coordinates y (empty if ``level <= 0``; for two states the ellipsoid itself)."""
    s, f = [cut.i, cut.j], list(cut.fixed)
    p_ss, p_sf, p_ff = p[np.ix_(s, s)], p[np.ix_(s, f)], p[np.ix_(f, f)]
    c_s, c_f = centre[s], centre[f]
    shift = np.linalg.solve(p_ss, p_sf @ c_f)
    return p_ss, float(rho - c_f @ (p_ff @ c_f - p_sf.T @ shift)), c_s + shift


def ellipse_points(p: np.ndarray, rho: float, centre: np.ndarray, count: int = 200) -> np.ndarray:
    """Points of the boundary ``(x - centre)^T P (x - centre) = rho`` of a planar ellipse."""
    values, vectors = np.linalg.eigh(np.asarray(p, float))
    t = np.linspace(0.0, 2 * np.pi, count)
    circle = np.stack([np.cos(t), np.sin(t)])
    return (np.asarray(centre, float)[:, None] + vectors @ (np.sqrt(rho / values)[:, None] * circle)).T


#: Starts on the excluded ball's circle and seconds simulated in the stability figure.
STABILITY_STARTS = 8
STABILITY_SECONDS = 15.0


def stability_figure(inputs: FigureInputs, check: str = "stability") -> Figure | None:
    """Close-up of the origin on the slice of ``inputs``: the excluded ball, the certified
    ellipsoid E around the proven equilibrium x_e (its section by the slice), and true
    trajectories from the ball's circle (simulated; x_e and the trajectories projected onto the
    slice). None without a certified ellipsoid that meets the slice."""
    certificate, system, cut = inputs.certificate, inputs.system, inputs.slice
    result = certificate.checks.get(check)
    details = result.details if result is not None else {}
    p, rho = details.get("lyapunov_matrix"), certificate.value(check, "ellipsoid_level")
    box = details.get("equilibrium_box")
    if p is None or rho is None or box is None:
        return None
    equilibrium = 0.5 * (np.asarray(box["lo"], float) + np.asarray(box["hi"], float))
    matrix, level, centre = ellipse_section(np.asarray(p, float), rho, equilibrium, cut)
    if level <= 0:
        return None
    boundary = ellipse_points(matrix, level, centre)
    radius = certificate.value(check, "excluded_radius") or 0.0
    reach = 1.15 * max(float(np.max(np.abs(boundary))), radius)
    figure = _figure(5.6, 5.4)
    ax = figure.subplots()
    ax.fill(boundary[:, 0], boundary[:, 1], color=SET_FILL, alpha=0.35, zorder=1)
    ax.plot(boundary[:, 0], boundary[:, 1], color=PASS, lw=1.2, zorder=3)
    handles = [Patch(facecolor=SET_FILL, alpha=0.35, edgecolor=PASS,
                     label=f"E = {{(x - x_e)^T P (x - x_e) <= {said(rho, 'exact')}}} (certified)")]
    if radius:
        handles.append(_excluded_ball(ax, radius, zorder=2))
    if system.simulates and radius:
        angles = np.linspace(0.0, 2 * np.pi, STABILITY_STARTS, endpoint=False)
        starts = cut.embed(radius * np.cos(angles), radius * np.sin(angles))
        paths = cut.project(rollout(true_closed_loop(system, inputs.model64), starts, STABILITY_SECONDS,
                                     dt=TRAJECTORY_STEP).x)
        for j in range(paths.shape[1]):
            ax.plot(paths[:, j, 0], paths[:, j, 1], color="black", lw=0.8, zorder=4)
        handles.append(Line2D([], [], color="black", lw=0.8,
                              label=f"true trajectories from the ball's circle ({STABILITY_SECONDS:g} s, simulated)"))
    shown = cut.project(equilibrium)
    ax.plot([shown[0]], [shown[1]], marker="x", color=FAIL, markersize=8, mew=1.6, zorder=6)
    handles.append(Line2D([], [], ls="none", marker="x", color=FAIL, label="x_e, the proven equilibrium"))
    _frame(ax, system, cut, "Near the origin: equilibrium x_e and certified ellipsoid E", reach)
    figure.legend(handles=handles, loc="outside lower center", ncols=1, fontsize=7.5, frameon=False)
    return figure


def _shown(label: str, drawn: int, total: Any) -> str:
    total = int(total) if isinstance(total, (int, float)) else drawn
    return f"{label}: {total} cell{'' if total == 1 else 's'}" + (f" ({drawn} drawn)" if drawn < total else "")


def lyapunov_figure(certificate: Certificate, system: System, cut: Slice, plane: _Plane,
                    styles: Mapping[str, str]) -> Figure:
    """Filled contours of V on the slice ``cut`` (V on it: ``plane``) with the certified level
    of every region check, in its line style (``styles``, by check name)."""
    figure = _figure(6.2, 5.0)
    ax = figure.subplots()
    top = float(plane.values.max())
    levels = (top if top > 0 else 1.0) * np.linspace(0.0, 1.0, 17) ** 2
    filled = ax.contourf(plane.xs, plane.ys, plane.values.T, levels=levels, cmap="Blues", zorder=1)
    ax.contour(plane.xs, plane.ys, plane.values.T, levels=levels, colors="#57606a", linewidths=0.35, zorder=2)
    handles = []
    for found in registry.region_checks():
        check, style = found.name, styles[found.name]
        level = certificate.value(check, found.region.level_term)
        if level is not None and math.isfinite(level) and plane.component(level).any():
            ax.contour(plane.xs, plane.ys, plane.component(level).T.astype(float), levels=[0.5], colors=[PASS],
                       linewidths=1.6, linestyles=style, zorder=3)
            handles.append(Line2D([], [], color=PASS, lw=1.6, ls=style, label=f"certified level c = {said(level, 'exact')} ({check})"))
    figure.colorbar(filled, ax=ax, label="V(x)", format="%.3g")
    _frame(ax, system, cut, "Learned Lyapunov function V")
    if handles:
        ax.legend(handles=handles, loc="upper right", fontsize=7.5, framealpha=0.85)
    return figure


def condition_figure(certificate: Certificate, check: str) -> Figure | None:
    """LHS and RHS of Theorem 2's condition against r (log-log), from the ``radii`` that
    ``check`` records and its terms ``r`` and ``lhs_with_sampled_values``."""
    rows = certificate.checks[check].details.get("radii") or []
    rows = [(number(row.get("r")), number(row.get("lhs")), number(row.get("rhs"))) for row in rows]
    rows = [row for row in rows if all(v is not None and math.isfinite(v) and v > 0 for v in row)]
    if not rows:
        return None
    r, lhs, rhs = (np.array(column) for column in zip(*rows))
    figure = _figure(6.2, 3.4)
    ax = figure.subplots()
    ax.loglog(r, lhs, "o-", color=FAIL, lw=1.4, markersize=3.5, label="LHS (L_f + L_f*) delta + e (upper bound)")
    ax.loglog(r, rhs, "s-", color=PASS, lw=1.4, markersize=3.5, label="RHS alpha eps_pd r^2 / M_r (lower bound)")
    holds = lhs < rhs
    if holds.any():
        ax.fill_between(r, lhs, rhs, where=holds, color=PASS, alpha=0.15, label="condition holds")
    checked = certificate.value(check, "r")
    optimistic = certificate.value(check, "lhs_with_sampled_values")
    if checked and optimistic and math.isfinite(optimistic) and optimistic > 0:
        ax.loglog([checked], [optimistic], marker="D", ls="none", color=FAIL, markerfacecolor="white",
                  label=f"LHS with sampled values at r checked: {said(optimistic, 'estimate')} (estimate)")
    if checked:
        ax.axvline(checked, color="#57606a", lw=0.8, ls=":", label=f"r checked = {said(checked, 'exact')}")
    ax.xaxis.set_minor_formatter(NullFormatter())
    ax.set_xlabel("radius r of the excluded ball N_r")
    ax.set_ylabel("value")
    ax.grid(alpha=0.3, which="both", lw=0.4)
    ax.set_title("Theorem 2's condition LHS < RHS across radii", fontsize=10)
    ax.legend(fontsize=7.5, loc="best", framealpha=0.85)
    return figure


def training_figure(loss_history) -> Figure | None:
    """Training loss per epoch (log scale), from the model file's recorded history."""
    loss = np.asarray([v for v in (loss_history or []) if number(v) is not None], dtype=float)
    loss = loss[np.isfinite(loss) & (loss > 0)]
    if loss.size < 2:
        return None
    figure = _figure(6.2, 2.8)
    ax = figure.subplots()
    ax.semilogy(np.arange(1, loss.size + 1), loss, color=BASIN, lw=1.4)
    ax.set_xlabel("epoch")
    ax.set_ylabel("training loss")
    ax.grid(alpha=0.3, which="both", lw=0.4)
    ax.set_title("Training loss (kernel-weighted, as recorded in the model file)", fontsize=10)
    return figure


def _area_words(certificate: Certificate) -> str:
    parts = []
    for found in registry.region_checks():
        check = found.name
        term = certificate.term(check, found.region.area_term)
        if term is not None and term.value is not None:
            parts.append(f"{check} {said(term.value, term.kind, percent=True)}")
    return ", ".join(parts) + " of X" if parts else "no region checks"


def refinement_figure(before: tuple[Certificate, CoILSModel], after: tuple[Certificate, CoILSModel],
                      grid: int = 161) -> Figure:
    """Before and after coils-refine, side by side: the certified sublevel set (green) of the
    first region check of the true system that both certificates hold, its refuted (red) and
    inconclusive (orange) cells and the excluded ball, over V's level lines; the titles give the
    certified shares of X of every region check. Drawn on the first default slice of X (X's
    plane for two states)."""
    shown = next((d for d in registry.region_checks()
                  if d.requires_formula and d.name in before[0].checks and d.name in after[0].checks), None)
    check = None if shown is None else shown.name
    figure = _figure(7.4, 3.9)
    axes = figure.subplots(1, 2)
    for ax, (certificate, model), word in zip(axes, (before, after), ("trained", "refined")):
        system = model.system
        cut = default_slices(system.state_names, system.state_dim)[0]
        with torch.no_grad():
            plane = _Plane(copy.deepcopy(model).double().eval(), system, grid, cut)
        _v_lines(ax, plane)
        if shown is not None:
            _region(ax, plane, certificate.value(check, shown.region.level_term))
            _rectangles(ax, _cells(certificate, check, "failing_cells", cut)[0], FAIL, 0.75)
            _rectangles(ax, _cells(certificate, check, "unknown_cells", cut)[0], AMBER, 0.6)
        radius = certificate.value(check, "excluded_radius") if shown is not None else None
        if radius:
            _excluded_ball(ax, radius)
        _frame(ax, system, cut, f"{word}: {_area_words(certificate)}")
    handles = [Patch(facecolor=SET_FILL, alpha=0.5, edgecolor=SET_FILL, label=f"certified {{V <= c}} ({check or 'none'})"),
               Patch(color=FAIL, alpha=0.75, label="decrease refuted"), Patch(color=AMBER, alpha=0.6, label="inconclusive"),
               Patch(facecolor=EXCLUDED, alpha=0.6, label="excluded ball")]
    figure.legend(handles=handles, loc="outside lower center", ncols=4, fontsize=7.5, frameon=False)
    return figure
