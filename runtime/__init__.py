"""The onnxruntime backend: session set-up, the file's contract and metadata, and ``Detector`` (that backend in the
shared pipeline of ``tadp.core.pipeline``). Nothing here imports torch."""
