"""Labels and preprocessing against the reference sampler's golden outputs (gnm_tiny)."""

import json
import pickle
import subprocess
import sys

import numpy as np
import pytest
from conftest import label_spec

from nomad_jax.config import ActionStats
from nomad_jax.data.labels import LabelSpec, compute_labels, context_times, sample_times
from nomad_jax.data.preprocess import crop_and_resize, decode_jpeg, preprocess_image


@pytest.fixture(scope="module")
def cases(reference_dir):
    meta = json.loads((reference_dir / "data_cases.json").read_text())
    return meta, dict(np.load(reference_dir / "data_cases.npz"))


def _reference_labels(meta) -> LabelSpec:
    """The reference sampler's settings, as data_cases.json records them."""
    stats = ActionStats(min=tuple(meta["action_stats"]["min"]), max=tuple(meta["action_stats"]["max"]))
    return LabelSpec(metric_waypoint_spacing=meta["metric_waypoint_spacing"], end_slack=meta["end_slack"],
                     context_size=meta["context_size"], len_traj_pred=meta["len_traj_pred"], action_stats=stats,
                     waypoint_spacing=meta["waypoint_spacing"], max_goal_distance=meta["distance_range"][1],
                     action_distance_range=tuple(meta["action_distance_range"]), stop_at_goal=False)


def test_the_default_configs_label_as_the_reference(cases):
    """The presets' defaults (`DataConfig`, the `nomad` model) are the reference sampler's settings."""
    meta, _ = cases
    assert label_spec(meta["metric_waypoint_spacing"]) == _reference_labels({**meta, "end_slack": 0})  # slack: the dataset's


def _traj(reference_dir, name):
    with open(reference_dir / "gnm_tiny" / "data" / name / "traj_data.pkl", "rb") as f:
        return pickle.load(f)


def test_labels_match_reference(cases, reference_dir):
    meta, ref = cases
    labels = _reference_labels(meta)
    for i, q in enumerate(meta["queries"]):
        traj = _traj(reference_dir, q["trajectory"])
        out = compute_labels(traj["position"], traj["yaw"], q["time"], q["goal_time"], q["goal_is_negative"], labels)
        np.testing.assert_allclose(out["actions"], ref["actions"][i], atol=1e-5)
        np.testing.assert_allclose(out["normalized_deltas"], ref["normalized_deltas"][i], atol=1e-5)
        np.testing.assert_allclose(out["goal_pos"], ref["goal_pos"][i], atol=1e-5)
        assert out["distance"] == ref["distance"][i]
        assert out["action_mask"] == bool(ref["action_mask"][i])


def test_sample_index_size_matches_reference(cases, reference_dir):
    meta, _ = cases
    names = (reference_dir / "gnm_tiny" / "split" / "traj_names.txt").read_text().split()
    labels = _reference_labels(meta)
    total = sum(len(sample_times(len(_traj(reference_dir, n)["position"]), labels)) for n in names)
    assert total == meta["samples_index_size"]
    assert context_times(10, labels).tolist() == [7, 8, 9, 10]


def test_labels_invariant_to_world_rotation():
    rng = np.random.default_rng(0)
    pos = np.cumsum(rng.normal(size=(30, 2)), axis=0)
    yaw = rng.uniform(-np.pi, np.pi, 30)
    a = compute_labels(pos, yaw, 5, 12, False, label_spec(0.3))
    r = np.array([[0, -1], [1, 0]])  # rotate the world by +90 degrees
    b = compute_labels(pos @ r.T + 7.0, yaw + np.pi / 2, 5, 12, False, label_spec(0.3))
    np.testing.assert_allclose(a["actions"], b["actions"], atol=1e-5)


def test_images_match_reference(cases, reference_dir):
    meta, ref = cases
    frames = lambda traj, t: decode_jpeg((reference_dir / "gnm_tiny" / "data" / traj / f"{t}.jpg").read_bytes())  # noqa: E731
    for i, q in enumerate(meta["queries"]):
        for j, t in enumerate(context_times(q["time"], _reference_labels(meta))):
            got = preprocess_image(frames(q["trajectory"], t))
            want = ref["obs_image"][i, 3 * j: 3 * j + 3].transpose(1, 2, 0)
            assert np.abs(got - want).mean() < 0.01
        goal = preprocess_image(frames(q["goal_trajectory"], q["goal_time"]))
        assert np.abs(goal - ref["goal_image"][i].transpose(1, 2, 0)).mean() < 0.01


@pytest.mark.parametrize("h,w,keep", [
    (120, 160, (0, 0, 120, 160)),   # 4:3: untouched
    (100, 200, (0, 34, 100, 167)),  # wider than 4:3: 133 centre columns, offset round(33.5) = 34
    (200, 100, (62, 0, 137, 100)),  # portrait: centre rows (w * 3/4 = 75 high)
])
def test_crop_geometry(h, w, keep):
    """A frame that is white exactly inside the expected crop window resizes to all white."""
    frame = np.zeros((h, w, 3), np.uint8)
    t, l, b, r = keep
    frame[t:b, l:r] = 255
    out = crop_and_resize(frame, (32, 32))
    assert out.shape == (32, 32, 3) and out.min() >= 250


def test_crop_between_1_and_4_3_zero_pads():
    """torchvision centre_crop pads with zeros when the crop is larger than the frame (1 < w/h < 4/3)."""
    frame = np.full((120, 130, 3), 255, np.uint8)  # h * 4/3 = 160 > 130: pads 15 px each side
    out = crop_and_resize(frame, (120, 160))
    assert out[:, :10].max() < 5 and out[:, -10:].max() < 5 and out[:, 20:-20].min() > 250


def test_bad_frames():
    with pytest.raises(ValueError, match="uint8"):
        preprocess_image(np.zeros((10, 10, 3), np.float32))
    with pytest.raises(ValueError, match="RGB"):
        preprocess_image(np.zeros((10, 10), np.uint8))
    with pytest.raises(ValueError, match="cannot decode"):
        decode_jpeg(b"\xff\xd8\xff garbage")


def test_robot_path_imports_without_tensorflow():
    code = ("import sys, nomad_jax.data.labels, nomad_jax.data.preprocess; "
            "bad = [m for m in ('tensorflow', 'torch', 'jax') if m in sys.modules]; assert not bad, bad")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr


def test_stop_at_goal_labels_hold_the_goal_from_its_waypoint_on():
    """A goal d < 8 steps ahead: the goal-shown label reaches it at waypoint d and stays; the action mask
    then covers the near goals the reference masks out (d <= 3). Further goals and negatives, and every
    goal-hidden label, keep the trajectory's own future."""
    rng = np.random.default_rng(1)
    pos = np.cumsum(rng.uniform(0.1, 0.5, size=(40, 2)), axis=0)
    yaw = rng.uniform(-np.pi, np.pi, 40)
    reference, stopping = label_spec(0.3), label_spec(0.3, stop_at_goal_labels=True)
    for d in (1, 3, 5, 7):
        ref = compute_labels(pos, yaw, 5, 5 + d, False, reference)
        out = compute_labels(pos, yaw, 5, 5 + d, False, stopping)
        np.testing.assert_array_equal(out["actions"], ref["actions"])
        np.testing.assert_array_equal(out["normalized_deltas"], ref["normalized_deltas"])
        np.testing.assert_allclose(out["goal_actions"][:d], ref["actions"][:d])
        np.testing.assert_allclose(out["goal_actions"][d - 1:], np.repeat(out["goal_pos"][None], 9 - d, 0), atol=1e-5)
        assert np.all(out["goal_normalized_deltas"][d:] == out["goal_normalized_deltas"][-1])  # zero steps
        assert out["goal_action_mask"] and ref["goal_action_mask"] == ref["action_mask"] == (d > 3)
    far = compute_labels(pos, yaw, 5, 17, False, stopping)
    np.testing.assert_array_equal(far["goal_actions"], far["actions"])
    neg = compute_labels(pos, yaw, 5, 5, True, stopping)
    assert not neg["goal_action_mask"] and not neg["action_mask"]
    np.testing.assert_array_equal(neg["goal_actions"], neg["actions"])
