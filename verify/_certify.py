"""Certification of a model: inputs, the registered checks, the certificate.

:func:`certify` works on a model in memory; :func:`certify_file` on a model file (the dataset
it records, its SHA-256), and is what ``coils-verify`` runs. Both run every registered check
that was asked for (:mod:`verify.checks`), on a Dask cluster where there is more than one worker
(:mod:`verify._cluster`), and return a :class:`~verify.certificate.Certificate` with the checks
in registration order.
"""
from __future__ import annotations

import contextlib
import os
import sys
import time
from dataclasses import asdict
from pathlib import Path
from typing import Any, Mapping, Sequence

from tqdm import tqdm

import coils
from coils.checkpoint import (Checkpoint, library_versions, load_checkpoint, model_from_payload, model_payload,
                              system_differences)
from coils.data import Dataset, load_dataset, recorded_dataset, validate
from coils.errors import InputError
from coils.systems import System, get_system
from verify import _cluster
from verify import checks as registry
from verify._execution import context_for, run_checks, weights_sha256
from verify._settings import VerifySettings
from verify.certificate import Certificate, Check, system_record

def resolve_dataset(checkpoint: Checkpoint, data: str | None) -> tuple[Dataset, dict]:
    """The dataset to verify against: ``data`` if given, else the one the checkpoint records."""
    system = checkpoint.model.system
    recorded = dict(checkpoint.dataset)
    if data is not None:
        dataset = load_dataset(data, system)
        source = {"kind": "file", "path": str(data)}
    else:
        dataset, source = recorded_dataset(recorded, system, Path(checkpoint.path).resolve().parent)
    validate(dataset, system)
    matches = recorded.get("digest") == dataset.digest
    if data is None and not matches:
        raise InputError("the dataset found does not match the digest recorded in the model file")
    return dataset, {**source, "digest": dataset.digest, "n": len(dataset),
                     "recorded_digest": recorded.get("digest"), "matches_training_data": matches}


def default_workers() -> int:
    """Workers for the checks: 2 where this process may use two CPU cores, else 1."""
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    return min(2, cores)


class _Progress:
    """The run's progress bar: the check this process runs, and those running on the cluster."""

    def __init__(self, total: int, show: bool, remote: Sequence[str]) -> None:
        self.bar = tqdm(total=total, desc="coils-verify", unit="check", disable=not show, file=sys.stderr)
        self.local, self.remote = "", {name: name for name in remote}

    def stage(self, name: str) -> None:
        self.local = name
        self._show()

    def remote_stage(self, check: str, stage: str) -> None:
        """The stage a check on the cluster reported (on the client's event thread)."""
        if check in self.remote:
            self.remote[check] = stage or check
            self._show()

    def finished(self, name: str) -> None:
        self.remote.pop(name)
        self.bar.update(1)
        self._show()

    def _show(self) -> None:
        running = f"on the cluster: {', '.join(self.remote.values())}" if self.remote else ""
        self.bar.set_postfix_str(" | ".join(part for part in (self.local, running) if part))

    def close(self) -> None:
        self.bar.close()


def _checks_asked(system: System, settings: VerifySettings, checks: Sequence[str], required: Sequence[str] | None
                 ) -> tuple[float, list[str], list[str]]:
    """The radius r and the checks to run and to require, validated (InputError, one line)."""
    if not settings.time_budget > 0:
        raise InputError(f"--time-budget must be positive, got {settings.time_budget:g}")
    if not 0 < settings.excluded_fraction < 1:
        raise InputError(f"--excluded-fraction must lie in (0, 1), got {settings.excluded_fraction:g}")
    if not settings.excluded_fraction * system.half_width > 0:
        raise InputError(f"--excluded-fraction {settings.excluded_fraction:g} gives an excluded ball of radius 0 "
                         f"in this domain (half-width {system.half_width:g})")
    r = settings.r if settings.r is not None else 0.1 * system.half_width
    if not 0 < r < system.half_width:
        raise InputError(f"--r must lie in (0, {system.half_width:g}) for this domain, got {r:g}")
    checks = list(dict.fromkeys(checks))
    unknown = [name for name in checks if registry.definition(name) is None]
    if unknown:
        raise InputError(f"unknown checks: {', '.join(unknown)} (known: {', '.join(registry.names())})")
    required = list(dict.fromkeys(required or registry.stability_basis(checks, system.has_component_form) or checks))
    missing = set(required) - set(checks)
    if missing:
        raise InputError(f"required checks not run: {', '.join(sorted(missing))}")
    return r, checks, required


def default_checks(with_data: bool) -> list[str]:
    """Every registered check, less those that read data where there is none."""
    return [name for name in registry.names() if with_data or not registry.definition(name).needs_data]


def needs_data(checks: Sequence[str]) -> bool:
    """Whether any of ``checks`` reads the dataset."""
    return any(registry.definition(name).needs_data for name in checks)


def certify(model: coils.CoILSModel, system: System | str | None = None, data: Dataset | None = None, *,
            settings: VerifySettings = VerifySettings(), checks: Sequence[str] | None = None,
            required: Sequence[str] | None = None, workers: int = 1, scheduler: str | None = None,
            show_progress: bool = False) -> Certificate:
    """Certify ``model`` (in memory) against the true ``system`` and the dataset ``data``.

    Parameters
    ----------
    model : coils.CoILSModel
    system : System, str or None
        The true system (a bundled name or ``path.py:NAME``); None: the model's own.
    data : coils.Dataset or None
        Samples of the true system; read only by checks registered with ``needs_data``.
    settings : VerifySettings
    checks, required : sequences of check names or None
        Which registered checks run (default: every one, less those that need data when
        ``data`` is None) and which decide the verdict (default: those of them the stability
        claim rests on, :func:`verify.checks.stability_basis`; where there are none, all run).
    workers : int
        With 2 or more, the checks run as tasks on a LocalCluster of that many single-threaded
        worker processes (:mod:`verify._cluster`), where a fresh process rebuilds exactly this
        system; the certificate is the same for any number of workers.
    scheduler : str or None
        The address of an existing Dask scheduler to run the checks on instead (its workers need
        this toolkit installed).
    show_progress : bool
        A progress bar on stderr.

    Returns
    -------
    Certificate
        Its model record holds the SHA-256 of the weights (``weights_sha256``).

    Raises
    ------
    InputError
        Bad settings or check names, a needed dataset missing, or data that do not fit the system.
    """
    system = model.system if system is None else get_system(system)
    checks = list(checks) if checks else default_checks(data is not None)
    return _certify(model, system, data, settings, checks, required, workers, scheduler, show_progress,
                    {"path": None, "sha256": None, "weights_sha256": weights_sha256(model),
                     "config": _plain_config(model.config)}, None, time.perf_counter(), model.system)


def _certify(model: coils.CoILSModel, system: System, data: Dataset | None, settings: VerifySettings,
             checks: Sequence[str], required: Sequence[str] | None, workers: int, scheduler: str | None,
             show_progress: bool, model_record: Mapping[str, Any], dataset_record: Mapping[str, Any] | None,
             start: float, trained_on: System | Mapping[str, Any]) -> Certificate:
    deadline = time.monotonic() + settings.seconds(system.state_dim)
    r, checks, required = _checks_asked(system, settings, checks, required)
    if needs_data(checks):
        if data is None:
            raise InputError(f"the checks {', '.join(c for c in checks if registry.definition(c).needs_data)} "
                             "need data; pass a dataset")
        validate(data, system)
    else:
        data = None
    if model.system is not system:  # the same weights against another (true) system of the same shape
        model = model_from_payload(model_payload(model), system)
    timings = {"load": time.perf_counter() - start}
    remote = _cluster.remote_checks(checks, system, workers, scheduler)
    local = [name for name in checks if name not in remote]
    with contextlib.ExitStack() as stack:
        futures = {}
        client = stack.enter_context(_cluster.cluster_client(workers, scheduler)) if remote else None
        progress = _Progress(len(checks), show_progress, remote)  # after a scheduler answered (else one line)
        stack.callback(progress.close)
        if remote:
            timings["cluster_workers"] = len(client.scheduler_info().get("workers", {}))
            payload, shared = client.scatter([model_payload(model), data], broadcast=True)
            topic = f"coils-verify-{os.getpid()}-{time.monotonic_ns()}"
            _cluster.follow_stages(client, topic, progress.remote_stage)
            for priority, name in enumerate(reversed(remote)):  # the longest first
                futures[name] = client.submit(
                    _cluster.run_on_worker, payload, dict(system.spec), system_record(system),
                    model_record["weights_sha256"], shared, name, r, settings, deadline - time.monotonic(),
                    topic, priority=priority, pure=False, key=f"{topic}-{name}")
        results = run_checks(context_for(model, system, data, r, settings, deadline, progress.stage), local,
                             lambda: progress.bar.update(1))
        progress.stage("")
        for future in _cluster.as_completed(list(futures.values())):
            name = next(n for n, f in futures.items() if f is future)
            try:
                results[name] = future.result()
            except _cluster.worker_failures() as exc:
                results[name] = _cluster.lost(name, exc)
            progress.finished(name)
    results: dict[str, Check] = {name: results[name] for name in checks}
    timings["total"] = time.perf_counter() - start
    if dataset_record is None:
        dataset_record = ({"kind": "in memory", "digest": data.digest, "n": len(data)} if data is not None
                          else {"kind": "not used"})
    versions = {**library_versions(), "coils_toolkit": _toolkit_version()}
    differs = system_differences(trained_on, system)
    trained_spec = dict(trained_on.spec) if isinstance(trained_on, System) else dict(trained_on)
    return Certificate.create(system=system, model=model_record, dataset=dataset_record, checks=results,
                              required=required, settings={**_plain_config(settings), "r": r}, versions=versions,
                              timings=timings, claim_of=registry.claim_of,
                              trained_on={"matches_model": not differs, "differs_from_model": differs,
                                          "model_spec": trained_spec})


def certify_file(model_path: str | Path, *, system: str | None = None, data: str | None = None,
                 settings: VerifySettings = VerifySettings(), checks: Sequence[str] | None = None,
                 required: Sequence[str] | None = None, show_progress: bool = False,
                 workers: int | None = None, scheduler: str | None = None) -> Certificate:
    """:func:`certify` for a model file: the dataset it records (or ``data``), and its name,
    SHA-256, configurations and training metrics in the certificate.

    The model file is read once and hashed from those bytes; every process checks the same
    weights (their SHA-256 is compared on every worker). The
    recorded dataset is read only when a check asked for needs it (``data``, when given, is
    always read and validated). With ``workers = 2`` (the default where two cores are
    available), or a ``scheduler`` address, the checks run as tasks on a Dask cluster
    (:func:`certify`); every check is deterministic and single-threaded, so the certificate is
    the one a single process writes (timings aside).
    """
    start = time.perf_counter()
    checkpoint = load_checkpoint(model_path, system)
    sha256 = checkpoint.sha256  # of the very bytes the model was read from
    checks = list(checks) if checks else default_checks(True)
    if needs_data(checks) or data is not None:
        dataset, dataset_record = resolve_dataset(checkpoint, data)
    else:
        dataset, dataset_record = None, {"kind": "not used", "recorded_digest": dict(checkpoint.dataset).get("digest")}
    model = checkpoint.model
    model_record = {"path": Path(model_path).name, "sha256": sha256, "weights_sha256": weights_sha256(model),
                    "config": _plain_config(model.config),
                    "train_config": None if checkpoint.train_settings is None else dict(checkpoint.train_settings),
                    "training_metrics": {k: v for k, v in checkpoint.metrics.items() if k != "loss_history"},
                    "trained_with": dict(checkpoint.versions)}
    return _certify(model, model.system, dataset, settings, checks, required, workers or default_workers(),
                    scheduler, show_progress, model_record, dataset_record, start, checkpoint.recorded_system)


def _plain_config(config) -> dict | None:
    return None if config is None else {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(config).items()}


def _toolkit_version() -> str:
    from importlib.metadata import PackageNotFoundError, version
    try:
        return version("coils-toolkit")
    except PackageNotFoundError:
        return "source"
