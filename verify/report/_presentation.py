"""How the report shows each check, keyed by check name: its figure, its partial template and the
view it is rendered with, the columns it fills in ``reports/index.html``, and the line style of its
certified level in the figure of V.

The check definitions (:mod:`verify.checks`) hold what a check computes and proves; this table
holds how it is drawn and laid out, so that checks import nothing of the report and the report
reads the checks' definitions (one direction). A check without an entry has no figure, template
or index columns; an entry's index columns must name terms its check reports
(:func:`presentation`). :func:`build_figures` draws every figure that applies.
"""
from __future__ import annotations

import copy
from dataclasses import dataclass
from typing import Any, Callable, Mapping

import torch

from coils.model import CoILSModel
from coils.systems import System
from verify import checks as registry
from verify.bounds._cells import LISTED_CELLS
from verify.certificate import Certificate, Verdict, number, said, show
from verify.checks._grid import BASIN_GRID, BASIN_RADIUS_FRACTION, BASIN_SECONDS
from verify.report._figures import (FigureInputs, condition_figure, lyapunov_figure, region_portrait, stability_figure,
                                    svg_text, training_figure)
from verify.report._slices import default_slices


@dataclass(frozen=True)
class Figure:
    """A figure in the report.

    ``draw(inputs)`` returns a matplotlib figure or None (see :class:`verify.report.FigureInputs`).
    ``planar`` figures are drawn from the model in a plane of X: X itself for two states, with
    ``caption``; from three states on each default 2-D slice through the origin
    (:mod:`verify.report._slices`), one figure per slice, with ``slice_caption`` (what the figure
    shows on a slice; default ``caption``) led by which slice it is and followed by what a slice
    leaves out (:meth:`verify.report._slices.Slice.caption`).
    """

    name: str
    caption: str
    missing: str
    draw: Callable[[Any], Any]
    planar: bool = True
    slice_caption: str | None = None


@dataclass(frozen=True)
class IndexColumn:
    """A column of ``reports/index.html`` filled from one term of a check.

    ``table`` is ``systems`` (one row per system), ``refinement`` (before and after
    ``coils-refine``) or ``both``.
    """

    key: str
    header: str
    term: str
    note: str = ""
    percent: bool = False
    table: str = "systems"


@dataclass(frozen=True)
class Presentation:
    """How the report shows one check.

    Attributes
    ----------
    figure : Figure or None
    template : str or None
        A partial template (under ``verify/report/templates/``) shown in its section, with the
        mapping ``view(certificate)`` as ``view``.
    index_columns : tuple of IndexColumn
    level_style : str
        For a region check, the line style of its certified level in the figure of V.
    """

    figure: Figure | None = None
    template: str | None = None
    view: Callable[[Certificate], Mapping[str, Any]] | None = None
    index_columns: tuple[IndexColumn, ...] = ()
    level_style: str = "solid"


# --- model --------------------------------------------------------------------------------------
def _model_view(certificate: Certificate) -> dict:
    check = certificate.checks["model"]
    return {"preconditions": list((check.details.get("checks") or {}).items())}


# --- theorem2 -----------------------------------------------------------------------------------
def _theorem2_view(certificate: Certificate) -> dict:
    """The condition with the certificate's numbers, and the table of every radius tried."""
    config = certificate.model.get("config") or {}
    check = certificate.checks["theorem2"]
    values = {name: said(check.terms[name].value, check.terms[name].kind) if name in check.terms else "n/a"
              for name in ("L_f", "L_f_star", "delta", "e", "M_r", "lhs", "rhs", "ratio", "r_star", "r")}
    radii = []
    for row in check.details.get("radii") or []:
        lhs, rhs = number(row.get("lhs")), number(row.get("rhs"))
        radii.append({"r": said(row.get("r"), "exact"), "lhs": said(lhs, "upper_bound"),
                      "rhs": said(rhs, "lower_bound"),
                      "ratio": said(lhs / rhs, "upper_bound") if lhs is not None and rhs else "n/a",
                      "holds": bool(row.get("holds")), "M_r": said(row.get("M_r"), "upper_bound"),
                      "L_f_star": said(row.get("L_f_star"), "upper_bound")})
    return {"t2": values, "radii": radii, "holds": check.status == Verdict.PASS,
            "alpha": show(config.get("alpha")), "eps_pd": show(config.get("eps_pd"))}


# --- the region checks (grid, local_data) -------------------------------------------------------
#: What the figure of a region check shows on a 2-D slice of an X of three or more states.
PORTRAIT_SLICE_NOTE = ("The cells are boxes of X: drawn are those whose box contains the slice, as the rectangle of "
                       "their extent in its two coordinates. The simulated basin is that of initial states on the slice; "
                       "the true trajectories start on the slice and leave it: drawn is their projection onto it.")


def portrait(check: str, title: str) -> Callable[[FigureInputs], Any]:
    """The figure of a region check: its certified set, cells and the simulated basin in a
    plane of X (:func:`verify.report._figures.region_portrait`)."""
    return lambda inputs: region_portrait(inputs, check, title)


#: Simulated seconds of the figures' true trajectories, by default.
TRAJECTORY_SECONDS = 20.0


def simulated_seconds(basin_t_final: float = BASIN_SECONDS, trajectory_t_final: float = TRAJECTORY_SECONDS,
                      **_other_figure_options) -> dict[str, str]:
    """The words of the simulated times the figures were drawn with (:func:`build_figures`'s
    options), for the ``$basin_seconds`` and ``$trajectory_seconds`` of the captions."""
    return {"basin_seconds": f"{basin_t_final:g}", "trajectory_seconds": f"{trajectory_t_final:g}"}


#: The simulated basin as the figures draw it: the certificate's ``simulated_basin_fraction``'s starts
#: (``$basin_seconds``: :func:`simulated_seconds`).
_BASIN = (f"the simulated basin (the starts whose simulated true trajectory is at most {BASIN_RADIUS_FRACTION:g} x "
          "half-width of X from the origin after $basin_seconds s: an estimate)")

#: What the grid check's figure shows, in its caption.
_GRID_LEGEND = ("green, the certified sublevel set (component of the origin); red, cells where the decrease of V is "
                "refuted; orange, cells where it is unproven; grey, the excluded ball; dashed blue, the boundary of "
                f"{_BASIN}, dotted inside; black, true trajectories (simulated, $trajectory_seconds s; dot at the start, "
                f"square at the end). The certificate lists at most {LISTED_CELLS} cells of each kind, lowest V first.")

#: The local-data check's figure's caption.
_LOCAL_DATA_CAPTION = (
    "Region certified from the data and bounds of f's rate of change alone: green, the certified sublevel set; "
    f"orange, cells the data leave open (the certificate lists at most {LISTED_CELLS}, lowest V first: those that "
    "cap the level); purple crosses, where new samples (x, u*(x)) would help most; solid blue, the set the grid "
    "check certifies from f's formula, where it ran; dashed blue, the boundary of " + _BASIN + ".")

# --- stability ----------------------------------------------------------------------------------
#: What the stability check's figure shows, in its caption.
_STABILITY_LEGEND = (
    "green, the ellipsoid E on which the quadratic Lyapunov function is proven to decrease (invariant, inside "
    "the region of attraction of x_e); red cross, the true equilibrium x_e proven unique in its box; grey, the grid "
    "check's excluded ball, which E contains where the link to the grid check is proven; black, true trajectories from the ball's circle (simulated, an "
    "estimate).")

#: The presentation of every bundled check, by name.
PRESENTATIONS: dict[str, Presentation] = {
    "model": Presentation(template="checks/model.html.j2", view=_model_view),
    "theorem2": Presentation(
        figure=Figure("theorem2", "Left- and right-hand side of the condition at every radius tried (log scales). "
                      "The condition holds where the red line is below the green one.",
                      "No radius data in the certificate.",
                      lambda inputs: condition_figure(inputs.certificate, "theorem2"), planar=False),
        template="checks/theorem2.html.j2", view=_theorem2_view,
        index_columns=(IndexColumn("L_f", "L_f", "L_f", "L_f: Lipschitz constant of the true f on X × U."),
                       IndexColumn("e", "e", "e", "e: largest model error over the data."),
                       IndexColumn("delta", "δ", "delta", "δ: data density."),
                       IndexColumn("ratio", "LHS / RHS", "ratio", "LHS / RHS: Theorem 2's condition needs < 1."))),
    "grid": Presentation(
        figure=Figure("phase_portrait", f"Phase plane of the true closed loop f(x, u*(x)): {_GRID_LEGEND}",
                      "Phase portrait not drawn (it needs the model file and at least two states).",
                      portrait("grid", "True closed loop: certified region (grid check)"),
                      slice_caption=f"The true closed loop f(x, u*(x)) on the slice: {_GRID_LEGEND} {PORTRAIT_SLICE_NOTE}"),
        index_columns=(
            IndexColumn("level", "grid level c", "level", "Grid level c: the certified sublevel set {V ≤ c} of the true "
                        "closed loop;"),
            IndexColumn("area", "certified area", "certified_area_fraction", "certified area: its share of X.",
                        percent=True, table="both"),
            IndexColumn("over_basin", "certified / simulated basin", "certified_over_basin", percent=True,
                        table="refinement"),
            IndexColumn("excluded", "excluded radius", "excluded_radius", table="refinement")),
        level_style="solid"),
    "stability": Presentation(
        figure=Figure("stability", f"Close-up of the origin: {_STABILITY_LEGEND}",
                      "Stability figure not drawn (it needs the model file, at least two states, and a certified "
                      "ellipsoid).",
                      lambda inputs: stability_figure(inputs, "stability"),
                      slice_caption=f"Close-up of the origin on the slice: {_STABILITY_LEGEND} On the slice, E is drawn "
                      "as its section by the slice and the excluded ball as its disc; x_e and the trajectories, which "
                      "start on the ball's circle in the slice and leave it, are drawn projected onto the slice."),
        index_columns=(
            IndexColumn("equilibrium", "‖x_e‖", "equilibrium_norm", "‖x_e‖: distance of the true closed loop's proven "
                        "equilibrium from the origin;"),
            IndexColumn("ellipsoid_ball", "ball inside E", "ellipsoid_ball_radius", "ball inside E: radius of a ball "
                        "around the origin inside the certified ellipsoid E (where it is smaller than the excluded ball, "
                        "the link to the grid check needs the shell's decrease)."))),
    "local_data": Presentation(
        figure=Figure("local_data", _LOCAL_DATA_CAPTION,
                      "Local-data figure not drawn (it needs the model file and at least two states).",
                      portrait("local_data", "True closed loop: region certified from data (local-data check)"),
                      slice_caption=f"{_LOCAL_DATA_CAPTION} {PORTRAIT_SLICE_NOTE} The purple crosses are the centres of "
                                    "the cells drawn, projected onto the slice."),
        index_columns=(IndexColumn("local_area", "local_data certified (from data, lower bound)",
                                   "certified_area_fraction_lower", percent=True, table="both"),
                       IndexColumn("local_radius", "local_data excluded radius", "excluded_radius")),
        level_style="dashed"),
}


def presentation(name: str) -> Presentation:
    """How the report shows the registered check ``name`` (an empty :class:`Presentation` for a
    check not registered or without an entry).

    Raises
    ------
    ValueError
        An index column that names a term the check does not report.
    """
    found = registry.definition(name)
    if found is None:
        return Presentation()
    shown = PRESENTATIONS.get(name, Presentation())
    unknown = [column.term for column in shown.index_columns if column.term not in found.terms]
    if unknown:
        raise ValueError(f"the index columns of check {name!r} name terms it does not report: {', '.join(unknown)}")
    return shown


def build_figures(certificate: Certificate, model: CoILSModel, system: System | None = None, *,
                  grid: int = 201, basin_grid: int = BASIN_GRID, basin_t_final: float = BASIN_SECONDS,
                  trajectories: int = 5, trajectory_t_final: float = TRAJECTORY_SECONDS,
                  loss_history=None) -> dict[str, str]:
    """Every figure of the report that applies, as inline SVG strings keyed by name.

    The figure of each check in the certificate that has one (:class:`Figure`), ``lyapunov`` and
    ``training`` (if ``loss_history`` is given: the model file's per-epoch losses). Planar
    figures (``lyapunov`` and the checks' ``planar`` ones) are drawn on every default slice of X
    (:func:`verify.report._slices.default_slices`), keyed by
    :meth:`~verify.report._slices.Slice.key`: for two states X's plane under the figure's own
    name, from three states on one figure per slice. Simulations need a system with dynamics.
    The simulated basin is simulated as in :func:`verify.checks._grid.simulated_basin`
    (``basin_t_final`` as there) from a ``basin_grid`` x ``basin_grid`` grid of the slice.
    """
    system = model.system if system is None else system
    figures: dict[str, str] = {}
    losses = training_figure(loss_history)
    if losses is not None:
        figures["training"] = svg_text(losses, "training")
    styles = {found.name: presentation(found.name).level_style for found in registry.region_checks()}
    previous = torch.get_num_threads()
    torch.set_num_threads(1)  # tiny batches, thousands of calls: one thread is much faster
    try:
        with torch.no_grad():
            model64 = copy.deepcopy(model).double().eval()
            options = (grid, basin_grid, basin_t_final, trajectories, trajectory_t_final)
            per_slice = [FigureInputs(certificate, model64, system, *options, cut=cut)
                         for cut in default_slices(system.state_names, system.state_dim)]
            for inputs in per_slice:
                key = inputs.slice.key("lyapunov")
                figures[key] = svg_text(lyapunov_figure(certificate, system, inputs.slice, inputs.plane, styles), key)
            for name in certificate.checks:
                figure = presentation(name).figure
                if figure is None:
                    continue
                targets = ([(inputs.slice.key(figure.name), inputs) for inputs in per_slice] if figure.planar
                           else [(figure.name, FigureInputs(certificate, model64, system, *options))])
                for key, inputs in targets:
                    drawn = figure.draw(inputs)
                    if drawn is not None:
                        figures[key] = svg_text(drawn, key)
    finally:
        torch.set_num_threads(previous)
    return figures
