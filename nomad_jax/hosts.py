"""What kind of host this is, from the operating system alone (no JAX: read before any backend loads)."""

from __future__ import annotations

import glob
import os

GOOGLE_PCI_VENDOR = "0x1ae0"  # the PCI vendor of TPU chips, as a TPU VM lists them


def tpu_chips() -> int:
    """The TPU chips attached to this host (0 on any machine that is not a TPU VM)."""
    n = 0
    for path in glob.glob("/sys/bus/pci/devices/*/vendor"):
        try:
            with open(path) as f:
                n += f.read().strip() == GOOGLE_PCI_VENDOR
        except OSError:
            continue
    return n


def quiet_tpu_compiler_without_tpu() -> None:
    """With the TPU compiler installed (the `[tpu]` extra, for compiling slices without one), JAX tries a TPU
    backend at every start and libtpu, finding no TPU VM's settings, logs a page of errors before JAX falls
    back. On a host with no TPU chip these two settings say there is no slice to find, and it starts
    quietly; and as no process here can hold a chip, libtpu's one-process-per-host lock (/tmp/libtpu_lockfile)
    is lifted, so parallel jobs and test workers each compile for slices. A TPU VM is left as it is.
    Settings the user made win."""
    if tpu_chips() == 0:
        os.environ.setdefault("TPU_ACCELERATOR_TYPE", "v5litepod-1")
        os.environ.setdefault("TPU_WORKER_HOSTNAMES", "localhost")
        os.environ.setdefault("ALLOW_MULTIPLE_LIBTPU_LOAD", "1")


TRAINING_PYTHON = (3, 12)  # the floor of the `train` extra; the robot runtime's is 3.10 (pyproject.toml)


def require_training_python(what: str) -> None:
    """Refuses, in one line, to run `what` (JAX, the model, training) on a Python below the train extra's floor."""
    import sys

    if sys.version_info[:2] < TRAINING_PYTHON:
        floor = ".".join(map(str, TRAINING_PYTHON))
        raise ImportError(f"{what} needs Python {floor} or newer (this is {sys.version.split()[0]}); on a robot, "
                          "run an ONNX export with the robot install (docs/runtime.md)")


def has_jax() -> bool:
    """Whether JAX is installed here (the full install), without importing it: the robot install has none."""
    import importlib.util

    return importlib.util.find_spec("jax") is not None
