"""DDPM constants, the compiled sampler, DDIM with fewer steps."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from nomad_jax.diffusion import DDPM

# reference-nomad.md section 3.1: t, beta_t, abar_t, sqrt(abar), sqrt(1-abar), posterior var, coef x0, coef x_t
TABLE = np.array([
    [0, 0.0279073, 0.9720927, 0.9859477, 0.1670546, 1e-20, 1.0000004, 0.0],
    [1, 0.0754936, 0.8987060, 0.9480010, 0.3182673, 0.0207991, 0.7348189, 0.2649038],
    [2, 0.1243960, 0.7869105, 0.8870798, 0.4616162, 0.0591328, 0.5534179, 0.4448113],
    [3, 0.1771895, 0.6474782, 0.8046603, 0.5937355, 0.1071061, 0.4458767, 0.5483097],
    [4, 0.2372815, 0.4938436, 0.7027401, 0.7114467, 0.1652590, 0.3772174, 0.6082516],
    [5, 0.3098834, 0.3408096, 0.5837890, 0.8119054, 0.2379426, 0.3303560, 0.6378743],
    [6, 0.4040031, 0.2031215, 0.4506900, 0.8926805, 0.3341977, 0.2959706, 0.6386174],
    [7, 0.5369982, 0.0940456, 0.3066686, 0.9518163, 0.4723442, 0.2671434, 0.5985180],
    [8, 0.7438294, 0.0240917, 0.1552151, 0.9878807, 0.6905110, 0.2337403, 0.4698530],
    [9, 0.9990000, 2.4091e-5, 0.0049083, 0.9999880, 0.9749559, 0.1550636, 0.0308615],
])


def test_schedule_constants_match_reference_table():
    d = DDPM(10)
    np.testing.assert_allclose(d.betas, TABLE[:, 1], atol=1e-6)
    np.testing.assert_allclose(d.alphas_cumprod, TABLE[:, 2], rtol=1e-4, atol=1e-7)
    coefs = d.coefficients(d.timesteps(), "ddpm", 0.0)[::-1]  # rows for t = 0..9
    np.testing.assert_allclose(coefs[:, 0], TABLE[:, 3], atol=1e-6)
    np.testing.assert_allclose(coefs[:, 1], TABLE[:, 4], atol=1e-6)
    np.testing.assert_allclose(coefs[:, 2], TABLE[:, 6], atol=1e-6)
    np.testing.assert_allclose(coefs[:, 3], TABLE[:, 7], atol=1e-6)
    np.testing.assert_allclose(coefs[1:, 4] ** 2, TABLE[1:, 5], atol=1e-6)
    assert coefs[0, 4] == 0  # t = 0 adds no noise


def test_timesteps_and_guard():
    d = DDPM(10)
    assert d.timesteps().tolist() == list(range(9, -1, -1))
    assert d.timesteps(5).tolist() == [8, 6, 4, 2, 0]
    with pytest.raises(ValueError, match="num_train_steps"):
        d.timesteps(11)
    with pytest.raises(ValueError, match="num_train_steps"):
        d.sample(lambda x, t: x, jnp.zeros((1, 8, 2)), jnp.zeros((20, 1, 8, 2)), num_inference_steps=20)


def test_add_noise():
    d = DDPM(10)
    x0, n = jnp.ones((2, 8, 2)), jnp.full((2, 8, 2), 2.0)
    out = d.add_noise(x0, n, jnp.array([0, 9]))
    np.testing.assert_allclose(out[0], TABLE[0, 3] + 2 * TABLE[0, 4], atol=1e-5)
    np.testing.assert_allclose(out[1], TABLE[9, 3] + 2 * TABLE[9, 4], atol=1e-5)


def _oracle(d, x0):
    """The exact eps for a known clean sample: every sampler must return x0 from any start."""
    abar = jnp.asarray(d.alphas_cumprod)
    return lambda x, t: (x - jnp.sqrt(abar[t]) * x0) / jnp.sqrt(1 - abar[t])


@pytest.mark.parametrize("method,steps", [("ddpm", 10), ("ddim", 10), ("ddim", 5), ("ddim", 2), ("ddpm", 5)])
def test_oracle_recovers_clean_sample(method, steps):
    d = DDPM(10)
    key = jax.random.key(0)
    x0 = jax.random.uniform(key, (3, 8, 2), minval=-0.9, maxval=0.9)
    init = jax.random.normal(jax.random.key(1), x0.shape)
    z = jax.random.normal(jax.random.key(2), (steps,) + x0.shape)
    out = jax.jit(lambda i, z: d.sample(_oracle(d, x0), i, z, num_inference_steps=steps, method=method))(init, z)
    np.testing.assert_allclose(out, x0, atol=1e-4)


def test_ddim_eta_one_equals_ddpm():
    d = DDPM(10)
    eps_fn = lambda x, t: jnp.sin(x * (t + 1.0))  # noqa: E731  any deterministic network
    init = jax.random.normal(jax.random.key(3), (4, 8, 2))
    z = jax.random.normal(jax.random.key(4), (10, 4, 8, 2))
    a = d.sample(eps_fn, init, z, method="ddpm")
    b = d.sample(eps_fn, init, z, method="ddim", eta=1.0)
    np.testing.assert_allclose(a, b, atol=2e-4)  # equal in exact arithmetic; float32 cancellation


def test_noise_is_an_input():
    d = DDPM(10)
    eps_fn = lambda x, t: 0.1 * x  # noqa: E731
    init = jnp.ones((1, 8, 2))
    z1, z2 = jnp.zeros((10, 1, 8, 2)), jnp.ones((10, 1, 8, 2))
    assert not np.allclose(d.sample(eps_fn, init, z1), d.sample(eps_fn, init, z2))
    np.testing.assert_array_equal(d.sample(eps_fn, init, z1), d.sample(eps_fn, init, z1))
    with pytest.raises(ValueError, match="step_noise"):
        d.sample(eps_fn, init, None)
    with pytest.raises(ValueError, match="shape"):
        d.sample(eps_fn, init, jnp.zeros((9, 1, 8, 2)))


def test_sampler_is_one_scan():
    """The K reverse steps compile into one loop, not K unrolled copies of the network."""
    d = DDPM(10)
    calls = []
    def eps_fn(x, t):
        calls.append(1)
        return x * 0.5
    jax.jit(lambda i, z: d.sample(eps_fn, i, z)).lower(jnp.ones((1, 8, 2)), jnp.ones((10, 1, 8, 2)))
    assert len(calls) == 1
