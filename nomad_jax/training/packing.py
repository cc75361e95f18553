"""The train state's parameters, gradients, Adam moments and EMA as a few dense buffers.

A TPU stores an array's two minor dimensions in (8, 128) tiles, so the `nomad` model's 628 leaves
(biases, GroupNorm scales, (3, 3, 1, C) depthwise kernels) cost ~150 bytes per parameter in an update
written leaf by leaf, where one dense AdamW + EMA pass needs ~36. The step's programs therefore hold each
group of leaves (one per dtype and sharding) as one (rows, 128) buffer, each leaf on whole rows of it: the
update is a few elementwise passes over dense buffers, the forward pass reads the parameter tree as row
slices of them (`Packed.tree`), and the gradient of the loss with respect to the buffers is itself packed.

Checkpoints keep the tree layout (`unpack_state` before saving, `pack_state` after restoring), so a run's
files do not depend on this and older runs resume.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Any, Callable

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

ROW = 128  # elements per row: the minor dimension of a TPU tile
ROWS_MULTIPLE = 16  # a group's rows: whole tiles of 16-bit and of 32-bit elements on every shard


@dataclasses.dataclass(frozen=True)
class Group:
    dtype: str
    sharded: bool  # split by rows over the mesh's fsdp axis
    rows: int


@dataclasses.dataclass(frozen=True)
class Slot:
    """Where one leaf lives: `group`'s rows from `row`, its elements in order, the rest of its last row 0."""

    group: int
    row: int
    shape: tuple[int, ...]


@dataclasses.dataclass(frozen=True)
class Layout:
    """Which rows of which buffer hold each leaf of a parameter tree. Hashable: programs are keyed by it."""

    treedef: Any
    slots: tuple[Slot, ...]
    groups: tuple[Group, ...]

    @classmethod
    def of(cls, tree, sharded: Callable[[Any], bool] = lambda x: False, shards: int = 1) -> "Layout":
        """The layout of `tree` (arrays or ShapeDtypeStructs): one group per (dtype, `sharded(leaf)`), leaves
        in tree order, each group's rows a multiple of `ROWS_MULTIPLE` (times `shards` for a sharded one)."""
        leaves, treedef = jax.tree.flatten(tree)
        keys = sorted({(str(np.dtype(x.dtype)), bool(sharded(x))) for x in leaves})
        used = dict.fromkeys(keys, 0)
        slots = []
        for x in leaves:
            key = (str(np.dtype(x.dtype)), bool(sharded(x)))
            slots.append(Slot(keys.index(key), used[key], tuple(x.shape)))
            used[key] += -(-math.prod(x.shape) // ROW)
        groups = []
        for dtype, is_sharded in keys:
            multiple = ROWS_MULTIPLE * (shards if is_sharded else 1)
            groups.append(Group(dtype, is_sharded, max(-(-used[(dtype, is_sharded)] // multiple), 1) * multiple))
        return cls(treedef, tuple(slots), tuple(groups))

    @property
    def parameters(self) -> int:
        """Elements of the tree's leaves."""
        return sum(math.prod(slot.shape) for slot in self.slots)

    @property
    def elements(self) -> int:
        """Elements of the buffers, padding included."""
        return sum(g.rows * ROW for g in self.groups)

    def pack(self, tree) -> "Packed":
        """The buffers of `tree` (NumPy leaves give NumPy buffers, on the host; others jax arrays)."""
        leaves = self.treedef.flatten_up_to(tree)
        xp = np if all(isinstance(x, np.ndarray) for x in leaves) else jnp
        parts: list[list] = [[] for _ in self.groups]
        for slot, x in zip(self.slots, leaves):
            flat = xp.reshape(x, (-1,))
            parts[slot.group].append(xp.pad(flat, (0, -flat.shape[0] % ROW)))
        buffers = []
        for g, group in enumerate(self.groups):
            flat = xp.concatenate(parts[g]) if parts[g] else xp.zeros((0,), group.dtype)
            flat = xp.pad(flat, (0, group.rows * ROW - flat.shape[0]))
            buffers.append(xp.reshape(flat, (group.rows, ROW)).astype(group.dtype))
        return Packed(tuple(buffers), self)

    def unpack(self, buffers) -> Any:
        """The parameter tree: each leaf its rows of its buffer, reshaped."""
        leaves = []
        for slot in self.slots:
            n = math.prod(slot.shape)
            rows = buffers[slot.group][slot.row:slot.row + -(-n // ROW)]
            leaves.append(rows.reshape(-1)[:n].reshape(slot.shape))
        return self.treedef.unflatten(leaves)


@flax.struct.dataclass
class Packed:
    """A parameter-shaped tree as its layout's buffers (a pytree whose leaves are the buffers)."""

    buffers: tuple
    layout: Layout = flax.struct.field(pytree_node=False)

    def tree(self):
        return _unpack(self.layout, self.buffers)


@functools.partial(jax.custom_vjp, nondiff_argnums=(0,))
def _unpack(layout: Layout, buffers):
    """`layout.unpack`, whose gradient is the cotangent tree packed: one concatenation per buffer (the
    transpose autodiff derives, a zero-padded buffer per leaf summed, costs a buffer-sized add per leaf)."""
    return layout.unpack(buffers)


def _unpack_fwd(layout, buffers):
    return layout.unpack(buffers), None


def _unpack_bwd(layout, _, cotangents):
    return (layout.pack(cotangents).buffers,)


_unpack.defvjp(_unpack_fwd, _unpack_bwd)


def is_packed(x) -> bool:
    return isinstance(x, Packed)


def as_tree(params):
    """The parameter tree of `params`, packed or not."""
    return params.tree() if is_packed(params) else params


def unpack_state(state):
    """`state` with every packed tree in it (parameters, EMA, the optimizer's moments) as its tree."""
    return jax.tree.map(as_tree, state, is_leaf=is_packed)


def pack_state(state, layout: Layout):
    """`state` with every subtree shaped like `layout`'s tree packed."""
    def fits(x) -> bool:
        return jax.tree.structure(x) == layout.treedef

    return jax.tree.map(lambda x: layout.pack(x) if fits(x) else x, state, is_leaf=fits)
