"""Integrity: a writer deletes nothing but its own staging; damaged or incomplete inputs are refused by name."""

import json
import os
import re
import socket

import numpy as np
import pytest

from nomad_jax import staging


def _marker(d, pid, out):
    d.mkdir()
    (d / staging.MARKER).write_text(json.dumps({"host": socket.gethostname(), "pid": pid, "out": str(out)}))


def dead_pid() -> int:
    """A pid no process has (one just reaped)."""
    import subprocess
    import sys

    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait()
    return p.pid


def test_export_deletes_nothing_but_its_own_staging(tiny_model, tmp_path):
    """`export e.partial --out e`: the input, a user's directory named like a staging one and another live
    writer's staging all stay; only a killed writer's leftover staging of the same OUT is removed."""
    from nomad_jax.artifacts import is_export, save_model
    from nomad_jax.export import export_model

    cfg, v = tiny_model
    src = save_model(tmp_path / "e.partial", cfg, v)  # an input whose name the old staging used
    mine = tmp_path / ".e.keep"
    mine.mkdir()
    (mine / "notes.txt").write_text("mine")
    _marker(tmp_path / ".e.alive", os.getpid(), tmp_path / "e")  # a writer still running (this process)
    _marker(tmp_path / ".e.stale", dead_pid(), tmp_path / "e")  # a killed writer's leftover
    _marker(tmp_path / ".e.other", dead_pid(), tmp_path / "elsewhere")  # a killed writer of another OUT
    export_model(src, tmp_path / "e", "stablehlo", num_inference_steps=1, log=lambda m: None)
    assert is_export(tmp_path / "e") and not (tmp_path / "e" / staging.MARKER).exists()
    assert (src / "model.json").is_file() and (mine / "notes.txt").read_text() == "mine"
    assert (tmp_path / ".e.alive").is_dir() and (tmp_path / ".e.other").is_dir()
    assert not (tmp_path / ".e.stale").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == [".e.alive", ".e.keep", ".e.other", "e", "e.partial"]


def test_a_model_directory_and_a_map_appear_whole_or_not_at_all(tiny_model, tmp_path, monkeypatch):
    from nomad_jax.artifacts import save_model
    from nomad_jax.data.topomap import write_map

    cfg, v = tiny_model
    monkeypatch.setattr("nomad_jax.artifacts._json", lambda obj: 1 / 0)  # fails before anything is published
    with pytest.raises(ZeroDivisionError):
        save_model(tmp_path / "m", cfg, v)
    assert not (tmp_path / "m").exists() and not list(tmp_path.glob(".m.*"))
    monkeypatch.undo()
    frames = [np.full((8, 8, 3), i, np.uint8) for i in range(5)]
    out = write_map(frames, tmp_path / "map", every=2)
    assert sorted(p.name for p in out.iterdir()) == ["0.png", "1.png", "2.png"] and not list(tmp_path.glob(".map.*"))


def test_a_sweep_touches_only_marked_directories_of_the_same_out(tmp_path):
    out = tmp_path / "d"
    _marker(tmp_path / ".d.1", dead_pid(), out)
    (tmp_path / ".d.2").mkdir()  # no marker: a user's
    (tmp_path / ".d.3").write_text("a file")
    (tmp_path / ".d.4").mkdir()
    (tmp_path / ".d.4" / staging.MARKER).write_text("not json")
    assert staging.sweep(out) == [tmp_path / ".d.1"]
    assert sorted(p.name for p in tmp_path.iterdir()) == [".d.2", ".d.3", ".d.4"]
    fresh = staging.new(out)
    assert staging.owner(fresh)["pid"] == os.getpid() and fresh.parent == tmp_path and fresh.name.startswith(".d.")
    (fresh / "x").write_text("1")
    assert staging.publish(fresh, out) == out and sorted(p.name for p in out.iterdir()) == ["x"]


def _flip(path, at: int = 0, n: int = 32):
    data = bytearray(path.read_bytes())
    at = min(at, max(len(data) - n, 0))
    data[at:at + n] = bytes(b ^ 0xFF for b in data[at:at + n])
    path.write_bytes(bytes(data))


def test_a_flipped_byte_in_any_file_of_a_model_or_an_export_is_refused_by_name(tiny_model, tmp_path):
    """Every file of a model directory and of an export has its SHA-256 recorded when written; 32 bytes
    flipped (or a file cut short, or missing) in any of them is refused with one line naming it, before
    any weight is loaded."""
    import shutil

    from nomad_jax.artifacts import load_model, save_model
    from nomad_jax.export import export_model
    from nomad_jax.runtime.policy import Policy

    cfg, v = tiny_model
    model = save_model(tmp_path / "model", cfg, v)
    export_model(model, tmp_path / "export", "stablehlo", num_inference_steps=1, log=lambda m: None)
    for src, load in ((model, load_model), (tmp_path / "export", Policy.from_checkpoint)):
        files = [p for p in sorted(src.rglob("*")) if p.is_file() and p.name != "digests.json"]
        assert len(files) >= 2
        for f in files:
            bad = tmp_path / "bad"
            shutil.rmtree(bad, ignore_errors=True)
            shutil.copytree(src, bad)
            target = bad / f.relative_to(src)
            _flip(target, at=len(f.read_bytes()) // 2)
            with pytest.raises(ValueError, match=re.escape(str(target)) + " is (damaged or changed|not valid JSON)"):
                load(bad)
        shutil.rmtree(bad)
        shutil.copytree(src, bad)
        cut = bad / files[-1].relative_to(src)
        cut.write_bytes(cut.read_bytes()[:10])
        with pytest.raises(ValueError, match=re.escape(str(cut)) + " is damaged"):
            load(bad)
        cut.unlink()
        with pytest.raises(ValueError, match=re.escape(str(cut)) + " is missing"):
            load(bad)
        shutil.rmtree(bad)
    load_model(model)  # the untouched ones load


def test_a_directory_written_before_digests_loads_with_a_warning(tiny_model, tmp_path, caplog):
    from nomad_jax.artifacts import load_model, save_model

    cfg, v = tiny_model
    d = save_model(tmp_path / "m", cfg, v)
    meta = json.loads((d / "model.json").read_text())
    (d / "model.json").write_text(json.dumps({**meta, "format": "nomad_jax.model/1"}))
    (d / "digests.json").unlink()
    load_model(d)
    assert "written before digests were recorded" in caplog.text
    (d / "model.json").write_text(json.dumps(meta))  # the current format without its digests
    with pytest.raises(ValueError, match="digests.json is missing"):
        load_model(d)


def test_the_integrity_checks_do_not_switch_off_with_one_edit(tiny_model, tmp_path):
    """A model.json set back to format 1 while its digests are there, a digests.json whose listing covers
    nothing (or leaves a file out), a checkpoint meta stripped of its digest: each refused in one line."""
    from nomad_jax import digests
    from nomad_jax.artifacts import load_model, save_model

    cfg, v = tiny_model
    d = save_model(tmp_path / "m", cfg, v)
    written = (d / "model.json").read_bytes()
    (d / "model.json").write_text(json.dumps({**json.loads(written), "format": "nomad_jax.model/1"}))
    with pytest.raises(ValueError, match="format nomad_jax.model/1 .* but the directory has digests.json"):
        load_model(d)
    (d / "model.json").write_bytes(written)
    listed = json.loads((d / "digests.json").read_text())["sha256"]
    for listing in ({"sha256": {}}, {"sha256": {k: h for k, h in listed.items() if not k.startswith("params")}}):
        (d / "digests.json").write_text(json.dumps(listing))
        with pytest.raises(ValueError, match=r"is not listed in .*digests.json: the listing does not cover"):
            load_model(d)
    (d / "digests.json").write_text(json.dumps({"sha256": listed}))
    (d / ".DS_Store").write_bytes(b"x")  # a hidden file is no part of what loads
    load_model(d)
    sealed = digests.seal({"format": "nomad_jax.train/2", "spacing": 0.085})
    with pytest.raises(ValueError, match="step 3 .* has no digest of its own, which its format"):
        digests.unseal({k: x for k, x in sealed.items() if k != "sha256"}, "step 3 in run")
    assert digests.unseal({"format": "nomad_jax.train/1", "spacing": 5.0}, "an old run")["spacing"] == 5.0
    assert digests.unseal(sealed, "run")["spacing"] == 0.085


@pytest.mark.parametrize("edit, message", [
    (lambda m: m["model"].pop("num_heads"), r"model: missing fields \['num_heads'\]"),
    (lambda m: m.pop("normalization"), "no 'normalization' entry"),
    (lambda m: m.pop("deployment"), "no 'deployment' entry"),
    (lambda m: m["model"].update(action_stats={"min": [2.0, -1.0], "max": [1.0, 1.0]}), "min < max per axis"),
    (lambda m: m["model"].update(num_heads="2"), r"model.num_heads: expected int, got '2'"),
    (lambda m: m["model"].update(num_layers=3.0), r"model.num_layers: expected int, got 3.0"),
    (lambda m: m["model"].update(readout="abc"), "readout='abc': must be one of"),
    (lambda m: m.update(model=[1, 2]), "model: expected an object, got list"),
    (lambda m: m["normalization"].update(metric_waypoint_spacing="fast"), "metric_waypoint_spacing: expected float"),
    (lambda m: m["deployment"]["profile"].update(max_v=-1), "max_v must be a finite number > 0"),
])
def test_model_json_fields_are_strict(tiny_model, tmp_path, edit, message):
    """Every field a model needs must be in model.json and of its type, or the file is refused naming the
    field (written with valid digests: a writer's mistake, not damage)."""
    from nomad_jax import digests
    from nomad_jax.artifacts import load_model, save_model

    cfg, v = tiny_model
    d = save_model(tmp_path / "m", cfg, v)
    meta = json.loads((d / "model.json").read_text())
    edit(meta)
    (d / "model.json").write_text(json.dumps(meta))
    digests.record(d)
    with pytest.raises(ValueError, match=re.escape(str(d / "model.json")) + ".*" + message):
        load_model(d)


def test_an_older_model_json_reads_absent_fields_as_defaults_with_a_warning(tiny_model, tmp_path, caplog):
    from nomad_jax.artifacts import load_model, save_model

    cfg, v = tiny_model
    d = save_model(tmp_path / "m", cfg, v)
    meta = json.loads((d / "model.json").read_text())
    meta["format"] = "nomad_jax.model/1"
    del meta["model"]["readout"], meta["deployment"]
    (d / "model.json").write_text(json.dumps(meta))
    (d / "digests.json").unlink()  # as written then
    assert load_model(d)[0].readout == "mean"
    assert "model lacks ['readout'] (written by an older version): read as the defaults" in caplog.text


def test_a_dataset_with_nothing_to_train_on_is_refused_within_seconds(tmp_path):
    """Every trajectory shorter than context + horizon: `train` says so in one line instead of waiting
    forever on a stream that yields no sample; a mixture member with none likewise."""
    import subprocess
    import sys
    import time

    from nomad_jax.sim.collect import collect

    short = tmp_path / "short"
    collect(short, episodes=2, test_episodes=1, frames=10, image_size=(48, 64), progress=False)
    t = time.perf_counter()
    r = subprocess.run([sys.executable, "-m", "nomad_jax.train", "--config", "tiny", "--workdir", str(tmp_path / "w"),
                        "--data", str(short)], capture_output=True, text=True, timeout=300)
    assert r.returncode == 2 and time.perf_counter() - t < 120
    assert r.stderr.strip().splitlines()[-1] == (
        f"error: dataset 'minisim' at {short} has 0 samples in split 'train' for context 3 + horizon 8 "
        "(x waypoint_spacing 1, end_slack 0): every trajectory is shorter than 12 frames")
    assert not (tmp_path / "w" / "checkpoints").exists()


def test_a_second_writer_is_refused_naming_the_holder_and_a_stale_lock_is_taken_over(tmp_path, caplog):
    from nomad_jax.training.run_lock import LOCK_FILE, RunLock, WorkdirInUse

    (tmp_path / "w").mkdir()
    first = RunLock(tmp_path / "w", beat_s=0.05).acquire()
    second = RunLock(tmp_path / "w")
    second.me = {**second.me, "pid": dead_pid()}  # another process of this host
    with pytest.raises(WorkdirInUse, match=f"in use by pid {os.getpid()} on {socket.gethostname()} .started"):
        second.acquire()
    first.release()
    assert not (tmp_path / "w" / LOCK_FILE).exists()
    # a holder that was killed on this host: taken over at once, with a warning
    (tmp_path / "w" / LOCK_FILE).write_text(json.dumps({"host": socket.gethostname(), "pid": dead_pid(),
                                                       "started": "then", "beat_unix": 0}))
    RunLock(tmp_path / "w").acquire().release()
    assert "taking over the stale lock" in caplog.text
    # on another host: live while its heartbeat is recent, stale after STALE_S
    (tmp_path / "w" / LOCK_FILE).write_text(json.dumps({"host": "elsewhere", "pid": 1, "started": "then",
                                                       "beat_unix": __import__("time").time()}))
    with pytest.raises(WorkdirInUse, match="in use by pid 1 on elsewhere"):
        RunLock(tmp_path / "w").acquire()
    RunLock(tmp_path / "w", stale_s=-1).acquire().release()


def test_two_train_processes_on_one_workdir_the_second_is_refused_and_the_first_keeps_its_run(tmp_path):
    import subprocess
    import sys

    from nomad_jax.training.run_lock import LOCK_FILE, RunLock

    holder = RunLock(tmp_path / "w").acquire()  # a live run in this process
    # where tiny's default dataset would be found or made: empty, so a start that works first generates it
    env = {**os.environ, "NOMAD_DATA_DIR": str(tmp_path / "data"), "XDG_CACHE_HOME": str(tmp_path / "cache")}
    try:
        r = subprocess.run([sys.executable, "-m", "nomad_jax.train", "--config", "tiny", "--workdir",
                            str(tmp_path / "w"), "--resume"], capture_output=True, text=True, timeout=300, env=env)
    finally:
        holder.release()
    assert r.returncode == 2 and r.stderr.strip().splitlines()[-1].startswith(
        f"error: --workdir {tmp_path / 'w'} is in use by pid {os.getpid()}")
    assert not (tmp_path / "data").exists() and not (tmp_path / "cache").exists()  # refused before any work
    assert not (tmp_path / "w").exists()  # the second wrote nothing; the holder removed the workdir it made
    RunLock(tmp_path / "w").acquire().release()
    assert not (tmp_path / "w" / LOCK_FILE).exists()


def test_a_topological_map_refuses_each_bad_node_by_name(tmp_path):
    from PIL import Image

    from nomad_jax.runtime.topomap import load_map

    def fresh(name):
        d = tmp_path / name
        d.mkdir()
        for i in range(3):
            Image.fromarray(np.full((8, 8, 3), i, np.uint8)).save(d / f"{i}.png")
        return d

    d = fresh("truncated")
    (d / "1.png").write_bytes((d / "1.png").read_bytes()[:20])
    with pytest.raises(ValueError, match=re.escape(str(d / "1.png")) + ": not a readable image"):
        load_map(d)
    d = fresh("dir")
    (d / "1.png").unlink()
    (d / "1.png").mkdir()
    with pytest.raises(ValueError, match=re.escape(str(d / "1.png")) + r": not an image file \(a directory\)"):
        load_map(d)
    d = fresh("dangling")
    (d / "2.png").unlink()
    (d / "2.png").symlink_to(d / "gone.png")
    with pytest.raises(ValueError, match=r"2.png: not an image file \(a broken link\)"):
        load_map(d)
    d = fresh("text")
    (d / "0.txt").write_text("not an image")
    (d / "0.png").unlink()
    (d / "0.png").symlink_to(d / "0.txt")
    with pytest.raises(ValueError, match="0.png: not a readable image"):
        load_map(d)
    d, outside = fresh("outside"), fresh("other")
    (d / "2.png").unlink()
    (d / "2.png").symlink_to(outside / "2.png")
    with pytest.raises(ValueError, match="2.png: a link out of the map directory"):
        load_map(d)
    d = fresh("inside")
    (d / "2.png").unlink()
    (d / "2.png").symlink_to(d / "1.png")  # a link within the map is a node like any other
    assert len(load_map(d)) == 3


def test_the_registry_and_its_entries_are_refused_naming_the_file_and_field(tmp_path, monkeypatch):
    from nomad_jax.data import registry

    bad = tmp_path / "datasets.json"
    bad.write_text("{not json")
    with pytest.raises(ValueError, match=f"the dataset registry {bad} is not a JSON object"):
        registry.load_registry(bad)
    bad.write_text(json.dumps({"x": ["a list"]}))
    with pytest.raises(ValueError, match="entry 'x' must be an object"):
        registry.load_registry(bad)
    with pytest.raises(ValueError, match="metric_waypoint_spacing must be a finite number of metres > 0, got 'fast'"):
        registry.DatasetSpec("x", str(tmp_path), metric_waypoint_spacing="fast")


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes anywhere")
def test_a_read_only_workdir_is_refused_before_work(tmp_path):
    import subprocess
    import sys

    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o500)
    r = subprocess.run([sys.executable, "-m", "nomad_jax.train", "--config", "tiny", "--workdir", str(ro / "run")],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and f"--workdir {ro / 'run'} cannot be written: {ro} is not a writable directory" in r.stderr


def test_check_writable_names_what_cannot_be_written(tmp_path):
    from nomad_jax.paths import check_writable

    f = tmp_path / "file"
    f.write_text("x")
    with pytest.raises(ValueError, match=f"--workdir {f / 'run'} cannot be written: {f} is not a writable directory"):
        check_writable(f / "run", "--workdir")
    check_writable(tmp_path / "new" / "deeper", "--workdir")  # created later: its ancestor is writable


def test_a_checkpoint_meta_changed_after_it_was_written_is_refused_and_an_earlier_step_used(tiny_run, tmp_path, caplog):
    """A run's JSON meta carries the SHA-256 of its own content: a changed value that still parses (the
    units of the outputs, say) makes that step unreadable, named in a warning, and the previous one loads."""
    import shutil

    from nomad_jax.artifacts import restore_numpy, saved_steps

    run = tmp_path / "run"
    shutil.copytree(tiny_run, run)
    newest = saved_steps(run)[-1]
    meta_file = next((run / "checkpoints" / str(newest) / "meta").glob("*"))
    meta = json.loads(meta_file.read_text())
    assert "sha256" in meta
    meta["normalization"]["metric_waypoint_spacing"] *= 2
    meta_file.write_text(json.dumps(meta))
    _, got = restore_numpy(run, state=False)
    assert f"step {newest}" in caplog.text and "damaged or changed since it was written" in caplog.text
    assert got["normalization"]["metric_waypoint_spacing"] != meta["normalization"]["metric_waypoint_spacing"]
