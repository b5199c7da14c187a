"""torch → ONNX export of the SCAN inference graph (needs the ``export`` extra)."""
