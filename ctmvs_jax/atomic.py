"""Atomic file writes: the old file or the complete new one, never a partial write.

Every writer of outputs (depth maps, previews, point clouds, metric tables, exported weights)
goes through :func:`atomic_path`: a temporary file in the target's folder, fsynced and renamed
over the target (``os.replace``, atomic on POSIX), removed if the write fails.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from pathlib import Path
from typing import Iterator

__all__ = ["atomic_path", "atomic_write_bytes"]


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike, fsync: bool = True) -> Iterator[Path]:
    """Yield a temporary path in ``path``'s folder (same suffix, so writers that pick the format
    from the extension work); on normal exit it is fsynced (unless ``fsync=False``), made
    world-readable (``mkstemp`` creates 0600 files) and renamed over ``path``; on an exception
    removed."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=f".tmp{path.suffix}",
                               dir=path.parent)
    os.close(fd)
    try:
        yield Path(tmp)
        if fsync:
            with open(tmp, "rb+") as handle:
                os.fsync(handle.fileno())
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    """Write ``data`` to ``path`` through :func:`atomic_path`."""
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)
