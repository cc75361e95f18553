"""One writer per run directory: `train` holds WORKDIR/run.lock while it runs (in a multi-host job, the
coordinator holds it on the shared directory).

The lock file names its holder (host, pid, start time) and a heartbeat the holder renews every
`BEAT_S` seconds. A second process is refused at once, naming the holder. A lock is stale, and is taken
over with a warning, when its heartbeat is older than `STALE_S` (a holder preempted or killed, on any
host; a live holder renews it, so a pid reused by an unrelated process does not keep it), when its
holder ran on this host and its process is gone, or when its heartbeat is no time at all (missing, not
a number, not finite, or further ahead of this clock than `STALE_S`).
"""

from __future__ import annotations

import json
import logging
import math
import os
import socket
import threading
import time

from nomad_jax.paths import as_path, is_remote
from nomad_jax.staging import pid_alive

LOCK_FILE = "run.lock"
BEAT_S = 60.0
STALE_S = 600.0

log = logging.getLogger(__name__)


class WorkdirInUse(ValueError):
    """Another live process holds the run directory."""


def _describe(h: dict) -> str:
    return f"pid {h.get('pid')} on {h.get('host')} (started {h.get('started')}, last heartbeat {h.get('beat')})"


class RunLock:
    def __init__(self, workdir, stale_s: float = STALE_S, beat_s: float = BEAT_S):
        self.workdir, self.path = workdir, as_path(workdir) / LOCK_FILE
        self.stale_s, self.beat_s = stale_s, beat_s
        self.me = {"host": socket.gethostname(), "pid": os.getpid(),
                   "started": time.strftime("%Y-%m-%d %H:%M:%S %Z")}
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def holder(self) -> dict | None:
        """The lock file's contents, or None where there is none (an unreadable one counts as stale)."""
        try:
            h = json.loads(self.path.read_text())
        except FileNotFoundError:
            return None
        except (OSError, ValueError):
            return {"unreadable": True}
        return h if isinstance(h, dict) else {"unreadable": True}

    def stale(self, h: dict) -> bool:
        if h.get("unreadable"):
            return True
        beat = h.get("beat_unix")
        if isinstance(beat, bool) or not isinstance(beat, (int, float)) or not math.isfinite(beat):
            return True
        age = time.time() - beat
        if age > self.stale_s or age < -self.stale_s:
            return True
        if h.get("host") == self.me["host"] and isinstance(h.get("pid"), int):
            return not pid_alive(h["pid"])
        return False

    def _write(self) -> None:
        body = json.dumps({**self.me, "beat": time.strftime("%Y-%m-%d %H:%M:%S %Z"), "beat_unix": time.time()})
        if is_remote(self.path):
            self.path.write_text(body)
            return
        tmp = self.path.with_name(f".{LOCK_FILE}.{os.getpid()}")
        tmp.write_text(body)
        os.replace(tmp, self.path)

    def _other_holder(self) -> dict | None:
        """The lock file's holder if it is another process (live or stale), else None; raises
        `WorkdirInUse` naming a live one."""
        h = self.holder()
        if h is None or (h.get("host"), h.get("pid")) == (self.me["host"], self.me["pid"]):
            return None
        if not self.stale(h):
            raise WorkdirInUse(f"--workdir {self.workdir} is in use by {_describe(h)}; wait for it to finish or "
                               f"stop it (a holder that is gone is taken over {self.stale_s:.0f} s after its "
                               "last heartbeat)")
        return h

    def check(self) -> None:
        """Raises `WorkdirInUse` naming the live holder, if another process holds the lock; reads only, so a
        start refuses a run directory in use before it does any work (generating data, statistics)."""
        self._other_holder()

    def acquire(self) -> "RunLock":
        """Takes the lock, or raises `WorkdirInUse` naming the live holder."""
        root = as_path(self.workdir)
        self.created = not root.exists()  # a start that fails leaves no workdir it made
        root.mkdir(parents=True, exist_ok=True)
        if self.path.is_dir():
            raise ValueError(f"--workdir {self.workdir}: {self.path} is a directory, not the lock file this writes; "
                             "remove it")
        stale = self._other_holder()
        if stale is not None:
            log.warning("taking over the stale lock of %s on %s", self.workdir,
                        "an unreadable lock file" if stale.get("unreadable") else _describe(stale))
        self._write()
        time.sleep(0.05)  # another taker's write lands first or after: whoever the file names holds it
        now = self.holder() or {}
        if (now.get("host"), now.get("pid")) != (self.me["host"], self.me["pid"]):
            raise WorkdirInUse(f"--workdir {self.workdir} was just taken by {_describe(now)}")
        self._thread = threading.Thread(target=self._beat, name="run-lock-heartbeat", daemon=True)
        self._thread.start()
        return self

    def _beat(self) -> None:
        while not self._stop.wait(self.beat_s):
            try:
                self._write()
            except OSError as e:  # a full or unreachable disk: the run goes on, the lock may go stale
                log.warning("could not renew %s: %s", self.path, e)

    def release(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5)
        h = self.holder()
        if h and (h.get("host"), h.get("pid")) == (self.me["host"], self.me["pid"]):
            self.path.unlink()
            root = as_path(self.workdir)
            if getattr(self, "created", False) and not is_remote(root) and not any(root.iterdir()):
                root.rmdir()

    def __enter__(self) -> "RunLock":
        return self.acquire()

    def __exit__(self, *exc) -> None:
        self.release()
