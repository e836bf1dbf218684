"""Crash-safe file writes: a temporary file in the same folder, fsync, then os.replace.

A crash or Ctrl-C part-way leaves the previous file (checkpoint, cache) intact and no partial one.
"""
from __future__ import annotations

import os
import tempfile
from pathlib import Path
from typing import Any, BinaryIO, Callable


def atomic_write(path: str | os.PathLike, write: Callable[[BinaryIO], None]) -> Path:
    """Call ``write(f)`` on a temporary file beside ``path``, then move it onto ``path``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f'.{path.name}.', suffix='.tmp', dir=path.parent)
    try:
        with os.fdopen(fd, 'wb') as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes 0600 files: give the result the usual mode
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def atomic_torch_save(obj: Any, path: str | os.PathLike) -> Path:
    """``torch.save(obj)`` to ``path`` atomically (load it back with weights_only=True)."""
    import torch

    return atomic_write(path, lambda f: torch.save(obj, f))


def remove_stale_temps(folder: str | os.PathLike) -> list[Path]:
    """Remove the temporary files that writers killed part-way (SIGKILL, power loss) left in
    ``folder`` -> the files removed. Call it where one process owns the folder and nothing of its
    own is being written yet (a trainer starting or resuming in its run folder)."""
    folder = Path(folder)
    if not folder.is_dir():
        return []
    stale = [p for p in folder.glob('.*.tmp') if p.is_file()]
    for p in stale:
        p.unlink(missing_ok=True)
    return stale
