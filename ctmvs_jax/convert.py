"""Weights in and out: the official PyTorch ``state_dict`` <-> Flax variables.

Names map one to one: an official key such as ``feature.out1.1.conv_offset_mask.weight`` is the
Flax path ``params/feature/out1_1/conv_offset_mask/kernel``. Indices of ``nn.Sequential`` /
``nn.ModuleList`` containers are joined to the container name with ``_``; leaves are renamed
(``weight`` -> ``kernel`` / ``scale``, ``running_mean`` -> ``mean``, ``running_var`` -> ``var``) and
kernels transposed from PyTorch's channels-first layouts to Flax's channels-last ones:

- Conv ``[out, in, *k]`` -> ``[*k, in, out]``; transposed conv ``[in, out, *k]`` -> ``[*k, in, out]``
  (no flip: :func:`ctmvs_jax.layers.conv_transpose_subpixel` uses the taps directly);
- Linear ``[out, in]`` -> ``[in, out]``.

``num_batches_tracked`` buffers are ignored on the way in and not produced on the way out (the
official code loads the result with ``strict=False``, or strict apart from those keys).
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any, Mapping

import numpy as np
from flax.traverse_util import flatten_dict, unflatten_dict

# Containers whose numeric children are indices (official name -> flax name joins with "_").
_INDEXED_CONTAINERS = {
    None: {"cost_regularization"},
    "feature": {"conv0", "conv1", "conv2", "out1", "out2", "out3"},
    "AMT": {"layers"},
    "DepthNet": {"weight_net", "w_net", "conv0_0", "conv0_1"},
}
_TRANSPOSED_CONV_MODULES = {"upsample1", "upsample2", "conv7", "conv9", "conv11"}
_IGNORED_SUFFIXES = ("num_batches_tracked",)
# Non-persistent buffers that old checkpoints may carry (the sine tables are recomputed).
_IGNORED_KEYS = re.compile(r"^AMT\.AMT\d+\.(PatchEmbed\.pos|pos_encoding)\.pe$")


class ConversionError(ValueError):
    """Unknown, missing or mis-shaped keys between a state_dict and the Flax variables."""


def _official_modules_to_flax(parts: list[str]) -> tuple[str, ...]:
    top = parts[0]
    containers = _INDEXED_CONTAINERS.get(top, set())
    out: list[str] = []
    for part in parts:
        scope = _INDEXED_CONTAINERS[None] if len(out) == 1 else containers
        if part.isdigit() and out and out[-1] in scope:
            out[-1] = f"{out[-1]}_{part}"
        else:
            out.append(part)
    return tuple(out)


def _flax_modules_to_official(parts: tuple[str, ...]) -> list[str]:
    top = parts[0].rsplit("_", 1)[0] if parts[0].startswith("cost_regularization_") else parts[0]
    containers = _INDEXED_CONTAINERS.get(top, set())
    out: list[str] = []
    for i, part in enumerate(parts):
        scope = containers if i > 0 else _INDEXED_CONTAINERS[None]
        match = re.fullmatch(r"(.+)_(\d+)", part)
        if match and match.group(1) in scope:
            out += [match.group(1), match.group(2)]
        else:
            out.append(part)
    return out


def _leaf_kind(module_path: tuple[str, ...], leaf: str, ndim: int) -> str:
    if leaf in ("mean", "var"):
        return "stat"
    if leaf != "kernel":
        return "vector"
    if ndim == 2:
        return "linear"
    if module_path[-1] == "conv" and len(module_path) > 1 and module_path[-2] in _TRANSPOSED_CONV_MODULES:
        return "transposed"
    return "conv"


def _to_flax_array(kind: str, array: np.ndarray) -> np.ndarray:
    if kind == "linear":
        return array.T
    if kind == "conv":  # [out, in, *k] -> [*k, in, out]
        return np.transpose(array, tuple(range(2, array.ndim)) + (1, 0))
    if kind == "transposed":  # [in, out, *k] -> [*k, in, out]
        return np.transpose(array, tuple(range(2, array.ndim)) + (0, 1))
    return array


def _to_torch_array(kind: str, array: np.ndarray) -> np.ndarray:
    if kind == "linear":
        return array.T
    spatial = array.ndim - 2
    if kind == "conv":  # [*k, in, out] -> [out, in, *k]
        return np.transpose(array, (spatial + 1, spatial) + tuple(range(spatial)))
    if kind == "transposed":  # [*k, in, out] -> [in, out, *k]
        return np.transpose(array, (spatial, spatial + 1) + tuple(range(spatial)))
    return array


_LEAF_TO_OFFICIAL = {"kernel": "weight", "scale": "weight", "bias": "bias", "mean": "running_mean",
                     "var": "running_var"}


def flax_path_to_official(path: tuple[str, ...]) -> str:
    """``("params", "feature", "conv0_0", "conv", "kernel")`` -> ``"feature.conv0.0.conv.weight"``."""
    collection, *modules, leaf = path
    del collection
    return ".".join(_flax_modules_to_official(tuple(modules)) + [_LEAF_TO_OFFICIAL[leaf]])


def official_name_map(variables: Mapping[str, Any]) -> dict[str, tuple[str, ...]]:
    """Official key -> Flax path for every leaf of ``variables`` (``params`` and ``batch_stats``)."""
    flat = flatten_dict({k: variables[k] for k in ("params", "batch_stats") if k in variables})
    return {flax_path_to_official(path): path for path in flat}


def torch_to_flax(state_dict: Mapping[str, Any], variables: Mapping[str, Any]) -> dict:
    """Convert an official ``state_dict`` onto the structure of ``variables`` (from ``model.init``).

    Args:
      state_dict: official key -> array (numpy or torch tensors).
      variables: a Flax variable tree whose structure and shapes the result follows.
    Returns:
      ``{"params": ..., "batch_stats": ...}`` as numpy float32 arrays.
    Raises:
      ConversionError listing every unknown, missing and mis-shaped key.
    """
    name_map = official_name_map(variables)
    template = flatten_dict({k: variables[k] for k in ("params", "batch_stats") if k in variables})
    converted, unknown, shape_errors = {}, [], []
    for key, value in state_dict.items():
        if key.endswith(_IGNORED_SUFFIXES) or _IGNORED_KEYS.match(key):
            continue
        if key not in name_map:
            unknown.append(key)
            continue
        path = name_map[key]
        array = np.asarray(value.detach().cpu().numpy() if hasattr(value, "detach") else value)
        kind = _leaf_kind(path[1:-1], path[-1], array.ndim)
        array = _to_flax_array(kind, array).astype(np.float32)
        expected = tuple(np.shape(template[path]))
        if array.shape != expected:
            shape_errors.append(f"{key}: state_dict {tuple(np.shape(value))} -> {array.shape}, "
                                f"model expects {expected} (flax {'/'.join(path)})")
            continue
        converted[path] = array
    missing = sorted(set(name_map) - set(state_dict))
    if unknown or missing or shape_errors:
        lines = []
        if unknown:
            lines.append(f"unknown keys ({len(unknown)}): " + ", ".join(sorted(unknown)))
        if missing:
            lines.append(f"missing keys ({len(missing)}): " + ", ".join(missing))
        if shape_errors:
            lines.append(f"mis-shaped keys ({len(shape_errors)}):\n  " + "\n  ".join(shape_errors))
        raise ConversionError("state_dict does not fit the model:\n" + "\n".join(lines))
    return unflatten_dict(converted)


def flax_to_torch(variables: Mapping[str, Any]) -> dict[str, np.ndarray]:
    """Flax variables -> an official ``state_dict`` (numpy arrays; wrap with ``torch.from_numpy``).

    The result loads into the official model with ``strict=True`` apart from the
    ``num_batches_tracked`` buffers.
    """
    flat = flatten_dict({k: variables[k] for k in ("params", "batch_stats") if k in variables})
    state_dict = {}
    for path, value in flat.items():
        array = np.asarray(value)
        kind = _leaf_kind(path[1:-1], path[-1], array.ndim)
        state_dict[flax_path_to_official(path)] = np.ascontiguousarray(_to_torch_array(kind, array))
    return state_dict


def load_torch_checkpoint(path: str | Path) -> dict[str, np.ndarray]:
    """Read an official ``.ckpt`` (``{"model": state_dict, ...}``) into a name -> numpy dict.

    Needs PyTorch (``pip install "ctmvs_jax[torch]"``). Keys prefixed ``module.`` (DataParallel /
    DDP checkpoints) are stripped.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint not found: {path}")
    try:
        import torch
    except ImportError as err:
        raise ImportError(
            f"reading the PyTorch checkpoint {path} needs torch, which is not installed: "
            f"pip install 'ctmvs_jax[torch]' (or convert it once elsewhere with "
            f"ctmvs_jax.convert and save the result as .npz)") from err
    checkpoint = torch.load(str(path), map_location="cpu", weights_only=False)
    if isinstance(checkpoint, Mapping) and "model" in checkpoint:
        state_dict = checkpoint["model"]
    elif isinstance(checkpoint, Mapping) and all(hasattr(v, "shape") for v in checkpoint.values()):
        state_dict = checkpoint
    else:
        keys = list(checkpoint.keys()) if isinstance(checkpoint, Mapping) else type(checkpoint).__name__
        raise ValueError(f"{path}: expected {{'model': state_dict, ...}} or a state_dict, got {keys}")
    out = {}
    for key, value in state_dict.items():
        key = key[len("module."):] if key.startswith("module.") else key
        out[key] = value.detach().cpu().numpy()
    return out


def save_state_dict_npz(path: str | Path, state_dict: Mapping[str, Any]) -> None:
    """Write a state_dict as ``.npz`` (keys kept), e.g. to move weights without torch."""
    np.savez(path, **{k: np.asarray(v) for k, v in state_dict.items()})


def load_state_dict_npz(path: str | Path, prefix: str = "") -> dict[str, np.ndarray]:
    """Read a state_dict from ``.npz``; keys starting with ``prefix`` are kept, prefix stripped."""
    with np.load(path) as data:
        return {k[len(prefix):]: data[k] for k in data.files if k.startswith(prefix)}
