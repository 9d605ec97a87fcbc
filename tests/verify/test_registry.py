"""A check is one registered unit: a toy check added through the registry alone runs, serialises
and renders, and nothing else names it."""
from __future__ import annotations

import json

import torch

import coils
import verify
from verify.certificate import Certificate, Check, Term
from verify.checks import CheckDefinition, Claims, IndexColumn, register, unregister


def _run(context) -> Check:
    with torch.no_grad():
        value = float(context.model64.V(torch.zeros(1, context.system.state_dim, dtype=torch.float64))[0])
    return Check("toy", "pass" if value == 0.0 else "fail", {"v0": Term(value, "exact", "V at the origin")},
                 "V vanishes at the origin")


TOY = CheckDefinition(name="toy", title="Toy check of the registry", run=_run, terms={"v0": "V(0), a toy term"},
                      claims=lambda certificate, check: Claims(proven=("The toy check holds.",)),
                      index_columns=(IndexColumn("toy_v0", "toy V(0)", "v0", "toy V(0): V at the origin."),))


def test_a_toy_check_runs_serialises_and_renders_through_the_registry():
    torch.manual_seed(0)
    model = coils.CoILSModel(coils.get_system("vanderpol"),
                             coils.ModelConfig(hidden_f=(4,), hidden_u=(4,), hidden_v=(4,)))
    register(TOY)
    try:
        assert "toy" in verify.checks.names()
        certificate = verify.certify(model, checks=["toy"])
        assert certificate.verdict == "pass" and certificate.value("toy", "v0") == 0.0
        again = Certificate.from_json(json.loads(certificate.dumps()))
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
        Certificate.from_json(forged)
    except verify.CertificateError as error:
        assert "verdict" in str(error)
    else:
        raise AssertionError("a forged verdict was accepted")
