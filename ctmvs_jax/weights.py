"""The model's variables and their files: initialisation, templates, every weights format, and one
fit check with one error type.

Variables are ``{"params": ..., "batch_stats": ...}`` of ``CTMVSNet(config)``.

- **Making them**: :func:`template_variables` (shapes only, traced, nothing computed),
  :func:`init_variables` (the model's own initialisers; what training starts from),
  :func:`random_variables` (PyTorch's default rule in numpy, no compilation; tests and demos).
- **Reading them** (:func:`load_variables`, or :func:`read_weights` for the provenance too),
  whatever the file (:func:`checkpoint_kind`):

  - an official PyTorch ``.ckpt`` / ``.pth`` (``{"model": state_dict}`` or a bare state_dict;
    read without PyTorch: :mod:`ctmvs_jax.torch_checkpoint`);
  - a state_dict ``.npz`` in official key names, keys optionally prefixed ``module.``
    (DataParallel) or ``state_dict/`` (the parity fixtures, whose other arrays are ignored);
  - a Flax msgpack of ``{"params", "batch_stats"}`` (:func:`save_variables_msgpack`);
  - a ``train.py`` run's orbax checkpoint folder (``.../checkpoints`` = its newest readable step,
    or one ``.../checkpoints/<step>``).

  Everything goes through :func:`check_fit` against the model's template and comes back as float32
  numpy arrays. A file that cannot be read raises :class:`WeightsError`; weights that do not fit,
  :class:`WeightsMismatchError`, naming every parameter (ours and the official name, expected and
  found shapes).
- **Writing them**: :func:`save_variables_npz` (official names, loads anywhere),
  :func:`save_variables_msgpack`, :func:`save_state_dict_npz`; all atomic.

The names and layouts between the official state_dict and ours are :mod:`ctmvs_jax.convert`.
"""

from __future__ import annotations

import functools
import hashlib
import logging
import math
import os
import zipfile
from pathlib import Path
from typing import Any, Iterable, Mapping, NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from flax.traverse_util import flatten_dict, unflatten_dict

from ctmvs_jax import convert
from ctmvs_jax.atomic import atomic_path
from ctmvs_jax.config import CTMVSNetConfig
from ctmvs_jax.data.samples import STAGES
from ctmvs_jax.model import CTMVSNet
from ctmvs_jax.torch_checkpoint import TorchCheckpointError, read_torch_checkpoint

logger = logging.getLogger(__name__)

__all__ = [
    "COLLECTIONS", "WeightsError", "WeightsMismatchError", "Difference", "tree_differences",
    "check_fit", "example_inputs", "template_variables", "init_variables", "random_variables",
    "checkpoint_kind", "strip_prefixes", "read_state_dict", "read_torch_state_dict",
    "read_npz_state_dict", "variables_from_state_dict", "run_checkpoint_steps", "LoadedWeights",
    "read_weights", "load_variables", "save_state_dict_npz", "save_variables_npz",
    "save_variables_msgpack", "file_sha256",
]

#: The variable collections of the model.
COLLECTIONS = ("params", "batch_stats")
_TORCH_SUFFIXES = (".ckpt", ".pth", ".pt", ".tar")
_MSGPACK_SUFFIXES = (".msgpack", ".flax", ".mpk")
#: Key prefixes dropped from state_dicts: the parity fixtures' and DataParallel's.
STATE_DICT_PREFIX, MODULE_PREFIX = "state_dict/", "module."
MAX_LISTED = 20


class WeightsError(ValueError):
    """A weights file that cannot be read (unknown format, corrupt content)."""


# ----------------------------------------------------------------------------------------------
# The fit check
# ----------------------------------------------------------------------------------------------

class Difference(NamedTuple):
    """One parameter where weights and model disagree.

    Fields: ``name`` (our path, ``params/feature/conv0_0/conv/kernel``), ``official`` (the
    official state_dict key where the path has one, else None), ``expected`` (the model's shape;
    None: not in the model), ``got`` (the weights' shape in our layout; None: missing from the
    weights), ``file_shape`` (the shape as stored, where it differs in layout: a state_dict's).
    """

    name: str
    official: str | None
    expected: tuple[int, ...] | None
    got: tuple[int, ...] | None
    file_shape: tuple[int, ...] | None = None

    def describe(self) -> str:
        label = self.name + (f" (official {self.official})" if self.official else "")
        if self.expected is None:
            return f"{label}: not in the model"
        if self.got is None:
            return f"{label}: missing, expected {self.expected}"
        stored = f" (stored {self.file_shape})" if self.file_shape not in (None, self.got) else ""
        return f"{label}: expected {self.expected}, got {self.got}{stored}"


class WeightsMismatchError(ValueError):
    """Weights (or a run checkpoint) that do not fit the model configuration.

    Attributes: ``source`` (what was read), ``differences`` (every :class:`Difference`).
    """

    def __init__(self, source: str, differences: Sequence[Difference],
                 what: str = "the model configuration"):
        self.source, self.differences = source, list(differences)
        listed = [d.describe() for d in self.differences[:MAX_LISTED]]
        more = len(self.differences) - len(listed)
        super().__init__(
            f"{source} does not fit {what} ({len(self.differences)} "
            f"difference{'s' if len(self.differences) != 1 else ''}; were they trained with these "
            f"model.* settings?): " + "; ".join(listed) + (f"; ... {more} more" if more else ""))


def _key_name(key) -> str:
    return str(getattr(key, "key", getattr(key, "name", getattr(key, "idx", key))))


def _flat_shapes(tree) -> dict[tuple[str, ...], tuple[int, ...]]:
    """``{path of names: shape}`` of any pytree (arrays, ``ShapeDtypeStruct``, orbax metadata;
    dict keys and dataclass fields alike)."""
    return {tuple(_key_name(k) for k in path): tuple(getattr(leaf, "shape", np.shape(leaf)))
            for path, leaf in jax.tree_util.tree_leaves_with_path(tree)}


def _official(path: tuple[str, ...]) -> str | None:
    if len(path) < 3 or path[0] not in COLLECTIONS:
        return None
    try:
        return convert.flax_path_to_official(path)
    except (KeyError, ValueError, IndexError):
        return None


def tree_differences(got, want, *, unknown: Iterable[str] = (),
                     file_shapes: Mapping[tuple[str, ...], tuple[int, ...]] | None = None
                     ) -> list[Difference]:
    """Every leaf where the pytrees ``got`` and ``want`` differ in presence or shape.

    ``unknown``: official state_dict keys that map to no parameter (reported as not in the
    model); ``file_shapes``: stored shapes per path, for the messages.
    """
    got_shapes, want_shapes = _flat_shapes(got), _flat_shapes(want)
    file_shapes = file_shapes or {}
    out = [Difference("/".join(p), _official(p), want_shapes[p], None)
           for p in sorted(set(want_shapes) - set(got_shapes))]
    out += [Difference("/".join(p), None, None, got_shapes[p])
            for p in sorted(set(got_shapes) - set(want_shapes))]
    out += [Difference(f"{key} (a state_dict key)", None, None, None) for key in unknown]
    out += [Difference("/".join(p), _official(p), want_shapes[p], got_shapes[p], file_shapes.get(p))
            for p in sorted(set(got_shapes) & set(want_shapes)) if got_shapes[p] != want_shapes[p]]
    return out


def check_fit(got, want, source: str, *, unknown: Iterable[str] = (),
              file_shapes: Mapping[tuple[str, ...], tuple[int, ...]] | None = None,
              what: str = "the model configuration") -> None:
    """Raise :class:`WeightsMismatchError` unless ``got`` has exactly the leaves and shapes of
    ``want`` (and ``unknown`` is empty). The one fit check of the package: weights files,
    ``--init-from`` and run checkpoints (whole train states) all use it."""
    differences = tree_differences(got, want, unknown=unknown, file_shapes=file_shapes)
    if differences:
        raise WeightsMismatchError(source, differences, what)


def _fit_template(variables: Mapping, template: Mapping, source: str, **kwargs) -> dict:
    """``{"params", "batch_stats"}`` of ``variables`` as float32 numpy, after :func:`check_fit`."""
    if not isinstance(variables, Mapping):
        raise WeightsError(f"{source}: expected a mapping {{'params', 'batch_stats'}}, got "
                           f"{type(variables).__name__}")
    got = {k: variables[k] for k in COLLECTIONS if k in variables}
    want = {k: template[k] for k in COLLECTIONS if k in template}
    check_fit(got, want, source, **kwargs)
    return jax.tree.map(lambda a: np.asarray(a, np.float32), got)


# ----------------------------------------------------------------------------------------------
# Making variables
# ----------------------------------------------------------------------------------------------

def example_inputs(sample: Any = None):
    """Abstract model inputs ``(images, proj, depth_values)`` (``jax.ShapeDtypeStruct``).

    ``sample``: None (a minimal 2-view 32x32 input with 8 hypotheses; parameter shapes depend on
    none of batch, views, image size or sweep length), a loader sample / batch dict (``images
    [..., N, 3, H, W]``, ``depth_values [..., D]``), or ``(N, H, W[, D])``. Shapes: images
    ``[B, N, 3, H, W]``, proj ``{stage: [B, N, 2, 4, 4]}``, depth_values ``[B, D]``.
    """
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
    spec = lambda *shape: jax.ShapeDtypeStruct(tuple(batch) + shape, jnp.float32)  # noqa: E731
    return spec(n, 3, h, w), {key: spec(n, 2, 4, 4) for key in STAGES}, spec(d)


@functools.lru_cache(maxsize=8)
def _template_cached(config: CTMVSNetConfig, sample_key: tuple) -> dict:
    images, proj, depth_values = example_inputs(sample_key)
    shapes = jax.eval_shape(CTMVSNet(config).init, jax.random.PRNGKey(0), images, proj,
                            depth_values)
    return {"params": shapes["params"], "batch_stats": shapes.get("batch_stats", {})}


def template_variables(model_config: CTMVSNetConfig, sample: Any = None) -> dict:
    """The model's variable tree as ``jax.ShapeDtypeStruct`` leaves (traced, nothing computed;
    cached per configuration). ``sample`` as :func:`example_inputs`."""
    images, _, depth_values = example_inputs(sample)
    n, _, h, w = images.shape[-4:]
    return _template_cached(model_config, (n, h, w, depth_values.shape[-1]))


def _shape_spec(x) -> jax.ShapeDtypeStruct:
    return jax.ShapeDtypeStruct(np.shape(x), jnp.result_type(x))


def _make_lazy_init(model: CTMVSNet):
    def init(key, images, proj, depth_values):
        return model.lazy_init(key, images, proj, depth_values)

    return jax.jit(init)


@functools.lru_cache(maxsize=8)
def _jitted_lazy_init(model: CTMVSNet, specs_key):
    del specs_key  # part of the cache key only
    return _make_lazy_init(model)


def init_variables(model: CTMVSNet, images, proj_matrices, depth_values, seed: int = 0,
                   keep_compiled: bool = True) -> dict:
    """Fresh variables of ``model`` from the model's own initialisers (no forward computation).

    Only shapes of the inputs are used (arrays or ``jax.ShapeDtypeStruct``, as
    :func:`example_inputs`; parameter shapes do not depend on batch, views or image size). The
    key is XLA's ``rbg`` generator: compiling threefry for the model's ~370 parameter
    initialisers takes minutes on CPU. ``keep_compiled``: cache the compiled initialiser for the
    next call (~12 s to compile on 2 CPU cores; it keeps ~0.16 GB resident); training, which
    initialises once, passes False.
    """
    specs = jax.tree.map(_shape_spec, (images, proj_matrices, depth_values))
    key = (jax.tree.structure(specs),
           tuple((s.shape, str(s.dtype)) for s in jax.tree.leaves(specs)))
    init = _jitted_lazy_init(model, key) if keep_compiled else _make_lazy_init(model)
    variables = init(jax.random.key(seed, impl="rbg"), *specs)
    return {"params": variables["params"], "batch_stats": variables.get("batch_stats", {})}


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


# ----------------------------------------------------------------------------------------------
# Files
# ----------------------------------------------------------------------------------------------

def checkpoint_kind(path: str | os.PathLike) -> str:
    """``"orbax"`` (a directory), ``"npz"``, ``"torch"`` or ``"msgpack"``.

    By suffix first (``.npz``; ``.ckpt``/``.pth``/``.pt``/``.tar``; ``.msgpack``/``.flax``/
    ``.mpk``), otherwise by content: a zip holding ``.npy`` members is an npz, one holding
    ``data.pkl`` a torch file; a leading pickle opcode (``0x80``) is a legacy torch file; a
    msgpack map (``0x81``-``0x8f``, ``0xde``, ``0xdf``) a Flax msgpack.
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
    raise WeightsError(
        f"{path.resolve()}: cannot tell the weights format (expected an official PyTorch .ckpt, "
        f"a state_dict .npz, a Flax msgpack of {{'params', 'batch_stats'}} or a train.py "
        f"checkpoint folder)")


def strip_prefixes(state_dict: Mapping[str, Any]) -> dict[str, Any]:
    """Official names from a stored state_dict: where some keys start ``state_dict/`` (the parity
    fixtures, which hold inputs and outputs beside the weights) only those are kept; then a
    leading ``module.`` (DataParallel / DDP) is dropped."""
    if any(k.startswith(STATE_DICT_PREFIX) for k in state_dict):
        state_dict = {k[len(STATE_DICT_PREFIX):]: v for k, v in state_dict.items()
                      if k.startswith(STATE_DICT_PREFIX)}
    return {(k[len(MODULE_PREFIX):] if k.startswith(MODULE_PREFIX) else k): v
            for k, v in state_dict.items()}


def read_torch_state_dict(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """The state_dict of an official ``.ckpt`` (``{"model": state_dict, ...}``, ``{"state_dict":
    ...}`` or a bare state_dict) as name -> numpy, keys as stored. Read without PyTorch and
    without running the pickle's code (:mod:`ctmvs_jax.torch_checkpoint`)."""
    try:
        checkpoint = read_torch_checkpoint(path)
    except TorchCheckpointError as err:
        raise WeightsError(str(err)) from err
    path = Path(path).resolve()
    state_dict = checkpoint
    if isinstance(checkpoint, Mapping):
        for key in ("model", "state_dict"):
            if isinstance(checkpoint.get(key), Mapping):
                state_dict = checkpoint[key]
                break
    if not isinstance(state_dict, Mapping) or not state_dict:
        keys = list(checkpoint) if isinstance(checkpoint, Mapping) else type(checkpoint).__name__
        raise WeightsError(f"{path}: expected {{'model': state_dict, ...}} or a state_dict, "
                           f"got {keys}")
    others = [k for k, v in state_dict.items() if not isinstance(v, np.ndarray)]
    if others:
        raise WeightsError(f"{path}: expected a tensor for every state_dict key, got "
                           f"{type(state_dict[others[0]]).__name__} for {others[0]!r}"
                           + (f" (and {len(others) - 1} more)" if len(others) > 1 else ""))
    return {str(k): v for k, v in state_dict.items()}


def read_npz_state_dict(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """Every array of a state_dict ``.npz``, keys as stored."""
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as data:
            return {k: data[k] for k in data.files}
    except (ValueError, OSError, EOFError, zipfile.BadZipFile) as err:  # EOFError: an empty file
        raise WeightsError(f"{path.resolve()}: not a readable .npz of arrays "
                           f"({type(err).__name__}: {err})") from err


def read_state_dict(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """An official-name state_dict from a ``.ckpt`` or ``.npz``, prefixes stripped
    (:func:`strip_prefixes`)."""
    kind = checkpoint_kind(path)
    if kind not in ("torch", "npz"):
        raise WeightsError(f"{Path(path).resolve()}: a {kind} file holds no state_dict")
    raw = read_torch_state_dict(path) if kind == "torch" else read_npz_state_dict(path)
    return strip_prefixes(raw)


def variables_from_state_dict(state_dict: Mapping[str, Any], template: Mapping,
                              source: str = "state_dict") -> dict:
    """An official state_dict (prefixes allowed) as our variables, checked against ``template``
    (unknown, missing and mis-shaped keys all reported)."""
    mapped = convert.map_state_dict(strip_prefixes(state_dict), template)
    return _fit_template(unflatten_dict(mapped.variables), template, source,
                         unknown=mapped.unknown, file_shapes=mapped.official_shapes)


def run_checkpoint_steps(path: str | os.PathLike) -> list[Path]:
    """The orbax step folders (``<step>/state``) of a ``train.py`` checkpoint folder, newest
    first; ``[path]`` itself when it is one step."""
    path = Path(path).absolute()  # orbax wants absolute paths
    if (path / "state").is_dir():
        return [path]
    steps = sorted((int(p.name) for p in path.iterdir() if p.name.isdigit()
                    and (p / "state").is_dir()), reverse=True)
    if not steps:
        raise FileNotFoundError(f"{path.resolve()}: no checkpoint steps (expected <step>/state, "
                                f"as train.py writes under WORKDIR/checkpoints)")
    return [path / str(step) for step in steps]


def _read_orbax(path: Path, template: Mapping) -> tuple[dict, Path]:
    """Params and batch_stats of the newest readable step (older steps tried after a warning)."""
    import orbax.checkpoint as ocp

    candidates = run_checkpoint_steps(path)
    checkpointer = ocp.StandardCheckpointer()
    last_error: Exception | None = None
    for i, step_dir in enumerate(candidates):
        try:
            saved = checkpointer.metadata(step_dir / "state").item_metadata.tree
            got = {k: saved[k] for k in COLLECTIONS if k in saved}
            check_fit(got, {k: template[k] for k in COLLECTIONS}, f"checkpoint {step_dir}")
            restored = checkpointer.restore(step_dir / "state")
            return {k: restored[k] for k in COLLECTIONS if k in restored}, step_dir
        except WeightsMismatchError:
            raise
        except Exception as err:  # noqa: BLE001 - any unreadable step falls back to an older one
            last_error = err
            left = candidates[i + 1:]
            logger.warning("checkpoint %s is unreadable (%s: %s); %s", step_dir,
                           type(err).__name__, str(err).splitlines()[0] if str(err) else "",
                           f"falling back to {left[0].name}" if left else "no older step left")
    raise WeightsError(f"{path.resolve()}: no readable checkpoint step (newest "
                       f"{candidates[0].name}: {type(last_error).__name__})") from last_error


class LoadedWeights(NamedTuple):
    """What :func:`read_weights` read: ``variables`` (float32 numpy ``{"params",
    "batch_stats"}``) and ``provenance`` (``{"checkpoint": absolute path, "format", "sha256"``
    of a file, ``"step"`` of an orbax checkpoint, ``"random_weights": False}``)."""

    variables: dict
    provenance: dict


def read_weights(path: str | os.PathLike, model_config: CTMVSNetConfig | None = None, *,
                 template: Mapping | None = None) -> LoadedWeights:
    """Read weights for ``CTMVSNet(model_config)`` (or onto ``template``) from any format.

    Args:
      path: see the module docstring (:func:`checkpoint_kind`).
      model_config: the architecture the weights must fit (``ndepths`` changes DFGA shapes);
        default ``CTMVSNetConfig()``. Ignored when ``template`` is given.
      template: a variable tree to fit (e.g. the variables training just initialised).
    Raises:
      FileNotFoundError (full path), :class:`WeightsError` (unknown or corrupt file), :class:`WeightsMismatchError`.
    """
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"checkpoint not found: {path.resolve()}")
    if template is None:
        template = template_variables(model_config or CTMVSNetConfig())
    kind = checkpoint_kind(path)
    source = f"{kind} checkpoint {path.resolve()}"
    provenance = {"checkpoint": os.fspath(path.resolve()), "format": kind, "sha256": None,
                  "step": None, "random_weights": False}
    if kind == "orbax":
        variables, step_dir = _read_orbax(path, template)
        provenance["step"] = int(step_dir.name) if step_dir.name.isdigit() else None
        return LoadedWeights(_fit_template(variables, template, f"checkpoint {step_dir}"),
                             provenance)
    provenance["sha256"] = file_sha256(path)
    if kind in ("torch", "npz"):
        return LoadedWeights(variables_from_state_dict(read_state_dict(path), template, source),
                             provenance)
    from flax import serialization

    try:
        variables = serialization.msgpack_restore(path.read_bytes())
    except Exception as err:  # noqa: BLE001 - msgpack raises several types on corrupt data
        raise WeightsError(f"{source}: not a readable Flax msgpack ({type(err).__name__}: "
                           f"{err})") from err
    return LoadedWeights(_fit_template(variables, template, source), provenance)


def load_variables(path: str | os.PathLike, model_config: CTMVSNetConfig | None = None, *,
                   template: Mapping | None = None) -> dict:
    """:func:`read_weights` without the provenance: ``{"params", "batch_stats"}`` (float32)."""
    return read_weights(path, model_config, template=template).variables


def file_sha256(path: str | os.PathLike) -> str:
    """The hex SHA-256 of a file's bytes (read in 1 MiB blocks)."""
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def save_state_dict_npz(path: str | os.PathLike, state_dict: Mapping[str, Any]) -> None:
    """Write a state_dict as ``.npz`` (keys kept), atomically."""
    if not os.fspath(path).endswith(".npz"):
        raise ValueError(f"save_state_dict_npz: expected a .npz path, got {os.fspath(path)}")
    with atomic_path(path) as tmp:
        np.savez(tmp, **{k: np.asarray(v) for k, v in state_dict.items()})


def save_variables_npz(path: str | os.PathLike, variables: Mapping) -> None:
    """Write variables as an official-name state_dict ``.npz`` (loads without torch or our tree
    structure), atomically."""
    save_state_dict_npz(path, convert.flax_to_torch(jax.device_get(variables)))


def save_variables_msgpack(path: str | os.PathLike, variables: Mapping) -> None:
    """Write ``{"params", "batch_stats"}`` as a Flax msgpack (``flax.serialization.to_bytes``),
    atomically."""
    from flax import serialization

    tree = {k: jax.device_get(variables[k]) for k in COLLECTIONS if k in variables}
    with atomic_path(path) as tmp:
        tmp.write_bytes(serialization.to_bytes(tree))
