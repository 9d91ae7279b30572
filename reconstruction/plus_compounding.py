"""PLUS-compatible compounding: reproduces ``vtkIGSIOPasteSliceIntoVolume`` with Optimization=FULL bit for bit.

This mode exists to match PLUS's stored reference volumes, not because its arithmetic is good. PLUS
(FULL optimisation) works in fixed point with 14 fractional bits and keeps the volume in the frames'
pixel type (uint8) with an unsigned-short accumulation buffer (256 per full-weight hit):

- the pixel -> voxel matrix is rounded to multiples of 2**-14 (ties to even) and positions are exact
  integer sums of its columns; nearest neighbour takes floor(p + 1/2);
- NEAREST + MEAN is a running mean in integers, ``out = (256 v + out acc) // (acc + 256)`` (truncating),
  switching to ``out = v/256 + 255 out/256`` once acc exceeds 65279;
- LINEAR computes trilinear weights as rounded fixed-point products; MEAN updates each corner with
  ``round((f v + r out) / (f + r))`` where r = acc / 256; MAXIMUM and LATEST touch corners whose weight is
  at least 1/8 and set acc = round(256 f);
- a pixel is pasted only if its voxel(s) lie inside the volume (for LINEAR all 8 corners).

The rbus default (:mod:`reconstruction.compounding`) accumulates in float64 and divides once instead.
"""

from __future__ import annotations

import numba
import numpy as np

from reconstruction.compounding import INTERPOLATIONS, MAXIMUM, MEAN, MODES, NEAREST

ONE = 1 << 14          # fixed-point 1.0
HALF = 1 << 13
ACC_UNIT = 256         # accumulation of one full-weight hit
ACC_THRESHOLD = 65279  # above this the NEAREST + MEAN update switches to recursive filtering
ACC_MAXIMUM = 65535


def to_fixed(matrix: np.ndarray) -> np.ndarray:
    """Rows 0..2 of (N, 4, 4) matrices as fixed-point integers (value * 2**14, ties to even), (N, 3, 4) int64."""
    return np.rint(np.asarray(matrix, float)[..., :3, :] * ONE).astype(np.int64)


@numba.njit(cache=True, inline="always")
def _fmul(a, b):
    return (a * b + HALF) >> 14


@numba.njit(cache=True, nogil=True)
def _paste_plus(images, voxel_T_pixel, frame_ok, mask, interpolation, mode, volume, acc):
    n, h, w = images.shape
    nz, ny, nx = volume.shape
    vol = volume.reshape(-1)
    accf = acc.reshape(-1)
    for f in range(n):
        if not frame_ok[f]:
            continue
        m = voxel_T_pixel[f]
        for r in range(h):
            ox = m[0, 3] + r * m[0, 1]
            oy = m[1, 3] + r * m[1, 1]
            oz = m[2, 3] + r * m[2, 1]
            for c in range(w):
                repeats = mask[r, c]
                if repeats == 0:
                    continue
                v = np.int64(images[f, r, c])
                px = ox + c * m[0, 0]
                py = oy + c * m[1, 0]
                pz = oz + c * m[2, 0]
                for _ in range(repeats):
                    if interpolation == NEAREST:
                        ix = (px + HALF) >> 14
                        iy = (py + HALF) >> 14
                        iz = (pz + HALF) >> 14
                        if ix < 0 or iy < 0 or iz < 0 or ix >= nx or iy >= ny or iz >= nz:
                            continue
                        i = (iz * ny + iy) * nx + ix
                        if mode == MEAN:
                            a = np.int64(accf[i])
                            if a <= ACC_THRESHOLD:
                                newa = a + ACC_UNIT
                                vol[i] = (v * ACC_UNIT + np.int64(vol[i]) * a) // newa
                                accf[i] = min(newa, ACC_MAXIMUM)
                            else:
                                vol[i] = np.uint8(v * (1.0 / 256) + np.int64(vol[i]) * (255.0 / 256))
                        elif mode == MAXIMUM:
                            if vol[i] < v:
                                vol[i] = v
                            accf[i] = ACC_UNIT
                        else:
                            vol[i] = v
                            accf[i] = ACC_UNIT
                    else:
                        x0, y0, z0 = px >> 14, py >> 14, pz >> 14
                        fx, fy, fz = px - (x0 << 14), py - (y0 << 14), pz - (z0 << 14)
                        x1 = x0 + (1 if fx != 0 else 0)
                        y1 = y0 + (1 if fy != 0 else 0)
                        z1 = z0 + (1 if fz != 0 else 0)
                        if x0 < 0 or y0 < 0 or z0 < 0 or x1 > nx - 1 or y1 > ny - 1 or z1 > nz - 1:
                            continue
                        rx, ry, rz = ONE - fx, ONE - fy, ONE - fz
                        for j in range(7, -1, -1):
                            dx, dy, dz = (j >> 2) & 1, (j >> 1) & 1, j & 1
                            yz = _fmul(fy if dy else ry, fz if dz else rz)
                            wgt = _fmul(fx if dx else rx, yz)
                            if wgt == 0:
                                continue
                            i = ((z1 if dz else z0) * ny + (y1 if dy else y0)) * nx + (x1 if dx else x0)
                            a0 = np.int64(accf[i])
                            a = a0 << 14
                            if mode == MEAN:
                                rr = a0 * 64  # fixed(acc / 256)
                                a = wgt + rr
                                q = np.int64(np.rint((wgt * v + rr * np.int64(vol[i])) / a * ONE))
                                vol[i] = (q + HALF) >> 14
                                a = a * ACC_UNIT
                            elif mode == MAXIMUM:
                                if wgt >= ONE // 8 and v > vol[i]:
                                    vol[i] = v
                                    a = wgt * ACC_UNIT
                            else:
                                if wgt >= ONE // 8:
                                    vol[i] = v
                                    a = wgt * ACC_UNIT
                            accf[i] = ACC_MAXIMUM if a >= ACC_MAXIMUM * ONE else (a + HALF) >> 14


def paste_frames_plus(images: np.ndarray, voxel_T_pixel: np.ndarray, frame_ok: np.ndarray, mask: np.ndarray,
                      shape: tuple[int, int, int], interpolation: str = "nearest",
                      mode: str = "mean") -> tuple[np.ndarray, np.ndarray]:
    """Compound uint8 frames exactly as PLUS (FULL optimisation) does.

    Parameters as :func:`reconstruction.compounding.paste_frames`; ``mask`` holds per-pixel paste counts.

    Returns
    -------
    (volume, accumulation): uint8 and uint16 (Z, Y, X); accumulation 256 per full-weight hit.
    """
    images = np.asarray(images)
    if images.dtype != np.uint8:
        raise ValueError(f"PLUS-compatible compounding reproduces PLUS's uint8 arithmetic; frames are "
                         f"{images.dtype}, use the default (float) compounding instead")
    volume = np.zeros(shape, np.uint8)
    acc = np.zeros(shape, np.uint16)
    _paste_plus(np.ascontiguousarray(images), to_fixed(voxel_T_pixel), np.ascontiguousarray(frame_ok, np.bool_),
                np.ascontiguousarray(mask, np.uint8), INTERPOLATIONS[interpolation], MODES[mode], volume, acc)
    return volume, acc
