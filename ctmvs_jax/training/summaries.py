"""What a run reports: TensorBoard scalars and images (:class:`SummaryWriter`, through
``tensorboardX``, no TensorFlow), the pictures of one sample (:func:`depth_images`) and the
training log (:class:`TrainingLog`: means over every ``log_every`` window, throughput, skipped
steps, the tqdm bar)."""

from __future__ import annotations

import logging
import os
import time
from typing import Mapping

import jax
import numpy as np

logger = logging.getLogger(__name__)

# Depth-error images are drawn from 0 to this many depth intervals.
ERROR_IMAGE_INTERVALS = 8.0

__all__ = ["ERROR_IMAGE_INTERVALS", "SummaryWriter", "depth_images", "sample_images",
           "TrainingLog"]


class SummaryWriter:
    """TensorBoard scalars and images; a no-op on processes other than 0 (``enabled=False``)."""

    def __init__(self, logdir: str | os.PathLike, enabled: bool = True):
        self._writer = None
        if enabled:
            from tensorboardX import SummaryWriter as TBWriter

            self._writer = TBWriter(str(logdir))

    def scalars(self, step: int, values: Mapping[str, float]) -> None:
        if self._writer is not None:
            for key, value in values.items():
                self._writer.add_scalar(key, float(value), int(step))

    def images(self, step: int, images: Mapping[str, np.ndarray]) -> None:
        """``images``: name -> ``[H, W, 3]`` uint8."""
        if self._writer is not None:
            for key, image in images.items():
                self._writer.add_image(key, image, int(step), dataformats="HWC")

    def flush(self) -> None:
        if self._writer is not None:
            self._writer.flush()

    def close(self) -> None:
        if self._writer is not None:
            self._writer.close()


def depth_images(image: np.ndarray, depth: np.ndarray, depth_gt: np.ndarray, mask: np.ndarray,
                 depth_range: tuple[float, float], interval: float) -> dict[str, np.ndarray]:
    """TensorBoard images of one sample: reference image ``[3, H, W]`` in [0, 1], predicted /
    GT depth ``[H, W]`` coloured over ``depth_range``, and the error (0 to
    ``ERROR_IMAGE_INTERVALS`` intervals) on valid pixels (others in the previews' invalid
    colour, :func:`ctmvs_jax.visualize.colorize`)."""
    from ctmvs_jax.visualize import colorize

    valid = mask > 0.5
    lo, hi = depth_range
    return {
        "ref_image": (np.clip(np.moveaxis(image, 0, -1), 0, 1) * 255).astype(np.uint8),
        "depth_pred": colorize(depth, lo, hi, "viridis"),
        "depth_gt": colorize(depth_gt, lo, hi, "viridis", mask=valid),
        "depth_error": colorize(np.abs(depth - depth_gt), 0.0, ERROR_IMAGE_INTERVALS * interval,
                                "magma", mask=valid),
    }


def sample_images(batch: Mapping, depth: np.ndarray) -> dict[str, np.ndarray]:
    """:func:`depth_images` of the first sample of a pmapped batch (leaves
    ``[devices, B, ...]``; ``depth`` ``[devices, B, H, W]``)."""
    dv = np.asarray(batch["depth_values"][0, 0])
    interval = float(dv[1] - dv[0]) if len(dv) > 1 else 1.0
    return depth_images(np.asarray(batch["images"][0, 0, 0]), np.asarray(depth[0, 0]),
                        np.asarray(batch["depth"]["stage3"][0, 0]),
                        np.asarray(batch["mask"]["stage3"][0, 0]), (float(dv[0]), float(dv[-1])),
                        interval)


def _mean_metrics(history: list) -> dict[str, float]:
    fetched = jax.device_get(history)
    return {k: float(np.mean([m[k][0] for m in fetched])) for k in fetched[0]}


class TrainingLog:
    """Scalars every ``log_every`` iterations (means over the window), skip warnings, the bar.

    Args:
      writer: where the scalars go (``train/<metric>``).
      bar: a tqdm bar (disabled: the same line goes to the log).
      global_batch: samples per step over all devices (throughput).
      skipped: skipped steps so far (a resumed run's).
    """

    def __init__(self, writer: SummaryWriter, bar, log_every: int, global_batch: int,
                 skipped: int):
        self.writer, self.bar = writer, bar
        self.log_every, self.global_batch = log_every, global_batch
        self.window, self.start, self.skipped = [], time.perf_counter(), skipped
        self.history = []

    def step(self, iteration: int, metrics, skipped_steps, last: bool) -> None:
        """Record one step's (replicated) ``metrics``; ``skipped_steps`` the state's count."""
        self.window.append(metrics)
        self.bar.update(1)
        due = last or (self.log_every > 0 and iteration % self.log_every == 0)
        if not due:
            return
        means = _mean_metrics(self.window)
        skipped = int(np.asarray(jax.device_get(skipped_steps)).reshape(-1)[0])
        means["skipped_steps"] = skipped
        means["throughput/samples_per_s"] = (len(self.window) * self.global_batch
                                             / max(time.perf_counter() - self.start, 1e-9))
        if skipped > self.skipped:
            logger.warning("iteration %d: %d step(s) with a non-finite loss or gradient skipped "
                           "(state left untouched; %d in total)", iteration,
                           skipped - self.skipped, skipped)
        self.writer.scalars(iteration, {f"train/{k}": v for k, v in means.items()})
        self.history.append((iteration, means))
        self.bar.set_postfix(loss=f"{means['loss/total']:.3f}",
                             samples_s=f"{means['throughput/samples_per_s']:.2f}")
        if self.bar.disable:  # no bar: the same line in the log
            logger.info("iteration %d: loss %.4f, stage3 abs error %.4g, %.3f samples/s",
                        iteration, means["loss/total"], means["stage3/abs_depth_error"],
                        means["throughput/samples_per_s"])
        self.window, self.start, self.skipped = [], time.perf_counter(), skipped
