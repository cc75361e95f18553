"""Model artefacts on disk: a directory with `model.json` (config + normalisation + provenance) and an
orbax checkpoint of the parameters. What `python -m nomad_jax.convert` writes and what every consumer
(evaluation, runtime, export, fine-tuning) loads. Training workdirs are read through the same `load_model`.

    DIR/model.json   {"format": "nomad_jax.model/1", "model": ModelConfig, "normalization": {...}, "source": ...}
    DIR/params/      orbax StandardCheckpointer tree {"params": ...}
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

import numpy as np

from nomad_jax.config import ModelConfig

FORMAT = "nomad_jax.model/1"
MODEL_JSON = "model.json"


@dataclasses.dataclass(frozen=True)
class Normalization:
    """What turns model outputs into metres; travels with every checkpoint.

    `metric_waypoint_spacing` (m per dataset unit) of the training data; for a converted `nomad.pth`
    the reference deployment's MAX_V / RATE = 0.2 / 4 = 0.05 m. `context_spacing_s`: seconds between
    context frames during training (0.25 s for the 4 Hz GNM data).
    """

    metric_waypoint_spacing: float = 0.05
    waypoint_spacing: int = 1
    context_spacing_s: float = 0.25

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def save_model(directory: str | Path, config: ModelConfig, variables: dict, *,
               normalization: Normalization = Normalization(), source: str = "",
               overwrite: bool = False) -> Path:
    """Writes `variables` ({'params': ...}) and the config. Refuses a non-empty target unless `overwrite`."""
    import jax
    import orbax.checkpoint as ocp

    directory = Path(directory).absolute()
    if directory.exists() and any(directory.iterdir()) and not overwrite:
        raise FileExistsError(f"{directory} is not empty; pass overwrite=True (CLI: --overwrite) to replace it")
    directory.mkdir(parents=True, exist_ok=True)
    tree = {"params": jax.tree.map(np.asarray, variables["params"])}
    ckptr = ocp.StandardCheckpointer()
    ckptr.save(directory / "params", tree, force=overwrite)
    ckptr.wait_until_finished()
    meta = {"format": FORMAT, "model": config.to_dict(), "normalization": normalization.to_dict(),
            "source": source}
    (directory / MODEL_JSON).write_text(json.dumps(meta, indent=2))
    return directory


def read_format_json(directory: str | Path, name: str, fmt: str, kind: str) -> dict:
    """DIR/name parsed, refused unless its "format" is `fmt` (model dirs, exports)."""
    path = Path(directory) / name
    if not path.is_file():
        raise FileNotFoundError(f"{directory} is not a nomad_jax {kind}: no {name}")
    meta = json.loads(path.read_text())
    if meta.get("format") != fmt:
        raise ValueError(f"{path}: unsupported format {meta.get('format')!r}, expected {fmt!r}")
    return meta


def read_model_json(directory: str | Path) -> tuple[ModelConfig, Normalization, dict]:
    meta = read_format_json(directory, MODEL_JSON, FORMAT, "model directory")
    return ModelConfig.from_dict(meta["model"]), Normalization(**meta.get("normalization", {})), meta


def load_model(directory: str | Path, use_ema: bool = True) -> tuple[ModelConfig, dict, Normalization]:
    """Returns (config, {'params': numpy tree}, normalization) for a model directory or a training
    workdir (its latest checkpoint; the EMA weights unless `use_ema=False`)."""
    import jax
    import orbax.checkpoint as ocp

    directory = Path(directory).absolute()
    if not (directory / MODEL_JSON).is_file() and (directory / "checkpoints").is_dir():
        from nomad_jax.training.checkpoints import restore_numpy

        state, meta = restore_numpy(directory)
        config = ModelConfig.from_dict(meta["model"])
        params = state["ema_params" if use_ema else "params"]["params"]
        _check_shapes(config, params, directory)
        return config, {"params": params}, Normalization(**meta["normalization"])
    config, norm, _ = read_model_json(directory)
    tree = ocp.StandardCheckpointer().restore(directory / "params")
    params = jax.tree.map(np.asarray, tree["params"])
    _check_shapes(config, params, directory)
    return config, {"params": params}, norm


def _check_shapes(config: ModelConfig, params: dict, where: Path) -> None:
    import jax

    from nomad_jax.models.nomad import param_shapes

    want = param_shapes(config)["params"]
    want_s = {jax.tree_util.keystr(k): tuple(v.shape) for k, v in jax.tree_util.tree_leaves_with_path(want)}
    got_s = {jax.tree_util.keystr(k): tuple(v.shape) for k, v in jax.tree_util.tree_leaves_with_path(params)}
    bad = sorted(f"{k}: checkpoint {got_s.get(k)}, config {want_s.get(k)}"
                 for k in set(want_s) | set(got_s) if want_s.get(k) != got_s.get(k))
    if bad:
        raise ValueError(f"parameters in {where} do not match its model config:\n  " + "\n  ".join(bad))
