"""The reference DDPM (diffusers DDPMScheduler: squaredcos_cap_v2, clip_sample, epsilon, fixed_small)
and DDIM sampling, with every reverse step inside one `lax.scan`.

Noise is an input: `sample(eps_fn, init_noise, step_noise)` is a pure function of its arguments, so a
result is reproducible, testable and exportable. `step_noise[i]` is the z of the i-th reverse step, in
the order the timesteps run (K-1, ..., 0); the last step (t = 0) adds none.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

EpsFn = Callable[[jax.Array, jax.Array], jax.Array]  # (x_t (B, T, A), t scalar int32) -> eps (B, T, A)


def squaredcos_cap_v2_betas(num_steps: int, max_beta: float = 0.999) -> np.ndarray:
    """betas_i = min(1 - abar((i+1)/K) / abar(i/K), 0.999), abar(t) = cos^2((t + 0.008)/1.008 * pi/2);
    computed in float64 and cast to float32, as diffusers does."""
    abar = lambda t: math.cos((t + 0.008) / 1.008 * math.pi / 2) ** 2  # noqa: E731
    b = [min(1 - abar((i + 1) / num_steps) / abar(i / num_steps), max_beta) for i in range(num_steps)]
    return np.asarray(b, np.float64).astype(np.float32)


@dataclasses.dataclass(frozen=True)
class DDPM:
    """Discrete diffusion over normalised action deltas, K = `num_train_steps`."""

    num_train_steps: int = 10
    clip_sample: bool = True
    clip_range: float = 1.0

    @classmethod
    def of(cls, config) -> "DDPM":
        """The schedule a model config trains and samples with (`num_diffusion_iters` steps): one object
        per schedule in the process, its timesteps and coefficients computed once."""
        return _schedule(config.num_diffusion_iters)

    @property
    def betas(self) -> np.ndarray:
        return squaredcos_cap_v2_betas(self.num_train_steps)

    @property
    def alphas_cumprod(self) -> np.ndarray:
        return np.cumprod(1.0 - self.betas, dtype=np.float32)

    # ---- training ---------------------------------------------------------------------------------
    def add_noise(self, x0: jax.Array, noise: jax.Array, t: jax.Array) -> jax.Array:
        """q(x_t | x_0): sqrt(abar_t) x0 + sqrt(1 - abar_t) noise; x0 (B, ...), t (B,) int."""
        abar = jnp.asarray(self.alphas_cumprod)[t].reshape((-1,) + (1,) * (x0.ndim - 1))
        return jnp.sqrt(abar) * x0 + jnp.sqrt(1.0 - abar) * noise

    # ---- sampling ---------------------------------------------------------------------------------
    @functools.lru_cache(maxsize=None)  # noqa: B019 (a frozen schedule: the cache keeps few, small ones)
    def timesteps(self, num_inference_steps: int | None = None) -> np.ndarray:
        """The reverse timesteps, descending: K-1 ... 0 for full DDPM, else evenly 'leading' spaced."""
        n = num_inference_steps or self.num_train_steps
        if not 1 <= n <= self.num_train_steps:
            raise ValueError(f"num_inference_steps={n} must be in [1, num_train_steps={self.num_train_steps}]: "
                             "the model was trained on that many noise levels only")
        return _read_only((np.arange(n) * (self.num_train_steps // n))[::-1].astype(np.int32))

    def coefficients(self, ts: np.ndarray, method: str, eta: float) -> np.ndarray:
        """Per reverse step (n, 5): sqrt(abar_t), sqrt(1-abar_t), coef on x0, coef on x_t|eps, sigma."""
        return self._coefficients(tuple(int(t) for t in ts), method, float(eta))

    @functools.lru_cache(maxsize=None)  # noqa: B019
    def _coefficients(self, ts: tuple, method: str, eta: float) -> np.ndarray:
        abar = self.alphas_cumprod.astype(np.float32)
        stride = self.num_train_steps // len(ts)
        rows = []
        for t in ts:
            a_t = abar[t]
            a_prev = abar[t - stride] if t - stride >= 0 else np.float32(1.0)
            beta_cur = np.float32(1.0) - a_t / a_prev
            var = max((1 - a_prev) / (1 - a_t) * beta_cur, np.float32(1e-20))
            if method == "ddpm":
                c0 = np.sqrt(a_prev) * beta_cur / (1 - a_t)
                ct = np.sqrt(a_t / a_prev) * (1 - a_prev) / (1 - a_t)
                sigma = np.sqrt(var) if t > 0 else np.float32(0.0)
            else:  # ddim: x_prev = sqrt(a_prev) x0 + sqrt(1 - a_prev - sigma^2) eps + sigma z
                sigma = np.float32(eta) * np.sqrt(var)
                c0, ct = np.sqrt(a_prev), np.sqrt(max(1 - a_prev - sigma ** 2, 0.0))
            rows.append([np.sqrt(a_t), np.sqrt(1 - a_t), c0, ct, sigma])
        return _read_only(np.asarray(rows, np.float32))

    def reverse_step(self, eps_fn: EpsFn, x: jax.Array, t, coef: jax.Array, z: jax.Array, step_input=None,
                     method: str = "ddpm") -> jax.Array:
        """One reverse step from x_t: `coef` is the step's row of `coefficients`, `z` its noise,
        `step_input` its row of `sample`'s step inputs (passed as `eps_fn(x, t, step_input)`)."""
        sa, s1a, c0, ct, sigma = coef[0], coef[1], coef[2], coef[3], coef[4]
        eps = eps_fn(x, t) if step_input is None else eps_fn(x, t, step_input)
        x0 = (x - s1a * eps) / sa
        if self.clip_sample:
            x0 = jnp.clip(x0, -self.clip_range, self.clip_range)
        if method == "ddim":  # re-derive eps from the clipped x0, as diffusers does
            eps = (x - sa * x0) / s1a
            return c0 * x0 + ct * eps + sigma * z
        return c0 * x0 + ct * x + sigma * z

    def sample(self, eps_fn: EpsFn, init_noise: jax.Array, step_noise: jax.Array | None = None, *,
               num_inference_steps: int | None = None, method: str = "ddpm", eta: float = 0.0,
               unroll: bool = False, step_inputs=None) -> jax.Array:
        """Runs the reverse chain from x_K = init_noise (B, T, A) and returns x_0 (normalised deltas).

        step_noise: (n, B, T, A), z for each reverse step in order (ignored where sigma = 0; may be None
        for DDIM with eta = 0). `method="ddim"` uses DDIM updates, which stay accurate with fewer steps
        than training steps (`num_inference_steps < num_train_steps`); DDPM with fewer steps uses the
        strided posterior of diffusers' DDPMScheduler. `unroll=True` traces the steps as straight-line code
        instead of one `lax.scan` (for exporters and runtimes without a loop op, e.g. ONNX -> TensorRT).
        `step_inputs`: a pytree of arrays with one row per reverse step, computed before the loop; the
        step's row is passed as `eps_fn(x, t, row)`.
        """
        if method not in ("ddpm", "ddim"):
            raise ValueError(f"unknown sampling method {method!r}")
        ts = self.timesteps(num_inference_steps)
        coefs = jnp.asarray(self.coefficients(ts, method, eta))
        stochastic = method == "ddpm" or eta > 0
        if step_noise is None:
            if stochastic:
                raise ValueError(f"{method} sampling needs step_noise of shape ({len(ts)},) + x.shape")
            step_noise = jnp.zeros((len(ts),) + init_noise.shape, init_noise.dtype)
        if step_noise.shape != (len(ts),) + tuple(init_noise.shape):
            raise ValueError(f"step_noise has shape {step_noise.shape}, expected {(len(ts),) + init_noise.shape}")

        def body(x, inp):
            t, c, z, s = inp
            return self.reverse_step(eps_fn, x, t, c, z, s, method), None

        if unroll:
            x = init_noise
            for i, t in enumerate(ts):
                x, _ = body(x, (jnp.int32(t), coefs[i], step_noise[i], jax.tree.map(lambda a: a[i], step_inputs)))
            return x
        x, _ = jax.lax.scan(body, init_noise, (jnp.asarray(ts), coefs, step_noise, step_inputs))
        return x


@functools.lru_cache(maxsize=None)
def _schedule(num_train_steps: int) -> DDPM:
    return DDPM(num_train_steps)


def _read_only(a: np.ndarray) -> np.ndarray:
    a.setflags(write=False)  # shared by every caller of a cached schedule
    return a
