"""Offline evaluation: metric functions (the reference's definitions and more), evaluators shared with
the training loop, pictures. `python -m nomad_jax.eval` is the entry point."""
