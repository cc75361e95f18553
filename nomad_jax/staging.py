"""Staging directories: where a writer builds a directory before it becomes OUT in one rename.

A staging directory is made fresh by `tempfile.mkdtemp` beside OUT (`.OUT.xxxxxxxx`), so it is never a
name a user could hold, and it carries a marker naming its writer (host, pid, start time). Only a
directory with that marker, of a writer of the same OUT on this host whose process is gone, is ever
removed by another process (`sweep`: a killed run's leftovers, cleaned by the next run of the same
command). Nothing else beside OUT is touched.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import socket
import tempfile
import time
from pathlib import Path

from nomad_jax.paths import absolute, as_path, is_remote

MARKER = ".nomad_staging.json"

log = logging.getLogger(__name__)


def pid_alive(pid: int) -> bool:
    """Whether process `pid` exists on this host."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # exists, another user's
        return True
    return True


def owner(directory: Path) -> dict | None:
    """The marker of a staging directory, or None for any other directory."""
    try:
        info = json.loads((Path(directory) / MARKER).read_text())
    except (OSError, ValueError):
        return None
    return info if isinstance(info, dict) and {"host", "pid"} <= set(info) else None


def sweep(out: Path) -> list[Path]:
    """Removes the staging directories of `out` left by writers on this host that are no longer running;
    returns them."""
    out, gone = Path(out), []
    if not out.parent.is_dir():
        return gone
    for d in out.parent.glob(f".{out.name}.*"):
        info = owner(d) if d.is_dir() and not d.is_symlink() else None
        if info and info["host"] == socket.gethostname() and info.get("out") == str(out) \
                and not pid_alive(int(info["pid"])):
            log.warning("removing %s, the staging directory of a writer of %s that stopped (pid %s, started %s)",
                        d, out, info["pid"], info.get("started"))
            shutil.rmtree(d, ignore_errors=True)
            gone.append(d)
    return gone


def new(out: Path, local_only: bool = False) -> Path:
    """A fresh staging directory for `out`, owned by this process: beside `out` (so publishing it is one
    rename), or with `local_only` (an object-storage OUT) in the system's temporary directory."""
    out = Path(out) if not local_only else out
    if not local_only:
        out.parent.mkdir(parents=True, exist_ok=True)
        sweep(out)
    d = Path(tempfile.mkdtemp(prefix=f".{Path(str(out)).name}.", dir=None if local_only else out.parent))
    (d / MARKER).write_text(json.dumps({"host": socket.gethostname(), "pid": os.getpid(), "out": str(out),
                                        "started": time.strftime("%Y-%m-%d %H:%M:%S")}))
    return d


def umask() -> int:
    """The process's file-mode creation mask (read without changing it where Linux says it)."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except OSError:
        pass
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def as_umask_says(root: Path) -> None:
    """Gives `root` and everything in it the modes a plain `mkdir` / `open` would under the umask
    (`mkdtemp` makes 0700 and some writers 0600 files), so other users (a ROS service account, a
    container) can read what was published. Links are left alone."""
    mask = umask()
    dirs, files = 0o777 & ~mask, 0o666 & ~mask
    for path in [root, *root.rglob("*")]:
        if path.is_symlink():
            continue
        mode = dirs if path.is_dir() else files | (path.stat().st_mode & 0o111 & ~mask)
        os.chmod(path, mode)


def publish(stage: Path, out: Path, built: Path | None = None) -> Path:
    """Moves `built` (default: the staging directory itself, its marker removed) into place as `out`,
    with the modes the umask gives (`as_umask_says`), replacing what is there (the caller checked it
    may), and removes what is left of the staging."""
    stage, out = Path(stage), Path(out)
    built = stage if built is None else Path(built)
    (stage / MARKER).unlink(missing_ok=True)
    as_umask_says(built)
    if out.is_dir() and not out.is_symlink():
        shutil.rmtree(out)
    elif out.exists() or out.is_symlink():
        out.unlink()
    built.rename(out)
    if built != stage:
        shutil.rmtree(stage, ignore_errors=True)
    return out


# -- where a command may write: never into, around or onto what it reads --------------------------------
def _inside(a, b) -> bool:
    """Whether a is b or lies inside it (both resolved local paths, or both URLs)."""
    a, b = str(a).rstrip("/"), str(b).rstrip("/")
    return a == b or a.startswith(b + "/")


def _real(path):
    """`path` with its links resolved (a URL as it is)."""
    return path if is_remote(path) else Path(os.path.realpath(absolute(path)))


def read_places(src) -> list:
    """Where reading the input `src` goes: its resolved path and, for a local directory, the resolved
    target of every link inside it (a trajectory or a frame linked in from elsewhere)."""
    real = _real(as_path(src))
    places = [real]
    if not is_remote(real) and real.is_dir():
        for root, dirs, files in os.walk(real):
            for name in dirs + files:
                p = os.path.join(root, name)
                if os.path.islink(p):
                    places.append(Path(os.path.realpath(p)))
    return places


def check_apart(out, *, flag: str, inputs: tuple, inputs_inside_ok: bool = False) -> None:
    """Refuses (one line naming `flag`) a directory `out` that is, contains or lies inside anything read
    from `inputs`: an input, or what a link inside one leads to (`read_places`). `inputs_inside_ok`: an
    input inside `out` is allowed (a run's workdir holding data the run made, beside what it writes)."""
    real = _real(absolute(out, flag))
    for src in inputs:
        if src is None:
            continue
        for place in read_places(src):
            if _inside(real, place) or (_inside(place, real) and not (inputs_inside_ok and place != real)):
                via = "" if place == _real(as_path(src)) else f" (a link inside it leads to {place})"
                raise ValueError(f"{flag} {out} overlaps the input {src}{via}; choose an output outside every input")


def check_output(out, *, flag: str, inputs: tuple = (), overwrite: bool = False):
    """The absolute output directory `out` of a command (local, or gs://), refused (one line naming
    `flag`) when it is a file or a link, when it is non-empty and `overwrite` is off, or when it is,
    contains or lies inside anything it reads: one of `inputs`, or what a link inside one leads to
    (`read_places`), so no output can delete or overwrite what it reads."""
    path = absolute(out, flag)
    if not is_remote(path) and os.path.islink(path):
        raise ValueError(f"{flag} {out} is a symbolic link (to {os.path.realpath(path)}); give the directory "
                         "itself, which is replaced whole")
    check_apart(out, flag=flag, inputs=inputs)
    if path.exists() and not path.is_dir():
        raise ValueError(f"{flag} {out} is a file, not a directory")
    if path.is_dir() and any(path.iterdir()) and not overwrite:
        raise FileExistsError(f"{flag} {out} is not empty; pass --overwrite to replace it or choose another")
    return path
