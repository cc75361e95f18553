"""The training / evaluation input pipeline: RLDS episodes -> sampled, labelled, decoded batches.

Named stages, as in Octo's data layer:
  1. `trajectories`: this process's shard of a dataset's episodes (frames stay JPEG bytes);
  2. `samples`: for each episode the reference sampler's (current time, goal) pairs and labels
     (`label_episode` -> `LABEL_FIELDS`), shuffled while small and encoded, negatives (goal offset 0)
     paired with frames from a shuffled stream of the split's frames (any trajectory, as the reference's
     goals_index);
  3. `frame_transform`: the frames of a sample decoded, 4:3 centre cropped and resized (`crop_and_resize`,
     the same function the robot uses): with `decode="episode"` (the default) each episode's frames once
     per visit, in parallel, before the shuffle, so the ~5 samples that share a frame decode it once;
     with `decode="sample"` the 5 frames of each sample after the shuffle (JPEGs in the buffer);
  4. `make_dataset`: mix datasets, decode in parallel, batch; `iterate` reads `prefetch` batches ahead.
What the model sees (image size, context, horizon, action statistics) comes from its `ModelConfig`.

Determinism: for a given seed and process count every process sees the same batches on every run
(seeded shuffles, deterministic parallel maps, goals drawn from NumPy generators keyed by
(seed, dataset, episode visit)). Processes read disjoint episode shards (`tfds.even_splits`); a split
with fewer episodes than processes is read whole by each and its samples are dealt out instead.

Memory knobs (DataConfig): `shuffle_buffer` samples (with `decode="episode"` decoded, T + 1 frames of
H x W x 3 bytes each; with "sample" ~5 JPEGs each), `negative_buffer` frames (JPEGs), `prefetch` decoded
batches, `num_parallel_calls` decode threads, `ram_budget_gb` for tf.data autotuning.

Batch layout (B = host-local batch size, T = context_size + 1, (H, W) = image_size):
  obs uint8 (B, T, H, W, 3) oldest first; goal uint8 (B, H, W, 3)   -- `to_model_input` on device
  actions float32 (B, L, 2); normalized_deltas float32 (B, L, 2); distance int32 (B,);
  action_mask bool (B,); goal_pos float32 (B, 2); goal_is_negative bool (B,); dataset_index int32 (B,)
  goal_actions, goal_normalized_deltas (B, L, 2), goal_action_mask (B,): the labels with the goal shown
  provenance: episode_id int64, time int32, goal_episode_id int64, goal_time int32 (B,)
"""

from __future__ import annotations

import dataclasses
import gc
import queue
import threading
import time
import weakref
from typing import Any, NamedTuple

import numpy as np

from nomad_jax.config import ModelConfig
from nomad_jax.data.labels import (
    LabelSpec,
    compute_labels,
    context_times,
    min_frames,
    sample_goal_offsets,
    sample_times,
)
from nomad_jax.data.preprocess import crop_and_resize, decode_jpeg
from nomad_jax.data.registry import DatasetSpec, resolve
from nomad_jax.data.shards import check_shards
from nomad_jax.data.tf_setup import import_tf

DECODE_MODES = ("episode", "sample")


@dataclasses.dataclass(frozen=True)
class DataConfig:
    """How samples are drawn. What the model sees (frames, context, horizon, action normalisation) is
    the model's: every stage takes a `ModelConfig`."""

    datasets: tuple[str, ...] = ("minisim",)  # registry names or TFDS directories
    weights: tuple[float, ...] = ()  # sampling weights; empty: proportional to episode counts
    waypoint_spacing: int = 1
    max_goal_distance: int = 20
    action_distance_range: tuple[int, int] = (3, 20)
    shuffle_buffer: int = 5000
    negative_buffer: int = 1000
    # "episode": decode each frame once per episode visit, before the shuffle (fast; the buffer holds
    # decoded samples); "sample": each sample's frames after it (the buffer holds JPEGs, ~5x smaller).
    decode: str = "episode"
    num_parallel_calls: int = -1  # -1: tf.data.AUTOTUNE
    prefetch: int = 2
    ram_budget_gb: float = 4.0
    # A goal shown d < len_traj_pred steps ahead: its action label stops there instead of running on
    # (`labels.compute_labels`; docs/deviations.md, "stop-at-goal-labels"). False: the reference's labels.
    stop_at_goal_labels: bool = False

    def __post_init__(self):
        if self.decode not in DECODE_MODES:
            raise ValueError(f"data.decode={self.decode!r} (must be one of {', '.join(DECODE_MODES)})")


class Episodes(NamedTuple):
    """Stage 1: one process's episodes of one dataset's split (frames still JPEG bytes)."""

    dataset: Any  # tf.data.Dataset of {"images", "position", "yaw", "episode_id"}
    num_episodes: int
    split_by_sample: bool  # fewer episodes than processes: every process reads all, samples are dealt out


# Per-sample labels drawn from one episode, in the order `tf.numpy_function` returns them: (name, dtype,
# shape), where "T" stands for the context frames and "L" for the predicted waypoints.
LABEL_FIELDS = (("time", np.int32, ()), ("goal_time", np.int32, ()), ("goal_is_negative", np.bool_, ()),
                ("ctx", np.int32, ("T",)), ("actions", np.float32, ("L", 2)), ("normalized_deltas", np.float32, ("L", 2)),
                ("distance", np.int32, ()), ("action_mask", np.bool_, ()), ("goal_pos", np.float32, (2,)),
                ("goal_actions", np.float32, ("L", 2)), ("goal_normalized_deltas", np.float32, ("L", 2)),
                ("goal_action_mask", np.bool_, ()))


def _shape(template: tuple, model: ModelConfig) -> tuple[int, ...]:
    sizes = {"T": model.num_frames, "L": model.len_traj_pred}
    return tuple(sizes.get(d, d) for d in template)


def _get(tree, key: str):
    for k in key.split("/"):
        tree = tree[k]
    return tree


def _nested(key: str, leaf):
    out = leaf
    for k in reversed(key.split("/")):
        out = {k: out}
    return out


def _decoder(model: ModelConfig):
    """NumPy: JPEG bytes (N,) -> uint8 (N, H, W, 3) cropped and resized frames."""
    size = tuple(model.image_size)
    return lambda jpegs: np.stack([crop_and_resize(decode_jpeg(b), size) for b in jpegs]).reshape(
        (len(jpegs),) + size + (3,))


def label_episode(cfg: DataConfig, model: ModelConfig, spec: DatasetSpec, seed: int, dataset_index: int):
    """NumPy: one episode's (position, yaw, visit) -> the `LABEL_FIELDS` arrays of its samples."""
    labels = LabelSpec.of(cfg, model, spec)

    def fn(position, yaw, visit):
        n = len(position)
        times = sample_times(n, labels)
        rng = np.random.default_rng([seed, dataset_index, int(visit)])
        offsets = sample_goal_offsets(rng, n, times, labels)
        negative = offsets == 0
        goal_times = times + offsets * labels.waypoint_spacing  # = time for negatives (goal comes later)
        rows = [compute_labels(position, yaw, int(t), int(g), bool(neg), labels)
                for t, g, neg in zip(times, goal_times, negative)]
        for r, t, g, neg in zip(rows, times, goal_times, negative):
            r.update(time=t, goal_time=g, goal_is_negative=neg, ctx=context_times(int(t), labels))
        return tuple(np.array([r[k] for r in rows], dt).reshape((len(rows),) + _shape(shape, model))
                     for k, dt, shape in LABEL_FIELDS)

    return fn


def _split(spec: DatasetSpec, split: str):
    """(builder, split expression, episode count), refused with the splits the dataset has."""
    _, tfds = import_tf()
    builder = tfds.builder_from_directory(spec.path)
    check_shards(builder, spec.path)
    expr = spec.split(split)
    base = expr.split("[")[0]
    if base not in builder.info.splits:
        raise ValueError(f"dataset {spec.name!r} at {spec.path} has no split {base!r} "
                         f"(it has {', '.join(sorted(builder.info.splits))})")
    n_episodes = builder.info.splits[expr].num_examples
    if n_episodes == 0:
        raise ValueError(f"split {expr!r} of dataset {spec.name!r} at {spec.path} has no episodes")
    return builder, expr, n_episodes


def check_datasets(cfg: DataConfig, splits: tuple[str, ...], model: ModelConfig | None = None) -> None:
    """Refuses, before any work, a dataset that cannot be found, lacks one of `splits`, or (given the
    `model`) has no trajectory long enough for one sample of its context and horizon in one of them."""
    for d in cfg.datasets:
        spec = resolve(d)
        for split in splits:
            _split(spec, split)
            if model is not None:
                check_has_a_sample(cfg, model, spec, split)


def check_has_a_sample(cfg: DataConfig, model: ModelConfig, spec: DatasetSpec, split: str) -> None:
    """A stream with no sample would never yield a batch: refused with the frames a sample needs. Reads
    trajectory lengths only until the first long enough one (the first, in any usable dataset)."""
    w = cfg.waypoint_spacing
    need = min_frames(LabelSpec.of(cfg, model, spec))
    tf, _ = import_tf()
    lengths = trajectories(spec, split).dataset.map(lambda ep: tf.shape(ep["yaw"])[0])
    if not any(int(n) >= need for n in lengths.as_numpy_iterator()):
        raise ValueError(f"dataset {spec.name!r} at {spec.path} has 0 samples in split {split!r} for context "
                         f"{model.context_size} + horizon {model.len_traj_pred} (x waypoint_spacing {w}, end_slack "
                         f"{spec.end_slack}): every trajectory is shorter than {need} frames")


def trajectories(spec: DatasetSpec, split: str, process_index: int = 0, process_count: int = 1) -> Episodes:
    """Stage 1: this process's episodes. A split with fewer episodes than processes (a small test
    split) is read whole by every process, which then keep disjoint samples (`samples`)."""
    tf, tfds = import_tf()
    builder, expr, n_episodes = _split(spec, split)
    by_sample = n_episodes < process_count
    sub = expr if by_sample else tfds.even_splits(expr, n=process_count)[process_index]
    ds = builder.as_dataset(split=sub, shuffle_files=False,
                            decoders={"steps": _nested(spec.image_key, tfds.decode.SkipDecoding())},
                            # no tfds prefetch: the read-ahead is `Batches`' (see `make_dataset`)
                            read_config=tfds.ReadConfig(add_tfds_id=True, shuffle_seed=0, try_autocache=False,
                                                        skip_prefetch=True))
    has_id = "episode_metadata" in builder.info.features and \
        "episode_id" in builder.info.features["episode_metadata"]

    def to_traj(ep):
        steps = ep["steps"].batch(1 << 30).get_single_element()
        eid = ep["episode_metadata"]["episode_id"] if has_id else \
            tf.strings.to_hash_bucket_fast(ep["tfds_id"], 1 << 62)
        return {"images": _get(steps, spec.image_key),
                "position": tf.cast(_get(steps, spec.position_key), tf.float64)[:, :2],
                "yaw": tf.reshape(tf.cast(_get(steps, spec.yaw_key), tf.float64), [-1]),
                "episode_id": tf.cast(eid, tf.int64)}

    return Episodes(ds.map(to_traj), builder.info.splits[sub].num_examples, by_sample)


def samples(cfg: DataConfig, model: ModelConfig, spec: DatasetSpec, dataset_index: int, split: str, seed: int,
            train: bool, process_index: int = 0, process_count: int = 1):
    """Stage 2: one dataset's stream of encoded, labelled samples with negatives resolved, and its
    episode count."""
    tf, _ = import_tf()
    eps = trajectories(spec, split, process_index, process_count)
    # Split by sample, every process draws the same labelled stream and keeps every process_count-th.
    label_fn = label_episode(cfg, model, spec, seed * 1000 + (0 if eps.split_by_sample else process_index),
                             dataset_index)
    names = [name for name, _, _ in LABEL_FIELDS]
    out_types = [tf.as_dtype(dt) for _, dt, _ in LABEL_FIELDS]

    def expand(visit, tr):
        arrays = dict(zip(names, tf.numpy_function(_ACTIVITY.track(label_fn), [tr["position"], tr["yaw"], visit],
                                                   out_types)))
        s = tf.shape(arrays["time"])[0]
        frames, suffix = (tr["frames"], "") if "frames" in tr else (tr["images"], "_jpeg")
        return tf.data.Dataset.from_tensor_slices({
            **{k: v for k, v in arrays.items() if k != "ctx"},
            "obs" + suffix: tf.gather(frames, arrays["ctx"]), "goal" + suffix: tf.gather(frames, arrays["goal_time"]),
            "episode_id": tf.fill([s], tr["episode_id"]), "goal_episode_id": tf.fill([s], tr["episode_id"]),
            "dataset_index": tf.fill([s], dataset_index)})

    trajs = eps.dataset
    visits = (trajs.repeat() if train else trajs).enumerate()
    if cfg.decode == "episode":
        decode, shape = _ACTIVITY.track(_decoder(model)), (None,) + tuple(model.image_size) + (3,)
        visits = visits.map(lambda v, tr: (v, {**tr, "frames": tf.ensure_shape(
            tf.numpy_function(decode, [tr["images"]], tf.uint8), shape)}),
            num_parallel_calls=_parallel_calls(cfg), deterministic=True)
    out = visits.flat_map(expand)
    frames = trajs.repeat().flat_map(lambda tr: tf.data.Dataset.from_tensor_slices({
        "jpeg": tr["images"], "time": tf.range(tf.shape(tr["images"])[0], dtype=tf.int32),
        "episode_id": tf.fill(tf.shape(tr["images"]), tr["episode_id"])}))
    if train:
        out = out.shuffle(cfg.shuffle_buffer, seed=seed)
        frames = frames.shuffle(cfg.negative_buffer, seed=seed + 1)

    def resolve_negative(s, f):
        neg = s["goal_is_negative"]
        # A decoded sample keeps the negative's JPEG aside; frame_transform decodes it for negatives only.
        goal = {"goal_jpeg": tf.where(neg, f["jpeg"], s["goal_jpeg"])} if "goal_jpeg" in s else \
            {"negative_goal_jpeg": f["jpeg"]}
        return {**s, **goal, "goal_time": tf.where(neg, f["time"], s["goal_time"]),
                "goal_episode_id": tf.where(neg, f["episode_id"], s["goal_episode_id"])}

    out = tf.data.Dataset.zip(out, frames).map(resolve_negative)
    return (out.shard(process_count, process_index) if eps.split_by_sample else out), eps.num_episodes


def frame_transform(model: ModelConfig):
    """Stage 3: a sample -> its decoded, cropped and resized frames (the robot's `crop_and_resize`): the
    5 JPEGs of a `decode="sample"` sample, or only a negative's goal of a `decode="episode"` one."""
    tf, _ = import_tf()
    size, T = tuple(model.image_size), model.num_frames
    decode = _decoder(model)

    def decode_sample(obs_jpegs, goal_jpeg):
        return decode(obs_jpegs), decode([goal_jpeg])[0]

    def fn(s):
        if "obs_jpeg" in s:
            obs, goal = tf.numpy_function(_ACTIVITY.track(decode_sample), [s["obs_jpeg"], s["goal_jpeg"]],
                                          (tf.uint8, tf.uint8))
        else:
            obs, goal = s["obs"], tf.cond(s["goal_is_negative"], lambda: tf.ensure_shape(tf.numpy_function(
                _ACTIVITY.track(decode), [s["negative_goal_jpeg"][None]], tf.uint8)[0], size + (3,)),
                lambda: s["goal"])
        out = {k: v for k, v in s.items() if not k.endswith("_jpeg")}
        out["obs"] = tf.ensure_shape(obs, (T,) + size + (3,))
        out["goal"] = tf.ensure_shape(goal, size + (3,))
        for k, _, shape in LABEL_FIELDS:
            if k in out:
                out[k] = tf.ensure_shape(out[k], _shape(shape, model))
        return out

    return fn


def _parallel_calls(cfg: DataConfig) -> int:
    tf, _ = import_tf()
    return tf.data.AUTOTUNE if cfg.num_parallel_calls < 0 else cfg.num_parallel_calls


def make_dataset(cfg: DataConfig, model: ModelConfig, split: str, batch_size: int, *, seed: int = 0,
                 train: bool = True, process_index: int = 0, process_count: int = 1, drop_remainder: bool = True,
                 skip_batches: int = 0):
    """Stage 4: a tf.data.Dataset of host-local batches (layout in the module docstring).

    train=True: infinite, shuffled, fresh goals on every pass. train=False: one deterministic pass.
    skip_batches: resume point, so the stream continues exactly where a run with the same seed stopped, at
    the cost of reading the skipped samples (and, with `decode="episode"`, decoding their episodes).
    """
    tf, _ = import_tf()
    if batch_size < 1:
        raise ValueError(f"batch size must be >= 1, got {batch_size}")
    specs = [resolve(d) for d in cfg.datasets]
    streams, sizes = zip(*[samples(cfg, model, s, i, split, seed, train, process_index, process_count)
                           for i, s in enumerate(specs)])
    if len(streams) == 1:
        ds = streams[0]
    else:
        weights = list(cfg.weights) or [float(n) for n in sizes]
        if len(weights) != len(streams):
            raise ValueError(f"{len(weights)} weights for {len(streams)} datasets")
        ds = tf.data.Dataset.sample_from_datasets(list(streams), weights=weights, seed=seed,
                                                  stop_on_empty_dataset=not train)
    if skip_batches:
        ds = ds.skip(skip_batches * batch_size)
    ds = ds.map(frame_transform(model), num_parallel_calls=_parallel_calls(cfg), deterministic=True)
    ds = ds.batch(batch_size, drop_remainder=drop_remainder)
    opts = tf.data.Options()
    opts.deterministic = True
    # The read-ahead is `Batches`' (host side): a batch that waits in a tf.data prefetch buffer for over
    # 10 s (a compile, an evaluation) makes TF log "SEVERE STARVATION" although nothing is wrong.
    opts.experimental_optimization.inject_prefetch = False
    opts.autotune.ram_budget = int(cfg.ram_budget_gb * 2**30)
    return ds.with_options(opts)


class _Activity:
    """In-flight NumPy calls of every pipeline (labels, decoding) and when the last one started."""

    def __init__(self):
        self.lock, self.inflight, self.last = threading.Lock(), 0, 0.0

    def track(self, fn):
        def wrapped(*args):
            with self.lock:
                self.inflight += 1
                self.last = time.monotonic()
            try:
                return fn(*args)
            finally:
                with self.lock:
                    self.inflight -= 1

        return wrapped

    def quiet_for(self, seconds: float) -> bool:
        with self.lock:
            return self.inflight == 0 and time.monotonic() - self.last >= seconds


_ACTIVITY = _Activity()


class Batches:
    """NumPy batches (dicts of np.ndarray) of a pipeline, `ahead` of them read ahead by a thread (the
    pipeline's prefetch, kept on the host side: see `make_dataset`), closable on any exit path.

    Destroying a tf.data iterator waits for its in-flight map calls while holding the GIL, and those
    calls (`tf.numpy_function`) need the GIL to finish: dropping an iterator mid-stream (an error, an
    early stop) can hang the process forever. So the iterator is dropped only after `_wait_quiet`: no
    pipeline's NumPy work is running (its buffers are full).
    A `Batches` dropped without `close()` stops its reader the same way."""

    def __init__(self, dataset, ahead: int = 0):
        self._open, self._it, self._queue, self._reader = True, dataset.as_numpy_iterator(), None, None
        if ahead > 0:  # the reader thread holds the only reference to the iterator
            it, self._it = self._it, None
            self._queue, self._stop = queue.Queue(ahead), threading.Event()
            self._reader = threading.Thread(target=_read_ahead, args=(it, self._queue, self._stop), daemon=True,
                                            name="nomad-batches")
            self._reader.start()
            weakref.finalize(self, self._stop.set).atexit = False  # at exit the daemon reader just halts

    def __iter__(self):
        return self

    def __next__(self) -> dict:
        if not self._open:
            raise StopIteration
        if self._queue is None:
            return next(self._it)
        batch, error = self._queue.get()
        if error is not None:
            self._open = False
            raise error
        return batch

    def close(self, timeout_s: float = 30.0) -> None:
        self._open = False
        if self._reader is not None:
            self._stop.set()
            self._reader.join(timeout_s + 5.0)
            self._reader = None
        elif self._it is not None:
            _wait_quiet(timeout_s)
            self._it = None
            gc.collect()

    def __enter__(self) -> "Batches":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _read_ahead(it, out: queue.Queue, stop: threading.Event) -> None:
    """The reader thread of a `Batches`: batches (then StopIteration, or the pipeline's error) into `out`
    until `stop`; then the iterator is released (see `Batches`)."""
    try:
        for batch in it:
            if not _put(out, (batch, None), stop):
                break
        else:
            _put(out, (None, StopIteration()), stop)
    except BaseException as e:  # handed to the consumer, which raises it
        _put(out, (None, e), stop)
    finally:
        _wait_quiet()
        del it
        gc.collect()


def _put(out: queue.Queue, item, stop: threading.Event) -> bool:
    while not stop.is_set():
        try:
            out.put(item, timeout=0.1)
            return True
        except queue.Full:
            continue
    return False


def _wait_quiet(timeout_s: float = 30.0) -> None:
    """Waits, with the GIL released, until no pipeline's NumPy work is running (or `timeout_s`)."""
    deadline = time.monotonic() + timeout_s
    while not _ACTIVITY.quiet_for(0.2) and time.monotonic() < deadline:
        time.sleep(0.02)


def iterate(cfg: DataConfig, model: ModelConfig, split: str, batch_size: int, **kw) -> Batches:
    """NumPy batches (dicts of np.ndarray); close them (or use `with`) when done before the end."""
    return Batches(make_dataset(cfg, model, split, batch_size, **kw), ahead=cfg.prefetch)
