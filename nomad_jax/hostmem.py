"""Host memory the XLA compiler leaves behind.

Compiling the `nomad` train step on the CPU peaks at ~2.8 GB and frees most of it again, but glibc keeps
the freed heap in its arenas: the process stays at ~2.7 GB resident and the step's own buffers (~0.8 GB)
come on top, 3.7 GB at batch 32. Handing the freed heap back after the compile (`malloc_trim`) leaves
~1.3 GB, and the compile itself is then the peak (docs/performance.md).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import functools


@functools.lru_cache(maxsize=1)
def _libc():
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
    except OSError:
        return None
    return libc if hasattr(libc, "malloc_trim") else None


def release_freed_memory() -> bool:
    """Returns the heap freed so far to the OS (glibc's `malloc_trim(0)`). False where the C library has
    no such call (macOS, musl) or nothing could be released."""
    libc = _libc()
    return bool(libc is not None and libc.malloc_trim(0))
