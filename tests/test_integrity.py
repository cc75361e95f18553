"""Integrity: a writer deletes nothing but its own staging; damaged or incomplete inputs are refused by name."""

import json
import os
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
