"""Careless and hostile input, round 3: files cut by a killed writer, links and special files, clocks
that jump, state that is not finite. Each input is crafted here at run time."""

import json
import re

import pytest


def test_a_metrics_file_cut_mid_line_is_read_without_it_and_repaired_before_appending(tmp_path, caplog):
    from nomad_jax.artifacts import read_metrics
    from nomad_jax.training.config import get_train_config
    from nomad_jax.training.loop import Logger

    path = tmp_path / "metrics.jsonl"
    path.write_text(json.dumps({"step": 1, "loss": 0.5}) + "\n" + json.dumps({"step": 2, "loss": 0.4}) + "\n"
                    + '{"step": 3, "lo')
    assert [r["step"] for r in read_metrics(tmp_path)] == [1, 2]
    assert "metrics.jsonl ends in a cut record (15 characters after the last whole line" in caplog.text
    logger = Logger(tmp_path, get_train_config("tiny"), use_wandb=False)  # as a resumed run opens it
    logger.log(3, {"loss": 0.3})
    logger.file.close()
    assert [json.loads(line)["step"] for line in path.read_text().splitlines()] == [1, 2, 3]
    path.write_text(path.read_text() + "not json\n")
    assert [r["step"] for r in read_metrics(tmp_path)] == [1, 2, 3] and "line 4 is not a JSON record" in caplog.text


def test_a_state_with_a_nan_is_never_saved(tmp_path):
    import numpy as np

    from nomad_jax.training.checkpoints import Checkpointer

    ckpt = Checkpointer(tmp_path / "run")
    state = {"params": {"w": np.ones(3, np.float32)}, "ema": {"w": np.array([1.0, np.nan, 2.0], np.float32)},
             "step": np.int32(5)}
    with pytest.raises(ValueError, match=r"step 5 .not saved; the run stops.* in 1 arrays: \['ema'\]\['w'\]"):
        ckpt.save(5, state, {"format": "nomad_jax.train/2"}, force=True)
    assert ckpt.latest_step() is None
    ckpt.close()


def _gnm_copy(reference_dir, dst):
    import shutil

    shutil.copytree(reference_dir / "gnm_tiny" / "data", dst)
    return sorted(p for p in dst.iterdir() if (p / "traj_data.pkl").is_file())


def _convert_gnm(*args, timeout=300):
    import subprocess
    import sys

    return subprocess.run([sys.executable, "-m", "nomad_jax.data.convert", "gnm", *map(str, args), "--dataset-name",
                           "recon"], capture_output=True, text=True, timeout=timeout)


def test_an_output_over_a_linked_input_member_is_refused_and_the_member_kept(reference_dir, tmp_path):
    """A trajectory linked into IN from elsewhere is read: OUT on it, or on the folder holding it, overlaps
    the input and is refused before anything is written; an OUT that is itself a link is refused too."""
    trajs = _gnm_copy(reference_dir, tmp_path / "in")
    ext = tmp_path / "ext"
    ext.mkdir()
    moved = ext / trajs[0].name
    trajs[0].rename(moved)
    trajs[0].symlink_to(moved, target_is_directory=True)
    before = sorted(p.name for p in moved.iterdir())
    for out in (moved, ext):
        r = _convert_gnm(tmp_path / "in", out, "--overwrite")
        assert r.returncode != 0 and f"overlaps the input {tmp_path / 'in'} (a link inside it leads to {moved})" \
            in r.stderr, r.stderr[-1500:]
        assert len(r.stderr.strip().splitlines()) == 1
    assert sorted(p.name for p in moved.iterdir()) == before
    (tmp_path / "elsewhere").mkdir()
    (tmp_path / "out-link").symlink_to(tmp_path / "elsewhere")
    r = _convert_gnm(tmp_path / "in", tmp_path / "out-link")
    assert r.returncode != 0 and "out-link is a symbolic link" in r.stderr


def test_special_files_and_odd_frame_names_skip_their_trajectory_without_hanging(reference_dir, tmp_path):
    import os
    import shutil

    trajs = _gnm_copy(reference_dir, tmp_path / "in")
    trajs.append(shutil.copytree(trajs[0], tmp_path / "in" / "traj_copy"))
    shutil.copytree(trajs[0], tmp_path / "in" / "traj_whole")  # one left whole: the rest is converted
    (trajs[0] / "5.jpg").unlink()
    os.mkfifo(trajs[0] / "5.jpg")  # reading it would wait forever
    (trajs[1] / "2.jpg").unlink()
    (trajs[1] / "2.jpg").symlink_to("/dev/zero")  # reading it would never end
    (trajs[2] / "0.jpg").rename(trajs[2] / "000.jpg")
    (trajs[3] / "3.jpg").unlink()
    (trajs[3] / "3.jpg").mkdir()
    r = _convert_gnm(tmp_path / "in", tmp_path / "out", timeout=240)
    assert r.returncode == 0, r.stderr[-2000:]
    for traj, why in ((trajs[0], "5.jpg: .*a FIFO, not a regular file"), (trajs[1], "2.jpg: .*a device, not a regular"),
                      (trajs[2], "without zero padding .found 000.jpg"), (trajs[3], "3.jpg: .*a directory, not a regular")):
        assert re.search(f"skipping {traj.name}: .*{why}", r.stderr), (why, r.stderr[-2000:])
    meta = json.loads((tmp_path / "out" / "nomad_conversion.json").read_text())
    assert set(meta["skipped"]) == {t.name for t in trajs[:4]} and meta["splits"]


def test_map_node_names_links_and_headers_are_refused_by_name(tmp_path):
    import os

    import numpy as np
    from PIL import Image

    from nomad_jax.runtime.topomap import load_map

    def fresh(name):
        d = tmp_path / name
        d.mkdir()
        for i in range(3):
            Image.fromarray(np.full((6, 8, 3), 50 * i, np.uint8)).save(d / f"{i}.png")
        return d

    cases = []
    d = fresh("super")
    (d / "².png").write_bytes((d / "2.png").read_bytes())
    cases.append((d, "².png is not such a name"))
    d = fresh("padded")
    (d / "01.png").write_bytes((d / "1.png").read_bytes())
    cases.append((d, "01.png is not such a name"))
    d = fresh("loop")
    (d / "1.png").unlink()
    (d / "1.png").symlink_to(d / "1.png")
    cases.append((d, "1.png: not an image file .a link loop"))
    d = fresh("fifo")
    (d / "2.png").unlink()
    os.mkfifo(d / "2.png")
    cases.append((d, "2.png: not an image file .a FIFO"))
    d = fresh("bomb")  # a PNG whose header claims 30000 x 30000 pixels
    big = Image.new("L", (30000, 30000))
    big.save(d / "1.png", optimize=False, compress_level=9)
    cases.append((d, "1.png: its header says more than 64000000 pixels"))
    f = tmp_path / "file"
    f.write_text("x")
    cases.append((f, "a file, not a directory"))
    for d, message in cases:
        with pytest.raises(ValueError, match=message):
            load_map(d)


def test_a_bag_whose_clock_jumps_is_cut_there_in_bounded_memory(tmp_path, caplog):
    """One frame stamped 5 s after the epoch (a robot without a clock before NTP), the rest in 2001: the
    conversion warns naming the bag, topic and times, keeps the drive, and converts the good bag beside it."""
    import resource
    import sys

    sys.path.insert(0, str(__import__("pathlib").Path(__file__).parent))
    from bags import drive_bag

    from nomad_jax.data.convert import convert_bags
    from nomad_jax.data.rosbag import Topics

    y2001 = 978_307_200 * 10**9
    drive_bag(tmp_path / "early", 12.0, camera_hz=10.0, base_ns=y2001, first_frame_ns=5 * 10**9)
    drive_bag(tmp_path / "good", 12.0, camera_hz=10.0)
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    report = convert_bags([tmp_path / "early", tmp_path / "good"], tmp_path / "out", dataset_name="mine",
                          topics=Topics(("/camera",), ("/odom",)), progress=False)
    assert resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before < 500_000  # kB: no span-sized arrays
    assert re.search("early: image topic /camera: the stream jumps 97830719. s from 1970-01-01T00:00:05.000.00:00 to "
                     "2001-01-01", caplog.text), caplog.text
    assert not report["skipped"] and report["num_steps"]["train"] + report["num_steps"].get("test", 0) > 60


def test_a_bag_frame_of_height_zero_leaves_out_its_trajectory_only(tmp_path):
    import sys

    sys.path.insert(0, str(__import__("pathlib").Path(__file__).parent))
    from bags import drive_bag

    from nomad_jax.data.convert import convert_bags
    from nomad_jax.data.rosbag import Topics

    drive_bag(tmp_path / "bad", 8.0, camera_hz=8.0, raw=True, empty_frame=4)  # a kept frame (every 2nd)
    drive_bag(tmp_path / "good", 8.0, camera_hz=8.0, raw=True)
    report = convert_bags([tmp_path / "bad", tmp_path / "good"], tmp_path / "out", dataset_name="mine",
                          topics=Topics(("/camera",), ("/odom",)), progress=False, train_fraction=1.0)
    (name, why), = [(k, v) for k, v in report["skipped"].items() if k.startswith("bad")]
    assert "image topic /camera, the frame received at 1970-01-01T00:00:01.500" in why and "80x0 pixels" in why
    assert "trajectory left out" in why and all(name not in members for members in report["splits"].values())
    assert any(n.startswith("good") for members in report["splits"].values() for n in members)
    with pytest.raises(ValueError, match="no readable trajectory left in the train split; nothing was written"):
        convert_bags([tmp_path / "bad"], tmp_path / "out2", dataset_name="mine", topics=Topics(("/camera",), ("/odom",)),
                     progress=False, train_fraction=1.0)
    assert not (tmp_path / "out2").exists()


def test_a_cut_tfrecord_shard_is_refused_at_the_start_naming_the_file(gnm_tiny_rlds, tmp_path):
    import shutil
    import subprocess
    import sys

    data = shutil.copytree(gnm_tiny_rlds, tmp_path / "data")
    (shard,) = data.glob("*-train.tfrecord-*")
    shard.write_bytes(shard.read_bytes()[: shard.stat().st_size * 2 // 3])  # an interrupted copy
    for cmd in (["nomad_jax.data.stats", str(data), "--no-cache"],
                ["nomad_jax.train", "--config", "tiny", "--data", str(data), "--workdir", str(tmp_path / "run")]):
        r = subprocess.run([sys.executable, "-m", *cmd], capture_output=True, text=True, timeout=300)
        assert r.returncode != 0 and "Traceback" not in r.stderr, r.stderr[-2000:]
        assert re.search(f"dataset shard {re.escape(str(shard))} is cut short or damaged: it ends inside record "
                         r"\d+ at byte \d+, and dataset_info.json says \d+ records", r.stderr), r.stderr[-2000:]
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize("url", ["gs://Bad_Bucket!/run", "gs:///run", "gs://ab/run", "gs://google-x/run",
                                 "gs://192.168.1.1/run", "gs://" + "a" * 64 + "/run"])
def test_a_bucket_name_cloud_storage_refuses_is_refused_at_parsing(url):
    from nomad_jax.paths import as_path

    with pytest.raises(ValueError, match="is not a Cloud Storage bucket name"):
        as_path(url, "--workdir")


def test_unreachable_storage_is_one_line_within_seconds(tmp_path, monkeypatch):
    """Offline (here: an emulator address nothing listens on), a gs:// workdir is refused in seconds in one
    line naming it, not after a minute of client retries."""
    import socket
    import subprocess
    import sys
    import time

    with socket.socket() as s:  # a free loopback port, then closed: connections are refused
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    env = {**__import__("os").environ, "STORAGE_EMULATOR_HOST": f"http://127.0.0.1:{port}"}
    t = time.perf_counter()
    r = subprocess.run([sys.executable, "-m", "nomad_jax.train", "--config", "tiny", "--workdir", "gs://my-bucket/run"],
                       capture_output=True, text=True, env=env, timeout=120, cwd=tmp_path)
    took = time.perf_counter() - t
    assert r.returncode != 0 and len(r.stderr.strip().splitlines()) == 1, r.stderr[-2000:]
    assert f"--workdir gs://my-bucket/run: the storage host 127.0.0.1:{port} cannot be reached" in r.stderr
    assert took < 30, took


def test_the_run_lock_goes_stale_on_any_heartbeat_that_is_no_time_and_refuses_a_directory(tmp_path, caplog):
    import os
    import socket
    import time

    from nomad_jax.training.run_lock import LOCK_FILE, RunLock, WorkdirInUse

    wd = tmp_path / "w"
    wd.mkdir()
    me = {"host": socket.gethostname(), "pid": os.getppid(), "started": "then"}  # a live process, not a holder
    for beat in (time.time() - 365 * 86400, time.time() + 365 * 86400, None, "yesterday", float("nan"), True):
        text = json.dumps({**me, "beat_unix": beat}).replace("NaN", "NaN")
        (wd / LOCK_FILE).write_text(text)
        RunLock(wd).acquire().release()  # taken over with a warning, not refused forever
    assert caplog.text.count("taking over the stale lock") == 6
    (wd / LOCK_FILE).write_text(json.dumps({**me, "beat_unix": time.time()}))  # live and renewed: refused
    with pytest.raises(WorkdirInUse):
        RunLock(wd).acquire()
    (wd / LOCK_FILE).unlink()
    (wd / LOCK_FILE).mkdir()
    with pytest.raises(ValueError, match="run.lock is a directory, not the lock file"):
        RunLock(wd).acquire()


def test_caches_and_conversion_records_that_are_damaged_are_named_or_rebuilt(minisim_tiny, tmp_path, capsys):
    import argparse
    import shutil

    from nomad_jax import cli
    from nomad_jax.data import registry, stats
    from nomad_jax.sim.collect import collect

    data = shutil.copytree(minisim_tiny, tmp_path / "minisim")
    from nomad_jax.config import get_model_config
    from nomad_jax.data.pipeline import DataConfig

    model = get_model_config("nomad")
    first = stats.dataset_statistics(str(data), model, DataConfig())
    cache = data / stats.CACHE_FILE
    cache.write_text(cache.read_text()[:40])  # cut short
    assert stats.dataset_statistics(str(data), model, DataConfig()) == first
    assert f"{cache} is damaged" in capsys.readouterr().err and json.loads(cache.read_text())
    assert not list(data.glob(f".{stats.CACHE_FILE}.*"))  # no temporary file left beside it
    conv = data / registry.CONVERSION_FILE
    meta = json.loads(conv.read_text())
    conv.write_text(json.dumps({k: v for k, v in meta.items() if k != "metric_waypoint_spacing"}))
    with pytest.raises(ValueError, match="nomad_conversion.json lacks metric_waypoint_spacing"):
        registry.resolve(str(data))
    conv.write_text(json.dumps(meta)[:30])
    with pytest.raises(ValueError, match="nomad_conversion.json is damaged"):
        registry.resolve(str(data))
    for bad in ("", "my data", "1x"):
        with pytest.raises(argparse.ArgumentTypeError, match="must be a letter followed by"):
            cli.dataset_name(bad)
    with pytest.raises(ValueError, match="at least 2 frames"):
        collect(tmp_path / "c", episodes=1, frames=1, progress=False)
