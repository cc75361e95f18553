"""Reading datasets in the GNM processed layout: `<traj>/0.jpg ... N-1.jpg` + `traj_data.pkl`."""

from __future__ import annotations

import io
import pickle
from pathlib import Path

import numpy as np

from nomad_jax.data.preprocess import decode_jpeg
from nomad_jax.paths import read_regular

MAX_POSES_BYTES = 1 << 30  # a traj_data.pkl: poses of ~10^7 frames


class TrajectoryError(ValueError):
    """One trajectory cannot be used; the message says why."""


# What a traj_data.pkl may reference: NumPy arrays and scalars (either NumPy's module layout), ordered
# dicts and the bytes helper of protocol 2. Dicts, lists, strings and numbers need no global.
_SAFE_GLOBALS = {(m, n) for m in ("numpy.core.multiarray", "numpy._core.multiarray") for n in ("_reconstruct", "scalar")}
_SAFE_GLOBALS |= {("numpy.core.numeric", "_frombuffer"), ("numpy._core.numeric", "_frombuffer"), ("numpy", "ndarray"),
                  ("numpy", "dtype"), ("collections", "OrderedDict"), ("_codecs", "encode")}


class _DataUnpickler(pickle.Unpickler):
    """Unpickles plain data only: any other global (a class, `os.system`, ...) is refused, so a
    dataset file cannot run code."""

    def find_class(self, module, name):
        if (module, name) in _SAFE_GLOBALS:
            return super().find_class(module, name)
        raise pickle.UnpicklingError(f"refused pickle: it references {module}.{name} (only NumPy arrays, "
                                     "dicts, lists and numbers are read)")


def list_trajectories(root: str | Path) -> list[str]:
    """Every sub-directory holding a `traj_data.pkl`, sorted by name."""
    root = Path(root)
    if not root.is_dir():
        raise FileNotFoundError(f"GNM dataset directory not found: {root}")
    return sorted(p.parent.name for p in root.glob("*/traj_data.pkl"))


def split_trajectories(names: list[str], seed: int, train_fraction: float = 0.8) -> dict[str, list[str]]:
    """Reproducible version of the reference's `data_split.py` (which shuffles without a seed)."""
    order = np.random.default_rng(seed).permutation(len(names))
    shuffled = [names[i] for i in order]
    n_train = int(train_fraction * len(names))
    return {"train": sorted(shuffled[:n_train]), "test": sorted(shuffled[n_train:])}


def read_trajectory(traj_dir: str | Path, verify_frames: bool = True) -> dict:
    """{jpegs: [bytes], position (N, 2) float64, yaw (N,) float64}; with `verify_frames` every frame is
    decoded once to check it.

    Raises TrajectoryError naming the problem: unreadable pickle, missing keys, NaN / Inf pose, shape or
    length mismatch between frames and poses, missing or corrupt frame.
    """
    traj_dir = Path(traj_dir)
    try:
        data = _DataUnpickler(io.BytesIO(read_regular(traj_dir / "traj_data.pkl", MAX_POSES_BYTES))).load()
    except ValueError as e:  # not a regular file, or too large
        raise TrajectoryError(f"traj_data.pkl: {e}") from None
    except pickle.UnpicklingError as e:
        raise TrajectoryError(f"traj_data.pkl: {e}") from e
    except Exception as e:
        raise TrajectoryError(f"unreadable traj_data.pkl ({type(e).__name__}: {e})") from e
    if not isinstance(data, dict) or "position" not in data or "yaw" not in data:
        raise TrajectoryError("traj_data.pkl lacks 'position' or 'yaw'")
    try:
        pos, yaw = np.asarray(data["position"], np.float64), np.asarray(data["yaw"], np.float64)
    except (TypeError, ValueError) as e:  # ragged rows, strings
        raise TrajectoryError(f"position / yaw are not numeric arrays ({e})") from None
    if yaw.ndim == 2 and yaw.shape[1] == 1:
        yaw = yaw[:, 0]
    if pos.ndim != 2 or pos.shape[1] < 2 or yaw.ndim != 1 or len(yaw) != len(pos):
        raise TrajectoryError(f"pose shapes position {pos.shape} / yaw {np.shape(data['yaw'])} do not match")
    pos = pos[:, :2]
    if len(pos) == 0:
        raise TrajectoryError("no frames (0 poses)")
    if not (np.isfinite(pos).all() and np.isfinite(yaw).all()):
        raise TrajectoryError("NaN or Inf in position / yaw")
    numbered = [p.stem for p in traj_dir.glob("*.jpg") if p.stem.isascii() and p.stem.isdigit()]
    padded = sorted(n for n in numbered if n != str(int(n)))
    if padded:
        raise TrajectoryError(f"frames must be named 0.jpg ... {len(pos) - 1}.jpg, without zero padding "
                              f"(found {padded[0]}.jpg)")
    frames = sorted(int(n) for n in numbered)
    if frames != list(range(len(pos))):
        missing = sorted(set(range(len(pos))) - set(frames))
        extra = sorted(set(frames) - set(range(len(pos))))
        raise TrajectoryError(f"{len(pos)} poses but frames do not match: missing {missing[:5]}"
                              f"{'...' if len(missing) > 5 else ''}, extra {extra[:5]}")
    jpegs = []
    for i in range(len(pos)):
        try:
            b = read_regular(traj_dir / f"{i}.jpg")
            if verify_frames:
                decode_jpeg(b)
        except ValueError as e:
            raise TrajectoryError(f"frame {i}.jpg: {e}") from e
        jpegs.append(b)
    return {"jpegs": jpegs, "position": pos, "yaw": yaw}
