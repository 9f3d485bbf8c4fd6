"""PNG previews of depth, confidence and depth-error maps, each with a labelled colour bar.

Figures are drawn with matplotlib's object-oriented API on the Agg canvas (no ``pyplot``, no
global state: safe from worker threads and on machines without a display). Every PNG is
written atomically (temp file in the target folder, then ``os.replace``).

- :func:`depth_png`: depth in scene units, robust per-map range (1st-99th percentile) unless
  given; pixels without depth (``<= 0`` or non-finite) in grey.
- :func:`confidence_png`: confidence in [0, 1].
- :func:`error_png`: ``|depth - gt|`` where the GT is valid, clipped at ``max_error``.
- :func:`colorize`: the plain colour mapping (uint8 RGB, no bar) for other uses.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from ctmvs_jax.atomic import atomic_path

__all__ = ["colorize", "robust_range", "save_map_png", "depth_png", "confidence_png",
           "error_png", "panel_grid", "INVALID_COLOR"]

#: RGB in [0, 1] of pixels without a value (no depth / no GT).
INVALID_COLOR = (0.55, 0.55, 0.55)


def robust_range(values: np.ndarray, mask: np.ndarray | None = None,
                 percentiles: tuple[float, float] = (1.0, 99.0)) -> tuple[float, float]:
    """``(lo, hi)`` percentiles of the finite (and masked) ``values``; ``(0, 1)`` if none."""
    values = np.asarray(values, np.float64)
    valid = np.isfinite(values) if mask is None else (np.asarray(mask, bool) & np.isfinite(values))
    if not valid.any():
        return 0.0, 1.0
    lo, hi = np.percentile(values[valid], percentiles)
    if not hi > lo:
        hi = lo + max(abs(lo) * 1e-3, 1e-6)
    return float(lo), float(hi)


def colorize(values: np.ndarray, vmin: float, vmax: float, cmap: str = "viridis",
             mask: np.ndarray | None = None) -> np.ndarray:
    """Map ``values [H, W]`` through ``cmap`` on ``[vmin, vmax]`` -> uint8 RGB ``[H, W, 3]``;
    pixels outside ``mask`` (or non-finite) get :data:`INVALID_COLOR`."""
    from matplotlib import colormaps

    values = np.asarray(values, np.float64)
    valid = np.isfinite(values) if mask is None else (np.asarray(mask, bool) & np.isfinite(values))
    scaled = np.clip((np.nan_to_num(values) - vmin) / max(vmax - vmin, 1e-12), 0.0, 1.0)
    rgb = colormaps[cmap](scaled)[..., :3]
    rgb[~valid] = INVALID_COLOR
    return np.round(rgb * 255.0).astype(np.uint8)


def save_map_png(path: str | os.PathLike, values: np.ndarray, *, vmin: float, vmax: float,
                 cmap: str, label: str, title: str | None = None,
                 mask: np.ndarray | None = None, dpi: int = 100) -> Path:
    """Write ``values [H, W]`` as a colour-mapped image with a vertical colour bar.

    The map is drawn at about one figure pixel per map pixel (at least 3 inches wide, so the
    bar and its labels stay legible on small maps). Returns the path.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    values = np.asarray(values, np.float64)
    if values.ndim != 2:
        raise ValueError(f"save_map_png({os.fspath(path)}): expected a [H, W] map, got shape "
                         f"{values.shape}")
    height, width = values.shape
    valid = np.isfinite(values) if mask is None else (np.asarray(mask, bool) & np.isfinite(values))
    from matplotlib import colormaps

    map_w = max(width / dpi, 2.2)
    fig = Figure(figsize=(map_w + 1.2, map_w * height / width + 0.4), dpi=dpi)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    colormap = colormaps[cmap].with_extremes(bad=INVALID_COLOR)
    image = ax.imshow(np.ma.masked_array(values, ~valid), cmap=colormap, vmin=vmin, vmax=vmax,
                      interpolation="nearest")
    ax.set_axis_off()
    if title:
        ax.set_title(title, fontsize=8)
    bar = fig.colorbar(image, ax=ax, fraction=0.08, pad=0.03)
    bar.set_label(label, fontsize=8)
    bar.ax.tick_params(labelsize=7)
    path = Path(path)
    with atomic_path(path, fsync=False) as tmp:  # previews: no fsync, as before
        fig.savefig(tmp, format="png", dpi=dpi, bbox_inches="tight", pad_inches=0.05)
    return path


def depth_png(path: str | os.PathLike, depth: np.ndarray, vmin: float | None = None,
              vmax: float | None = None, title: str | None = None, unit: str = "mm") -> Path:
    """Depth preview (``turbo``); range: ``vmin``/``vmax`` or the 1-99% of the valid depths."""
    depth = np.asarray(depth)
    valid = np.isfinite(depth) & (depth > 0)
    lo, hi = robust_range(depth, valid)
    return save_map_png(path, depth, vmin=lo if vmin is None else vmin,
                        vmax=hi if vmax is None else vmax, cmap="turbo",
                        label=f"depth ({unit})", title=title, mask=valid)


def confidence_png(path: str | os.PathLike, confidence: np.ndarray,
                   title: str | None = None) -> Path:
    """Confidence preview (``viridis`` on [0, 1])."""
    return save_map_png(path, confidence, vmin=0.0, vmax=1.0, cmap="viridis",
                        label="confidence", title=title)


def error_png(path: str | os.PathLike, depth: np.ndarray, gt: np.ndarray, max_error: float,
              title: str | None = None, unit: str = "mm") -> Path:
    """Absolute depth error ``|depth - gt|`` (``magma``, ``[0, max_error]``) where ``gt > 0``."""
    depth = np.asarray(depth, np.float64)
    gt = np.asarray(gt, np.float64)
    if depth.shape != gt.shape:
        raise ValueError(f"error_png({os.fspath(path)}): depth {depth.shape} and GT {gt.shape} "
                         f"differ in shape")
    valid = np.isfinite(gt) & (gt > 0) & np.isfinite(depth)
    return save_map_png(path, np.abs(depth - gt), vmin=0.0, vmax=float(max_error), cmap="magma",
                        label=f"|depth - GT| ({unit})", title=title, mask=valid)


def panel_grid(rows, gap: int = 6, label_height: int = 16):
    """Rows of labelled panels on white, as one PIL image: ``rows`` is a list of rows, each a
    list of ``(uint8 image [H, W, 3], label)`` of one size; each label is drawn above its panel."""
    from PIL import Image, ImageDraw

    height, width = rows[0][0][0].shape[:2]
    columns = max(len(row) for row in rows)
    canvas = Image.new("RGB", (columns * width + (columns - 1) * gap,
                               len(rows) * (height + label_height) + (len(rows) - 1) * gap), "white")
    draw = ImageDraw.Draw(canvas)
    for r, row in enumerate(rows):
        top = r * (height + label_height + gap)
        for k, (image, text) in enumerate(row):
            if image.shape[:2] != (height, width):
                raise ValueError(f"panel_grid: panel {text!r} is {image.shape[:2]}, expected "
                                 f"{(height, width)} like the first")
            canvas.paste(Image.fromarray(image), (k * (width + gap), top + label_height))
            draw.text((k * (width + gap) + 3, top + 2), text, fill="black")
    return canvas
