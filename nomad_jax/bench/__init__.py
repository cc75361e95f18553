"""Benchmarks: `python -m nomad_jax.bench {data,inference,train,sim} ...`, each printing one JSON object."""
