"""Atomic file writes: a failure never leaves a half-written file under the final name."""

from __future__ import annotations

import json
import os
import tempfile
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path


@contextmanager
def atomic_path(path: str | os.PathLike[str]) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; on success it replaces ``path``, else it is removed.

    The temporary file lives in the same folder so the final ``os.replace`` is a rename within one
    file system, and it is flushed to disk first, so the new name never points at data in flight.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    temporary = path.with_name(f".{path.name}.{uuid.uuid4().hex}.tmp{path.suffix}")
    try:
        yield temporary
        with open(temporary, "rb") as handle:
            os.fsync(handle.fileno())
        os.replace(temporary, path)
    finally:
        # The clean-up must not mask the error that brought us here (on a read-only file system
        # the unlink fails too, and its error would replace the real one).
        try:
            temporary.unlink(missing_ok=True)
        except OSError:
            pass


def write_json_atomic(path: str | os.PathLike[str], payload: object) -> None:
    """Write ``payload`` as indented JSON, atomically."""
    with atomic_path(path) as temporary:
        temporary.write_text(json.dumps(payload, indent=2))


def check_writable(option: str, path: str | os.PathLike[str] | None) -> None:
    """Raise ValueError unless the file ``path`` (given as the option ``option``) can be written.

    Checked before long work starts: a run that ends at an unwritable output wastes it. The
    missing folders above ``path`` are created and a probe file is written and removed in the
    last one, then the folders made here are removed again: permission bits alone do not say
    whether a folder can hold a file (root passes every access check, and ``/proc`` takes no new
    folder), so the check does what the write will do and leaves nothing behind.
    """
    if path is None:
        return
    target = Path(path).expanduser()
    if target.is_dir():
        raise ValueError(f"{option}: cannot write {str(target)!r}: it is a directory")
    folder = target.parent
    existing = folder
    while not existing.exists() and existing != existing.parent:
        existing = existing.parent
    if not existing.is_dir():
        raise ValueError(
            f"{option}: cannot write {str(target)!r}: {str(existing)!r} is not a directory"
        )
    created: list[Path] = []
    try:
        parts = folder.relative_to(existing).parts
        for depth in range(len(parts)):
            step = existing.joinpath(*parts[: depth + 1])
            step.mkdir()
            created.append(step)
        with tempfile.NamedTemporaryFile(dir=folder, prefix=".filterkit-write-check-"):
            pass
    except OSError as error:
        reason = error.strerror or str(error)
        raise ValueError(
            f"{option}: cannot write {str(target)!r}: {reason} ({str(error.filename or folder)!r})"
        ) from error
    finally:
        for made in reversed(created):
            made.rmdir()
    if target.exists() and not os.access(target, os.W_OK):
        raise ValueError(f"{option}: cannot write {str(target)!r}: the file is not writable")
