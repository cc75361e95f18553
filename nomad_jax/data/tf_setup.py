"""The one place that imports TensorFlow: quiet logs, and TF kept off any GPU that JAX owns."""

from __future__ import annotations

import logging
import os


class _DropLibraryNoise(logging.Filter):
    """Drops the deprecation notices TensorFlow and TFDS log about their own internals (through the
    "tensorflow" and "absl" loggers); everything else, orbax's warnings included, passes."""

    def filter(self, record: logging.LogRecord) -> bool:
        path = record.pathname.replace(os.sep, "/")
        return not ("/tensorflow_datasets/" in path or "/tensorflow/" in path)


def import_tf():
    # TF uses oneDNN only for its own math, which the pipeline does not do; disabling it also removes
    # the notice TF prints before absl logging is set up, which TF_CPP_MIN_LOG_LEVEL cannot silence.
    os.environ.setdefault("TF_ENABLE_ONEDNN_OPTS", "0")
    os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")
    import tensorflow as tf
    import tensorflow_datasets as tfds

    for name in ("tensorflow", "absl"):
        logger = logging.getLogger(name)
        if not any(isinstance(f, _DropLibraryNoise) for f in logger.filters):
            logger.addFilter(_DropLibraryNoise())

    try:
        tf.config.set_visible_devices([], "GPU")
    except RuntimeError:  # already initialised: devices can no longer change
        pass
    tfds.disable_progress_bar()
    return tf, tfds
