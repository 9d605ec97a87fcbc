"""Certificates edited by hand for tests: after editing a document's checks, :func:`consistent`
recomputes its verdict and its stability claim, so that it reads as a certificate (and only the
edit is what a test exercises)."""
from __future__ import annotations

from verify import checks as registry
from verify.certificate import checks_from_json, combine_status


def consistent(document: dict) -> dict:
    """``document`` with the verdict and claim that its (edited) checks give."""
    checks = checks_from_json(document)
    document["verdict"] = combine_status(checks[name].status for name in document["required"]).value
    document["claim"] = registry.claim_of(checks).to_json()
    return document
