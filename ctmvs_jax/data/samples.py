"""Building blocks of a loader sample: per-stage projection matrices and GT pyramids, depth
hypotheses, the evaluation resize and the DTU high-resolution preparation -- each exactly as the
official (CasMVSNet / TransMVSNet / CT-MVSNet) loaders compute it.

The sample every loader returns (numpy, no batch dimension; ``N`` views, view 0 the reference)::

    images         float32 [N, 3, H, W] in [0, 1]
    proj_matrices  {"stage1"|"stage2"|"stage3": float32 [N, 2, 4, 4]}
                   [:, 0] = world-to-camera extrinsic; [:, 1, :3, :3] = intrinsic at the stage's
                   resolution (H/4, H/2, H); stages 2/3 = rows 0-1 of stage 1's intrinsic x2 / x4
    depth_values   float32 [D]
    depth, mask    {stage: float32 [H/s, W/s]}            reference view (training sets only)
    src_depths, src_masks {stage: float32 [N-1, H/s, W/s]} source views (training sets only)
    scan (str), view_ids int32 [N], image_size int32 [2]  evaluation sets only
"""

from __future__ import annotations

import cv2
import numpy as np

STAGES = ("stage1", "stage2", "stage3")
STAGE_SCALE = {"stage1": 4, "stage2": 2, "stage3": 1}  # image size / stage size

__all__ = ["STAGES", "STAGE_SCALE", "stage_proj_matrices", "nearest_pyramid", "depth_hypotheses",
           "scaled_size", "scale_mvs_input", "resize_to", "prepare_dtu_hr", "stack_pyramids",
           "finite_ground_truth"]


def stage_proj_matrices(extrinsics: np.ndarray, intrinsics_stage1: np.ndarray) -> dict[str, np.ndarray]:
    """``{stage: [N, 2, 4, 4]}`` from extrinsics ``[N, 4, 4]`` and 1/4-resolution intrinsics ``[N, 3, 3]``.

    As the official loaders: slot 1 is zero but for the 3x3 intrinsic; stages 2 and 3 multiply
    its rows 0-1 by 2 and 4.
    """
    n = len(extrinsics)
    stage1 = np.zeros((n, 2, 4, 4), np.float32)
    stage1[:, 0] = extrinsics
    stage1[:, 1, :3, :3] = intrinsics_stage1
    out = {"stage1": stage1}
    for stage, factor in (("stage2", 2.0), ("stage3", 4.0)):
        m = stage1.copy()
        m[:, 1, :2, :] = stage1[:, 1, :2, :] * np.float32(factor)
        out[stage] = m
    return out


def nearest_pyramid(array: np.ndarray) -> dict[str, np.ndarray]:
    """``{stage1: [H/4, W/4], stage2: [H/2, W/2], stage3: [H, W]}`` by ``cv2.INTER_NEAREST``
    (which picks pixel ``s*i``: consistent with the x1/4, x1/2 intrinsics on integer centres)."""
    h, w = array.shape[:2]
    return {
        "stage1": cv2.resize(array, (w // 4, h // 4), interpolation=cv2.INTER_NEAREST),
        "stage2": cv2.resize(array, (w // 2, h // 2), interpolation=cv2.INTER_NEAREST),
        "stage3": array,
    }


def stack_pyramids(pyramids: list[dict[str, np.ndarray]], height: int, width: int) -> dict[str, np.ndarray]:
    """Stack per-view pyramids into ``{stage: [V, H/s, W/s]}`` (``V`` may be 0)."""
    out = {}
    for stage in STAGES:
        s = STAGE_SCALE[stage]
        shape = (len(pyramids), height // s, width // s)
        out[stage] = (np.stack([p[stage] for p in pyramids]).astype(np.float32) if pyramids
                      else np.zeros(shape, np.float32))
    return out


def depth_hypotheses(depth_min: float, interval: float, num_depth: int,
                     half_open_end: bool = False) -> np.ndarray:
    """The ``num_depth`` sweep values ``depth_min + i * interval`` (float32, official rounding).

    ``half_open_end=False`` is the training loaders' ``np.arange(min, min + interval * D, interval)``
    (whose float rounding can yield D + 1 values; the extra one is dropped), ``True`` the
    evaluation loaders' ``np.arange(min, interval * (D - 0.5) + min, interval)``.
    """
    end = depth_min + interval * (num_depth - 0.5) if half_open_end else depth_min + interval * num_depth
    values = np.arange(depth_min, end, interval, dtype=np.float32)[:num_depth]
    if len(values) != num_depth:  # pragma: no cover - only with a non-positive interval
        raise ValueError(f"depth_hypotheses: expected {num_depth} values from min={depth_min}, "
                         f"interval={interval}, got {len(values)}")
    return values


def scaled_size(h: int, w: int, max_h: int, max_w: int, base: int = 32) -> tuple[int, int]:
    """``(height, width)`` :func:`scale_mvs_input` gives an ``h x w`` image; ValueError when a
    side would be below ``base``."""
    if h > max_h or w > max_w:
        scale = 1.0 * max_h / h
        if scale * w > max_w:
            scale = 1.0 * max_w / w
        new_w, new_h = scale * w // base * base, scale * h // base * base
    else:
        new_w, new_h = 1.0 * w // base * base, 1.0 * h // base * base
    if new_w < base or new_h < base:
        raise ValueError(f"expected an image that fits data.max_h x max_w = {max_h}x{max_w} with "
                         f"sides >= {base} after flooring to multiples of {base}; a {h}x{w} image "
                         f"would be resized to {int(new_h)}x{int(new_w)}")
    return int(new_h), int(new_w)


def scale_mvs_input(image: np.ndarray, intrinsic: np.ndarray, max_w: int, max_h: int,
                    base: int = 32) -> tuple[np.ndarray, np.ndarray]:
    """The evaluation resize (``general_eval.scale_mvs_input``): fit in ``max_h x max_w`` keeping
    the aspect ratio, floor both sides to multiples of ``base`` (:func:`scaled_size`),
    ``cv2.resize`` (bilinear), and scale row 0 / row 1 of ``intrinsic`` by the width / height
    ratios."""
    h, w = image.shape[:2]
    return resize_to(image, intrinsic, *scaled_size(h, w, max_h, max_w, base))


def resize_to(image: np.ndarray, intrinsic: np.ndarray, height: int, width: int):
    """``cv2.resize`` to ``height x width`` and scale the intrinsic rows 0 / 1 to match."""
    h, w = image.shape[:2]
    k = np.array(intrinsic, dtype=np.float32, copy=True)
    if (h, w) == (height, width):
        return image, k
    k[0, :] *= np.float32(width / w)
    k[1, :] *= np.float32(height / h)
    return cv2.resize(image, (width, height)), k


def prepare_dtu_hr(array: np.ndarray, height: int, width: int) -> np.ndarray:
    """DTU's Depths_raw preparation: 1600x1200 -> nearest 800x600 -> centre crop ``height x width``.

    The crop starts at ``((h - height) // 2, (w - width) // 2)`` of the halved map, as the official
    ``prepare_img`` (which hard-codes 512 x 640).
    """
    h, w = array.shape[:2]
    if h % 2 == 0 and w % 2 == 0:
        # cv2.INTER_NEAREST at exactly 1/2 picks pixel 2i: a strided view, no copy of the raw map.
        half = array[::2, ::2]
    else:
        half = cv2.resize(np.ascontiguousarray(array), (w // 2, h // 2), interpolation=cv2.INTER_NEAREST)
    hh, ww = half.shape[:2]
    if hh < height or ww < width:
        raise ValueError(f"prepare_dtu_hr: a {h}x{w} map halves to {hh}x{ww}, smaller than the "
                         f"{height}x{width} crop")
    y, x = (hh - height) // 2, (ww - width) // 2
    return np.ascontiguousarray(half[y:y + height, x:x + width])


def finite_ground_truth(depth: np.ndarray, mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """GT ``depth`` with its non-finite values (NaN / inf: "no depth" as some tools write it) set
    to 0 and cleared from ``mask`` (same shape, dtype kept); unchanged when all are finite.

    A NaN GT depth would otherwise reach the losses and metrics, where ``0 * NaN`` is NaN even
    at masked-out pixels (e.g. the FM loss's source depths, the validation's error sums).
    """
    finite = np.isfinite(depth)
    if finite.all():
        return depth, mask
    return (np.where(finite, depth, 0).astype(depth.dtype),
            np.where(finite, mask, 0).astype(mask.dtype))
