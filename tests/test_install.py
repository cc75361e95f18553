"""Installs as users make them: the robot install on Python 3.10 (the README's command, into a fresh
environment) driving an ONNX export without JAX, and a wheel installed without `-e`, used from outside
the clone. Both fetch from the package index the way a user's install does (pip's cache keeps it short)."""

import json
import os
import re
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
from conftest import REPO

ROBOT_MAX_MB = 250


def readme_robot_install() -> str:
    """The command of the README's "robot install" row."""
    rows = [r for r in (REPO / "README.md").read_text().splitlines() if re.match(r"\| `[^`]+` \| robot install", r)]
    assert len(rows) == 1, "README.md needs one entry-point row whose description begins 'robot install'"
    return re.match(r"\| `([^`]+)`", rows[0]).group(1)


def python(version: str) -> str | None:
    """An interpreter of `version` on this machine (pyenv's, or on PATH)."""
    found = sorted(Path.home().glob(f".pyenv/versions/{version}.*/bin/python{version}"))
    return str(found[-1]) if found else shutil.which(f"python{version}")


def tree_mb(path: Path) -> float:
    return sum(f.stat().st_size for f in path.rglob("*") if f.is_file() and not f.is_symlink()) / 2**20


def run(cmd, **kw) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYENV_VERSION", "NOMAD_DATA_DIR")}
    r = subprocess.run(cmd, capture_output=True, text=True, env={**env, **kw.pop("env", {})}, **kw)
    return r


ROBOT_SCRIPT = textwrap.dedent("""
    import sys, numpy as np
    from nomad_jax.runtime import Policy, RobotLoop
    from nomad_jax.runtime.topomap import load_map

    export, model_dir, map_dir = sys.argv[1:4]
    policy = Policy.from_checkpoint(export)
    loop = RobotLoop(policy)
    rng = np.random.default_rng(0)
    frame = lambda: rng.integers(0, 256, (120, 160, 3), np.uint8)
    loop.start(episode=0)
    for k in range(6):
        loop.observe(frame(), t=0.25 * k)
        cmd = loop.tick()
        assert cmd.mode == "explore" and np.isfinite([cmd.v, cmd.w]).all(), cmd
    loop.start(load_map(map_dir), episode=1)
    modes = []
    for k in range(6):
        loop.observe(frame(), t=10 + 0.25 * k)
        modes.append(loop.tick().mode)
    assert set(modes) == {"navigate"}, modes
    heavy = [m for m in ("jax", "flax", "optax", "orbax", "tensorflow", "torch") if m in sys.modules]
    assert not heavy, heavy
    try:
        Policy.from_checkpoint(model_dir)
    except ImportError as e:
        print("REFUSED:", e)
    print("OK", sys.version_info[:2])
""")


@pytest.mark.slow
def test_the_robot_install_on_python_3_10_drives_an_export_without_jax(tiny_onnx, tiny_dir, tmp_path):
    py = python("3.10")
    if py is None:
        pytest.skip("no Python 3.10 here (pyenv install 3.10): the robot install's floor")
    venv = tmp_path / "robot"
    assert run([py, "-m", "venv", str(venv)]).returncode == 0
    before = tree_mb(venv)
    command = readme_robot_install()
    assert command.startswith("python3 -m pip install "), command
    r = run(command.replace("python3", str(venv / "bin" / "python"), 1), shell=True, cwd=REPO)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    grown = tree_mb(venv) - before
    assert grown <= ROBOT_MAX_MB, f"the robot install takes {grown:.0f} MB"
    vpy = str(venv / "bin" / "python")
    maps = tmp_path / "map"
    maps.mkdir()
    from PIL import Image

    for i in range(3):
        Image.new("RGB", (80, 60), (40 * i, 90, 200 - 50 * i)).save(maps / f"{i}.png")
    (tmp_path / "drive.py").write_text(ROBOT_SCRIPT)
    r = run([vpy, str(tmp_path / "drive.py"), str(tiny_onnx), str(tiny_dir), str(maps)], cwd=tmp_path)
    assert r.returncode == 0 and "OK (3, 10)" in r.stdout, r.stderr[-3000:]
    (refusal,) = [line for line in r.stdout.splitlines() if line.startswith("REFUSED:")]
    assert "model directory" in refusal and "python -m nomad_jax.export" in refusal
    node = [vpy, "-m", "nomad_jax.runtime.ros2_node"]
    r = run(node + ["--checkpoint", str(tiny_onnx), "--mode", "explore", "--check"], cwd=tmp_path)
    assert r.returncode == 0 and "subscribes: /usb_cam/image_raw (sensor_msgs/Image)" in r.stdout, r.stderr
    assert "publishes: /cmd_vel (geometry_msgs/Twist)" in r.stdout
    r = run(node + ["--help"], cwd=tmp_path)
    assert r.returncode == 0 and "(default: /cmd_vel)" in " ".join(r.stdout.split())
    r = run(node + ["--checkpoint", str(tiny_dir), "--check"], cwd=tmp_path)
    assert r.returncode == 1 and len(r.stderr.strip().splitlines()) == 1 and "export" in r.stderr, r.stderr
    r = run([vpy, "-m", "nomad_jax.bench", "inference", "--checkpoint", str(tiny_onnx), "--runs", "2"], cwd=tmp_path)
    assert r.returncode == 0, r.stderr[-2000:]
    report = json.loads(r.stdout)
    (backend,) = [k for k in report if k.startswith("onnxruntime_")]
    assert backend.endswith("_cpu") and not any(k.startswith("jax") for k in report)
    assert report["checkpoint"] == {"path": str(tiny_onnx), "kind": "export"} and report[backend]["explore_tick_ms"] > 0


def source_copy(dest: Path) -> Path:
    """The files a wheel is built from (what `git archive` holds), away from the clone."""
    dest.mkdir()
    for name in ("pyproject.toml", "README.md"):
        shutil.copy(REPO / name, dest / name)
    shutil.copytree(REPO / "nomad_jax", dest / "nomad_jax", ignore=shutil.ignore_patterns("__pycache__"))
    return dest


@pytest.mark.slow
def test_a_wheel_install_works_from_outside_the_clone(minisim_tiny, tmp_path):
    """Built as a wheel and installed without -e into an environment that reuses this one's packages: the
    tables ship inside the package, generated data goes to the user cache, and `--data PATH` needs
    no registry."""
    src = source_copy(tmp_path / "src")
    r = run([sys.executable, "-m", "pip", "wheel", "--no-deps", "-w", str(tmp_path / "dist"),
             str(src)])
    assert r.returncode == 0, r.stderr[-2000:]
    (wheel,) = (tmp_path / "dist").glob("nomad_jax-*.whl")
    venv = tmp_path / "venv"
    assert run([sys.executable, "-m", "venv", "--system-site-packages", str(venv)]).returncode == 0
    vpy = str(venv / "bin" / "python")
    r = run([vpy, "-m", "pip", "install", "--no-deps", str(wheel)])
    assert r.returncode == 0, r.stderr[-2000:]
    work, cache = tmp_path / "elsewhere", tmp_path / "cache"
    work.mkdir()
    env = {"XDG_CACHE_HOME": str(cache)}
    m = lambda *a, **kw: run([vpy, "-m", *a], cwd=work, env={**env, **kw.pop("env", {})}, **kw)  # noqa: E731
    r = run([vpy, "-c", "import nomad_jax, nomad_jax.data.tables as t; print(nomad_jax.__file__); "
                        "print(t.registry_file()); print(t.robots_file())"], cwd=work)
    installed = str(venv / "lib")
    assert r.returncode == 0 and all(line.startswith(installed) for line in r.stdout.split()), r.stdout + r.stderr

    r = m("nomad_jax.train", "--config", "tiny", "--workdir", str(work / "run"), "--data", "recon")
    assert r.returncode != 0 and "dataset 'recon' is registered but not found" in r.stderr, r.stderr[-2000:]
    assert str(cache / "nomad_jax" / "datasets" / "recon") in r.stderr and "Traceback" not in r.stderr

    r = m("nomad_jax.data.stats", str(minisim_tiny), "--no-cache")
    assert r.returncode == 0 and "Traceback" not in r.stderr, r.stderr[-2000:]

    sys.path.insert(0, str(REPO / "tests"))
    from bags import drive_bag

    drive_bag(tmp_path / "drive1", 8.0, camera_hz=12.0, image_topic="/usb_cam/image_raw")
    r = m("nomad_jax.data.convert", "rosbag", str(tmp_path / "drive1"), str(work / "mine"), "--dataset-name",
          "mine", "--robot", "locobot")
    assert r.returncode == 0, r.stderr[-2000:]
    assert (work / "mine" / "dataset_info.json").is_file() or list((work / "mine").rglob("dataset_info.json"))

    # The main job starts: its dataset is generated into the user cache, not beside the package.
    base = {k: v for k, v in os.environ.items() if k != "NOMAD_DATA_DIR"}
    p = subprocess.Popen([vpy, "-m", "nomad_jax.train", "--config", "demo", "--workdir", str(work / "demo")],
                         cwd=work, env={**base, **env}, stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, text=True)
    try:
        line = p.stderr.readline()
        while line and "generating the simulator dataset" not in line:
            line = p.stderr.readline()
    finally:
        p.kill()
        p.wait()
    assert f"at {cache / 'nomad_jax' / 'datasets' / 'minisim'}" in line, line
    assert not (venv / "lib" / "runs").exists() and not list(venv.rglob("minisim"))


def test_table_overrides_are_checked_and_generated_data_goes_to_the_cache(tmp_path, monkeypatch):
    from nomad_jax.data import registry, tables
    from nomad_jax.data.rosbag import load_robots

    for var in ("NOMAD_DATA_DIR", "NOMAD_DATA_REGISTRY", "NOMAD_ROBOTS"):
        monkeypatch.delenv(var, raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    packaged = tables.registry_file()
    assert packaged.parent == Path(tables.__file__).parent and "locobot" in load_robots()
    entries = registry.load_registry()
    assert not [n for n, e in entries.items() if e.get("path") and "://" not in e["path"]], \
        "the packaged registry names no local path (it would point into the installed package)"
    cached = tmp_path / "cache" / "nomad_jax" / "datasets" / "minisim"
    assert registry.generation_path("minisim", entries["minisim"]) == str(cached)
    assert registry.locate("recon", entries["recon"]) == (None, [str(tmp_path / "cache" / "nomad_jax" / "datasets"
                                                                     / "recon")])
    monkeypatch.setenv("NOMAD_DATA_DIR", str(tmp_path / "d"))
    assert registry.generation_path("minisim", entries["minisim"]) == str(tmp_path / "d" / "minisim")
    assert registry.locate("minisim", entries["minisim"])[1] == [str(tmp_path / "d" / "minisim"), str(cached)]
    (tmp_path / "f").write_text("x")
    monkeypatch.setenv("NOMAD_DATA_DIR", str(tmp_path / "f"))
    with pytest.raises(ValueError, match="NOMAD_DATA_DIR=.*f is a file"):
        registry.generation_path("minisim", entries["minisim"])
    monkeypatch.delenv("NOMAD_DATA_DIR")
    for var, read, name in (("NOMAD_DATA_REGISTRY", registry.load_registry, "datasets.json"),
                            ("NOMAD_ROBOTS", load_robots, "robots.json")):
        for bad, what in ((tmp_path, "a directory"), (tmp_path / "missing.json", "no such file")):
            monkeypatch.setenv(var, str(bad))
            with pytest.raises(ValueError, match=f"\\${var}=.*: {what}; it must name a JSON file like the packaged {name}"):
                read()
        own = tmp_path / f"own-{name}"
        own.write_text(json.dumps({"mine": {"image_topics": ["/c"], "odom_topics": ["/o"]}} if name == "robots.json"
                                  else {"mine": {"metric_waypoint_spacing": 0.2, "path": "sets/mine"}}))
        monkeypatch.setenv(var, str(own))
        got = read()
        assert list(got) == ["mine"]
        if name == "datasets.json":  # relative to the registry file that names it
            assert got["mine"]["path"] == str(tmp_path / "sets" / "mine")
        monkeypatch.delenv(var)


def test_published_directories_have_the_modes_the_umask_gives(tiny_model, tmp_path):
    """The staging directory is 0700 (`mkdtemp`) and some writers make 0600 files; what is published has
    the modes a plain mkdir / open gives under the umask, so another user (a ROS service) can read it."""
    import stat

    import numpy as np
    from PIL import Image

    from nomad_jax import staging
    from nomad_jax.artifacts import save_model
    from nomad_jax.data.topomap import write_map

    cfg, v = tiny_model
    old = os.umask(0o022)
    try:
        model = save_model(tmp_path / "model", cfg, v)
        stage = staging.new(tmp_path / "plain")
        secret = stage / "weights.onnx.data"
        secret.write_bytes(b"x")
        os.chmod(secret, 0o600)
        (stage / "sub").mkdir(mode=0o700)
        published = staging.publish(stage, tmp_path / "plain")
        frames = [np.full((8, 8, 3), i * 40, np.uint8) for i in range(3)]
        topomap = write_map(frames, tmp_path / "map")
        for root in (model, published, topomap):
            for p in [root, *root.rglob("*")]:
                mode = stat.S_IMODE(p.stat().st_mode)
                assert mode & 0o044 == 0o044, f"{p}: {oct(mode)}"
                assert p.is_file() or mode & 0o011 == 0o011, f"{p}: {oct(mode)}"
        assert stat.S_IMODE((tmp_path / "plain" / "weights.onnx.data").stat().st_mode) == 0o644
        assert np.asarray(Image.open(topomap / "1.png")).mean() == 40
        os.umask(0o077)
        private = save_model(tmp_path / "private", cfg, v)
        assert all(stat.S_IMODE(p.stat().st_mode) & 0o077 == 0 for p in [private, *private.rglob("*")])
    finally:
        os.umask(old)
