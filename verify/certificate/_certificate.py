"""The machine-readable certificate (docs/design.md section 7), typed.

``certificate.json`` is the source of truth: the HTML report is rendered from it. A
:class:`Certificate` is frozen; :meth:`Certificate.to_json` gives the JSON document (keys in a
fixed order, non-finite numbers as the strings ``"inf"``, ``"-inf"``, ``"nan"``) and
:meth:`Certificate.from_json` reads one back, validated against ``schema.json`` and checked for
consistency (every required check present, the verdict the one its required checks and its
thresholds give, the stability claim the one its checks give: ``claim_of``, the caller's, which
knows the region checks' definitions; this package imports no check).
The thresholds a run was asked to meet (``--require-claim``, ``--min-area``,
``--accept-assumptions``, and the required checks) are recorded under ``thresholds`` with their
outcome, and the exit code they give under ``exit_code``: a pass of the required checks whose
claim is below a threshold has the verdict ``fail`` (``thresholds.verdict_of_checks`` keeps
``pass``) and the exit code 1, as ``coils-verify`` exits.
What may differ between two runs of the same inputs and settings is kept apart under
``timings``: the wall-clock seconds, and (``timings.versions``) the library versions the run used;
the same inputs and settings give the same certificate, timings aside, on any machine and with
any supported library version.
"""
from __future__ import annotations

import json
import os
import re
from dataclasses import dataclass, field, replace
from functools import lru_cache
from pathlib import Path
from types import MappingProxyType
from typing import Any, Callable, Mapping, Sequence

import jsonschema

from coils.errors import InputError
from coils.files import guard_output, write_atomic, write_text_atomic
from coils.systems import System, label_noise_record
from verify.certificate._claim import ClaimLevel, StabilityClaim
from verify.certificate._numbers import json_safe, number, said
from verify.certificate._result import Check, ExitCode, Term, Verdict, combine_status

SCHEMA_VERSION = 5
_SCHEMA_FILE = Path(__file__).with_name("schema.json")


class CertificateError(ValueError):
    """A document that is not a valid certificate of this toolkit's schema version (one line)."""


@lru_cache(maxsize=1)
def _validator() -> jsonschema.Draft202012Validator:
    return jsonschema.Draft202012Validator(json.loads(_SCHEMA_FILE.read_text()))


def validate(document: Any) -> None:
    """Raise :class:`CertificateError` unless ``document`` is a certificate of this schema version."""
    found = document.get("schema_version") if isinstance(document, Mapping) else None
    if found != SCHEMA_VERSION:
        raise CertificateError(f"certificate schema version {found} is not supported: this toolkit reads version "
                               f"{SCHEMA_VERSION}; re-run coils-verify to make a new certificate")
    error = jsonschema.exceptions.best_match(_validator().iter_errors(document))
    if error is not None:
        where = "/".join(str(part) for part in error.absolute_path) or "the top level"
        raise CertificateError(f"not a valid certificate: at {where}: {error.message}")
    missing = [name for name in document["required"] if name not in document["checks"]]
    if missing:
        raise CertificateError(f"not a valid certificate: required checks without a result: {', '.join(missing)}")
    expected = combine_status(document["checks"][name]["status"] for name in document["required"])
    thresholds = document["thresholds"]
    of_checks = thresholds["verdict_of_checks"]
    if of_checks != expected.value or document["verdict"] not in (of_checks, Verdict.FAIL.value):
        raise CertificateError(f"not a valid certificate: verdict {document['verdict']!r} is not the one its "
                               f"required checks give ({expected.value!r})")
    if thresholds["required_checks"] != document["required"]:
        raise CertificateError("not a valid certificate: thresholds.required_checks is not its required checks")


#: what a run may be asked to meet beyond its required checks (``coils-verify``'s options), unset
NO_THRESHOLDS: Mapping[str, Any] = MappingProxyType({"require_claim": None, "min_area": None,
                                                     "accept_assumptions": False})


def _thresholds(asked: Mapping[str, Any]) -> dict[str, Any]:
    """``asked`` (a subset of :data:`NO_THRESHOLDS`' keys) completed and checked."""
    unknown = set(asked) - set(NO_THRESHOLDS)
    if unknown:
        raise CertificateError(f"unknown thresholds: {', '.join(sorted(unknown))}")
    found = {**NO_THRESHOLDS, **{k: v for k, v in asked.items() if v is not None}}
    if found["require_claim"] is not None:
        try:
            found["require_claim"] = ClaimLevel(found["require_claim"]).value
        except ValueError:
            raise CertificateError(f"unknown required claim {found['require_claim']!r}") from None
    if found["min_area"] is not None:
        found["min_area"] = float(found["min_area"])
        if not 0 <= found["min_area"] <= 1:
            raise CertificateError(f"min_area must lie in [0, 1], got {found['min_area']}")
    found["accept_assumptions"] = bool(found["accept_assumptions"])
    return found


def _frozen(value: Any) -> Any:
    """Nested mappings as read-only views and lists as tuples (written back as JSON arrays)."""
    if isinstance(value, Mapping):
        return MappingProxyType({k: _frozen(v) for k, v in value.items()})
    if isinstance(value, (list, tuple)):
        return tuple(_frozen(v) for v in value)
    return value


@dataclass(frozen=True)
class Certificate:
    """What was proven about one model file, as written to ``certificate.json``.

    Build one with :meth:`create` (from checks just run) or :meth:`from_json` (from a file's
    document). ``verdict`` is derived from the required checks: pass only if every one passed,
    and a fail outranks an inconclusive. ``claim`` is the strongest stability claim the checks
    prove (:func:`verify.certificate.stability_claim`), computed by the caller, who knows the
    region checks' definitions.
    """

    required: tuple[str, ...]
    system: Mapping[str, Any]
    model: Mapping[str, Any]
    dataset: Mapping[str, Any]
    checks: Mapping[str, Check]
    settings: Mapping[str, Any]
    versions: Mapping[str, str]
    claim: StabilityClaim
    timings: Mapping[str, float] = field(default_factory=dict)
    schema_version: int = SCHEMA_VERSION
    #: what the run was asked to meet beyond its required checks (:data:`NO_THRESHOLDS`' keys)
    thresholds: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not self.required or len(set(self.required)) != len(self.required):
            raise CertificateError("a certificate requires at least one check, each once")
        missing = [name for name in self.required if name not in self.checks]
        if missing:
            raise CertificateError(f"required checks without a result: {', '.join(missing)}")
        object.__setattr__(self, "required", tuple(self.required))
        object.__setattr__(self, "checks", MappingProxyType({
            name: replace(check, terms=MappingProxyType(dict(check.terms)), details=_frozen(check.details),
                          attachments=MappingProxyType(dict(check.attachments)))
            for name, check in self.checks.items()}))
        for name in ("system", "model", "dataset", "settings", "versions", "timings"):
            object.__setattr__(self, name, _frozen(dict(getattr(self, name))))
        object.__setattr__(self, "thresholds", MappingProxyType(_thresholds(self.thresholds)))

    # --- construction -------------------------------------------------------------------------
    @classmethod
    def create(cls, *, system: System, model: Mapping[str, Any], dataset: Mapping[str, Any],
               checks: Mapping[str, Check], required: Sequence[str], settings: Mapping[str, Any],
               versions: Mapping[str, str], timings: Mapping[str, float],
               claim_of: Callable[[Mapping[str, Check]], StabilityClaim],
               trained_on: Mapping[str, Any] | None = None) -> "Certificate":
        """The certificate of checks just run (each check's seconds go to ``timings``), with the
        stability claim ``claim_of(checks)`` (as in :meth:`from_json`); ``trained_on``
        (``matches_model``, ``differs_from_model``, ``model_spec``): how ``system`` compares with
        the one the model was trained on, added to the system record."""
        timings = {k: round(v, 3) for k, v in {**timings, **{f"check.{n}": c.seconds for n, c in checks.items()}}.items()}
        return cls(required=tuple(required), system={**system_record(system), **(trained_on or {})}, model=model,
                   dataset=dataset, checks=checks, settings=settings, versions=versions, claim=claim_of(checks),
                   timings=timings)

    @classmethod
    def from_json(cls, document: Any, *, claim_of: Callable[[Mapping[str, Check]], StabilityClaim]) -> "Certificate":
        """A certificate from its JSON document (raises :class:`CertificateError`, one line).

        ``claim_of(checks)`` gives the stability claim of its checks (``verify.checks.claim_of``,
        from the registered checks): a document that records another claim is refused.
        """
        validate(document)
        timings = dict(document["timings"])
        versions = timings.pop("versions")
        checks = checks_from_json(document)
        claim = claim_of(checks)
        given = claim.to_json()
        if given != document["claim"]:
            differ = [key for key in given if given[key] != document["claim"].get(key)] or ["fields"]
            raise CertificateError(f"not a valid certificate: its claim {document['claim'].get('level')!r} is not the "
                                   f"one its checks give ({claim.level.value!r}; they differ in: {', '.join(differ)})")
        asked = {k: v for k, v in document["thresholds"].items() if k in NO_THRESHOLDS}
        certificate = cls(required=tuple(document["required"]), system=document["system"], model=document["model"],
                          dataset=document["dataset"], checks=checks, settings=document["settings"],
                          versions=versions, claim=claim, timings=timings, thresholds=asked)
        if certificate.verdict.value != document["verdict"]:
            raise CertificateError(f"not a valid certificate: verdict {document['verdict']!r} is not the one its "
                                   f"required checks and thresholds give ({certificate.verdict.value!r})")
        written = certificate.to_json()
        for key in ("exit_code", "thresholds"):
            if document[key] != written[key]:
                raise CertificateError(f"not a valid certificate: its {key} is not the one its checks and "
                                       "thresholds give")
        return certificate

    def with_thresholds(self, *, min_area: float | None = None, require_claim: ClaimLevel | str | None = None,
                        accept_assumptions: bool = False) -> "Certificate":
        """This certificate with the thresholds a run was asked to meet (they decide
        :meth:`exit_code` and, where one is not met, make the verdict ``fail``)."""
        return replace(self, thresholds={"min_area": min_area, "require_claim": require_claim,
                                         "accept_assumptions": accept_assumptions})

    @classmethod
    def read(cls, path: str | Path, *, claim_of: Callable[[Mapping[str, Check]], StabilityClaim]) -> "Certificate":
        """Read ``certificate.json`` (raises :class:`InputError`, one line); ``claim_of`` as in
        :meth:`from_json`."""
        try:
            document = json.loads(Path(path).read_text(encoding="utf-8"))
        except OSError as exc:
            raise InputError(f"cannot read certificate {path}: {exc.strerror or exc}") from None
        except (UnicodeDecodeError, json.JSONDecodeError):
            raise InputError(f"{path} is not a certificate JSON file (expected the certificate .json that "
                             "coils-verify writes)") from None
        try:
            return cls.from_json(document, claim_of=claim_of)
        except CertificateError as exc:
            raise InputError(f"{path}: {exc}") from None

    # --- reading --------------------------------------------------------------------------------
    @property
    def verdict_of_checks(self) -> Verdict:
        """The worst status of the required checks."""
        return combine_status(self.checks[name].status for name in self.required)

    @property
    def verdict(self) -> Verdict:
        """:attr:`verdict_of_checks`, or ``fail`` where a threshold is not met (exit code 1)."""
        return Verdict.FAIL if self.exit_code() == ExitCode.FAIL else self.verdict_of_checks

    def _asked(self, accept_assumptions: bool | None, min_area: float | None,
               require_claim: ClaimLevel | str | None) -> dict[str, Any]:
        given = {"accept_assumptions": accept_assumptions, "min_area": min_area, "require_claim": require_claim}
        return _thresholds({**self.thresholds, **{k: v for k, v in given.items() if v is not None}})

    def gate(self, min_area: float | None = None, require_claim: ClaimLevel | str | None = None) -> list[str]:
        """Why a passed verdict must still not exit 0 under CI's thresholds (empty: none): the
        claim below ``require_claim``, or its certified share of X (the lower bound) below
        ``min_area``; each argument left None is the recorded threshold."""
        asked = self._asked(None, min_area, require_claim)
        min_area, require_claim = asked["min_area"], asked["require_claim"]
        claim, reasons = self.claim, []
        if require_claim is not None and not claim.meets(require_claim):
            reasons.append(f"the claim is {claim.level.headline}{' (under assumptions)' if claim.under_assumptions else ''}"
                           f", below the required {ClaimLevel(require_claim).headline}")
        lower = claim.area_fraction_lower or 0.0
        if min_area is not None and not lower >= min_area:
            reasons.append(f"the certified share of X is at least {said(lower, 'lower_bound', percent=True)} "
                           f"(lower bound), below the required {said(min_area, 'exact', percent=True)}")
        return reasons

    def exit_code(self, accept_assumptions: bool | None = None, min_area: float | None = None,
                  require_claim: ClaimLevel | str | None = None) -> ExitCode:
        """:meth:`ExitCode.of` the verdict of the checks; a pass that fails :meth:`gate` exits 1.
        Each argument left None is the recorded threshold (:attr:`thresholds`)."""
        asked = self._asked(accept_assumptions, min_area, require_claim)
        code = ExitCode.of(self.verdict_of_checks, asked["accept_assumptions"])
        return (ExitCode.FAIL if code == ExitCode.PASS and self.gate(asked["min_area"], asked["require_claim"])
                else code)

    def thresholds_record(self) -> dict[str, Any]:
        """The ``thresholds`` section: what was asked, the verdict of the checks, what is not met."""
        unmet = self.gate()
        return {"required_checks": list(self.required), **self.thresholds,
                "verdict_of_checks": self.verdict_of_checks.value, "met": not unmet, "unmet": unmet}

    def term(self, check: str, name: str) -> Term | None:
        """Term ``name`` of ``check``, or None where that check did not run or has no such term."""
        result = self.checks.get(check)
        return None if result is None else result.terms.get(name)

    def value(self, check: str, name: str) -> float | None:
        """The value of :meth:`term` (None where it is missing or has no value)."""
        term = self.term(check, name)
        return None if term is None else term.value

    # --- writing --------------------------------------------------------------------------------
    def to_json(self) -> dict[str, Any]:
        """The JSON document (JSON-safe, keys in a fixed order)."""
        return json_safe({
            "schema_version": self.schema_version,
            "verdict": self.verdict.value,
            "exit_code": int(self.exit_code()),
            "claim": self.claim.to_json(),
            "required": list(self.required),
            "thresholds": self.thresholds_record(),
            "system": self.system,
            "model": self.model,
            "dataset": self.dataset,
            "checks": {name: check.to_json() for name, check in self.checks.items()},
            "settings": self.settings,
            "timings": {**self.timings, "versions": self.versions},
        })

    def dumps(self) -> str:
        return json.dumps(self.to_json(), indent=2, allow_nan=False) + "\n"

    def paths_relative_to(self, folder: str | Path) -> "Certificate":
        """This certificate with the absolute path of a user's system file (``system.spec.path``,
        and ``system.model_spec.path``) made relative to ``folder``: a certificate never names
        this machine's folders."""
        system = dict(self.system)
        for key in ("spec", "model_spec"):
            spec = system.get(key)
            if isinstance(spec, Mapping) and spec.get("kind") == "file" and os.path.isabs(str(spec.get("path", ""))):
                system[key] = {**spec, "path": os.path.relpath(str(spec["path"]), Path(folder).resolve())}
        return replace(self, system=system)

    def write(self, path: str | Path, force: bool = False, reserved: Sequence[str | Path] = ()) -> Path:
        """Write atomically to ``path``, never over a file that is not a certificate (unless
        ``force``), and each check's attachments beside it (:func:`attachment_path`); then remove
        the proof files of a certificate it replaces that this one does not have
        (:func:`stale_attachments`). A user's system file is named relative to the
        certificate's folder (:meth:`paths_relative_to`)."""
        path = guard_certificate_path(path, force, reserved)
        attachments = {guard_output(attachment_path(path, check.name, suffix), f"{check.name} {suffix} file",
                                    lambda existing: existing.suffix == Path(suffix).suffix, force=force): data
                       for check in self.checks.values() for suffix, data in check.attachments.items()}
        stale = stale_attachments(path, self)
        for target, data in attachments.items():
            write_atomic(target, lambda handle, data=data: handle.write(data))
        write_text_atomic(path, self.paths_relative_to(path.parent).dumps())
        for old in stale:
            old.unlink(missing_ok=True)
        return path


def checks_from_json(document: Mapping[str, Any]) -> dict[str, Check]:
    """The checks of a certificate's JSON document (not validated), their seconds from its timings."""
    timings = document.get("timings") or {}
    return {name: Check(name, check["status"], {t: Term(number(term["value"]), term["kind"], term["method"])
                                                for t, term in check["terms"].items()},
                        check["summary"], check["details"], timings.get(f"check.{name}", 0.0))
            for name, check in document["checks"].items()}


def attachment_path(certificate_path: str | Path, check: str, suffix: str) -> Path:
    """Where a check's attachment lives: beside the certificate, ``NAME.CHECK.SUFFIX`` for the
    certificate ``NAME.json`` (``certificate.grid.proof.npy`` beside ``certificate.json``)."""
    path = Path(certificate_path)
    return path.with_name(f"{path.stem}.{check}.{suffix}")


def stale_attachments(certificate_path: str | Path, certificate: "Certificate") -> list[Path]:
    """The proof files beside ``certificate_path`` (``NAME.CHECK.proof.*`` for ``NAME.json``)
    that ``certificate`` does not write: those of a certificate it replaces, which would
    otherwise be taken for its own."""
    path = Path(certificate_path)
    pattern = re.compile(rf"{re.escape(path.stem)}\.([A-Za-z0-9_]+)\.proof\..+")

    def stale(found: Path) -> bool:
        match = pattern.fullmatch(found.name)
        if match is None or not found.is_file():
            return False
        check = certificate.checks.get(match.group(1))
        if check is None:
            return True
        if check.attachments:  # written with this certificate: any other suffix is an old one
            return found.name not in {attachment_path(path, check.name, suffix).name for suffix in check.attachments}
        return "proof" not in check.details  # a certificate read back names its proof but does not hold it

    return sorted(found for found in path.parent.iterdir() if stale(found))


def is_certificate_file(path: Path) -> bool:
    """Whether ``path`` holds a JSON document that names a certificate schema version."""
    try:
        document = json.loads(Path(path).read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError):
        return False
    return isinstance(document, dict) and "schema_version" in document


def guard_certificate_path(path: str | Path, force: bool = False, reserved: Sequence[str | Path] = ()) -> Path:
    """:func:`coils.files.guard_output` for a certificate."""
    return guard_output(path, "certificate", is_certificate_file, force=force, reserved=reserved)


def system_record(system: System) -> dict[str, Any]:
    """Name, exact formula, parameters and domain of the system the certificate is about, and
    what its user states (a stated ``label_noise`` only where there is one)."""
    noise = label_noise_record(system)
    stated_noise = {} if noise is None else {"stated_label_noise": noise}
    return {"name": system.name, "formula": system.formula, "parameters": dict(system.params),
            "x_lb": list(system.x_lb), "x_ub": list(system.x_ub), "u_lim": list(system.u_lim),
            "state_names": list(system.state_names), "spec": dict(system.spec),
            "sound_bounds_of_f": system.has_component_form,
            "stated_lipschitz_bound": system.lipschitz_bound,
            "stated_local_lipschitz": system.local_lipschitz is not None, **stated_noise}
