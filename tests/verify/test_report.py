"""The HTML certificate report (verify/report/_html.py, verify/report/_figures.py, ``coils-verify --report``).

A hand-made certificate (verify.Certificate.create on Check/Term objects) checks the
content: verdict, every term name, value and kind, escaping, plain-word claims, no URL of another
host. A real certificate of a small trained vanderpol model (tests/verify/data/) checks that a
genuine one renders. Figures come from a tiny untrained model with small grids.
"""
from __future__ import annotations

import contextlib
import functools
import html
import inspect
import io
import json
import os
import re
from pathlib import Path

import pytest
import torch

import coils
import verify
from verify import checks as registry
from coils.errors import InputError
from verify.commands import _verify as cli
from verify.commands import _report as report_command
from verify.report import _html as report
from verify.certificate import SCHEMA_VERSION, Certificate
from verify.report import _figures as figures_module
from verify.report._presentation import simulated_seconds
from verify.report import build_figures
from verify.certificate._result import Check, Term
from verify._settings import VerifySettings

DATA = Path(__file__).with_name("data")
EVIL = "<script>alert('x')</script>"
SMALL_FIGURES = dict(grid=41, basin_grid=9, basin_t_final=1.0, trajectories=2, trajectory_t_final=1.0)
FAST = functools.partial(VerifySettings, density_cells=64, max_boxes=500, fstar_max_boxes=256, samples=300,
                         r_candidates=3)


def tiny_model(seed: int = 0) -> coils.CoILSModel:
    torch.manual_seed(seed)
    return coils.CoILSModel(coils.get_system("vanderpol"),
                            coils.ModelConfig(hidden_f=(8, 8), hidden_u=(8, 8), hidden_v=(8, 8)))


def hand_made_certificate(system_formula: str | None = None, method: str = "interval bound") -> dict:
    """The JSON document of a hand-made certificate."""
    system = coils.get_system("vanderpol")
    if system_formula is not None:
        import dataclasses
        system = dataclasses.replace(system, formula=system_formula)
    checks = {
        "model": Check("model", "pass", {"V_at_origin": Term(0.0, "exact", "float64 evaluation"),
                                         "u_star_over_u_lim": Term(0.75, "upper_bound", method)},
                       "Theorem 1 preconditions hold", {"checks": {"V(0) = 0": "pass"}}, 0.5),
        "theorem2": Check("theorem2", "fail", {
            "r": Term(0.13, "exact", "radius checked"),
            "L_f": Term(4.548, "upper_bound", "interval Jacobian"),
            "L_f_sampled": Term(4.468, "estimate", "sampled"),
            "L_f_star": Term(float("inf"), "upper_bound", "branch and bound, budget spent"),
            "delta": Term(0.2688, "upper_bound", "KD-tree"),
            "e": Term(1.942, "exact", "max over the data"),
            "M_r": Term(10.57, "upper_bound", "jets"),
            "lhs": Term(123456.0, "upper_bound", "(L_f + L_f*) delta + e"),
            "rhs": Term(0.0007993, "lower_bound", "alpha eps_pd r^2 / M_r"),
            "ratio": Term(154454000.0, "upper_bound", "lhs / rhs"),
            "r_star": Term(None, "estimate", "none"),
            "lhs_with_sampled_values": Term(14.29, "estimate", "sampled"),
            "L_assumed": Term(7.0, "assumption", "stated by the user"),
        }, "Theorem 2's condition is not established at r = 0.13", {
            "radii": [{"r": 0.05, "lhs": 123456.0, "rhs": 1e-4, "holds": False, "M_r": 10.0, "L_f_star": 1.0},
                      {"r": 0.13, "lhs": 123456.0, "rhs": 7.993e-4, "holds": False, "M_r": 10.0, "L_f_star": 1.0}]},
            2.0),
        "grid": Check("grid", "pass", {
            "level": Term(0.2, "lower_bound", "interval jets"),
            "sampled_level": Term(0.3, "estimate", "dense sampling"),
            "excluded_radius": Term(0.026, "exact", "0.02 x half-width"),
            "certified_area_fraction": Term(0.25, "estimate", "401^2 grid"),
            "simulated_basin_fraction": Term(0.9, "estimate", "simulation"),
            "nan_term": Term(float("nan"), "estimate", "a NaN"),
            "minus_inf_term": Term(float("-inf"), "estimate", "minus infinity"),
        }, "every true trajectory starting in {V <= 0.2} stays in it and reaches the ball ||x|| <= 0.026", {
            "cells": {"decrease": 10, "fail": 1, "unknown": 1, "excluded": 1},
            "failing_cells": [[0.8, 0.8, 1.0, 1.0]], "unknown_cells": [[-1.0, -1.0, -0.8, -0.8]],
            "claim": "every true trajectory starting in {V <= 0.2} stays in it and reaches the ball ||x|| <= 0.026"},
            1.0),
    }
    return Certificate.create(system=system, model={"path": "/m.pt", "sha256": "ab" * 32, "config": {"alpha": 1.0}},
                             dataset={"kind": "sampled", "n": 100, "digest": "cd" * 32}, checks=checks,
                             required=["model", "theorem2", "grid"], settings={"seed": 0},
                             versions={"python": "3"}, timings={"total": 3.5}, claim_of=registry.claim_of).to_json()


@pytest.fixture(scope="module")
def certificate():
    """The hand-made certificate after a JSON round trip (non-finite floats as strings)."""
    return json.loads(json.dumps(hand_made_certificate()))


def render(document: dict, figures: dict | None = None) -> str:
    """The report page of a certificate's JSON document."""
    return report.render_html(Certificate.from_json(document, claim_of=registry.claim_of), figures)


def render_index(entries) -> str:
    read = lambda other: dict(other, certificate=Certificate.from_json(other["certificate"], claim_of=registry.claim_of))
    entries = [dict(e, certificate=Certificate.from_json(e["certificate"], claim_of=registry.claim_of),
                    **{key: read(e[key]) for key in ("before", "data_only") if e.get(key)}) for e in entries]
    return report.render_index(entries)


def write_certificate(path: Path, document: dict) -> None:
    path.write_text(json.dumps(document))


@pytest.fixture(scope="module")
def figures(certificate):
    return build_figures(Certificate.from_json(certificate, claim_of=registry.claim_of), tiny_model(), **SMALL_FIGURES, loss_history=[1.0, 0.5, 0.2])


@pytest.fixture(scope="module")
def page(certificate, figures):
    return render(certificate, figures)


def text_of(page: str) -> str:
    """The visible text of a page: tags dropped, entities decoded, whitespace collapsed."""
    body = re.sub(r"<(style|svg)\b.*?</\1>", " ", page, flags=re.S)
    body = re.sub(r"</?(code|strong|em|a|span)\b[^>]*>", "", body)  # inline: no word break
    return re.sub(r"\s+", " ", html.unescape(re.sub(r"<[^>]+>", " ", body)))


def test_the_captions_say_the_simulated_times_the_figures_were_drawn_with(certificate):
    """Figures drawn with 1-second simulations are captioned so, not with the defaults' times."""
    read = Certificate.from_json(certificate, claim_of=registry.claim_of)
    short = text_of(report.render_report(read, tiny_model(), **SMALL_FIGURES))
    assert "from the origin after 1 s: an estimate" in short and "true trajectories (simulated, 1 s;" in short
    assert "_seconds" not in short
    defaults = {name: option.default for name, option in inspect.signature(build_figures).parameters.items()}
    assert simulated_seconds() == simulated_seconds(**defaults)  # render_html's words are build_figures' defaults


# --- content --------------------------------------------------------------------------------------
def test_verdict_banner_and_every_term(certificate, page):
    text = text_of(page)
    assert "FAIL" in text and "Verdict: FAIL" in text and "Exit code of coils-verify: 1" in text
    for name, check in certificate["checks"].items():
        for term_name, term in check["terms"].items():
            assert f"<code>{term_name}</code>" in page, term_name
            assert report.said(term["value"], term["kind"]) in text, (term_name, term["value"])
            assert report.KIND_LABELS[term["kind"]] in text
            assert term["method"] in text
    for shown in ("∞", "−∞", "NaN", "n/a", "4.548", "0.2688", "1.545e+08"):
        assert shown in text


def test_plain_words_proven_and_not_proven(page):
    text = text_of(page)
    proven = text.split("What is proven")[1].split("What is not proven")[0]
    not_proven = text.split("What is not proven")[1].split("Checks")[0]
    assert "Every true trajectory starting in {V <= 0.2}" in proven
    assert "by construction the learned closed loop" in proven and "outside N_r" in proven
    # LHS and the ratio rounded up, RHS rounded down (the float 0.0007993 lies below the decimal 0.0007993)
    assert ("not established at r = 0.13: the computed LHS = 123500 is 1.545e+08 times the computed RHS = 0.0007992"
            in not_proven)
    assert "e = 1.942 (an upper bound) alone is about 2430 times the right-hand side" in not_proven
    assert "r_star: none" in not_proven
    assert "Assumed:" in not_proven and "L_assumed" in not_proven
    assert "Theorem 2" not in proven


def test_assumptions_are_said_in_plain_words_and_only_stated_values_are_called_stated():
    """A torch-function system's stated L_f is named by what it is and its value; the labels taken as
    exact values of f have no value and nobody stated them: the sentence says what is taken for granted."""
    from verify.report._html import _assumption

    stated = _assumption("theorem2", "L_f", Term(4.548, "assumption", "stated by the user's system file"))
    assert stated.startswith("Lipschitz constant of the true f on X × U (L_f) = 4.548, not proven (stated by the user")
    labels = _assumption("theorem2", "label_mismatch", Term(None, "assumption", "data labels taken as exact values of "
                                                        "f: the system has no formula to check them against"))
    assert labels.startswith("Data labels taken as exact values of f: the system has no formula")
    assert "n/a" not in labels and "stated" not in labels and "label_mismatch" not in labels


def test_system_model_dataset_settings_shown(certificate, page):
    text = text_of(page)
    assert " ".join(certificate["system"]["formula"].split()) in text
    assert f'<code class="formula">{html.escape(certificate["system"]["formula"])}</code>' in page
    assert "ab" * 32 in text and "cd" * 32 in text
    for needle in ("mu", "-1.3", "1.3", "u_lim", "seed", "total", "3.5", "python"):
        assert needle in text


def test_figures_are_inline_svg_without_urls(figures, page):
    assert set(figures) == {"theorem2", "training", "lyapunov", "phase_portrait"}
    for name, svg in figures.items():
        assert svg.startswith("<svg") and "<?xml" not in svg and "DOCTYPE" not in svg
        assert "http" not in svg, name
        assert '<svg class="figure"' in svg
    assert page.count("<svg") == len(figures)
    ids = re.findall(r'\bid="([^"]+)"', page)
    assert len(ids) == len(set(ids)), "element ids collide between figures"


def test_no_request_to_another_host(page):
    assert "http://" not in page and "https://" not in page
    for attribute in re.findall(r'\b(?:src|href|action|srcset|poster|data)\s*=\s*"([^"]*)"', page):
        assert attribute.startswith("#"), attribute
    assert "<script" not in page and "<link" not in page and "@import" not in page and "url(" not in \
        re.sub(r"url\(#[^)]+\)", "", page)
    assert "default-src 'none'" in page  # the browser refuses any fetch even if one slipped in


def test_user_supplied_url_stays_text(tmp_path):
    certificate = hand_made_certificate(system_formula="xdot = -x, see https://example.org/doc")
    page = render(certificate, {})
    assert "https://example.org/doc" in page
    for attribute in re.findall(r'\b(?:src|href)\s*=\s*"([^"]*)"', page):
        assert attribute.startswith("#"), attribute


def test_malicious_strings_are_escaped():
    certificate = hand_made_certificate(system_formula=f'<img src=x onerror="alert(1)"> {EVIL}', method=EVIL)
    page = render(certificate, {})
    assert "<script" not in page and "<img" not in page
    assert html.escape(EVIL) in page or "&lt;script&gt;" in page
    assert EVIL in text_of(page)


def test_a_figure_with_a_script_or_url_is_refused(certificate):
    for bad in ("<svg><script>alert(1)</script></svg>", '<svg><image href="http://x.org/a.png"/></svg>',
                '<svg onload="alert(1)"></svg>', "<div>not svg</div>", '<svg><use href="//x.org/s.svg#a"/></svg>',
                '<svg><path style="fill: url(http://x.org/p.svg#h)"/></svg>'):
        with pytest.raises(ValueError, match="plain inline SVG"):
            render(certificate, {"lyapunov": bad})


def test_missing_figures_are_noted(certificate):
    text = text_of(render(certificate, {}))
    assert "Phase portrait not drawn" in text and "Contours of V not drawn" in text


def test_rendering_is_deterministic(certificate):
    small = dict(SMALL_FIGURES, grid=15, basin_grid=5)
    first = render(certificate, build_figures(Certificate.from_json(certificate, claim_of=registry.claim_of), tiny_model(), **small))
    again = render(certificate, build_figures(Certificate.from_json(certificate, claim_of=registry.claim_of), tiny_model(), **small))
    assert first == again


def test_a_figure_is_one_text_whatever_the_last_bits_of_its_layout():
    """matplotlib names a clip path by a hash of its rectangle: axes placed 1e-12 apart (as
    another run's text metrics may place them) draw the same picture, and give the same SVG."""
    from matplotlib.figure import Figure

    def drawn(left: float) -> str:
        figure = Figure(figsize=(3, 2))
        ax = figure.add_axes((left, 0.1, 0.8, 0.8))
        ax.plot([0, 1], [0, 1], marker="o")
        return figures_module.svg_text(figure, "f")

    first, moved = drawn(0.1), drawn(0.1 + 1e-12)
    assert re.search(r'<clipPath id="f-p0"', first) and 'clip-path="url(#f-p0)"' in first
    assert first == moved


def test_real_certificate_renders():
    certificate = json.loads((DATA / "vanderpol_certificate.json").read_text())
    page = render(certificate)
    text = text_of(page)
    assert text.count("FAIL") >= 2 and "Theorem 2's condition" in text
    for name in certificate["checks"]["theorem2"]["terms"]:
        assert f"<code>{name}</code>" in page
    assert "http://" not in page and "https://" not in page


# --- three states: the planar figures on 2-D slices -----------------------------------------------
def _linear3_rhs(x, u, m, p):
    return [-x[0] + 0.5 * x[1], -0.5 * x[0] - x[1] + u[0], -x[2]]


LINEAR3 = coils.System(name="linear3", formula="xdot = A x + B u", x_lb=(-1, -1, -1), x_ub=(1, 1, 1), u_lim=(1.0,),
                       rhs=_linear3_rhs, state_names=("a", "b", "c"))
#: Failing cells (rows [*lo, *hi]): the first contains the slice c = 0, the third the slice a = 0, the
#: second neither.
FAILING3 = [[-1.0, -1.0, -0.1, -0.8, -0.8, 0.1], [0.5, 0.5, 0.2, 0.7, 0.7, 0.4], [-0.1, 0.2, 0.3, 0.1, 0.4, 0.5]]


def three_state_certificate() -> Certificate:
    """A hand-made certificate of a 3-state system: a grid check with cells and a stability check."""
    checks = {
        "grid": Check("grid", "pass", {"level": Term(0.2, "lower_bound", "interval jets"),
                                       "excluded_radius": Term(0.05, "exact", "0.05 x half-width")},
                      "every true trajectory starting in {V <= 0.2} stays in it", {
                          "cells": {"decrease": 10, "fail": 3, "unknown": 1},
                          "failing_cells": FAILING3, "unknown_cells": [[-0.2, -0.2, -0.2, 0.0, 0.0, 0.0]]}, 1.0),
        "stability": Check("stability", "pass", {"ellipsoid_level": Term(0.01, "exact", "rho"),
                                                 "equilibrium_norm": Term(1.8e-6, "upper_bound", "interval Newton"),
                                                 "excluded_radius": Term(0.05, "exact", "0.05 x half-width")},
                           "x_e is locally exponentially stable", {
                               "lyapunov_matrix": [[2.0, 0.3, 0.1], [0.3, 1.0, 0.0], [0.1, 0.0, 1.5]],
                               "equilibrium_box": {"lo": [-1e-6] * 3, "hi": [1e-6] * 3}}, 1.0),
    }
    document = Certificate.create(system=LINEAR3, model={"path": "/m.pt", "sha256": "ab" * 32},
                                  dataset={"kind": "sampled", "n": 0}, checks=checks, required=["grid"],
                                  settings={"seed": 0}, versions={}, timings={}, claim_of=registry.claim_of).to_json()
    return Certificate.from_json(json.loads(json.dumps(document)), claim_of=registry.claim_of)


@pytest.fixture(scope="module")
def three_state():
    """The hand-made 3-state certificate, its figures from a tiny model (stability figure's
    trajectories 1 s long), and its page."""
    certificate = three_state_certificate()
    torch.manual_seed(0)
    model = coils.CoILSModel(LINEAR3, coils.ModelConfig(hidden_f=(8, 8), hidden_u=(8, 8), hidden_v=(8, 8)))
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(figures_module, "STABILITY_SECONDS", 1.0)
        figures = build_figures(certificate, model, **SMALL_FIGURES)
    return certificate, figures, report.render_html(certificate, figures)


def test_a_three_state_report_draws_each_planar_figure_on_each_slice(three_state):
    _, figures, page = three_state
    assert set(figures) == {f"{name}_slice_{i}_{j}" for name in ("lyapunov", "phase_portrait", "stability")
                            for i, j in ((0, 1), (1, 2))}
    assert page.count("<svg") == len(figures)
    text = text_of(page)
    assert "not drawn" not in text
    for lead, name in (("Slice c = 0 of X; axes a, b.", "phase_portrait_slice_0_1"),
                       ("Slice a = 0 of X; axes b, c.", "stability_slice_1_2")):
        caption = re.search(rf'aria-label="{name.replace("_", " ")}".*?<figcaption>(.*?)</figcaption>', page, re.S)
        assert caption is not None and caption.group(1).startswith(lead), name
    assert text.count("over all of X, not over this slice") == len(figures)  # every caption says what a slice omits
    assert "trajectories start on the slice and leave it: drawn is their projection onto it" in text
    assert "Filled contours of V on the slice" in text and "Filled contours of V over X" not in text


def test_a_slice_draws_the_cells_whose_boxes_contain_it(three_state):
    _, figures, _ = three_state
    for name in ("phase_portrait_slice_0_1", "phase_portrait_slice_1_2"):
        assert "decrease refuted: 3 cells (1 drawn)" in figures[name]  # the legend counts the cells on the slice
        assert "inconclusive: 1 cell<" in figures[name]  # the unknown cell contains both slices
    assert "on the slice c = 0 of X" in figures["phase_portrait_slice_0_1"]  # the title names the slice
    assert "on the slice a = 0 of X" in figures["stability_slice_1_2"]


def test_a_three_state_report_without_figures_says_each_is_not_drawn_once():
    text = text_of(report.render_html(three_state_certificate(), {}))
    for words in ("Phase portrait not drawn", "Stability figure not drawn", "Contours of V not drawn"):
        assert text.count(words) == 1, words


# --- bad input ------------------------------------------------------------------------------------
def test_other_schema_version_is_refused(certificate, tmp_path, capsys):
    other = dict(certificate, schema_version=SCHEMA_VERSION + 1)
    with pytest.raises(ValueError, match="schema version") as error:
        render(other, {})
    assert "\n" not in str(error.value)
    with pytest.raises(ValueError, match="schema version"):
        render_index([{"name": "x", "certificate": other, "report": "x/report.html"}])
    path = tmp_path / "old.json"
    path.write_text(json.dumps(other))
    model = tmp_path / "m.pt"
    coils.save_checkpoint(model, tiny_model(), train_config=None, dataset={}, metrics={})
    code = report_command.main([str(path), str(model), "-o", str(tmp_path / "r.html")])
    err = capsys.readouterr().err
    assert code == 2 and not (tmp_path / "r.html").exists()
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1 and "schema version" in lines[0] and "Traceback" not in err


def test_rerender_from_files_checks_the_model_digest(certificate, tmp_path, capsys):
    path = tmp_path / "c.json"
    write_certificate(path, certificate)
    model = tmp_path / "m.pt"
    coils.save_checkpoint(model, tiny_model(), train_config=None, dataset={}, metrics={})
    code = report_command.main([str(path), str(model), "-o", str(tmp_path / "r.html")])
    assert code == 2 and "SHA-256 differs" in capsys.readouterr().err


def test_output_path_rules(tmp_path):
    with pytest.raises(InputError, match="directory"):
        report.check_output_path(tmp_path, False)
    with pytest.raises(InputError, match="does not exist"):
        report.check_output_path(tmp_path / "no" / "r.html", False)
    foreign = tmp_path / "notes.html"
    foreign.write_text("<html>my notes</html>")
    with pytest.raises(InputError, match="not a CoILS report; pass --force"):
        report.check_output_path(foreign, False)
    assert report.check_output_path(foreign, True) == foreign
    ours = tmp_path / "r.html"
    ours.write_text(render(hand_made_certificate(), {}))
    assert report.check_output_path(ours, False) == ours
    with pytest.raises(InputError, match="not a CoILS index"):
        report.check_output_path(ours, False, mark=report.INDEX_MARK)


# --- through coils-verify -------------------------------------------------------------------------
@pytest.fixture
def model_file(tmp_path):
    model = tiny_model()
    path = tmp_path / "vdp.pt"
    record = {"kind": "sampled", "seed": 0, "n": 500, "digest": coils.sample_dataset(model.system, 500, 0).digest}
    coils.save_checkpoint(path, model, train_config=None, dataset=record, metrics={"loss_history": [2.0, 1.0]})
    return path


def run_cli(argv):
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = cli.main([str(a) for a in argv])
    return code, out.getvalue(), err.getvalue()


def test_cli_refuses_to_overwrite_a_file_that_is_not_a_report(model_file, tmp_path, monkeypatch):
    monkeypatch.setattr(cli, "VerifySettings", FAST)
    foreign = tmp_path / "notes.html"
    foreign.write_text("precious notes")
    code, _, err = run_cli([model_file, "--checks", "model", "--json", tmp_path / "c.json", "--report", foreign])
    lines = [line for line in err.splitlines() if line.strip()]
    assert code == 2 and len(lines) == 1 and "not a CoILS report" in lines[0] and "--force" in lines[0]
    assert foreign.read_text() == "precious notes"
    assert not (tmp_path / "c.json").exists(), "refused before any work"
    code, _, _ = run_cli([model_file, "--checks", "model", "--json", tmp_path / "c.json", "--report", tmp_path / "c.json"])
    assert code == 2


def test_cli_writes_the_report(model_file, tmp_path, monkeypatch):
    monkeypatch.setattr(cli, "VerifySettings", FAST)
    out = tmp_path / "report.html"
    code, stdout, err = run_cli([model_file, "--checks", "model", "--json", tmp_path / "c.json", "--report", out])
    certificate = json.loads((tmp_path / "c.json").read_text())
    assert code == verify.ExitCode.of(certificate["verdict"]), err
    page = out.read_text()
    assert report.REPORT_MARK in page and f"Verdict: {certificate['verdict'].upper()}" in text_of(page)
    assert "Learned Lyapunov function V" in page and "<svg" in page
    assert f"report: {out}" in stdout
    code, _, _ = run_cli([model_file, "--checks", "model", "--json", tmp_path / "c.json", "--report", out, "--quiet"])
    assert code == verify.ExitCode.of(certificate["verdict"]), "a report may replace a report"
    foreign = tmp_path / "notes.html"
    foreign.write_text("notes")
    code, _, _ = run_cli([model_file, "--checks", "model", "--json", tmp_path / "c.json", "--report", foreign,
                          "--force", "--quiet"])
    assert code != 2 and report.REPORT_MARK in foreign.read_text()


def test_report_command_links_a_certificate_beside_relative_to_the_report(model_file, tmp_path, monkeypatch,
                                                                           capsys):
    """``python -m verify.report ... --beside OTHER.json``: links relative to the report's folder,
    percent-encoded (a folder name that is not UTF-8 too), to the report.html next to OTHER only
    where that is a report of it (then never overwritten); a missing file beside it, or an output
    path that is one of the certificates or that report, is a one-line error (exit 2), nothing
    written."""
    monkeypatch.setattr(cli, "VerifySettings", FAST)
    monkeypatch.setattr(report, "build_figures", lambda *args, **options: {})  # the links, not the figures
    run_cli([model_file, "--checks", "model", "--json", tmp_path / "c.json", "--quiet"])
    base = json.loads((tmp_path / "c.json").read_text())
    other = tmp_path / "run#2:x"
    other.mkdir()
    write_certificate(tmp_path / "c.json", _with_local_data(base, "pass", "the formula", 0.5, 500))
    stated = _with_local_data(base, "pass_under_assumptions", "stated", 0.25, 900)
    write_certificate(other / "c.json", stated)
    out = tmp_path / "report.html"
    command = lambda output, *beside, of=tmp_path / "c.json": report_command.main(
        [str(of), str(model_file), "-o", str(output), *[f"--beside={b}" for b in beside]])
    assert command(out, other / "c.json") == 0
    section = out.read_text().split('id="local-data-beside"')[1].split("</table>")[0]
    assert 'href="run%232%3Ax/c.json"' in section and "report.html" not in section
    assert "25.0%" in text_of(section) and "900" in text_of(section)
    (other / "report.html").write_text(f"{report.REPORT_MARK} a report of another certificate")
    assert command(out, other / "c.json") == 0 and "report.html" not in out.read_text().split('id="local-data-beside"')[1]
    assert command(other / "report.html", tmp_path / "c.json", of=other / "c.json") == 0  # a report of it
    assert command(out, other / "c.json") == 0
    assert 'href="run%232%3Ax/report.html"' in out.read_text()
    restated = _with_local_data(base, "pass_under_assumptions", "stated", 0.3, 1000)  # on other data since
    write_certificate(other / "c.json", restated)
    assert command(out, other / "c.json") == 0 and "report.html" not in out.read_text().split('id="local-data-beside"')[1]
    write_certificate(other / "c.json", stated)
    pipe = tmp_path / "pipe"
    pipe.mkdir()
    write_certificate(pipe / "c.json", stated)
    os.mkfifo(pipe / "report.html")  # not a file: never opened, never linked
    assert command(out, pipe / "c.json") == 0 and 'href="pipe/c.json"' in out.read_text()
    undecodable = tmp_path / os.fsdecode(b"bad\xff")  # a folder name that is not UTF-8
    undecodable.mkdir()
    write_certificate(undecodable / "c.json", stated)
    assert command(out, undecodable / "c.json") == 0 and 'href="bad%FF/c.json"' in out.read_text()
    capsys.readouterr()
    before = (other / "report.html").read_bytes()
    for argv in ((tmp_path / "r.html", tmp_path / "none.json"), (other / "c.json", other / "c.json"),
                 (other / "report.html", other / "c.json")):
        code = command(*argv)
        err = capsys.readouterr().err
        assert code == 2 and len([line for line in err.splitlines() if line.strip()]) == 1 and "Traceback" not in err
    assert not (tmp_path / "r.html").exists() and json.loads((other / "c.json").read_text()) == stated
    assert (other / "report.html").read_bytes() == before


# --- index ----------------------------------------------------------------------------------------
def test_index_lists_every_system(certificate):
    real = json.loads((DATA / "vanderpol_certificate.json").read_text())
    page = render_index([
        {"name": "vanderpol", "certificate": real, "report": "vanderpol/report.html",
         "certificate_file": "vanderpol/certificate.json"},
        {"name": "pendulum", "certificate": certificate, "report": "pendulum/report.html"},
    ])
    text = text_of(page)
    assert report.INDEX_MARK in page
    assert 'href="vanderpol/report.html"' in page and 'href="pendulum/report.html"' in page
    assert 'href="vanderpol/certificate.json"' in page
    # the float 4.548 lies above the decimal 4.548: its upper bound is printed 4.549
    assert "4.549" in text and "1.942" in text and "0.2688" in text and "25.0%" in text
    assert text.count("FAIL") >= 2
    assert "http://" not in page and "https://" not in page


def _with_local_data(document: dict, status: str, bound: str, share: float, samples: int) -> dict:
    """``document`` with a local_data check of that status, basis, certified share and samples."""
    certified = status in ("pass", "pass_under_assumptions")  # as local_data writes it: a level only where certified
    level = {"value": 0.5, "kind": "lower_bound", "method": "cells"} if certified else \
        {"value": None, "kind": "estimate", "method": "none certifies"}
    check = {"status": status, "summary": "from the data", "details": {"bound": bound},
             "terms": {"level": level,
                       "certified_area_fraction_lower": {"value": share, "kind": "lower_bound", "method": "cells"},
                       "excluded_radius": {"value": 0.065, "kind": "exact", "method": "chosen"},
                       "samples_used": {"value": samples, "kind": "exact", "method": "counted"}}}
    from verify.certificate._certificate import checks_from_json

    document = dict(document, checks={**document["checks"], "local_data": check})
    return dict(document, claim=registry.claim_of(checks_from_json(document)).to_json())


def test_index_shows_the_data_only_share_beside_the_formulas():
    """Item 7 of the data-only work: per system, local_data from f's formula and from a stated
    bound alone, each with its share (a lower bound, rounded down) and samples, and both links."""
    real = json.loads((DATA / "vanderpol_certificate.json").read_text())
    formula = _with_local_data(real, "pass", "the data and the interval Jacobian of f's formula", 0.8315, 200000)
    alone = _with_local_data(real, "pass_under_assumptions", "the data and the stated L_f alone", 0.41456, 289855)
    page = render_index([{"name": "vanderpol", "certificate": formula, "report": "vanderpol/report.html",
                          "data_only": {"certificate": alone, "report": "vanderpol/data_only/report.html",
                                        "certificate_file": "vanderpol/data_only/certificate.json"}},
                         {"name": "pendulum", "certificate": formula, "report": "pendulum/report.html"}])
    table = text_of(page.split('id="from-data-table"')[1].split("</table>")[0])
    assert "interval Jacobian of f's formula" in table and "stated L_f alone" in table
    assert "83.1%" in table and "41.4%" in table and "41.5%" not in table  # lower bounds rounded down
    assert "289855" in table and "200000" in table
    assert 'href="vanderpol/data_only/report.html"' in page and 'href="vanderpol/data_only/certificate.json"' in page
    assert "pendulum" not in table  # no data-only certificate: no row
    elsewhere = dict(alone, system=dict(alone["system"], x_ub=[0.7 * b for b in alone["system"]["x_ub"]]))
    with pytest.raises(InputError, match="its X differ"):
        render_index([{"name": "vanderpol", "certificate": formula, "report": "vanderpol/report.html",
                       "data_only": {"certificate": elsewhere, "report": "vanderpol/data_only/report.html"}}])
    assert 'id="from-data-table"' not in render_index([{"name": "pendulum", "certificate": formula,
                                                        "report": "pendulum/report.html"}])


def test_a_report_shows_local_data_of_the_same_model_beside_its_own():
    """Item 7 in a system's report: its own local_data row (linked to its section) and the
    data-only one (linked to its report and certificate), each number with its own kind; a
    certificate of other weights, another model configuration, X or U, the report's own, or one
    without local_data, is refused."""
    real = json.loads((DATA / "vanderpol_certificate.json").read_text())
    formula = _with_local_data(real, "pass", "the data and the interval Jacobian of f's formula", 0.8315, 200000)
    alone = _with_local_data(real, "pass_under_assumptions", "the data and the stated L_f alone", 0.41456, 289855)
    read = lambda document: Certificate.from_json(document, claim_of=registry.claim_of)
    beside = lambda document: [{"certificate": read(document), "report": "data_only/report.html",
                                "certificate_file": "data_only/certificate.json"}]
    page = report.render_html(read(formula), {}, beside(alone))
    section = page.split('id="local-data-beside"')[1].split("</table>")[0]
    table = text_of(section)
    assert "interval Jacobian of f's formula" in table and "stated L_f alone" in table
    assert "83.1% lower bound" in table and "41.4% lower bound" in table and "41.5%" not in table
    assert "289855" in table and "0.065 exact" in table
    assert 'href="#check-local_data">this report' in section and 'href="data_only/report.html"' in section
    assert page.index('id="check-local_data"') < page.index('id="local-data-beside"')
    assert 'id="local-data-beside"' not in report.render_html(read(formula), {})

    term = lambda document, name, **change: dict(document, checks={**document["checks"], "local_data": dict(
        document["checks"]["local_data"], terms={**document["checks"]["local_data"]["terms"],
                                                 name: {**document["checks"]["local_data"]["terms"][name], **change}})})
    estimated = term(alone, "certified_area_fraction_lower", kind="estimate", value=0.41456)
    table = text_of(report.render_html(read(formula), {}, beside(estimated)).split('id="local-data-beside"')[1])
    assert "41.5% estimate" in table and "41.4%" not in table  # said and labelled as the term's kind
    inconclusive = _with_local_data(real, "inconclusive", "the data and the stated L_f alone", 0.0, 289855)
    row = text_of(report.render_html(read(formula), {}, beside(inconclusive)).split("stated L_f alone")[1].split("</tr>")[0])
    assert "n/a" in row and "0.065" not in row  # a radius tried, not one certified

    refused = {"weights": dict(alone, model=dict(alone["model"], weights_sha256="00" * 32)),
               "model configuration": dict(alone, model=dict(alone["model"], config={**alone["model"]["config"], "eps_pd": 0.05})),
               "X": dict(alone, system=dict(alone["system"], x_ub=[0.7 * b for b in alone["system"]["x_ub"]]))}
    for what, other in refused.items():
        with pytest.raises(InputError, match=f"its {what} differ"):
            report.render_report(read(formula), None, beside=beside(other))
    with pytest.raises(InputError, match="own certificate"):
        report.render_html(read(formula), {}, beside(formula))
    with pytest.raises(InputError, match="given twice"):
        report.render_html(read(formula), {}, beside(alone) * 2)
    spent = term(inconclusive, "level", value=0.5, kind="lower_bound")  # the budget spent, a region proven so far
    row = text_of(report.render_html(read(formula), {}, beside(spent)).split("stated L_f alone")[1].split("</tr>")[0])
    assert "0.065 exact" in row
    with pytest.raises(InputError, match="must have a local_data check"):
        report.render_html(read(real), {}, beside(alone))


def test_bundled_reports_show_the_data_only_share_beside_the_formulas():
    """Each bundled system with a data-only certificate: its report and the data-only report each
    show both local_data shares (lower bounds, rounded down) as their certificates record them."""
    reports = Path(__file__).resolve().parents[2] / "reports"
    folders = sorted(path.parent for path in reports.glob("*/data_only/certificate.json"))
    assert {folder.parent.name for folder in folders} >= {"vanderpol", "pendulum", "bicycle"}
    for folder in folders:
        shares = {}
        for where in (folder.parent, folder):
            check = Certificate.read(where / "certificate.json", claim_of=registry.claim_of).checks["local_data"]
            term = check.terms["certified_area_fraction_lower"]
            shares[where] = (report.said(term.value, term.kind, percent=True), check.details["bound"])
        for where, link in ((folder.parent, "data_only/report.html"), (folder, "../report.html")):
            page = (where / "report.html").read_text()
            section = page.split('id="local-data-beside"')[1].split("</table>")[0]
            table = text_of(section)
            for share, basis in shares.values():
                assert f"{share} lower bound" in table and html.unescape(basis) in table, (where, share)
            assert f'href="{link}"' in section  # the other's report, known by its certificate's fingerprint


def regeneration_script():
    """scripts/regenerate_reports.py as a module."""
    import importlib.util

    script = Path(__file__).resolve().parents[2] / "scripts" / "regenerate_reports.py"
    spec = importlib.util.spec_from_file_location("regenerate_reports", script)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_regeneration_script_writes_the_index(certificate, tmp_path, capsys):
    module = regeneration_script()
    (tmp_path / "pendulum").mkdir()
    write_certificate(tmp_path / "pendulum" / "certificate.json", certificate)
    (tmp_path / "index.html").write_text("someone's page")
    assert module.main(["--index-only", "--out", str(tmp_path)]) == 2
    assert (tmp_path / "index.html").read_text() == "someone's page"
    assert module.main(["--index-only", "--out", str(tmp_path), "--force"]) == 0
    page = (tmp_path / "index.html").read_text()
    assert report.INDEX_MARK in page and 'href="pendulum/report.html"' in page
    assert "vanderpol" not in re.sub(r"<span class=\"label mono\">.*?</span>", "", page).split("<tbody>")[1]
    assert module.main(["--index-only", "--out", str(tmp_path)]) == 0, "an index may replace an index"
    write_certificate(tmp_path / "pendulum" / "certificate.json", dict(certificate, schema_version=0))
    assert module.main(["--index-only", "--out", str(tmp_path)]) == 2
    assert "schema version 0" in capsys.readouterr().err


def test_regeneration_script_rerenders_each_report_once_and_verifies_nothing(tmp_path, monkeypatch):
    """--reports-only renders every report of a system from its files, once each: the trained
    model's alone, the refined and the data-only models' each with the other's local_data beside;
    a trained-only system's single report; never coils-verify, never a training."""
    module = regeneration_script()
    commands = []
    monkeypatch.setattr(module, "_run", lambda command, log=None: commands.append(command) or 0)
    monkeypatch.setattr(module, "write_index", lambda *args, **kwargs: None)
    for folder in ("vanderpol", "vanderpol/data_only", "cartpole"):
        (tmp_path / folder).mkdir(parents=True)
        write_certificate(tmp_path / folder / "certificate.json", {"checks": {"local_data": {}}})
    assert module.main(["--reports-only", "--systems", "vanderpol", "cartpole", "--out", str(tmp_path)]) == 0
    assert all(command[1:3] == ["-m", "verify.report"] for command in commands)
    rendered = [(Path(command[command.index("-o") + 1]).relative_to(tmp_path).as_posix(),
                 "--beside" in command) for command in commands]
    assert sorted(rendered) == [("cartpole/report.html", False), ("vanderpol/data_only/report.html", True),
                                ("vanderpol/report.html", True), ("vanderpol/trained/report.html", False)]


def test_index_shows_each_refined_system_before_and_after(certificate):
    from verify.report._figures import refinement_figure, svg_text

    real = json.loads((DATA / "vanderpol_certificate.json").read_text())
    model = coils.CoILSModel(coils.get_system("vanderpol"), coils.ModelConfig(hidden_f=(4,), hidden_u=(4,), hidden_v=(4,)))
    figure = svg_text(refinement_figure((Certificate.from_json(certificate, claim_of=registry.claim_of), model), (Certificate.from_json(real, claim_of=registry.claim_of), model),
                                        grid=21), "refinement_vanderpol")
    page = render_index([
        {"name": "vanderpol", "certificate": real, "report": "vanderpol/report.html",
         "before": {"certificate": certificate, "report": "vanderpol/trained/report.html"},
         "refinement": {"rounds": 3, "samples added": 60000}, "figure": figure},
        {"name": "pendulum", "certificate": certificate, "report": "pendulum/report.html"},
    ])
    after_part = page.split('id="refinement"')[1]
    assert 'href="vanderpol/trained/report.html"' in after_part and 'href="vanderpol/report.html"' in after_part
    assert "refinement-vanderpol" in after_part and "refinement-pendulum" not in after_part
    assert "samples added 60000" in text_of(after_part) and "<svg" in after_part
    assert "trained:" in after_part and "refined:" in after_part  # the figure's panel titles
    with pytest.raises(ValueError, match="not a plain inline SVG"):
        render_index([{"name": "v", "certificate": real, "report": "r.html",
                              "before": {"certificate": real, "report": "t.html"},
                              "figure": '<svg><script>alert(1)</script></svg>'}])


def test_the_planar_basin_drawn_is_the_certificates_simulated_basin():
    """The figures' simulated basin is the grid check's (``simulated_basin``: the same starts, the
    same time, the same radius of 0.1 x half-width of X), not another definition beside the
    certificate's ``simulated_basin_fraction``. After 1.5 s the trained Van der Pol loop has
    trajectories between the excluded ball and that radius, so another radius draws another basin."""
    from verify.checks._grid import BASIN_RADIUS_FRACTION, simulated_basin
    from verify.report._figures import FigureInputs

    checkpoint = coils.load_checkpoint(Path(__file__).parents[2] / "reports" / "vanderpol" / "trained" / "model.pt")
    system, model64 = checkpoint.model.system, checkpoint.model.double().eval()
    k, t_final = 9, 1.5
    document = Certificate.from_json(hand_made_certificate(), claim_of=registry.claim_of)
    drawn = FigureInputs(document, model64, system, 15, k, t_final, 0, 1.0).basin[2]
    _, expected = simulated_basin(model64, system, BASIN_RADIUS_FRACTION * system.half_width, k=k, t_final=t_final)
    assert (drawn == expected.reshape(k, k)).all()
    _, within_the_ball = simulated_basin(model64, system, coils.closed_loop.EXCLUDED_FRACTION * system.half_width, k=k,
                                         t_final=t_final)
    assert within_the_ball.sum() < expected.sum()  # the radius matters here: the test can tell them apart
