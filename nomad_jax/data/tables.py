"""The tables that ship inside the package, each with an environment override, and where datasets that
are generated on first use go.

- `datasets.json`, the dataset registry: `$NOMAD_DATA_REGISTRY` names another file.
- `robots.json`, the robots' bag topics for `convert rosbag --robot`: `$NOMAD_ROBOTS` names another file.
- Generated datasets (the simulator's, made on first use) go to `$NOMAD_DATA_DIR/<name>`, else to the
  user cache, `$XDG_CACHE_HOME/nomad_jax/datasets/<name>` (`~/.cache/...` when unset): never into the
  repository or the installed package.

Read with `importlib.resources`, so any install (editable, wheel, zip) finds them.
"""

from __future__ import annotations

import importlib.resources
import os
from pathlib import Path

from nomad_jax.paths import not_regular

REGISTRY_ENV = "NOMAD_DATA_REGISTRY"
ROBOTS_ENV = "NOMAD_ROBOTS"
DATA_DIR_ENV = "NOMAD_DATA_DIR"


def table(name: str, env: str) -> Path:
    """The file `$env` names, or the packaged table `name`; a set variable that names no file is refused."""
    chosen = os.environ.get(env)
    if chosen:
        path = Path(chosen).expanduser()
        what = not_regular(path)
        if what is not None:
            raise ValueError(f"${env}={chosen}: {what}; it must name a JSON file like the packaged {name} "
                             f"({packaged(name)})")
        return path
    return packaged(name)


def packaged(name: str) -> Path:
    """The table `name` as installed with the package."""
    return Path(str(importlib.resources.files("nomad_jax.data").joinpath(name)))


def registry_file() -> Path:
    return table("datasets.json", REGISTRY_ENV)


def robots_file() -> Path:
    return table("robots.json", ROBOTS_ENV)


def cache_home() -> Path:
    """The user cache for generated datasets (XDG base directories)."""
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base).expanduser() / "nomad_jax" / "datasets"


def data_home() -> str:
    """Where datasets generated on first use go: `$NOMAD_DATA_DIR` (a local path or gs://...), else the
    user cache. A `$NOMAD_DATA_DIR` that is a file is refused."""
    chosen = os.environ.get(DATA_DIR_ENV)
    if chosen:
        if "://" not in chosen and Path(chosen).expanduser().is_file():
            raise ValueError(f"${DATA_DIR_ENV}={chosen} is a file; it must name a directory of datasets")
        return chosen if "://" in chosen else str(Path(chosen).expanduser())
    return str(cache_home())
