"""The train state's packed layout (`training.packing`): each leaf on whole rows of one dense buffer per
dtype and sharding, round trips exactly, gradients through the unpacked tree come back packed, and the
packed AdamW + EMA update is the tree update element for element."""

from __future__ import annotations

import numpy as np
import pytest

jax = pytest.importorskip("jax")


def _tree():
    rng = np.random.default_rng(0)
    return {"params": {"a": {"kernel": rng.normal(size=(3, 3, 1, 40)).astype(np.float32),
                             "bias": rng.normal(size=(40,)).astype(np.float32)},
                       "b": {"kernel": rng.normal(size=(300, 129)).astype(np.float32)},
                       "c": {"scale": rng.normal(size=(1,)).astype(np.float32)}}}


def test_leaves_lie_on_whole_rows_and_round_trip_exactly():
    from nomad_jax.training.packing import ROW, ROWS_MULTIPLE, Layout

    tree = _tree()
    layout = Layout.of(tree, sharded=lambda x: x.size >= 1000, shards=4)
    packed = layout.pack(tree)
    assert [(g.dtype, g.sharded) for g in layout.groups] == [("float32", False), ("float32", True)]
    for g, buf in zip(layout.groups, packed.buffers):
        assert buf.shape == (g.rows, ROW) and g.rows % (ROWS_MULTIPLE * (4 if g.sharded else 1)) == 0
    assert layout.parameters == sum(x.size for x in jax.tree.leaves(tree))
    back = packed.tree()
    for a, b in zip(jax.tree.leaves(back), jax.tree.leaves(tree)):
        np.testing.assert_array_equal(np.asarray(a), b)
    # the rows no leaf uses are zeros: nothing else is in the buffers
    used = sum(x.size for x in jax.tree.leaves(tree))
    assert sum(float(np.abs(np.asarray(b)).sum() > 0) for b in packed.buffers) == 2
    assert sum(int(np.count_nonzero(np.asarray(b))) for b in packed.buffers) == used


def test_gradients_through_the_tree_come_back_packed():
    import jax.numpy as jnp

    from nomad_jax.training.packing import Layout, Packed

    tree = jax.tree.map(jnp.asarray, _tree())
    layout = Layout.of(tree)
    weights = jax.tree.map(lambda x: jnp.arange(x.size, dtype=jnp.float32).reshape(x.shape) / x.size, tree)

    def loss(t):
        return sum(jnp.sum(jnp.sin(x) * w) for x, w in zip(jax.tree.leaves(t), jax.tree.leaves(weights)))

    g_packed = jax.grad(lambda p: loss(p.tree()))(layout.pack(tree))
    assert isinstance(g_packed, Packed) and g_packed.layout == layout
    want = layout.pack(jax.grad(loss)(tree))
    for a, b in zip(g_packed.buffers, want.buffers):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    # the transpose is one concatenation, not a buffer-sized add per leaf
    text = jax.jit(jax.grad(lambda p: loss(p.tree()))).lower(layout.pack(tree)).as_text()
    assert text.count("stablehlo.concatenate") >= 1 and text.count("stablehlo.add") < 3 * len(layout.slots)


def test_the_packed_update_is_the_tree_update():
    """AdamW + EMA on packed buffers against the same update leaf by leaf: the parameters, moments and
    EMA equal to the bit; the gradient norm (and with `clip_norm` what it scales) to float32 rounding,
    its sum's order."""
    import dataclasses

    import jax.numpy as jnp

    from nomad_jax.training.config import get_train_config
    from nomad_jax.training.packing import Layout, unpack_state
    from nomad_jax.training.state import TrainState, make_optimizer
    from nomad_jax.training.step import apply_gradients

    tree = jax.tree.map(jnp.asarray, _tree())
    layout = Layout.of(tree)
    grads = jax.tree.map(lambda x: jnp.cos(x) * 3, tree)
    key = jax.random.key_data(jax.random.key(0))
    for clip, rtol in ((0.0, 0.0), (0.5, 1e-5)):
        tx = make_optimizer(dataclasses.replace(get_train_config("tiny"), clip_norm=clip))

        def state_of(p):
            return TrainState(jnp.asarray(5, jnp.int32), p, jax.tree.map(lambda x: x * 0.5, p), tx.init(p), key)

        a, norm_a = apply_gradients(state_of(tree), grads, jnp.float32(1e-3), tx)
        b, norm_b = apply_gradients(state_of(layout.pack(tree)), layout.pack(grads), jnp.float32(1e-3), tx)
        b = unpack_state(b)
        assert jax.tree.structure(a) == jax.tree.structure(b)
        for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
            np.testing.assert_allclose(np.asarray(y), np.asarray(x), rtol=rtol, atol=0)
        np.testing.assert_allclose(float(norm_b), float(norm_a), rtol=1e-6)
