"""The one place that imports TensorFlow: quiet logs, and TF kept off any GPU that JAX owns."""

from __future__ import annotations

import os


def import_tf():
    os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")
    import tensorflow as tf
    import tensorflow_datasets as tfds

    try:
        tf.config.set_visible_devices([], "GPU")
    except RuntimeError:  # already initialised: devices can no longer change
        pass
    tfds.disable_progress_bar()
    return tf, tfds
