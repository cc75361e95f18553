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
