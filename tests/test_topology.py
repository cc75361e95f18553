"""The train step compiled for TPU slices on this CPU host (`--compile-only --topology`, libtpu's
compile-only devices): the program is the accelerator's, per-chip memory does not grow with the slice,
data parallelism moves gradients and nothing batch-sized, fsdp divides the state, and a configuration
that cannot fit is refused with its numbers. The tiny model; the full `nomad` compile is a slow test."""

from __future__ import annotations

import json
import math
import re
import subprocess
import sys

import pytest

pytest.importorskip("libtpu", reason="the TPU compiler is the [tpu] extra (in [dev]): pip install -e '.[tpu]'")

# The tiny model with its EfficientNets (the `tiny` training preset trains ConvNet encoders), 8 frames per
# encoder chunk so the chunked (scanned) encoder is what gets partitioned.
EFFICIENTNET = {"model.backbone": "efficientnet", "model.encoder_chunk": 8}


def check(topology: str, per_chip: int = 8, **overrides) -> dict:
    from nomad_jax.training.compile_check import compile_check
    from nomad_jax.training.config import get_train_config
    from nomad_jax.training.topology import parse

    chips = math.prod(parse(topology)[1])
    return compile_check(get_train_config("tiny", batch_size=per_chip * chips, **overrides), topology)


@pytest.fixture(scope="module")
def v5e_4():
    """(the report of the chunked tiny step on a v5e-4, its partitioned gradient program's HLO)."""
    from nomad_jax.training.batches import batch_spec
    from nomad_jax.training.config import get_train_config
    from nomad_jax.training.mesh import batch_sharding, make_mesh
    from nomad_jax.training.state import abstract_train_state
    from nomad_jax.training.step import compile_train_step
    from nomad_jax.training.topology import target

    report = check("v5e:2x2", **EFFICIENTNET)
    cfg = get_train_config("tiny", batch_size=32, **EFFICIENTNET)
    mesh = make_mesh(1, target("v5e:2x2").devices)
    state, shardings = abstract_train_state(cfg, mesh)
    step = compile_train_step(cfg, mesh, shardings, state, batch_spec(cfg, batch_sharding(mesh)))  # memoised
    return report, step.grads.as_text()


def test_forms_follow_the_platform_compiled_for(v5e_4):
    """In this CPU process a TPU program still gets the TPU's forms: native (grouped) convolutions, no
    matmul or shifted-slice stand-ins, bfloat16 activations."""
    import jax

    from nomad_jax.config import get_model_config

    assert jax.default_backend() == "cpu"
    report, hlo = v5e_4
    assert report["platform"] == "tpu" and report["compute_dtype"] == "bfloat16"
    assert report["forms"] == {"depthwise_impl": "conv", "conv_impl": "conv", "encoder_chunk": 8, "batch_shards": 4}
    convs = re.findall(r"= [^\n]* convolution\(", hlo)
    assert len(convs) > 20 and "feature_group_count=" in hlo  # the depthwise convolutions are native ones
    # the chunked encoder is a loop: its trip count is read off the program, and the cost says it is low
    cost = report["per_step_per_chip"]
    assert cost["cost_counts_loop_bodies_once"] and cost["loop_trip_counts"] and min(cost["loop_trip_counts"]) > 1
    # What the CPU forms choose, for contrast; explicit choices are kept on every platform.
    cfg = get_model_config("tiny")
    assert (cfg.for_platform("cpu").conv_impl, cfg.for_platform("cpu").depthwise_impl) == ("matmul", "shift")
    assert cfg.for_platform("tpu").encoder_chunk == 0 and cfg.for_platform("cpu").encoder_chunk == -1
    forced = get_model_config("tiny", conv_impl="matmul", encoder_chunk=16).for_platform("tpu", 8)
    assert (forced.conv_impl, forced.encoder_chunk, forced.batch_shards) == ("matmul", 16, 8)


def test_the_update_is_one_dense_pass_over_the_packed_state(v5e_4):
    """The update program reads parameters, gradients, two Adam moments and the EMA and writes four of
    them back, dense: 36 bytes per float32 parameter, at most 45 with the rows' padding and the norm (a
    leaf-by-leaf update pays the TPU's (8, 128) tiles on every small leaf: ~400 here)."""
    report, _ = v5e_4
    assert 32 <= report["update_bytes_per_parameter"] <= 45, report["update_bytes_per_parameter"]
    assert report["packed_elements"] <= 1.15 * report["parameters"]


def test_data_parallel_step_moves_gradients_only_and_its_memory_stays_flat(v5e_4):
    """4 -> 16 chips at 8 samples per chip, the encoder chunked: per-chip temporaries within 10 %, no
    collective but all-reduces (no all-gather of the batch's images), and those all-reduces move about
    the parameters once (in the activations' dtype, bfloat16: the gradients are summed as computed)."""
    small, _ = v5e_4
    large = check("v5e:4x4", **EFFICIENTNET)
    assert (small["chips"], large["chips"], large["hosts"]) == (4, 16, 4)
    t_small, t_large = small["temporaries_bytes"], large["temporaries_bytes"]
    assert abs(t_large - t_small) <= 0.1 * t_small, (t_small, t_large)
    for report in (small, large):
        grads = report["programs"]["gradients"]["collectives"]
        assert set(grads) == {"all-reduce"}, grads
        assert not report["programs"]["update"]["collectives"]
        assert 0.9 <= grads["all-reduce"]["bytes"] / (2 * report["parameters"]) <= 1.1, grads


def test_fsdp_divides_the_state_each_chip_holds():
    """fsdp=4 on 4 chips: the update program's arguments per chip (parameters, EMA, Adam moments,
    gradients) shrink by 4 on the leaves fsdp shards and keep the rest (leaves under `fsdp_min_size`,
    replicated), within 10 % of the same program without fsdp; the step gathers parameters to use them.
    (The U-Net at the reference's widths: the tiny model's leaves are too small to shard, a TPU pads each
    to its tiles.)"""
    import math

    import jax

    from nomad_jax.models.nomad import param_shapes
    from nomad_jax.training.config import get_train_config
    from nomad_jax.training.mesh import make_mesh, param_sharding
    from nomad_jax.training.state import abstract_train_state
    from nomad_jax.training.step import compile_program, train_programs
    from nomad_jax.training.topology import target

    wide = {"model.down_dims": (64, 128, 256), "model.diffusion_step_embed_dim": 256}
    sharded = check("v5e:2x2", fsdp=4, **wide)
    assert sharded["mesh"] == {"data": 1, "fsdp": 4}
    # without fsdp: only the update program (what the arguments are about) is compiled
    cfg = get_train_config("tiny", batch_size=32, **wide)
    mesh = make_mesh(1, target("v5e:2x2").devices)
    state, shardings = abstract_train_state(cfg, mesh)
    _, update = train_programs(cfg, mesh, shardings)
    a_full = compile_program(update, mesh, state, state.params, 0.0).memory_analysis().argument_size_in_bytes
    cfg = get_train_config("tiny", fsdp=4, **wide)
    shapes = jax.tree.leaves(param_shapes(cfg.model))
    specs = jax.tree.leaves(param_sharding(make_mesh(4, target("v5e:2x2").devices), shapes, cfg.fsdp_min_size))
    split = sum(math.prod(x.shape) for x, s in zip(shapes, specs) if any(s.spec)) / sum(
        math.prod(x.shape) for x in shapes)
    assert 0.5 < split < 1
    a_sharded = sharded["programs"]["update"]["hbm_bytes"]["arguments"]
    assert a_sharded == pytest.approx(a_full * (1 - split + split / 4), rel=0.1), (a_full, a_sharded, split)
    assert "all-gather" in sharded["programs"]["gradients"]["collectives"]


def test_a_configuration_that_cannot_fit_is_refused_with_its_numbers(capsys):
    from nomad_jax.train import main

    assert main(["--config", "tiny", "--compile-only", "--topology", "v5e:2x2", "batch_size=1048576"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    assert re.search(r"does not fit at 262144 samples per chip: [\d.]+G of temporaries per chip, over the "
                     r"[\d.]+G of HBM", err[0]) and "--fsdp" in err[0] and "batch_size" in err[0]


def test_compile_only_prints_one_json_object_with_its_sweep_and_refuses_what_it_cannot_compile(capsys):
    """One JSON object: the run's step compiled for a v6e-4 with its estimate, and its `--per-chip-batches`
    row (the run's own batch, 4 per chip: its step compiled once, for the report and the row; a batch the
    compiler refuses: the refusal test above, the sweep's row for it below). Then what is refused before
    compiling."""
    from nomad_jax.train import main

    assert main(["--config", "tiny", "--compile-only", "--topology", "v6e:2x2", "batch_size=16",
                 "--per-chip-batches", "4"]) == 0
    report = json.loads(capsys.readouterr().out)
    est = report["estimate"]
    assert est["is_estimate"] and est["step_s"] > 0 and est["chip"]["source"].startswith("https://")
    assert est["samples_per_s_per_slice"] == pytest.approx(4 * est["samples_per_s_per_chip"])
    assert report["hbm_in_use_bytes"] < report["hbm_capacity_bytes"] and report["fits"]
    sweep = report["batch_sweep"]
    rows = {r["per_chip"]: r for r in sweep["per_chip_batches"]}
    assert set(rows) == {4} and rows[4]["fits"] and rows[4]["is_estimate"]
    assert rows[4]["samples_per_s_per_chip"] == est["samples_per_s_per_chip"]
    assert (sweep["best_per_chip_batch"], sweep["best_global_batch"]) == (4, 16)
    for argv, says in ((["--topology", "v5e:3x3x3"], "v5e slice is named by 2"),
                       (["--topology", "tpu9:2x2"], "expected v4:AxBxC"),
                       (["--topology", "v5e:2x2", "batch_size=10"], "does not split over the 4 chips"),
                       ([], "needs --topology"),
                       (["--topology", "v5e:2x2", "--workdir", "w"], "writes nothing")):
        assert main(["--config", "tiny", "--compile-only", *argv]) == 2
        assert says in capsys.readouterr().err


def test_the_per_chip_batch_sweep_names_the_fastest_that_fits(monkeypatch):
    """The best per-chip batch is the highest estimated rate among those that fit: neither the largest
    that fits nor one the compiler refused, which is a row saying so, not an error (a report stands in
    for each compile here, and `compile_check`'s own refusal, tested above, for the compiler's)."""
    from nomad_jax.training import compile_check as C
    from nomad_jax.training.config import get_train_config

    rates = {2: 100.0, 4: 300.0, 8: 200.0}

    def compiled(cfg, topology):
        n = cfg.batch_size // 4
        if n not in rates:
            raise ValueError(f"--topology {topology}: the train step does not fit at {n} samples per chip")
        return {"fits": True, "hbm_in_use_bytes": 1, "per_step_per_chip": {"bytes_accessed": 8.0},
                "estimate": {"step_s": n / rates[n], "samples_per_s_per_chip": rates[n]}}

    monkeypatch.setattr(C, "compile_check", compiled)
    sweep = C.batch_sweep(get_train_config("tiny"), "v5e:2x2", (2, 4, 8, 16))
    assert (sweep["best_per_chip_batch"], sweep["best_global_batch"]) == (4, 16)
    assert [r["fits"] for r in sweep["per_chip_batches"]] == [True, True, True, False]
    assert "does not fit at 16" in sweep["per_chip_batches"][3]["why"]


def test_cpu_devices_chunk_per_shard_too(tmp_path):
    """`cpu:4`, this host's own devices: the CPU forms, and the chunked encoder still moves no images
    between devices."""
    out = subprocess.run([sys.executable, "-m", "nomad_jax.train", "--config", "tiny", "--compile-only",
                          "--topology", "cpu:4", "batch_size=64", "model.backbone=efficientnet",
                          "model.encoder_chunk=8"], capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-2000:]
    report = json.loads(out.stdout)
    assert report["forms"]["conv_impl"] == "matmul" and report["estimate"] is None
    assert set(report["programs"]["gradients"]["collectives"]) <= {"all-reduce"}
    assert report["per_step_per_chip"]["cost_counts_loop_bodies_once"]


def test_nomad_lowers_for_a_v5e_256_with_the_batch_split_over_its_chips():
    """The full model's step for 256 chips at 32 per chip, traced and lowered for the TPU (seconds): the
    TPU's forms, the batch split 256 ways, the parameters whole on each chip. Compiling it (~7 min here;
    its memory, bytes and collectives) is docs/scaling.py's, `train --compile-only --topology v5e:16x16
    batch_size=8192`; the tiny model's compiles above pin what the compiled programs do."""
    import re

    from nomad_jax.training.batches import batch_spec
    from nomad_jax.training.config import get_train_config
    from nomad_jax.training.mesh import batch_sharding, make_mesh
    from nomad_jax.training.state import abstract_train_state
    from nomad_jax.training.step import Objective, train_programs
    from nomad_jax.training.topology import target

    cfg = get_train_config("nomad", batch_size=8192)
    mesh = make_mesh(1, target("v5e:16x16").devices)
    state, shardings = abstract_train_state(cfg, mesh)
    batch = batch_spec(cfg, batch_sharding(mesh))
    model = Objective.of(cfg, mesh).model
    assert (model.depthwise_impl, model.conv_impl, model.batch_shards) == ("conv", "conv", 256)
    grads, update = train_programs(cfg, mesh, shardings)
    text = grads.lower(state, batch).as_text()
    signature = text[text.index("func.func public @main"):].split(") -> (")[0]
    args = [re.match(r"\d+: tensor<([^>]*)>(.*)", a, re.S).groups() for a in signature.split("%arg")[1:]]
    split = ('[{"data", "fsdp"}', "devices=[256,")  # Shardy's or GSPMD's annotation of an axis over 256 chips
    whole = ("[{}, {}]", "{replicated}")
    batch_args = [(shape, sh) for shape, sh in args if shape.startswith("8192x")]
    assert len(batch_args) >= 7 and all(any(k in sh for k in split) for _, sh in batch_args), batch_args
    params = [sh for shape, sh in args if shape.endswith("x128xf32") and not shape.startswith("8192x")]
    assert params and all(any(k in sh for k in whole) for sh in params), params
    assert any(shape.startswith("8192x4x96x96x3xui8") for shape, _ in batch_args)  # frames cross as uint8
    update.lower(state, state.params, 0.0)
