"""The Predictor: the network over reference views, compiled once per input shape, on one or
several local devices, with the official test-time confidence.

- :class:`Predictor`: ``model.apply`` compiled ahead of time per input shape (an explicit cache
  keyed by ``(N, H, W, D)``), ``jax.pmap``-ed over the local devices when there are several
  (reference views batched across devices, the last batch padded by repetition).
- Per view it returns (:class:`Prediction`) the full-resolution depth and the **product
  confidence** of the official ``test.py``: ``conf3 * resize(conf1) * resize(conf2)``
  (:func:`fused_confidence`), where ``resize`` is ``cv2.resize`` with its default
  ``INTER_LINEAR`` (half-pixel centres, edge clamping; :func:`resize_bilinear_cv2` reproduces
  it on device; the network's own resize with PyTorch's convention is
  :func:`ctmvs_jax.geometry.resize_bilinear`).

Weights come from :mod:`ctmvs_jax.weights`; writing a scene's outputs is
:mod:`ctmvs_jax.scene_outputs`, the evaluation of whole scenes :mod:`ctmvs_jax.evaluation`.
"""

from __future__ import annotations

import collections
import logging
import time
from typing import Any, Callable, Mapping, NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from ctmvs_jax.config import CTMVSNetConfig
from ctmvs_jax.model import CTMVSNet

logger = logging.getLogger(__name__)

__all__ = ["resize_bilinear_cv2", "fused_confidence", "Prediction", "ForwardFn", "make_forward",
           "Predictor"]


def _linear_taps(size_in: int, size_out: int):
    """Source indices and weights of ``cv2.resize(INTER_LINEAR)`` along one axis.

    ``x = (i + 0.5) * size_in / size_out - 0.5``; left of the first centre the first pixel is
    taken, right of the last centre the last one (cv2's clamping).
    """
    x = (np.arange(size_out, dtype=np.float64) + 0.5) * (size_in / size_out) - 0.5
    lo = np.floor(x).astype(np.int64)
    frac = (x - lo).astype(np.float32)
    frac[lo < 0] = 0.0
    lo = np.maximum(lo, 0)
    frac[lo >= size_in - 1] = 0.0
    lo = np.minimum(lo, size_in - 1)
    return lo, np.minimum(lo + 1, size_in - 1), frac


def resize_bilinear_cv2(x: jax.Array, size: tuple[int, int]) -> jax.Array:
    """Resize ``x [..., h, w]`` to ``[..., H, W]`` as ``cv2.resize(x, (W, H))`` (its default
    ``INTER_LINEAR``: half-pixel centres, edge clamping; horizontal pass first, float32 weights).

    For upsampling this is also ``F.interpolate(bilinear, align_corners=False)``. No
    antialiasing (unlike ``jax.image.resize`` when shrinking).
    """
    height, width = size
    x0, x1, fx = _linear_taps(x.shape[-1], width)
    y0, y1, fy = _linear_taps(x.shape[-2], height)
    rows = jnp.take(x, x0, axis=-1) * (1.0 - fx) + jnp.take(x, x1, axis=-1) * fx
    fy = fy[:, None]
    return jnp.take(rows, y0, axis=-2) * (1.0 - fy) + jnp.take(rows, y1, axis=-2) * fy


def fused_confidence(stage_confidences: Sequence[jax.Array], size: tuple[int, int]) -> jax.Array:
    """The official test-time confidence: the last stage's confidence times every earlier
    stage's, each resized to ``size`` (:func:`resize_bilinear_cv2`).

    Args:
      stage_confidences: per stage ``[..., H_s, W_s]`` (coarse to fine).
      size: ``(H, W)`` of the output (the last stage's).
    Returns:
      ``[..., H, W]``: ``conf3 * conf1 * conf2`` in ``test.py``'s multiplication order.
    """
    *earlier, last = stage_confidences
    out = last if tuple(last.shape[-2:]) == tuple(size) else resize_bilinear_cv2(last, size)
    for conf in earlier:
        out = out * resize_bilinear_cv2(conf, size)
    return out


class Prediction(NamedTuple):
    """The network's output for one reference view (numpy, float32).

    Fields: ``depth [H, W]`` (last stage, full input resolution), ``confidence [H, W]`` (the
    product confidence, :func:`fused_confidence`), ``stage_confidences`` (per stage at its own
    resolution ``[H/4, W/4]``, ``[H/2, W/2]``, ``[H, W]``).
    """

    depth: np.ndarray
    confidence: np.ndarray
    stage_confidences: tuple[np.ndarray, ...]


ForwardFn = Callable[[Any, Any, Any, Any], Mapping[str, Any]]


def make_forward(model: CTMVSNet) -> ForwardFn:
    """``forward(variables, images [B, N, 3, H, W], proj {stage: [B, N, 2, 4, 4]},
    depth_values [B, D]) -> {"depth" [B, H, W], "confidence" [B, H, W], "stage_confidences"}``
    in eval mode (BatchNorm running statistics)."""

    def forward(variables, images, proj_matrices, depth_values):
        outputs = model.apply(variables, images, proj_matrices, depth_values, train=False)
        stages = tuple(outputs[f"stage{s + 1}"]["photometric_confidence"]
                       for s in range(model.config.num_stages))
        depth = outputs["depth"]
        return {"depth": depth, "confidence": fused_confidence(stages, depth.shape[-2:]),
                "stage_confidences": stages}

    return forward


def _shape_key(sample: Mapping) -> tuple[int, int, int, int]:
    n, channels, h, w = np.shape(sample["images"])
    if channels != 3:
        raise ValueError(f"Predictor: expected images [N, 3, H, W] per sample, got "
                         f"{np.shape(sample['images'])}")
    return n, h, w, int(np.shape(sample["depth_values"])[-1])


def _stack(samples: Sequence[Mapping]) -> tuple[np.ndarray, dict, np.ndarray]:
    images = np.stack([np.asarray(s["images"], np.float32) for s in samples])
    proj = {k: np.stack([np.asarray(s["proj_matrices"][k], np.float32) for s in samples])
            for k in samples[0]["proj_matrices"]}
    depth_values = np.stack([np.asarray(s["depth_values"], np.float32) for s in samples])
    return images, proj, depth_values


class Predictor:
    """Batched, compiled inference over one or several local devices.

    Args:
      variables: ``{"params", "batch_stats"}`` (e.g. :func:`ctmvs_jax.weights.load_variables`).
      model_config: the architecture (ignored when ``forward_fn`` is given).
      forward_fn: replaces :func:`make_forward` (same signature), e.g. for tests.
      devices: default ``jax.local_devices()``; with more than one, ``jax.pmap`` over them.
      per_device_batch: reference views per device per call.

    :meth:`predict` groups samples by input shape ``(N, H, W, D)``; each group runs in batches
    of :attr:`batch_size` (``devices x per_device_batch``), the last one padded by repeating its
    final sample. A shape is compiled once (ahead of time) and cached; :attr:`compile_seconds`
    records the cost per shape.
    """

    def __init__(self, variables: Mapping, model_config: CTMVSNetConfig | None = None, *,
                 forward_fn: ForwardFn | None = None, devices: Sequence[Any] | None = None,
                 per_device_batch: int = 1):
        if per_device_batch < 1:
            raise ValueError(f"Predictor: per_device_batch must be >= 1, got {per_device_batch}")
        self.devices = list(devices) if devices is not None else jax.local_devices()
        self.per_device_batch = int(per_device_batch)
        self.model_config = model_config or CTMVSNetConfig()
        self.forward_fn = forward_fn or make_forward(CTMVSNet(self.model_config))
        variables = {k: variables[k] for k in ("params", "batch_stats") if k in variables}
        if self.num_devices > 1:
            from flax.jax_utils import replicate

            self._variables = replicate(variables, self.devices)
            self._mapped = jax.pmap(self.forward_fn, devices=self.devices)
        else:
            self._variables = jax.device_put(variables, self.devices[0])
            self._mapped = jax.jit(self.forward_fn)
        self._compiled: dict[tuple, Any] = {}
        self.compile_seconds: dict[tuple, float] = {}

    @property
    def num_devices(self) -> int:
        return len(self.devices)

    def with_variables(self, variables: Mapping) -> "Predictor":
        """The same network with other weights of the same shapes (e.g. a second checkpoint),
        sharing this predictor's compiled executables: no recompilation."""
        other = object.__new__(Predictor)
        other.__dict__.update(self.__dict__)
        variables = {k: variables[k] for k in ("params", "batch_stats") if k in variables}
        if jax.tree.structure(variables) != jax.tree.structure(
                {k: self._variables[k] for k in variables}):
            raise ValueError("Predictor.with_variables: the variables' tree differs from the "
                             "compiled model's")
        if self.num_devices > 1:
            from flax.jax_utils import replicate

            other._variables = replicate(variables, self.devices)
        else:
            other._variables = jax.device_put(variables, self.devices[0])
        return other

    @property
    def batch_size(self) -> int:
        """Reference views per compiled call: ``num_devices * per_device_batch``."""
        return self.num_devices * self.per_device_batch

    @property
    def compiled_shapes(self) -> tuple[tuple[int, int, int, int], ...]:
        """The ``(N, H, W, D)`` input shapes compiled so far."""
        return tuple(self._compiled)

    def _device_layout(self, array: np.ndarray) -> np.ndarray:
        if self.num_devices == 1:
            return array
        return array.reshape((self.num_devices, self.per_device_batch) + array.shape[1:])

    def _executable(self, key: tuple, args: tuple):
        compiled = self._compiled.get(key)
        if compiled is None:
            start = time.perf_counter()
            compiled = self._mapped.lower(self._variables, *args).compile()
            self.compile_seconds[key] = time.perf_counter() - start
            logger.info("compiled the forward pass for (N, H, W, D)=%s in %.1f s", key,
                        self.compile_seconds[key])
            self._compiled[key] = compiled
        return compiled

    def _run(self, key: tuple, samples: Sequence[Mapping]) -> list[Prediction]:
        count = len(samples)
        padded = list(samples) + [samples[-1]] * (self.batch_size - count)
        args = jax.tree.map(self._device_layout, _stack(padded))
        out = jax.device_get(self._executable(key, args)(self._variables, *args))
        def flat(a):  # [devices, per device, h, w] or [batch, h, w] -> [batch, h, w]
            a = np.asarray(a)
            return a.reshape((self.batch_size,) + a.shape[-2:])

        depth, conf = flat(out["depth"]), flat(out["confidence"])
        stages = [flat(c) for c in out["stage_confidences"]]
        return [Prediction(depth[i], conf[i], tuple(c[i] for c in stages)) for i in range(count)]

    def predict(self, samples: Sequence[Mapping]) -> list[Prediction]:
        """Predict every sample (loader samples: ``images [N, 3, H, W]``, ``proj_matrices
        {stage: [N, 2, 4, 4]}``, ``depth_values [D]``), returned in input order."""
        results: list[Prediction | None] = [None] * len(samples)
        groups: dict[tuple, list[int]] = collections.defaultdict(list)
        for i, sample in enumerate(samples):
            groups[_shape_key(sample)].append(i)
        for key, indices in groups.items():
            for start in range(0, len(indices), self.batch_size):
                chunk = indices[start:start + self.batch_size]
                for i, pred in zip(chunk, self._run(key, [samples[i] for i in chunk])):
                    results[i] = pred
        return results
