"""The HTML certificate report (DESIGN sections 2, 3, 7): one self-contained file per certificate.

The certificate is the source of truth; the report is rendered from it and adds only pictures
(inline SVG, see :mod:`verify.report._figures`). The page loads nothing from anywhere: CSS and SVG
are inline, there is no script, and a Content-Security-Policy forbids every fetch, so it reads
the same offline, in a CI artefact viewer or from ``file://``.

* :func:`render_report` -- pure: certificate dict (and SVG strings) in, HTML text out;
* :func:`render_index` -- the index page of several reports (``reports/index.html``);
* :func:`write_report` -- builds the figures from the model, renders and writes the file;
  an existing file that is not a report is replaced only with ``force``.

``python -m verify.report._html CERT.json MODEL.pt -o report.html`` re-renders the report of an
existing certificate (certificates of another schema version are refused).
"""
from __future__ import annotations

import json
import math
import os
import re
import sys
import tempfile
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

from jinja2 import Environment, FileSystemLoader, StrictUndefined
from markupsafe import Markup

from coils.errors import InputError, OneLineArgumentParser
from verify.certificate._certificate import SCHEMA_VERSION, EXIT_CODES, file_sha256, json_safe, read_certificate
from verify.bounds._cells import LISTED_CELLS

TEMPLATES = Path(__file__).with_name("templates")
REPORT_MARK = '<meta name="generator" content="coils-verify report">'
INDEX_MARK = '<meta name="generator" content="coils-verify report index">'

KIND_LABELS = {"upper_bound": "upper bound", "lower_bound": "lower bound", "exact": "exact",
               "estimate": "estimate", "assumption": "assumption"}
STATUS_WORDS = {"pass": "PASS", "fail": "FAIL", "inconclusive": "INCONCLUSIVE"}
VERDICT_MEANING = {
    "pass": "every required check passed",
    "fail": "a required check failed: the mathematics does not establish it (the numbers below show by how much)",
    "inconclusive": "a required check is inconclusive (a solver failed or a budget was spent): nothing beyond "
                    "the passed checks is established",
}
CHECK_TITLES = {"model": "Model checks (Theorem 1 preconditions)", "networks": "Network Lipschitz bounds",
                "theorem2": "Theorem 2 (data-driven, as in the paper)",
                "grid": "Grid check of the true closed loop", "local_data": "Local data-driven check"}
#: terms that accompany the bound above them (sampled values, percentiles): drawn as sub-rows
COMPANION = re.compile(r".*(_sampled|_p99|_grid|_solver_value|_with_sampled_values|_over_sampled)$")

TERM_LABELS = {
    "theorem2": {
        "r": "radius of the excluded ball N_r",
        "L_f": "Lipschitz constant of the true f on X × U",
        "L_f_sampled": "largest sampled Jacobian norm of f (below any bound)",
        "L_f_star": "Lipschitz constant of f* on {‖x‖ ≥ r − δ} × U",
        "L_f_star_sampled": "largest sampled Jacobian norm of f*",
        "L_u": "Lipschitz constant of the controller u* on X (inflates δ)",
        "L_u_sampled": "largest sampled Jacobian norm of u*",
        "delta": "δ: sup over X of the distance from (x, u*(x)) to the nearest sample",
        "delta_grid": "largest distance at the grid centres",
        "e": "max over the data of ‖f(y, v) − f*(y, v)‖ (not an MSE)",
        "e_p99": "99th percentile of the data error",
        "M_r": "sup of ‖∇V‖ over X \\ N_r",
        "M_r_sampled": "largest sampled ‖∇V‖ outside N_r",
        "lhs": "left-hand side (L_f + L_f*) δ + e",
        "rhs": "right-hand side α eps_pd r² / M_r",
        "ratio": "LHS / RHS (the condition needs < 1)",
        "r_star": "smallest radius for which the condition is proven",
        "grad_V_norm_min": "min of ‖∇V‖ outside N_r (Theorem 1 needs ≥ √eps_proj)",
        "lhs_with_sampled_values": "LHS with the sampled values of L_f, L_f*, δ",
    },
    "grid": {
        "level": "certified level c of the sublevel set {V ≤ c}",
        "sampled_level": "largest c that dense sampling cannot refute",
        "level_over_sampled": "certified level / sampled level",
        "inner_level": "max of V over the excluded ball",
        "excluded_radius": "radius of the excluded ball around the origin",
        "certified_area_fraction": "share of X inside the certified set",
        "certified_area_fraction_lower": "share of X covered by cells wholly inside the certified set",
        "simulated_basin_fraction": "share of X from which simulation converges",
        "certified_over_basin": "certified area / simulated basin area",
        "certified_starts_leaving_region": "certified starts whose simulation leaves the region (must be 0)",
        "certified_starts_not_yet_converged": "certified starts not yet near the origin when the simulation ends",
    },
    "local_data": {
        "L_f": "Lipschitz constant of the true f on X × U",
        "decrease_area_fraction": "share of X where the data prove Vdot < 0",
        "r_local": "radius outside which the data prove Vdot < 0 everywhere",
        "level": "certified level c of {V ≤ c}, from the data",
        "certified_area_fraction_lower": "share of X covered by cells wholly inside the certified set",
        "excluded_radius": "radius of the excluded ball around the origin",
        "samples_used": "samples inside X × U",
        "samples_enclosed": "samples whose error was bounded in interval arithmetic (the cells' nearest)",
    },
    "model": {
        "V_at_origin": "|V(0)|",
        "f_hat_at_equilibrium": "‖f̂(0, u*(0))‖",
        "V_minus_quadratic_min": "min of V(x) − eps_pd ‖x‖²",
        "u_star_over_u_lim": "max |u*| / u_lim",
        "grad_V_norm_min": "min of ‖∇V‖ outside N_r",
        "grad_V_norm_min_sampled": "smallest sampled ‖∇V‖ outside N_r",
        "grad_V_norm_needed": "√eps_proj, the floor ‖∇V‖ must clear",
    },
}
NETWORK_SUFFIXES = {"_lipsdp": "LipSDP-Neuron bound of the Lipschitz constant",
                    "_lipsdp_solver_value": "the solver's unchecked value",
                    "_domain": "bound of the Jacobian norm on the network's input domain",
                    "_spectral_product": "product of spectral norms (naive)",
                    "_sampled": "largest sampled Jacobian norm", "_tightest": "smallest sound bound"}


# --- numbers ----------------------------------------------------------------------------------
def as_float(value: Any) -> float | None:
    """A certificate value as a float: numbers, and the strings "inf", "-inf", "nan"; else None."""
    if isinstance(value, bool) or value is None:
        return None
    if isinstance(value, (int, float)):
        return float(value)
    if isinstance(value, str) and value in ("inf", "-inf", "nan"):
        return float(value)
    return None


def show(value: Any, digits: int = 4) -> str:
    """A value for the eye: 4 significant digits, "n/a" for null, ∞ for "inf"."""
    if value is None:
        return "n/a"
    if isinstance(value, bool):
        return "yes" if value else "no"
    number = as_float(value)
    if number is None:
        if isinstance(value, (list, tuple)):
            return "[" + ", ".join(show(v, digits) for v in value) + "]"
        return str(value)
    if math.isnan(number):
        return "NaN"
    if math.isinf(number):
        return "∞" if number > 0 else "−∞"
    if isinstance(value, int) or (number.is_integer() and abs(number) < 1e6):
        return str(int(number))
    return f"{number:.{digits}g}"


def full(value: Any) -> str:
    """The exact value (shown as a tooltip): repr of a float, else as :func:`show`."""
    return repr(float(value)) if isinstance(value, float) else show(value, 17)


def percent(value: Any) -> str:
    number = as_float(value)
    if number is None or not math.isfinite(number):
        return show(value)
    return f"{100 * number:.1f}%"


# --- view of a certificate ----------------------------------------------------------------------
def check_schema(certificate: Any) -> None:
    """Refuse anything but a certificate of this toolkit's schema version (ValueError, one line)."""
    found = certificate.get("schema_version") if isinstance(certificate, Mapping) else None
    if found != SCHEMA_VERSION:
        raise ValueError(f"certificate schema version {found} is not supported: this toolkit renders version "
                         f"{SCHEMA_VERSION}; re-run coils-verify to make a new certificate")


def _term_label(check: str, name: str) -> str:
    label = TERM_LABELS.get(check, {}).get(name)
    if label is None and check == "networks":
        for suffix, text in sorted(NETWORK_SUFFIXES.items(), key=lambda kv: -len(kv[0])):
            if name.endswith(suffix):
                return f"{name[: -len(suffix)]}: {text}"
    return label or ""


def _terms(check: str, terms: Mapping[str, Any]) -> list[dict]:
    rows = []
    for name, term in terms.items():
        term = term if isinstance(term, Mapping) else {"value": term, "kind": "", "method": ""}
        kind = str(term.get("kind", ""))
        rows.append({"name": name, "label": _term_label(check, name), "value": show(term.get("value")),
                     "exact": full(term.get("value")), "kind": kind, "kind_label": KIND_LABELS.get(kind, kind),
                     "method": str(term.get("method", "")), "companion": bool(COMPANION.match(name))})
    return rows


def _value(certificate: Mapping, check: str, name: str) -> float | None:
    term = certificate.get("checks", {}).get(check, {}).get("terms", {}).get(name)
    return as_float(term.get("value")) if isinstance(term, Mapping) else None


def _sentence(text: str) -> str:
    return text[:1].upper() + text[1:]


def _theorem2_claims(certificate: Mapping, check: Mapping) -> tuple[list[str], list[str]]:
    if check["status"] == "pass":
        return [_sentence(check["summary"])], []
    value = lambda name: _value(certificate, "theorem2", name)
    lhs, rhs, ratio, r, e = value("lhs"), value("rhs"), value("ratio"), value("r"), value("e")
    lines = []
    if ratio is not None and lhs is not None and rhs is not None and math.isfinite(ratio) and ratio >= 1:
        lines.append(f"Theorem 2's condition (L_f + L_f*) δ + e < α eps_pd r² / M_r is not established at "
                     f"r = {show(r)}: with the computed bounds it fails by a factor of {show(ratio)} "
                     f"(LHS = {show(lhs)}, RHS = {show(rhs)}). Nothing is proven here about true trajectories "
                     "reaching N_r.")
    else:
        lines.append(_sentence(check["summary"]))
    if value("r_star") is None:
        lines.append("No radius checked up to the half-width of X satisfies the condition together with "
                     "Theorem 1's eps_proj floor precondition (r_star: none).")
    m_r, m_r_sampled = value("M_r"), value("M_r_sampled")
    best_rhs = rhs * m_r / m_r_sampled if rhs and m_r and m_r_sampled and m_r_sampled > 0 else rhs
    if e is not None and rhs and rhs > 0 and best_rhs and e > best_rhs:
        lines.append(f"The data error e = {show(e)} (exact) alone is {show(e / rhs)} times the right-hand side, "
                     f"and still {show(e / best_rhs)} times it with M_r at its sampled value: no tighter bound of "
                     "L_f, L_f*, δ or M_r can close the gap at this r; only a more accurate model can.")
    optimistic = value("lhs_with_sampled_values")
    if optimistic is not None and rhs and rhs > 0 and optimistic > rhs:
        lines.append(f"Even with the sampled (optimistic) values of L_f, L_f* and δ the left-hand side would be "
                     f"{show(optimistic)}, {show(optimistic / rhs)} times the right-hand side.")
    return [], lines


def _claims(certificate: Mapping) -> tuple[list[str], list[str], list[str]]:
    """(proven, not proven, assumed) statements in plain words, one per check."""
    proven, not_proven, assumed = [], [], []
    for name, check in certificate.get("checks", {}).items():
        status, summary = check.get("status"), str(check.get("summary", ""))
        details = check.get("details", {}) or {}
        if name == "model":
            if status == "pass":
                proven.append("Theorem 1's preconditions hold for this model (V(0) = 0, V ≥ eps_pd ‖x‖², "
                              "f̂(0, u*(0)) = 0, |u*| ≤ u_lim, ‖∇V‖² ≥ eps_proj outside N_r): the learned closed "
                              "loop f*(x, u*(x)) is exponentially stable by construction. This is a statement "
                              "about the learned model, not about the true system.")
            else:
                failed = [k for k, s in (details.get("checks") or {}).items() if s != "pass"]
                not_proven.append("Theorem 1's preconditions are not all established"
                                  + (f": {', '.join(failed)}." if failed else f": {summary}"))
        elif name == "theorem2":
            yes, no = _theorem2_claims(certificate, {"status": status, "summary": summary})
            proven += yes
            not_proven += no
        elif name in ("grid", "local_data"):
            if status == "pass":
                basis = ("grid check, using the true system's formula shown below" if name == "grid"
                         else "local-data check, using only the data and the bound on L_f")
                proven.append(_sentence(f"{(details.get('claim') or summary).rstrip('.')} ({basis})."))
            else:
                cells = details.get("cells") or {}
                parts = [f"refuted on {cells['fail']} cells" if "fail" in cells else "",
                         f"left unproven on {cells['unknown']} cells" if "unknown" in cells else ""]
                parts = [p for p in parts if p]
                extra = (f" Decrease of V was {' and '.join(parts)} (see the figure)." if parts else "")
                not_proven.append(f"{CHECK_TITLES.get(name, name)}: {summary}.{extra}".replace("..", "."))
        elif name == "networks" and status == "pass":
            proven.append("The Lipschitz constants of the networks are bounded soundly (LipSDP-Neuron re-certified "
                          "from the solver's multipliers, and bounds on the input domain); see the table.")
        elif status == "pass":
            proven.append(f"{CHECK_TITLES.get(name, name)}: {summary}.".replace("..", "."))
        else:
            not_proven.append(f"{CHECK_TITLES.get(name, name)} ({status}): {summary}.".replace("..", "."))
        for term_name, term in (check.get("terms") or {}).items():
            if isinstance(term, Mapping) and term.get("kind") == "assumption":
                assumed.append(f"{term_name} = {show(term.get('value'))} is stated by the user, not proven "
                               f"({term.get('method', '')}); every conclusion that uses it depends on it.")
    return proven, not_proven, list(dict.fromkeys(assumed))


def _flat(mapping: Any, prefix: str = "") -> list[tuple[str, str]]:
    """A nested mapping as (dotted key, shown value) rows."""
    if not isinstance(mapping, Mapping):
        return [] if mapping is None else [(prefix or "value", show(mapping, 6))]
    rows = []
    for key, value in mapping.items():
        name = f"{prefix}.{key}" if prefix else str(key)
        if isinstance(value, Mapping) and value:
            rows += _flat(value, name)
        else:
            rows.append((name, show(value, 6)))
    return rows


def _figures(figures: Mapping[str, str]) -> dict[str, Markup]:
    """Validate the inline SVG figures: an ``<svg>`` element without script, event handler,
    foreign object or reference to anything but an element of the page itself."""
    checked = {}
    for name, text in (figures or {}).items():
        text = str(text).strip()
        lowered = text.lower()
        unsafe = (not lowered.startswith("<svg") or "<script" in lowered or "<foreignobject" in lowered
                  or "javascript:" in lowered or "@import" in lowered
                  or re.search(r"<[^>]*\son[a-z]+\s*=", lowered)
                  or re.search(r"\b(?:href|src)\s*=\s*(?![\"']?#)", lowered)
                  or re.search(r"url\(\s*(?![\"']?#)", lowered))
        if unsafe:
            raise ValueError(f"figure {name!r} is not a plain inline SVG (script, event handler or URL found)")
        checked[name] = Markup(text)
    return checked


def report_context(certificate: Mapping[str, Any], figures: Mapping[str, str] | None = None) -> dict[str, Any]:
    """Everything the report template shows, derived from the certificate alone (plus figures)."""
    check_schema(certificate)
    verdict = str(certificate.get("verdict"))
    required = list(certificate.get("required", []))
    timings = certificate.get("timings", {}) or {}
    checks = []
    for name, check in (certificate.get("checks") or {}).items():
        details = check.get("details", {}) or {}
        checks.append({
            "name": name, "title": CHECK_TITLES.get(name, name), "status": check.get("status", "inconclusive"),
            "required": name in required, "summary": str(check.get("summary", "")),
            "seconds": show(timings.get(f"check.{name}")), "terms": _terms(name, check.get("terms") or {}),
            "preconditions": list((details.get("checks") or {}).items()) if name == "model" else [],
            "cells": list((details.get("cells") or {}).items()),
            "details": json.dumps(json_safe(details), indent=1, allow_nan=False),
        })
    proven, not_proven, assumed = _claims(certificate)
    system = certificate.get("system", {}) or {}
    names = list(system.get("state_names") or []) or [f"x{i + 1}" for i in range(len(system.get("x_lb", [])))]
    domain = [{"name": n, "lo": show(lo, 6), "hi": show(hi, 6)}
              for n, lo, hi in zip(names, system.get("x_lb", []), system.get("x_ub", []))]
    model = certificate.get("model", {}) or {}
    config = model.get("config") or {}
    t2 = {name: show(_value(certificate, "theorem2", name))
          for name in ("L_f", "L_f_star", "delta", "e", "M_r", "lhs", "rhs", "ratio", "r_star", "r")}
    radii = [{"r": show(row.get("r")), "lhs": show(row.get("lhs")), "rhs": show(row.get("rhs")),
              "ratio": show(as_float(row.get("lhs")) / as_float(row.get("rhs")))
              if as_float(row.get("lhs")) is not None and as_float(row.get("rhs")) else "n/a",
              "holds": bool(row.get("holds")), "M_r": show(row.get("M_r")), "L_f_star": show(row.get("L_f_star"))}
             for row in (certificate.get("checks", {}).get("theorem2", {}).get("details", {}) or {}).get("radii", [])]
    return {
        "verdict": verdict, "verdict_word": STATUS_WORDS.get(verdict, verdict.upper()),
        "verdict_meaning": VERDICT_MEANING.get(verdict, ""), "exit_code": EXIT_CODES.get(verdict, "?"),
        "required": required, "schema_version": certificate.get("schema_version"),
        "proven": proven, "not_proven": not_proven, "assumed": assumed,
        "checks": checks, "check_status": {c["name"]: c["status"] for c in checks},
        "system": {"name": str(system.get("name", "?")), "formula": str(system.get("formula", "")),
                   "parameters": _flat(system.get("parameters") or {}), "domain": domain,
                   "u_lim": show(system.get("u_lim"), 6), "spec": _flat(system.get("spec") or {}),
                   "sound_bounds": system.get("sound_bounds_of_f"),
                   "stated_lipschitz_bound": show(system.get("stated_lipschitz_bound"))},
        "model": {"path": str(model.get("path", "")), "sha256": str(model.get("sha256", "")),
                  "config": _flat(config), "train_config": _flat(model.get("train_config") or {}),
                  "trained_with": _flat(model.get("trained_with") or {})},
        "alpha": show(config.get("alpha")), "eps_pd": show(config.get("eps_pd")),
        "eps_proj": show(config.get("eps_proj")),
        "metrics": _flat(model.get("training_metrics") or {}),
        "dataset": _flat(certificate.get("dataset") or {}),
        "t2": t2, "radii": radii,
        "settings": _flat(certificate.get("settings") or {}), "timings": _flat(timings),
        "versions": _flat(certificate.get("versions") or {}),
        "figures": _figures(figures or {}),
        "certificate_json": json.dumps(json_safe(certificate), indent=2, allow_nan=False),
        "REPORT_MARK": Markup(REPORT_MARK), "listed_cells": LISTED_CELLS,
    }


def _environment() -> Environment:
    env = Environment(loader=FileSystemLoader(str(TEMPLATES)), autoescape=True, undefined=StrictUndefined,
                      trim_blocks=True, lstrip_blocks=True, keep_trailing_newline=True)
    env.filters.update(show=show, percent=percent)
    return env


def render_report(certificate: Mapping[str, Any], figures: Mapping[str, str] | None = None) -> str:
    """The report of ``certificate`` as one self-contained HTML page (pure: no files, no model).

    ``figures`` maps ``phase_portrait``, ``local_data``, ``lyapunov``, ``theorem2`` and ``training`` to inline
    SVG (see :func:`verify.report._figures.build_figures`); missing ones are noted on the page.

    Raises
    ------
    ValueError
        A certificate of another schema version, or a figure that is not a plain inline SVG.
    """
    return _environment().get_template("report.html.j2").render(**report_context(certificate, figures))


# --- index ------------------------------------------------------------------------------------
def index_row(name: str, certificate: Mapping[str, Any], report: str, certificate_file: str | None = None) -> dict:
    check_schema(certificate)
    value = lambda check, term: _value(certificate, check, term)
    kind = lambda check, term: KIND_LABELS.get(
        (certificate.get("checks", {}).get(check, {}).get("terms", {}).get(term) or {}).get("kind", ""), "")
    cell = lambda check, term, fmt=show: {"value": fmt(value(check, term)) if value(check, term) is not None else "n/a",
                                          "kind": kind(check, term) if check in certificate.get("checks", {}) else ""}
    statuses = {n: c.get("status") for n, c in certificate.get("checks", {}).items()}
    closed_loop = (certificate.get("model", {}).get("training_metrics") or {}).get("closed_loop") or {}
    return {"name": name, "verdict": certificate.get("verdict"),
            "verdict_word": STATUS_WORDS.get(certificate.get("verdict"), "?"),
            "statuses": list(statuses.items()), "report": report, "certificate_file": certificate_file,
            "formula": certificate.get("system", {}).get("formula", ""),
            "L_f": cell("theorem2", "L_f"), "e": cell("theorem2", "e"), "delta": cell("theorem2", "delta"),
            "ratio": cell("theorem2", "ratio"), "r_star": cell("theorem2", "r_star"),
            "level": cell("grid", "level"), "area": cell("grid", "certified_area_fraction", percent),
            "area_lower": cell("grid", "certified_area_fraction_lower", percent),
            "basin": cell("grid", "simulated_basin_fraction", percent),
            "over_basin": cell("grid", "certified_over_basin", percent),
            "excluded": cell("grid", "excluded_radius"),
            "local_area": cell("local_data", "decrease_area_fraction", percent),
            "residual_max": {"value": show(closed_loop.get("residual", {}).get("max")) if closed_loop else "n/a",
                             "kind": KIND_LABELS["estimate"] if closed_loop else ""},
            "samples": show(certificate.get("dataset", {}).get("n")),
            "sha256": str(certificate.get("model", {}).get("sha256", ""))[:12]}


def render_index(entries: Iterable[Mapping[str, Any]], title: str = "CoILS certificate reports") -> str:
    """``reports/index.html``: one row per system (verdict, key numbers, links).

    Each entry has ``name``, ``certificate`` (dict), ``report`` (relative link) and optionally
    ``certificate_file`` (relative link to the JSON); an entry refined by coils-refine also has
    ``before`` (the same keys for the trained model), ``refinement`` (samples, rounds, seconds)
    and ``figure`` (inline SVG of :func:`verify.report._figures.refinement_figure`).
    """
    entries = list(entries)
    rows = [index_row(e["name"], e["certificate"], e["report"], e.get("certificate_file")) for e in entries]
    refinements = [{"name": e["name"], "after": row,
                    "before": index_row(e["name"], e["before"]["certificate"], e["before"]["report"],
                                        e["before"].get("certificate_file")),
                    "refinement": _flat(e.get("refinement") or {}),
                    "figure": _figures({"refinement": e["figure"]})["refinement"] if e.get("figure") else None}
                   for e, row in zip(entries, rows) if e.get("before")]
    return _environment().get_template("index.html.j2").render(rows=rows, refinements=refinements, title=title,
                                                               INDEX_MARK=Markup(INDEX_MARK))


# --- files ------------------------------------------------------------------------------------
def _has_mark(path: Path, mark: str) -> bool:
    try:
        with open(path, "rb") as handle:
            return mark.encode() in handle.read(4096)
    except OSError:
        return False


def check_output_path(path: str | Path, force: bool = False, mark: str = REPORT_MARK,
                      reserved: Sequence[str | Path] = ()) -> Path:
    """``path`` if a report may be written there, else InputError (one line).

    An existing file is replaced only if it is a report of this toolkit (or with ``force``).
    """
    path = Path(path)
    what = "index" if mark == INDEX_MARK else "report"
    if path.is_dir():
        raise InputError(f"{what} path {path} is a directory")
    if not path.parent.is_dir():
        raise InputError(f"directory of the {what} path {path} does not exist")
    if any(path.resolve() == Path(other).resolve() for other in reserved):
        raise InputError(f"{what} path {path} is also the certificate path")
    if path.exists() and not force and not _has_mark(path, mark):
        raise InputError(f"{path} exists and is not a CoILS {what}; pass --force to overwrite it")
    return path


def write_text_atomic(path: str | Path, text: str) -> None:
    """Write ``text`` to a temporary file beside ``path``, then rename it (readable as usual)."""
    path = Path(path)
    descriptor, temporary = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(descriptor, "w", encoding="utf-8") as handle:
            handle.write(text)
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(temporary, 0o666 & ~umask)
        os.replace(temporary, path)
    finally:
        if os.path.exists(temporary):
            os.unlink(temporary)


def write_report(path: str | Path, certificate: Mapping[str, Any], model, system=None, force: bool = False,
                 **figure_options) -> Path:
    """Build the figures from ``model`` (and ``system``, default the model's), render, write.

    ``figure_options`` go to :func:`verify.report._figures.build_figures` (grid sizes, simulation
    lengths). Raises InputError for a path that exists and is not a report (unless ``force``),
    ValueError for a certificate of another schema version.
    """
    from verify.report._figures import build_figures

    path = check_output_path(path, force)
    check_schema(certificate)
    figures = build_figures(certificate, model, system, **figure_options)
    write_text_atomic(path, render_report(certificate, figures))
    return path


def report_from_model_file(path: str | Path, certificate: Mapping[str, Any], model_path: str | Path,
                           system: str | None = None, force: bool = False, **figure_options) -> Path:
    """:func:`write_report` for the model file the certificate was computed from (checked by SHA-256)."""
    from coils.checkpoint import load_checkpoint

    recorded = certificate.get("model", {}).get("sha256")
    if recorded and file_sha256(model_path) != recorded:
        raise InputError(f"{model_path} is not the model file of this certificate (SHA-256 differs)")
    checkpoint = load_checkpoint(model_path, system)
    figure_options.setdefault("loss_history", checkpoint.metrics.get("loss_history"))
    return write_report(path, certificate, checkpoint.model, checkpoint.model.system, force, **figure_options)


# --- command line -----------------------------------------------------------------------------
def main(argv: list[str] | None = None) -> int:
    """``python -m verify.report._html CERT.json MODEL.pt -o report.html``: re-render a report."""
    parser = OneLineArgumentParser(prog="python -m verify.report._html",
                                   description="Render the HTML report of an existing certificate.")
    parser.add_argument("certificate", help="certificate.json written by coils-verify")
    parser.add_argument("model", help="the model file the certificate is about (for the figures)")
    parser.add_argument("-o", "--output", required=True, help="report path (.html)")
    parser.add_argument("--system", help="system spec, if it differs from the one recorded in the model file")
    parser.add_argument("--force", action="store_true", help="overwrite an existing file that is not a report")
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:
        return 2 if exc.code else 0
    try:
        check_output_path(args.output, args.force, reserved=[args.certificate])
        certificate = read_certificate(args.certificate)
        report_from_model_file(args.output, certificate, args.model, args.system, args.force)
    except (InputError, ValueError) as exc:
        print(f"{parser.prog}: error: {exc}", file=sys.stderr)
        return 2
    print(f"report: {args.output}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
