"""Torch-free checkpoint import: strictness, prefixes, corrupt files, the CLI round trip."""

import collections
import pickle
import sys
import types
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


def test_nan_weights_are_refused_by_name(reference_state_dict, reference_model):
    sd = dict(reference_state_dict)
    w = sd["dist_pred_net.network.2.weight"].copy()
    w[0, 0] = np.nan
    sd["dist_pred_net.network.2.weight"] = w
    msg = _mismatch(sd, reference_model[0])
    assert "1 not finite" in msg and "dist_pred_net.network.2.weight" in msg


def test_cli_refuses_bad_units_and_outputs_before_writing(tmp_path, reference_dir, capsys):
    from nomad_jax.convert.__main__ import main

    pth = reference_dir / "nomad_random.pth"
    for bad in ("nan", "-0.05", "inf"):
        assert main(["torch", str(pth), str(tmp_path / "o"), "--metric-waypoint-spacing", bad]) == 2
        assert "metric_waypoint_spacing must be a finite number > 0" in capsys.readouterr().err
    assert main(["torch", str(pth), str(tmp_path / "o"), "--parity", str(tmp_path / "missing.npz")]) == 2
    assert "--parity" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()
    assert main(["torch", str(pth), str(reference_dir), "--overwrite"]) == 2  # OUT around its input
    assert "overlaps the input" in capsys.readouterr().err and pth.is_file()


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
    cut = tmp_path / "cut.pth"  # a download that stopped half-way: the zip has no central directory
    cut.write_bytes((reference_dir / "nomad_random.pth").read_bytes()[:50_000])
    with pytest.raises(CheckpointFormatError, match="truncated or damaged zip"):
        read_state_dict(cut)


def _write_pth(path, values: np.ndarray, offset, size, stride):
    """A zip-format .pth holding {"w": one float32 tensor} with the given view of `values`, written the
    way torch.save lays it out, without torch (stand-in `torch` modules only while pickling)."""
    torch, utils = types.ModuleType("torch"), types.ModuleType("torch._utils")
    storage_type = type("FloatStorage", (), {"__module__": "torch", "__qualname__": "FloatStorage"})
    torch.FloatStorage = storage_type

    def _rebuild_tensor_v2(*args):
        raise AssertionError("never called while pickling")

    _rebuild_tensor_v2.__module__, _rebuild_tensor_v2.__qualname__ = "torch._utils", "_rebuild_tensor_v2"
    setattr(utils, "_rebuild_tensor_v2", _rebuild_tensor_v2)  # the name torch.save pickles
    storage = object()

    class Tensor:
        def __reduce__(self):
            return _rebuild_tensor_v2, (storage, offset, size, stride, False, collections.OrderedDict())

    class Pickler(pickle.Pickler):
        def persistent_id(self, obj):
            return ("storage", storage_type, "0", "cpu", len(values)) if obj is storage else None

    import io

    buf, saved = io.BytesIO(), {k: sys.modules.get(k) for k in ("torch", "torch._utils")}
    sys.modules.update({"torch": torch, "torch._utils": utils})
    try:
        Pickler(buf, protocol=2).dump(collections.OrderedDict(w=Tensor()))
    finally:
        for k, v in saved.items():
            sys.modules.pop(k) if v is None else sys.modules.__setitem__(k, v)
    with zipfile.ZipFile(path, "w") as zf:
        zf.writestr("archive/data.pkl", buf.getvalue())
        zf.writestr("archive/byteorder", "little")
        zf.writestr("archive/data/0", values.astype("<f4").tobytes())


def test_tensor_views_are_checked_against_their_storage(tmp_path):
    """Offsets, sizes and strides that would read outside the storage are refused by tensor name,
    before any memory is read (a stride of 1e9 used to segfault; an offset of 16 read 16 stray values)."""
    values = np.arange(32, dtype=np.float32)
    p = tmp_path / "t.pth"
    _write_pth(p, values, 2, (2, 3), (4, 1))
    np.testing.assert_array_equal(read_state_dict(p)["w"], [[2, 3, 4], [6, 7, 8]])
    for offset, size, stride in ((16, (32,), (1,)), (0, (4,), (10**9,)), (0, (4_000_000,), (1,)),
                                 (-1, (4,), (1,)), (0, (4,), (-1,)), (0, (2, 2), (1,)), (40, (), ())):
        _write_pth(p, values, offset, size, stride)
        with pytest.raises(CheckpointFormatError, match="tensor 'w'"):
            read_state_dict(p)


def test_fuzzed_tensor_views_never_read_outside_the_storage(tmp_path):
    """Random offsets, sizes and strides over a 32-value storage: each either reads exactly the elements
    its view names, all inside the storage, or is refused; the process never crashes."""
    rng = np.random.default_rng(0)
    values = np.arange(100, 132, dtype=np.float32)
    p, read, refused = tmp_path / "f.pth", 0, 0
    for _ in range(150):
        nd = int(rng.integers(0, 4))
        size = tuple(int(x) for x in rng.integers(-1, 12, nd))
        stride = tuple(int(x) for x in rng.choice([-2, 0, 1, 2, 5, 31, 10**9], nd))
        offset = int(rng.choice([-3, 0, 1, 7, 31, 32, 1000]))
        _write_pth(p, values, offset, size, stride)
        try:
            got = read_state_dict(p)["w"]
        except CheckpointFormatError:
            refused += 1
            continue
        read += 1
        index = offset + sum(np.indices(size)[d] * stride[d] for d in range(nd)) if nd else np.array(offset)
        assert got.shape == size and index.size == 0 or (0 <= index.min() and index.max() < 32)
        np.testing.assert_array_equal(got, values[index] if index.size else np.zeros(size))
    assert read > 10 and refused > 10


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
