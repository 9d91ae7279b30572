"""The output voxel grid: origin, spacing and size, by PLUS's rule when not given, and a memory check.

PLUS's rule (``vtkIGSIOVolumeReconstructor::SetOutputExtentFromFrameList``): the four corners of every
valid frame's clip rectangle (pixel indices, clamped to the frame) are mapped to the base frame; the
origin is their minimum per axis and the last voxel index is round((max - min) / spacing). The grid is
axis-aligned with the base frame.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass

import numpy as np

from pipeline.errors import InputError

# Bytes per voxel while reconstructing: the float64 (value, weight) accumulator, float32 data and weight
# and the hit mask, then hole filling's float32 input and output copies and three bool masks.
BYTES_PER_VOXEL = 16 + 4 + 4 + 1 + 4 + 4 + 3


class VolumeTooLargeError(InputError):
    """The requested volume does not fit in memory; the message gives the size and a spacing that fits."""


@dataclass(frozen=True)
class VolumeGrid:
    """An axis-aligned voxel grid in the base frame: voxel (i, j, k) (x, y, z) centred at origin + spacing * idx."""

    origin_m: tuple[float, float, float]
    spacing_m: tuple[float, float, float]
    size: tuple[int, int, int]  # (X, Y, Z) voxels

    @property
    def shape(self) -> tuple[int, int, int]:
        """(Z, Y, X), the array shape."""
        return self.size[2], self.size[1], self.size[0]

    @property
    def n_voxels(self) -> int:
        return int(np.prod(self.size, dtype=np.int64))

    def base_T_voxel(self) -> np.ndarray:
        """Continuous voxel indices (x, y, z, 1) -> base metres, (4, 4)."""
        T = np.diag([*self.spacing_m, 1.0])
        T[:3, 3] = self.origin_m
        return T

    def voxel_T_base(self) -> np.ndarray:
        T = np.diag([*(1.0 / np.asarray(self.spacing_m)), 1.0])
        T[:3, 3] = -np.asarray(self.origin_m) / np.asarray(self.spacing_m)
        return T

    def base_T_volume(self) -> np.ndarray:
        """The volume's rigid pose: identity rotation, translation to the first voxel centre."""
        T = np.eye(4)
        T[:3, 3] = self.origin_m
        return T


def frame_corners(image_shape: tuple[int, int], clip_origin=None, clip_size=None) -> np.ndarray:
    """The 4 corner pixels (column, row, 0, 1) PLUS uses for the extent, (4, 4)."""
    h, w = image_shape
    x0, x1, y0, y1 = 0.0, float(w - 1), 0.0, float(h - 1)
    if clip_origin is not None and clip_size is not None and clip_size[0] > 0 and clip_size[1] > 0:
        x0, x1 = max(x0, clip_origin[0]), min(x1, clip_origin[0] + clip_size[0])
        y0, y1 = max(y0, clip_origin[1]), min(y1, clip_origin[1] + clip_size[1])
    return np.array([[x0, y0, 0, 1], [x0, y1, 0, 1], [x1, y0, 0, 1], [x1, y1, 0, 1]], float)


def grid_from_frames(base_T_pixel: np.ndarray, frame_ok: np.ndarray, image_shape: tuple[int, int],
                     spacing_m: tuple[float, float, float], clip_origin=None, clip_size=None) -> VolumeGrid:
    """PLUS's automatic grid: bounding box of the valid frames' clip-rectangle corners.

    ``base_T_pixel`` is (N, 4, 4), pixel (column, row, 0, 1) -> base metres.
    """
    ok = np.asarray(frame_ok, bool)
    if not ok.any():
        raise InputError("no frame has a valid pose and image, so the volume extent is undefined; check the "
                         "transform statuses (or the image/reference frame names)")
    corners = frame_corners(image_shape, clip_origin, clip_size)
    points = np.einsum("nij,kj->nki", np.asarray(base_T_pixel)[ok], corners)[..., :3].reshape(-1, 3)
    low, high = points.min(axis=0), points.max(axis=0)
    spacing = np.asarray(spacing_m, float)
    last = np.floor((high - low) / spacing + 0.5).astype(int)  # std::round of a non-negative number
    return VolumeGrid(origin_m=tuple(low.tolist()), spacing_m=tuple(spacing.tolist()),
                      size=tuple(int(v) + 1 for v in last))


def grid_from_extent(origin_m, spacing_m, extent) -> VolumeGrid:
    """A grid from PLUS's OutputOrigin / OutputSpacing / OutputExtent (x0 x1 y0 y1 z0 z1 voxel indices)."""
    origin = np.asarray(origin_m, float) + np.asarray(spacing_m, float) * np.asarray(extent[0::2])
    size = tuple(int(extent[2 * i + 1] - extent[2 * i] + 1) for i in range(3))
    return VolumeGrid(origin_m=tuple(origin.tolist()), spacing_m=tuple(float(s) for s in spacing_m), size=size)


def available_memory_bytes() -> int:
    """MemAvailable from /proc/meminfo (Linux), else the physical memory size."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")


def check_memory(grid: VolumeGrid, max_memory_bytes: float | None = None,
                 bytes_per_voxel: int = BYTES_PER_VOXEL) -> None:
    """Refuse, before allocating, a grid whose reconstruction needs more than the limit.

    The limit is ``max_memory_bytes`` or, if None or larger, 80 % of the memory available now.
    """
    limit = 0.8 * available_memory_bytes()
    if max_memory_bytes is not None:
        limit = min(limit, float(max_memory_bytes))
    need = grid.n_voxels * bytes_per_voxel
    if need <= limit:
        return
    factor = (need / limit) ** (1.0 / 3.0)
    spacing_mm = [math.ceil(s * 1e3 * factor * 100) / 100 for s in grid.spacing_m]
    raise VolumeTooLargeError(
        f"the volume of {grid.size[0]} x {grid.size[1]} x {grid.size[2]} voxels at spacing "
        f"{' x '.join(f'{s * 1e3:g}' for s in grid.spacing_m)} mm needs {need / 2**30:.2f} GiB, more than the "
        f"{limit / 2**30:.2f} GiB allowed; use a spacing of at least "
        f"{' x '.join(f'{s:g}' for s in spacing_mm)} mm (--spacing-mm, or [reconstruct] spacing_m in metres), "
        f"a smaller region, or a larger [reconstruct] max_memory_gb")
