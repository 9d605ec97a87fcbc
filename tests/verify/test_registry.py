"""A check is one registered unit: a toy check added through the registry (and, for its index
column, the report's presentation table) runs, serialises and renders, and nothing else names it;
a definition whose cross-references name nothing is refused."""
from __future__ import annotations

import json
from dataclasses import replace

import pytest
import torch

import coils
import verify
from verify import checks as registry
from verify.certificate import Certificate, Check, Term
from verify.checks import CheckDefinition, Claims, Region, register, unregister
from verify.report import _presentation
from verify.report._presentation import IndexColumn, Presentation


def _run(context) -> Check:
    with torch.no_grad():
        value = float(context.model64.V(torch.zeros(1, context.system.state_dim, dtype=torch.float64))[0])
    return Check("toy", "pass" if value == 0.0 else "fail", {"v0": Term(value, "exact", "V at the origin")},
                 "V vanishes at the origin")


TOY = CheckDefinition(name="toy", title="Toy check of the registry", run=_run, terms={"v0": "V(0), a toy term"},
                      claims=lambda certificate, check: Claims(proven=("The toy check holds.",)))
TOY_PRESENTATION = Presentation(index_columns=(IndexColumn("toy_v0", "toy V(0)", "v0", "toy V(0): V at the origin."),))


def test_a_toy_check_runs_serialises_and_renders_through_the_registry(monkeypatch):
    monkeypatch.setitem(_presentation.PRESENTATIONS, "toy", TOY_PRESENTATION)
    torch.manual_seed(0)
    model = coils.CoILSModel(coils.get_system("vanderpol"),
                             coils.ModelConfig(hidden_f=(4,), hidden_u=(4,), hidden_v=(4,)))
    register(TOY)
    try:
        assert "toy" in verify.checks.names()
        certificate = verify.certify(model, checks=["toy"])
        assert certificate.verdict == "pass" and certificate.value("toy", "v0") == 0.0
        again = Certificate.from_json(json.loads(certificate.dumps()), claim_of=registry.claim_of)
        assert again.to_json() == certificate.to_json()
        page = verify.render_html(again)
        assert "Toy check of the registry" in page and "V(0), a toy term" in page and "The toy check holds." in page
        index = verify.report.render_index([{"name": "vanderpol", "certificate": again, "report": "r.html"}])
        assert "toy V(0)" in index
    finally:
        unregister("toy")
    assert "toy" not in verify.checks.names()


def test_a_certificate_whose_verdict_disagrees_with_its_checks_is_refused():
    torch.manual_seed(0)
    model = coils.CoILSModel(coils.get_system("vanderpol"),
                             coils.ModelConfig(hidden_f=(4,), hidden_u=(4,), hidden_v=(4,)))
    document = verify.certify(model, checks=["model"], settings=verify.VerifySettings(samples=50)).to_json()
    forged = dict(document, verdict="pass" if document["verdict"] != "pass" else "fail")
    try:
        Certificate.from_json(forged, claim_of=registry.claim_of)
    except verify.CertificateError as error:
        assert "verdict" in str(error)
    else:
        raise AssertionError("a forged verdict was accepted")


def test_every_presentation_is_of_a_registered_check_and_names_its_terms():
    for name in _presentation.PRESENTATIONS:
        assert registry.definition(name) is not None
        _presentation.presentation(name)  # raises where an index column names an unknown term


def test_a_region_naming_an_unknown_term_is_refused():
    bad = replace(TOY, region=Region(level_term="v0", area_term="area"))
    with pytest.raises(ValueError, match="region names terms it does not report: area, "
                                         "certified_area_fraction_lower, excluded_radius"):
        register(bad)
    assert "toy" not in registry.names()


def test_an_index_column_naming_an_unknown_term_is_refused(monkeypatch):
    monkeypatch.setitem(_presentation.PRESENTATIONS, "toy", Presentation(
        index_columns=(IndexColumn("toy_w", "toy W", "w"),)))
    register(TOY)
    try:
        with pytest.raises(ValueError, match="index columns of check 'toy' name terms it does not report: w"):
            _presentation.presentation("toy")
    finally:
        unregister("toy")


def test_converges_from_must_name_a_registered_region_check():
    register(replace(TOY, converges_from="nowhere"))
    try:
        with pytest.raises(ValueError, match="converges_from names no registered region check: toy -> nowhere"):
            registry.claim_of({})
    finally:
        unregister("toy")
    assert registry.claim_regions()[0].converged_by == ("stability",)  # grid, upgraded by the stability check


def test_converges_from_may_name_a_check_registered_later():
    terms = {"level": "l", "area": "a", "certified_area_fraction_lower": "a-", "excluded_radius": "r"}
    register(replace(TOY, converges_from="toy_region"))
    register(replace(TOY, name="toy_region", terms=terms, region=Region(level_term="level", area_term="area")))
    try:
        assert registry.claim_regions()[-1].converged_by == ("toy",)
    finally:
        unregister("toy")
        unregister("toy_region")
