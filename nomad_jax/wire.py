"""The policy server's messages (`nomad_jax.serving`, `runtime.remote`): a JSON header and raw array bytes,
NumPy only, so the robot side adds no encoding library.

    b"NMD1" | header length (u32, little-endian) | header (UTF-8 JSON) | array bytes, back to back

The header is `{"fields": {...}, "arrays": [{"name", "dtype", "shape"}, ...]}`; each array's bytes are
C-ordered little-endian, in the order listed, and decode without a copy (`np.frombuffer`). Why not
msgpack with numpy extensions (openpi's choice): a frame at the model's 96 px is 27 KB and a tick a few
arrays, so the JSON header costs nothing measurable, the format needs no package on a robot computer,
and decoding can refuse what it does not expect (an unknown dtype, a shape whose bytes disagree with
the message, more than `max_bytes`) before allocating anything: no pickle, no object arrays.
"""

from __future__ import annotations

import json
import math
import struct

import numpy as np

MAGIC = b"NMD1"
DTYPES = ("uint8", "bool", "int32", "float32")  # what the graphs take and give
MAX_BYTES = 32 * 2**20  # a message's size limit, both ways: ~1,100 frames at 96 px
MAX_DIMS = 6


class WireError(ValueError):
    """A message that is not one of ours, or breaks a limit: answered with an error, never decoded further."""


def encode(fields: dict | None = None, arrays: dict[str, np.ndarray] | None = None) -> bytes:
    """One message: JSON-able `fields` and named arrays (of `DTYPES`)."""
    specs, parts = [], []
    for name, a in (arrays or {}).items():
        a = np.asarray(a)
        a = a if a.flags.c_contiguous else np.ascontiguousarray(a)  # (which would make a scalar 1-d)
        if str(a.dtype) not in DTYPES:
            raise WireError(f"array {name!r}: dtype {a.dtype} is not one of {', '.join(DTYPES)}")
        specs.append({"name": name, "dtype": str(a.dtype), "shape": list(a.shape)})
        parts.append(a.astype(a.dtype.newbyteorder("<"), copy=False).tobytes())
    header = json.dumps({"fields": fields or {}, "arrays": specs}, separators=(",", ":")).encode()
    return b"".join([MAGIC, struct.pack("<I", len(header)), header, *parts])


def decode(message: bytes, max_bytes: int = MAX_BYTES) -> tuple[dict, dict[str, np.ndarray]]:
    """(fields, arrays) of `message`; `WireError` naming what is wrong with anything else."""
    if not isinstance(message, (bytes, bytearray, memoryview)):
        raise WireError("a text message: the protocol is binary")
    view = memoryview(message)
    if len(view) > max_bytes:
        raise WireError(f"message of {len(view)} bytes, over the limit of {max_bytes}")
    if len(view) < 8 or bytes(view[:4]) != MAGIC:
        raise WireError("not a nomad_jax message (bad magic)")
    (n,) = struct.unpack("<I", view[4:8])
    if 8 + n > len(view):
        raise WireError("header runs past the end of the message")
    try:
        header = json.loads(bytes(view[8:8 + n]))
        fields, specs = header["fields"], header["arrays"]
        if not isinstance(fields, dict) or not isinstance(specs, list):
            raise TypeError
    except (ValueError, KeyError, TypeError):
        raise WireError("the header is not a JSON object with 'fields' and 'arrays'") from None
    arrays, at = {}, 8 + n
    for spec in specs:
        try:
            name, dtype, shape = spec["name"], spec["dtype"], tuple(spec["shape"])
        except (KeyError, TypeError):
            raise WireError("an array spec without name, dtype and shape") from None
        if not isinstance(name, str) or dtype not in DTYPES:
            raise WireError(f"array {name!r}: dtype {dtype!r} is not one of {', '.join(DTYPES)}")
        if len(shape) > MAX_DIMS or not all(isinstance(d, int) and 0 <= d for d in shape):
            raise WireError(f"array {name!r}: shape {list(shape)} is not up to {MAX_DIMS} sizes >= 0")
        size = math.prod(shape) * np.dtype(dtype).itemsize
        if at + size > len(view):
            raise WireError(f"array {name!r}: {list(shape)} {dtype} runs past the end of the message")
        arrays[name] = np.frombuffer(view[at:at + size], np.dtype(dtype).newbyteorder("<")).reshape(shape)
        at += size
    if at != len(view):
        raise WireError(f"{len(view) - at} bytes after the last array")
    return fields, arrays
