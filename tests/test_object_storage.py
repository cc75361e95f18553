"""A run directory on object storage (gs://), for real, against a GCS emulator this test starts on loopback
(tests/gcs_emulator.py): training writes everything there, a SIGKILLed run resumes from the bucket to the
uninterrupted run's weights bit for bit, eval and export read the run from the bucket, and a TFDS dataset
written to the bucket resolves. The product is pointed at the emulator by STORAGE_EMULATOR_HOST alone."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
import urllib.parse
import urllib.request

import pytest
from conftest import REPO

pytest.importorskip("gcp_storage_emulator", reason="the object-storage tests need gcp-storage-emulator ([dev])")
pytest.importorskip("gcsfs", reason="gs:// paths need gcsfs (the [gcs] extra, in [dev])")
BUCKET = "nomad-runs"


@pytest.fixture(scope="module")
def emulator(tmp_path_factory):
    """(the emulator's URL, an environment that points the product at it)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    log = open(tmp_path_factory.mktemp("gcs") / "emulator.log", "w")
    server = subprocess.Popen([sys.executable, str(REPO / "tests" / "gcs_emulator.py"), str(port), BUCKET],
                              stdout=log, stderr=subprocess.STDOUT)
    url = f"http://127.0.0.1:{port}"
    deadline = time.time() + 30
    while time.time() < deadline:
        try:
            urllib.request.urlopen(f"{url}/storage/v1/b/{BUCKET}", timeout=1)
            break
        except OSError:
            time.sleep(0.2)
    env = {k: v for k, v in os.environ.items() if not k.startswith(("TENSORSTORE_", "GCSFS_", "FSSPEC_"))}
    env["STORAGE_EMULATOR_HOST"] = url
    yield url, env
    server.terminate()
    server.wait(timeout=10)


def read_object(url: str, name: str) -> str | None:
    """An object's text straight from the emulator's JSON API (None while it does not exist)."""
    try:
        with urllib.request.urlopen(f"{url}/storage/v1/b/{BUCKET}/o/{urllib.parse.quote(name, safe='')}?alt=media",
                                    timeout=5) as r:
            return r.read().decode()
    except OSError:
        return None


def run(env, *args, timeout=600) -> subprocess.CompletedProcess:
    """`python ARGS...` in the repository with `env` (`-m MODULE ...` or `-c CODE ...`), output captured."""
    return subprocess.run([sys.executable, *args], cwd=REPO, env=env, capture_output=True, text=True,
                          timeout=timeout)


def train_args(data, workdir) -> list[str]:
    """The run's command (evaluated afterwards by the eval command, from the bucket)."""
    return ["-m", "nomad_jax.train", "--config", "tiny", "--workdir", workdir, "--data", str(data),
            "--steps", "8", "checkpoint_every=2", "log_every=1", "test_eval.every=0"]


@pytest.mark.slow
def test_a_run_on_object_storage_trains_resumes_evaluates_and_exports(emulator, minisim_tiny, tmp_path):
    url, env = emulator
    whole, killed = f"gs://{BUCKET}/whole", f"gs://{BUCKET}/killed"
    done = run(env, *train_args(minisim_tiny, whole))
    assert done.returncode == 0, done.stderr[-3000:]
    for name in ("config.json", "metrics.jsonl", "checkpoints/8/meta/metadata"):
        assert read_object(url, f"whole/{name}") is not None, name
    listing = json.loads(urllib.request.urlopen(f"{url}/storage/v1/b/{BUCKET}/o?prefix=whole/tensorboard/").read())
    assert any("tfevents" in o["name"] for o in listing.get("items", []))
    assert not (REPO / "gs:").exists() and not (tmp_path / "gs:").exists()

    # killed with SIGKILL once step 4 is logged, then resumed from what the bucket holds
    with open(tmp_path / "killed.log", "w") as log:
        p = subprocess.Popen([sys.executable, *train_args(minisim_tiny, killed)], cwd=REPO, env=env,
                             stdout=subprocess.DEVNULL, stderr=log)
        deadline = time.time() + 500
        while time.time() < deadline and p.poll() is None and len((read_object(url, "killed/metrics.jsonl") or
                                                                    "").splitlines()) < 4:
            time.sleep(0.5)
        p.send_signal(signal.SIGKILL)
        assert p.wait(timeout=60) == -signal.SIGKILL
    resumed = run(env, *train_args(minisim_tiny, killed), "--resume")
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    compare = ("import sys, numpy as np, jax; from nomad_jax.artifacts import restore_numpy\n"
               "a, _ = restore_numpy(sys.argv[1]); b, _ = restore_numpy(sys.argv[2])\n"
               "la, lb = jax.tree.leaves(a), jax.tree.leaves(b)\n"
               "print(len(la) == len(lb) and all(np.array_equal(x, y) for x, y in zip(la, lb)), int(a['step']))")
    same = run(env, "-c", compare, whole, killed, timeout=300)
    assert same.stdout.split() == ["True", "8"], same.stderr[-3000:]

    out = run(env, "-m", "nomad_jax.eval", "--checkpoint", whole, "--num-batches", "1", "--batch-size", "4",
              "--pictures", "0", "--out", str(tmp_path / "eval"))
    assert out.returncode == 0, out.stderr[-3000:]
    assert json.loads((tmp_path / "eval" / "report.json").read_text())["checkpoint"] == whole
    out = run(env, "-m", "nomad_jax.export", whole, "--format", "stablehlo", "--out", str(tmp_path / "export"))
    assert out.returncode == 0, out.stderr[-3000:]
    assert json.loads((tmp_path / "export" / "export.json").read_text())["source"] == whole


def test_a_dataset_written_to_the_bucket_resolves_up_to_tensorflows_reader(emulator):
    """`sim.collect gs://...` stages the dataset on local disk and uploads it, dataset_info.json last;
    its dataset_info and conversion record then read through the product's gs:// layer (name, spacing,
    splits). The TFRecords themselves are tf.data's to read, through TensorFlow's own GCS filesystem,
    which honours no emulator setting: on a pod it reads the real bucket."""
    _, env = emulator
    out = f"gs://{BUCKET}/data/minisim"
    made = run(env, "-m", "nomad_jax.sim.collect", out, "--episodes", "2", "--test-episodes", "1", "--frames", "20",
               "--image-size", "24", "32", timeout=300)
    assert made.returncode == 0, made.stderr[-3000:]
    code = ("import sys; import nomad_jax; import tensorflow_datasets as tfds\n"
            "from nomad_jax.data.registry import resolve\n"
            "spec = resolve(sys.argv[1]); b = tfds.builder_from_directory(spec.path)\n"
            "print(spec.name, spec.metric_waypoint_spacing > 0, b.info.splits['train'].num_examples, "
            "sorted(b.info.splits))")
    out = run(env, "-c", code, out, timeout=300)
    assert out.returncode == 0, out.stderr[-3000:]
    name, spaced, episodes, splits = out.stdout.split(maxsplit=3)
    assert (name, spaced, episodes, splits.strip()) == ("minisim", "True", "2", "['test', 'train']"), out.stdout


@pytest.mark.parametrize("workdir, says", [("s3://bucket/run", "s3:// is not a storage this supports"),
                                           ("gs:/bucket/run", "gs:// is not a storage this supports")])
def test_a_url_no_layer_supports_is_refused_and_nothing_local_is_made(workdir, says, tmp_path, capsys):
    from nomad_jax.train import main

    cwd = os.getcwd()
    os.chdir(tmp_path)
    try:
        assert main(["--config", "tiny", "--workdir", workdir]) == 2
    finally:
        os.chdir(cwd)
    assert says.split(" is")[0].rstrip("/") in capsys.readouterr().err
    assert not any(tmp_path.iterdir())
