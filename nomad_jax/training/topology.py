"""Devices to compile for without having them: a TPU slice from libtpu's topology description (any host,
no TPU: `pip install -e ".[tpu]"`), or the host's own CPU devices; and each TPU chip's public figures,
for the roofline estimates of `training.compile_check`.

Names: `v4:AxBxC`, `v5p:AxBxC`, `v5e:AxB`, `v6e:AxB` (chips along each axis of the slice: `v5e:16x16` is a
v5e-256, 64 hosts) and `cpu:N` (N CPU devices of this process).
"""

from __future__ import annotations

import dataclasses
import functools
import re

GiB = 2**30


@dataclasses.dataclass(frozen=True)
class Chip:
    """One accelerator chip's public figures (per chip, not per TensorCore)."""

    name: str
    peak_bf16_flops: float  # FLOP/s
    hbm_bytes: int
    hbm_bytes_per_s: float
    source: str


CHIPS = {
    "v4": Chip("TPU v4", 275e12, 32 * GiB, 1228e9, "https://cloud.google.com/tpu/docs/v4"),
    "v5e": Chip("TPU v5e", 197e12, 16 * GiB, 819e9, "https://cloud.google.com/tpu/docs/v5e"),
    "v5p": Chip("TPU v5p", 459e12, 95 * 10**9, 2765e9, "https://cloud.google.com/tpu/docs/v5p"),
    "v6e": Chip("TPU v6e", 918e12, 32 * 10**9, 1638e9, "https://cloud.google.com/tpu/docs/v6e"),
}
# v4 and v5p chips hold two TensorCores; as JAX uses them on a pod, each chip is one device ("megacore").
_MEGACORE = ("v4", "v5p")
_TPU_AXES = {"v4": 3, "v5p": 3, "v5e": 2, "v6e": 2}
_NAME = re.compile(r"^(v4|v5p|v5e|v6e|cpu):(\d+(?:x\d+)*)$")


@dataclasses.dataclass(frozen=True)
class Target:
    """The devices of a `--topology` and what is known of their chip."""

    name: str
    devices: tuple
    chip: Chip | None  # None: no public figures (CPU devices)

    @property
    def platform(self) -> str:
        return self.devices[0].platform

    @property
    def hosts(self) -> int:
        return len({d.process_index for d in self.devices})


def parse(name: str) -> tuple[str, tuple[int, ...]]:
    """("v5e", (16, 16)) for "v5e:16x16"; a one-line error naming --topology for anything else."""
    m = _NAME.match(name or "")
    if m is None:
        raise ValueError(f"--topology {name!r}: expected v4:AxBxC, v5p:AxBxC, v5e:AxB, v6e:AxB or cpu:N "
                         "(e.g. v5e:16x16 for a v5e-256)")
    kind, dims = m.group(1), tuple(int(x) for x in m.group(2).split("x"))
    want = _TPU_AXES.get(kind, 1)
    if len(dims) != want or min(dims) < 1:
        raise ValueError(f"--topology {name!r}: a {kind} slice is named by {want} chip counts >= 1 "
                         f"({'x'.join(['N'] * want)})")
    return kind, dims


@functools.lru_cache(maxsize=None)
def target(name: str) -> Target:
    """The devices `name` names (compile-only devices for a TPU slice; real ones for `cpu:N`); the same
    objects on every call, so meshes over them are equal and compiled steps are reused."""
    import jax

    kind, dims = parse(name)
    if kind == "cpu":
        n = dims[0]
        have = jax.devices("cpu")
        if len(have) < n:
            raise ValueError(f"--topology {name}: this process has {len(have)} CPU devices; start it with "
                             f"XLA_FLAGS=--xla_force_host_platform_device_count={n} (compile-only does this itself)")
        return Target(name, tuple(have[:n]), None)
    from jax.experimental import topologies

    kwargs = {"chip_config_name": "megacore"} if kind in _MEGACORE else {}
    try:
        desc = topologies.get_topology_desc(topology_name=name, platform="tpu", **kwargs)
    except Exception as e:  # no libtpu, or a shape libtpu does not know
        first = (str(e).strip().splitlines() or [type(e).__name__])[0][:200]
        hint = " (install the TPU compiler: pip install -e \".[tpu]\")" if "libtpu" in first.lower() or isinstance(
            e, (ImportError, RuntimeError)) else ""
        raise ValueError(f"--topology {name}: {first}{hint}") from e
    return Target(name, tuple(desc.devices), CHIPS[kind])
