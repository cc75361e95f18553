"""Orbax checkpoints of a training run: asynchronous, keep-N, exact resume, any device count.

    WORKDIR/checkpoints/<step>/state   TrainState (params, EMA params, optimizer state, step, RNG)
    WORKDIR/checkpoints/<step>/meta    JSON: format, train config, model config, normalisation
"""

from __future__ import annotations

from pathlib import Path

import jax
import numpy as np
import orbax.checkpoint as ocp

META_FORMAT = "nomad_jax.train/1"


class Checkpointer:
    def __init__(self, workdir: str | Path, keep: int = 3, every: int = 1000):
        self.dir = Path(workdir).absolute() / "checkpoints"
        opts = ocp.CheckpointManagerOptions(max_to_keep=keep, save_interval_steps=every,
                                            enable_async_checkpointing=True)
        self.manager = ocp.CheckpointManager(self.dir, options=opts, item_names=("state", "meta"))

    def latest_step(self) -> int | None:
        return self.manager.latest_step()

    def save(self, step: int, state, meta: dict, force: bool = False) -> bool:
        return self.manager.save(step, args=ocp.args.Composite(state=ocp.args.StandardSave(state),
                                                               meta=ocp.args.JsonSave(meta)), force=force)

    def restore(self, abstract_state, step: int | None = None):
        """Restores onto the shardings of `abstract_state` (ShapeDtypeStructs), whatever the saving topology."""
        step = self.latest_step() if step is None else step
        out = self.manager.restore(step, args=ocp.args.Composite(state=ocp.args.StandardRestore(abstract_state),
                                                                 meta=ocp.args.JsonRestore()))
        return out["state"], out["meta"]

    def wait(self) -> None:
        self.manager.wait_until_finished()

    def close(self) -> None:
        self.manager.wait_until_finished()
        self.manager.close()


def restore_numpy(workdir: str | Path, step: int | None = None) -> tuple[dict, dict]:
    """(state tree as NumPy, meta) of a run's checkpoint, for evaluation and export on any machine."""
    mgr = ocp.CheckpointManager(Path(workdir).absolute() / "checkpoints", item_names=("state", "meta"))
    step = mgr.latest_step() if step is None else step
    if step is None:
        raise FileNotFoundError(f"no checkpoint in {workdir}/checkpoints")
    meta = mgr.restore(step, args=ocp.args.Composite(meta=ocp.args.JsonRestore()))["meta"]
    items = mgr.item_metadata(step)["state"]
    target = jax.tree.map(lambda m: ocp.ArrayRestoreArgs(restore_type=np.ndarray) if hasattr(m, "shape") else None,
                          items)
    state = mgr.restore(step, args=ocp.args.Composite(
        state=ocp.args.PyTreeRestore(restore_args=target)))["state"]
    mgr.close()
    return state, meta
