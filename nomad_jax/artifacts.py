"""Every directory nomad_jax writes, its layout and its readers, in one place.

Model directory (`python -m nomad_jax.convert`, fine-tuning input, evaluation, runtime, export):
    DIR/model.json    {"format": "nomad_jax.model/2", "model": ModelConfig, "normalization": {...},
                       "deployment": DeploymentConfig, "source": ...}
    DIR/digests.json  SHA-256 of every file, checked on load (`nomad_jax.digests`)
    DIR/params/       orbax StandardCheckpointer tree {"params": ...}
Run directory (`python -m nomad_jax.train --workdir`):
    WORKDIR/config.json         the TrainConfig, written once the run's state exists
    WORKDIR/metrics.jsonl       one object per logged step; WORKDIR/tensorboard/
    WORKDIR/checkpoints/<step>/state   TrainState (params, EMA params, optimizer state, step, RNG)
    WORKDIR/checkpoints/<step>/meta    JSON: format, train config, model config, normalisation, deployment,
                                       datasets
Export directory (`python -m nomad_jax.export`, ONNX or StableHLO):
    DIR/export.json   {"format": "nomad_jax.export/2", "model": ..., "normalization": ..., "deployment": ...,
                       "graphs": {...}, "check": {"passed": ...}}, next to the graph files it names,
                       and DIR/digests.json as a model directory's.
Format /1 (written before digests were recorded) is still read, its files unchecked, with a warning.
A file written without a "deployment" is driven with the reference's (`DEPLOYMENTS["reference"]`).

Imports neither JAX nor orbax at module level: the ONNX runtime path reads export directories with
NumPy alone.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import gc
import json
import logging
import warnings
from pathlib import Path
from typing import Any

import numpy as np

from nomad_jax.config import ModelConfig, Normalization
from nomad_jax.deployment import DEPLOYMENTS, DeploymentConfig
from nomad_jax.digests import FILE as DIGESTS
from nomad_jax.digests import record, unseal, verify
from nomad_jax.paths import absolute, as_path, is_remote

MODEL_FORMAT = "nomad_jax.model/2"
MODEL_JSON = "model.json"
RUN_FORMAT = "nomad_jax.train/2"  # /2: every checkpoint meta sealed (`digests.seal`); /1 metas may lack a seal
RUN_CONFIG = "config.json"
RUN_METRICS = "metrics.jsonl"
CHECKPOINTS = "checkpoints"
CHECKPOINT_ITEMS = ("state", "meta")
EXPORT_FORMAT = "nomad_jax.export/2"
EXPORT_JSON = "export.json"

log = logging.getLogger(__name__)


# -- the directories' formats ----------------------------------------------------------------------------
def read_format_json(directory: str | Path, name: str, fmt: str, kind: str) -> dict:
    """DIR/name parsed, refused unless its "format" is `fmt` (whose files are then checked against their
    digests) or the same format's version 1 (read with a warning: written before digests were recorded)."""
    path = as_path(directory) / name
    if not path.is_file():
        raise FileNotFoundError(f"{directory} is not a nomad_jax {kind}: no {name}")
    try:
        meta = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ValueError(f"{path} is not valid JSON ({e})") from e
    got = meta.get("format") if isinstance(meta, dict) else None
    legacy = fmt.rsplit("/", 1)[0] + "/1"
    if got == legacy and (as_path(directory) / DIGESTS).exists():
        raise ValueError(f"{path}: format {legacy} (written before digests were recorded), but the directory has "
                         f"{DIGESTS}: its format was changed after writing; write the directory again")
    if got == legacy:
        log.warning("%s was written before digests were recorded (format %s): its files are not checked; "
                    "write it again to have them checked", directory, legacy)
    elif got == fmt:
        verify(directory)
    else:
        raise ValueError(f"{path}: unsupported format {got!r}, expected {fmt!r}")
    check_configs(meta, path, strict=got == fmt)
    return meta


def check_configs(meta: dict, path, strict: bool) -> None:
    """Refuses a model, normalisation or deployment entry that is absent (`strict`: the current format),
    has a field missing or of the wrong type, or fails its config's rules, naming the file and the field.
    A format-1 file may lack fields added since; they are read as their defaults, with a warning."""
    for key, cls in (("model", ModelConfig), ("normalization", Normalization), ("deployment", DeploymentConfig)):
        if key not in meta:
            if strict or key == "model":
                raise ValueError(f"{path}: no {key!r} entry")
            continue
        cls.from_dict(meta[key], f"{path}: {key}", strict)
        missing = sorted(f.name for f in dataclasses.fields(cls) if f.name not in meta[key])
        if missing and not strict:
            log.warning("%s: %s lacks %s (written by an older version): read as the defaults", path, key, missing)


def _json(obj: Any) -> str:
    """Strict JSON: a NaN or infinity is an error here, never a non-standard token in a file."""
    return json.dumps(obj, indent=2, allow_nan=False)


# -- model directories --------------------------------------------------------------------------------
def is_model_dir(directory: str | Path) -> bool:
    return (as_path(directory) / MODEL_JSON).is_file()


def save_model(directory: str | Path, config: ModelConfig, variables: dict, *,
               normalization: Normalization = Normalization(), source: str = "",
               deployment: DeploymentConfig = DEPLOYMENTS["reference"], overwrite: bool = False) -> Path:
    """Writes `variables` ({'params': ...}) and the config. Refuses a non-empty target unless `overwrite`."""
    import jax
    import orbax.checkpoint as ocp

    from nomad_jax import staging

    directory = staging.check_output(directory, flag="--out", overwrite=overwrite)
    meta = _json({"format": MODEL_FORMAT, "model": config.to_dict(), "normalization": normalization.to_dict(),
                  "deployment": deployment.to_dict(), "source": source})
    tree = {"params": jax.tree.map(np.asarray, variables["params"])}
    ckptr = ocp.StandardCheckpointer()
    if is_remote(directory):  # model.json last: until it is there, the prefix is no model to any reader
        ckptr.save(directory / "params", tree, force=overwrite)
        ckptr.wait_until_finished()
        record(directory, pending={MODEL_JSON: meta.encode()})
        (directory / MODEL_JSON).write_text(meta)
        return directory
    stage = staging.new(directory)  # the model appears whole or not at all
    try:
        ckptr.save(stage / "params", tree)
        ckptr.wait_until_finished()
        (stage / MODEL_JSON).write_text(meta)
        record(stage)
        return staging.publish(stage, directory)
    finally:
        import shutil

        shutil.rmtree(stage, ignore_errors=True)


def read_model_json(directory: str | Path) -> tuple[ModelConfig, Normalization, dict]:
    meta = read_format_json(directory, MODEL_JSON, MODEL_FORMAT, "model directory")
    if "normalization" not in meta:
        log.warning("%s: no normalization (written by an older version): read as a converted nomad.pth's, "
                    "%s", directory, Normalization())
    return ModelConfig.from_dict(meta["model"]), Normalization.from_dict(meta.get("normalization", {})), meta


def load_model(directory: str | Path, use_ema: bool = True) -> tuple[ModelConfig, dict, Normalization]:
    """(config, {'params': numpy tree}, normalization) of a model directory or of a run directory (its
    latest checkpoint; the EMA weights unless `use_ema=False`)."""
    return _load_one(directory, use_ema)[:3]


def load_variants(directory: str | Path) -> dict[str, tuple[ModelConfig, dict, Normalization]]:
    """`load_model` of every set of weights `directory` holds, from one read: {'ema': ..., 'raw': ...} of a
    run directory's latest checkpoint, {'model': ...} of a model directory."""
    config, params, norm, _, _ = _load(directory, tuple(RUN_WEIGHTS))
    return {k: (config, {"params": v}, norm) for k, v in params.items()}


def load_deployable(directory: str | Path, use_ema: bool = True
                    ) -> tuple[ModelConfig, dict, Normalization, DeploymentConfig]:
    """`load_model`'s three and the deployment recorded with them, from one read (its files checked once)."""
    config, variables, norm, meta, where = _load_one(directory, use_ema)
    return config, variables, norm, read_deployment(directory, (meta, where))


RUN_WEIGHTS = {"ema": "ema_params", "raw": "params"}  # a run's sets of weights: the state's key of each


def _load_one(directory, use_ema: bool):
    """(config, {'params': params}, normalization, meta, where): `_load` of one set of weights."""
    config, params, norm, meta, where = _load(directory, ("ema",) if use_ema else ("raw",))
    return config, {"params": params.popitem()[1]}, norm, meta, where


def _load(directory, variants: tuple[str, ...]):
    """(config, {name: params}, normalization, meta, where the meta came from): the `variants` of a run
    directory's latest checkpoint (RUN_WEIGHTS), or {'model': params} of a model directory; each checked."""
    import jax
    import orbax.checkpoint as ocp

    directory = absolute(directory)
    if not is_model_dir(directory) and is_run_dir(directory):
        state, meta = restore_numpy(directory)
        config = ModelConfig.from_dict(meta["model"])
        params = {v: state[RUN_WEIGHTS[v]]["params"] for v in variants}
        norm = Normalization.from_dict(meta["normalization"])
        where = "the checkpoint's meta"
    else:
        config, norm, meta = read_model_json(directory)
        params = {"model": jax.tree.map(np.asarray, ocp.StandardCheckpointer().restore(directory / "params")["params"])}
        where = MODEL_JSON
    for tree in params.values():
        check_params(config, tree, directory)
    return config, params, norm, meta, where


def read_meta(directory: str | Path) -> tuple[dict, str]:
    """(the recorded meta, the file it came from) of a model directory, run directory (its latest
    checkpoint) or export: the configs, normalisation and deployment it carries."""
    if is_export(directory):
        return read_export(directory, allow_failed_check=True), EXPORT_JSON
    if not is_model_dir(directory) and is_run_dir(directory):
        return restore_numpy(directory, state=False)[1], "the checkpoint's meta"
    return read_model_json(directory)[2], MODEL_JSON


def read_deployment(directory: str | Path, meta: tuple[dict, str] | None = None) -> DeploymentConfig:
    """The deployment `directory` records (`meta`: its `read_meta`, where the caller has it already)."""
    meta, where = read_meta(directory) if meta is None else meta
    if "deployment" not in meta:
        log.warning("%s records no deployment (%s): it is driven with the reference's; pass --deployment to "
                    "choose another", directory, where)
        return DEPLOYMENTS["reference"]
    try:
        return DeploymentConfig.from_dict(meta["deployment"])
    except (TypeError, ValueError) as e:
        raise ValueError(f"{directory}: {where}: {e}") from None


def load_normalization(directory: str | Path) -> Normalization:
    """The normalisation a model directory, run directory (latest checkpoint) or export records."""
    return Normalization.from_dict(read_meta(directory)[0].get("normalization", {}))


def check_params(config: ModelConfig, params: dict, where: str | Path) -> None:
    """Refuses parameters whose names or shapes differ from what `config` builds, or that are not finite."""
    import jax

    from nomad_jax.models.nomad import param_shapes

    want = param_shapes(config)["params"]
    want_s = {jax.tree_util.keystr(k): tuple(v.shape) for k, v in jax.tree_util.tree_leaves_with_path(want)}
    leaves = dict((jax.tree_util.keystr(k), v) for k, v in jax.tree_util.tree_leaves_with_path(params))
    got_s = {k: tuple(np.shape(v)) for k, v in leaves.items()}
    bad = sorted(f"{k}: checkpoint {got_s.get(k)}, config {want_s.get(k)}"
                 for k in set(want_s) | set(got_s) if want_s.get(k) != got_s.get(k))
    if bad:
        raise ValueError(f"parameters in {where} do not match its model config:\n  " + "\n  ".join(bad))
    bad = nonfinite(params)
    if bad:
        raise ValueError(f"parameters in {where} are not finite (NaN or inf) in {len(bad)} tensor(s): "
                         f"{', '.join(sorted(bad)[:5])}")


# -- run directories ----------------------------------------------------------------------------------
def is_run_dir(directory: str | Path) -> bool:
    return (as_path(directory) / CHECKPOINTS).is_dir()


def checkpoint_dir(workdir: str | Path) -> Path:
    return absolute(workdir) / CHECKPOINTS


def saved_steps(workdir: str | Path) -> list[int]:
    """The step numbers a run directory holds checkpoints for (committed or not), ascending."""
    d = checkpoint_dir(workdir)
    return sorted(int(p.name) for p in d.iterdir() if p.name.isdigit()) if d.is_dir() else []


def complete_lines(text: str, where) -> str:
    """`text` of a JSON-lines file without a last line that a killed writer cut short (no newline at its
    end), with a warning naming the file: the records before it are whole."""
    if text and not text.endswith("\n"):
        log.warning("%s ends in a cut record (%d characters after the last whole line, a writer stopped "
                    "mid-line): it is left out", where, len(text) - (text.rfind("\n") + 1))
        return text[:text.rfind("\n") + 1]
    return text


def read_metrics(workdir: str | Path) -> list[dict]:
    """WORKDIR/metrics.jsonl's records; a cut last line is left out (`complete_lines`), and so is any
    other line that is not a JSON object, with a warning naming its line number."""
    path = as_path(workdir) / RUN_METRICS
    if not path.is_file():
        return []
    records = []
    for i, line in enumerate(complete_lines(path.read_text(), path).splitlines(), 1):
        try:
            record = json.loads(line) if line.strip() else None
        except ValueError:
            record = "bad"
        if isinstance(record, dict):
            records.append(record)
        elif record is not None:
            log.warning("%s line %d is not a JSON record: left out", path, i)
    return records


def read_run_config(workdir: str | Path) -> dict:
    """The TrainConfig (as a dict) that trained the latest checkpoint of a run."""
    _, meta = restore_numpy(workdir, state=False)
    return meta["train_config"]


@contextlib.contextmanager
def _quiet_asyncio():
    """A damaged step makes orbax leave failed asyncio tasks behind, each logged as a page-long
    "exception was never retrieved" when collected; the one-line warning below says it all."""
    logger = logging.getLogger("asyncio")
    level = logger.level
    logger.setLevel(logging.CRITICAL)
    try:
        yield
    finally:
        gc.collect()
        logger.setLevel(level)


def nonfinite(tree) -> list[str]:
    """The key paths of the floating leaves of `tree` (NumPy or JAX arrays, sharded ones included) that
    hold a NaN or an infinity. The JAX arrays are checked by one program for the whole tree (a check per
    leaf would compile two programs for each distinct shape: hundreds for the full model)."""
    import jax
    import jax.numpy as jnp

    named = [(jax.tree_util.keystr(path), leaf) for path, leaf in jax.tree_util.tree_flatten_with_path(tree)[0]
             if hasattr(leaf, "dtype") and jnp.issubdtype(leaf.dtype, jnp.inexact)]
    on_device = [leaf for _, leaf in named if not isinstance(leaf, np.ndarray)]
    flags = iter(np.asarray(_finite_flags()(on_device)) if on_device else ())
    return [name for name, leaf in named
            if not (np.isfinite(leaf).all() if isinstance(leaf, np.ndarray) else next(flags))]


@functools.cache
def _finite_flags():
    """leaves -> a bool per leaf (all finite), compiled once per tree structure."""
    import jax
    import jax.numpy as jnp

    return jax.jit(lambda leaves: jnp.stack([jnp.isfinite(x).all() for x in leaves]))


def check_finite(tree, what: str) -> None:
    """Refuses (ValueError naming up to three leaves) a state with a NaN or an infinity in it."""
    bad = nonfinite(tree)
    if bad:
        raise ValueError(f"{what} has non-finite values (NaN or inf) in {len(bad)} arrays: "
                         f"{', '.join(bad[:3])}{' ...' if len(bad) > 3 else ''}")


def restore_readable(manager, restore, where: Path, step: int | None = None):
    """(step, restore(step)) for the newest checkpoint of an orbax `manager` that reads back (or exactly
    `step`). An unreadable one (a truncated array file, a missing _METADATA, a changed meta, non-finite
    weights: `restore` raises) is named in a warning and the previous complete one is used instead;
    never silently."""
    steps = [step] if step is not None else sorted(manager.all_steps(), reverse=True)
    if not steps:
        raise FileNotFoundError(f"no checkpoint in {where}")
    errors = []
    for s in steps:
        try:
            with _quiet_asyncio():
                return s, restore(s)
        except Exception as e:  # orbax / tensorstore raise many types for a damaged step
            first = (str(e).strip().splitlines() or [type(e).__name__])[0][:200]
            errors.append(f"step {s}: {type(e).__name__}: {first}")
            if step is None and s != steps[-1]:
                log.warning("checkpoint step %d in %s is unreadable (%s); falling back to an earlier step",
                            s, where, errors[-1])
    raise ValueError(f"no readable checkpoint in {where}: " + "; ".join(errors))


def checkpoint_handlers() -> dict:
    """The handler of each item of a run's checkpoints (`CHECKPOINT_ITEMS`), given to every orbax manager so
    it reads what it is asked for without warning about the item it is not."""
    import orbax.checkpoint as ocp

    return {"state": ocp.PyTreeCheckpointHandler(), "meta": ocp.JsonCheckpointHandler()}


def restore_numpy(workdir: str | Path, step: int | None = None, state: bool = True) -> tuple[dict | None, dict]:
    """(state tree as NumPy, meta) of a run's checkpoint (the newest readable one unless `step`)."""
    import jax
    import orbax.checkpoint as ocp

    where = checkpoint_dir(workdir)
    mgr = ocp.CheckpointManager(where, item_handlers=checkpoint_handlers())  # handlers known: no orbax warning

    def restore(s):
        if not state:
            meta = mgr.restore(s, args=ocp.args.Composite(meta=ocp.args.JsonRestore()))["meta"]
            return None, unseal(meta, f"step {s} in {where}")
        items = mgr.item_metadata(s)["state"]
        target = jax.tree.map(lambda m: ocp.ArrayRestoreArgs(restore_type=np.ndarray) if hasattr(m, "shape")
                              else None, items)
        with warnings.catch_warnings():  # host NumPy arrays have no sharding to restore onto: nothing to say
            warnings.filterwarnings("ignore", message="Sharding info not provided when restoring")
            tree = mgr.restore(s, args=ocp.args.Composite(state=ocp.args.PyTreeRestore(restore_args=target),
                                                          meta=ocp.args.JsonRestore()))  # both items: one read
        check_finite(tree["state"], f"step {s} in {where}")
        return tree["state"], unseal(tree["meta"], f"step {s} in {where}")

    try:
        return restore_readable(mgr, restore, where, step)[1]
    finally:
        mgr.close()


# -- export directories -------------------------------------------------------------------------------
def is_export(directory: str | Path) -> bool:
    return (as_path(directory) / EXPORT_JSON).is_file()


def read_export(directory: str | Path, allow_failed_check: bool = False) -> dict:
    """export.json of an export; one whose check against JAX failed is refused unless asked for."""
    meta = read_format_json(directory, EXPORT_JSON, EXPORT_FORMAT, "export")
    if not meta.get("check", {}).get("passed", False) and not allow_failed_check:
        raise ValueError(f"{directory}: this export failed its check against JAX ({meta.get('check')}); "
                         "pass allow_failed_check=True to load it anyway")
    return meta


def checkpoint_kind(path: str | Path) -> str:
    """"export", "model" or "run" for what `Policy.from_checkpoint` and the tools load; anything else is
    refused in one line naming the path (missing, a file, or a directory of none of the three)."""
    p = as_path(path)
    if not p.exists():
        raise FileNotFoundError(f"{path}: no such directory (a model directory, a training workdir or an export)")
    if not p.is_dir():
        raise ValueError(f"{path} is a file, not a model directory, a training workdir or an export")
    for kind, found in (("export", is_export), ("model", is_model_dir), ("run", is_run_dir)):
        if found(p):
            return kind
    raise ValueError(f"{path} is not a model directory ({MODEL_JSON}), a training workdir ({CHECKPOINTS}/) or an "
                     f"export ({EXPORT_JSON})")


def write_export_json(directory, meta: dict) -> None:
    (as_path(directory) / EXPORT_JSON).write_text(_json(meta))
