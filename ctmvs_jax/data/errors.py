"""The error of a malformed data file (:class:`MVSFormatError`) and the missing-file check every
reader starts with (:func:`require_file`); shared by :mod:`ctmvs_jax.data.io` and
:mod:`ctmvs_jax.data.pfm`, re-exported by the former."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Union

PathLike = Union[str, os.PathLike]

__all__ = ["PathLike", "MVSFormatError", "require_file"]


class MVSFormatError(ValueError):
    """A malformed data file. The message names the file, the (1-based) line and what was expected."""

    def __init__(self, path: PathLike, line: int | None, message: str):
        where = f"{os.fspath(path)}:{line}" if line is not None else os.fspath(path)
        super().__init__(f"{where}: {message}")
        self.path = os.fspath(path)
        self.line = line


def require_file(path: PathLike, what: str = "file") -> Path:
    """Return ``path`` as a ``Path`` or raise ``FileNotFoundError`` with its full absolute path."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"missing {what}: expected {path.resolve()}")
    return path
