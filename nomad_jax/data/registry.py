"""The dataset registry (the packaged `nomad_jax/data/datasets.json`, or the file `$NOMAD_DATA_REGISTRY`
names: `data.tables`) and name / path resolution."""

from __future__ import annotations

import dataclasses
import json
import math
import os
from pathlib import Path

from nomad_jax.camera import CAMERA
from nomad_jax.data.tables import DATA_DIR_ENV, cache_home, data_home, registry_file
from nomad_jax.paths import as_path, check_reachable, is_remote

CONVERSION_FILE = "nomad_conversion.json"  # written beside dataset_info.json by our converters


@dataclasses.dataclass(frozen=True)
class DatasetSpec:
    name: str
    path: str
    metric_waypoint_spacing: float
    end_slack: int = 0
    frame_period_s: float = 0.25  # seconds between consecutive frames (4 Hz data; a converter measures it)
    format: str = "rlds"
    image_key: str = "observation/image"
    position_key: str = "observation/position"
    yaw_key: str = "observation/yaw"
    splits: tuple[tuple[str, str], ...] = (("train", "train"), ("test", "test"))

    def __post_init__(self):
        v = self.metric_waypoint_spacing
        if not (isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) and v > 0):
            raise ValueError(f"dataset {self.name!r}: metric_waypoint_spacing must be a finite number of metres > 0, "
                             f"got {v!r} (its registry entry in {registry_file()} or its {CONVERSION_FILE})")
        p = self.frame_period_s
        if not (isinstance(p, (int, float)) and not isinstance(p, bool) and math.isfinite(p) and p > 0):
            raise ValueError(f"dataset {self.name!r}: frame_period_s must be a finite number of seconds > 0, got {p!r}")
        if not (isinstance(self.end_slack, int) and not isinstance(self.end_slack, bool) and self.end_slack >= 0):
            raise ValueError(f"dataset {self.name!r}: end_slack must be an integer >= 0, got {self.end_slack!r}")

    def split(self, name: str) -> str:
        """The TFDS split expression for 'train' / 'test' (or any expression passed through)."""
        return dict(self.splits).get(name, name)


def load_registry(path: Path | None = None) -> dict[str, dict]:
    """Entries by name (of `path`, default `data.tables.registry_file()`); a relative `path` is relative to
    the registry file, not to the current directory."""
    path, out = registry_file() if path is None else path, {}
    try:
        entries = json.loads(Path(path).read_text())
        assert isinstance(entries, dict)
    except OSError as e:
        raise ValueError(f"the dataset registry {path} cannot be read ({e.strerror or e})") from None
    except (ValueError, AssertionError) as e:
        raise ValueError(f"the dataset registry {path} is not a JSON object of entries ({e or 'not an object'})") from None
    for k, v in entries.items():
        if k.startswith("_"):
            continue
        if not isinstance(v, dict) or not isinstance(v.get("path", ""), str):
            raise ValueError(f"the dataset registry {path}: entry {k!r} must be an object with a string path")
        p = v.get("path")
        if p and "://" not in p and not Path(p).is_absolute():
            v = {**v, "path": str((Path(path).resolve().parent / p).resolve())}
        out[k] = v
    return out


def _is_tfds_dir(path: str) -> bool:
    if is_remote(path):
        check_reachable(path, "dataset")
    return (as_path(path, "--data") / "dataset_info.json").is_file()


def _spec(name: str, path: str, entry: dict) -> DatasetSpec:
    fields = {f.name for f in dataclasses.fields(DatasetSpec)}
    kw = {k: v for k, v in entry.items() if k in fields and k not in ("name", "path")}
    if "splits" in kw:
        kw["splits"] = tuple(sorted(kw["splits"].items()))
    return DatasetSpec(name=name, path=path, **kw)


def locate(name: str, entry: dict) -> tuple[str | None, list[str]]:
    """(where the registry entry `name` is found, or None; the places looked in, in order):
    `$NOMAD_DATA_DIR/<name>` when it is set, the entry's own `path`, the user cache's `<name>`."""
    looked = [str(as_path(data_home(), "$" + DATA_DIR_ENV) / name)] if os.environ.get(DATA_DIR_ENV) else []
    looked += [entry["path"]] if entry.get("path") else []
    looked += [p for p in (str(Path(cache_home()) / name),) if p not in looked]
    return next((p for p in looked if _is_tfds_dir(p)), None), looked


def generation_path(name: str, entry: dict) -> str:
    """Where a dataset generated on first use (a simulator entry) is written: `$NOMAD_DATA_DIR/<name>`
    when it is set, else the entry's own `path`, else the user cache (`data.tables.data_home`)."""
    if os.environ.get(DATA_DIR_ENV) or not entry.get("path"):
        return str(as_path(data_home(), "$" + DATA_DIR_ENV) / name)
    return entry["path"]


def resolve(name_or_path: str) -> DatasetSpec:
    """A registry name (located at $NOMAD_DATA_DIR/<name>, else its registered path) or a TFDS directory.

    A directory written by our converters carries its own spacing in `nomad_conversion.json`; any other
    directory must be named like a registry entry (its dataset_info name) to get its spacing.
    """
    reg = load_registry()
    if name_or_path in reg:
        entry = reg[name_or_path]
        path, looked = locate(name_or_path, entry)
        if path is None:
            raise FileNotFoundError(
                f"dataset {name_or_path!r} is registered but not found (looked in {', '.join(looked)}); convert it "
                "with `python -m nomad_jax.data.convert` into $NOMAD_DATA_DIR/<name>, or pass --data PATH")
        return _spec(name_or_path, path, _with_conversion_meta(path, entry, name_or_path))
    if _is_tfds_dir(name_or_path):
        conv = read_conversion(name_or_path)
        if conv is not None:
            name = conv["dataset_name"]
            return _spec(name, str(name_or_path), _with_conversion_meta(name_or_path, reg.get(name, {}), name))
        info = json.loads((as_path(name_or_path) / "dataset_info.json").read_text())
        if info.get("name") in reg:
            return _spec(info["name"], str(name_or_path), reg[info["name"]])
        raise ValueError(f"{name_or_path}: dataset {info.get('name')!r} is not in the registry "
                         f"({registry_file()}); add an entry with its metric_waypoint_spacing")
    raise ValueError(f"unknown dataset {name_or_path!r}: not a registry name ({', '.join(sorted(reg))}) "
                     "and not a TFDS dataset directory (no dataset_info.json)")


def read_conversion(path) -> dict | None:
    """The `nomad_conversion.json` of the dataset directory `path` (None where there is none), refused in
    one line naming the file when it is not the JSON object our converters write, with a `dataset_name`
    and a `metric_waypoint_spacing` (a cut copy, a hand edit)."""
    conv = as_path(path) / CONVERSION_FILE
    if not conv.is_file():
        return None
    try:
        meta = json.loads(conv.read_text())
        assert isinstance(meta, dict)
    except (ValueError, AssertionError, UnicodeDecodeError):
        raise ValueError(f"{conv} is damaged (not the JSON object the converters write): convert the dataset "
                         "again, or remove the file and register the dataset by name") from None
    missing = [k for k in ("dataset_name", "metric_waypoint_spacing") if k not in meta]
    if missing:
        raise ValueError(f"{conv} lacks {', '.join(missing)}: convert the dataset again")
    return meta


def check_camera(name: str, path: str | Path) -> None:
    """Refuse a simulator dataset (`"format": "sim"`) that another camera rendered, or one from before
    cameras were recorded: its views would not be the ones the simulator's benchmarks show a policy.

    `sim.collect` records `CAMERA.record()` in the dataset's `nomad_conversion.json`.
    """
    camera = CAMERA.record()
    meta = read_conversion(path)
    rendered = meta.get("camera") if meta is not None else None
    if rendered != camera:
        raise ValueError(f"dataset {name!r} at {path} was rendered with camera {rendered} (None: before cameras "
                         f"were recorded), the simulator's is now {camera}: move it away, and it is generated "
                         "again on first use")


def _with_conversion_meta(path: str, entry: dict, name: str) -> dict:
    """Our converters measure the spacing and record the end slack: they win over registry defaults."""
    if entry.get("format") == "sim":
        check_camera(name, path)
    meta = read_conversion(path)
    if meta is None:
        return entry
    return {**entry, "metric_waypoint_spacing": meta["metric_waypoint_spacing"],
            "end_slack": meta.get("end_slack", entry.get("end_slack", 0)),
            **({"frame_period_s": meta["frame_period_s"]} if "frame_period_s" in meta else {})}
