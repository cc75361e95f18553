"""Training: the loss, exact resume, device-count invariance, refusals."""

import json
import subprocess
import sys
import textwrap
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from nomad_jax.training.config import ClosedLoopEval, OfflineEval, get_train_config
from nomad_jax.training.state import ema_decay, lr_schedule

# The tiny preset's leaves are at most 32768 elements, under the default FSDP threshold; the sharding
# tests lower it so a dozen leaves are sharded.
TINY_SHARDED = 4096

REPO = Path(__file__).resolve().parents[1]


def _losses(workdir):
    return {r["step"]: r["loss"] for r in map(json.loads, (workdir / "metrics.jsonl").read_text().splitlines())}


def test_ema_schedule_matches_reference():
    import jax.numpy as jnp

    got = [float(ema_decay(jnp.array(n))) for n in (0, 1, 2, 100, 1000, 10_000, 300_000)]
    np.testing.assert_allclose(got, [0, 0, 0.405, 0.968, 0.9944, 0.999, 0.9999], atol=6e-4)


def test_lr_schedule_per_step():
    """Update k = step + 1 of 100: warmup to the peak at update 10, cosine after; no update at a rate of 0."""
    cfg = get_train_config("tiny", steps=100, warmup_steps=10, lr=1e-3)
    s = lr_schedule(cfg)
    rates = [s(step) for step in range(100)]
    assert rates[0] == pytest.approx(1e-4) and rates[9] == pytest.approx(1e-3) and 0 < rates[-1] < 1e-6
    assert all(r > 0 for r in rates) and max(rates) == pytest.approx(1e-3)
    none = lr_schedule(get_train_config("tiny", steps=4, warmup_steps=0, lr=1e-3))
    assert none(0) == pytest.approx(1e-3) and all(none(k) > 0 for k in range(4))  # no warmup: the peak at once


def test_a_schedule_that_never_reaches_its_rate_is_refused_and_the_finetune_preset_scales_its_warmup():
    with pytest.raises(ValueError, match=r"warmup_steps=1000 is not below steps=4: the learning rate would never "
                                         r"reach lr=0.0001 \(at most 4e-07\)"):
        get_train_config("nomad", steps=4).check_schedule()
    ft = get_train_config("finetune", steps=4)
    ft.check_schedule()
    assert ft.warmup == 0 and ft.lr == 1e-5 and get_train_config("finetune").warmup == 100
    assert all(lr_schedule(ft)(k) > 0 for k in range(4)) and ft.model == get_train_config("nomad").model


def test_the_finetune_preset_needs_its_weights_and_data(capsys):
    from nomad_jax.train import main

    assert main(["--config", "finetune", "--workdir", "/tmp/never-written"]) == 2
    assert capsys.readouterr().err.strip() == ("error: --config finetune needs --init-from and --data "
                                               "(docs/data.md, your robot)")


def test_distance_bias_init_starts_the_head_at_the_mean_label():
    """`distance_bias_init` (the sim recipes) moves only the distance head's output bias, to
    data.max_goal_distance / 2; without it the weights are PyTorch's init, bias U(+-1/sqrt(fan_in))."""
    import jax

    from nomad_jax.training.state import initial_params

    cfg = get_train_config("tiny", **{"data.max_goal_distance": 16})
    plain = initial_params(cfg)
    moved = initial_params(get_train_config("tiny", distance_bias_init=True, **{"data.max_goal_distance": 16}))
    head = lambda v: v["params"]["dist_pred_net"]["network_4"]  # noqa: E731
    fan_in = head(plain)["kernel"].shape[0]
    assert abs(float(head(plain)["bias"][0])) <= 1 / np.sqrt(fan_in)
    assert float(head(moved)["bias"][0]) == 8.0
    head(moved)["bias"] = head(plain)["bias"]
    assert all(np.array_equal(a, b) for a, b in zip(jax.tree.leaves(plain), jax.tree.leaves(moved)))
    assert get_train_config("sim").distance_bias_init and not get_train_config("nomad").distance_bias_init


def test_distance_loss_weight_of_each_recipe():
    """Deviation "sim-distance-weight": the reference's α = 1e-4 in `nomad`; 0.1 in the 300-step `demo`; 1e-3 in `sim` and
    `sim_large`, where 0.1 let the distance term's gradient crowd out the goal-conditioned actions."""
    assert {n: get_train_config(n).alpha for n in ("nomad", "demo", "sim", "sim_large")} == \
        {"nomad": 1e-4, "demo": 0.1, "sim": 1e-3, "sim_large": 1e-3}


def test_the_accelerator_recipe_is_the_cpu_recipe_scaled_up():
    """`sim_large` (launch/sim_gpu.sh) keeps what the CPU recipe showed the closed loop needs: the
    arcing expert's data and DAgger rounds (two: on the CPU recipe the second still helped), with the
    reference-size model and batch."""
    sim, large = get_train_config("sim"), get_train_config("sim_large")
    assert large.data.datasets == sim.data.datasets == ("minisim_arcs",)
    assert large.dagger.rounds == 2 and sim.dagger.rounds == 1
    assert (large.model.backbone, large.batch_size) == ("efficientnet", 256)


def test_a_goal_shown_sample_learns_its_goal_labels_and_a_hidden_one_the_trajectorys():
    """The diffusion loss takes a sample's target and mask from goal_normalized_deltas / goal_action_mask
    where its goal is shown, from normalized_deltas / action_mask where it is hidden; a batch without the
    goal labels (the reference's) learns the same either way."""
    import jax
    import jax.numpy as jnp

    from nomad_jax.models import init_variables
    from nomad_jax.training.batches import synthetic_batch
    from nomad_jax.training.step import Objective

    cfg = get_train_config("tiny")
    objective, params = Objective.of(cfg), init_variables(cfg.model, 0)
    rng = np.random.default_rng(0)
    plain = {k: v for k, v in synthetic_batch(cfg, 4).items() if not k.startswith("goal_")}
    plain["action_mask"] = np.array([True, True, False, True])
    goal = {"goal_normalized_deltas": rng.uniform(-1, 1, plain["normalized_deltas"].shape).astype(np.float32),
            "goal_action_mask": np.array([True, False, True, True])}
    draws = dict(noise=jnp.asarray(rng.standard_normal(plain["normalized_deltas"].shape), jnp.float32),
                 timesteps=jnp.array([0, 3, 5, 9]))
    loss = jax.jit(lambda b, m: objective(params, b, jax.random.key(0), False, m, **draws)["diffusion_loss"])
    hidden, shown = jnp.ones(4, bool), jnp.zeros(4, bool)
    as_plain = {**plain, "normalized_deltas": goal["goal_normalized_deltas"], "action_mask": goal["goal_action_mask"]}
    np.testing.assert_allclose(loss({**plain, **goal}, hidden), loss(plain, hidden), rtol=1e-6)
    np.testing.assert_allclose(loss({**plain, **goal}, shown), loss(as_plain, shown), rtol=1e-6)
    assert abs(float(loss({**plain, **goal}, shown)) - float(loss(plain, shown))) > 1e-3


def test_init_scheme_draws_flax_defaults_for_the_sim_recipes():
    """`init_scheme="flax"` (the sim recipes) draws LeCun-normal kernels and zero biases; "torch" (the
    default, `nomad`) PyTorch's uniform kernels and biases, the reference's parameter tree either way."""
    import jax

    from nomad_jax.training.state import initial_params

    torch_init = initial_params(get_train_config("tiny"))
    flax_init = initial_params(get_train_config("tiny", init_scheme="flax"))
    assert jax.tree.structure(torch_init) == jax.tree.structure(flax_init)
    t, f = torch_init["params"]["dist_pred_net"]["network_0"], flax_init["params"]["dist_pred_net"]["network_0"]
    bound = 1 / np.sqrt(t["kernel"].shape[0])
    assert np.abs(t["kernel"]).max() <= bound and np.abs(t["bias"]).max() > 0
    assert np.all(f["bias"] == 0) and np.abs(f["kernel"]).max() > bound  # a normal's tails pass the bound
    assert abs(float(np.std(f["kernel"])) - bound) < 0.25 * bound  # LeCun normal: std 1/sqrt(fan_in)
    assert [get_train_config(n).init_scheme for n in ("nomad", "demo", "sim", "sim_large")] == \
        ["torch", "flax", "flax", "flax"]
    with pytest.raises(ValueError, match="init_scheme='xavier'"):
        get_train_config("tiny", init_scheme="xavier")


@pytest.fixture(scope="module")
def uninterrupted_run(tiny_run_config, tmp_path_factory) -> Path:
    """`tiny_run`'s configuration trained to its last step without a stop, with the closed-loop benchmark
    every 4 steps (navigation-tiny, one episode), which must not change what training computes."""
    import dataclasses

    from nomad_jax.training.loop import train

    cfg = dataclasses.replace(tiny_run_config, sim_eval=ClosedLoopEval(every=4, benchmarks=("navigation-tiny",),
                                                                      episodes=1))
    wd = tmp_path_factory.mktemp("uninterrupted") / "run"
    train(cfg, wd, resume=False)
    return wd


def test_freed_heap_goes_back_to_the_os_after_a_compile():
    """What `compile_train_step` does after compiling: 200 MB of small heap blocks freed under a block still
    held stay resident in glibc's arenas until `release_freed_memory` hands them back."""
    import ctypes
    import ctypes.util

    from nomad_jax.hostmem import release_freed_memory

    libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
    if not hasattr(libc, "malloc_trim"):
        pytest.skip("not glibc: no malloc_trim")
    libc.malloc.restype, libc.free.argtypes = ctypes.c_void_p, [ctypes.c_void_p]

    def rss_mb():
        return next(int(line.split()[1]) for line in open("/proc/self/status") if line.startswith("VmRSS")) / 1024

    blocks = [libc.malloc(4000) for _ in range(50_000)]
    for b in blocks:
        ctypes.memset(b, 1, 4000)  # touched: resident
    keep = libc.malloc(4000)  # above them, so the heap's top cannot shrink on its own
    for b in blocks:
        libc.free(b)
    before = rss_mb()
    assert release_freed_memory()
    assert before - rss_mb() > 100
    libc.free(keep)


def test_the_compiled_step_is_the_one_program_step():
    """`compile_train_step` runs the gradients and the update as two programs (for the compiler's peak
    memory): two steps of it give `train_step`'s losses, parameters, EMA, optimizer state and key."""
    import jax
    import jax.numpy as jnp

    from nomad_jax.training.batches import synthetic_batch
    from nomad_jax.training.mesh import batch_sharding, make_mesh
    from nomad_jax.training.state import create_state, make_optimizer
    from nomad_jax.training.step import Objective, compile_train_step, train_step

    cfg = get_train_config("tiny")
    mesh = make_mesh()
    state, shardings = create_state(cfg, mesh)
    batch = jax.device_put(synthetic_batch(cfg, cfg.batch_size), batch_sharding(mesh))
    objective, tx = Objective.of(cfg), make_optimizer(cfg)
    one = jax.jit(lambda st, b, lr: train_step(st, b, lr, objective, tx, cfg.ema_power, cfg.ema_max_decay))
    two = compile_train_step(cfg, mesh, shardings, state, batch)
    a = b = state
    for lr in (1e-3, 5e-4):
        a, ma = one(a, batch, jnp.float32(lr))
        b, mb = two(b, batch, jnp.float32(lr))
        assert set(ma) == set(mb)
        for k in ma:
            np.testing.assert_allclose(float(mb[k]), float(ma[k]), rtol=1e-6 if k == "grad_norm" else 0, err_msg=k)
    assert int(b.step) == int(a.step) == 2
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        np.testing.assert_allclose(np.asarray(y), np.asarray(x), rtol=1e-6, atol=1e-7)
    assert two.flops() > 0 and two.temp_bytes() > 0


def test_batches_go_to_the_devices_two_ahead_in_order():
    """The loop's batches: each host batch placed once, in order, two on the devices while a step runs
    (its own and the next)."""
    import jax

    from nomad_jax.training.batches import MODEL_KEYS, on_device

    pulled = []

    def local():
        for i in range(5):
            pulled.append(i)
            yield {k: np.full((2, 3), i) for k in MODEL_KEYS}

    sharding = jax.sharding.SingleDeviceSharding(jax.devices()[0])
    got = []
    for b in on_device(local(), sharding):
        got.append(int(b["obs"][0, 0]))
        assert isinstance(b["obs"], jax.Array) and len(pulled) == min(5, len(got) + 1)  # this one, the next
    assert got == list(range(5))


def test_resume_reproduces_uninterrupted_run(tiny_run, tiny_run_config, uninterrupted_run, tmp_path):
    """`tiny_run` ("killed" right after saving step 4) resumed to the end has the uninterrupted run's losses
    at every step, and the signal handlers training installed are given back."""
    import shutil
    import signal

    from nomad_jax.training.loop import train

    part = tmp_path / "part"
    shutil.copytree(tiny_run, part)
    handlers = signal.getsignal(signal.SIGTERM), signal.getsignal(signal.SIGINT)
    train(tiny_run_config, part, resume=True)
    assert (signal.getsignal(signal.SIGTERM), signal.getsignal(signal.SIGINT)) == handlers  # given back
    a, b = _losses(uninterrupted_run), _losses(part)
    assert sorted(a) == list(range(1, 7)) and sorted(b) == list(range(1, 7))
    for step in range(1, 7):
        assert a[step] == pytest.approx(b[step], rel=1e-5), step
    assert (part / "checkpoints" / "6").is_dir()


def test_bfloat16_activations_train_within_a_band_of_float32(tiny_run_config, tmp_path):
    """compute_dtype="bfloat16" (the accelerators' default): the parameters and the optimizer stay
    float32, and a short tiny run's losses stay within 1% of the float32 run's at every step (measured:
    0.3% at most)."""
    import dataclasses

    import jax

    from nomad_jax.artifacts import restore_numpy
    from nomad_jax.training.loop import train

    for dt in ("float32", "bfloat16"):
        train(dataclasses.replace(tiny_run_config, compute_dtype=dt, test_eval=OfflineEval(every=0), checkpoint_every=100),
              tmp_path / dt, resume=False)
    a, b = _losses(tmp_path / "float32"), _losses(tmp_path / "bfloat16")
    assert sorted(a) == sorted(b) == list(range(1, 7))
    for step in a:
        assert b[step] == pytest.approx(a[step], rel=0.01), (step, a[step], b[step])
    assert any(b[s] != a[s] for s in a)  # the bfloat16 run did compute in bfloat16
    tree, _ = restore_numpy(tmp_path / "bfloat16")
    assert {str(x.dtype) for x in jax.tree.leaves((tree["params"], tree["opt_state"]))} <= {"float32", "int32"}


@pytest.mark.slow
def test_checkpoint_restores_on_another_device_count(tmp_path):
    """A state saved from one device restores onto 8 simulated devices with FSDP-sharded parameters:
    every leaf equal to what was saved, and placed on the new run's shardings."""
    import jax

    from nomad_jax.training.checkpoints import Checkpointer
    from nomad_jax.training.mesh import make_mesh
    from nomad_jax.training.state import create_state, unpacked

    cfg = get_train_config("tiny")
    state, _ = create_state(cfg, make_mesh())
    state = state.replace(step=state.step + 7, params=jax.tree.map(lambda x: x + 1, state.params))
    ckpt = Checkpointer(tmp_path, keep=1, every=1)
    ckpt.save(7, unpacked(state), {"format": "test"})
    ckpt.close()
    code = textwrap.dedent(f"""
        import jax, numpy as np
        jax.config.update("jax_num_cpu_devices", 8)
        from nomad_jax.artifacts import restore_numpy
        from nomad_jax.training.checkpoints import Checkpointer
        from nomad_jax.training.config import get_train_config
        from nomad_jax.training.mesh import make_mesh
        from nomad_jax.training.state import create_state, packed, saved_form, unpacked
        cfg = get_train_config("tiny", fsdp=2, fsdp_min_size={TINY_SHARDED})
        mesh = make_mesh(cfg.fsdp)
        fresh, shardings = create_state(cfg, mesh)
        ckpt = Checkpointer("{tmp_path}")
        _, tree, _ = ckpt.restore(saved_form(fresh, mesh, cfg.fsdp_min_size))
        ckpt.close()
        got = packed(tree, fresh, shardings)
        saved, _ = restore_numpy("{tmp_path}")
        assert int(got.step) == 7 and int(saved["step"]) == 7
        for a, b in zip(jax.tree.leaves(unpacked(got).params), jax.tree.leaves(saved["params"])):
            np.testing.assert_array_equal(np.asarray(a), b)
        placed = [a.sharding == s for a, s in zip(jax.tree.leaves(got), jax.tree.leaves(shardings))]
        sharded = sum(not a.sharding.is_fully_replicated for a in jax.tree.leaves(tree.params))
        layout = got.params.layout
        in_sharded = sum(layout.groups[s.group].sharded for s in layout.slots)
        assert all(placed) and sharded >= 4 and in_sharded == sharded, (sum(placed), len(placed), sharded, in_sharded)
        assert any(not a.sharding.is_fully_replicated for a in jax.tree.leaves(got.params))
        print("ok", len(placed), sharded)
    """)
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO, timeout=600)
    assert r.returncode == 0 and "ok" in r.stdout, r.stderr[-3000:]


def test_wandb_gets_the_logged_metrics(tmp_path, monkeypatch):
    """--wandb: the run's config at init, every logged step's metrics, finish at close (a stand-in module:
    the real one needs an account and a network)."""
    from nomad_jax.training.loop import Logger

    calls = []
    run = SimpleNamespace(log=lambda m, step: calls.append(("log", step, m)), finish=lambda: calls.append(("finish",)))
    fake = SimpleNamespace(init=lambda **kw: calls.append(("init", kw)) or run)
    monkeypatch.setitem(sys.modules, "wandb", fake)
    cfg = get_train_config("tiny")
    logger = Logger(tmp_path, cfg, use_wandb=True)
    logger.log(3, {"loss": 0.5})
    logger.close()
    assert calls[0][0] == "init" and calls[0][1]["config"]["batch_size"] == cfg.batch_size
    assert calls[1:] == [("log", 3, {"loss": 0.5}), ("finish",)]


def test_refuses_non_empty_workdir(tmp_path, capsys):
    from nomad_jax.train import main

    (tmp_path / "something").write_text("x")
    assert main(["--config", "tiny", "--workdir", str(tmp_path)]) == 2
    assert "is not empty; pass --resume" in capsys.readouterr().err


@pytest.mark.parametrize("args,message", [
    (["--config", "tinny"], "did you mean 'tiny'"),
    (["lrr=1e-3"], "unknown override key 'lrr' (did you mean 'lr'?)"),
    (["lr=fast"], "override lr='fast': expected float"),
    (["model.image_size=64"], "override model.image_size=64: expected tuple"),
    (["model.image_size=(64,)"], "model image_size=(64,): must be (height, width)"),
    (["--steps", "0"], "steps=0 (must be an integer >= 1)"),
    (["batch_size=0"], "batch_size=0"),
    (["--data", "/no/such/dataset"], "unknown dataset '/no/such/dataset'"),
    (["--init-from", "/no/such/model"], "/no/such/model"),
])
def test_a_bad_start_is_one_line_and_leaves_nothing(minisim_tiny, tmp_path, capsys, args, message):
    """Typos and bad inputs fail in one line naming the flag or key, and a failed start writes nothing,
    not even the workdir (so the retry is not refused as 'not empty')."""
    from nomad_jax.train import main

    wd = tmp_path / "run"
    base = ["--config", "tiny", "--workdir", str(wd), "--data", str(minisim_tiny)]
    assert main(base + args) == 2
    err = capsys.readouterr().err
    assert message in err and len(err.strip().splitlines()) == 1, err
    assert not wd.exists(), sorted(wd.iterdir())


def test_workdir_that_is_a_file_is_refused(tmp_path, capsys):
    from nomad_jax.train import main

    (tmp_path / "f").write_text("x")
    assert main(["--config", "tiny", "--workdir", str(tmp_path / "f")]) == 2
    assert "is a file" in capsys.readouterr().err


def _fake_run(tmp_path, cfg, step_fn, evaluators=()):
    """A Run around a stand-in step: the real loop, checkpointer and logger, no model."""
    from nomad_jax.training.checkpoints import Checkpointer
    from nomad_jax.training.loop import Logger, Run

    ckpt = Checkpointer(tmp_path, keep=10, every=cfg.checkpoint_every)
    return Run(cfg, step_fn, iter(lambda: {}, None), ckpt, {"format": "test"}, Logger(tmp_path, cfg, False),
               SimpleNamespace(reached=lambda step: False, notice=None), tuple(evaluators))


def test_init_from_another_models_contract_is_refused_naming_both_values(tmp_path):
    """Fine-tuning a 32 px model on a 48 px run: refused before anything is built, both values named."""
    from nomad_jax.artifacts import save_model
    from nomad_jax.models import init_variables
    from nomad_jax.training.state import initial_params

    cfg = get_train_config("tiny").model
    save_model(tmp_path / "m", cfg, init_variables(cfg, 0))
    run = get_train_config("tiny", init_from=str(tmp_path / "m"), **{"model.image_size": (48, 48)})
    with pytest.raises(ValueError, match=r"model.image_size is \(32, 32\) there but \(48, 48\) in this run"):
        initial_params(run)
    assert initial_params(get_train_config("tiny", init_from=str(tmp_path / "m")))["params"].keys()


def test_nan_loss_stops_with_message(tmp_path):
    """The real loop with a step that goes NaN at step 3 (logging only every 100 steps): it raises at the
    next checkpoint step, and only the good step 2 is saved."""
    import jax.numpy as jnp

    from nomad_jax.training.loop import loop

    cfg = get_train_config("tiny", checkpoint_every=2, log_every=100, **{"test_eval.every": 100})
    step_fn = lambda s, b, lr: ({"w": s["w"] + 1}, {"loss": jnp.where(s["w"][0] >= 2, jnp.nan, 1.0)})  # noqa: E731
    run = _fake_run(tmp_path, cfg, step_fn)
    with pytest.raises(FloatingPointError, match="loss is nan at step 4.*last good checkpoint is step 2"):
        loop(run, {"w": jnp.zeros(3)}, 0, 6)
    run.ckpt.close()
    run.logger.close()
    assert (tmp_path / "checkpoints" / "2").is_dir() and not (tmp_path / "checkpoints" / "4").exists()


def test_evaluates_every_eval_every_steps_whatever_log_every(tmp_path):
    """log_every=4, eval_every=6 over 12 steps: evaluations at 6 and 12 (not only where both divide),
    training metrics at 4, 6, 8, 12; the step's learning rate follows the schedule."""
    import jax.numpy as jnp

    from nomad_jax.training.loop import loop

    cfg = get_train_config("tiny", steps=12, log_every=4, checkpoint_every=100, **{"test_eval.every": 6})
    seen = []
    step_fn = lambda s, b, lr: ({"w": s["w"] + 1, "lr": lr}, {"loss": jnp.float32(1.0)})  # noqa: E731

    def evaluate(state):
        seen.append(int(state["w"][0]))
        return {"eval_metric": 1.0}

    run = _fake_run(tmp_path, cfg, step_fn, [(cfg.test_eval.every, evaluate)])
    loop(run, {"w": jnp.zeros(1), "lr": jnp.float32(0)}, 0, 12)
    run.ckpt.close()
    run.logger.close()
    records = [json.loads(line) for line in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    assert seen == [6, 12]
    assert [r["step"] for r in records] == [4, 6, 8, 12]
    assert [r["step"] for r in records if "eval_metric" in r] == [6, 12]
    sched = lr_schedule(cfg)
    assert all(r["lr"] == pytest.approx(float(sched(r["step"] - 1))) for r in records)
    assert all(r["samples_per_s"] > 0 for r in records)


def _command(module: str, processes: int = 1) -> list[str]:
    """`python -m module`, or that module in N processes through launch/local.py; arguments follow."""
    if processes == 1:
        return [sys.executable, "-m", module]
    return [sys.executable, str(REPO / "launch" / "local.py"), "--num-processes", str(processes), "--module", module,
            "--"]


def _distributed_check(out: Path, *args: str, processes: int = 1) -> dict:
    cmd = [*_command("nomad_jax.training.distributed_check", processes), "--out", str(out), "--watchdog", "420",
           *args]
    r = subprocess.run(cmd, capture_output=True, text=True, cwd=REPO, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    return json.loads(out.read_text())


@pytest.fixture(scope="module")
def one_process(tmp_path_factory) -> dict:
    """Losses of the distributed check's fixed global batch on one process and one device."""
    return _distributed_check(tmp_path_factory.mktemp("one") / "one.json")


@pytest.mark.slow
def test_two_processes_agree_with_one(one_process, tmp_path):
    """Two CPU processes (jax.distributed over loopback) train on one global batch like one process.
    The workers inherit the suite's persistent compilation cache (conftest), which made them deadlock
    before `init_distributed` turned it off for multi-process CPU runs. They dump their stacks and exit
    if they run past the watchdog, so a stuck collective shows where it is instead of hanging the suite."""
    two = _distributed_check(tmp_path / "two.json", processes=2)
    assert (one_process["processes"], two["processes"]) == (1, 2)
    np.testing.assert_allclose(one_process["loss"], two["loss"], rtol=1e-5)
    np.testing.assert_allclose(one_process["grad_norm"], two["grad_norm"], rtol=1e-4)


@pytest.mark.slow
def test_fsdp_mesh_agrees_with_one_device(one_process, tmp_path):
    """Parameters and optimizer state sharded over an fsdp axis (a 4 x 2 mesh of simulated CPU devices,
    the batch split over all 8) train like replicated parameters on one device; the largest leaves
    really are sharded."""
    fsdp = _distributed_check(tmp_path / "fsdp.json", "--cpu-devices", "8", "--fsdp", "2", f"fsdp_min_size={TINY_SHARDED}")
    assert (fsdp["devices"], fsdp["fsdp"], one_process["sharded_param_leaves"]) == (8, 2, 0)
    assert fsdp["sharded_param_leaves"] >= 4
    np.testing.assert_allclose(one_process["loss"], fsdp["loss"], rtol=1e-5)
    np.testing.assert_allclose(one_process["grad_norm"], fsdp["grad_norm"], rtol=1e-4)


def test_multi_process_cpu_runs_compile_without_the_persistent_cache(monkeypatch):
    """The guard behind the two-process test: with more than one CPU process, JAX's persistent cache is
    switched off (a cached and a freshly compiled executable never meet in their collectives)."""
    import jax

    from nomad_jax.training import processes

    monkeypatch.setattr(jax, "process_count", lambda: 2)
    before = jax.config.jax_enable_compilation_cache
    try:
        jax.config.update("jax_enable_compilation_cache", True)
        processes.init_distributed()
        assert jax.config.jax_enable_compilation_cache is False
    finally:
        jax.config.update("jax_enable_compilation_cache", before)


def _run_until(cmd: list[str], metrics: Path, lines: int, sig: int, log: Path, timings: list | None = None) -> int:
    """Start cmd, wait until `metrics` has `lines` lines, send `sig`; the return code (and, in `timings`,
    the seconds from the signal to the exit). Output goes to a file, not a pipe, since nobody reads
    while the run goes."""
    import time

    with open(log, "a") as err:
        p = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.DEVNULL, stderr=err, text=True)
        deadline = time.time() + 500
        count = lambda: len(metrics.read_text().splitlines()) if metrics.exists() else 0  # noqa: E731
        while time.time() < deadline and p.poll() is None and count() < lines:
            time.sleep(0.5)
        t = time.time()
        p.send_signal(sig)
        rc = p.wait(timeout=300)
        if timings is not None:
            timings.append(time.time() - t)
        return rc


def _train_cmd(data, wd, processes: int = 1) -> list[str]:
    return [*_command("nomad_jax.train", processes), "--config", "tiny", "--workdir", str(wd), "--data", str(data),
            "--steps", "100000", "checkpoint_every=2", "log_every=1", "test_eval.every=1000"]


def _records(metrics: Path) -> list[tuple[int, float]]:
    return [(r["step"], r["loss"]) for r in map(json.loads, metrics.read_text().splitlines())]


def _saved_steps(workdir: Path) -> list[int]:
    return sorted(int(d.name) for d in (workdir / "checkpoints").iterdir() if d.name.isdigit())


@pytest.mark.slow
def test_sigkill_then_resume_continues_the_same_run(minisim_tiny, tmp_path):
    """A run killed with SIGKILL (checkpoints every 2 steps, one maybe half-written) resumes from its last
    complete checkpoint and recomputes the steps it had run past it with the same losses; SIGTERM then
    saves the current step and exits cleanly."""
    import signal

    wd, log = tmp_path / "run", tmp_path / "stderr.txt"
    m = wd / "metrics.jsonl"
    assert _run_until(_train_cmd(minisim_tiny, wd), m, 5, signal.SIGKILL, log) == -signal.SIGKILL
    first = dict(_records(m))
    n_first = len(first)
    assert _run_until(_train_cmd(minisim_tiny, wd) + ["--resume"], m, n_first + 4, signal.SIGTERM, log) == 0, \
        log.read_text()[-3000:]
    second = _records(m)[n_first:]
    restored = second[0][0] - 1
    assert restored >= 2 and restored % 2 == 0 and restored < max(first)
    again = [(step, loss) for step, loss in second if step in first]
    assert again and all(loss == pytest.approx(first[step], rel=1e-5) for step, loss in again), (first, second)
    assert log.read_text().count("preempted (SIGTERM): saved step") == 1
    saved = _saved_steps(wd)
    assert saved[-1] == second[-1][0]


@pytest.mark.slow
def test_sigterm_stops_two_processes_at_one_step(minisim_tiny, tmp_path):
    """Preemption of a two-process job (SIGTERM to the launcher, which passes it on): the processes agree
    on the step through JAX's preemption service, save it together and exit cleanly; only process 0
    writes the metrics."""
    import signal

    wd, log = tmp_path / "run", tmp_path / "stderr.txt"
    m = wd / "metrics.jsonl"
    assert _run_until(_train_cmd(minisim_tiny, wd, processes=2), m, 3, signal.SIGTERM, log) == 0, \
        log.read_text()[-3000:]
    text = log.read_text()
    assert text.count("preempted (SIGTERM): saved step") == 2, text[-3000:]
    saved = _saved_steps(wd)
    assert saved and saved[-1] >= 3 and [s for s, _ in _records(m)] == list(range(1, saved[-1] + 1))


@pytest.mark.slow
def test_ctrl_c_saves_and_stops_promptly(minisim_tiny, tmp_path):
    """SIGINT to a long run (it used to keep training for minutes): it saves the current step and exits 0
    within seconds, like a preemption."""
    import signal

    wd, log, took = tmp_path / "run", tmp_path / "stderr.txt", []
    m = wd / "metrics.jsonl"
    assert _run_until(_train_cmd(minisim_tiny, wd), m, 3, signal.SIGINT, log, took) == 0, log.read_text()[-3000:]
    assert took[0] < 30 and "preempted (SIGINT): saved step" in log.read_text()
    assert _saved_steps(wd)[-1] == _records(m)[-1][0]


def test_a_failure_with_the_pipeline_running_ends_the_process(minisim_tiny, tmp_path):
    """An error raised while the input pipeline is in full flight (here: placing the third batch) ends
    the process with the error and a non-zero status, instead of hanging in the tf.data iterator's
    teardown (its in-flight `numpy_function` calls need the GIL the teardown holds)."""
    code = textwrap.dedent(f"""
        import nomad_jax.training.batches as B
        import nomad_jax.training.loop as L
        from nomad_jax.training.config import get_train_config
        place, calls = B.to_global, []
        def fail(batch, sharding):
            calls.append(1)
            if len(calls) == 3:
                raise RuntimeError("batch failed on purpose")
            return place(batch, sharding)
        B.to_global = fail
        # A stand-in for the compiled step: the failure is about the pipeline, not the model.
        zero = dict.fromkeys(("loss", "diffusion_loss", "dist_loss"), 0.0)
        L.compile_train_step = lambda *a, **k: lambda state, batch, lr: (state, zero)
        L.train(get_train_config("tiny", **{{"data.datasets": ("{minisim_tiny}",)}}), "{tmp_path / 'run'}", False)
    """)
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO, timeout=420)
    assert r.returncode != 0 and "batch failed on purpose" in r.stderr, r.stderr[-2000:]


def _damage(run: Path, dst: Path, how: str) -> Path:
    """A copy of `run` whose newest checkpoint (step 4) cannot be read back."""
    import shutil

    shutil.copytree(run, dst)
    state = dst / "checkpoints" / "4" / "state"
    if how == "non-finite EMA weights":  # a step written before saves were checked for NaN
        import jax
        import numpy as np
        import orbax.checkpoint as ocp

        from nomad_jax.artifacts import CHECKPOINT_ITEMS, restore_numpy

        tree, meta = restore_numpy(dst, step=4)
        flat, treedef = jax.tree_util.tree_flatten_with_path(tree)
        i = next(i for i, (path, leaf) in enumerate(flat) if "ema" in jax.tree_util.keystr(path).lower()
                 and np.asarray(leaf).dtype == np.float32 and np.asarray(leaf).size > 1)
        leaves = [np.array(leaf) for _, leaf in flat]
        leaves[i].flat[0] = np.nan
        shutil.rmtree(state.parent)
        mgr = ocp.CheckpointManager(dst / "checkpoints", item_names=CHECKPOINT_ITEMS)
        mgr.save(4, args=ocp.args.Composite(state=ocp.args.StandardSave(jax.tree_util.tree_unflatten(treedef, leaves)),
                                             meta=ocp.args.JsonSave(meta)), force=True)
        mgr.wait_until_finished()
        mgr.close()
    elif how == "truncated array file":
        files = [p for p in state.rglob("*") if p.is_file() and "_METADATA" not in p.name and p.stat().st_size > 1000]
        biggest = max(files, key=lambda p: p.stat().st_size)
        biggest.write_bytes(biggest.read_bytes()[: biggest.stat().st_size // 3])
    else:
        (state / "_METADATA").unlink()
    return dst


@pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")  # orbax's abandoned reads
@pytest.mark.parametrize("how", ["truncated array file", "missing _METADATA", "non-finite EMA weights"])
def test_an_unreadable_newest_checkpoint_falls_back_with_a_warning(tiny_run, tmp_path, how, caplog):
    """Evaluation and export readers (`load_model` on a workdir) name the unreadable step and use the
    previous complete one, never silently."""
    from nomad_jax.artifacts import restore_numpy

    wd = _damage(tiny_run, tmp_path / "run", how)
    with caplog.at_level("WARNING"):
        state, _ = restore_numpy(wd)
    assert int(state["step"]) == 2
    assert "checkpoint step 4" in caplog.text and "unreadable" in caplog.text
    if how == "non-finite EMA weights":
        assert "has non-finite values (NaN or inf) in 1 arrays" in caplog.text


@pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")  # orbax's abandoned reads
@pytest.mark.parametrize("how", ["truncated array file", "non-finite EMA weights"])
def test_resume_past_an_unreadable_checkpoint(tiny_run, tiny_run_config, tmp_path, caplog, how):
    """--resume restores step 2, moves the damaged step 4 aside (not deleted) and trains to the end."""
    from nomad_jax.training.loop import train

    wd = _damage(tiny_run, tmp_path / "run", how)
    with caplog.at_level("WARNING"):
        train(tiny_run_config, wd, resume=True)
    assert "checkpoint step 4" in caplog.text
    assert list((wd / "checkpoints").glob("unreadable-4-*")) and _saved_steps(wd)[-1] == 6
    steps = [s for s, _ in _records(wd / "metrics.jsonl")]
    assert steps == [1, 2, 3, 4, 3, 4, 5, 6]


def test_resume_with_another_model_config_changes_nothing(tiny_run, tmp_path, capsys):
    """A --resume whose model config differs from the run's, or that asks for fewer steps than were made,
    fails before writing (config.json and the checkpoints kept); one at the saved step says so."""
    import shutil

    from nomad_jax.train import main

    wd = tmp_path / "run"
    shutil.copytree(tiny_run, wd)
    before, saved = (wd / "config.json").read_text(), _saved_steps(wd)
    data = json.loads(before)["data"]["datasets"][0]
    assert main(["--config", "tiny", "--workdir", str(wd), "--data", data, "--resume", "model.num_layers=2"]) == 2
    assert "model.num_layers is 1 there but 2 in this run" in capsys.readouterr().err
    assert main(["--config", "tiny", "--workdir", str(wd), "--data", data, "--resume", "--steps", "2"]) == 2
    assert "already at step 4, past --steps 2" in capsys.readouterr().err
    assert main(["--config", "tiny", "--workdir", str(wd), "--data", data, "--resume", "--steps", "4"]) == 0
    assert "nothing to train" in capsys.readouterr().err
    assert (wd / "config.json").read_text() == before and _saved_steps(wd) == saved


def test_a_resume_that_changes_what_labels_mean_is_refused_and_other_changes_are_said(tiny_run, tmp_path, capsys,
                                                                                    caplog):
    """--resume with data.waypoint_spacing changed (the label units) is refused naming the field, before
    anything is written; with lr changed it goes on, says so, and keeps the earlier config.json. A
    workdir inside its own dataset is refused."""
    import shutil

    from nomad_jax.train import main

    wd = tmp_path / "run"
    shutil.copytree(tiny_run, wd)
    before, saved = (wd / "config.json").read_text(), _saved_steps(wd)
    data = json.loads(before)["data"]["datasets"][0]
    base = ["--config", "tiny", "--workdir", str(wd), "--data", data, "--resume", "--steps", "5",
            "data.max_goal_distance=15"]  # the run's own override
    assert main(base + ["data.waypoint_spacing=2"]) == 2
    err = capsys.readouterr().err
    assert "data.waypoint_spacing is 1 there but 2 in this run (they change what the labels mean" in err
    assert (wd / "config.json").read_text() == before and _saved_steps(wd) == saved
    assert main(base + ["lr=0.002"]) == 0
    assert "resuming" in caplog.text and "lr: " in caplog.text and "-> 0.002" in caplog.text
    assert (wd / "config.before-step-4.json").read_text() == before
    assert json.loads((wd / "config.json").read_text())["lr"] == 0.002
    assert main(["--config", "tiny", "--workdir", str(tmp_path / "d" / "run"), "--data", str(tmp_path / "d")]) == 2
    shutil.copytree(data, tmp_path / "d")
    assert main(["--config", "tiny", "--workdir", str(tmp_path / "d" / "run"), "--data", str(tmp_path / "d")]) == 2
    assert f"--workdir {tmp_path / 'd' / 'run'} overlaps the input {tmp_path / 'd'}" in capsys.readouterr().err
    assert not (tmp_path / "d" / "run").exists()


def test_periodic_closed_loop_evaluation_is_logged(uninterrupted_run):
    """sim_eval.every: the simulator benchmark runs on the EMA weights during training (its own block of
    unseen worlds) and its scores land in metrics.jsonl beside the offline metrics, with episode pictures."""
    records = {r["step"]: r for r in map(json.loads, (uninterrupted_run / "metrics.jsonl").read_text().splitlines())}
    sim = {s: r["sim navigation-tiny success_rate"] for s, r in records.items() if "sim navigation-tiny success_rate" in r}
    assert sorted(sim) == [4, 6] and all(0 <= v <= 1 for v in sim.values())
    assert "sim navigation-tiny spl" in records[4] and "diffusion_eval_loss (no masking) (test)" in records[6]
    assert (uninterrupted_run / "sim_eval" / "4" / "navigation-tiny" / "episode_000.png").is_file()


def test_dagger_rounds_run_as_resumable_stages_of_one_command(minisim_tiny, tmp_path):
    """`dagger.rounds=1`: the schedule in WORKDIR/base, branches from its policy in WORKDIR/dagger1/data,
    the fine-tune on both (half and half, from the base's weights) in WORKDIR itself. Stopped inside the
    fine-tune and resumed, it neither retrains the base nor collects again."""
    from nomad_jax.artifacts import read_run_config, saved_steps
    from nomad_jax.recipe import run_recipe
    from nomad_jax.training.config import get_train_config

    cfg = get_train_config("tiny", **{"data.datasets": (str(minisim_tiny),), "steps": 2, "dagger.rounds": 1,
                                      "dagger.tasks": 1, "dagger.test_tasks": 1, "dagger.kinds": ("navigation-tiny",),
                                      "dagger.max_ticks": 12, "dagger.fork_ticks": 16, "dagger.steps": 3})
    wd = tmp_path / "run"
    run_recipe(cfg, wd, resume=False, stop_at=1)
    data = wd / "dagger1" / "data" / "nomad_conversion.json"
    meta = json.loads(data.read_text())
    assert saved_steps(wd / "base")[-1] == 2 and saved_steps(wd)[-1] == 1
    assert meta["image_size"] == [48, 64] and meta["num_steps"]["train"] > 0  # the base data's camera
    written = {p: p.stat().st_mtime_ns for p in [data, *(wd / "base").rglob("*")] if p.is_file()}
    run_recipe(cfg, wd, resume=True)
    assert saved_steps(wd)[-1] == 3
    assert all(p.stat().st_mtime_ns == t for p, t in written.items())  # neither retrained nor collected again
    final = read_run_config(wd)
    assert final["init_from"] == str((wd / "base").absolute()) and final["lr"] == cfg.dagger.lr
    assert final["data"]["datasets"] == [str(minisim_tiny), str((wd / "dagger1" / "data").absolute())]
    assert final["data"]["weights"] == [0.5, 0.5] and final["dagger"]["rounds"] == 0


def test_a_stage_stopped_early_ends_the_recipe_there(minisim_tiny, tmp_path, monkeypatch):
    """A base stage that stops before its last step (preempted) is not followed by a round collected
    from its unfinished policy."""
    from nomad_jax import recipe
    from nomad_jax.training import loop
    from nomad_jax.training.config import get_train_config

    cfg = get_train_config("tiny", **{"data.datasets": (str(minisim_tiny),), "dagger.rounds": 2})
    calls = []
    monkeypatch.setattr(loop, "train", lambda c, wd, *a, **k: calls.append(wd) or {})  # saves nothing
    monkeypatch.setattr(recipe, "collect", lambda *a: calls.append("collect"))
    recipe.run_recipe(cfg, tmp_path / "run", resume=False)
    assert calls == [(tmp_path / "run" / "base").absolute()]
    assert [s.name for s in recipe.stages(cfg, tmp_path / "run")] == ["base", "dagger1", "dagger2"]
    assert recipe.stages(cfg, tmp_path / "run")[2].cfg.data.weights == (0.5, 0.25, 0.25)


def test_a_tuple_override_takes_any_length():
    """`model.convnet_widths=(8,16,32)` is a three-stage backbone, with the parameters to match."""
    import jax

    from nomad_jax.cli import parse_overrides
    from nomad_jax.models.nomad import param_shapes
    from nomad_jax.training.config import get_train_config

    cfg = get_train_config("tiny", **parse_overrides(["model.convnet_widths=(8,16,32)"]))
    assert cfg.model.convnet_widths == (8, 16, 32)
    convs = {k for k in param_shapes(cfg.model)["params"]["vision_encoder"]["obs_encoder"]}
    assert {"conv_0", "conv_1", "conv_2"} <= convs and "conv_3" not in convs, convs
    assert jax.tree.leaves(param_shapes(cfg.model))


def test_a_config_of_an_earlier_version_reads_in_todays_fields():
    """A run recorded with the flat evaluation fields (eval_every, sim_eval_*) resumes with no change
    reported, and the old override keys still set the new fields."""
    from nomad_jax.training.config import TrainConfig
    from nomad_jax.training.state import resume_changes

    cfg = get_train_config("tiny", **{"sim_eval.every": 4})
    old = json.loads(json.dumps(cfg.to_dict()))
    test, sim = old.pop("test_eval"), old.pop("sim_eval")
    old.update(eval_every=test["every"], eval_batches=test["batches"], eval_sampling=test["sampling"],
               sim_eval_every=sim["every"], sim_eval_benchmarks=sim["benchmarks"], sim_eval_episodes=sim["episodes"],
               sim_eval_worlds=sim["worlds"])
    assert TrainConfig.from_dict(old) == cfg
    assert resume_changes(old, cfg, "--resume") == []
    assert get_train_config("tiny", eval_every=7, sim_eval_episodes=2).test_eval.every == 7
    assert get_train_config("tiny", sim_eval_episodes=2).sim_eval.episodes == 2


def test_the_run_evaluates_what_its_config_names():
    """One evaluator per evaluation entry whose `every` is set, at that period; none for `every=0`."""
    from nomad_jax.training import evals

    cfg = get_train_config("tiny")
    got = evals.evaluators(evals.Trainer(cfg, None, {}, None))
    assert [every for every, _ in got] == [cfg.test_eval.every] and cfg.sim_eval.every == 0
    never = get_train_config("tiny", **{"test_eval.every": 0})
    assert evals.evaluators(evals.Trainer(never, None, {}, None)) == ()
    with pytest.raises(ValueError, match="sim_eval.episodes must be an integer >= 1, got 0"):
        get_train_config("tiny", **{"sim_eval.episodes": 0})
