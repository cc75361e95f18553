"""Data: labels and preprocessing (NumPy/PIL only, shared with the robot), RLDS conversion and the
tf.data pipeline (TensorFlow, imported only by the modules that need it)."""
