"""Paths of run, model, export and dataset directories: local ones as `pathlib.Path`, unchanged, and object
storage (`gs://bucket/...`) through `etils.epath`, the layer orbax, TFDS and big_vision use.

One gs:// layer for every file a run touches: epath over gcsfs (`EPATH_USE_TF=false`), so the metadata,
configs and metrics of a run, orbax's directories and TFDS's dataset_info go the same way; orbax writes its
arrays through tensorstore, TensorBoard through google-cloud-storage, and tf.data reads TFRecords through
TensorFlow's own GCS filesystem. `STORAGE_EMULATOR_HOST` (the standard variable) points all of them that
can be pointed at an emulator (`use_storage_emulator`; docs/scaling.md, "Object storage").

A URL of any other scheme, or a mangled one (`gs:/b`, what `pathlib.Path("gs://b")` makes of it), is
refused: nothing may become a local directory named `gs:` by accident.
"""

from __future__ import annotations

import functools
import os
import pathlib
import re

SCHEMES = ("gs",)
_URL = re.compile(r"^([A-Za-z][A-Za-z0-9+.\-]*):/")


def is_remote(path) -> bool:
    """Whether `path` names object storage (gs://)."""
    return os.fspath(path).startswith(tuple(f"{s}://" for s in SCHEMES))


def as_path(path, flag: str = "path"):
    """`path` as a local `pathlib.Path`, or an `epath.Path` for gs://; a one-line error naming `flag` for
    any other URL. Accepts what it returns."""
    if not isinstance(path, (str, os.PathLike)):
        raise ValueError(f"{flag} {path!r}: expected a path")
    text = os.fspath(path)
    if is_remote(text):
        from etils import epath

        check_bucket(text, flag)
        return path if isinstance(path, epath.Path) else epath.Path(text)
    m = _URL.match(text)
    if m and len(m.group(1)) > 1:  # "C:/..." is a Windows drive, not a URL
        raise ValueError(f"{flag} {text}: {m.group(1)}:// is not a storage this supports (local paths and "
                         f"{', '.join(s + '://' for s in SCHEMES)} are)")
    return pathlib.Path(text)


def absolute(path, flag: str = "path"):
    """The absolute form of a local path; an object-storage URL is absolute already, and its storage is
    checked to be reachable (`check_reachable`)."""
    p = as_path(path, flag)
    if is_remote(p):
        check_reachable(os.fspath(p), flag)
        return p
    return p.absolute()


_BUCKET = re.compile(r"^[a-z0-9][a-z0-9_.\-]*[a-z0-9]$")


def check_bucket(url: str, flag: str = "path") -> None:
    """Refuses a gs:// URL whose bucket name breaks Cloud Storage's naming rules (3-63 characters, or up to
    222 in dot-separated parts of at most 63; lowercase letters, digits, '-', '_' and '.'; a letter or
    digit at both ends; not an IP address; not starting with 'goog'), in one line naming `flag`."""
    bucket = url.split("://", 1)[1].split("/", 1)[0]
    parts = bucket.split(".")
    ok = (bool(_BUCKET.match(bucket)) and 3 <= len(bucket) <= (222 if len(parts) > 1 else 63)
          and all(0 < len(x) <= 63 for x in parts) and not bucket.startswith("goog") and ".." not in bucket
          and not re.fullmatch(r"\d+\.\d+\.\d+\.\d+", bucket))
    if not ok:
        raise ValueError(f"{flag} {url}: {bucket!r} is not a Cloud Storage bucket name (3-63 lowercase letters, "
                         "digits, '-', '_' or '.', starting and ending with a letter or digit)")


@functools.lru_cache(maxsize=None)
def _reach(host: str, port: int) -> str | None:
    import socket

    try:
        socket.create_connection((host, port), timeout=REACH_TIMEOUT_S).close()
        return None
    except OSError as e:
        return f"storage host {host}:{port} cannot be reached ({e.strerror or type(e).__name__})"


REACH_TIMEOUT_S = 5.0


def check_reachable(url: str, flag: str = "path") -> None:
    """Refuses, within seconds, a gs:// URL whose storage (Cloud Storage, or the emulator
    `STORAGE_EMULATOR_HOST` names) cannot be reached from here, in one line naming the URL, instead of
    its clients' minute of retries and page of tracebacks. One connection per host and process."""
    emulator = os.environ.get("STORAGE_EMULATOR_HOST")
    if emulator:
        hostport = emulator.split("://", 1)[-1].split("/", 1)[0]
        host, _, port = hostport.rpartition(":") if ":" in hostport else (hostport, "", "80")
        why = _reach(host or hostport, int(port or 80))
    else:
        why = _reach("storage.googleapis.com", 443)
    if why:
        raise ValueError(f"{flag} {url}: the {why}; check the network (or STORAGE_EMULATOR_HOST)")


def check_writable(path, what: str) -> None:
    """Refuses a local directory that cannot be written or created (the nearest existing ancestor is not a
    writable directory), naming `what` (a flag or a dataset), before any work; object storage is left to
    its own permissions."""
    if is_remote(path):
        return
    p = pathlib.Path(os.path.abspath(path))
    while not p.exists() and p != p.parent:
        p = p.parent
    if not p.is_dir() or not os.access(p, os.W_OK | os.X_OK):
        raise ValueError(f"{what} {path} cannot be written: {p} is not a writable directory")


def use_storage_emulator() -> None:
    """With `STORAGE_EMULATOR_HOST` set (http://host:port of a GCS emulator), the settings that point each
    gs:// client at it: tensorstore (orbax's arrays) takes its own URL variable and a test token, gcsfs
    needs no credentials and no storage-control API (which emulators lack; it waits a minute for it
    otherwise). google-cloud-storage (TensorBoard) reads the variable itself. TensorFlow's filesystem
    honours no such setting (checked with tensorflow 2.22): tf.data's TFRecord reads still go to GCS.
    Always: epath's gs:// backend is gcsfs, not TensorFlow's, so one layer serves every file of a run.
    Settings the user made win."""
    os.environ.setdefault("EPATH_USE_TF", "false")
    host = os.environ.get("STORAGE_EMULATOR_HOST")
    if not host:
        return
    url = host if "://" in host else f"http://{host}"
    os.environ.setdefault("TENSORSTORE_GCS_HTTP_URL", url)
    os.environ.setdefault("GOOGLE_AUTH_TOKEN_FOR_TESTING", "emulator")
    os.environ.setdefault("FSSPEC_GCS_TOKEN", "anon")
    os.environ.setdefault("GCSFS_EXPERIMENTAL_ZB_HNS_SUPPORT", "false")


def upload_tree(local, remote, last: tuple[str, ...] = ()) -> None:
    """Copies the files below the local directory `local` to `remote` (an object-storage prefix); the
    files named in `last` after all others (a reader's marker of a complete directory)."""
    local, remote = pathlib.Path(local), as_path(remote)
    files = sorted((f for f in local.rglob("*") if f.is_file()), key=lambda f: (f.name in last, str(f)))
    for f in files:
        (remote / f.relative_to(local).as_posix()).write_bytes(f.read_bytes())


MAX_FRAME_BYTES = 64 << 20  # a camera frame or a map image file: far above any real one (a 4K PNG is ~25 MB)


def not_regular(path) -> str | None:
    """None for a regular file (links followed), else what `path` is: "no such file", "a broken link",
    "a link loop", "a directory", "a FIFO", "a device" or "a socket"."""
    import errno
    import stat

    try:
        mode = os.stat(path).st_mode
    except OSError as e:
        if e.errno == errno.ELOOP:
            return "a link loop"
        return "a broken link" if os.path.islink(path) else "no such file"
    if stat.S_ISREG(mode):
        return None
    return ("a directory" if stat.S_ISDIR(mode) else "a FIFO" if stat.S_ISFIFO(mode) else
            "a device" if stat.S_ISCHR(mode) or stat.S_ISBLK(mode) else "a socket")


def read_regular(path, max_bytes: int = MAX_FRAME_BYTES) -> bytes:
    """The bytes of the local regular file `path` (links followed), at most `max_bytes` of them. A FIFO, a
    device (`/dev/zero`), a socket, a directory, a link loop or a larger file is refused (ValueError, one
    line naming it and what it is) instead of hanging or reading without bound."""
    kind = not_regular(path)
    if kind is not None:
        raise ValueError(f"{path}: {kind}, not a regular file")
    size = os.stat(path).st_size
    if size > max_bytes:
        raise ValueError(f"{path}: {size} bytes, over the {max_bytes} a file of this kind may have")
    with open(path, "rb") as f:
        data = f.read(max_bytes + 1)
    if len(data) > max_bytes:
        raise ValueError(f"{path}: grew past {max_bytes} bytes while being read")
    return data
