"""The rename table between the reference `nomad.pth` state_dict and our Flax parameter tree.

Flax names mirror the PyTorch modules with list indices folded in (`_blocks.3` -> `_blocks_3`,
`down_modules.1.0` -> `down_modules_1_0`), so a module path maps back by unfolding trailing `_<int>`
groups. Leaves map by kind:

| Flax leaf              | torch tensor           | transform                                           |
|------------------------|------------------------|-----------------------------------------------------|
| Conv2d `kernel` (4-D)  | `weight` (O, I, kh, kw)| permute (2, 3, 1, 0) -> (kh, kw, I, O); depthwise I=1 |
| Conv1d `kernel` (3-D)  | `weight` (O, I, k)     | permute (2, 1, 0) -> (k, I, O)                        |
| ConvTranspose1d `kernel` | `weight` (I, O, k)   | permute (2, 1, 0) -> (k, O, I) (transpose_kernel=True) |
| Dense `kernel` (2-D)   | `weight` (out, in)     | transpose                                           |
| Norm `scale` / `bias`  | `weight` / `bias`      | identity                                            |
| `self_attn/in_proj/*`  | `self_attn.in_proj_weight` / `_bias` | transpose / identity (q, k, v rows in order) |
"""

from __future__ import annotations

import re
from typing import Callable, Iterator

import numpy as np

# Tensors of the reference module that NoMaD never uses in a forward pass.
UNUSED_PATTERNS = (
    re.compile(r"^vision_encoder\.(obs|goal)_encoder\._fc\.(weight|bias)$"),  # classifier heads
    re.compile(r"^vision_encoder\.sa_layer\."),  # template layer deep-copied by nn.TransformerEncoder
    re.compile(r"^vision_encoder\.positional_encoding\.pos_enc$"),  # fixed table, recomputed
)

_FOLD = re.compile(r"^(.*?)((?:_\d+)+)$")


def is_unused(torch_key: str) -> bool:
    return any(p.search(torch_key) for p in UNUSED_PATTERNS)


def torch_module_name(flax_name: str) -> str:
    """`down_modules_1_0` -> `down_modules.1.0`; `_bn0`, `norm1` unchanged."""
    m = _FOLD.match(flax_name)
    return f"{m.group(1)}.{'.'.join(m.group(2)[1:].split('_'))}" if m else flax_name


def torch_key(flax_path: tuple[str, ...]) -> str:
    """('vision_encoder', 'obs_encoder', '_blocks_3', '_bn1', 'scale') -> torch state_dict key."""
    *modules, leaf = flax_path
    if modules[-2:] == ["self_attn", "in_proj"]:
        return ".".join(torch_module_name(m) for m in modules[:-1]) + f".in_proj_{'weight' if leaf == 'kernel' else 'bias'}"
    name = {"kernel": "weight", "scale": "weight", "bias": "bias"}[leaf]
    return ".".join(torch_module_name(m) for m in modules) + "." + name


_KERNEL_PERM = {4: (2, 3, 1, 0), 3: (2, 1, 0), 2: (1, 0)}  # torch layout -> Flax layout, by rank


def to_flax(leaf: str, ndim: int) -> Callable[[np.ndarray], np.ndarray]:
    """The transform from the torch tensor to the Flax leaf of that kind and rank."""
    if leaf != "kernel":
        return lambda w: w
    perm = _KERNEL_PERM[ndim]
    return lambda w: np.ascontiguousarray(np.transpose(w, perm))


def to_torch(leaf: str, ndim: int) -> Callable[[np.ndarray], np.ndarray]:
    """The inverse of `to_flax`: a Flax leaf of that kind and rank in the torch tensor's layout."""
    if leaf != "kernel":
        return lambda w: w
    inverse = tuple(int(i) for i in np.argsort(_KERNEL_PERM[ndim]))
    return lambda w: np.ascontiguousarray(np.transpose(w, inverse))


def iter_leaves(tree: dict, prefix: tuple[str, ...] = ()) -> Iterator[tuple[tuple[str, ...], object]]:
    for k, v in tree.items():
        if isinstance(v, dict):
            yield from iter_leaves(v, prefix + (k,))
        else:
            yield prefix + (k,), v

