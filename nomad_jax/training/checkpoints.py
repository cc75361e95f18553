"""Orbax checkpoints of a training run (layout: `nomad_jax.artifacts`): asynchronous, keep-N, exact
resume onto any device count, falling back past an unreadable newest step."""

from __future__ import annotations

from pathlib import Path

import orbax.checkpoint as ocp

from nomad_jax.artifacts import CHECKPOINT_ITEMS, check_finite, checkpoint_dir, restore_readable
from nomad_jax.digests import seal, unseal


class Checkpointer:
    def __init__(self, workdir: str | Path, keep: int = 3, every: int = 1000):
        self.dir = checkpoint_dir(workdir)
        opts = ocp.CheckpointManagerOptions(max_to_keep=keep, save_interval_steps=every,
                                            enable_async_checkpointing=True)
        self.manager = ocp.CheckpointManager(self.dir, options=opts, item_names=CHECKPOINT_ITEMS)

    def latest_step(self) -> int | None:
        return self.manager.latest_step()

    def should_save(self, step: int) -> bool:
        return self.manager.should_save(step)

    def save(self, step: int, state, meta: dict, force: bool = False) -> bool:
        """Saves `state` at `step` (if the interval says so, or `force`); a state with a NaN or an infinity
        anywhere is never saved: the run stops there with an error naming the arrays, its last good
        checkpoint kept as the newest."""
        if not (force or self.manager.should_save(step)):
            return False
        check_finite(state, f"the training state at step {step} (not saved; the run stops, its newest "
                            "checkpoint is the last good one)")
        return self.manager.save(step, args=ocp.args.Composite(state=ocp.args.StandardSave(state),
                                                               meta=ocp.args.JsonSave(seal(meta))), force=force)

    def restore(self, abstract_state, step: int | None = None):
        """(step, state, meta): the newest readable checkpoint (or `step`) on the shardings of
        `abstract_state` (ShapeDtypeStructs), whatever the saving topology."""
        def restore(s):
            out = self.manager.restore(s, args=ocp.args.Composite(state=ocp.args.StandardRestore(abstract_state),
                                                                  meta=ocp.args.JsonRestore()))
            check_finite(out["state"], f"step {s} in {self.dir}")
            return out["state"], unseal(out["meta"], f"step {s} in {self.dir}")

        s, (state, meta) = restore_readable(self.manager, restore, self.dir, step)
        return s, state, meta

    def wait(self) -> None:
        self.manager.wait_until_finished()

    def close(self) -> None:
        self.manager.wait_until_finished()
        self.manager.close()
