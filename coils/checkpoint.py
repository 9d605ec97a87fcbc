"""Model files (docs/design.md section 8): a dict of tensors and plain values, read without unpickling.

``torch.load(weights_only=True)`` only rebuilds tensors and plain containers, so a file whose
unpickling would run code is rejected instead of executed.
"""
from __future__ import annotations

import hashlib
import io
import os
import pickle
import platform
from dataclasses import asdict, dataclass, field
from pathlib import Path
from types import MappingProxyType
from typing import Any, Mapping

import numpy as np
import torch

from coils.config import ModelConfig, TrainConfig, config_from_dict
from coils.errors import InputError
from coils.files import guard_output, write_atomic
from coils.model import CoILSModel
from coils.systems import System, get_system

FORMAT = "coils-model"
FORMAT_VERSION = 1


def library_versions() -> dict[str, str]:
    """Versions of the libraries a result depends on (recorded for reproducibility)."""
    import scipy

    return {"python": platform.python_version(), "torch": str(torch.__version__),
            "numpy": str(np.__version__), "scipy": str(scipy.__version__)}


def plain(value: Any) -> Any:
    """``value`` as plain Python containers and scalars (what ``weights_only`` loading admits).

    Raises
    ------
    TypeError
        For any other object, so that a file is never written that could not be read back safely.
    """
    if isinstance(value, Mapping):
        return {str(k): plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [plain(v) for v in value]
    if isinstance(value, (bool, type(None))):
        return value
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        return float(value)
    if isinstance(value, str):
        return str(value)
    raise TypeError(f"cannot store {type(value).__name__} in a model file")


@dataclass(frozen=True, eq=False)
class Checkpoint:
    """A loaded model file: the model plus everything recorded beside it."""

    model: CoILSModel
    train_config: TrainConfig | None
    dataset: Mapping[str, Any]
    metrics: Mapping[str, Any]
    versions: Mapping[str, str]
    path: Path
    sha256: str = ""  # of the bytes the model was read from
    recorded_system: Mapping[str, Any] = field(default_factory=dict)  # the system spec the file records
    #: The training settings as the file records them (:func:`recorded_settings`); None without.
    train_settings: Mapping[str, Any] | None = None


def system_differences(recorded: Mapping[str, Any] | System, system: System) -> list[str]:
    """What differs between the system a model was trained on (a :class:`System`, or the spec a
    model file records) and ``system`` (empty: the same). A recorded user's file is never
    imported: it is compared by path and object name."""
    if isinstance(recorded, Mapping):
        if recorded.get("kind") == "file":
            spec = system.spec
            if spec.get("kind") != "file":
                return ["system (the model file records a system file, not a bundled system)"]
            same_path = Path(str(recorded.get("path"))).resolve() == Path(str(spec.get("path"))).resolve()
            return ([] if same_path else ["system file"]) + ([] if recorded.get("object") == spec.get("object")
                                                            else ["object name"])
        try:
            recorded = get_system(recorded)
        except InputError:
            return ["system (the model file's system is unknown to this toolkit)"]
    fields = {"name": lambda s: s.name, "formula": lambda s: s.formula, "parameters": lambda s: dict(s.params),
              "X": lambda s: (s.x_lb, s.x_ub), "u_lim": lambda s: s.u_lim, "state names": lambda s: s.state_names}
    return [name for name, value in fields.items() if value(recorded) != value(system)]


def is_checkpoint(path: str | Path) -> bool:
    """Whether ``path`` is a readable CoILS model file."""
    try:
        _read(Path(path))
    except InputError:
        return False
    return True


def check_writable(path: str | Path) -> None:
    """Raise InputError unless a checkpoint can be written to ``path``: its folder exists and
    the path is free or holds a checkpoint (never another file, never a folder)."""
    guard_output(path, "model file", is_checkpoint, force=None)


def model_payload(model: CoILSModel) -> dict[str, Any]:
    """The part of a model file that rebuilds the model: weights, configuration, system spec
    and u_lim (tensors and plain values only, so it can be saved or sent to another process)."""
    return {"format": FORMAT, "format_version": FORMAT_VERSION,
            "state_dict": {k: v.detach().cpu().clone() for k, v in model.state_dict().items()},
            "model_config": plain(asdict(model.config)), "system": plain(model.system.spec),
            "u_lim": plain(model.system.u_lim)}


def save_checkpoint(path: str | Path, model: CoILSModel, *, train_config: TrainConfig | None,
                    dataset: Mapping[str, Any], metrics: Mapping[str, Any]) -> None:
    """Write ``model`` atomically; refuse to replace an existing file that is not a checkpoint."""
    path = Path(path)
    check_writable(path)
    payload = {**model_payload(model), "train_config": None if train_config is None else plain(asdict(train_config)),
               "dataset": plain(dataset), "metrics": plain(metrics), "versions": library_versions()}
    payload["system"] = rebase_system_record(payload["system"], Path.cwd(), path.parent)
    write_atomic(path, lambda handle: torch.save(payload, handle))


def rebase_system_record(record: Any, source_dir: Path, target_dir: Path) -> Any:
    """A model file's system record with a user's system file named relative to ``target_dir``
    (the folder of the model file that records it; a relative path is read from ``source_dir``),
    so that a model file and the system file beside it can move together, as its data do."""
    if not (isinstance(record, Mapping) and record.get("kind") == "file" and record.get("path")):
        return record
    full = (Path(source_dir) / str(record["path"])).resolve()
    return {**record, "path": os.path.relpath(full, Path(target_dir).resolve())}


def _read(path: Path) -> dict:
    """The payload of a model file, read from its bytes once; its SHA-256 under ``"sha256"``."""
    if not path.is_file():
        raise InputError(f"model file not found: {path}")
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise InputError(f"cannot read model file {path}: {exc.strerror or exc}") from None
    try:
        payload = torch.load(io.BytesIO(data), map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:
        if "weights only" in str(exc).lower() or "unsupported global" in str(exc).lower():
            raise InputError(f"{path} is not a plain CoILS model file: it asks to unpickle objects "
                             "beyond tensors and plain values, refused") from None
        raise InputError(f"{path} is not a CoILS model file (unreadable pickle)") from None
    except Exception as exc:  # torch raises many types for foreign or truncated files
        first_line = (str(exc).splitlines() or [type(exc).__name__])[0]
        raise InputError(f"cannot read model file {path}: {first_line}") from None
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise InputError(f"{path} is not a CoILS model file")
    missing = {"state_dict", "model_config", "system", "u_lim"} - set(payload)
    if missing:
        raise InputError(f"{path} is an incomplete CoILS model file (missing {', '.join(sorted(missing))})")
    if payload.get("format_version") != FORMAT_VERSION:
        raise InputError(f"{path} has model format version {payload.get('format_version')}, "
                         f"this toolkit reads version {FORMAT_VERSION}")
    return {**payload, "sha256": hashlib.sha256(data).hexdigest()}


def load_checkpoint(path: str | Path, system: System | str | None = None) -> Checkpoint:
    """Read a model file. ``system`` overrides the recorded system spec (it must match in shape).

    A recorded system of kind ``file`` (a user's Python file) is never imported from the model
    file's record: importing runs code, so the caller must name the system (``system``).

    Raises
    ------
    InputError
        Missing, corrupt or foreign file; code-running pickles; dimension mismatch; NaN weights.
    """
    path = Path(path)
    payload = _read(path)
    recorded = payload["system"]
    if isinstance(recorded, Mapping) and recorded.get("kind") == "file" and recorded.get("path"):
        recorded = {**recorded, "path": str((path.parent / str(recorded["path"])).resolve())}  # relative: to the file
    if system is None and isinstance(recorded, Mapping) and recorded.get("kind") == "file":
        raise InputError(f"{path} was trained on the system of the file {recorded.get('path')} (object "
                         f"{recorded.get('object')}); loading a model file never runs code: name the system "
                         "with --system PATH:NAME")
    model = model_from_payload(payload, get_system(recorded if system is None else system), str(path))
    train_config = payload.get("train_config")
    if train_config is not None:  # files written before TrainConfig.compile existed trained eagerly
        train_config = {"compile": False, **train_config}
    settings = None if train_config is None else config_from_dict(TrainConfig, train_config, strict=False)
    return Checkpoint(
        model=model,
        train_config=settings,
        train_settings=None if settings is None else MappingProxyType(recorded_settings(settings, train_config)),
        dataset=payload.get("dataset", {}), metrics=payload.get("metrics", {}),
        versions=payload.get("versions", {}), path=path, sha256=payload["sha256"],
        recorded_system=MappingProxyType(dict(recorded)) if isinstance(recorded, Mapping) else MappingProxyType({}))


def recorded_settings(config: TrainConfig, recorded: Mapping[str, Any]) -> dict:
    """``config``'s settings that the file records (``recorded``'s keys), in TrainConfig's order.

    A setting added to TrainConfig after the file was written is left out, rather than shown at
    a default the model was never trained with; so a certificate of an older model file stays
    the same, byte for byte, when TrainConfig grows.
    """
    return {name: value for name, value in asdict(config).items() if name in recorded}


def model_from_payload(payload: Mapping[str, Any], system: System, source: str = "the model") -> CoILSModel:
    """Rebuild the model of :func:`model_payload` for ``system`` (InputError where it does not fit)."""
    config = config_from_dict(ModelConfig, payload["model_config"])
    model = CoILSModel(system, config)
    state = payload["state_dict"]
    expected = model.state_dict()
    if set(state) != set(expected) or any(state[k].shape != expected[k].shape for k in expected):
        raise InputError(f"{source} does not fit system {system.name} "
                         f"(state dim {system.state_dim}, control dim {system.control_dim})")
    if not all(torch.isfinite(v).all() for v in state.values()):
        raise InputError(f"{source} has NaN or Inf weights")
    if [float(v) for v in payload["u_lim"]] != list(system.u_lim):
        raise InputError(f"{source} was trained with u_lim {payload['u_lim']}, "
                         f"system {system.name} has {list(system.u_lim)}")
    model.to(next(iter(state.values())).dtype)
    model.load_state_dict(state)
    model.eval()
    return model


def rebase_dataset_record(record: Mapping[str, Any], source_dir: Path, target_dir: Path,
                          carried: list[str] | None = None) -> dict[str, Any]:
    """A model file's dataset record with every relative file path (kinds ``file`` and
    ``refined``) rewritten from ``source_dir`` to ``target_dir``, so that it names the same files
    from a model file in ``target_dir``. With ``carried`` (a list), files inside ``source_dir``
    keep their relative names instead and are appended to it: they move with the model."""
    def rebase(path: str) -> str:
        if os.path.isabs(path):
            return path
        full = (Path(source_dir) / path).resolve()
        if carried is not None and full.is_relative_to(Path(source_dir).resolve()):
            carried.append(path)
            return path
        return os.path.relpath(full, Path(target_dir).resolve())

    record = dict(record)
    if record.get("kind") == "file" and "path" in record:
        record["path"] = rebase(record["path"])
    if record.get("kind") == "refined":
        record["base"] = rebase_dataset_record(record.get("base") or {}, source_dir, target_dir, carried)
        record["added"] = rebase(record.get("added", ""))
    return record


def copy_checkpoint(source: str | Path, target: str | Path, carry: bool = True) -> list[Path]:
    """Copy a model file to ``target`` with the dataset files beside it (those in its folder or
    below, keeping their relative names; none with ``carry=False``); the dataset record and a
    user's system file are named from the new place. Returns the dataset files copied (never over a file
    that is not a dataset)."""
    from coils.data import copy_dataset_file

    source, target = Path(source), Path(target)
    payload = _read(source)
    del payload["sha256"]  # a property of the file's bytes, not part of its payload
    check_writable(target)
    carried: list[str] = []
    payload["dataset"] = rebase_dataset_record(payload.get("dataset") or {}, source.parent, target.parent,
                                               carried if carry else None)
    payload["system"] = rebase_system_record(payload["system"], source.parent, target.parent)
    copied = []
    for name in carried:
        copied.append(copy_dataset_file(source.parent / name, target.parent / name))
    write_atomic(target, lambda handle: torch.save(payload, handle))
    return copied


def load_model(path: str | Path, system: System | str | None = None) -> CoILSModel:
    """Load the CoILS model of a model file (see :func:`load_checkpoint`)."""
    return load_checkpoint(path, system).model
