"""What the train step eats: host-local batches from the data pipeline (or synthetic ones), assembled
into global arrays over the mesh."""

from __future__ import annotations

import collections
import dataclasses
import itertools
from typing import Iterable, Iterator

import jax
import numpy as np

from nomad_jax.training.config import TrainConfig
from nomad_jax.training.processes import process_barrier

MODEL_KEYS = ("obs", "goal", "normalized_deltas", "action_mask", "distance", "goal_normalized_deltas",
              "goal_action_mask")


def local_batch_size(cfg: TrainConfig) -> int:
    n = jax.process_count()
    if cfg.batch_size < 1 or cfg.batch_size % n:
        raise ValueError(f"batch_size {cfg.batch_size} must be a positive multiple of the {n} processes")
    return cfg.batch_size // n


def make_batches(cfg: TrainConfig, split: str, train: bool, skip: int = 0):
    """This process's NumPy batches of `split` (the run's model decides frames and labels)."""
    from nomad_jax.data.pipeline import iterate

    return iterate(cfg.data, cfg.model, split, local_batch_size(cfg), seed=cfg.seed, train=train,
                   process_index=jax.process_index(), process_count=jax.process_count(), skip_batches=skip)


def to_global(batch: dict, sharding) -> dict:
    """The model's inputs of a host-local batch as global arrays (every process passes its own rows)."""
    return {k: jax.make_array_from_process_local_data(sharding, batch[k]) for k in MODEL_KEYS}


def on_device(local: Iterable[dict], sharding, ahead: int = 2) -> Iterator[dict]:
    """`to_global` of each host-local batch, with `ahead` placed at a time (the running step's and, for
    ahead=2, the next): the copies to the devices are asynchronous in JAX, so the next batch's copy and
    the host pipeline's work for the one after overlap the running step."""
    placed = (to_global(b, sharding) for b in local)
    queue = collections.deque(itertools.islice(placed, ahead))
    while queue:
        yield queue.popleft()
        queue.extend(itertools.islice(placed, 1))


def batch_spec(cfg: TrainConfig, sharding) -> dict:
    """Shapes, dtypes and sharding of a global batch of the model's inputs (what `to_global` makes), for
    compiling the step before the input pipeline starts."""
    h, w = cfg.model.image_size
    b, t, n = cfg.batch_size, cfg.model.num_frames, cfg.model.len_traj_pred
    shapes = {"obs": ((b, t, h, w, 3), np.uint8), "goal": ((b, h, w, 3), np.uint8),
              "normalized_deltas": ((b, n, 2), np.float32), "action_mask": ((b,), np.bool_),
              "distance": ((b,), np.int32), "goal_normalized_deltas": ((b, n, 2), np.float32),
              "goal_action_mask": ((b,), np.bool_)}
    return {k: jax.ShapeDtypeStruct(shape, dt, sharding=sharding) for k, (shape, dt) in shapes.items()}


def synthetic_batch(cfg: TrainConfig, batch_size: int, seed: int = 0) -> dict:
    """A fixed random batch of the model's inputs (benchmarks, the distributed check)."""
    h, w = cfg.model.image_size
    rng = np.random.default_rng(seed)
    deltas = rng.uniform(-1, 1, (batch_size, cfg.model.len_traj_pred, 2)).astype(np.float32)
    mask = rng.random(batch_size) < 0.8
    return {"obs": rng.integers(0, 255, (batch_size, cfg.model.num_frames, h, w, 3), np.uint8),
            "goal": rng.integers(0, 255, (batch_size, h, w, 3), np.uint8),
            "normalized_deltas": deltas, "action_mask": mask,
            "distance": rng.integers(1, 21, batch_size).astype(np.int32),
            "goal_normalized_deltas": deltas, "goal_action_mask": mask}


def with_dataset_action_stats(cfg: TrainConfig) -> TrainConfig:
    """`cfg` with the model's action statistics from `cfg.action_stats_from` (`data.stats`: computed by
    process 0 and cached beside the dataset, read back by the others); `cfg` itself without one."""
    if cfg.action_stats_from is None:
        return cfg
    from nomad_jax.data.stats import action_stats_of

    if jax.process_index() == 0:
        action_stats_of(cfg.action_stats_from, cfg.model, cfg.data)
    process_barrier("action_stats_ready")
    stats = action_stats_of(cfg.action_stats_from, cfg.model, cfg.data)
    return dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, action_stats=stats))
