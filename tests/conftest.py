"""Shared fixtures. The golden reference data lives beside the checkout in ../shared/reference (or
$NOMAD_REFERENCE_DIR); it is read in place, never copied into the project."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
REFERENCE = Path(os.environ.get("NOMAD_REFERENCE_DIR", REPO.parent / "shared" / "reference"))


@pytest.fixture(scope="session")
def reference_dir() -> Path:
    if not (REFERENCE / "nomad_random.pth").is_file():
        pytest.skip(f"reference fixtures not found at {REFERENCE}: they are generated from the official PyTorch "
                    "NoMaD and live beside the checkout in ../shared/reference (or set NOMAD_REFERENCE_DIR)")
    return REFERENCE


@pytest.fixture(scope="session")
def reference_state_dict(reference_dir):
    from nomad_jax.convert import read_state_dict

    return read_state_dict(reference_dir / "nomad_random.pth")


@pytest.fixture(scope="session")
def reference_model(reference_dir):
    """(config, variables) converted from the reference random-weight checkpoint."""
    from nomad_jax.convert import load_torch_checkpoint

    return load_torch_checkpoint(reference_dir / "nomad_random.pth")


@pytest.fixture(scope="session")
def model_cases(reference_dir) -> dict[str, np.ndarray]:
    return dict(np.load(reference_dir / "model_cases.npz"))


@pytest.fixture(scope="session")
def tiny_model():
    """(config, variables) of the `tiny` preset, randomly initialised (seed 0)."""

    from nomad_jax.models import get_model_config, init_variables

    cfg = get_model_config("tiny")
    return cfg, init_variables(cfg, 0)


@pytest.fixture(scope="session")
def gnm_tiny_rlds(reference_dir, tmp_path_factory) -> Path:
    """../shared/reference/gnm_tiny converted to RLDS (as dataset 'recon', split seed 0)."""
    from nomad_jax.data.convert import convert_gnm

    out = tmp_path_factory.mktemp("rlds") / "gnm_tiny"
    convert_gnm(reference_dir / "gnm_tiny" / "data", out, dataset_name="recon", split_seed=0, progress=False)
    return out


# Fixtures whose tests must share one pytest-xdist worker (`-n`, `--dist loadgroup`): they are costly to
# build, or their tests reuse programs compiled in-process (`uninterrupted_run` reuses `tiny_run`'s step,
# the parity tests `parity.programs`).
# Every other test is scheduled on its own, so the workers stay balanced.
SHARED_FIXTURES = {"tiny_run": "tiny_run", "uninterrupted_run": "tiny_run", "tiny_dir": "tiny_export",
                   "tiny_onnx": "tiny_export", "tiny_policy": "tiny_policy", "one_process": "one_process",
                   # the full reference model's programs (`parity.programs`), compiled once per worker
                   "reference_model": "reference_model", "model_cases": "reference_model", "ours": "reference_model",
                   # the chunked tiny step compiled for a v5e-4 (tests/test_topology.py)
                   "v5e_4": "v5e_4"}


def pytest_collection_modifyitems(config, items):
    def group(item):
        groups = {SHARED_FIXTURES[f] for f in getattr(item, "fixturenames", ()) if f in SHARED_FIXTURES}
        if len(groups) > 1:
            raise pytest.UsageError(f"{item.nodeid} uses fixtures of two worker groups {sorted(groups)}")
        return groups.pop() if groups else None

    # The multi-minute tests first, then the groups (each a costly fixture and its tests, run by one
    # worker): the workers take work in this order, so the longest start while the other worker still has
    # tests to take, instead of one of them finishing alone at the end.
    items.sort(key=lambda item: (item.get_closest_marker("slow") is None, group(item) is None))
    for item in items:
        if group(item):
            item.add_marker(pytest.mark.xdist_group(group(item)))


def pytest_xdist_auto_num_workers(config):
    """`-n auto`: one worker per core, at most 4 (a test compiles on one core; more workers than that only
    repeat the session fixtures)."""
    return max(1, min(4, len(os.sched_getaffinity(0))))


def pytest_configure(config):
    """XLA:CPU compiles of the train step take tens of seconds: share them across tests and processes."""
    cache = REPO / ".jax_cache"
    os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", str(cache))
    os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "1")
    # The tests' tiny programs run for milliseconds; LLVM's optimisation is half of each XLA:CPU compile
    # (the tiny encoder's gradient: 66 -> 33 s on 2 cores), so they compile without it. Results move
    # by float32 rounding only (6e-7 on the tiny model's outputs). Inherited by the tests' subprocesses.
    flags = os.environ.get("XLA_FLAGS", "")
    if "xla_backend_optimization_level" not in flags:
        os.environ["XLA_FLAGS"] = f"{flags} --xla_backend_optimization_level=0".strip()


@pytest.fixture(scope="session")
def minisim_tiny(tmp_path_factory) -> Path:
    """A small simulator dataset (3 train + 1 test episodes of 40 frames at 48x64)."""
    from nomad_jax.sim.collect import collect

    out = tmp_path_factory.mktemp("sim") / "minisim"
    collect(out, episodes=3, test_episodes=1, frames=40, image_size=(48, 64), progress=False)
    return out


def label_spec(dataset, *, model: str = "nomad", action_stats=None, **data):
    """The labels of `dataset` (a registry name or TFDS directory, or a float: poses in a dataset with that
    metric_waypoint_spacing in metres) under `DataConfig(**data)` for the `model` preset."""
    import dataclasses

    from nomad_jax.config import get_model_config
    from nomad_jax.data.labels import LabelSpec
    from nomad_jax.data.pipeline import DataConfig
    from nomad_jax.data.registry import DatasetSpec, resolve

    m = get_model_config(model)
    if action_stats is not None:
        m = dataclasses.replace(m, action_stats=action_stats)
    where = DatasetSpec("poses", "", dataset) if isinstance(dataset, float) else resolve(str(dataset))
    return LabelSpec.of(DataConfig(**data), m, where)


EXPORT_TOL = 1e-4  # the bound on every exported output (measured ~1e-6)
TINY_DEPLOYMENT_FIELDS = {"radius": 3, "goal_hold": 2}  # over `sim`: recorded with the model, carried by its exports


def tiny_deployment():
    from nomad_jax.deployment import DEPLOYMENTS, resolve

    return resolve(DEPLOYMENTS["sim"], **TINY_DEPLOYMENT_FIELDS)


@pytest.fixture(scope="session")
def tiny_dir(tiny_model, tmp_path_factory) -> Path:
    """The `tiny` model saved as a model directory, with a deployment of its own (`tiny_deployment`)."""
    from nomad_jax.artifacts import save_model

    cfg, v = tiny_model
    return save_model(tmp_path_factory.mktemp("tiny") / "model", cfg, v, deployment=tiny_deployment())


@pytest.fixture(scope="session")
def tiny_onnx(tiny_dir, tmp_path_factory) -> Path:
    """Its ONNX export (3 denoising steps, 3 samples), made by the command a user runs."""
    import json
    import subprocess
    import sys

    out = tmp_path_factory.mktemp("onnx") / "export"
    r = subprocess.run([sys.executable, "-m", "nomad_jax.export", str(tiny_dir), "--format", "onnx",
                        "--out", str(out), "--num-inference-steps", "3", "--num-samples", "3"],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr[-3000:]
    report = json.loads(r.stdout)
    assert "max abs error vs JAX" in r.stderr and report["max_abs_error"] <= EXPORT_TOL
    return out


@pytest.fixture(scope="session")
def tiny_run(tiny_run_config, tmp_path_factory) -> Path:
    """A tiny training run stopped after step 4 of 6 (checkpoints at 1, 2 and 4: orbax also keeps the first step), with a data setting of its
    own (`data.max_goal_distance` 15) and the resume test's model and objective (one compiled step).
    Read-only: tests that damage or continue it work on a copy."""
    from nomad_jax.training.loop import train

    wd = tmp_path_factory.mktemp("tiny_run") / "run"
    train(tiny_run_config, wd, resume=False, stop_at=4)
    return wd


@pytest.fixture(scope="session")
def tiny_run_config(minisim_tiny):
    from nomad_jax.training.config import get_train_config

    return get_train_config("tiny", **{"data.datasets": (str(minisim_tiny),), "data.max_goal_distance": 15})
