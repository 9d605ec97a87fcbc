"""Orchestration of a verification run: inputs, checks, certificate (the CLI's engine)."""
from __future__ import annotations

import copy
import sys
import time
from pathlib import Path
from typing import Sequence

from tqdm import tqdm

import coils
from coils.checkpoint import Checkpoint, library_versions, load_checkpoint
from coils.data import Dataset, load_dataset, sample_dataset, validate
from coils.errors import InputError
from verify.certificate import build_certificate, file_sha256
from verify.extract import model_spec
from verify.grid_check import grid_check
from verify.local_data import local_data_check
from verify.model_checks import model_check
from verify.network_check import network_check
from verify.settings import VerifySettings
from verify.theorem2_check import theorem2_check

CHECKS = ("model", "networks", "theorem2", "grid", "local_data")


def _recorded_dataset(record: dict, system, model_dir: Path) -> tuple[Dataset, dict]:
    """The dataset a model file's record describes (relative paths are relative to the model file)."""
    kind = record.get("kind")
    if kind == "sampled":
        if not (system.has_component_form or system.torch_f is not None):
            raise InputError("the model's dataset was sampled from a system without dynamics; pass --data")
        return (sample_dataset(system, int(record["n"]), int(record["seed"])),
                {"kind": "sampled", "seed": int(record["seed"]), "regenerated": True})
    if kind == "file":
        path = model_dir / record.get("path", "")
        if not path.is_file():
            raise InputError(f"the model's dataset {path} is missing; pass --data")
        return load_dataset(path, system), {"kind": "file", "path": str(path)}
    if kind == "refined":  # coils-refine: the original data plus the samples it added
        base, base_source = _recorded_dataset(dict(record.get("base") or {}), system, model_dir)
        added, added_source = _recorded_dataset({"kind": "file", "path": record.get("added", "")}, system, model_dir)
        return base.concat(added), {"kind": "refined", "base": base_source, "added": added_source["path"]}
    raise InputError("the model file records no dataset; pass --data")


def resolve_dataset(checkpoint: Checkpoint, data: str | None) -> tuple[Dataset, dict]:
    """The dataset to verify against: ``data`` if given, else the one the checkpoint records."""
    system = checkpoint.model.system
    recorded = dict(checkpoint.dataset)
    if data is not None:
        dataset = load_dataset(data, system)
        source = {"kind": "file", "path": str(Path(data).resolve())}
    else:
        dataset, source = _recorded_dataset(recorded, system, Path(checkpoint.path).resolve().parent)
    validate(dataset, system)
    matches = recorded.get("digest") == dataset.digest
    if data is None and not matches:
        raise InputError("the dataset found does not match the digest recorded in the model file")
    return dataset, {**source, "digest": dataset.digest, "n": len(dataset),
                     "recorded_digest": recorded.get("digest"), "matches_training_data": matches}


def run_verification(model_path: str, *, system: str | None = None, data: str | None = None,
                     settings: VerifySettings = VerifySettings(), checks: Sequence[str] | None = None,
                     required: Sequence[str] | None = None, show_progress: bool = False) -> dict:
    """Run the checks on a model file and return the certificate dict."""
    start = time.perf_counter()
    deadline = time.monotonic() + settings.time_budget
    checkpoint = load_checkpoint(model_path, system)
    model = checkpoint.model
    dataset, dataset_record = resolve_dataset(checkpoint, data)
    system_obj = model.system
    r = settings.r if settings.r is not None else 0.1 * system_obj.half_width
    if not 0 < r < system_obj.half_width:
        raise InputError(f"--r must lie in (0, {system_obj.half_width:g}) for this domain, got {r:g}")
    checks = list(checks or CHECKS)
    required = list(required or checks)
    missing = set(required) - set(checks)
    if missing:
        raise InputError(f"required checks not run: {', '.join(sorted(missing))}")
    model64 = copy.deepcopy(model).double()
    spec = model_spec(model64)
    timings = {"load": time.perf_counter() - start}
    bar = tqdm(total=len(checks), desc="coils-verify", unit="check", disable=not show_progress, file=sys.stderr)
    stage = lambda name: bar.set_postfix_str(name)
    results = {}
    for name in checks:
        stage(name)
        if name == "model":
            results[name] = model_check(model64, spec, system_obj, r, settings, deadline)
        elif name == "networks":
            results[name] = network_check(spec, system_obj, settings, deadline, stage)
        elif name == "theorem2":
            results[name] = theorem2_check(model64, spec, system_obj, dataset, r, settings, deadline, stage)
        elif name == "grid":
            results[name] = grid_check(model64, spec, system_obj, settings, deadline, stage)
        elif name == "local_data":
            results[name] = local_data_check(model64, spec, system_obj, dataset, settings, deadline, stage)
        bar.update(1)
    bar.close()
    timings["total"] = time.perf_counter() - start
    model_record = {"path": str(Path(model_path).resolve()), "sha256": file_sha256(model_path),
                    "config": _plain_config(model.config), "train_config": _plain_config(checkpoint.train_config),
                    "training_metrics": {k: v for k, v in checkpoint.metrics.items() if k != "loss_history"},
                    "trained_with": dict(checkpoint.versions)}
    settings_record = {**_plain_config(settings), "r": r}
    versions = {**library_versions(), "coils_toolkit": _toolkit_version()}
    return build_certificate(system=system_obj, model=model_record, dataset=dataset_record, checks=results,
                             required=required, settings=settings_record, versions=versions, timings=timings)


def _plain_config(config) -> dict | None:
    from dataclasses import asdict
    return None if config is None else {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(config).items()}


def _toolkit_version() -> str:
    from importlib.metadata import PackageNotFoundError, version
    try:
        return version("coils-toolkit")
    except PackageNotFoundError:
        return "source"
