"""One device mesh for the whole job, and the shardings of batches and train state."""

from __future__ import annotations

import jax
import numpy as np
from jax.sharding import NamedSharding
from jax.sharding import PartitionSpec as P

from nomad_jax.training.packing import Packed

DATA, FSDP = "data", "fsdp"


def make_mesh(fsdp: int = 1, devices=None) -> jax.sharding.Mesh:
    """(data, fsdp) over `devices` (default: all devices of all processes; or a slice's compile-only
    devices, `training.topology`); batches split over both axes."""
    devices = jax.devices() if devices is None else list(devices)
    n = len(devices)
    if n % fsdp:
        raise ValueError(f"fsdp={fsdp} does not divide the {n} devices")
    devices = np.asarray(devices).reshape(n // fsdp, fsdp)
    auto = getattr(jax.sharding, "AxisType", None)
    if auto is not None:
        return jax.sharding.Mesh(devices, (DATA, FSDP), axis_types=(auto.Auto, auto.Auto))
    return jax.sharding.Mesh(devices, (DATA, FSDP))


def batch_sharding(mesh) -> NamedSharding:
    return NamedSharding(mesh, P((DATA, FSDP)))


def replicated(mesh) -> NamedSharding:
    return NamedSharding(mesh, P())


def packed_sharding(mesh, layout):
    """The shardings of a packed tree's buffers (`training.packing`): a sharded group by rows over fsdp."""
    return Packed(tuple(NamedSharding(mesh, P(FSDP, None)) if g.sharded else replicated(mesh) for g in layout.groups),
                  layout)


def param_sharding(mesh, shapes, min_size: int):
    """FSDP: shard each leaf of at least `min_size` elements along its largest dimension divisible by the
    fsdp axis; replicate the rest."""
    n = mesh.shape[FSDP]

    def spec(x):
        if n == 1 or x.size < min_size:
            return replicated(mesh)
        dims = sorted(range(len(x.shape)), key=lambda d: -x.shape[d])
        for d in dims:
            if x.shape[d] % n == 0:
                return NamedSharding(mesh, P(*([None] * d + [FSDP])))
        return replicated(mesh)

    return jax.tree.map(spec, shapes)

