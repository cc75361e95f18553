"""nomad_jax: NoMaD (goal-masked diffusion policies for navigation and exploration) in JAX/Flax."""

__version__ = "0.1.0"
