"""The machine-readable certificate (DESIGN section 7) and the exit code derived from it.

``certificate.json`` is the source of truth: the HTML report is rendered from it. Timings are
kept apart under ``timings`` so that the same inputs and settings give the same certificate,
timings aside.
"""
from __future__ import annotations

import hashlib
import json
import math
from pathlib import Path
from typing import Any, Mapping, Sequence

from coils.systems import System
from verify.certificate._result import Check, combine_status

SCHEMA_VERSION = 1
EXIT_CODES = {"pass": 0, "fail": 1, "inconclusive": 3}
EXIT_USAGE = 2
#: The term of each region check that gives the share of X it certifies.
AREA_TERMS = {"grid": "certified_area_fraction", "local_data": "decrease_area_fraction"}


def file_sha256(path: str | Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def system_record(system: System) -> dict[str, Any]:
    """Name, exact formula, parameters and domain of the system the certificate is about."""
    return {"name": system.name, "formula": system.formula, "parameters": dict(system.params),
            "x_lb": list(system.x_lb), "x_ub": list(system.x_ub), "u_lim": list(system.u_lim),
            "state_names": list(system.state_names), "spec": dict(system.spec),
            "sound_bounds_of_f": system.has_component_form,
            "stated_lipschitz_bound": system.lipschitz_bound}


def verdict(checks: Mapping[str, Check], required: Sequence[str]) -> str:
    """pass only if every required check passed; a fail outranks an inconclusive."""
    return combine_status([checks[name].status for name in required])


def build_certificate(*, system: System, model: Mapping[str, Any], dataset: Mapping[str, Any],
                      checks: Mapping[str, Check], required: Sequence[str],
                      settings: Mapping[str, Any], versions: Mapping[str, str],
                      timings: Mapping[str, float]) -> dict[str, Any]:
    """Assemble the certificate dict (JSON-serialisable, keys in a fixed order)."""
    return {
        "schema_version": SCHEMA_VERSION,
        "verdict": verdict(checks, required),
        "required": list(required),
        "system": system_record(system),
        "model": dict(model),
        "dataset": dict(dataset),
        "checks": {name: check.to_json() for name, check in checks.items()},
        "settings": dict(settings),
        "versions": dict(versions),
        "timings": {k: round(v, 3) for k, v in {**timings, **{f"check.{n}": c.seconds for n, c in checks.items()}}.items()},
    }


def json_safe(value: Any) -> Any:
    """Non-finite floats as the strings "inf", "-inf", "nan" (JSON has no such numbers)."""
    if isinstance(value, Mapping):
        return {str(k): json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_safe(v) for v in value]
    if isinstance(value, float) and not math.isfinite(value):
        return "nan" if math.isnan(value) else ("inf" if value > 0 else "-inf")
    return value


def write_certificate(path: str | Path, certificate: Mapping[str, Any]) -> None:
    Path(path).write_text(json.dumps(json_safe(certificate), indent=2, allow_nan=False) + "\n")


def read_certificate(path: str | Path) -> dict[str, Any]:
    """Read a certificate and refuse other schema versions (ValueError with one line)."""
    try:
        certificate = json.loads(Path(path).read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ValueError(f"cannot read certificate {path}: {exc}") from None
    if not isinstance(certificate, dict) or certificate.get("schema_version") != SCHEMA_VERSION:
        found = certificate.get("schema_version") if isinstance(certificate, dict) else None
        raise ValueError(f"{path} has certificate schema version {found}, this toolkit reads {SCHEMA_VERSION}")
    return certificate
