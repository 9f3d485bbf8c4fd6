"""The official PyTorch ``state_dict`` <-> Flax variables: names and layouts only (no files,
no checks; reading, writing and the fit check live in :mod:`ctmvs_jax.weights`).

Names map one to one: an official key such as ``feature.out1.1.conv_offset_mask.weight`` is the
Flax path ``params/feature/out1_1/conv_offset_mask/kernel``. Indices of ``nn.Sequential`` /
``nn.ModuleList`` containers are joined to the container name with ``_``; leaves are renamed
(``weight`` -> ``kernel`` / ``scale``, ``running_mean`` -> ``mean``, ``running_var`` -> ``var``) and
kernels transposed from PyTorch's channels-first layouts to Flax's channels-last ones:

- Conv ``[out, in, *k]`` -> ``[*k, in, out]``; transposed conv ``[in, out, *k]`` -> ``[*k, in, out]``
  (no flip: :func:`ctmvs_jax.layers.conv_transpose_subpixel` uses the taps directly);
- Linear ``[out, in]`` -> ``[in, out]``.

The official -> Flax direction is found from a template of the model's variables
(:func:`official_name_map`), so a key the model does not have is reported, never guessed.
``num_batches_tracked`` buffers (and the recomputed sine tables of old checkpoints) are ignored on
the way in and not produced on the way out (the official code loads the result strict apart from
those keys).
"""

from __future__ import annotations

import re
from typing import Any, Mapping, NamedTuple

import numpy as np
from flax.traverse_util import flatten_dict

__all__ = ["flax_path_to_official", "official_name_map", "MappedStateDict", "map_state_dict",
           "flax_to_torch"]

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


class MappedStateDict(NamedTuple):
    """A state_dict on Flax names and layouts (see :func:`map_state_dict`).

    Fields: ``variables`` (flat ``{flax path: float32 array}`` in Flax layout), ``official_shapes``
    (``{flax path: the state_dict's shape}``, for messages), ``unknown`` (official keys the
    template has no parameter for, sorted).
    """

    variables: dict[tuple[str, ...], np.ndarray]
    official_shapes: dict[tuple[str, ...], tuple[int, ...]]
    unknown: tuple[str, ...]


def map_state_dict(state_dict: Mapping[str, Any], template: Mapping[str, Any]) -> MappedStateDict:
    """Rename and transpose an official ``state_dict`` onto the Flax paths of ``template``.

    Args:
      state_dict: official key -> array (numpy or torch tensors), without prefixes.
      template: a Flax variable tree (``{"params", "batch_stats"}``; arrays or
        ``jax.ShapeDtypeStruct``) whose names define the mapping.
    Returns:
      a :class:`MappedStateDict`. Nothing is checked here: keys of the template missing from the
      state_dict are simply absent, and shapes are not compared
      (:func:`ctmvs_jax.weights.check_fit` does both).
    """
    name_map = official_name_map(template)
    converted, shapes, unknown = {}, {}, []
    for key, value in state_dict.items():
        if key.endswith(_IGNORED_SUFFIXES) or _IGNORED_KEYS.match(key):
            continue
        path = name_map.get(key)
        if path is None:
            unknown.append(key)
            continue
        array = np.asarray(value.detach().cpu().numpy() if hasattr(value, "detach") else value)
        kind = _leaf_kind(path[1:-1], path[-1], array.ndim)
        converted[path] = _to_flax_array(kind, array).astype(np.float32)
        shapes[path] = tuple(array.shape)
    return MappedStateDict(converted, shapes, tuple(sorted(unknown)))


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
