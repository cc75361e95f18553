"""Deployment artefacts: the encoder and sampler graphs (`runtime.graphs`) as ONNX (ONNX Runtime,
TensorRT on Jetson) or as a `jax.export` StableHLO module (JAX/XLA consumers), each checked against JAX
at export time. `python -m nomad_jax.export CHECKPOINT --format onnx|stablehlo --out DIR`."""

from nomad_jax.export.common import export_model

__all__ = ["export_model"]
