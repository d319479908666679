"""The onnxruntime backend and the numpy pre- and post-processing around it. Nothing here imports torch."""
