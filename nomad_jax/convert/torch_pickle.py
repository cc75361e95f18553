"""Read a PyTorch `torch.save` file without torch.

A modern `.pth` is a zip archive: `<root>/data.pkl` is a pickle whose tensors refer, through persistent
ids, to raw little-endian storages `<root>/data/<key>`. A restricted unpickler refuses every global but
tensors and (Ordered)dicts, so a checkpoint cannot run code on load; each tensor's offset, sizes and
strides are checked against its storage before any memory is read, so a crafted file cannot read outside
it.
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


class _Storage:
    """One storage of the archive: its values and its key (for messages)."""

    def __init__(self, key: str, values: np.ndarray):
        self.key, self.values = key, values


class _TensorRef:
    """A tensor as the pickle describes it; no memory is touched until `materialize` has checked that
    every element lies inside its storage."""

    def __init__(self, storage, offset, size, stride):
        self.storage, self.offset, self.size, self.stride = storage, offset, size, stride

    def materialize(self, name: str) -> np.ndarray:
        where = f"tensor {name!r} (storage {getattr(self.storage, 'key', '?')})"
        if not isinstance(self.storage, _Storage):
            raise CheckpointFormatError(f"{where}: its storage is not a storage of the archive")
        values, offset = self.storage.values, self.offset
        size, stride = tuple(self.size), tuple(self.stride)
        ints = lambda xs: all(isinstance(x, int) and not isinstance(x, bool) for x in xs)  # noqa: E731
        if not (isinstance(offset, int) and ints(size) and ints(stride)) or len(size) != len(stride):
            raise CheckpointFormatError(f"{where}: malformed offset/size/stride {offset!r} {size!r} {stride!r}")
        if offset < 0 or min(size, default=0) < 0 or min(stride, default=0) < 0:
            raise CheckpointFormatError(f"{where}: negative offset, size or stride ({offset}, {size}, {stride})")
        numel = int(np.prod(size, dtype=np.int64)) if size else 1
        if numel == 0:
            if offset > values.size:
                raise CheckpointFormatError(f"{where}: offset {offset} beyond its {values.size}-value storage")
            return np.zeros(size, values.dtype)
        last = offset + sum((n - 1) * st for n, st in zip(size, stride))
        if last >= values.size or numel > values.size:
            raise CheckpointFormatError(
                f"{where}: size {size} with stride {stride} at offset {offset} reaches element {last} "
                f"({numel} values) of a storage of {values.size}")
        if not size:
            return np.array(values[offset])
        itemsize = values.dtype.itemsize
        view = np.lib.stride_tricks.as_strided(values[offset:], shape=size, strides=tuple(x * itemsize for x in stride))
        return np.array(view, copy=True)


def _rebuild_tensor(storage, offset, size, stride, *_):
    return _TensorRef(storage, offset, size, stride)


def _rebuild_parameter(data, *_):
    return data


def _materialize(obj, name: str = ""):
    """Every `_TensorRef` in the unpickled containers as a checked NumPy array, named by its key path."""
    if isinstance(obj, _TensorRef):
        return obj.materialize(name)
    if isinstance(obj, dict):
        return type(obj)((k, _materialize(v, f"{name}.{k}" if name else str(k))) for k, v in obj.items())
    if isinstance(obj, (list, tuple)):
        return type(obj)(_materialize(v, f"{name}[{i}]") for i, v in enumerate(obj))
    if isinstance(obj, _Storage):
        raise CheckpointFormatError(f"{name or 'the checkpoint'}: a bare storage, not a tensor")
    return obj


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
        self._storages: dict[str, _Storage] = {}

    def find_class(self, module, name):
        if module == "torch" and name in _STORAGE_DTYPES:
            return _StorageType(name)
        if (module, name) in _ALLOWED:
            return _ALLOWED[(module, name)]
        raise CheckpointFormatError(
            f"refusing to unpickle {module}.{name}: only plain tensors in (Ordered)dicts are supported")

    def persistent_load(self, pid):
        if not isinstance(pid, tuple) or len(pid) < 5:
            raise CheckpointFormatError(f"unsupported persistent id {pid!r:.80}")
        kind, storage_type, key, _location, numel = pid[:5]
        if kind != "storage" or not isinstance(storage_type, _StorageType) or not isinstance(numel, int):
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
            self._storages[key] = _Storage(str(key), arr[:numel].astype(storage_type.dtype, copy=False))
        return self._storages[key]


def read_torch_file(path: str | Path) -> object:
    """Returns the unpickled object of a zip-format `torch.save` file with tensors as np.ndarray."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint not found: {path}")
    if not zipfile.is_zipfile(path):
        with open(path, "rb") as f:
            head = f.read(4)
        if head == b"PK\x03\x04":
            raise CheckpointFormatError(f"{path} is a truncated or damaged zip archive (copy it again)")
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
                obj = _Unpickler(f, zf, root, byteorder).load()
            except CheckpointFormatError:
                raise
            except Exception as e:  # truncated / corrupt pickle or archive member
                raise CheckpointFormatError(f"{path}: corrupt checkpoint ({type(e).__name__}: {e})") from e
    return _materialize(obj)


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
