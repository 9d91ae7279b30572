"""The scatterer field: random sub-resolution scatterers fixed in tissue (phantom) coordinates.

Space is cut into cubic cells of side ``cell_m`` in the phantom frame. Each cell holds a scatterer with
probability ``occupancy`` (from the tissue's scatterer density) and a complex amplitude drawn from a
hash of the cell's integer index and a seed, so the field needs no storage, is the same whichever
frame looks at it (compounding overlapping frames sees the same speckle) and is deterministic for a
seed. Amplitudes have zero mean and unit mean power over occupied cells; the simulator scales them by
each tissue's scattering strength.

The simulator samples the field along each scan line only (no integration over the beam's elevation
width), so two frames share speckle where they sample the same tissue points and decorrelate once the
probe moves by about one cell across the beam; a real beam's ~1 mm elevation width would keep
neighbouring frames partly correlated.
"""

from __future__ import annotations

import numba
import numpy as np

_M1 = np.uint64(0x9E3779B97F4A7C15)
_M2 = np.uint64(0xC2B2AE3D27D4EB4F)
_M3 = np.uint64(0x165667B19E3779F9)
_F1 = np.uint64(0xFF51AFD7ED558CCD)
_F2 = np.uint64(0xC4CEB9FE1A85EC53)
_S33 = np.uint64(33)
_OFFSET = np.int64(1 << 40)      # keeps cell indices positive before the unsigned hash
_BITS = np.uint64(0xFFFFF)       # 20-bit fields of the hash
_SCALE = 1.0 / float(1 << 20)
_AMPLITUDE = float(np.sqrt(6.0))  # uniform on [-0.5, 0.5) times sqrt(6): variance 1/2 per component
CELL_INDEX_LIMIT = 2**31         # the field covers cells with |integer index| below this (int32 indices)


@numba.njit(cache=True, inline="always", error_model="numpy")
def cell_hash(ix: np.int64, iy: np.int64, iz: np.int64, seed: np.uint64) -> np.uint64:
    """64-bit hash of an integer cell index and a seed (murmur3 finaliser of a multiplicative mix)."""
    h = (np.uint64(ix + _OFFSET) * _M1) ^ (np.uint64(iy + _OFFSET) * _M2) ^ (np.uint64(iz + _OFFSET) * _M3) ^ seed
    h ^= h >> _S33
    h *= _F1
    h ^= h >> _S33
    h *= _F2
    h ^= h >> _S33
    return h


def amplitude_gain(occupancy):
    """Scale of an occupied cell's amplitude that gives unit mean power per cell: sqrt(6 / occupancy)."""
    return _AMPLITUDE / np.sqrt(occupancy)


@numba.njit(cache=True, inline="always", error_model="numpy")
def scatterer(x: float, y: float, z: float, inv_cell: float, seed: np.uint64, occupancy: float, gain: float):
    """Complex amplitude (re, im) of the scatterer in the cell holding phantom point (x, y, z) m.

    ``inv_cell`` is 1 / cell side (1/m). A cell is empty (0, 0) with probability 1 - ``occupancy``;
    occupied cells have amplitude variance 1 / ``occupancy``, so the mean power per cell is 1: ``gain``
    is ``amplitude_gain(occupancy)`` (passed in, so that callers with few occupancies compute it once).
    The point must lie within ``CELL_INDEX_LIMIT`` cells of the origin (107 km at 50 um; callers check):
    the cell indices and the hash's 20-bit fields pass through int32, which AVX2 converts to and from
    doubles four at a time (int64 one at a time; 0.34 -> 0.25 ms per 58000 scatterers).
    """
    h = cell_hash(np.int64(np.int32(np.floor(x * inv_cell))), np.int64(np.int32(np.floor(y * inv_cell))),
                  np.int64(np.int32(np.floor(z * inv_cell))), seed)
    if float(np.int32((h >> np.uint64(40)) & _BITS)) * _SCALE >= occupancy:
        return 0.0, 0.0
    re = (float(np.int32(h & _BITS)) * _SCALE - 0.5) * gain
    im = (float(np.int32((h >> np.uint64(20)) & _BITS)) * _SCALE - 0.5) * gain
    return re, im


@numba.njit(cache=True, error_model="numpy")
def _field(points: np.ndarray, inv_cell: float, seed: np.uint64, occupancy: float, gain: float,
           out: np.ndarray) -> None:
    for n in range(points.shape[0]):
        re, im = scatterer(points[n, 0], points[n, 1], points[n, 2], inv_cell, seed, occupancy, gain)
        out[n] = complex(re, im)


def scatterer_field(points_m: np.ndarray, cell_m: float, seed: int, occupancy: float = 1.0) -> np.ndarray:
    """Complex scatterer amplitudes at phantom points (N, 3) m, shape (N,) complex128."""
    if not cell_m > 0:
        raise ValueError(f"scatterer cell size {cell_m} m must be > 0")
    if not 0.0 < occupancy <= 1.0:
        raise ValueError(f"scatterer occupancy {occupancy} must be in (0, 1]")
    points = np.ascontiguousarray(points_m, dtype=np.float64).reshape(-1, 3)
    if len(points) and not np.abs(points).max() / cell_m < CELL_INDEX_LIMIT - 1:
        raise ValueError(f"scatterer points must be finite and within {CELL_INDEX_LIMIT - 1} cells "
                         f"({(CELL_INDEX_LIMIT - 1) * cell_m:.3g} m) of the origin; express them in a frame "
                         f"near the tissue")
    out = np.empty(len(points), dtype=np.complex128)
    _field(points, 1.0 / cell_m, np.uint64(seed), float(occupancy), float(amplitude_gain(occupancy)), out)
    return out


def occupancy(scatterer_density_per_mm3: np.ndarray, cell_m: float) -> np.ndarray:
    """Probability that a cell of side ``cell_m`` holds at least one scatterer (Poisson), per tissue."""
    cell_mm3 = (cell_m * 1e3) ** 3
    return 1.0 - np.exp(-np.asarray(scatterer_density_per_mm3, float) * cell_mm3)
