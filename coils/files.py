"""Writing artefacts: one output guard and one atomic writer for every file the toolkit writes.

Model files, datasets, certificates, reports, the report index and refinement records all go
through :func:`guard_output` (never replace a file that is not an artefact of the same kind,
unless the user says ``--force``) and :func:`write_atomic` (write beside the target, then
rename, so a reader never sees half a file and an interrupted run leaves the old file intact).
"""
from __future__ import annotations

import hashlib
import os
import tempfile
from pathlib import Path
from typing import IO, Callable, Sequence

from coils.errors import InputError


def guard_output(path: str | Path, what: str, is_ours: Callable[[Path], bool], *, force: bool | None = False,
                 reserved: Sequence[str | Path] = ()) -> Path:
    """``path`` if a ``what`` may be written there, else :class:`InputError` (one line).

    The folder must exist and ``path`` must not be a folder nor one of the ``reserved`` paths
    (another input or output of the same run). An existing file is replaced only if ``is_ours(path)``
    says it is a ``what`` of this toolkit, or with ``force`` (None: the command has no ``--force``).
    """
    path = Path(path)
    if path.is_dir():
        raise InputError(f"{what} path {path} is a directory")
    if not path.parent.is_dir():  # Path("m.pt").parent is Path(".")
        raise InputError(f"the folder of the {what} path {path} does not exist")
    if any(path.resolve() == Path(other).resolve() for other in reserved):
        raise InputError(f"{what} path {path} is also another input or output of this run")
    if path.exists() and not force and not is_ours(path):
        advice = "not overwriting it" if force is None else "pass --force to overwrite it"
        raise InputError(f"{path} exists and is not a CoILS {what}; {advice}")
    return path


def write_atomic(path: str | Path, write: Callable[[IO[bytes]], None]) -> None:
    """Call ``write`` on a temporary file beside ``path``, then rename it over ``path``.

    The file gets the permissions of an ordinary new file (``0o666`` less the umask; the
    temporary file's own ``0o600`` is not kept).
    """
    path = Path(path)
    descriptor, temporary = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(descriptor, "wb") as handle:
            write(handle)
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(temporary, 0o666 & ~umask)
        os.replace(temporary, path)
    finally:
        if os.path.exists(temporary):
            os.unlink(temporary)


def write_text_atomic(path: str | Path, text: str) -> None:
    """:func:`write_atomic` of UTF-8 ``text``."""
    write_atomic(path, lambda handle: handle.write(text.encode("utf-8")))


def has_mark(path: Path, mark: str, head: int = 4096) -> bool:
    """Whether the first ``head`` bytes of ``path`` contain ``mark`` (how reports are recognised)."""
    try:
        with open(path, "rb") as handle:
            return mark.encode() in handle.read(head)
    except OSError:
        return False


def file_sha256(path: str | Path) -> str:
    """SHA-256 of a file's bytes, as hex."""
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()
