"""Numerical parity with the reference PyTorch NoMaD on its golden random-weight checkpoint."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from nomad_jax.models import NoMaD, count_params, get_model_config, init_variables, param_shapes
from nomad_jax.parity import image_from_torch, obs_from_torch, programs, reference_outputs


@pytest.fixture(scope="module")
def ours(reference_model, model_cases):
    cfg, variables = reference_model
    return reference_outputs(cfg, variables, model_cases)


@pytest.mark.parametrize("name,tol", [("encoder_out", 1e-4), ("distance_out", 1e-4), ("unet_out", 1e-4),
                                      ("sampling_out", 1e-3)])
def test_matches_reference(ours, model_cases, name, tol):
    assert ours[name].shape == model_cases[name].shape
    err = np.abs(ours[name] - model_cases[name]).max()
    assert err < tol, f"{name}: max abs error {err:.3g} >= {tol}"


def test_robot_sampler_equals_the_step_by_step_chain(reference_model, model_cases):
    """The runtime's sampler (the condition's biases computed for every step before the loop, one context
    for K samples; compiled with its own XLA options, and unrolled for export) gives the chain of
    `predict_noise` calls to 1e-5."""
    from nomad_jax.runtime.graphs import model_programs, sampler_fn

    cfg, v = reference_model
    c = jnp.asarray(model_cases["encoder_out"][:1])
    init, z = model_cases["sampling_init_noise"], model_cases["sampling_step_noise"]
    want = programs(cfg)["sample"](v, jnp.broadcast_to(c, (init.shape[0], c.shape[1])), init, z)
    for sample in (model_programs(cfg)["sample"], jax.jit(sampler_fn(cfg, unroll=True))):
        np.testing.assert_allclose(sample(v, c, init, z), want, rtol=1e-5, atol=1e-5)


def test_fixture_covers_both_mask_values(model_cases):
    assert set(model_cases["goal_hidden"].tolist()) == {True, False}


def test_chained_heads_match_reference(reference_model, model_cases):
    """Distance and sampling fed with *our* encoder output, not the reference's: the chain holds too."""
    cfg, v = reference_model
    f = programs(cfg)
    c = f["encode"](v, obs_from_torch(model_cases["obs_img"]), image_from_torch(model_cases["goal_img"]),
                    model_cases["goal_hidden"])
    d, x0 = f["distance"](v, c), f["sample"](v, c, model_cases["sampling_init_noise"], model_cases["sampling_step_noise"])
    np.testing.assert_allclose(d, model_cases["distance_out"][:, 0], atol=1e-4)
    np.testing.assert_allclose(x0, model_cases["sampling_out"], atol=1e-3)


def test_goal_hidden_context_ignores_goal(reference_model, model_cases):
    cfg, v = reference_model
    encode = programs(cfg)["encode"]
    obs = obs_from_torch(model_cases["obs_img"])
    goal = image_from_torch(model_cases["goal_img"])
    other = np.random.default_rng(0).normal(size=goal.shape).astype(np.float32) * 3
    hidden = np.ones(3, bool)
    np.testing.assert_array_equal(encode(v, obs, goal, hidden), encode(v, obs, other, hidden))
    shown = np.zeros(3, bool)
    assert (np.abs(encode(v, obs, goal, shown) - encode(v, obs, other, shown)).max(axis=1) > 1e-3).all()  # used


@pytest.mark.parametrize("readout", ["mean", "goal_plus_mean"])
def test_undirected_encoding_skips_the_goal_encoder_and_equals_a_hidden_goal(tiny_model, readout):
    """`encode_undirected` (the exploration tick) gives the goal-hidden c_t of `encode` for any goal image,
    through the transformer layers, and never reads the goal encoder's parameters."""
    import dataclasses

    cfg, v = tiny_model
    cfg = dataclasses.replace(cfg, readout=readout)
    assert cfg.num_layers > 0
    h, w = cfg.image_size
    rng = np.random.default_rng(4)
    obs = rng.normal(size=(2, cfg.num_frames, h, w, 3)).astype(np.float32)
    goal = rng.normal(size=(2, h, w, 3)).astype(np.float32) * 3
    model = NoMaD(cfg)
    params = v["params"]
    without_goal_encoder = {**params, "vision_encoder": {k: p for k, p in params["vision_encoder"].items()
                                                         if k not in ("goal_encoder", "compress_goal_enc")}}

    @jax.jit
    def both(o, g):
        hidden = model.apply(v, o, g, jnp.ones(2, bool), method=NoMaD.encode)
        return hidden, model.apply({"params": without_goal_encoder}, o, method=NoMaD.encode_undirected)

    hidden, undirected = both(obs, goal)
    np.testing.assert_allclose(undirected, hidden, rtol=1e-6, atol=1e-6)


def test_goal_readout_is_the_goal_token_when_shown_and_the_mean_when_hidden(tiny_model):
    """`readout="goal"` (the sim recipe): same parameters as the reference's mean readout; goal hidden,
    the two readouts agree (the mean over the observation tokens), goal shown they differ, and the
    goal readout still ignores a hidden goal."""
    import dataclasses

    cfg, v = tiny_model
    h, w = cfg.image_size
    rng = np.random.default_rng(2)
    obs = rng.normal(size=(4, cfg.num_frames, h, w, 3)).astype(np.float32)
    goal, other = rng.normal(size=(2, 4, h, w, 3)).astype(np.float32)
    mask = jnp.array([True, False, True, False])
    encoders = {r: jax.jit(lambda g, r=r: NoMaD(dataclasses.replace(cfg, readout=r)).apply(
        v, obs, g, mask, method=NoMaD.encode)) for r in ("mean", "goal")}
    c_mean, c_goal = encoders["mean"](goal), encoders["goal"](goal)
    np.testing.assert_allclose(c_goal[mask], c_mean[mask], rtol=1e-6, atol=1e-6)
    assert (np.abs(c_goal[~mask] - c_mean[~mask]).max(axis=1) > 1e-3).all()
    c_other = encoders["goal"](other)
    np.testing.assert_array_equal(c_other[mask], c_goal[mask])
    with pytest.raises(ValueError, match="readout='max'"):
        dataclasses.replace(cfg, readout="max")


def test_goal_plus_mean_readout_adds_the_goal_token_to_the_context_mean():
    """`readout="goal_plus_mean"`: goal hidden, c_t is the mean over the observation tokens (the goal
    readout's); goal shown, that mean plus the goal token, so with no transformer layers it is the goal
    readout's shown c_t plus its hidden one; a hidden goal is still ignored."""
    import dataclasses

    cfg = get_model_config("tiny", backbone="convnet", convnet_widths=(8, 16), num_layers=0, position_scale=0.0)
    v = init_variables(cfg, 3, "flax")
    h, w = cfg.image_size
    rng = np.random.default_rng(3)
    obs = rng.normal(size=(4, cfg.num_frames, h, w, 3)).astype(np.float32)
    goal, other = rng.normal(size=(2, 4, h, w, 3)).astype(np.float32)
    mask = jnp.array([True, False, True, False])
    enc = jax.jit(lambda r, g, m: NoMaD(dataclasses.replace(cfg, readout=r)).apply(v, obs, g, m, method=NoMaD.encode),
                  static_argnums=0)
    c_sum, c_goal, c_ctx = enc("goal_plus_mean", goal, mask), enc("goal", goal, mask), enc("goal", goal, jnp.ones(4, bool))
    np.testing.assert_allclose(c_sum[mask], c_ctx[mask], rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(c_sum[~mask], c_goal[~mask] + c_ctx[~mask], rtol=1e-5, atol=1e-5)
    assert (np.abs(c_sum[~mask] - c_goal[~mask]).max(axis=1) > 1e-3).all()
    np.testing.assert_array_equal(enc("goal_plus_mean", other, mask)[mask], c_sum[mask])
    from nomad_jax.training.config import get_train_config  # deviation "goal-token-readout": the CPU closed-loop recipe

    assert [get_train_config(n).model.readout for n in ("sim", "sim_large", "demo", "nomad")] == \
        ["goal_plus_mean", "goal", "goal", "mean"]


def test_convnet_backbone_replaces_both_efficientnets_behind_the_same_interface():
    """`backbone="convnet"` (the CPU sim recipe): both encoders become `models.convnet.ConvNet` (no
    EfficientNet parameters left), the context keeps its shape, a hidden goal is still ignored and a shown
    one used; an unknown backbone is refused by name."""
    import dataclasses

    cfg = get_model_config("tiny", backbone="convnet", convnet_widths=(8, 16))
    v = init_variables(cfg, 0)
    enc = v["params"]["vision_encoder"]
    for name in ("obs_encoder", "goal_encoder"):
        assert sorted(enc[name]) == ["conv_0", "conv_1", "norm_0", "norm_1"]
    assert enc["goal_encoder"]["conv_0"]["kernel"].shape == (3, 3, 6, 8)  # current + goal on channels
    h, w = cfg.image_size
    rng = np.random.default_rng(3)
    obs = rng.normal(size=(2, cfg.num_frames, h, w, 3)).astype(np.float32)
    goal, other = rng.normal(size=(2, 2, h, w, 3)).astype(np.float32)
    mask = jnp.array([True, False])
    encode = jax.jit(lambda g: NoMaD(cfg).apply(v, obs, g, mask, method=NoMaD.encode))
    c, c_other = encode(goal), encode(other)
    assert c.shape == (2, cfg.encoding_size)
    np.testing.assert_array_equal(c[0], c_other[0])
    assert np.abs(c[1] - c_other[1]).max() > 1e-4
    with pytest.raises(ValueError, match="backbone='resnet'"):
        dataclasses.replace(cfg, backbone="resnet")
    from nomad_jax.training.config import get_train_config  # deviation "convnet-encoders": the CPU recipe only

    assert [get_train_config(n).model.backbone for n in ("sim", "sim_large", "nomad", "demo")] == \
        ["convnet", "efficientnet", "efficientnet", "convnet"]


def test_convnet_flatten_pool_sees_where_a_feature_is_and_the_mean_does_not():
    """A turn shifts the view sideways. Shifted by a multiple of the total stride, away from the borders,
    a pattern gives the same spatially-meaned features (`convnet_pool="mean"`), while "flatten" tells the
    two apart; an unknown pool is refused by name."""
    import dataclasses

    from nomad_jax.models.convnet import ConvNet

    img = np.zeros((2, 32, 32, 3), np.float32)
    img[0, 12:16, 8:12] = img[1, 12:16, 16:20] = 1.0  # the same blob, 8 px (2 cells at stride 4) apart
    feats = {}
    for pool in ("mean", "flatten"):
        net = ConvNet((8, 16), pool, conv_impl="matmul")
        feats[pool] = np.asarray(net.apply(net.init(jax.random.PRNGKey(0), img[:1]), img))
    assert feats["mean"].shape == (2, 16) and feats["flatten"].shape == (2, 8 * 8 * 16)
    np.testing.assert_allclose(feats["mean"][0], feats["mean"][1], atol=1e-5)
    assert np.abs(feats["flatten"][0] - feats["flatten"][1]).max() > 0.1
    with pytest.raises(ValueError, match="convnet_pool='max'"):
        dataclasses.replace(get_model_config("tiny"), convnet_pool="max")


def test_without_the_position_table_the_mean_context_ignores_frame_order(tiny_model):
    """`position_scale` scales the only thing that tells the transformer which frame is which: at 0 the
    mean readout is invariant to permuting the past frames (the current one, which the goal-fusion
    encoder also sees, stays last), at the reference's 1 it is not."""
    import dataclasses

    cfg, v = tiny_model
    h, w = cfg.image_size
    rng = np.random.default_rng(3)
    obs = rng.normal(size=(2, cfg.num_frames, h, w, 3)).astype(np.float32)
    goal = rng.normal(size=(2, h, w, 3)).astype(np.float32)
    shown = jnp.zeros(2, bool)
    reversed_obs = np.concatenate([obs[:, -2::-1], obs[:, -1:]], axis=1)
    for scale, same in ((0.0, True), (1.0, False)):
        model = NoMaD(dataclasses.replace(cfg, position_scale=scale))
        enc = jax.jit(lambda o: model.apply(v, o, goal, shown, method=NoMaD.encode))  # noqa: B023
        diff = float(np.abs(enc(obs) - enc(reversed_obs)).max())
        assert (diff < 1e-5) == same, (scale, diff)
    with pytest.raises(ValueError, match="position_scale"):
        dataclasses.replace(cfg, position_scale=-1.0)


def test_a_leaky_distance_head_passes_gradient_through_units_that_are_off(tiny_model):
    """`distance_negative_slope`: 0 is the reference head (ReLU) exactly; with a hidden unit pushed below
    zero for every input, ReLU gives its weights no gradient (it is dead for good), a leaky slope does."""
    import dataclasses

    from nomad_jax.models.nomad import DistanceHead

    cfg, v = tiny_model
    head = v["params"]["dist_pred_net"]
    c = jnp.asarray(np.random.default_rng(4).normal(size=(6, cfg.encoding_size)), jnp.float32)
    off = dict(head, network_2=dict(head["network_2"], bias=jnp.asarray(head["network_2"]["bias"]).at[0].set(-1e3)))
    grads = {}
    for slope in (0.0, 0.1):
        model = NoMaD(dataclasses.replace(cfg, distance_negative_slope=slope))
        d = model.apply({"params": dict(v["params"], dist_pred_net=off)}, c, method=NoMaD.predict_distance)
        ref = DistanceHead(cfg.encoding_size).apply({"params": off}, c)
        assert (np.array_equal(d, ref)) == (slope == 0.0)
        grads[slope] = jax.grad(lambda p, s=slope: DistanceHead(cfg.encoding_size, s).apply({"params": p}, c).sum())(off)
    assert float(jnp.abs(grads[0.0]["network_2"]["kernel"][:, 0]).max()) == 0.0
    assert float(jnp.abs(grads[0.1]["network_2"]["kernel"][:, 0]).max()) > 0.0
    with pytest.raises(ValueError, match="distance_negative_slope"):
        dataclasses.replace(cfg, distance_negative_slope=1.5)


def test_nomad_preset_parameter_count():
    cfg = get_model_config("nomad")
    shapes = param_shapes(cfg)
    assert count_params(shapes) == 15_697_915


def test_train_mode_is_stochastic_and_eval_deterministic(tiny_model):
    cfg, v = tiny_model
    model = NoMaD(cfg)
    h, w = cfg.image_size
    rng = np.random.default_rng(1)
    obs = rng.normal(size=(2, cfg.num_frames, h, w, 3)).astype(np.float32)
    goal = rng.normal(size=(2, h, w, 3)).astype(np.float32)
    mask = np.array([False, True])
    enc = jax.jit(lambda: model.apply(v, obs, goal, mask, method=NoMaD.encode))
    e1, e2 = enc(), enc()
    np.testing.assert_array_equal(e1, e2)
    train = jax.jit(lambda k: model.apply(v, obs, goal, mask, True, method=NoMaD.encode, rngs={"dropout": k}))
    t1, t2 = train(jax.random.key(1)), train(jax.random.key(2))
    assert np.abs(t1 - t2).max() > 1e-4 and np.abs(t1 - e1).max() > 1e-4


def test_wrong_frame_count_is_refused(tiny_model):
    cfg, v = tiny_model
    h, w = cfg.image_size
    with pytest.raises(ValueError, match="frames"):
        NoMaD(cfg).apply(v, np.zeros((1, 2, h, w, 3)), np.zeros((1, h, w, 3)), np.zeros(1, bool),
                         method=NoMaD.encode)


def test_mish_with_one_exponential_is_the_composition_everywhere():
    """The U-Net's Mish (n / (n + 2) with n = e (e + 2)) against x tanh(softplus(x)): values and gradients
    from -100 to 100, finite where e^2 would overflow (x > 44) and at +-1e30."""
    from nomad_jax.models.layers import mish

    x = jnp.concatenate([jnp.linspace(-100.0, 100.0, 20001), jnp.array([0.0, 44.5, 88.0, 89.0, 1e30, -1e30])])
    exact = lambda v: v * jnp.tanh(jax.nn.softplus(v))  # noqa: E731
    np.testing.assert_allclose(mish(x), exact(x), rtol=1e-6, atol=1e-6)
    g, g_exact = jax.vmap(jax.grad(mish))(x), jax.vmap(jax.grad(exact))(x)
    assert bool(jnp.all(jnp.isfinite(mish(x)))) and bool(jnp.all(jnp.isfinite(g)))
    np.testing.assert_allclose(g, g_exact, rtol=1e-5, atol=1e-5)


def test_depthwise_implementations_agree():
    from nomad_jax.models.layers import DepthwiseConv2D

    x = jax.random.normal(jax.random.key(0), (2, 12, 12, 8))
    for k, s in ((3, 1), (3, 2), (5, 2), (5, 1)):
        # the shifted form's hand-written backward: the same gradients as autodiff of the grouped conv
        _assert_same_function(DepthwiseConv2D(k, s, "shift"), DepthwiseConv2D(k, s, "conv"), x)


def _assert_same_function(a, b, x):
    """Modules `a` and `b` (the same parameters) agree on `x` in outputs and in the gradients of a random
    projection of them, with respect to the parameters and to `x`."""
    p = a.init(jax.random.key(1), x)
    np.testing.assert_allclose(a.apply(p, x), b.apply(p, x), atol=1e-5)
    w = jax.random.normal(jax.random.key(2), a.apply(p, x).shape)
    grads = [jax.grad(lambda p, x, m=m: jnp.sum(m.apply(p, x) * w), argnums=(0, 1))(p, x) for m in (a, b)]
    for ga, gb in zip(jax.tree.leaves(grads[0]), jax.tree.leaves(grads[1])):
        np.testing.assert_allclose(ga, gb, atol=1e-4, rtol=1e-5)


def test_conv_implementations_agree():
    """`conv_impl`: the matmul forms (XLA:CPU) and the native convolutions (accelerators) give the same
    outputs and gradients, layer by layer (odd sizes: TF-SAME pads one more row below); every conv of the
    tiny model follows the setting."""
    import dataclasses

    from nomad_jax.models.layers import MatmulConv1D, MatmulConv2D, MatmulConvTranspose1D
    from nomad_jax.models.nomad import dummy_inputs

    x2, x1 = jax.random.normal(jax.random.key(0), (2, 9, 11, 6)), jax.random.normal(jax.random.key(1), (3, 8, 6))
    cases = [(lambda i, k=k, s=s, b=b: MatmulConv2D(5, k, s, b, impl=i), x2) for k, s, b in ((3, 2, True), (3, 1, False),
                                                                                             (1, 1, True))]
    cases += [(lambda i: MatmulConv1D(4, 5, 1, (2, 2), impl=i), x1), (lambda i: MatmulConv1D(4, 3, 2, (1, 1), impl=i), x1),
              (lambda i: MatmulConvTranspose1D(4, 4, 2, 1, impl=i), x1),
              (lambda i: MatmulConvTranspose1D(4, 6, 3, 2, impl=i), x1)]
    for make, x in cases:
        _assert_same_function(make("matmul"), make("conv"), x)
    with pytest.raises(ValueError, match="conv_impl='cudnn'"):
        get_model_config("tiny", conv_impl="cudnn")
    # every conv of the model takes the setting: one native convolution per conv kernel with "conv" (the
    # depthwise ones excepted: `depthwise_impl`), none with "matmul"
    cfg = get_model_config("tiny")
    v, inputs = init_variables(cfg, 0), dummy_inputs(cfg, 2)
    kernels = [path for path, leaf in jax.tree_util.tree_leaves_with_path(v)
               if leaf.ndim >= 3 and "_depthwise_conv" not in jax.tree_util.keystr(path)]
    convs = {i: _count_primitive(jax.make_jaxpr(NoMaD(dataclasses.replace(cfg, conv_impl=i)).apply)(v, *inputs).jaxpr,
                                 "conv_general_dilated") for i in ("matmul", "conv")}
    assert convs == {"matmul": 0, "conv": len(kernels)}, (convs, len(kernels))


def _count_primitive(jaxpr, name: str) -> int:
    """Equations of primitive `name` in a jaxpr and the jaxprs nested in its equations (jit, custom_vjp)."""
    n = 0
    for eqn in jaxpr.eqns:
        n += eqn.primitive.name == name
        for p in eqn.params.values():
            for sub in p if isinstance(p, (list, tuple)) else (p,):
                sub = getattr(sub, "jaxpr", sub)
                if hasattr(sub, "eqns"):
                    n += _count_primitive(sub, name)
    return n


def test_init_follows_pytorch_defaults():
    cfg = get_model_config("tiny")
    p = init_variables(cfg, 0)["params"]
    enc = p["vision_encoder"]
    np.testing.assert_array_equal(enc["obs_encoder"]["_bn0"]["scale"], 1.0)
    np.testing.assert_array_equal(enc["sa_encoder"]["layers_0"]["self_attn"]["in_proj"]["bias"], 0.0)
    k = enc["compress_obs_enc"]["kernel"]  # U(+-1/sqrt(fan_in))
    bound = 1 / np.sqrt(k.shape[0])
    assert np.abs(k).max() <= bound and np.abs(k).max() > 0.9 * bound
    b = p["noise_pred_net"]["final_conv_1"]["bias"]
    assert 0 < np.abs(b).max() <= 1 / np.sqrt(p["noise_pred_net"]["final_conv_1"]["kernel"].shape[1])
    q = init_variables(cfg, 0)["params"]
    np.testing.assert_array_equal(k, q["vision_encoder"]["compress_obs_enc"]["kernel"])  # deterministic
    assert jax.tree.structure(p) == jax.tree.structure(param_shapes(cfg)["params"])


def test_chunked_encoder_matches_unchunked(monkeypatch):
    """The scan-over-chunks trunk (with remat) is the same function: outputs, parameter gradients, and a
    frame count that is not a multiple of the chunk (padded, then dropped)."""
    from nomad_jax.models import efficientnet
    from nomad_jax.models.efficientnet import EfficientNet

    # The wrapper is under test, not the trunk: the first two stages (3 blocks, the last with a skip
    # connection and drop-connect) keep compiles short.
    monkeypatch.setattr(efficientnet, "B0_STAGES", efficientnet.B0_STAGES[:2])
    x = jax.random.normal(jax.random.key(0), (7, 16, 16, 3))
    plain, chunked = (EfficientNet(width=0.25, depth=1.0, depthwise_impl="shift", conv_impl="matmul", chunk=c)
                      for c in (0, 3))
    p = plain.init(jax.random.key(1), x)
    assert jax.tree.structure(chunked.init(jax.random.key(1), x)) == jax.tree.structure(p)
    outs = [jax.jit(jax.value_and_grad(lambda q, m=m: jnp.sum(m.apply(q, x) ** 2)))(p) for m in (plain, chunked)]
    np.testing.assert_allclose(outs[1][0], outs[0][0], rtol=1e-5)
    for a, b in zip(*(jax.tree.leaves(o[1]) for o in outs)):  # float32 reduction order differs
        np.testing.assert_allclose(b, a, atol=1e-3 * float(jnp.abs(a).max()) + 1e-6)
