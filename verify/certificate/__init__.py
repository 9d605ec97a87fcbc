"""The certificate: typed results, the frozen :class:`Certificate`, its schema and its numbers."""
from verify.certificate._certificate import (
    SCHEMA_VERSION as SCHEMA_VERSION,
    Certificate as Certificate,
    attachment_path as attachment_path,
    checks_from_json as checks_from_json,
    CertificateError as CertificateError,
    guard_certificate_path as guard_certificate_path,
    is_certificate_file as is_certificate_file,
    stale_attachments as stale_attachments,
    system_record as system_record,
    validate as validate,
)
from verify.certificate._claim import (
    ClaimAttractor as ClaimAttractor,
    ClaimLevel as ClaimLevel,
    ClaimRegion as ClaimRegion,
    StabilityClaim as StabilityClaim,
    stability_claim as stability_claim,
)
from verify.certificate._numbers import (
    full as full,
    json_safe as json_safe,
    number as number,
    said as said,
    sentence as sentence,
    show as show,
)
from verify.certificate._result import (
    KINDS as KINDS,
    STATUSES as STATUSES,
    Check as Check,
    ExitCode as ExitCode,
    Term as Term,
    Verdict as Verdict,
    combine_status as combine_status,
)
