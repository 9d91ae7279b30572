"""Which pixels of a frame are pasted: the clip rectangle and the fan (sector) of a curvilinear probe.

The rules are PLUS's (``vtkIGSIOPasteSliceIntoVolume``): per image row, the fan's two edge lines (angles
from the fan origin, in degrees, measured from the image's +row axis) and its start/stop radii bound a run
of columns, with PLUS's ceil/floor conventions and its inclusive clip rectangle
``[origin, origin + size]``. The result is a per-pixel count (0 or 1; PLUS pastes a pixel twice in one
degenerate case, which is kept so the PLUS-compatible mode reproduces it).
"""

from __future__ import annotations

import math

import numpy as np

_FLOOR_SHIFT = 103079215104.0  # 1.5 * 2**36: PLUS's fast floor rounds to 2**-16 before truncating


def plus_floor(x: float) -> int:
    """PLUS's fast floor (``igsioMath::Floor``): x rounded to a multiple of 2**-16, then floored."""
    return int(x + _FLOOR_SHIFT) - int(_FLOOR_SHIFT)


def pixel_mask(image_shape: tuple[int, int], clip_origin: tuple[int, int] | None = None,
               clip_size: tuple[int, int] | None = None, fan_angles_deg: tuple[float, float] = (0.0, 0.0),
               fan_origin_pixel: tuple[float, float] = (0.0, 0.0), fan_radius_start_pixel: float = 0.0,
               fan_radius_stop_pixel: float = 500.0, image_spacing: tuple[float, float] = (1.0, 1.0)) -> np.ndarray:
    """Per-pixel paste count, shape (H, W) uint8, for frames of ``image_shape`` = (H, W).

    Parameters are PLUS's: clip rectangle origin/size in pixels (None: the whole frame), fan angles in
    degrees ((0, 0): no fan), fan origin and radii in pixels.
    """
    h, w = image_shape
    sx, sy = float(image_spacing[0]), float(image_spacing[1])
    if clip_size is not None and clip_origin is not None and clip_size[0] > 0 and clip_size[1] > 0:
        co, cs = clip_origin, clip_size
    else:
        co, cs = (0, 0), (w - 1, h - 1)
    x0, x1 = math.ceil(co[0] / sx), math.floor((co[0] + cs[0]) / sx)
    y0, y1 = math.ceil(co[1] / sy), math.floor((co[1] + cs[1]) / sy)
    x0, x1 = min(x0, x1), max(x0, x1)
    y0, y1 = min(y0, y1), max(y0, y1)
    x0, x1, y0, y1 = max(x0, 0), min(x1, w - 1), max(y0, 0), min(y1, h - 1)

    aspect = abs(sy / sx)
    left = math.tan(fan_angles_deg[0] * (math.pi / 180.0)) * aspect
    right = math.tan(fan_angles_deg[1] * (math.pi / 180.0)) * aspect
    left, right = min(left, right), max(left, right)
    fan = left != 0 or right != 0
    fox, foy = fan_origin_pixel[0] / sx, fan_origin_pixel[1] / sy
    r_start2, r_stop2 = fan_radius_start_pixel ** 2, fan_radius_stop_pixel ** 2
    mask = np.zeros((h, w), np.uint8)
    for row in range(h):
        start, end = 0, w - 1
        skip = False
        if fan:
            y = row - foy
            start = max(start, -plus_floor(-(left * y + fox + 1)))
            end = min(end, plus_floor(right * y + fox - 1))
            depth2 = y * y * sy * sy
            if r_stop2 - depth2 < 0:
                start, end = 0, -1
            else:
                d = math.sqrt((r_stop2 - depth2) / (sx * sx))
                start = max(start, -plus_floor(-(fox - d + 1)))
                end = min(end, plus_floor(fox + d - 1))
                if r_start2 - depth2 > 0:
                    d = math.sqrt((r_start2 - depth2) / (sx * sx))
                    skip_start, skip_end = -plus_floor(-(fox - d + 1)), plus_floor(fox + d - 1)
                    skip = True
        start, end = max(start, x0), min(end, x1)
        if start > end or row < y0 or row > y1:
            start, end = 0, -1
        if skip:
            if skip_start < start:
                if start < skip_end + 1:
                    start = skip_end + 1
                    end = max(end, start - 1)
                skip = False
            elif skip_end > end:
                if end > skip_start - 1:
                    end = max(skip_start - 1, start - 1)
                skip = False
        if skip:
            mask[row, start:max(skip_start, start)] += 1
            mask[row, max(skip_end + 1, 0):end + 1] += 1
        else:
            mask[row, start:end + 1] += 1
    return mask
