"""The torch-free base both sides share: point-cloud formats, points policy, KITTI format and calibration,
box geometry (rotated IoU, NMS), post-processing, KITTI evaluation, pictures and the stage table.

numpy only (Pillow lazily, for pictures). Nothing here imports torch, ``tadp.models``, ``tadp.export``,
``tadp.runtime`` or ``tadp.service``; ``tests/test_layering.py`` enforces it."""
