"""The HTML certificate report (docs/design.md sections 2, 3, 7): one self-contained file per certificate.

The certificate is the source of truth; the report is rendered from it and adds only pictures
(inline SVG, see :mod:`verify.report._figures`). The page loads nothing from anywhere: CSS and
SVG are inline, there is no script, and a Content-Security-Policy forbids every fetch, so it
reads the same offline, in a CI artefact viewer or from ``file://``. Titles, term labels and
claims come from the check registry (:mod:`verify.checks`), each check's figure, section
template and index columns from :mod:`verify.report._presentation`; this module knows no check by
name but ``local_data``, whose results for one model by what is known of f (a formula, or stated
bounds alone) the index and a report show side by side (:func:`local_data_row`).

* :func:`render_html` -- pure: certificate (and SVG strings) in, HTML text out;
* :func:`render_report` -- the same with the figures drawn from the model;
* :func:`render_index` -- the index page of several reports (``reports/index.html``);
* :func:`write_report` / :func:`report_from_model_file` -- draw, render and write atomically;
  an existing file that is not a report is replaced only with ``force``.
"""
from __future__ import annotations

import hashlib
import json
import re
import string
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

from jinja2 import Environment, FileSystemLoader, StrictUndefined
from markupsafe import Markup

from coils.errors import InputError
from coils.files import file_sha256, guard_output, has_mark, write_text_atomic
from verify import checks as registry
from verify._execution import weights_sha256
from verify.certificate import Certificate, Check, full, said, sentence, show
from verify.report._presentation import Figure, IndexColumn, build_figures, presentation, simulated_seconds
from verify.report._slices import Slice, default_slices, state_labels

TEMPLATES = Path(__file__).with_name("templates")
REPORT_MARK = '<meta name="generator" content="coils-verify report">'
INDEX_MARK = '<meta name="generator" content="coils-verify report index">'

KIND_LABELS = {"upper_bound": "upper bound", "lower_bound": "lower bound", "exact": "exact",
               "estimate": "estimate", "assumption": "assumption"}
STATUS_WORDS = {"pass": "PASS", "pass_under_assumptions": "PASS UNDER ASSUMPTIONS", "fail": "FAIL",
                "inconclusive": "INCONCLUSIVE"}
VERDICT_MEANING = {
    "pass": "every required check passed",
    "pass_under_assumptions": "every required check passed, some only under stated assumptions (listed below as "
                              "assumed): proven if those hold, and not otherwise",
    "fail": "a required check failed: the mathematics does not establish it (the numbers below show by how much)",
    "inconclusive": "a required check is inconclusive (a solver failed or a budget was spent): nothing beyond "
                    "the passed checks is established",
}
#: terms that accompany the bound above them (sampled values, percentiles): drawn as sub-rows
COMPANION = re.compile(r".*(_sampled|_p99|_grid|_solver_value|_with_sampled_values|_over_sampled)$")
#: The words of the figure of V (section "Learned Lyapunov function V"; drawn by
#: :func:`verify.report._figures.lyapunov_figure`, not by a check).
LYAPUNOV_FIGURE = Figure("lyapunov", "Filled contours of V over X; green, the certified level set(s).",
                                  "Contours of V not drawn (they need the model file and at least two states).",
                                  draw=None, slice_caption="Filled contours of V on the slice; green, the certified "
                                  "level set(s) where they meet it.")


# --- view of a certificate ----------------------------------------------------------------------
def _title(name: str) -> str:
    found = registry.definition(name)
    return name if found is None else found.title


def _terms(check: Check) -> list[dict]:
    return [{"name": name, "label": registry.label(check.name, name), "value": said(term.value, term.kind),
             "exact": full(term.value), "kind": term.kind, "kind_label": KIND_LABELS.get(term.kind, term.kind),
             "method": term.method, "companion": bool(COMPANION.match(name))}
            for name, term in check.terms.items()]


def _claims(certificate: Certificate) -> tuple[list[str], list[str], list[str]]:
    """(proven, not proven, assumed) statements in plain words, from each check's definition."""
    proven, not_proven, assumed = [], [], []
    for name, check in certificate.checks.items():
        found = registry.definition(name)
        if found is not None:
            claims = found.claims(certificate, check)
            proven += claims.proven
            not_proven += claims.not_proven
        else:  # a check this version does not know: its result is shown, never interpreted as proof
            not_proven.append(f"{name} ({check.status.value}, a check this version of the toolkit does not know, so "
                              f"its result is not interpreted): {check.summary}.".replace("..", "."))
        for term_name, term in check.terms.items():
            if term.kind == "assumption":
                assumed.append(_assumption(name, term_name, term))
    return proven, not_proven, list(dict.fromkeys(assumed))


def _assumption(check: str, term_name: str, term) -> str:
    """An assumption in words: what it is (the term's label), and who made it: a value the user
    stated (a Lipschitz bound), or, without a value, what the toolkit takes for granted where the
    system gives it nothing to check against (the data's labels as exact values of f)."""
    if term.value is None:
        return f"{term.method[:1].upper()}{term.method[1:]} (not checked); every conclusion that uses it depends on it."
    what = registry.label(check, term_name)
    named = f"{what[:1].upper()}{what[1:]} ({term_name})" if what else term_name
    return (f"{named} = {said(term.value, term.kind)}, not proven ({term.method}); every "
            "conclusion that uses it depends on it.")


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


def _figure_view(figure: Figure | None, slices: Sequence[Slice], seconds: Mapping[str, str]) -> dict | None:
    """A figure's panels as the page shows them: a planar figure once per slice of X (its key and
    caption from :class:`~verify.report._slices.Slice`), any other once; and its "not drawn" words.
    The captions' simulated times are those the figures were drawn with (``seconds``:
    :func:`verify.report._presentation.simulated_seconds`)."""
    if figure is None:
        return None
    panels = ([{"name": cut.key(figure.name), "caption": cut.caption(figure.caption, figure.slice_caption)}
               for cut in slices] if figure.planar else [{"name": figure.name, "caption": figure.caption}])
    for panel in panels:
        panel["caption"] = string.Template(panel["caption"]).substitute(seconds)
    return {"panels": panels, "missing": figure.missing}


def _check_view(certificate: Certificate, check: Check, document: Mapping[str, Any],
                slices: Sequence[Slice], seconds: Mapping[str, str]) -> dict:
    shown = presentation(check.name)
    details = check.details
    return {
        "name": check.name, "title": _title(check.name), "status": check.status.value,
        "required": check.name in certificate.required, "summary": check.summary,
        "seconds": show(certificate.timings.get(f"check.{check.name}")), "terms": _terms(check),
        "cells": list((details.get("cells") or {}).items()),
        "details": json.dumps(document["checks"][check.name]["details"], indent=1, allow_nan=False),
        "figure": _figure_view(shown.figure, slices, seconds),
        "template": shown.template,
        "view": shown.view(certificate) if shown.view is not None else {},
    }


def claim_view(certificate: Certificate) -> dict[str, Any]:
    """The stability claim as the report's headline and the index's first column show it."""
    claim = certificate.claim
    return {"level": claim.level.value, "headline": claim.level.headline, "statement": sentence(claim.statement),
            "checks": list(claim.checks), "area": said(claim.area_fraction, "estimate", percent=True),
            "area_lower": said(claim.area_fraction_lower, "lower_bound", percent=True),
            "radius": said(claim.radius, "exact"),
            "under_assumptions": claim.under_assumptions, "limit": claim.limit}


def _verdict_meaning(certificate: Certificate) -> str:
    if certificate.verdict != certificate.verdict_of_checks:
        return (f"the required checks {STATUS_WORDS[certificate.verdict_of_checks.value].lower()}, but a threshold the "
                "run was asked to meet is not met")
    return VERDICT_MEANING[certificate.verdict.value]


def _thresholds_view(certificate: Certificate) -> dict[str, Any]:
    """The thresholds asked (beyond the required checks) and the ones not met."""
    record = certificate.thresholds_record()
    asked = []
    if record["require_claim"] is not None:
        asked.append(f"--require-claim {record['require_claim']}")
    if record["min_area"] is not None:
        asked.append(f"--min-area {show(record['min_area'])}")
    if record["accept_assumptions"]:
        asked.append("--accept-assumptions")
    return {"asked": asked, "unmet": list(record["unmet"])}


#: A report's fingerprint of its certificate, in its head (:func:`certificate_fingerprint`).
FINGERPRINT = re.compile(rb'<meta name="coils-certificate" content="([0-9a-f]{64})">')


def certificate_fingerprint(certificate: Certificate) -> str:
    """The SHA-256 of a certificate's JSON document (keys sorted): written in the head of its
    report, so that a report is known to be of that certificate (:func:`is_report_of`)."""
    return hashlib.sha256(json.dumps(certificate.to_json(), sort_keys=True).encode()).hexdigest()


def is_report_of(path: Path, certificate: Certificate) -> bool:
    """Whether ``path`` is a regular file and a CoILS report of exactly ``certificate``."""
    if not path.is_file() or not has_mark(path, REPORT_MARK):
        return False
    with open(path, "rb") as handle:
        found = FINGERPRINT.search(handle.read(4096))
    return found is not None and found.group(1).decode() == certificate_fingerprint(certificate)


#: What a certificate shown beside a report must share with the report's own: the same model
#: (its weights and configuration) on the same X and U, so that their shares are of one set.
SAME_MODEL = {"weights": lambda c: c.model.get("weights_sha256"), "model configuration": lambda c: c.model.get("config"),
              "X": lambda c: (c.system.get("x_lb"), c.system.get("x_ub")), "U": lambda c: c.system.get("u_lim")}


def require_same_model(certificate: Certificate, other: Certificate, name: str) -> None:
    """InputError unless ``other`` (called ``name``) is of the same model on the same X and U."""
    differs = [what for what, of in SAME_MODEL.items() if not of(certificate) or of(certificate) != of(other)]
    if differs:
        raise InputError(f"{name} is not of the same model on the same X and U (its {', '.join(differs)} "
                         "differ or are not recorded)")


def local_data_beside(certificate: Certificate, beside: Sequence[Mapping[str, Any]]) -> list[dict] | None:
    """The report's table of ``local_data`` by what is known of f: ``certificate``'s row, then one
    per entry of ``beside`` (``certificate``, ``report`` and optionally ``certificate_file``, as in
    :func:`render_index`), each of the same model on the same X and U (:data:`SAME_MODEL`), each
    with its own system and data (None where ``beside`` is empty).

    Raises InputError for a certificate beside it of another model, X or U (or none recorded),
    the report's own certificate, or one without ``local_data``."""
    if not beside:
        return None
    own = local_data_row(certificate, "#check-local_data")
    rows, shown = [own and dict(own, here=True)], [certificate_fingerprint(certificate)]
    for other in beside:
        name = other.get("certificate_file") or "a certificate beside this one"
        require_same_model(certificate, other["certificate"], name)
        if certificate_fingerprint(other["certificate"]) in shown:
            raise InputError(f"{name} is this report's own certificate, or given twice")
        shown.append(certificate_fingerprint(other["certificate"]))
        rows.append(local_data_row(other["certificate"], other["report"], other.get("certificate_file")))
    if not all(rows):
        raise InputError("a certificate shown beside another must have a local_data check, as must the report's own")
    return [{"name": f"weights {str(certificate.model.get('weights_sha256'))[:12]}", "rows": rows}]


def report_context(certificate: Certificate, figures: Mapping[str, str] | None = None,
                   beside: Sequence[Mapping[str, Any]] = (), seconds: Mapping[str, str] | None = None) -> dict[str, Any]:
    """Everything the report template shows, derived from the certificate alone (plus figures, the
    simulated times they were drawn with, ``seconds`` (default :func:`simulated_seconds`'s), and
    the ``local_data`` results of other certificates of the same model, :func:`local_data_beside`)."""
    seconds = simulated_seconds() if seconds is None else seconds
    verdict = certificate.verdict.value
    document = certificate.to_json()
    system = certificate.system
    n = len(system.get("x_lb", []))
    names = state_labels(system.get("state_names"), n)
    slices = default_slices(names, n)
    checks = [_check_view(certificate, check, document, slices, seconds) for check in certificate.checks.values()]
    proven, not_proven, assumed = _claims(certificate)
    domain = [{"name": n, "lo": show(lo, 6), "hi": show(hi, 6)}
              for n, lo, hi in zip(names, system.get("x_lb", []), system.get("x_ub", []))]
    model = certificate.model
    return {
        "claim": claim_view(certificate),
        "verdict": verdict, "verdict_word": STATUS_WORDS[verdict], "verdict_meaning": _verdict_meaning(certificate),
        "thresholds": _thresholds_view(certificate),
        "exit_code": int(certificate.exit_code()), "exit_code_accepting": int(certificate.exit_code(True)),
        "required": list(certificate.required),
        "schema_version": certificate.schema_version,
        "proven": proven, "not_proven": not_proven, "assumed": assumed, "checks": checks,
        "system": {"name": str(system.get("name", "?")), "formula": str(system.get("formula", "")),
                   "parameters": _flat(system.get("parameters") or {}), "domain": domain,
                   "u_lim": show(system.get("u_lim"), 6), "spec": _flat(system.get("spec") or {}),
                   "sound_bounds": system.get("sound_bounds_of_f"),
                   "stated_lipschitz_bound": said(system.get("stated_lipschitz_bound"), "assumption"),
                   "stated_local_lipschitz": bool(system.get("stated_local_lipschitz")),
                   "stated_label_noise": said(system.get("stated_label_noise"), "assumption")},
        "model": {"path": str(model.get("path") or ""), "sha256": str(model.get("sha256") or ""),
                  "config": _flat(model.get("config") or {}), "train_config": _flat(model.get("train_config") or {}),
                  "trained_with": _flat(model.get("trained_with") or {})},
        "metrics": _flat(model.get("training_metrics") or {}),
        "dataset": _flat(document["dataset"]),
        "settings": _flat(document["settings"]), "timings": _flat(dict(certificate.timings)),
        "versions": _flat(dict(certificate.versions)),
        "figures": _figures(figures or {}), "lyapunov": _figure_view(LYAPUNOV_FIGURE, slices, seconds),
        "local_data_beside": local_data_beside(certificate, beside),
        "certificate_json": json.dumps(document, indent=2, allow_nan=False),
        "certificate_fingerprint": certificate_fingerprint(certificate),
        "REPORT_MARK": Markup(REPORT_MARK),
    }


def _environment() -> Environment:
    env = Environment(loader=FileSystemLoader(str(TEMPLATES)), autoescape=True, undefined=StrictUndefined,
                      trim_blocks=True, lstrip_blocks=True, keep_trailing_newline=True)
    env.filters.update(show=show)
    env.globals.update(STATUS_WORDS=STATUS_WORDS)
    return env


def render_html(certificate: Certificate, figures: Mapping[str, str] | None = None,
                beside: Sequence[Mapping[str, Any]] = (), seconds: Mapping[str, str] | None = None) -> str:
    """The report of ``certificate`` as one self-contained HTML page (pure: no files, no model).

    ``figures`` maps figure keys (each check's :class:`~verify.report._presentation.Figure`, and ``lyapunov``
    and ``training``; a planar figure of an X of three or more states once per slice,
    :meth:`verify.report._slices.Slice.key`) to inline SVG (see :func:`verify.report.build_figures`);
    missing ones are noted on the page. ``beside``: other certificates of the same model on the
    same X and U whose ``local_data`` result is shown next to this one's (:func:`local_data_beside`).
    ``seconds``: the simulated times the figures were drawn with, as the captions say them
    (:func:`verify.report._presentation.simulated_seconds`; default the figures' defaults).

    Raises
    ------
    ValueError
        A figure that is not a plain inline SVG.
    InputError
        A certificate beside it of another model, X or U, or without ``local_data``.
    """
    return _environment().get_template("report.html.j2").render(**report_context(certificate, figures, beside, seconds))


def render_report(certificate: Certificate, model=None, system=None, beside: Sequence[Mapping[str, Any]] = (),
                  **figure_options) -> str:
    """The report of ``certificate`` with its figures drawn from ``model`` (None: no figures that
    need the model), which must be the model the certificate is about (its weights' SHA-256,
    where the certificate records it). ``figure_options`` go to :func:`verify.report.build_figures`.
    """
    recorded = certificate.model.get("weights_sha256")
    if model is not None and recorded and weights_sha256(model) != recorded:
        raise InputError("the model is not the one this certificate is about (the SHA-256 of its weights differs)")
    local_data_beside(certificate, beside)  # refused before the figures are drawn
    figures = {} if model is None else build_figures(certificate, model, system, **figure_options)
    return render_html(certificate, figures, beside, simulated_seconds(**figure_options))


# --- index ------------------------------------------------------------------------------------
def _columns(table: str) -> list[tuple[str, IndexColumn]]:
    return [(found.name, column) for found in registry.registered()
            for column in presentation(found.name).index_columns if column.table in (table, "both")]


def index_row(name: str, certificate: Certificate, report: str, certificate_file: str | None = None) -> dict:
    def cell(check: str, column: IndexColumn) -> dict:
        term = certificate.term(check, column.term)
        if term is None:
            return {"value": "n/a", "kind": ""}
        shown = said(term.value, term.kind, percent=column.percent)
        return {"value": shown, "kind": KIND_LABELS.get(term.kind, "")}

    closed_loop = (certificate.model.get("training_metrics") or {}).get("closed_loop") or {}
    cells = {column.key: cell(check, column) for table in ("systems", "refinement") for check, column in _columns(table)}
    cells["residual_max"] = {"value": said(closed_loop.get("residual", {}).get("max"), "estimate") if closed_loop else "n/a",
                             "kind": KIND_LABELS["estimate"] if closed_loop else ""}
    return {"name": name, "claim": claim_view(certificate), "verdict": certificate.verdict.value,
            "verdict_word": STATUS_WORDS[certificate.verdict.value],
            "statuses": [(n, c.status.value) for n, c in certificate.checks.items()], "report": report,
            "certificate_file": certificate_file, "formula": certificate.system.get("formula", ""), "cells": cells,
            "samples": show(certificate.dataset.get("n")), "sha256": str(certificate.model.get("sha256") or "")[:12]}


def local_data_row(certificate: Certificate, report: str, certificate_file: str | None = None) -> dict | None:
    """What a certificate's ``local_data`` check certified, for the index's table of what the data
    alone prove (None where the check did not run): its status, its system and what it knew of f
    besides the data, the certified share of X (a lower bound), the excluded radius (n/a unless it
    certified), each with its kind, and the samples used."""
    check = certificate.checks.get("local_data")
    if check is None:
        return None

    def value(term: str, shown: bool = True, **options) -> tuple[str, str]:  # the value said, and its kind
        found = check.terms.get(term)
        if not shown or found is None or found.value is None:
            return "n/a", ""
        return said(found.value, found.kind, **options), KIND_LABELS.get(found.kind, "")

    share, share_kind = value("certified_area_fraction_lower", percent=True)
    level = check.terms.get("level")
    certified = level is not None and level.value is not None and level.kind == "lower_bound"
    radius, radius_kind = value("excluded_radius", certified)  # else only the last one tried
    return {"status": check.status.value, "basis": check.details.get("bound", ""),
            "system": str(certificate.system.get("name", "?")), "share": share, "share_kind": share_kind,
            "radius": radius, "radius_kind": radius_kind, "samples": value("samples_used")[0], "report": report,
            "certificate_file": certificate_file}


def render_index(entries: Iterable[Mapping[str, Any]], title: str = "CoILS certificate reports") -> str:
    """``reports/index.html``: one row per system (verdict, key numbers, links).

    Each entry has ``name``, ``certificate`` (a :class:`Certificate`), ``report`` (relative link)
    and optionally ``certificate_file`` (relative link to the JSON); an entry refined by
    coils-refine also has ``before`` (the same keys for the trained model), ``refinement``
    (samples, rounds, seconds) and ``figure`` (inline SVG of :func:`verify.report.refinement_figure`);
    an entry with ``data_only`` (the same keys as ``before``: the certificate of the model's data
    under a system known only as a torch function and stated bounds) gets its ``local_data``
    result beside the one from f's formula (:func:`local_data_row`); InputError where it is not
    of the same model on the same X and U (:func:`require_same_model`).
    """
    entries = list(entries)
    for e in entries:
        if e.get("data_only"):
            require_same_model(e["certificate"], e["data_only"]["certificate"], e["data_only"]["report"])
    from_data = [{"name": e["name"], "rows": [
        local_data_row(e["certificate"], e["report"], e.get("certificate_file")),
        local_data_row(e["data_only"]["certificate"], e["data_only"]["report"], e["data_only"].get("certificate_file"))]}
        for e in entries if e.get("data_only")]
    rows = [index_row(e["name"], e["certificate"], e["report"], e.get("certificate_file")) for e in entries]
    refinements = [{"name": e["name"], "after": row,
                    "before": index_row(e["name"], e["before"]["certificate"], e["before"]["report"],
                                        e["before"].get("certificate_file")),
                    "refinement": _flat(e.get("refinement") or {}),
                    "figure": _figures({"refinement": e["figure"]})["refinement"] if e.get("figure") else None}
                   for e, row in zip(entries, rows) if e.get("before")]
    columns = [{"key": c.key, "header": c.header, "note": c.note} for _, c in _columns("systems")]
    refinement_columns = [{"key": c.key, "header": c.header} for _, c in _columns("refinement")]
    refinement_columns.append({"key": "residual_max", "header": "max closed-loop residual"})
    return _environment().get_template("index.html.j2").render(
        rows=rows, refinements=refinements, title=title, columns=columns, refinement_columns=refinement_columns,
        from_data=[entry for entry in from_data if all(entry["rows"])], INDEX_MARK=Markup(INDEX_MARK))


# --- files ------------------------------------------------------------------------------------
def check_output_path(path: str | Path, force: bool = False, mark: str = REPORT_MARK,
                      reserved: Sequence[str | Path] = ()) -> Path:
    """``path`` if a report (or, with :data:`INDEX_MARK`, an index) may be written there, else
    InputError (one line): an existing file is replaced only if it is one of this toolkit's."""
    what = "index" if mark == INDEX_MARK else "report"
    return guard_output(path, what, lambda existing: has_mark(existing, mark), force=force, reserved=reserved)


def write_report(path: str | Path, certificate: Certificate, model, system=None, force: bool = False,
                 beside: Sequence[Mapping[str, Any]] = (), **figure_options) -> Path:
    """Draw the figures from ``model`` (and ``system``, default the model's), render, write atomically.

    ``figure_options`` go to :func:`verify.report.build_figures` (grid sizes, simulation lengths);
    ``beside`` as in :func:`render_html`. Raises InputError for a path that exists and is not a
    report (unless ``force``).
    """
    path = check_output_path(path, force)
    write_text_atomic(path, render_report(certificate, model, system, beside, **figure_options))
    return path


def report_from_model_file(path: str | Path, certificate: Certificate, model_path: str | Path,
                           system: str | None = None, force: bool = False, beside: Sequence[Mapping[str, Any]] = (),
                           **figure_options) -> Path:
    """:func:`write_report` for the model file the certificate was computed from (checked by SHA-256)."""
    from coils.checkpoint import load_checkpoint

    recorded = certificate.model.get("sha256")
    if not recorded:
        raise InputError("this certificate is about a model in memory, not a model file: render it with "
                         "verify.render_report(certificate, model)")
    if file_sha256(model_path) != recorded:
        raise InputError(f"{model_path} is not the model file of this certificate (SHA-256 differs)")
    checkpoint = load_checkpoint(model_path, system)
    figure_options.setdefault("loss_history", checkpoint.metrics.get("loss_history"))
    return write_report(path, certificate, checkpoint.model, checkpoint.model.system, force, beside, **figure_options)
