"""Careless and hostile input, round 3: files cut by a killed writer, links and special files, clocks
that jump, state that is not finite. Each input is crafted here at run time."""

import json

import pytest


def test_a_metrics_file_cut_mid_line_is_read_without_it_and_repaired_before_appending(tmp_path, caplog):
    from nomad_jax.artifacts import read_metrics
    from nomad_jax.training.config import get_train_config
    from nomad_jax.training.loop import Logger

    path = tmp_path / "metrics.jsonl"
    path.write_text(json.dumps({"step": 1, "loss": 0.5}) + "\n" + json.dumps({"step": 2, "loss": 0.4}) + "\n"
                    + '{"step": 3, "lo')
    assert [r["step"] for r in read_metrics(tmp_path)] == [1, 2]
    assert "metrics.jsonl ends in a cut record (15 characters after the last whole line" in caplog.text
    logger = Logger(tmp_path, get_train_config("tiny"), use_wandb=False)  # as a resumed run opens it
    logger.log(3, {"loss": 0.3})
    logger.file.close()
    assert [json.loads(line)["step"] for line in path.read_text().splitlines()] == [1, 2, 3]
    path.write_text(path.read_text() + "not json\n")
    assert [r["step"] for r in read_metrics(tmp_path)] == [1, 2, 3] and "line 4 is not a JSON record" in caplog.text


def test_a_state_with_a_nan_is_never_saved(tmp_path):
    import numpy as np

    from nomad_jax.training.checkpoints import Checkpointer

    ckpt = Checkpointer(tmp_path / "run")
    state = {"params": {"w": np.ones(3, np.float32)}, "ema": {"w": np.array([1.0, np.nan, 2.0], np.float32)},
             "step": np.int32(5)}
    with pytest.raises(ValueError, match=r"step 5 .not saved; the run stops.* in 1 arrays: \['ema'\]\['w'\]"):
        ckpt.save(5, state, {"format": "nomad_jax.train/2"}, force=True)
    assert ckpt.latest_step() is None
    ckpt.close()
