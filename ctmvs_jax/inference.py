"""Inference: weights in, per-view depth and confidence maps out, in the official output layout;
then fusion and metrics on what was written.

Pieces:

- **Weights** (:func:`load_variables`): an official PyTorch ``.ckpt`` (needs torch), a
  state_dict ``.npz`` in official key names (:func:`ctmvs_jax.convert.save_state_dict_npz`), a
  Flax msgpack of ``{"params", "batch_stats"}`` (:func:`save_variables_msgpack`), or a directory
  holding an orbax checkpoint of this project's ``train.py`` (delegated to
  ``ctmvs_jax.train.restore_variables``). Everything is checked against the model's variable
  tree and returned as float32 numpy arrays. :func:`random_variables` gives seeded random
  weights without compiling the model's initialisers.
- **Prediction** (:class:`Predictor`): ``model.apply`` compiled once per input shape (an
  explicit cache keyed by ``(N, H, W, D)``), ``jax.pmap``-ed over the local devices when there
  are several (reference views batched across devices, the last batch padded by repetition).
  It returns per view the full-resolution depth and the **product confidence** of the official
  ``test.py``: ``conf3 * resize(conf1) * resize(conf2)``, where ``resize`` is ``cv2.resize`` with
  its default ``INTER_LINEAR`` (half-pixel centres, edge clamping; :func:`resize_bilinear`
  reproduces it on device).
- **Writing a scene** (:func:`infer_scene`): for every reference view, as ``test.py``::

      OUT/{scan}/depth_est/{vid:08}.pfm      depth at the (resized) input resolution
      OUT/{scan}/confidence/{vid:08}.pfm     the product confidence
      OUT/{scan}/cams/{vid:08}_cam.txt       extrinsic + intrinsic at that resolution (+ sweep)
      OUT/{scan}/images/{vid:08}.jpg         the resized reference image the network saw

  and PNG previews with colour bars (:mod:`ctmvs_jax.visualize`): ``depth_est/{vid:08}.png``,
  ``confidence/{vid:08}_final.png`` (optionally ``_1/_2/_3`` per stage) and, where a GT depth
  map exists, ``depth_error/{vid:08}.png``. Every file is written atomically (temp file in the
  same folder, fsync, ``os.replace``): a crash never leaves a truncated PFM.
- **Fusion and metrics** (:func:`fuse_scene`, :func:`evaluate_dtu_scan`,
  :func:`run_evaluation`): fusion reads the written depth / confidence / cams / images back, as
  the official ``filter_depth`` does, with :func:`ctmvs_jax.fusion.fuse`; the DTU metrics come
  from :mod:`ctmvs_jax.metrics`.

Deviation from ``test.py``: its ``cams/*_cam.txt`` depth line repeats row 3 of the projection
slot, which its loaders leave zero (``0 0 0 0``); we write the sweep actually used
(``depth_min interval num_depth depth_max``) so the files read back as valid MVSNet cams.
"""

from __future__ import annotations

import collections
import contextlib
import dataclasses
import functools
import importlib
import inspect
import itertools
import json
import logging
import math
import os
import re
import time
import zipfile
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any, Callable, Iterator, Mapping, NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from flax.traverse_util import flatten_dict, unflatten_dict

from ctmvs_jax import convert
from ctmvs_jax.atomic import atomic_path
from ctmvs_jax.config import Config, CTMVSNetConfig, DataConfig
from ctmvs_jax.data import io as mvs_io
from ctmvs_jax.model import CTMVSNet

logger = logging.getLogger(__name__)

__all__ = [
    "CheckpointError", "atomic_path", "write_pfm_atomic", "write_cam_atomic",
    "write_image_atomic", "checkpoint_kind", "template_variables", "random_variables",
    "load_variables", "save_variables_msgpack", "save_variables_npz", "resize_bilinear",
    "fused_confidence", "make_forward", "Prediction", "Predictor", "scan_indices",
    "gt_depth_path", "infer_scene", "scene_depth_metrics", "SceneOutputs", "load_scene_outputs",
    "fuse_scene",
    "dtu_scan_number", "ply_name_for", "read_cloud", "evaluate_dtu_scan", "build_eval_dataset",
    "run_evaluation", "EVAL_DATASETS", "GT_DEPTH_DIRS",
]

#: Data set kinds :func:`build_eval_dataset` can evaluate (``DataConfig.dataset``).
EVAL_DATASETS = ("dtu", "dtu_eval", "general", "tnt")
#: Folders under ``{root}/{scan}`` searched for GT depth maps ``{vid:08}.pfm``.
GT_DEPTH_DIRS = ("depth_gt", "rendered_depth_maps")
_STAGE_KEYS = ("stage1", "stage2", "stage3")


# ----------------------------------------------------------------------------------------------
# Atomic writes
# ----------------------------------------------------------------------------------------------

def write_pfm_atomic(path: str | os.PathLike, array: np.ndarray) -> None:
    """:func:`ctmvs_jax.data.io.write_pfm`, atomically."""
    with atomic_path(path) as tmp:
        mvs_io.write_pfm(tmp, array)


def write_cam_atomic(path: str | os.PathLike, camera: mvs_io.Camera) -> None:
    """:func:`ctmvs_jax.data.io.write_cam`, atomically."""
    with atomic_path(path) as tmp:
        mvs_io.write_cam(tmp, camera)


def write_image_atomic(path: str | os.PathLike, image: np.ndarray) -> None:
    """:func:`ctmvs_jax.data.io.write_image` (format from the suffix), atomically."""
    with atomic_path(path) as tmp:
        mvs_io.write_image(tmp, image)


# ----------------------------------------------------------------------------------------------
# Weights
# ----------------------------------------------------------------------------------------------

class CheckpointError(ValueError):
    """A checkpoint that cannot be read or does not fit the model configuration."""


_TORCH_SUFFIXES = (".ckpt", ".pth", ".pt", ".tar")
_MSGPACK_SUFFIXES = (".msgpack", ".flax", ".mpk")


def checkpoint_kind(path: str | os.PathLike) -> str:
    """``"orbax"`` (a directory), ``"npz"``, ``"torch"`` or ``"msgpack"``.

    By suffix first (``.npz``; ``.ckpt``/``.pth``/``.pt``/``.tar``; ``.msgpack``/``.flax``),
    otherwise by content: a zip holding ``.npy`` members is an npz, one holding ``data.pkl`` a
    torch file; a leading pickle opcode (``0x80``) is a legacy torch file; a msgpack map
    (``0x81``-``0x8f``, ``0xde``, ``0xdf``) a Flax msgpack.
    """
    path = Path(path)
    if path.is_dir():
        return "orbax"
    suffix = path.suffix.lower()
    if suffix == ".npz":
        return "npz"
    if suffix in _TORCH_SUFFIXES:
        return "torch"
    if suffix in _MSGPACK_SUFFIXES:
        return "msgpack"
    if zipfile.is_zipfile(path):
        with zipfile.ZipFile(path) as archive:
            names = archive.namelist()
        if any(n.endswith(".npy") for n in names):
            return "npz"
        if any(n.endswith("data.pkl") for n in names):
            return "torch"
    with open(path, "rb") as handle:
        head = handle.read(1)
    if head == b"\x80":
        return "torch"
    if head and (0x81 <= head[0] <= 0x8F or head[0] in (0xDE, 0xDF)):
        return "msgpack"
    raise CheckpointError(
        f"{path.resolve()}: cannot tell the checkpoint format (expected an official PyTorch "
        f".ckpt, a state_dict .npz, a Flax msgpack of {{'params', 'batch_stats'}} or an orbax "
        f"checkpoint directory)")


def _example_inputs(sample: Any = None):
    """Abstract model inputs ``(images, proj, depth_values)`` for tracing ``model.init``.

    ``sample``: None (a minimal 2-view 32x32 input; parameter shapes depend on none of batch,
    views, image size or sweep length), a loader sample / batch dict, or ``(N, H, W[, D])``.
    """
    f32 = jnp.float32
    if sample is None:
        sample = (2, 32, 32, 8)
    if isinstance(sample, Mapping):
        images = np.shape(sample["images"])
        batch = images[:-4] or (1,)
        n, _, h, w = images[-4:]
        d = np.shape(sample["depth_values"])[-1]
    else:
        n, h, w, *rest = sample
        d = rest[0] if rest else 8
        batch = (1,)
    spec = lambda *shape: jax.ShapeDtypeStruct(tuple(batch) + shape, f32)  # noqa: E731
    proj = {key: spec(n, 2, 4, 4) for key in _STAGE_KEYS}
    return spec(n, 3, h, w), proj, spec(d)


@functools.lru_cache(maxsize=8)
def _template_cached(config: CTMVSNetConfig, sample_key: tuple) -> dict:
    model = CTMVSNet(config)
    images, proj, depth_values = _example_inputs(sample_key)
    shapes = jax.eval_shape(model.init, jax.random.PRNGKey(0), images, proj, depth_values)
    return {"params": shapes["params"], "batch_stats": shapes.get("batch_stats", {})}


def template_variables(model_config: CTMVSNetConfig, sample: Any = None) -> dict:
    """The model's variable tree as ``jax.ShapeDtypeStruct`` leaves (traced, nothing computed).

    ``sample`` as :func:`_example_inputs`; cached per configuration.
    """
    images, _, depth_values = _example_inputs(sample)
    n, _, h, w = images.shape[-4:]
    return _template_cached(model_config, (n, h, w, depth_values.shape[-1]))


def random_variables(model_config: CTMVSNetConfig = CTMVSNetConfig(), seed: int = 0) -> dict:
    """Seeded random weights in numpy, without compiling the Flax initialisers (minutes on CPU).

    PyTorch's default rule: kernels ``U(-1/sqrt(fan_in), 1/sqrt(fan_in))`` (``fan_in`` = all
    kernel axes but the last), biases zero, norm scales one, BatchNorm running mean 0 / var 1;
    the DCN offset / mask convolutions zero, as the official initialisation. For tests, demos and
    timing only: such weights predict meaningless depth.
    """
    rng = np.random.default_rng(seed)
    out = {}
    for path, leaf in sorted(flatten_dict(template_variables(model_config)).items()):
        shape, name = tuple(leaf.shape), path[-1]
        if name == "kernel" and "conv_offset_mask" not in path:
            bound = 1.0 / math.sqrt(max(int(np.prod(shape[:-1])), 1))
            value = rng.uniform(-bound, bound, shape)
        elif name in ("scale", "var"):
            value = np.ones(shape)
        else:
            value = np.zeros(shape)
        out[path] = value.astype(np.float32)
    return unflatten_dict(out)


def _describe(path: tuple[str, ...]) -> str:
    text = "/".join(path)
    with contextlib.suppress(KeyError, ValueError, IndexError):
        text += f" (official {convert.flax_path_to_official(path)})"
    return text


def _fit_template(variables: Mapping, template: Mapping, source: str) -> dict:
    """``{"params", "batch_stats"}`` of ``variables`` as float32 numpy, checked leaf by leaf."""
    missing_groups = [k for k in ("params", "batch_stats")
                      if k not in variables and template.get(k)]
    if missing_groups:
        raise CheckpointError(f"{source}: no {' / '.join(missing_groups)} collection (found "
                              f"{sorted(variables)}); expected {{'params', 'batch_stats'}}")
    got = flatten_dict({k: variables[k] for k in ("params", "batch_stats") if k in variables})
    want = flatten_dict(dict(template))
    problems = [f"missing: {_describe(p)}" for p in sorted(set(want) - set(got))]
    problems += [f"not in the model: {_describe(p)}" for p in sorted(set(got) - set(want))]
    for path in sorted(set(got) & set(want)):
        shape, expected = tuple(np.shape(got[path])), tuple(want[path].shape)
        if shape != expected:
            problems.append(f"{_describe(path)}: checkpoint {shape}, model expects {expected}")
    if problems:
        raise CheckpointError(
            f"{source} does not fit the model configuration ({len(problems)} differences; is "
            f"model.* the configuration it was trained with?):\n  " + "\n  ".join(problems[:20])
            + ("\n  ..." if len(problems) > 20 else ""))
    return unflatten_dict({p: np.asarray(v, np.float32) for p, v in got.items()})


def _strip_prefixes(state_dict: Mapping[str, Any]) -> dict[str, Any]:
    """Drop the ``state_dict/`` (our fixtures) and ``module.`` (DataParallel) key prefixes."""
    out = {}
    for key, value in state_dict.items():
        for prefix in ("state_dict/", "module."):
            if key.startswith(prefix):
                key = key[len(prefix):]
        out[key] = value
    return out


def _from_state_dict(state_dict: Mapping[str, Any], template: Mapping, source: str) -> dict:
    try:
        return convert.torch_to_flax(_strip_prefixes(state_dict), template)
    except convert.ConversionError as err:
        raise CheckpointError(f"{source}: {err}") from err


def _restore_orbax(path: Path, template: Mapping) -> Mapping:
    try:
        train = importlib.import_module("ctmvs_jax.train")
        reason = "ctmvs_jax.train has no restore_variables"
    except ModuleNotFoundError as err:
        if err.name != "ctmvs_jax.train":
            raise
        train, reason = None, "the module ctmvs_jax.train does not exist"
    restore = getattr(train, "restore_variables", None)
    if restore is None:
        raise CheckpointError(
            f"{path.resolve()} is a directory, read as an orbax checkpoint written by this "
            f"project's train.py; that needs ctmvs_jax.train.restore_variables(path[, template]) "
            f"-> {{'params', 'batch_stats'}}, which is not available ({reason}). Pass an "
            f"official .ckpt, a state_dict .npz or a Flax msgpack file instead.")
    positional = [p for p in inspect.signature(restore).parameters.values()
                  if p.kind in (p.POSITIONAL_ONLY, p.POSITIONAL_OR_KEYWORD)]
    return restore(path, template) if len(positional) >= 2 else restore(path)


def load_variables(path: str | os.PathLike, model_config: CTMVSNetConfig = CTMVSNetConfig(),
                   sample_inputs_or_shapes: Any = None) -> dict:
    """Read weights for ``CTMVSNet(model_config)`` from any supported checkpoint.

    Args:
      path: an official PyTorch ``.ckpt`` (``{"model": state_dict}``; needs torch), a state_dict
        ``.npz`` in official key names (optionally prefixed ``state_dict/`` or ``module.``), a
        Flax msgpack of ``{"params", "batch_stats"}``, or an orbax checkpoint directory of
        ``train.py`` (via ``ctmvs_jax.train.restore_variables``). See :func:`checkpoint_kind`.
      model_config: the architecture the weights must fit (``ndepths`` changes DFGA shapes).
      sample_inputs_or_shapes: optional sample dict or ``(N, H, W[, D])`` used to trace the
        model; parameter shapes do not depend on it.
    Returns:
      ``{"params": ..., "batch_stats": ...}`` of float32 numpy arrays.
    Raises:
      FileNotFoundError (full path), ImportError (a ``.ckpt`` without torch), CheckpointError
      (unknown format, or every missing / unknown / mis-shaped key).
    """
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"checkpoint not found: {path.resolve()}")
    template = template_variables(model_config, sample_inputs_or_shapes)
    kind = checkpoint_kind(path)
    source = f"{kind} checkpoint {path.resolve()}"
    if kind == "orbax":
        variables = _restore_orbax(path, template)
    elif kind == "torch":
        variables = _from_state_dict(convert.load_torch_checkpoint(path), template, source)
    elif kind == "npz":
        variables = _from_state_dict(convert.load_state_dict_npz(path), template, source)
    else:
        from flax import serialization

        try:
            variables = serialization.msgpack_restore(path.read_bytes())
        except Exception as err:  # msgpack raises several types on corrupt data
            raise CheckpointError(f"{source}: not a readable Flax msgpack ({type(err).__name__}: "
                                  f"{err})") from err
        if not isinstance(variables, Mapping):
            raise CheckpointError(f"{source}: expected a mapping {{'params', 'batch_stats'}}, "
                                  f"got {type(variables).__name__}")
    return _fit_template(variables, template, source)


def save_variables_msgpack(path: str | os.PathLike, variables: Mapping) -> None:
    """Write ``{"params", "batch_stats"}`` as a Flax msgpack (``flax.serialization.to_bytes``),
    atomically."""
    from flax import serialization

    tree = {k: jax.device_get(variables[k]) for k in ("params", "batch_stats") if k in variables}
    with atomic_path(path) as tmp:
        tmp.write_bytes(serialization.to_bytes(tree))


def save_variables_npz(path: str | os.PathLike, variables: Mapping) -> None:
    """Write variables as an official-name state_dict ``.npz`` (loads without torch or JAX
    structure; :func:`ctmvs_jax.convert.save_state_dict_npz` format), atomically."""
    if not os.fspath(path).endswith(".npz"):
        raise ValueError(f"save_variables_npz: expected a .npz path, got {os.fspath(path)}")
    with atomic_path(path) as tmp:
        convert.save_state_dict_npz(tmp, convert.flax_to_torch(jax.device_get(variables)))


# ----------------------------------------------------------------------------------------------
# Confidence
# ----------------------------------------------------------------------------------------------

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


def resize_bilinear(x: jax.Array, size: tuple[int, int]) -> jax.Array:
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
    stage's, each resized to ``size`` (:func:`resize_bilinear`).

    Args:
      stage_confidences: per stage ``[..., H_s, W_s]`` (coarse to fine).
      size: ``(H, W)`` of the output (the last stage's).
    Returns:
      ``[..., H, W]``: ``conf3 * conf1 * conf2`` in ``test.py``'s multiplication order.
    """
    *earlier, last = stage_confidences
    out = last if tuple(last.shape[-2:]) == tuple(size) else resize_bilinear(last, size)
    for conf in earlier:
        out = out * resize_bilinear(conf, size)
    return out


# ----------------------------------------------------------------------------------------------
# Prediction
# ----------------------------------------------------------------------------------------------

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
      variables: ``{"params", "batch_stats"}`` (e.g. from :func:`load_variables`).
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


# ----------------------------------------------------------------------------------------------
# Writing a scene
# ----------------------------------------------------------------------------------------------

def scan_indices(dataset, scan: str) -> list[int]:
    """Indices of ``dataset``'s samples whose reference view belongs to ``scan``."""
    return [i for i, meta in enumerate(dataset.metas) if meta.scan == scan]


def gt_depth_path(root: str | os.PathLike, scan: str, view: int) -> Path | None:
    """``{root}/{scan}/{depth_gt|rendered_depth_maps}/{view:08}.pfm`` if one exists."""
    for folder in GT_DEPTH_DIRS:
        path = Path(root) / scan / folder / f"{view:08d}.pfm"
        if path.is_file():
            return path
    return None


def _read_gt_depth(path: Path, shape: tuple[int, int]) -> np.ndarray:
    """A GT depth map at ``shape`` (nearest resize if it was stored at another resolution)."""
    import cv2

    gt = mvs_io.read_pfm(path)[0]
    if gt.ndim != 2:
        raise mvs_io.MVSFormatError(path, None,
                                    f"expected a single-channel depth map, got {gt.shape}")
    if gt.shape != tuple(shape):
        gt = cv2.resize(gt, (shape[1], shape[0]), interpolation=cv2.INTER_NEAREST)
    return gt


def _reference_camera(sample: Mapping) -> mvs_io.Camera:
    """The reference view's camera at the network's input resolution, with the sweep."""
    proj = np.asarray(sample["proj_matrices"]["stage3"])[0]
    dv = np.asarray(sample["depth_values"], np.float64)
    interval = float(dv[1] - dv[0]) if len(dv) > 1 else 0.0
    return mvs_io.Camera(proj[0], proj[1, :3, :3], float(dv[0]), interval,
                         num_depth=len(dv), depth_max=float(dv[-1]))


def _write_view(scan_dir: Path, view: int, sample: Mapping, pred: Prediction, *, previews: bool,
                stage_previews: bool, gt: np.ndarray | None) -> None:
    """The official per-view files, plus previews."""
    name = f"{view:08d}"
    write_pfm_atomic(scan_dir / "depth_est" / f"{name}.pfm", pred.depth)
    write_pfm_atomic(scan_dir / "confidence" / f"{name}.pfm", pred.confidence)
    camera = _reference_camera(sample)
    write_cam_atomic(scan_dir / "cams" / f"{name}_cam.txt", camera)
    image = np.transpose(np.asarray(sample["images"])[0], (1, 2, 0))
    # test.py: np.clip(img * 255, 0, 255).astype(np.uint8) -- truncation, not rounding
    write_image_atomic(scan_dir / "images" / f"{name}.jpg",
                       np.clip(image * 255.0, 0, 255).astype(np.uint8))
    if not previews:
        return
    from ctmvs_jax import visualize

    scan = scan_dir.name
    visualize.depth_png(scan_dir / "depth_est" / f"{name}.png", pred.depth,
                        title=f"{scan} view {view}: depth")
    visualize.confidence_png(scan_dir / "confidence" / f"{name}_final.png", pred.confidence,
                             title=f"{scan} view {view}: product confidence")
    if stage_previews:
        for s, conf in enumerate(pred.stage_confidences, 1):
            visualize.confidence_png(scan_dir / "confidence" / f"{name}_{s}.png", conf,
                                     title=f"{scan} view {view}: stage {s} confidence")
    if gt is not None:
        visualize.error_png(scan_dir / "depth_error" / f"{name}.png", pred.depth, gt,
                            max_error=4.0 * max(camera.depth_interval, 1e-6),
                            title=f"{scan} view {view}: |depth - GT| (0 to 4 intervals)")


def _prefetched(dataset, indices: Sequence[int], workers: int) -> Iterator[Mapping]:
    """``dataset[i]`` for ``indices`` in order, loaded ``2 * workers`` samples ahead."""
    if workers <= 0:
        yield from (dataset[i] for i in indices)
        return
    with ThreadPoolExecutor(max_workers=workers, thread_name_prefix="load") as pool:
        pending = collections.deque(pool.submit(dataset.__getitem__, i)
                                    for i in indices[:2 * workers])
        rest = iter(indices[2 * workers:])
        while pending:
            sample = pending.popleft().result()
            nxt = next(rest, None)
            if nxt is not None:
                pending.append(pool.submit(dataset.__getitem__, nxt))
            yield sample


def infer_scene(predictor: Predictor, dataset, scan: str, out_dir: str | os.PathLike, *,
                previews: bool = True, stage_previews: bool = False,
                gt_root: str | os.PathLike | None = None, progress: bool = True,
                load_workers: int = 2) -> dict:
    """Predict and write every reference view of ``scan`` under ``out_dir/scan``.

    Args:
      predictor: a :class:`Predictor`.
      dataset: an evaluation loader (:func:`build_eval_dataset`), one sample per reference view.
      scan: the scan / scene name (``dataset.metas[i].scan``).
      out_dir: the output root (the official ``--outdir``).
      previews / stage_previews: PNG previews (depth, product confidence, error) / also the
        three stage confidences.
      gt_root: where to look for GT depth (:func:`gt_depth_path`; default ``dataset.root``);
        where found, error previews are drawn (metrics: :func:`scene_depth_metrics`).
      progress: a tqdm bar per scan.
      load_workers: threads loading samples ahead (0: in the main thread).
    Returns:
      a summary: views, resolution, seconds (load wait, predict, write, total), compile
      seconds, views with GT depth.
    """
    from tqdm import tqdm

    indices = scan_indices(dataset, scan)
    if not indices:
        raise ValueError(f"infer_scene: the dataset has no reference views of scan {scan!r} "
                         f"(scans: {sorted({m.scan for m in dataset.metas})})")
    scan_dir = Path(out_dir) / scan
    gt_root = Path(gt_root) if gt_root is not None else Path(dataset.root)
    seconds = dict(load=0.0, predict=0.0, write=0.0)
    compiled_before = dict(predictor.compile_seconds)
    views, with_gt, resolution = [], 0, None
    start = time.perf_counter()
    samples = _prefetched(dataset, indices, load_workers)
    with tqdm(total=len(indices), desc=scan, unit="view", disable=not progress) as bar:
        while True:
            t0 = time.perf_counter()
            batch = list(itertools.islice(samples, predictor.batch_size))
            if not batch:
                break
            t1 = time.perf_counter()
            predictions = predictor.predict(batch)
            t2 = time.perf_counter()
            for sample, pred in zip(batch, predictions):
                view = int(sample["view_ids"][0])
                resolution = list(pred.depth.shape)
                gt_path = gt_depth_path(gt_root, scan, view)
                gt = _read_gt_depth(gt_path, pred.depth.shape) if gt_path else None
                _write_view(scan_dir, view, sample, pred, previews=previews,
                            stage_previews=stage_previews, gt=gt)
                views.append(view)
                with_gt += gt is not None
            t3 = time.perf_counter()
            seconds["load"] += t1 - t0
            seconds["predict"] += t2 - t1
            seconds["write"] += t3 - t2
            bar.update(len(batch))
    seconds["total"] = time.perf_counter() - start
    new_compiles = {k: v for k, v in predictor.compile_seconds.items() if k not in compiled_before}
    summary = {
        "scan": scan, "views": views, "num_views": len(views), "resolution": resolution,
        "seconds": seconds, "compile_seconds": sum(new_compiles.values()),
        "seconds_per_view": seconds["total"] / len(views), "views_with_gt": with_gt,
    }
    return summary


def scene_depth_metrics(scan_dir: str | os.PathLike, gt_root: str | os.PathLike,
                        scan: str | None = None) -> dict | None:
    """:func:`ctmvs_jax.metrics.depth_metrics` of the written ``depth_est`` maps of one scan
    against the GT depth maps found by :func:`gt_depth_path` (all views pooled); None if no
    view has GT depth."""
    from ctmvs_jax.metrics import depth_metrics

    scan_dir = Path(scan_dir)
    scan = scan or scan_dir.name
    preds, gts = [], []
    for path in sorted((scan_dir / "depth_est").glob("*.pfm")):
        if not re.fullmatch(r"\d{8}", path.stem):
            continue
        gt_path = gt_depth_path(gt_root, scan, int(path.stem))
        if gt_path is not None:
            preds.append(mvs_io.read_pfm(path)[0])
            gts.append(_read_gt_depth(gt_path, preds[-1].shape))
    if not gts:
        return None
    result = depth_metrics(np.stack(preds), np.stack(gts))
    result["views_with_gt"] = len(gts)
    return result


# ----------------------------------------------------------------------------------------------
# Fusion and metrics on the written outputs
# ----------------------------------------------------------------------------------------------

class SceneOutputs(NamedTuple):
    """What :func:`infer_scene` wrote for one scan, read back (``V`` = highest view id + 1;
    views without outputs have zero depth and identity cameras).

    Fields: ``views`` (ids with outputs), ``depths`` / ``confidences`` ``[V, H, W]``, ``images``
    ``[V, H, W, 3]`` float in [0, 1], ``intrinsics [V, 3, 3]``, ``extrinsics [V, 4, 4]``.
    """

    views: list[int]
    depths: np.ndarray
    confidences: np.ndarray
    images: np.ndarray
    intrinsics: np.ndarray
    extrinsics: np.ndarray


def load_scene_outputs(scan_dir: str | os.PathLike, num_views: int | None = None) -> SceneOutputs:
    """Read ``depth_est``, ``confidence``, ``cams`` and ``images`` of ``scan_dir``."""
    scan_dir = Path(scan_dir)
    views = sorted(int(p.stem) for p in (scan_dir / "depth_est").glob("*.pfm")
                   if re.fullmatch(r"\d{8}", p.stem))
    if not views:
        raise FileNotFoundError(f"no depth maps to fuse: expected {scan_dir.resolve()}/depth_est/"
                                f"<view:08>.pfm (run inference first)")
    first = mvs_io.read_pfm(scan_dir / "depth_est" / f"{views[0]:08d}.pfm")[0]
    height, width = first.shape
    count = max(max(views) + 1, num_views or 0)
    depths = np.zeros((count, height, width), np.float32)
    confidences = np.zeros_like(depths)
    images = np.full((count, height, width, 3), 0.5, np.float32)
    intrinsics = np.tile(np.eye(3, dtype=np.float32), (count, 1, 1))
    extrinsics = np.tile(np.eye(4, dtype=np.float32), (count, 1, 1))
    for v in views:
        name = f"{v:08d}"
        depth = mvs_io.read_pfm(scan_dir / "depth_est" / f"{name}.pfm")[0]
        if depth.shape != (height, width):
            raise ValueError(f"{scan_dir.resolve()}: depth maps of different sizes ({views[0]}: "
                             f"{height}x{width}, {v}: {depth.shape[0]}x{depth.shape[1]}); fusion "
                             f"needs one resolution per scan (the loaders' fix_res)")
        depths[v] = depth
        confidences[v] = mvs_io.read_pfm(scan_dir / "confidence" / f"{name}.pfm")[0]
        images[v] = mvs_io.read_image(scan_dir / "images" / f"{name}.jpg")
        camera = mvs_io.read_cam(scan_dir / "cams" / f"{name}_cam.txt")
        intrinsics[v], extrinsics[v] = camera.intrinsic, camera.extrinsic
    return SceneOutputs(views, depths, confidences, images, intrinsics, extrinsics)


def fuse_scene(scan_dir: str | os.PathLike, pair_path: str | os.PathLike, fusion_config,
               ply_path: str | os.PathLike):
    """Fuse the written outputs of one scan into a coloured cloud, as ``filter_depth``.

    Reads the outputs back (:func:`load_scene_outputs`; the JPEG-decoded images colour the
    points), takes the view pairs from the *data's* ``pair.txt`` (restricted to views with
    outputs), runs :func:`ctmvs_jax.fusion.fuse` and writes the binary PLY at ``ply_path``,
    ``scan_dir/mask/{view:08}_{photo,geo,final}.png`` and ``scan_dir/fusion_summary.json``
    (points kept per view) with :func:`ctmvs_jax.fusion.save_fusion`.

    Returns:
      the :class:`ctmvs_jax.fusion.FusionResult`.
    """
    from ctmvs_jax import fusion

    scan_dir, ply_path = Path(scan_dir), Path(ply_path)
    pairs = fusion.read_pair_file(mvs_io.require_file(pair_path, "pair file"))
    outputs = load_scene_outputs(scan_dir, 1 + max(max([r] + s) for r, s in pairs))
    have = set(outputs.views)
    pairs = [(ref, [s for s in srcs if s in have]) for ref, srcs in pairs if ref in have]
    pairs = [(ref, srcs) for ref, srcs in pairs if srcs]
    if not pairs:
        raise ValueError(f"fuse_scene({scan_dir.resolve()}): no reference view with outputs has "
                         f"a source view with outputs (pairs from {Path(pair_path).resolve()})")
    result = fusion.fuse(outputs.depths, outputs.confidences, outputs.images, outputs.intrinsics,
                         outputs.extrinsics, pairs, method=None, config=fusion_config)
    fusion.save_fusion(scan_dir, result, ply_name=os.path.relpath(ply_path, scan_dir))
    return result


def dtu_scan_number(scan: str) -> int | None:
    """``"scan23"`` -> 23; None for names that are not DTU scans."""
    match = re.fullmatch(r"scan(\d+)", scan)
    return int(match.group(1)) if match else None


def ply_name_for(scan: str, dataset_kind: str) -> str:
    """The official cloud name: ``mvsnet{NNN}_l3.ply`` for DTU scans, else ``{scan}.ply``."""
    from ctmvs_jax.metrics import dtu_ply_name

    number = dtu_scan_number(scan)
    if dataset_kind in ("dtu", "dtu_eval") and number is not None:
        return dtu_ply_name(number)
    return f"{scan}.ply"


def _has_sample_set(root: Path, scan: int) -> bool:
    return (root / "ObsMask" / f"ObsMask{scan}_10.mat").is_file()


def read_cloud(path: str | os.PathLike) -> np.ndarray:
    """``[P, 3]`` points of a PLY; an empty cloud (``element vertex 0``, which trimesh cannot
    load) gives ``[0, 3]``."""
    from ctmvs_jax import metrics

    with open(path, "rb") as handle:
        header = handle.read(4096).split(b"end_header", 1)[0]
    if re.search(rb"element vertex 0\s", header):
        return np.zeros((0, 3))
    return metrics.read_ply(path)[0]


def evaluate_dtu_scan(ply_path: str | os.PathLike, scan: int, gt_root: str | os.PathLike,
                      **kwargs) -> dict:
    """DTU metrics of one fused cloud.

    With the official SampleSet under ``gt_root`` (``ObsMask/ObsMask{scan}_10.mat``,
    ``Plane{scan}.mat``, ``Points/stl/stl{scan:03}_total.ply``) the official protocol
    (ObsMask, plane); with only the GT cloud ``Points/stl/stl{scan:03}_total.ply`` (the synthetic
    scenes) the bounding-box variant of :func:`ctmvs_jax.metrics.dtu_evaluate`.
    """
    from ctmvs_jax import metrics

    gt_root = Path(gt_root)
    points = read_cloud(ply_path)
    gt = metrics.load_dtu_gt_points(gt_root, scan)
    if _has_sample_set(gt_root, scan):
        sample = metrics.load_dtu_sample_set(gt_root, scan)
        result = metrics.dtu_evaluate(points, gt, sample.obs_mask, sample.plane,
                                      sample.bounding_box, sample.resolution, **kwargs)
        result["protocol"] = "official (ObsMask, plane)"
    else:
        result = metrics.dtu_evaluate(points, gt, **kwargs)
        result["protocol"] = "bounding box of the GT (no ObsMask)"
    result["ply"] = os.fspath(ply_path)
    return result


def build_eval_dataset(data_config: DataConfig, scans: Sequence[str] | None = None):
    """The evaluation loader for ``data_config`` (one resolution per scan: ``fix_res``, which
    fusion needs).

    ``dtu`` / ``dtu_eval`` / ``general``: :class:`~ctmvs_jax.data.MVSEvalDataset`;
    ``tnt``: :class:`~ctmvs_jax.data.TanksAndTemplesDataset`.
    """
    from ctmvs_jax.data import build_dataset

    root = Path(data_config.root)
    if not root.is_dir():
        raise FileNotFoundError(f"data folder not found: {root.resolve()}")
    if data_config.dataset not in EVAL_DATASETS:
        raise ValueError(f"cannot evaluate data.dataset={data_config.dataset!r}: expected one of "
                         f"{EVAL_DATASETS} (a DTU-eval / general scene folder or T&T)")
    return build_dataset(data_config, "test", scans=None if scans is None else list(scans),
                         fix_res=True)


def _json_default(value: Any):
    if isinstance(value, (np.generic,)):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, Path):
        return os.fspath(value)
    raise TypeError(f"not JSON serialisable: {type(value).__name__}")


def _tnt_gt_path(root: Path, scene: str) -> Path | None:
    path = root / scene / f"{scene}.ply"
    return path if path.is_file() else None


def _cloud_metrics(kind: str, scan: str, ply_path: Path, data_root: Path, gt_root: Path,
                   tnt_tau: float | None) -> tuple[str, Any, dict] | None:
    """Metrics of one fused cloud where GT exists: ``(family, key, result)`` or None.

    DTU scans with the official SampleSet are deferred (family ``"dtu_official"``, result
    ``{"scan": name}``) to :func:`ctmvs_jax.metrics.evaluate_dtu_scans`, which runs them in
    parallel.
    """
    from ctmvs_jax import metrics

    number = dtu_scan_number(scan)
    if kind in ("dtu", "dtu_eval") and number is not None:
        if _has_sample_set(gt_root, number):
            return "dtu_official", number, {"scan": scan}
        if (gt_root / "Points" / "stl" / f"stl{number:03d}_total.ply").is_file():
            return "dtu", number, evaluate_dtu_scan(ply_path, number, gt_root)
        return None
    gt_path = _tnt_gt_path(data_root, scan)
    if kind == "tnt" and gt_path is not None:
        if tnt_tau is None:
            logger.warning("%s: GT cloud %s found; pass tnt_tau (--tnt-tau) for the F-score",
                           scan, gt_path)
            return None
        score = metrics.tnt_fscore(read_cloud(ply_path), metrics.read_ply(gt_path)[0],
                                   tau=tnt_tau)
        return "tnt", scan, {**score._asdict(), "tau": tnt_tau}
    return None


def _save_metric_tables(out_dir: Path, config: Config, families: Mapping[str, dict],
                        depth_results: Mapping[str, dict], tnt_tau: float | None) -> dict:
    from ctmvs_jax import metrics

    files = {}
    dtu = families.get("dtu", {})
    if dtu:
        files["metrics"] = metrics.save_results(
            out_dir, dtu, name="metrics", title=f"DTU point-cloud metrics ({config.name})")
    elif families.get("tnt"):
        files["metrics"] = metrics.save_results(
            out_dir, families["tnt"], name="metrics",
            title=f"Tanks and Temples F-score (tau={tnt_tau})")
    if depth_results:
        files["depth_metrics"] = metrics.save_results(
            out_dir, depth_results, name="depth_metrics", title="Depth-map errors against GT depth")
    return files


def run_evaluation(config: Config, out_dir: str | os.PathLike, *, variables: Mapping | None,
                   fusion_config=None, scans: Sequence[str] | None = None,
                   run_inference: bool = True, run_fusion: bool = True, run_metrics: bool = True,
                   previews: bool = True, stage_previews: bool = False,
                   dtu_eval_root: str | os.PathLike | None = None, tnt_tau: float | None = None,
                   per_device_batch: int = 1, progress: bool = True,
                   extra_summary: Mapping | None = None,
                   predictor: Predictor | None = None) -> dict:
    """Inference, fusion and metrics for every scan of ``config.data`` (root, kind, lists).

    Writes, under ``out_dir``: per scan the official layout (:func:`infer_scene`), the masks and
    ``fusion_summary.json`` (:func:`fuse_scene`); the clouds ``mvsnet{NNN}_l3.ply`` (DTU) or
    ``{scan}.ply``; ``metrics.json`` / ``metrics.md`` (DTU: the official protocol when
    ``dtu_eval_root`` holds the SampleSet, the bounding-box variant when only the GT clouds
    ``Points/stl`` exist -- by default looked for under the data root, as the synthetic scenes
    have them; T&T: F-score at ``tnt_tau`` against ``{scene}/{scene}.ply``),
    ``depth_metrics.json`` / ``.md`` where GT depth maps exist, and ``eval_summary.json``
    (settings, timings, points per scan).

    Args:
      config: the preset after overrides; ``config.data.root`` is the data folder.
      variables: the weights (None only with ``run_inference=False``).
      fusion_config: a :class:`ctmvs_jax.fusion.FusionConfig` (required with ``run_fusion``).
      scans: scan names (default: the loader's list).
      predictor: a ready :class:`Predictor` to use instead of building one from ``variables``
        (e.g. :meth:`Predictor.with_variables`, to evaluate several weights with one compile).
    Returns:
      the summary written to ``eval_summary.json``.
    """
    from ctmvs_jax import metrics

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    dataset = build_eval_dataset(config.data, scans)
    data_root = Path(dataset.root)
    gt_root = Path(dtu_eval_root) if dtu_eval_root else data_root
    scan_names = list(dict.fromkeys(m.scan for m in dataset.metas))
    kind = config.data.dataset
    if run_fusion and fusion_config is None:
        raise ValueError("run_evaluation: fusion_config is required with run_fusion=True")
    summary: dict[str, Any] = {
        "preset": config.name, "data_root": os.fspath(data_root.resolve()),
        "out_dir": os.fspath(out_dir.resolve()), "scans": scan_names,
        "model": dataclasses.asdict(config.model), "data": dataclasses.asdict(config.data),
        "fusion": None if fusion_config is None else dataclasses.asdict(fusion_config),
        "devices": [str(d) for d in jax.local_devices()], **dict(extra_summary or {}),
        "per_scan": {},
    }
    if not run_inference:
        predictor = None
    elif predictor is None:
        if variables is None:
            raise ValueError("run_evaluation: variables are required to run inference")
        predictor = Predictor(variables, config.model, per_device_batch=per_device_batch)
    families: dict[str, dict] = collections.defaultdict(dict)
    depth_results = {}
    for scan in scan_names:
        record: dict[str, Any] = {}
        if predictor is not None:
            record["inference"] = infer_scene(predictor, dataset, scan, out_dir, previews=previews,
                                              stage_previews=stage_previews, progress=progress)
        if run_metrics:
            found = scene_depth_metrics(out_dir / scan, data_root, scan)
            if found is not None:
                record["depth_metrics"] = depth_results[scan] = found
        ply_path = out_dir / ply_name_for(scan, kind)
        if run_fusion:
            start = time.perf_counter()
            result = fuse_scene(out_dir / scan, data_root / scan / "pair.txt", fusion_config,
                                ply_path)
            record["fusion"] = {"seconds": time.perf_counter() - start, "ply": os.fspath(ply_path),
                                "total_points": result.summary["total_points"],
                                "points_per_view": result.summary["points_per_view"]}
            logger.info("%s: fused %d points into %s", scan, result.summary["total_points"],
                        ply_path)
        if run_metrics and ply_path.is_file():
            start = time.perf_counter()
            found = _cloud_metrics(kind, scan, ply_path, data_root, gt_root, tnt_tau)
            if found is not None:
                family, key, result = found
                families[family][key] = result
                if family != "dtu_official":
                    record["metrics"] = result
                    record["metrics_seconds"] = time.perf_counter() - start
        summary["per_scan"][scan] = record
    if families.get("dtu_official"):
        start = time.perf_counter()
        deferred = families.pop("dtu_official")
        official = metrics.evaluate_dtu_scans(out_dir, gt_root, scans=list(deferred),
                                              verbose=False)
        for number, result in official.items():
            result["protocol"] = "official (ObsMask, plane)"
            families["dtu"][number] = result
            summary["per_scan"][deferred[number]["scan"]]["metrics"] = result
        summary["official_metrics_seconds"] = time.perf_counter() - start
    summary["metrics_files"] = _save_metric_tables(out_dir, config, families, depth_results,
                                                   tnt_tau)
    if families.get("dtu"):
        summary["dtu_mean"] = metrics.mean_dtu_results(families["dtu"])
    if predictor is not None:
        summary["compile_seconds"] = {"x".join(map(str, k)): v
                                      for k, v in predictor.compile_seconds.items()}
    metrics.atomic_write_bytes(out_dir / "eval_summary.json",
                               json.dumps(summary, indent=2, default=_json_default).encode())
    return summary
