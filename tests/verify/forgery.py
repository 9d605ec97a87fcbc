"""Certificates edited by hand for tests: after editing a document's checks, :func:`consistent`
recomputes its verdict, its exit code and thresholds' outcome, and its stability claim, so that
it reads as a certificate (and only the edit is what a test exercises)."""
from __future__ import annotations

from verify import checks as registry
from verify.certificate import Certificate, checks_from_json


def consistent(document: dict) -> dict:
    """``document`` with the verdict, exit code, thresholds and claim that its (edited) checks give."""
    checks = checks_from_json(document)
    claim = registry.claim_of(checks)
    asked = {k: document["thresholds"][k] for k in ("require_claim", "min_area", "accept_assumptions")}
    written = Certificate(required=tuple(document["required"]), system=document["system"], model=document["model"],
                          dataset=document["dataset"], checks=checks, settings=document["settings"], versions={},
                          thresholds=asked, claim=claim).to_json()
    for key in ("verdict", "exit_code", "thresholds", "claim"):
        document[key] = written[key]
    return document
