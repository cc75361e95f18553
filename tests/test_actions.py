"""The unit chain: positions <-> deltas <-> [-1, 1] <-> metres."""

import jax.numpy as jnp
import numpy as np

from nomad_jax import actions as A


def test_known_values():
    n = A.normalize_deltas(np.array([[0.0, 0.0], [1.0, 0.0], [5.0, 4.0], [-2.5, -4.0]]))
    np.testing.assert_allclose(n, [[-1 / 3, 0], [-1 / 15, 0], [1, 1], [-1, -1]], atol=1e-12)


def test_positions_deltas_roundtrip_numpy_and_jax():
    pos = np.cumsum(np.random.default_rng(0).normal(size=(3, 8, 2)), axis=1)
    d = A.positions_to_deltas(pos)
    np.testing.assert_allclose(d[:, 0], pos[:, 0])
    np.testing.assert_allclose(d[:, 1:], np.diff(pos, axis=1))
    np.testing.assert_allclose(A.normalized_to_positions(A.positions_to_normalized(pos)), pos, atol=1e-12)
    j = A.normalized_to_positions(A.positions_to_normalized(jnp.asarray(pos, jnp.float32)))
    assert isinstance(j, type(jnp.zeros(1)))
    np.testing.assert_allclose(j, pos, atol=1e-5)


def test_metres_and_robot_frame():
    np.testing.assert_allclose(A.to_metres(np.array([[2.0, -1.0]]), 0.25), [[0.5, -0.25]])
    np.testing.assert_allclose(A.from_metres(A.to_metres(np.ones(2), 0.12, 2), 0.12, 2), np.ones(2))
    # Robot at (1, 1) facing +y (yaw pi/2): a world point straight "north" is ahead, one "west" is left.
    p = A.to_robot_frame(np.array([[1.0, 3.0], [0.0, 1.0]]), np.array([1.0, 1.0]), np.pi / 2)
    np.testing.assert_allclose(p, [[2.0, 0.0], [0.0, 1.0]], atol=1e-12)
