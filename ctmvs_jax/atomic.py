"""Atomic file writes: the old file or the complete new one, never a partial write.

Every writer of outputs (depth maps, previews, masks, point clouds, metric tables, summaries,
exported weights) goes through :func:`atomic_path`: a temporary file in the target's folder,
fsynced and renamed over the target (``os.replace``, atomic on POSIX), removed if the write
fails. :func:`write_json` is the one JSON writer of results and summaries.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import tempfile
from pathlib import Path
from typing import Any, Callable, Iterator, Mapping

import numpy as np

__all__ = ["atomic_path", "atomic_write_bytes", "to_jsonable", "write_json"]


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


def to_jsonable(value: Any) -> Any:
    """``value`` with JSON types only: mappings -> dicts with ``str`` keys, named tuples -> dicts,
    tuples / lists -> lists, numpy arrays / scalars -> lists / Python scalars, paths -> strings,
    non-finite floats -> None (strict JSON has no NaN / inf)."""
    if isinstance(value, Mapping):
        return {str(k): to_jsonable(v) for k, v in value.items()}
    if isinstance(value, tuple) and hasattr(value, "_asdict"):
        return to_jsonable(value._asdict())
    if isinstance(value, (list, tuple)):
        return [to_jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return to_jsonable(value.tolist())
    if isinstance(value, np.generic):
        return to_jsonable(value.item())
    if isinstance(value, os.PathLike):
        return os.fspath(value)
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def write_json(path: str | os.PathLike, value: Any, indent: int | None = 2,
               default: Callable[[Any], Any] | None = None) -> None:
    """Write ``to_jsonable(value)`` as strict JSON to ``path`` atomically (:func:`atomic_path`).

    ``default`` converts values JSON cannot hold (as :func:`json.dumps`'s; e.g. ``str``); None
    raises ``TypeError`` for them."""
    text = json.dumps(to_jsonable(value), indent=indent, allow_nan=False, default=default)
    atomic_write_bytes(path, text.encode())
