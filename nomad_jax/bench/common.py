"""Helpers shared by the benchmarks."""

from __future__ import annotations

import json
import os
import platform
import resource
import sys


def peak_rss_mb() -> float:
    """Peak resident memory of this process so far (Linux reports KiB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def machine() -> dict:
    return {"cpu_count": os.cpu_count(), "platform": platform.platform(), "python": sys.version.split()[0]}


def emit(result: dict) -> None:
    print(json.dumps(result, indent=2))
