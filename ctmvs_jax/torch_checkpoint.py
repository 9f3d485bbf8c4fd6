"""PyTorch checkpoints (``torch.save`` files: the official ``.ckpt``) read without PyTorch, and
without running any code their pickles name.

``torch.load`` unpickles the file, and a pickle may call any importable function: a downloaded
checkpoint read with ``weights_only=False`` runs what its author put there. This reader resolves
only the names a checkpoint of tensors needs (``torch._utils._rebuild_tensor_v2`` and its
siblings, the storage classes, ``collections.OrderedDict``, numpy's scalars) to functions of its
own that build numpy arrays; every other class or function becomes an inert :class:`Opaque`
placeholder that records its arguments (e.g. an ``argparse.Namespace`` of training arguments
saved beside the weights), so nothing is imported and nothing runs.

Two formats, told apart by their first bytes:

- **zip** (``torch.save``'s default since PyTorch 1.6): ``{name}/data.pkl`` (the pickle),
  ``{name}/data/{key}`` (one raw storage per key), ``{name}/byteorder`` (``little`` if absent).
- **legacy** (PyTorch 0.4-1.5, or ``_use_new_zipfile_serialization=False``): a magic-number
  pickle, the protocol version (1001), a system-info pickle, the object pickle, the list of
  storage keys, then per key an int64 element count and the storage's raw bytes (so the object
  pickle is read twice: for the storages' sizes, then over their data).

In both, a tensor is ``_rebuild_tensor_v2(storage, offset, size, stride, ...)``: here a copy of
``storage[offset:]`` viewed with ``size`` and ``stride`` (in elements), in the storage's dtype
(``bfloat16`` as JAX's ``jnp.bfloat16``). The tar format of PyTorch < 0.4 is not read.
"""

from __future__ import annotations

import collections
import io
import os
import pickle
import zipfile
from pathlib import Path
from typing import Any, Callable

import jax.numpy as jnp
import numpy as np

__all__ = ["TorchCheckpointError", "Opaque", "STORAGE_DTYPES", "read_torch_checkpoint"]

LEGACY_MAGIC = 0x1950A86A20F9469CFC6C  # torch/serialization.py MAGIC_NUMBER
LEGACY_PROTOCOL = 1001

#: ``torch.<Name>Storage`` -> numpy dtype (what ``_pickle_storage_type`` names).
STORAGE_DTYPES = {
    "DoubleStorage": np.float64, "FloatStorage": np.float32, "HalfStorage": np.float16,
    "BFloat16Storage": jnp.bfloat16, "LongStorage": np.int64, "IntStorage": np.int32,
    "ShortStorage": np.int16, "CharStorage": np.int8, "ByteStorage": np.uint8,
    "BoolStorage": np.bool_, "ComplexFloatStorage": np.complex64,
    "ComplexDoubleStorage": np.complex128,
}
# ``torch.float32`` etc. (``_rebuild_tensor_v3`` passes the dtype itself)
_TORCH_DTYPES = {"float64": np.float64, "double": np.float64, "float32": np.float32,
                 "float": np.float32, "float16": np.float16, "half": np.float16,
                 "bfloat16": jnp.bfloat16, "int64": np.int64, "long": np.int64,
                 "int32": np.int32, "int": np.int32, "int16": np.int16, "short": np.int16,
                 "int8": np.int8, "uint8": np.uint8, "bool": np.bool_,
                 "complex64": np.complex64, "complex128": np.complex128}


class TorchCheckpointError(ValueError):
    """A file that is not a readable PyTorch checkpoint; the message names the file."""


class Opaque:
    """An object of a class (or the result of a function) this reader does not import: its
    ``module`` and ``name``, the ``args`` it was built with, its pickled ``state``, and the
    items / elements a pickle added to it."""

    module = name = ""

    def __new__(cls, *args, **kwargs):
        obj = object.__new__(cls)
        obj.args, obj.state, obj.items, obj.elements = args, None, {}, []
        return obj

    def __init__(self, *args, **kwargs):
        pass

    def __setstate__(self, state):
        self.state = state

    def __setitem__(self, key, value):
        self.items[key] = value

    def append(self, value):
        self.elements.append(value)

    def extend(self, values):
        self.elements.extend(values)

    def __repr__(self) -> str:
        return f"<{self.module}.{self.name} (not imported)>"


def _tensor(storage: np.ndarray, offset: int, size, stride, *_ignored) -> np.ndarray:
    """``storage[offset:]`` as a tensor of ``size`` and ``stride`` (elements), copied."""
    size, stride = tuple(int(n) for n in size), tuple(int(s) for s in stride)
    if len(size) != len(stride) or min(size + stride + (offset,), default=0) < 0:
        raise TorchCheckpointError(f"a tensor of size {size}, stride {stride}, offset {offset}")
    last = offset + sum((n - 1) * s for n, s in zip(size, stride)) if all(size) else offset - 1
    if last >= len(storage):
        raise TorchCheckpointError(f"a tensor of size {size}, stride {stride} at offset {offset} "
                                   f"runs past its storage of {len(storage)} elements")
    item = storage.dtype.itemsize
    view = np.lib.stride_tricks.as_strided(storage[offset:] if all(size) else storage[:0],
                                           size, [s * item for s in stride], writeable=False)
    return np.array(view)


def _tensor_v3(storage, offset, size, stride, requires_grad, hooks, dtype, *_ignored):
    return _tensor(storage.view(dtype) if isinstance(dtype, np.dtype) else storage, offset,
                   size, stride)


def _from_type_v2(func, new_type, args, state):
    """A tensor subclass: the tensor ``func(*args)`` builds (the subclass is dropped)."""
    return func(*args)


_DTYPE_NAMES = {name: np.dtype(dtype) for name, dtype in _TORCH_DTYPES.items()}
_FUNCTIONS: dict[tuple[str, str], Callable] = {
    ("torch._utils", "_rebuild_tensor"): _tensor,
    ("torch._utils", "_rebuild_tensor_v2"): _tensor,
    ("torch._utils", "_rebuild_tensor_v3"): _tensor_v3,
    ("torch._utils", "_rebuild_parameter"): lambda data, *_: data,
    ("torch._utils", "_rebuild_parameter_with_state"): lambda data, *_: data,
    ("torch._tensor", "_rebuild_from_type_v2"): _from_type_v2,
    ("collections", "OrderedDict"): collections.OrderedDict,
    ("_codecs", "encode"): lambda text, encoding="utf-8", *_: text.encode(encoding),
    ("builtins", "set"): set, ("builtins", "frozenset"): frozenset,
    ("builtins", "complex"): complex, ("builtins", "slice"): slice,
    ("numpy", "dtype"): np.dtype,
    ("numpy.core.multiarray", "scalar"): lambda dtype, data=b"": np.frombuffer(data, dtype)[0],
    ("numpy._core.multiarray", "scalar"): lambda dtype, data=b"": np.frombuffer(data, dtype)[0],
}


class _Unpickler(pickle.Unpickler):
    """Resolves only :data:`_FUNCTIONS`, storage classes and dtypes; storages come from
    ``storage(key, dtype, numel)``."""

    def __init__(self, file, storage: Callable[[str, np.dtype, int], np.ndarray]):
        super().__init__(file)
        self._storage = storage
        self._opaque: dict[tuple[str, str], type] = {}

    def find_class(self, module: str, name: str):
        if (module, name) in _FUNCTIONS:
            return _FUNCTIONS[module, name]
        if module == "torch" and name in STORAGE_DTYPES:
            return np.dtype(STORAGE_DTYPES[name])
        if module == "torch" and name in _DTYPE_NAMES:
            return _DTYPE_NAMES[name]
        if (module, name) not in self._opaque:
            self._opaque[module, name] = type(name, (Opaque,), {"module": module, "name": name})
        return self._opaque[module, name]

    def persistent_load(self, pid):
        kind = pid[0].decode() if isinstance(pid[0], bytes) else pid[0]
        if kind != "storage":
            raise TorchCheckpointError(f"a persistent id of kind {kind!r} (expected 'storage')")
        dtype, key, _location, numel = pid[1:5]
        if not isinstance(dtype, np.dtype):  # e.g. torch.UntypedStorage: raw bytes
            dtype = np.dtype(np.uint8)
        storage = self._storage(str(key), dtype, int(numel))
        view = pid[5] if len(pid) > 5 else None
        if view is not None:  # legacy: (view key, offset, size) into the root storage
            _, offset, size = view
            storage = storage[int(offset):int(offset) + int(size)]
        return storage


def _read_zip(path: Path) -> Any:
    with zipfile.ZipFile(path) as archive:
        pickles = [n for n in archive.namelist() if n.endswith("data.pkl")]
        if len(pickles) != 1:
            raise TorchCheckpointError(f"{path}: expected one */data.pkl in the zip archive, "
                                       f"found {len(pickles)}")
        prefix = pickles[0][:-len("data.pkl")]
        names = set(archive.namelist())
        big = (prefix + "byteorder" in names
               and archive.read(prefix + "byteorder").strip() == b"big")
        cache: dict[str, np.ndarray] = {}

        def storage(key: str, dtype: np.dtype, numel: int) -> np.ndarray:
            if key not in cache:
                member = f"{prefix}data/{key}"
                if member not in names:
                    raise TorchCheckpointError(f"{path}: storage {key} is missing ({member})")
                data = np.frombuffer(archive.read(member), dtype.newbyteorder(">") if big
                                     and dtype.itemsize > 1 else dtype)
                if len(data) < numel:
                    raise TorchCheckpointError(f"{path}: storage {key} holds {len(data)} of "
                                               f"its {numel} elements")
                cache[key] = data.astype(dtype, copy=False)
            return cache[key]

        return _Unpickler(io.BytesIO(archive.read(pickles[0])), storage).load()


def _read_legacy(path: Path) -> Any:
    with open(path, "rb") as handle:
        if pickle.load(handle) != LEGACY_MAGIC:
            raise TorchCheckpointError(f"{path}: expected PyTorch's magic number first")
        if (version := pickle.load(handle)) != LEGACY_PROTOCOL:
            raise TorchCheckpointError(f"{path}: protocol version {version}, expected "
                                       f"{LEGACY_PROTOCOL}")
        info = pickle.load(handle)  # {protocol_version, little_endian, type_sizes}: plain data
        order = "<" if not isinstance(info, dict) or info.get("little_endian", True) else ">"
        # The storages follow the object pickle, so it is read twice: once to learn each
        # storage's dtype and size, then again over the filled storages.
        start, buffers = handle.tell(), {}

        def storage(key: str, dtype: np.dtype, numel: int) -> np.ndarray:
            return buffers.setdefault(key, np.zeros(numel, dtype))

        _Unpickler(handle, storage).load()
        for key in pickle.load(handle):
            buffer = buffers[str(key)]
            count = int(np.frombuffer(handle.read(8), "<i8")[0])
            raw = handle.read(count * buffer.dtype.itemsize)
            if count != len(buffer) or len(raw) != count * buffer.dtype.itemsize:
                raise TorchCheckpointError(f"{path}: storage {key} holds {len(raw)} bytes, "
                                           f"expected {len(buffer)} elements")
            kind = buffer.dtype.newbyteorder(order) if buffer.dtype.itemsize > 1 else buffer.dtype
            buffer[:] = np.frombuffer(raw, kind)
        handle.seek(start)
        result = _Unpickler(handle, storage).load()
    return result


def read_torch_checkpoint(path: str | os.PathLike) -> Any:
    """The object a ``torch.save`` file holds, with numpy arrays for its tensors and
    :class:`Opaque` placeholders for any other class. Raises FileNotFoundError (full path) and
    :class:`TorchCheckpointError` (naming the file) for anything else."""
    path = Path(path).resolve()
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint not found: {path}")
    try:
        if zipfile.is_zipfile(path):
            return _read_zip(path)
        return _read_legacy(path)
    except TorchCheckpointError as err:
        message = str(err)
        raise TorchCheckpointError(message if str(path) in message else f"{path}: {message}") \
            from None
    except (pickle.UnpicklingError, EOFError, ValueError, TypeError, KeyError, IndexError,
            AttributeError, zipfile.BadZipFile) as err:
        raise TorchCheckpointError(f"{path}: not a readable PyTorch checkpoint "
                                   f"({type(err).__name__}: {err})") from err
