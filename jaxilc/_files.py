"""Atomic file writes: a reader never sees a half-written file."""

from __future__ import annotations

import contextlib
import os
import tempfile
from pathlib import Path

import numpy as np


@contextlib.contextmanager
def atomic_write(path, mode: str = "wb"):
    """Open a temporary file beside ``path`` for writing; on success it is synced to the disk
    and replaces ``path`` (``os.replace``, then the folder is synced), on any error it is
    removed and ``path`` is left as it was: after a crash or a power cut ``path`` holds the old
    or the new content, never a mix."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, mode) as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o644)  # mkstemp makes the file owner-only
        os.replace(tmp, path)
        _sync_folder(path.parent)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def _sync_folder(folder: Path) -> None:
    """Make a rename in ``folder`` durable (POSIX; a no-op where folders cannot be opened)."""
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def check_writable_folder(folder: Path, name: str) -> None:
    """Create ``folder`` if needed and make sure a file can be written in it; ``ValueError``
    naming the argument ``name`` otherwise."""
    try:
        folder.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=folder, prefix=".write-test-"):
            pass
    except OSError as err:
        raise ValueError(f"{name} {folder} is not writable: {err}") from err


def atomic_savez(path, arrays: dict) -> None:
    """``np.savez`` of ``arrays`` (name -> array) to ``path`` through :func:`atomic_write`."""
    with atomic_write(path) as f:
        np.savez(f, **arrays)
