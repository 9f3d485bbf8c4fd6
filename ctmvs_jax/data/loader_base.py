"""The machinery every MVS loader shares (:class:`MVSDataset`): view selection from ``pair.txt``
files with the ``few_views`` rule, camera caching, ``len`` / ``getitem``, the up-front input check
(:meth:`MVSDataset.validate`), and small value checks of the loaders.

The loaders themselves are in :mod:`ctmvs_jax.data.datasets`.
"""

from __future__ import annotations

import logging
import os
from collections import Counter
from pathlib import Path
from typing import Callable, Literal, NamedTuple, Sequence

import numpy as np

from ..config import ConfigError, DataConfig
from . import io
from .io import Camera, MVSFormatError

# The loaders' logger (one name for all of them, as before the split into modules).
logger = logging.getLogger("ctmvs_jax.data.datasets")

FewViews = Literal["pad", "skip", "shrink"]

__all__ = ["FewViews", "IMAGE_SUFFIXES", "positive_field", "check_image_size", "view_image",
           "intrinsic_quarter", "Meta", "MVSDataset"]

#: Suffixes of a view's image ``{vid:08}<suffix>``: the official ``.jpg`` first, then what other
#: tools write (the evaluation layouts; first match wins).
IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".JPG", ".JPEG", ".PNG")


def positive_field(value: float, field: str, loader: str) -> float:
    """``value`` if it is a finite number > 0, else ConfigError naming ``data.field`` (for values
    passed to a loader directly; :class:`DataConfig` checks its own)."""
    if not (np.isfinite(value) and value > 0):  # (also refuses NaN)
        raise ConfigError(f"{loader}: data.{field}={value!r}: expected a positive number")
    return value


def check_image_size(path: Path, shape: tuple[int, ...], expected: tuple[int, int], what: str) -> None:
    """MVSFormatError naming ``path`` unless ``shape[:2] == expected`` (``(H, W)``)."""
    if tuple(shape[:2]) != tuple(expected):
        raise MVSFormatError(path, None, f"expected a {expected[0]}x{expected[1]} {what}, got "
                                         f"{shape[0]}x{shape[1]}")


def view_image(folders: Sequence[Path], vid: int) -> Path:
    """The image of view ``vid``: ``{vid:08}`` with the first of :data:`IMAGE_SUFFIXES` that
    exists, in the first of ``folders`` holding one (e.g. ``images_post`` before ``images``).

    Raises FileNotFoundError naming the official ``.jpg`` path of the last folder and the other
    suffixes tried.
    """
    name = f"{vid:08d}"
    for folder in folders:
        for suffix in IMAGE_SUFFIXES:
            if (folder / (name + suffix)).is_file():
                return folder / (name + suffix)
    raise FileNotFoundError(f"missing image: expected {(folders[-1] / (name + '.jpg')).resolve()} "
                            f"(also looked for {', '.join(IMAGE_SUFFIXES[1:])}"
                            + (f" and in {folders[0].resolve()}" if len(folders) > 1 else "") + ")")


class Meta(NamedTuple):
    """One sample: a scan, a lighting condition (DTU training only) and the view ids."""

    scan: str
    light: int | None
    view_ids: tuple[int, ...]


def intrinsic_quarter(k: np.ndarray) -> np.ndarray:
    """A copy of the 3x3 ``k`` with its first two rows divided by 4 (stage 1's resolution)."""
    k = np.array(k, dtype=np.float32, copy=True)
    k[:2, :] /= 4.0
    return k


class MVSDataset:
    """Common machinery: view selection from ``pair.txt`` files, camera caching, ``len``/``getitem``.

    Subclasses set ``self.metas`` via :meth:`_add_views` and implement :meth:`_load`.
    """

    #: what the official loader of this data set does with short source lists
    few_views_default: FewViews = "pad"

    def __init__(self, config: DataConfig, split: str, num_views: int | None = None,
                 num_depth: int | None = None, few_views: FewViews | None = None):
        self.config = config
        self.split = split
        self.num_views = int(num_views if num_views is not None else config.num_views)
        self.num_depth = int(num_depth if num_depth is not None else config.num_depth)
        self.few_views = few_views or self.few_views_default
        if self.num_views < 2:
            raise ValueError(f"{type(self).__name__}: expected num_views >= 2 (a reference and at "
                             f"least one source view), got {self.num_views}")
        if self.num_depth < 2:
            raise ConfigError(f"{type(self).__name__}: data.num_depth={self.num_depth!r}: expected "
                              f"at least 2 depth planes")
        if self.few_views not in ("pad", "skip", "shrink"):
            raise ValueError(f"{type(self).__name__}: few_views must be 'pad', 'skip' or 'shrink', "
                             f"got {self.few_views!r}")
        self.root = Path(config.root)
        self.metas: list[Meta] = []
        self._short: Counter = Counter()
        self._empty: Counter = Counter()
        self._cams: dict[Path, Camera] = {}

    # -- building the sample list ------------------------------------------------------------
    def _add_views(self, scan: str, pairs: list[io.Pair], lights: Sequence[int | None] = (None,)) -> None:
        need = self.num_views - 1
        for ref, srcs, _ in pairs:
            if not srcs:
                self._empty[scan] += 1
                continue
            if len(srcs) < need:
                self._short[scan] += 1
                if self.few_views == "skip":
                    continue
                if self.few_views == "pad":
                    srcs = list(srcs) + [srcs[0]] * (need - len(srcs))
            views = (ref, *srcs[:need])
            self.metas.extend(Meta(scan, light, views) for light in lights)

    def _report(self) -> None:
        """Say once what happened to short source lists."""
        name = type(self).__name__
        if self._short:
            action = {"pad": "padded by repeating the first source view (as general_eval)",
                      "skip": "skipped (as the official bld_train loader)",
                      "shrink": "given fewer views (as tnt_eval)"}[self.few_views]
            detail = ", ".join(f"{scan}: {n}" for scan, n in sorted(self._short.items()))
            logger.warning("%s(%s): %d reference views have fewer than num_views-1=%d source views "
                           "and were %s [%s]", name, self.split, sum(self._short.values()),
                           self.num_views - 1, action, detail)
        if self._empty:
            logger.warning("%s(%s): dropped %d reference views without any source view [%s]", name,
                           self.split, sum(self._empty.values()),
                           ", ".join(f"{s}: {n}" for s, n in sorted(self._empty.items())))
        if not self.metas:
            raise ValueError(f"{name}({self.split}) under {self.root.resolve()}: no samples "
                             f"({self._no_samples_reason()})")

    def _no_samples_reason(self) -> str:
        """Why :meth:`_add_views` kept no sample, for the error."""
        short, empty = sum(self._short.values()), sum(self._empty.values())
        if short and self.few_views == "skip":
            return (f"{short} reference views have fewer than num_views-1={self.num_views - 1} "
                    f"source views in pair.txt and were skipped (few_views='skip'"
                    + (f"; {empty} have none" if empty else "") + "): lower num_views or pass "
                    "few_views='pad'")
        if empty:
            return f"all {empty} reference views have no source view in pair.txt"
        return "the scan list is empty or pair.txt lists no view"

    def _scan_names(self, names: Sequence[str]) -> list[str]:
        """``names`` as folder names under the root, each once: a trailing ``/`` dropped (shell
        completion writes ``scan1/``, which named the outputs ``scan1/.ply``); ValueError for a
        name that is no single folder name (a path, ``..``)."""
        clean = []
        for name in names:
            stripped = str(name).rstrip("/" + os.sep)
            if stripped in ("", ".", "..") or "/" in stripped or os.sep in stripped:
                raise ValueError(f"{type(self).__name__}: scan name {str(name)!r}: expected the "
                                 f"name of one folder under {self.root.resolve()} (e.g. "
                                 f"'scan1'), not a path")
            clean.append(stripped)
        return list(dict.fromkeys(clean))

    def _camera(self, path: Path) -> Camera:
        cam = self._cams.get(path)
        if cam is None:
            cam = self._cams[path] = io.read_cam(path)
        return cam

    def _scan_list(self, list_file: str | None, packaged: tuple[str, str] | None,
                   fallback: Path | None = None) -> list[str]:
        if list_file:
            return io.read_list(list_file)
        if fallback is not None:
            return io.read_list(fallback)
        return io.read_list(io.packaged_list(*packaged))

    # -- access --------------------------------------------------------------------------------
    def __len__(self) -> int:
        return len(self.metas)

    def __getitem__(self, index: int) -> dict:
        if not -len(self.metas) <= index < len(self.metas):
            raise IndexError(f"{type(self).__name__}: index {index} out of range for "
                             f"{len(self.metas)} samples")
        return self._load(self.metas[index])

    def _load(self, meta: Meta) -> dict:  # pragma: no cover - abstract
        raise NotImplementedError

    def validate(self, decode: bool = True) -> int:
        """Check every input of every sample before anything is compiled; returns the view count.

        Per view, once: the image (decoded strictly, :func:`io.check_image`, or with
        ``decode=False`` its existence and header size only, :func:`io.image_header_size`: the
        training set-up's check of thousands of views), the cam and its sweep, the GT the loader
        reads (depth-map headers vs file size, masks). Raises MVSFormatError / FileNotFoundError naming the file
        (``pair.txt``: the constructor's).
        """
        views = {(m.scan, m.light, vid) for m in self.metas for vid in m.view_ids}
        image_size = io.check_image if decode else io.image_header_size
        for view in sorted(views, key=str):
            self._check_view(*view, image_size)
        return len(views)

    def _check_view(self, scan: str, light: int | None, vid: int,
                    image_size: Callable[..., tuple[int, int]]) -> None:  # pragma: no cover
        """Check one view's files; ``image_size(path, what)`` gives an image's ``(H, W)`` (decoded
        strictly or read from its header, as :meth:`validate` was asked)."""
        raise NotImplementedError
