"""GNM -> RLDS conversion and the tf.data pipeline on the reference's gnm_tiny."""

import json
import pickle
import shutil

import numpy as np
import pytest

from nomad_jax.config import get_model_config
from nomad_jax.data.convert import convert_gnm
from nomad_jax.data.labels import LabelSpec, compute_labels, context_times
from nomad_jax.data.pipeline import DataConfig, iterate
from nomad_jax.data.preprocess import crop_and_resize, decode_jpeg
from nomad_jax.data.registry import resolve

SMALL = dict(shuffle_buffer=64, negative_buffer=32)
MODEL = get_model_config("nomad")  # 96 px, 4 frames, 8 waypoints, the reference action statistics


def _pickle(reference_dir, name):
    with open(reference_dir / "gnm_tiny" / "data" / name / "traj_data.pkl", "rb") as f:
        return pickle.load(f)


def _names(rlds_dir):
    meta = json.loads((rlds_dir / "nomad_conversion.json").read_text())
    return sorted(meta["splits"]["train"] + meta["splits"]["test"]), meta


def test_conversion_roundtrip(gnm_tiny_rlds, reference_dir):
    import tensorflow_datasets as tfds

    names, meta = _names(gnm_tiny_rlds)
    assert names == sorted((reference_dir / "gnm_tiny" / "split" / "traj_names.txt").read_text().split())
    assert meta["split_seed"] == 0 and meta["metric_waypoint_spacing"] == 0.25 and not meta["skipped"]
    builder = tfds.builder_from_directory(str(gnm_tiny_rlds))
    seen = {}
    for split in ("train", "test"):
        for ep in tfds.as_numpy(builder.as_dataset(split=split)):
            name = ep["episode_metadata"]["trajectory"].decode()
            steps = list(ep["steps"])
            ref = _pickle(reference_dir, name)
            pos = np.stack([s["observation"]["position"] for s in steps])
            yaw = np.stack([s["observation"]["yaw"][0] for s in steps])
            np.testing.assert_array_equal(pos, ref["position"])
            np.testing.assert_array_equal(yaw, ref["yaw"])
            frame0 = decode_jpeg((reference_dir / "gnm_tiny" / "data" / name / "0.jpg").read_bytes())
            assert steps[0]["observation"]["image"].shape == frame0.shape  # original size kept
            assert steps[0]["is_first"] and steps[-1]["is_last"]
            seen[name] = split
    assert sorted(seen) == names and sorted(k for k, v in seen.items() if v == "train") == meta["splits"]["train"]


def test_split_is_reproducible(gnm_tiny_rlds, reference_dir, tmp_path):
    a = convert_gnm(reference_dir / "gnm_tiny" / "data", tmp_path / "a", dataset_name="recon", split_seed=0,
                    progress=False)
    assert a["splits"] == _names(gnm_tiny_rlds)[1]["splits"]


def test_batch_layout_labels_and_provenance(gnm_tiny_rlds, reference_dir):
    cfg = DataConfig(datasets=(str(gnm_tiny_rlds),), **SMALL)
    names, _ = _names(gnm_tiny_rlds)
    it = iterate(cfg, MODEL, "train", 8, seed=3)
    batches = [next(it) for _ in range(12)]
    labels = LabelSpec.of(cfg, MODEL, resolve(str(gnm_tiny_rlds)))
    assert labels.metric_waypoint_spacing == 0.25  # the GNM dataset's, as its registry records it
    b = batches[0]
    want = {"obs": (np.uint8, (8, 4, 96, 96, 3)), "goal": (np.uint8, (8, 96, 96, 3)),
            "actions": (np.float32, (8, 8, 2)), "normalized_deltas": (np.float32, (8, 8, 2)),
            "distance": (np.int32, (8,)), "action_mask": (np.bool_, (8,)), "goal_pos": (np.float32, (8, 2)),
            "goal_is_negative": (np.bool_, (8,)), "dataset_index": (np.int32, (8,)),
            "episode_id": (np.int64, (8,)), "time": (np.int32, (8,)), "goal_episode_id": (np.int64, (8,)),
            "goal_time": (np.int32, (8,)), "goal_actions": (np.float32, (8, 8, 2)),
            "goal_normalized_deltas": (np.float32, (8, 8, 2)), "goal_action_mask": (np.bool_, (8,))}
    assert set(b) == set(want)
    for k, (dt, shape) in want.items():
        assert b[k].dtype == dt and b[k].shape == shape, k
    frames = {}
    def frame(ep, t):
        key = (int(ep), int(t))
        if key not in frames:
            frames[key] = crop_and_resize(decode_jpeg(
                (reference_dir / "gnm_tiny" / "data" / names[key[0]] / f"{key[1]}.jpg").read_bytes()))
        return frames[key]
    n_neg = 0
    for b in batches:
        for i in range(8):
            traj = _pickle(reference_dir, names[b["episode_id"][i]])
            lab = compute_labels(traj["position"], traj["yaw"], int(b["time"][i]),
                                 int(b["goal_time"][i]) if not b["goal_is_negative"][i] else int(b["time"][i]),
                                 bool(b["goal_is_negative"][i]), labels)
            np.testing.assert_allclose(b["actions"][i], lab["actions"], atol=1e-6)
            np.testing.assert_allclose(b["normalized_deltas"][i], lab["normalized_deltas"], atol=1e-6)
            assert b["distance"][i] == lab["distance"] and b["action_mask"][i] == lab["action_mask"]
            # the reference's labels: a goal-shown sample learns the same as a goal-hidden one
            np.testing.assert_array_equal(b["goal_normalized_deltas"][i], b["normalized_deltas"][i])
            assert b["goal_action_mask"][i] == b["action_mask"][i]
            for j, t in enumerate(context_times(int(b["time"][i]), labels)):
                np.testing.assert_array_equal(b["obs"][i, j], frame(b["episode_id"][i], t))
            np.testing.assert_array_equal(b["goal"][i], frame(b["goal_episode_id"][i], b["goal_time"][i]))
            if b["goal_is_negative"][i]:
                n_neg += 1
                assert b["distance"][i] == 20 and not b["action_mask"][i]
            else:
                assert b["goal_episode_id"][i] == b["episode_id"][i]
                assert 1 <= b["goal_time"][i] - b["time"][i] <= 20
    assert 0 < n_neg < 40  # ~5% negatives over 96 samples


def test_same_seed_same_batches_other_seed_differs(gnm_tiny_rlds):
    cfg = DataConfig(datasets=(str(gnm_tiny_rlds),), **SMALL)
    take = lambda seed: [next(it) for it in [iterate(cfg, MODEL, "train", 4, seed=seed)] for _ in range(6)]  # noqa: E731
    a, b, c = take(0), take(0), take(1)
    for x, y in zip(a, b):
        for k in x:
            np.testing.assert_array_equal(x[k], y[k])
    assert any(not np.array_equal(x["time"], y["time"]) for x, y in zip(a, c))


def test_decoding_each_episode_once_gives_the_same_batches_with_fewer_decodes(gnm_tiny_rlds, monkeypatch):
    """decode="episode" (each frame once per episode visit, before the shuffle) against "sample" (each
    sample's 5 frames after it): the same batches, negatives' goals included, train and eval; a pass
    over the test split costs about one JPEG decode per sample instead of five."""
    import nomad_jax.data.pipeline as pipeline

    calls = []
    monkeypatch.setattr(pipeline, "decode_jpeg", lambda b: calls.append(1) or decode_jpeg(b))
    got, decodes = {}, {}
    for mode in ("episode", "sample"):
        cfg = DataConfig(datasets=(str(gnm_tiny_rlds),), decode=mode, **SMALL)
        with iterate(cfg, MODEL, "train", 8, seed=0) as it:
            train = [next(it) for _ in range(6)]
        calls.clear()
        test = list(iterate(cfg, MODEL, "test", 8, train=False, drop_remainder=False))
        got[mode], decodes[mode] = train + test, len(calls)
    n = sum(len(b["time"]) for b in test)
    assert len(got["episode"]) == len(got["sample"]) and sum(b["goal_is_negative"].sum() for b in got["sample"]) > 0
    for a, b in zip(got["episode"], got["sample"]):
        assert a.keys() == b.keys()
        for k in a:
            np.testing.assert_array_equal(a[k], b[k], err_msg=k)
    assert decodes["sample"] >= 5 * n and decodes["episode"] < 2 * n, (decodes, n)
    with pytest.raises(ValueError, match="data.decode='frame'"):
        DataConfig(decode="frame")


def _readers() -> set:
    import threading

    return {t for t in threading.enumerate() if t.name == "nomad-batches"}


def _wait_for(cond, seconds: float = 40.0) -> bool:
    import time

    deadline = time.monotonic() + seconds
    while not cond() and time.monotonic() < deadline:
        time.sleep(0.05)
    return cond()


def test_batches_are_read_ahead_on_the_host_not_in_tf_data_buffers(gnm_tiny_rlds):
    """The read-ahead is a thread's, so a consumer that stops for a compile or an evaluation leaves no
    element in a tf.data prefetch buffer (which logs "SEVERE STARVATION" after 10 s): the graph, tfds'
    reading included, has no prefetch and none is injected. The batches are the ones read without
    read-ahead; a reader stops when its `Batches` closes, or is dropped unclosed."""
    import tensorflow as tf

    from nomad_jax.data.pipeline import make_dataset

    cfg = DataConfig(datasets=(str(gnm_tiny_rlds),), **SMALL)
    ds = make_dataset(cfg, MODEL, "train", 4)
    graph = tf.compat.v1.GraphDef.FromString(tf.raw_ops.DatasetToGraphV2(
        input_dataset=tf.data.experimental.to_variant(ds)).numpy())
    ops = [n.op for n in graph.node] + [n.op for f in graph.library.function for n in f.node_def]
    assert "BatchDatasetV2" in ops and not [op for op in ops if "Prefetch" in op]
    assert ds.options().experimental_optimization.inject_prefetch is False

    before = _readers()
    with iterate(cfg, MODEL, "train", 4, seed=0) as ahead:
        (reader,) = _readers() - before
        got = [next(ahead) for _ in range(4)]
    assert not reader.is_alive()  # joined by close()
    before = _readers()
    plain = iterate(DataConfig(datasets=(str(gnm_tiny_rlds),), prefetch=0, **SMALL), MODEL, "train", 4, seed=0)
    assert not _readers() - before  # prefetch=0: read in the caller's thread
    for a, b in zip(got, [next(plain) for _ in range(4)]):
        for k in a:
            np.testing.assert_array_equal(a[k], b[k], err_msg=k)
    plain.close()

    before = _readers()
    dropped = iterate(cfg, MODEL, "train", 4, seed=0)
    next(dropped)
    (reader,) = _readers() - before
    del dropped
    assert _wait_for(lambda: not reader.is_alive())
    test = iterate(cfg, MODEL, "test", 5, train=False, drop_remainder=False)
    assert sum(len(b["time"]) for b in test) == 34 and next(test, None) is None  # the end, then stays ended
    test.close()


def test_an_error_in_the_pipeline_reaches_the_consumer():
    import tensorflow as tf

    from nomad_jax.data.pipeline import Batches

    def boom(x):
        if x == 3:
            raise ValueError("frame 3 is damaged")
        return x

    ds = tf.data.Dataset.range(10).map(lambda x: tf.numpy_function(boom, [x], tf.int64))
    batches = Batches(ds, ahead=2)
    assert [int(next(batches)) for _ in range(3)] == [0, 1, 2]
    with pytest.raises(Exception, match="frame 3 is damaged"):
        next(batches)
    assert next(batches, None) is None
    batches.close()


def test_processes_get_disjoint_shards(gnm_tiny_rlds):
    cfg = DataConfig(datasets=(str(gnm_tiny_rlds),), **SMALL)
    seen = []
    for p in range(2):
        it = iterate(cfg, MODEL, "train", 4, seed=0, process_index=p, process_count=2)
        seen.append({int(e) for _ in range(5) for e in next(it)["episode_id"]})
    assert seen[0] and seen[1] and not seen[0] & seen[1]


def test_eval_pass_covers_the_split_once(gnm_tiny_rlds):
    cfg = DataConfig(datasets=(str(gnm_tiny_rlds),), **SMALL)
    got = [(int(e), int(t)) for b in iterate(cfg, MODEL, "test", 5, train=False, drop_remainder=False)
           for e, t in zip(b["episode_id"], b["time"])]
    spec = resolve(str(gnm_tiny_rlds))
    assert spec.end_slack == 3 and len(got) == len(set(got)) == 48 - 3 - 8 - 3  # the 48-frame test trajectory


def test_split_with_fewer_episodes_than_processes_is_dealt_out_by_sample(gnm_tiny_rlds):
    """The one-episode test split over two processes: each gets samples (no empty shard), none twice,
    and together they are the one-process pass."""
    cfg = DataConfig(datasets=(str(gnm_tiny_rlds),), **SMALL)
    take = lambda p, n: [(int(e), int(t), int(g)) for b in iterate(  # noqa: E731
        cfg, MODEL, "test", 5, train=False, drop_remainder=False, process_index=p, process_count=n)
        for e, t, g in zip(b["episode_id"], b["time"], b["goal_time"])]
    a, b, whole = take(0, 2), take(1, 2), take(0, 1)
    assert a and b and not set(a) & set(b)
    assert sorted(a + b) == sorted(whole)


def test_mixture_weights(gnm_tiny_rlds, tmp_path):
    other = tmp_path / "copy"
    shutil.copytree(gnm_tiny_rlds, other)
    cfg = DataConfig(datasets=(str(gnm_tiny_rlds), str(other)), weights=(0.8, 0.2), **SMALL)
    it = iterate(cfg, MODEL, "train", 50, seed=0)
    idx = np.concatenate([next(it)["dataset_index"] for _ in range(8)])
    assert 0.7 < (idx == 0).mean() < 0.9


def _broken_copy(reference_dir, tmp_path):
    src = reference_dir / "gnm_tiny" / "data"
    dst = tmp_path / "gnm"
    shutil.copytree(src, dst)
    return dst


def _pose(traj, position):
    with open(traj / "traj_data.pkl", "wb") as f:
        pickle.dump({"position": position, "yaw": [0.0] * len(position)}, f)


@pytest.mark.parametrize("damage,reason", [
    (lambda d: (d / "traj_0_1" / "5.jpg").write_bytes(b"\xff\xd8\xff\xe0 corrupt"), "frame 5.jpg"),
    (lambda d: (d / "traj_0_1" / "7.jpg").unlink(), "missing [7]"),
    (lambda d: _nan_pose(d / "traj_0_1"), "NaN"),
    (lambda d: _pose(d / "traj_0_1", [[0.0, 0.0], [1.0]] * 15), "not numeric arrays"),  # ragged rows
    (lambda d: _pose(d / "traj_0_1", [["a", "b"]] * 30), "not numeric arrays"),
])
def test_bad_trajectory_is_skipped_and_named(reference_dir, tmp_path, damage, reason):
    d = _broken_copy(reference_dir, tmp_path)
    damage(d)
    rep = convert_gnm(d, tmp_path / "out", dataset_name="recon", progress=False)
    assert list(rep["skipped"]) == ["traj_0_1"] and reason in rep["skipped"]["traj_0_1"]
    kept = rep["splits"]["train"] + rep["splits"]["test"]
    assert sorted(kept) == ["traj_0_0", "traj_0_2"]
    assert json.loads((tmp_path / "out" / "nomad_conversion.json").read_text())["skipped"] == rep["skipped"]


class _Exploit:
    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        import os

        return os.system, (f"touch {self.marker}",)


def test_a_pickle_that_runs_code_is_refused_not_run(reference_dir, tmp_path):
    d = _broken_copy(reference_dir, tmp_path)
    marker = tmp_path / "pwned"
    with open(d / "traj_0_1" / "traj_data.pkl", "wb") as f:
        pickle.dump({"position": np.zeros((30, 2)), "yaw": np.zeros(30), "x": _Exploit(marker)}, f)
    rep = convert_gnm(d, tmp_path / "out", dataset_name="recon", progress=False)
    assert not marker.exists()
    assert "refused pickle" in rep["skipped"]["traj_0_1"] and "system" in rep["skipped"]["traj_0_1"]


def test_output_inside_its_input_is_refused_and_the_input_kept(reference_dir, tmp_path):
    """--overwrite with OUT equal to, inside or around IN used to delete the source trajectories."""
    d = _broken_copy(reference_dir, tmp_path)
    before = sorted(p.relative_to(d) for p in d.rglob("*"))
    for out in (d, d / "rlds", tmp_path):
        with pytest.raises(ValueError, match="overlaps the input"):
            convert_gnm(d, out, dataset_name="recon", overwrite=True, progress=False)
    assert sorted(p.relative_to(d) for p in d.rglob("*")) == before


def _nan_pose(traj_dir):
    with open(traj_dir / "traj_data.pkl", "rb") as f:
        d = pickle.load(f)
    d["position"] = d["position"].copy()
    d["position"][3, 0] = np.nan
    with open(traj_dir / "traj_data.pkl", "wb") as f:
        pickle.dump(d, f)


def test_short_trajectory_is_kept_as_goals_only(reference_dir, tmp_path):
    d = _broken_copy(reference_dir, tmp_path)
    t = d / "traj_0_2"
    with open(t / "traj_data.pkl", "rb") as f:
        data = pickle.load(f)
    with open(t / "traj_data.pkl", "wb") as f:
        pickle.dump({"position": data["position"][:3], "yaw": data["yaw"][:3]}, f)
    for p in t.glob("*.jpg"):
        if int(p.stem) >= 3:
            p.unlink()
    rep = convert_gnm(d, tmp_path / "out", dataset_name="recon", split_seed=1, progress=False)
    assert "too short" in rep["warnings"]["traj_0_2"]
    split = next(s for s, names in rep["splits"].items() if "traj_0_2" in names)
    cfg = DataConfig(datasets=(str(tmp_path / "out"),), **SMALL)
    eps = {int(e) for b in iterate(cfg, MODEL, split, 2, train=False, drop_remainder=False) for e in b["episode_id"]}
    assert 2 not in eps  # yields no samples, breaks nothing


def test_existing_output_is_not_overwritten(gnm_tiny_rlds, reference_dir):
    with pytest.raises(FileExistsError, match="not empty"):
        convert_gnm(reference_dir / "gnm_tiny" / "data", gnm_tiny_rlds, dataset_name="recon", progress=False)
    assert (gnm_tiny_rlds / "dataset_info.json").is_file()


def test_unknown_dataset_name():
    with pytest.raises(ValueError, match="unknown dataset 'no_such_set'.*recon"):
        resolve("no_such_set")
    with pytest.raises(ValueError, match="not in the registry"):
        convert_gnm("/nonexistent", "/tmp/x", dataset_name="no_such_set", progress=False)


def test_registry_lists_reference_and_oxe_datasets():
    from nomad_jax.data.registry import load_registry

    reg = load_registry()
    for name in ("recon", "go_stanford", "cory_hall", "tartan_drive", "sacson", "scand", "seattle",
                 "berkeley_gnm_recon", "berkeley_gnm_cory_hall", "berkeley_gnm_sac_son"):
        assert reg[name]["metric_waypoint_spacing"] > 0
    assert reg["berkeley_gnm_recon"]["path"].startswith("gs://")


def test_topomap_from_a_recorded_episode(gnm_tiny_rlds, tmp_path):
    """RLDS episode -> 0.png ... N-1.png -> the runtime's map loader: every 2nd frame, the goal frame kept."""
    from nomad_jax.data.topomap import episode_frames, write_map
    from nomad_jax.runtime.topomap import TopoNavigator, load_map

    frames = episode_frames(str(gnm_tiny_rlds), "train", 0)
    nodes = load_map(write_map(frames, tmp_path / "map", every=2))
    want = frames[::2] + ([] if (len(frames) - 1) % 2 == 0 else [frames[-1]])
    assert len(nodes) == len(want) and TopoNavigator(len(nodes)).goal == len(nodes) - 1
    for a, b in zip(nodes, want):
        np.testing.assert_array_equal(a, b)  # PNG is lossless
    np.testing.assert_array_equal(nodes[-1], frames[-1])
    (tmp_path / "map" / "0.png").rename(tmp_path / "map" / "99.png")
    with pytest.raises(ValueError, match="without gaps"):
        load_map(tmp_path / "map")
    with pytest.raises(ValueError, match="episodes"):
        episode_frames(str(gnm_tiny_rlds), "train", 10_000)


def test_stop_at_goal_labels_reach_the_batches(gnm_tiny_rlds, reference_dir):
    """With `stop_at_goal_labels` a goal-shown sample's label stops at a goal within the horizon; its
    goal-hidden label stays the trajectory's own future."""
    cfg = DataConfig(datasets=(str(gnm_tiny_rlds),), **SMALL, stop_at_goal_labels=True)
    names, _ = _names(gnm_tiny_rlds)
    it = iterate(cfg, MODEL, "train", 8, seed=3)
    labels = LabelSpec.of(cfg, MODEL, resolve(str(gnm_tiny_rlds)))
    assert labels.stop_at_goal and labels.metric_waypoint_spacing == 0.25
    near = 0
    for b in (next(it) for _ in range(6)):
        for i in np.flatnonzero(~b["goal_is_negative"]):
            traj = _pickle(reference_dir, names[b["episode_id"][i]])
            lab = compute_labels(traj["position"], traj["yaw"], int(b["time"][i]), int(b["goal_time"][i]), False,
                                 labels)
            np.testing.assert_allclose(b["goal_actions"][i], lab["goal_actions"], atol=1e-6)
            np.testing.assert_allclose(b["goal_normalized_deltas"][i], lab["goal_normalized_deltas"], atol=1e-6)
            np.testing.assert_allclose(b["actions"][i], lab["actions"], atol=1e-6)
            assert b["goal_action_mask"][i] == lab["goal_action_mask"]
            d = int(b["distance"][i])
            if d < 8:
                near += 1
                np.testing.assert_allclose(b["goal_actions"][i, d - 1:], np.repeat(b["goal_pos"][i][None], 9 - d, 0),
                                           atol=1e-5)
    assert near > 0
