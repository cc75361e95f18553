"""Torch-free checkpoint import: strictness, prefixes, corrupt files, the CLI round trip."""

import pickle
import zipfile

import numpy as np
import pytest

from nomad_jax.convert import (
    CheckpointFormatError,
    CheckpointMismatchError,
    infer_config,
    read_state_dict,
    state_dict_to_variables,
    strip_prefix,
)
from nomad_jax.convert.rename import is_unused, torch_key


def test_reads_every_tensor(reference_state_dict):
    assert len(reference_state_dict) == 645
    assert sum(v.size for v in reference_state_dict.values()) == 19_049_675 + 5 * 256  # + pos_enc buffer
    w = reference_state_dict["vision_encoder.obs_encoder._conv_stem.weight"]
    assert w.shape == (32, 3, 3, 3) and w.dtype == np.float32


def test_known_unused_tensors_are_exactly_the_dropped_ones(reference_state_dict):
    dropped = [k for k in reference_state_dict if is_unused(k)]
    assert len(dropped) == 2 * 2 + 12 + 1
    assert sum(reference_state_dict[k].size for k in dropped) == 2 * 1_281_000 + 789_760 + 1280


def test_rename_rules():
    assert torch_key(("vision_encoder", "obs_encoder", "_blocks_3", "_bn1", "scale")) == \
        "vision_encoder.obs_encoder._blocks.3._bn1.weight"
    assert torch_key(("noise_pred_net", "down_modules_1_0", "blocks_0", "block_1", "bias")) == \
        "noise_pred_net.down_modules.1.0.blocks.0.block.1.bias"
    assert torch_key(("vision_encoder", "sa_encoder", "layers_2", "self_attn", "in_proj", "kernel")) == \
        "vision_encoder.sa_encoder.layers.2.self_attn.in_proj_weight"


def _mismatch(sd, cfg):
    with pytest.raises(CheckpointMismatchError) as e:
        state_dict_to_variables(sd, cfg)
    return str(e.value)


def test_missing_extra_and_misshaped_are_named(reference_state_dict, reference_model):
    cfg = reference_model[0]
    sd = dict(reference_state_dict)
    del sd["noise_pred_net.mid_modules.1.blocks.0.block.1.weight"]
    sd["noise_pred_net.bogus.weight"] = np.zeros(3, np.float32)
    sd["dist_pred_net.network.2.weight"] = np.zeros((16, 65), np.float32)
    msg = _mismatch(sd, cfg)
    assert "1 missing" in msg and "noise_pred_net.mid_modules.1.blocks.0.block.1.weight" in msg
    assert "1 unexpected" in msg and "noise_pred_net.bogus.weight" in msg
    assert "1 mis-shaped" in msg and "dist_pred_net.network.2.weight" in msg


def test_module_prefix_is_stripped(reference_state_dict, reference_model):
    sd = {"module." + k: v for k, v in reference_state_dict.items()}
    v = state_dict_to_variables(strip_prefix(sd), reference_model[0])
    np.testing.assert_array_equal(v["params"]["dist_pred_net"]["network_4"]["bias"],
                                  reference_state_dict["dist_pred_net.network.4.bias"])


def test_infers_architecture_from_shapes(reference_state_dict):
    cfg = infer_config(reference_state_dict)
    assert (cfg.encoding_size, cfg.num_layers, cfg.context_size, cfg.down_dims) == (256, 4, 3, (64, 128, 256))


def _zip_with_pickle(path, payload: bytes):
    with zipfile.ZipFile(path, "w") as zf:
        zf.writestr("archive/data.pkl", payload)
        zf.writestr("archive/version", "3\n")


def test_refuses_code_in_pickle(tmp_path):
    import os

    p = tmp_path / "evil.pth"
    _zip_with_pickle(p, pickle.dumps({"x": os.system}))
    with pytest.raises(CheckpointFormatError, match="refusing to unpickle"):
        read_state_dict(p)


def test_corrupt_and_missing_files(tmp_path, reference_dir):
    with pytest.raises(FileNotFoundError, match="not found"):
        read_state_dict(tmp_path / "nope.pth")
    legacy = tmp_path / "legacy.pth"
    legacy.write_bytes(b"\x80\x02not a zip")
    with pytest.raises(CheckpointFormatError, match="not a zip-format"):
        read_state_dict(legacy)
    truncated = tmp_path / "truncated.pth"
    _zip_with_pickle(truncated, b"\x80\x02}q\x00(X")
    with pytest.raises(CheckpointFormatError, match="corrupt"):
        read_state_dict(truncated)


def test_cli_roundtrip(tmp_path, reference_dir, reference_model, capsys):
    from nomad_jax.artifacts import load_model
    from nomad_jax.convert.__main__ import main

    out = tmp_path / "converted"
    assert main(["torch", str(reference_dir / "nomad_random.pth"), str(out)]) == 0
    cfg, variables, norm = load_model(out)
    assert cfg == reference_model[0] and norm.metric_waypoint_spacing == 0.05
    a = variables["params"]["vision_encoder"]["sa_encoder"]["layers_3"]["linear2"]["kernel"]
    np.testing.assert_array_equal(a, reference_model[1]["params"]["vision_encoder"]["sa_encoder"]["layers_3"]
                                  ["linear2"]["kernel"])
    assert main(["torch", str(reference_dir / "nomad_random.pth"), str(out)]) == 2  # refuses to overwrite
    assert "not empty" in capsys.readouterr().err
    assert main(["torch", str(tmp_path / "missing.pth"), str(tmp_path / "o2")]) == 2
