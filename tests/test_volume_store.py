"""volume.h5 round trip and checks, .mha/.nrrd exports, the output grid rule and the memory check."""

from __future__ import annotations

import re

import h5py
import nrrd
import numpy as np
import pytest

from pipeline.store import StoreError
from pipeline.store.volume import Volume, read_volume, write_volume
from reconstruction.export import export_volume, read_volume_image
from reconstruction.metaimage import read_metaimage
from reconstruction.volume_extent import (VolumeGrid, VolumeTooLargeError, check_memory, frame_corners,
                                          grid_from_extent, grid_from_frames)


def make_volume(shape=(5, 6, 7)) -> Volume:
    rng = np.random.default_rng(1)
    data = rng.random(shape).astype(np.float32) * 200
    weight = (rng.random(shape) > 0.3).astype(np.float32) * 2.5
    filled = (weight == 0) & (rng.random(shape) > 0.5)
    return Volume(data=data, weight=weight, mask=weight > 0, filled=filled, spacing_m=np.array([5e-4, 6e-4, 7e-4]),
                  origin_m=np.array([0.1, -0.02, 0.8]), method="linear_mean", parameters={"fill_holes": True},
                  source="scan.h5")


def test_round_trip(tmp_path):
    vol = make_volume()
    back = read_volume(write_volume(tmp_path / "volume.h5", vol))
    for name in ("data", "weight", "mask", "filled", "spacing_m", "origin_m", "direction"):
        assert np.array_equal(getattr(back, name), getattr(vol, name)), name
    assert back.method == "linear_mean" and back.parameters == {"fill_holes": True} and back.source == "scan.h5"
    assert np.array_equal(back.base_T_volume, vol.base_T_volume)
    corner = back.base_T_voxel() @ np.array([6, 5, 4, 1.0])
    assert corner[:3] == pytest.approx(vol.origin_m + np.array([6, 5, 4]) * vol.spacing_m)


def test_reader_checks(tmp_path):
    path = write_volume(tmp_path / "volume.h5", make_volume())
    with h5py.File(path, "a") as f:
        del f["volume/weight"]
        f["volume/weight"] = np.zeros((2, 2, 2), np.float32)
    with pytest.raises(StoreError, match="weight shape"):
        read_volume(path)
    path = write_volume(tmp_path / "v2.h5", make_volume())
    with h5py.File(path, "a") as f:
        f["volume/spacing_m"][0] = -1
    with pytest.raises(StoreError, match="spacing_m"):
        read_volume(path)
    path.write_bytes(path.read_bytes()[:1000])
    with pytest.raises(StoreError, match="truncated"):
        read_volume(path)
    with pytest.raises(StoreError, match="mask shape"):
        write_volume(tmp_path / "v3.h5", Volume(**{**make_volume().__dict__, "mask": np.zeros((1, 1, 1), bool)}))


@pytest.mark.parametrize("suffix,dtype", [(".mha", "float32"), (".nrrd", "float32"), (".mha", "uint8")])
def test_exports_in_millimetres(tmp_path, suffix, dtype):
    vol = make_volume()
    path = export_volume(tmp_path / f"v{suffix}", vol, dtype)
    data, spacing, origin = read_volume_image(path)
    expected = vol.data if dtype == "float32" else np.floor(vol.data + 0.5).astype(np.uint8)
    assert data.dtype == np.dtype(dtype) and np.array_equal(data, expected)
    assert spacing == pytest.approx(vol.spacing_m) and origin == pytest.approx(vol.origin_m)
    if suffix == ".nrrd":
        _, header = nrrd.read(str(path))
        assert np.allclose(np.diag(header["space directions"]), vol.spacing_m * 1e3)
    else:
        header, _ = read_metaimage(path)
        assert [float(v) for v in header["ElementSpacing"].split()] == pytest.approx(vol.spacing_m * 1e3)


def test_grid_rule_of_plus():
    # one frame: 11 x 21 pixels of 1 mm mapped to base by a translation; clip rectangle 2..7 x 3..30
    base_T_pixel = np.eye(4)[None] * 1.0
    base_T_pixel[0, :3, :3] *= 1e-3
    base_T_pixel[0, :3, 3] = (0.1, 0.2, 0.3)
    corners = frame_corners((21, 11), (2, 3), (5, 27))
    assert corners[:, :2].min(axis=0).tolist() == [2, 3] and corners[:, :2].max(axis=0).tolist() == [7, 20]
    grid = grid_from_frames(base_T_pixel, np.ones(1, bool), (21, 11), (5e-4, 5e-4, 5e-4), (2, 3), (5, 27))
    assert grid.origin_m == pytest.approx((0.102, 0.203, 0.3))
    assert grid.size == (11, 35, 1)   # round(5 mm / 0.5 mm) + 1, round(17 / 0.5) + 1, one plane
    fixed = grid_from_extent((0.0, 0.0, 0.0), (1e-3,) * 3, (2, 5, 0, 0, 1, 3))
    assert fixed.origin_m == pytest.approx((0.002, 0.0, 0.001)) and fixed.size == (4, 1, 3)
    with pytest.raises(ValueError, match="no frame has a valid pose"):
        grid_from_frames(base_T_pixel, np.zeros(1, bool), (21, 11), (5e-4,) * 3)


def test_too_large_volume_is_refused_with_a_spacing_that_fits():
    grid = VolumeGrid(origin_m=(0, 0, 0), spacing_m=(1e-4,) * 3, size=(2000, 2000, 1000))
    with pytest.raises(VolumeTooLargeError) as info:
        check_memory(grid, max_memory_bytes=2**30)
    message = str(info.value)
    assert "2000 x 2000 x 1000 voxels" in message and "GiB" in message
    suggested = float(re.search(r"at least ([0-9.]+) x", message).group(1)) * 1e-3
    scale = 1e-4 / suggested
    fits = VolumeGrid(origin_m=(0, 0, 0), spacing_m=(suggested,) * 3,
                      size=tuple(int(np.ceil(n * scale)) for n in grid.size))
    check_memory(fits, max_memory_bytes=2**30)
    # the config keys it names are the [reconstruct] section's (it named a spacing_mm, which is not one)
    from dataclasses import fields
    from pipeline.config import RunConfig
    section = type(RunConfig().reconstruct)
    named = re.findall(r"\[reconstruct\] (\w+)", message)
    assert named and set(named) <= {f.name for f in fields(section)}, named
