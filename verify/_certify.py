"""Orchestration of a verification run: inputs, checks, certificate (the CLI's engine)."""
from __future__ import annotations

import contextlib
import copy
import multiprocessing
import os
import sys
import threading
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Sequence

import torch
from tqdm import tqdm

import coils
from coils.checkpoint import Checkpoint, library_versions, load_checkpoint
from coils.data import Dataset, load_dataset, sample_dataset, validate
from coils.errors import InputError
from verify.certificate._certificate import build_certificate, file_sha256
from verify.arithmetic._extract import ModelSpec, model_spec
from verify.checks._grid import grid_check
from verify.checks._local_data import local_data_check
from verify.checks._model import model_check
from verify.checks._networks import network_check
from verify._settings import VerifySettings
from verify.checks._theorem2 import theorem2_check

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


#: Checks that a second process runs when two are used (``workers=2``): together they take
#: about as long as the others. *Measured* (reports/vanderpol/model.pt, every check, one
#: process): grid 8 s + local_data 31 s against model 0.3 s + networks 25 s + theorem2 19 s.
SECOND_PROCESS_CHECKS = ("grid", "local_data")


def default_workers() -> int:
    """Processes for the checks: 2 where this process may use two CPU cores, else 1."""
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    return min(2, cores)


def split_checks(checks: Sequence[str], workers: int) -> tuple[list[str], list[str]]:
    """The checks this process runs and those a second one runs (none with one worker). With
    only second-process checks (as coils-refine asks), this process takes the first of them."""
    second = [name for name in checks if name in SECOND_PROCESS_CHECKS] if workers >= 2 else []
    if second and len(second) == len(checks):
        second = second[1:]
    return [name for name in checks if name not in second], second


@dataclass(frozen=True)
class _Inputs:
    """A model file's checkpoint, its float64 model and spec, and the dataset to verify against."""

    checkpoint: Checkpoint
    model64: coils.CoILSModel
    spec: ModelSpec
    dataset: Dataset
    dataset_record: dict


def _load_inputs(model_path: str, system: str | None, data: str | None) -> _Inputs:
    checkpoint = load_checkpoint(model_path, system)
    dataset, dataset_record = resolve_dataset(checkpoint, data)
    model64 = copy.deepcopy(checkpoint.model).double()
    return _Inputs(checkpoint, model64, model_spec(model64), dataset, dataset_record)


def _run_checks(inputs: _Inputs, names: Sequence[str], r: float, settings: VerifySettings, deadline: float,
                stage: Callable[[str], None] = lambda name: None, done: Callable[[], None] = lambda: None) -> dict:
    """Run the checks ``names`` in order; each check's result by name."""
    model64, spec, system = inputs.model64, inputs.spec, inputs.model64.system
    results = {}
    for name in names:
        stage(name)
        if name == "model":
            results[name] = model_check(model64, spec, system, r, settings, deadline)
        elif name == "networks":
            results[name] = network_check(spec, system, settings, deadline, stage)
        elif name == "theorem2":
            results[name] = theorem2_check(spec, system, inputs.dataset, r, settings, deadline, stage)
        elif name == "grid":
            results[name] = grid_check(model64, spec, system, settings, deadline, stage)
        elif name == "local_data":
            results[name] = local_data_check(model64, spec, system, inputs.dataset, settings, deadline, stage)
        done()
    return results


#: In the second process: where its stages are reported (set by :func:`_report_stages_to`).
_stage_queue = None


def _report_stages_to(queue) -> None:
    """Initializer of the second process: report its stage names to ``queue`` (None: nowhere)."""
    global _stage_queue
    _stage_queue = queue


def _second_stage(name: str) -> None:
    if _stage_queue is not None:
        _stage_queue.put(name)


def _second_process(model_path: str, system: str | None, data: str | None, names: Sequence[str], r: float,
                    settings: VerifySettings, seconds_left: float) -> dict:
    """Entry point of the second process: the same inputs loaded again, then ``names``."""
    deadline = time.monotonic() + seconds_left
    torch.set_num_threads(1)
    return _run_checks(_load_inputs(model_path, system, data), names, r, settings, deadline, _second_stage)


class _Progress:
    """The run's progress bar: this process's stage and, read from a queue by a thread, the
    second process's (the queue exists only when the bar is shown and a second process runs)."""

    def __init__(self, total: int, show: bool, second: Sequence[str], context) -> None:
        self.bar = tqdm(total=total, desc="coils-verify", unit="check", disable=not show, file=sys.stderr)
        self.first, self.second = "", (f"{', '.join(second)}: starting" if second else "")
        self.queue = context.Queue() if show and second else None
        self._listener = threading.Thread(target=self._listen, daemon=True) if self.queue else None
        if self._listener:
            self._listener.start()

    def stage(self, name: str) -> None:
        self.first = name
        self._show()

    def _show(self) -> None:
        self.bar.set_postfix_str(self.first + (f" | second process: {self.second}" if self.second else ""))

    def _listen(self) -> None:
        while (name := self.queue.get()) is not None:
            self.second = name
            self._show()

    def close(self) -> None:
        if self._listener:
            self.queue.put(None)
            self._listener.join()
        self.bar.close()


def run_verification(model_path: str, *, system: str | None = None, data: str | None = None,
                     settings: VerifySettings = VerifySettings(), checks: Sequence[str] | None = None,
                     required: Sequence[str] | None = None, show_progress: bool = False,
                     workers: int | None = None) -> dict:
    """Run the checks on a model file and return the certificate dict.

    With ``workers = 2`` (the default where two cores are available) the checks of
    :data:`SECOND_PROCESS_CHECKS` run in a second process, started fresh (``spawn``) and
    loading the same files, while this one runs the others (or, if there are no others, the
    first of them). Every check is deterministic and single-threaded, so the certificate is the
    one a single process writes (timings aside).
    """
    start = time.perf_counter()
    deadline = time.monotonic() + settings.time_budget
    inputs = _load_inputs(model_path, system, data)
    checkpoint, system_obj = inputs.checkpoint, inputs.model64.system
    r = settings.r if settings.r is not None else 0.1 * system_obj.half_width
    if not 0 < r < system_obj.half_width:
        raise InputError(f"--r must lie in (0, {system_obj.half_width:g}) for this domain, got {r:g}")
    checks = list(checks or CHECKS)
    required = list(required or checks)
    missing = set(required) - set(checks)
    if missing:
        raise InputError(f"required checks not run: {', '.join(sorted(missing))}")
    timings = {"load": time.perf_counter() - start}
    first, second = split_checks(checks, workers or default_workers())
    context = multiprocessing.get_context("spawn")
    progress = _Progress(len(checks), show_progress, second, context)
    with contextlib.ExitStack() as stack:
        stack.callback(progress.close)
        future = None
        if second:
            pool = stack.enter_context(ProcessPoolExecutor(1, mp_context=context, initializer=_report_stages_to,
                                                           initargs=(progress.queue,)))
            future = pool.submit(_second_process, model_path, system, data, second, r, settings,
                                 deadline - time.monotonic())
        results = _run_checks(inputs, first, r, settings, deadline, progress.stage, lambda: progress.bar.update(1))
        if future is not None:
            progress.stage("waiting")
            results.update(future.result())
            progress.bar.update(len(second))
    results = {name: results[name] for name in checks}
    timings["total"] = time.perf_counter() - start
    model = checkpoint.model
    model_record = {"path": str(Path(model_path).resolve()), "sha256": file_sha256(model_path),
                    "config": _plain_config(model.config), "train_config": _plain_config(checkpoint.train_config),
                    "training_metrics": {k: v for k, v in checkpoint.metrics.items() if k != "loss_history"},
                    "trained_with": dict(checkpoint.versions)}
    settings_record = {**_plain_config(settings), "r": r}
    versions = {**library_versions(), "coils_toolkit": _toolkit_version()}
    return build_certificate(system=system_obj, model=model_record, dataset=inputs.dataset_record, checks=results,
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
