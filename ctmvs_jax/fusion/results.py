"""The fused point cloud (:class:`FusionResult`) and how the per-view device results become one.

Every method returns, per reference view, ``(final [H, W], photo [H, W], geo [H, W], points
[H, W, 3], count [H, W][, colours [H, W, 3]])`` on the device; :func:`assemble` pulls them to
the host, keeps the masked points and writes the summary.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np

from .config import FusionConfig, method_thresholds

__all__ = ["FusionResult", "colors_to_uint8", "assemble", "relabel_views"]


@dataclass
class FusionResult:
    """A fused point cloud.

    Attributes:
      points: ``[P, 3]`` float32 world coordinates, grouped by reference view (in ``pairs``
        order; gipuma: ascending view index), row-major pixel order within a view.
      colors: ``[P, 3]`` uint8 RGB.
      view_masks: ``[V, H, W]`` bool, the pixels that produced a point (final masks).
      photo_masks: ``[V, H, W]`` bool, the photometric masks.
      geo_masks: ``[V, H, W]`` bool, the geometric masks (before the photometric mask; gipuma:
        enough consistent views, before the used-pixel exclusion).
      source_view: ``[P]`` int32, the reference view of each point.
      summary: points per view, method, thresholds, mask ratios (JSON-serialisable).
      view_ids: the view id of each mask row (None: row ``v`` is view ``v``); see
        :func:`relabel_views`.
    """

    points: np.ndarray
    colors: np.ndarray
    view_masks: np.ndarray
    photo_masks: np.ndarray
    geo_masks: np.ndarray
    source_view: np.ndarray
    summary: dict = field(default_factory=dict)
    view_ids: tuple[int, ...] | None = None

    def mask_row(self, view: int) -> int:
        """The row of the mask arrays that holds ``view``."""
        return int(view) if self.view_ids is None else self.view_ids.index(int(view))


def colors_to_uint8(colors: np.ndarray) -> np.ndarray:
    """Float [0, 1] colours -> uint8 by truncation, as the official ``(color * 255).astype(np.uint8)``."""
    return np.clip(np.asarray(colors, np.float32) * 255.0, 0.0, 255.0).astype(np.uint8)


def assemble(outputs, images: np.ndarray, shape: tuple[int, int, int], config: FusionConfig,
             colour_from_reference: bool) -> FusionResult:
    """Pull the per-view device results to the host and concatenate the masked points.

    Args:
      outputs: ``[(ref, (final, photo, geo, points, count[, colours])), ...]`` per reference
        view, ``[H, W]`` masks, ``[H, W, 3]`` points / colours.
      images: ``[V, H, W, 3]`` float RGB in [0, 1].
      shape: ``(V, H, W)``.
      config: the thresholds (for the summary).
      colour_from_reference: colour each point by its reference pixel (normal / dynamic);
        False takes the method's averaged ``colours`` (gipuma).
    Returns:
      :class:`FusionResult`.
    """
    num_views, height, width = shape
    view_masks = np.zeros(shape, bool)
    photo_masks = np.zeros(shape, bool)
    geo_masks = np.zeros(shape, bool)
    points, colors, source = [], [], []
    per_view = {}
    for ref, out in outputs:
        final, photo, geo, xyz = (np.asarray(a) for a in out[:4])
        view_masks[ref], photo_masks[ref], geo_masks[ref] = final, photo, geo
        points.append(xyz[final].astype(np.float32))
        rgb = images[ref][final] if colour_from_reference else np.asarray(out[5])[final]
        colors.append(colors_to_uint8(rgb))
        source.append(np.full(int(final.sum()), ref, np.int32))
        per_view[int(ref)] = {
            "points": int(final.sum()),
            "photo_ratio": float(photo.mean()),
            "geo_ratio": float(geo.mean()),
            "final_ratio": float(final.mean()),
        }
    points = np.concatenate(points) if points else np.zeros((0, 3), np.float32)
    colors = np.concatenate(colors) if colors else np.zeros((0, 3), np.uint8)
    source = np.concatenate(source) if source else np.zeros((0,), np.int32)
    summary = {
        "method": config.method,
        "thresholds": method_thresholds(config),
        "config": dataclasses.asdict(config),
        "num_views": num_views,
        "resolution": [height, width],
        "total_points": int(len(points)),
        "points_per_view": {v: d["points"] for v, d in per_view.items()},
        "views": per_view,
    }
    return FusionResult(points, colors, view_masks, photo_masks, geo_masks, source, summary)


def relabel_views(result: FusionResult, view_ids) -> FusionResult:
    """``result`` of views fused as rows ``0..V-1`` (compact arrays) with row ``i`` named view
    ``view_ids[i]``: ``source_view`` and the summary's per-view keys become those ids; the masks
    stay compact (:meth:`FusionResult.mask_row` finds a view's row)."""
    ids = tuple(int(v) for v in view_ids)
    if len(ids) != len(result.view_masks):
        raise ValueError(f"relabel_views: {len(ids)} view ids for {len(result.view_masks)} mask "
                         f"rows")
    lookup = np.asarray(ids, np.int32)
    summary = dict(result.summary)
    for key in ("points_per_view", "views"):
        if key in summary:
            summary[key] = {ids[int(row)]: value for row, value in summary[key].items()}
    return dataclasses.replace(result, source_view=lookup[result.source_view], summary=summary,
                               view_ids=ids)
