"""Benchmarks: ``tadp bench`` (the whole model, per stage, against PyTorch eager and spconv, plus the service
under load) and ``tadp bench-ops`` (the op layer alone). Speed is measured here, never asserted in tests."""
