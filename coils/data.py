"""Datasets of tuples ``(x, u, xdot)``: seeded sampling from a system, user files, digests.

The dataset D of the paper (Section III) is N tuples drawn uniformly over X x U with
``xdot = f(x, u)``. Every dataset carries a SHA-256 digest of its float64 contents, so that a
checkpoint and a certificate can name exactly the data they rest on.
"""
from __future__ import annotations

import csv
import hashlib
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from coils.errors import InputError
from coils.files import guard_output, write_atomic
from coils.systems import System


@dataclass(frozen=True, eq=False)
class Dataset:
    """Tuples (x, u, xdot) as float64 arrays of shapes (N, n), (N, m), (N, n)."""

    x: np.ndarray
    u: np.ndarray
    xdot: np.ndarray
    source: str = "memory"

    def __post_init__(self) -> None:
        for name in ("x", "u", "xdot"):
            object.__setattr__(self, name, np.ascontiguousarray(getattr(self, name), dtype=np.float64))
        self.x.setflags(write=False)
        self.u.setflags(write=False)
        self.xdot.setflags(write=False)

    def __len__(self) -> int:
        return self.x.shape[0]

    @property
    def digest(self) -> str:
        """SHA-256 of shapes and little-endian float64 bytes of x, u, xdot."""
        h = hashlib.sha256()
        for array in (self.x, self.u, self.xdot):
            h.update(repr(array.shape).encode())
            h.update(array.astype("<f8").tobytes())
        return h.hexdigest()

    def tensors(self, dtype: torch.dtype = torch.float32) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        return tuple(torch.tensor(a, dtype=dtype) for a in (self.x, self.u, self.xdot))

    def split(self, val_fraction: float, seed: int) -> tuple["Dataset", "Dataset"]:
        """Seeded random split into (train, validation)."""
        order = np.random.default_rng(seed).permutation(len(self))
        n_val = max(1, int(round(val_fraction * len(self))))
        if n_val >= len(self):
            raise InputError(f"{len(self)} samples leave none for training at validation fraction {val_fraction}")
        return self.subset(order[n_val:], "train"), self.subset(order[:n_val], "validation")

    def subset(self, index: np.ndarray, tag: str) -> "Dataset":
        return Dataset(self.x[index], self.u[index], self.xdot[index], f"{self.source}[{tag}]")

    def concat(self, other: "Dataset") -> "Dataset":
        return Dataset(np.vstack([self.x, other.x]), np.vstack([self.u, other.u]),
                       np.vstack([self.xdot, other.xdot]), f"{self.source}+{other.source}")


def uniform_states(system: System, n: int, rng: np.random.Generator) -> np.ndarray:
    """n states uniform over X."""
    return rng.uniform(system.x_lb, system.x_ub, size=(n, system.state_dim))


def sample_dataset(system: System, n: int, seed: int) -> Dataset:
    """N tuples uniform over X x U, labelled by the true f in float64 (paper Section V)."""
    if not system.simulates:
        raise InputError(f"system {system.name!r} has no dynamics to sample")
    rng = np.random.default_rng(seed)
    x = uniform_states(system, n, rng)
    u = rng.uniform(-np.asarray(system.u_lim), system.u_lim, size=(n, system.control_dim))
    return label(system, x, u, f"sampled(system={system.name}, n={n}, seed={seed})")


def label(system: System, x: np.ndarray, u: np.ndarray, source: str) -> Dataset:
    """Dataset of (x, u) labelled with the true dynamics of ``system``."""
    with torch.no_grad():
        xdot = system.f(torch.as_tensor(x, dtype=torch.float64), torch.as_tensor(u, dtype=torch.float64))
    return Dataset(x, u, xdot.numpy(), source)


#: A label's disagreement with f's formula still taken for rounding, relative to 1 + max ||xdot||
#: (the verifier fails its data checks beyond it: the labels are not samples of the system).
LABEL_TOLERANCE = 1e-9


def stated_label_noise(system: System, x: np.ndarray, u: np.ndarray) -> np.ndarray | None:
    """The system's stated ``label_noise`` at the samples ``(x, u)`` as float64 (B,), never below
    the values given (a conversion that rounded down is moved up one float), or None where it
    states none. A function must return one finite real bound >= 0 per sample (numbers, a numpy
    array or a torch tensor); anything else is refused."""
    noise = system.label_noise
    if noise is None:
        return None
    if not callable(noise):  # a real number (System checks it); Python compares int and float exactly
        value = float(noise)
        return np.full(len(x), float(np.nextafter(value, np.inf)) if value < noise else value)
    raw = noise(x, u)
    if isinstance(raw, torch.Tensor):
        raw = raw.detach().cpu()
        raw = (raw.double() if raw.is_floating_point() else raw).numpy()  # float16/32 widen exactly
    raw = np.asarray(raw)
    if raw.dtype.kind not in "iuf" or raw.shape != (len(x),):
        raise InputError("the system's label_noise(x, u) must return one finite real bound >= 0 per sample")
    with np.errstate(over="ignore"):
        values = raw.astype(np.float64)
    rounded_down = (values < raw) if raw.dtype.kind == "f" else (np.abs(raw) > 2**53)  # integers: maybe inexact
    values = np.where(rounded_down, np.nextafter(values, np.inf), values)
    if not np.all(np.isfinite(values) & (values >= 0)):
        raise InputError("the system's label_noise(x, u) must return one finite real bound >= 0 per sample")
    return values


def label_gaps(dataset: Dataset, system: System) -> np.ndarray | None:
    """``||xdot_i - f(x_i, u_i)||`` per sample with f evaluated from the system's formula in
    float64 (estimates; the verifier bounds them), or None where it has no formula."""
    if system.rhs is None:
        return None
    again = label(system, np.array(dataset.x, np.float64), np.array(dataset.u, np.float64), dataset.source).xdot
    return np.linalg.norm(np.asarray(dataset.xdot, np.float64) - again, axis=1)


def label_mismatch(dataset: Dataset, system: System) -> tuple[float, int] | None:
    """The largest of :func:`label_gaps` and its sample's index; None where the system has no
    formula to compare with."""
    gaps = label_gaps(dataset, system)
    if gaps is None:
        return None
    worst = int(np.argmax(gaps)) if len(gaps) else 0
    return (float(gaps[worst]) if len(gaps) else 0.0), worst


def rounding_allowance(xdot: np.ndarray) -> float:
    """How far a label may lie from f's value by the rounding of whatever computed it:
    :data:`LABEL_TOLERANCE` (1 + max ||xdot||)."""
    return LABEL_TOLERANCE * (1 + float(np.linalg.norm(xdot, axis=1).max(initial=0.0)))


def within_rounding(mismatch: float, xdot: np.ndarray) -> bool:
    """Whether a labels' largest disagreement with f's formula is rounding (:func:`rounding_allowance`)."""
    return mismatch <= rounding_allowance(xdot)


def labels_beyond_rounding(dataset: Dataset, system: System) -> str | None:
    """Why the data's labels are not values of the system's formula, or None (they are, within
    :data:`LABEL_TOLERANCE` and the system's stated ``label_noise``, or the system has no formula)."""
    gaps = label_gaps(dataset, system)
    if gaps is None or not len(gaps):
        return None
    noise = stated_label_noise(system, dataset.x, dataset.u)
    beyond = gaps if noise is None else np.maximum(gaps - noise, 0.0)
    index = int(np.argmax(beyond))
    if within_rounding(float(beyond[index]), dataset.xdot):
        return None
    allowed = "" if noise is None else f", {beyond[index]:.4g} beyond its stated label_noise"
    return (f"the labels differ from system {system.name}'s formula by up to {gaps.max():.4g} (sample {index}"
            f"{allowed}): they are not samples of this system")


def validate(dataset: Dataset, system: System) -> Dataset:
    """Check shapes, finiteness and dimensions against ``system``; raise InputError otherwise."""
    x, u, xdot = dataset.x, dataset.u, dataset.xdot
    if x.ndim != 2 or u.ndim != 2 or xdot.ndim != 2:
        raise InputError("dataset arrays x, u, xdot must be two-dimensional (samples x components)")
    if not (x.shape[0] == u.shape[0] == xdot.shape[0]):
        raise InputError(f"dataset arrays have different lengths: x {x.shape[0]}, u {u.shape[0]}, xdot {xdot.shape[0]}")
    if x.shape[0] < 2:
        raise InputError("dataset needs at least 2 samples")
    n = system.state_dim
    if x.shape[1] != n:
        raise InputError(f"dataset has state dimension {x.shape[1]} (xdot {xdot.shape[1]}), "
                         f"system {system.name} has {n}")
    if xdot.shape[1] != n:
        columns = ", ".join(f"xdot{i}" for i in range(n))
        raise InputError(f"dataset has {xdot.shape[1]} xdot column{'s' if xdot.shape[1] != 1 else ''} for a state of "
                         f"dimension {n} (system {system.name}): xdot columns are "
                         f"{'missing' if xdot.shape[1] < n else 'too many'}; a dataset needs one derivative per "
                         f"state component ({columns})")
    if u.shape[1] != system.control_dim:
        raise InputError(f"dataset has control dimension {u.shape[1]}, system {system.name} has {system.control_dim}")
    for name, array in (("x", x), ("u", u), ("xdot", xdot)):
        bad = ~np.isfinite(array).all(axis=1)
        if bad.any():
            first = int(np.argmax(bad))
            line = f", line {first + 2} of the CSV file" if str(dataset.source).endswith(".csv") else ""
            raise InputError(f"dataset {name} has NaN or Inf in {int(bad.sum())} rows (the first is row {first}, "
                             f"counting data rows from 0{line})")
    return dataset


def check_dataset_writable(path: str | Path) -> None:
    """Raise InputError unless a dataset can be written to ``path``: an ``.npz`` name in an
    existing folder, free or holding a dataset archive (never another file)."""
    path = Path(path)
    if path.suffix != ".npz":
        raise InputError(f"{path}: a dataset is written as an .npz archive; name it with .npz")
    guard_output(path, "dataset archive", _is_dataset_archive, force=None)


def _is_dataset_archive(path: Path) -> bool:
    try:
        _read_npz(path)
    except InputError:
        return False
    return True


def copy_dataset_file(source: Path, target: Path) -> Path:
    """Copy the dataset archive ``source`` to ``target`` byte for byte (see :func:`check_dataset_writable`)."""
    _read_npz(source)  # a dataset archive, or InputError
    check_dataset_writable(target)
    data = source.read_bytes()
    write_atomic(target, lambda handle: handle.write(data))
    return target


def save_dataset(path: str | Path, dataset: Dataset) -> None:
    """Write ``dataset`` (x, u, xdot and its digest) to an ``.npz`` archive (see
    :func:`check_dataset_writable`)."""
    check_dataset_writable(path)
    write_atomic(path, lambda handle: np.savez(handle, x=dataset.x, u=dataset.u, xdot=dataset.xdot,
                                               digest=np.array(dataset.digest)))


def _read_npz(path: Path) -> Dataset:
    try:
        archive_or_array = np.load(path, allow_pickle=False)
        if not isinstance(archive_or_array, np.lib.npyio.NpzFile):
            raise InputError(f"{path} is not an .npz archive of arrays x, u, xdot")
        with archive_or_array as archive:
            missing = {"x", "u", "xdot"} - set(archive.files)
            if missing:
                raise InputError(f"{path} lacks arrays {', '.join(sorted(missing))} (needs x, u, xdot)")
            return Dataset(archive["x"], archive["u"], archive["xdot"], str(path))
    except InputError:
        raise
    except (ValueError, OSError, EOFError, zipfile.BadZipFile) as exc:
        raise InputError(f"cannot read {path} as .npz: {exc}") from None


def _read_csv(path: Path) -> Dataset:
    """CSV with a header naming columns x*, u*, xdot* (e.g. ``x0,x1,u0,xdot0,xdot1``)."""
    try:
        with path.open(newline="") as handle:
            rows = list(csv.reader(handle))
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"cannot read {path} as CSV: {exc}") from None
    if len(rows) < 2:
        raise InputError(f"{path} needs a header row and data rows")
    header = [h.strip() for h in rows[0]]
    groups = {"xdot": [i for i, h in enumerate(header) if h.startswith("xdot")]}
    groups["x"] = [i for i, h in enumerate(header) if h.startswith("x") and i not in groups["xdot"]]
    groups["u"] = [i for i, h in enumerate(header) if h.startswith("u")]
    missing = [name for name in ("x", "u", "xdot") if not groups[name]]
    if missing and sum(map(len, groups.values())) == len(header):
        raise InputError(f"{path}: no {' and no '.join(f'{name}*' for name in missing)} columns in the header "
                         f"{','.join(header)}"
                         + ("; xdot columns are missing: a dataset needs the measured derivative of every state "
                            "component (xdot0, xdot1, ...)" if "xdot" in missing else ""))
    if not all(groups.values()) or sum(map(len, groups.values())) != len(header):
        raise InputError(f"{path}: header must name columns x*, u*, xdot* only, got {','.join(header)}")
    short = next((k for k, row in enumerate(rows[1:], start=2) if len(row) != len(header)), None)
    if short is not None:
        raise InputError(f"{path}: line {short} has {len(rows[short - 1])} values, the header {len(header)}")
    try:
        table = np.array([[float(v) for v in row] for row in rows[1:]], dtype=np.float64)
    except ValueError as exc:
        raise InputError(f"{path}: non-numeric value ({exc})") from None
    order = {name: _numbered(path, name, [header[i] for i in columns], columns) for name, columns in groups.items()}
    return Dataset(table[:, order["x"]], table[:, order["u"]], table[:, order["xdot"]], str(path))


def _numbered(path: Path, prefix: str, names: list[str], columns: list[int]) -> list[int]:
    """The columns of one group in the order their names number them (``x1, x0`` read as x0, x1),
    where every name is the prefix and a number; the numbers must then run on without gap or
    repeat, from 0 or 1. Names that are not all numbered are taken in the header's order."""
    suffixes = [name[len(prefix):] for name in names]
    if not all(s.isdigit() for s in suffixes):
        return columns
    numbers = [int(s) for s in suffixes]
    if sorted(numbers) not in (list(range(len(numbers))), list(range(1, len(numbers) + 1))):
        raise InputError(f"{path}: columns {prefix}* must be numbered 0, 1, ... without gap or repeat, got "
                         f"{','.join(names)}")
    return [column for _, column in sorted(zip(numbers, columns))]


def load_dataset(path: str | Path, system: System) -> Dataset:
    """Read a user dataset (``.npz`` with arrays x, u, xdot, or ``.csv``) and validate it."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"dataset file not found: {path}")
    if path.suffix == ".npz":
        dataset = _read_npz(path)
    elif path.suffix == ".csv":
        dataset = _read_csv(path)
    else:
        raise InputError(f"dataset {path} must be .npz or .csv")
    return validate(dataset, system)


def recorded_dataset(record: dict, system: System, model_dir: Path) -> tuple[Dataset, dict]:
    """The dataset a model file's record describes (relative paths are relative to the model file,
    in the folder ``model_dir``), and where it came from."""
    kind = record.get("kind")
    if kind == "sampled":
        if not system.simulates:
            raise InputError("the model's dataset was sampled from a system without dynamics; pass --data")
        return (sample_dataset(system, int(record["n"]), int(record["seed"])),
                {"kind": "sampled", "seed": int(record["seed"]), "regenerated": True})
    if kind == "file":
        path = model_dir / record.get("path", "")
        if not path.is_file():
            raise InputError(f"the model's dataset {path} is missing; pass --data")
        return load_dataset(path, system), {"kind": "file", "path": record.get("path", "")}
    if kind == "refined":  # coils-refine: the original data plus the samples it added
        base, base_source = recorded_dataset(dict(record.get("base") or {}), system, model_dir)
        added, added_source = recorded_dataset({"kind": "file", "path": record.get("added", "")}, system, model_dir)
        return base.concat(added), {"kind": "refined", "base": base_source, "added": added_source["path"]}
    raise InputError("the model file records no dataset; pass --data")
