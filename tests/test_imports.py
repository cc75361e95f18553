"""The robot path and the model stack import without torch or tensorflow."""

import subprocess
import sys

import pytest

LIGHT = ["nomad_jax", "nomad_jax.models", "nomad_jax.convert", "nomad_jax.diffusion", "nomad_jax.actions",
         "nomad_jax.artifacts", "nomad_jax.data.rosbag"]


@pytest.mark.parametrize("module", LIGHT)
def test_imports_without_torch_or_tensorflow(module):
    code = (f"import sys, {module}; bad = [m for m in ('torch', 'tensorflow', 'rosbags') if m in sys.modules]; "
            "assert not bad, bad")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
