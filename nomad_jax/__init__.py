"""nomad_jax: NoMaD (goal-masked diffusion policies for navigation and exploration) in JAX/Flax."""

from nomad_jax.hosts import quiet_tpu_compiler_without_tpu

__version__ = "0.1.0"

quiet_tpu_compiler_without_tpu()  # before anything loads a JAX backend
