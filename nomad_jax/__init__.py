"""nomad_jax: NoMaD (goal-masked diffusion policies for navigation and exploration) in JAX/Flax."""

from nomad_jax.hosts import quiet_tpu_compiler_without_tpu
from nomad_jax.paths import use_storage_emulator

__version__ = "0.1.0"

# Both before anything loads a JAX backend or a storage client: they read these settings once.
quiet_tpu_compiler_without_tpu()
use_storage_emulator()
