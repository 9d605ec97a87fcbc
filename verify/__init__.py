"""Certification of trained CoILS models: sound bounds, registered checks, a typed certificate, a report.

The public API::

    import verify
    certificate = verify.certify(model, "vanderpol", data)     # a Certificate
    certificate.verdict, certificate.term("grid", "level")
    html = verify.render_report(certificate, model)

``coils-verify`` is a thin shell over :func:`certify_file` and :func:`verify.report.report_from_model_file`. The
subpackages: :mod:`verify.arithmetic` (intervals, jets, the PSD test, partitions, float64
copies of the networks), :mod:`verify.bounds` (LipSDP, domain Lipschitz bounds, enclosures,
data terms, Theorem 2's condition, cells), :mod:`verify.checks` (one module per check and the
registry), :mod:`verify.certificate`, :mod:`verify.report`, :mod:`verify.commands`.
"""
from verify._certify import certify as certify, certify_file as certify_file
from verify._settings import VerifySettings as VerifySettings
from verify.certificate import (
    Certificate as Certificate,
    CertificateError as CertificateError,
    Check as Check,
    ClaimLevel as ClaimLevel,
    ExitCode as ExitCode,
    Term as Term,
    Verdict as Verdict,
)
from verify.checks import (
    CheckContext as CheckContext,
    CheckDefinition as CheckDefinition,
    register as register,
    registered as registered,
)

#: The report's API, imported on first use (it imports matplotlib, about a second that a
#: coils-verify run without a report does not spend).
_REPORT_API = ("render_html", "render_report", "write_report")


def __getattr__(name: str):
    if name in _REPORT_API:
        from verify import report

        return getattr(report, name)
    raise AttributeError(f"module 'verify' has no attribute {name!r}")
