"""The decoders' errors, and the limits every decoder applies before it allocates."""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["CloudFormatError", "CloudUnsupported", "CloudTooLarge", "DecodeLimits", "MAX_POINT_DIM"]

MAX_POINT_DIM = 64  # values per point of a raw float32 cloud (.bin, .npy columns)


class CloudFormatError(ValueError):
    """The bytes are not a point cloud of the announced format; the message names the field or row at fault.

    Every decoder raises this (or a subclass) for any malformed input and nothing else."""


class CloudUnsupported(CloudFormatError):
    """A recognised format that is not a single point cloud (an .npz archive, say)."""


class CloudTooLarge(CloudFormatError):
    """The cloud (declared or decompressed) exceeds the configured byte or point limit."""


@dataclass(frozen=True)
class DecodeLimits:
    """``point_dim``: float32 values per point of a headerless ``.bin`` body; ``max_points`` and ``max_bytes``:
    refuse clouds that declare, or inflate to, more (None: no limit). ``extra_columns``: what the model reads
    after x, y, z, intensity (an OpenPCDet nuScenes model: ``("timestamp",)``): the next columns of a ``.bin`` or
    ``.npy`` cloud, the fields of those names in a PCD or PLY file."""

    point_dim: int = 4
    max_points: int | None = None
    max_bytes: int | None = None
    extra_columns: tuple[str, ...] = ()

    @property
    def columns(self) -> int:
        """Values per point of a decoded cloud."""
        return 4 + len(self.extra_columns)

    def check_points(self, count: int) -> None:
        if self.max_points is not None and count > self.max_points:
            raise CloudTooLarge(f"{count} points exceed the limit of {self.max_points}")

    def check_bytes(self, count: int, what: str) -> None:
        if self.max_bytes is not None and count > self.max_bytes:
            raise CloudTooLarge(f"{what} of {count} bytes exceeds the limit of {self.max_bytes}")
