"""``volume.h5`` (schema ``rbus.volume/1``): a compounded ultrasound volume on a regular grid.

Layout::

    /volume/data      (Z, Y, X) float32   grey levels (holes 0 unless filled)
    /volume/weight    (Z, Y, X) float32   accumulated compounding weight (0: not hit)
    /volume/mask      (Z, Y, X) uint8     1 where compounding hit the voxel
    /volume/filled    (Z, Y, X) uint8     1 where hole filling set the voxel
    /volume/spacing_m (3,)  voxel size along x, y, z (array axes X, Y, Z), metres
    /volume/origin_m  (3,)  centre of voxel (0, 0, 0) in the base frame, metres
    /volume/direction (3, 3) columns: base-frame directions of the x, y, z voxel axes
    /volume/base_T_volume (4, 4) rigid: volume frame (metres, origin at voxel 0) -> base
    @method, @parameters (JSON), @source (the input file), @base_frame
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pipeline import store

KIND, VERSION = "volume", 1


@dataclass(frozen=True, eq=False)
class Volume:
    """A reconstructed volume; arrays are (Z, Y, X), geometry in metres."""

    data: np.ndarray
    weight: np.ndarray
    mask: np.ndarray
    spacing_m: np.ndarray
    origin_m: np.ndarray
    direction: np.ndarray = field(default_factory=lambda: np.eye(3))
    filled: np.ndarray | None = None
    method: str = ""
    parameters: dict = field(default_factory=dict)
    source: str = ""
    base_frame: str = "base"

    @property
    def base_T_volume(self) -> np.ndarray:
        T = np.eye(4)
        T[:3, :3] = self.direction
        T[:3, 3] = self.origin_m
        return T

    def base_T_voxel(self) -> np.ndarray:
        """Continuous voxel indices (x, y, z, 1) -> base metres."""
        T = self.base_T_volume
        T[:3, :3] = T[:3, :3] * np.asarray(self.spacing_m)[None, :]
        return T


def write_volume(path: str | Path, volume: Volume) -> Path:
    """Write ``volume`` atomically (gzip-compressed, chunked)."""
    path = Path(path)
    data = np.asarray(volume.data, np.float32)
    if data.ndim != 3:
        raise store.StoreError(f"{path}: volume data must be (Z, Y, X), got shape {data.shape}")
    for name, arr in (("weight", volume.weight), ("mask", volume.mask)):
        if np.shape(arr) != data.shape:
            raise store.StoreError(f"{path}: {name} shape {np.shape(arr)} differs from data {data.shape}")
    filled = np.zeros(data.shape, bool) if volume.filled is None else np.asarray(volume.filled, bool)
    chunks = tuple(min(n, 64) for n in data.shape)
    with store.atomic_h5(path, KIND, VERSION) as f:
        g = f.create_group("volume")
        for name, arr, dtype in (("data", data, np.float32), ("weight", volume.weight, np.float32),
                                 ("mask", volume.mask, np.uint8), ("filled", filled, np.uint8)):
            g.create_dataset(name, data=np.asarray(arr).astype(dtype), chunks=chunks, compression="gzip",
                             compression_opts=4, shuffle=True)
        g["spacing_m"] = np.asarray(volume.spacing_m, float)
        g["origin_m"] = np.asarray(volume.origin_m, float)
        g["direction"] = np.asarray(volume.direction, float)
        g["base_T_volume"] = volume.base_T_volume
        f.attrs["method"] = volume.method
        f.attrs["parameters"] = json.dumps(volume.parameters, sort_keys=True)
        f.attrs["source"] = str(volume.source)
        f.attrs["base_frame"] = volume.base_frame
    return path


def read_volume(path: str | Path) -> Volume:
    """Read a ``volume.h5``; shapes, spacing and the pose are checked."""
    path = Path(path)
    with store.open_h5(path, KIND, VERSION) as f:
        data = store.dataset(f, "volume/data")
        if data.ndim != 3:
            raise store.StoreError(f"{path}: /volume/data must be (Z, Y, X), got shape {data.shape}")
        arrays = {}
        for name in ("weight", "mask", "filled"):
            arr = store.dataset(f, f"volume/{name}")
            if arr.shape != data.shape:
                raise store.StoreError(f"{path}: /volume/{name} shape {arr.shape} differs from /volume/data "
                                       f"{data.shape}")
            arrays[name] = arr
        spacing = store.dataset(f, "volume/spacing_m", (3,))
        if not (np.isfinite(spacing).all() and (spacing > 0).all()):
            raise store.StoreError(f"{path}: /volume/spacing_m {spacing} must be positive metres")
        origin = store.dataset(f, "volume/origin_m", (3,))
        base_T_volume = store.transforms(f, "volume/base_T_volume")
        direction = store.dataset(f, "volume/direction", (3, 3))
        if not np.allclose(base_T_volume[:3, 3], origin) or not np.allclose(base_T_volume[:3, :3], direction):
            raise store.StoreError(f"{path}: /volume/base_T_volume disagrees with origin_m and direction")
        return Volume(data=data.astype(np.float32), weight=arrays["weight"].astype(np.float32),
                      mask=arrays["mask"].astype(bool), filled=arrays["filled"].astype(bool), spacing_m=spacing,
                      origin_m=origin, direction=direction, method=store.text_attr(f, "method", ""),
                      parameters=store.json_object(store.text_attr(f, "parameters", "{}"), f"{path} @parameters",
                                                   "rerun `rbus reconstruct`"),
                      source=store.text_attr(f, "source", ""), base_frame=store.text_attr(f, "base_frame", "base"))
