"""Read a PyTorch `torch.save` file without torch.

A modern `.pth` is a zip archive: `<root>/data.pkl` is a pickle whose tensors refer, through persistent
ids, to raw little-endian storages `<root>/data/<key>`. A restricted unpickler rebuilds each tensor as a
NumPy array and refuses every other global, so a checkpoint cannot run code on load.
"""

from __future__ import annotations

import collections
import pickle
import zipfile
from pathlib import Path

import numpy as np

_STORAGE_DTYPES = {
    "FloatStorage": np.float32, "DoubleStorage": np.float64, "HalfStorage": np.float16,
    "LongStorage": np.int64, "IntStorage": np.int32, "ShortStorage": np.int16, "CharStorage": np.int8,
    "ByteStorage": np.uint8, "BoolStorage": np.bool_, "BFloat16Storage": "bfloat16",
}


class CheckpointFormatError(ValueError):
    """The file is not a readable PyTorch checkpoint."""


class _StorageType:
    def __init__(self, name: str):
        self.name = name
        dt = _STORAGE_DTYPES[name]
        if dt == "bfloat16":
            import ml_dtypes  # ships with jax

            dt = ml_dtypes.bfloat16
        self.dtype = np.dtype(dt)


def _rebuild_tensor(storage, offset, size, stride, *_):
    if len(size) == 0:
        return storage[offset].copy()
    itemsize = storage.dtype.itemsize
    view = np.lib.stride_tricks.as_strided(
        storage[offset:], shape=tuple(size), strides=tuple(s * itemsize for s in stride))
    return np.array(view, copy=True)


def _rebuild_parameter(data, requires_grad=None, backward_hooks=None, *_):
    return data


_ALLOWED = {
    ("collections", "OrderedDict"): collections.OrderedDict,
    ("torch._utils", "_rebuild_tensor_v2"): _rebuild_tensor,
    ("torch._utils", "_rebuild_parameter"): _rebuild_parameter,
    ("torch._utils", "_rebuild_parameter_with_state"): _rebuild_parameter,
}


class _Unpickler(pickle.Unpickler):
    def __init__(self, file, zf: zipfile.ZipFile, root: str, byteorder: str):
        super().__init__(file)
        self._zf, self._root, self._byteorder = zf, root, byteorder
        self._storages: dict[str, np.ndarray] = {}

    def find_class(self, module, name):
        if module == "torch" and name in _STORAGE_DTYPES:
            return _StorageType(name)
        if (module, name) in _ALLOWED:
            return _ALLOWED[(module, name)]
        raise CheckpointFormatError(
            f"refusing to unpickle {module}.{name}: only plain tensors in (Ordered)dicts are supported")

    def persistent_load(self, pid):
        kind, storage_type, key, _location, numel = pid[:5]
        if kind != "storage" or not isinstance(storage_type, _StorageType):
            raise CheckpointFormatError(f"unsupported persistent id {pid[:2]!r}")
        if key not in self._storages:
            try:
                raw = self._zf.read(f"{self._root}/data/{key}")
            except KeyError as e:
                raise CheckpointFormatError(f"storage {key} is missing from the archive") from e
            dt = storage_type.dtype.newbyteorder("<" if self._byteorder == "little" else ">")
            arr = np.frombuffer(raw, dtype=dt)
            if arr.size < numel:
                raise CheckpointFormatError(f"storage {key} holds {arr.size} values, expected {numel}")
            self._storages[key] = arr.astype(storage_type.dtype, copy=False)
        return self._storages[key]


def read_torch_file(path: str | Path) -> object:
    """Returns the unpickled object of a zip-format `torch.save` file with tensors as np.ndarray."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint not found: {path}")
    if not zipfile.is_zipfile(path):
        raise CheckpointFormatError(
            f"{path} is not a zip-format torch checkpoint (legacy torch<1.6 files are not supported; "
            "re-save it with a current torch.save)")
    with zipfile.ZipFile(path) as zf:
        pkls = [n for n in zf.namelist() if n.endswith("/data.pkl") and n.count("/") == 1]
        if len(pkls) != 1:
            raise CheckpointFormatError(f"{path}: expected one <root>/data.pkl in the archive, found {pkls}")
        root = pkls[0].split("/")[0]
        names = set(zf.namelist())
        byteorder = "little"
        if f"{root}/byteorder" in names:
            byteorder = zf.read(f"{root}/byteorder").decode().strip()
        with zf.open(pkls[0]) as f:
            try:
                return _Unpickler(f, zf, root, byteorder).load()
            except CheckpointFormatError:
                raise
            except Exception as e:  # truncated / corrupt pickle
                raise CheckpointFormatError(f"{path}: corrupt checkpoint pickle ({e})") from e


def read_state_dict(path: str | Path) -> dict[str, np.ndarray]:
    """A flat {name: array} state_dict; accepts a bare state_dict or {'model'|'state_dict': ...}."""
    obj = read_torch_file(path)
    if isinstance(obj, dict):
        for k in ("state_dict", "model"):
            if k in obj and isinstance(obj[k], dict):
                obj = obj[k]
                break
    if not isinstance(obj, dict) or not all(isinstance(v, np.ndarray) for v in obj.values()):
        raise CheckpointFormatError(f"{path} does not hold a state_dict of tensors")
    return dict(obj)
