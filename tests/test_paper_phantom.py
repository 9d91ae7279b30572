"""The paper phantom: committed CAD mesh reproducible, its shape (size, tilt, height range) and labels."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest
import trimesh

from acquisition.paper_phantom import (PHANTOM_STL, PaperPhantomParams, build_paper_phantom, phantom_mesh,
                                       surface_depth_m, write_phantom_stl)
from acquisition.tissue import LABEL
from pipeline.params import ConfigError, build


@pytest.fixture(scope="module")
def mesh() -> trimesh.Trimesh:
    vertices, faces = phantom_mesh(PaperPhantomParams())
    return trimesh.Trimesh(vertices, faces, process=False)


def test_committed_stl_is_what_the_function_regenerates(tmp_path):
    regenerated = write_phantom_stl(tmp_path / "phantom.stl")
    assert regenerated.read_bytes() == PHANTOM_STL.read_bytes()
    assert PHANTOM_STL.stat().st_size < 5e6
    committed = trimesh.load_mesh(PHANTOM_STL, process=False)
    vertices, faces = phantom_mesh(PaperPhantomParams())
    np.testing.assert_allclose(committed.triangles, vertices[faces] * 1e3, atol=1e-4)  # STL is float32 mm


def test_stl_is_an_80_by_200_mm_block_hanging_below_the_attachment_plane():
    committed = trimesh.load_mesh(PHANTOM_STL)
    (x0, y0, z0), (x1, y1, z1) = committed.bounds
    assert (x0, x1, y0, y1) == pytest.approx((-40, 40, -100, 100), abs=1e-4)
    assert z1 == pytest.approx(0.0, abs=1e-6)
    assert z0 == pytest.approx(-65.0, abs=0.01)  # 50 mm thick + the 15 mm rise
    assert committed.is_watertight and committed.is_winding_consistent
    assert committed.volume == pytest.approx(80 * 200 * 50, rel=1e-4)  # the profiles average to zero


def test_mesh_is_closed_and_outward(mesh):
    assert mesh.is_watertight and mesh.is_winding_consistent and mesh.volume > 0
    lowest = np.argmin(mesh.triangles_center[:, 2])
    assert mesh.face_normals[lowest, 2] < -0.5  # the scanned face looks down


def test_lateral_tilt_reaches_plus_and_minus_20_degrees(mesh):
    normals = mesh.face_normals[mesh.face_normals[:, 2] < -0.3]  # the scanned face
    lateral = np.degrees(np.arctan2(normals[:, 0], -normals[:, 2]))
    assert lateral.max() == pytest.approx(20.0, abs=0.1)
    assert lateral.min() == pytest.approx(-20.0, abs=0.1)


def test_height_rises_and_falls_15_mm_along_the_scan():
    params = PaperPhantomParams()
    y = np.linspace(-0.1, 0.1, 4001)
    offset_mm = (surface_depth_m(params, 0.0, y) - params.thickness_m) * 1e3
    assert offset_mm.max() == pytest.approx(15.0, abs=0.01)
    assert offset_mm.min() == pytest.approx(-15.0, abs=0.01)
    # the ends are flat at the reference thickness: the probe starts and ends on a level surface
    assert offset_mm[0] == 0.0 and offset_mm[-1] == 0.0


def _max_normal_turn_rad(params, x, step_m):
    """Largest angle between the surface normals of neighbouring points ``step_m`` apart along y at x."""
    y = np.arange(-params.length_m / 2, params.length_m / 2, step_m)
    e = 1e-6
    d = lambda xx, yy: surface_depth_m(params, xx, yy)
    normal = np.column_stack([(d(x + e, y) - d(x - e, y)) / (2 * e), (d(x, y + e) - d(x, y - e)) / (2 * e),
                              -np.ones_like(y)])
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    return np.max(np.arccos(np.clip(np.sum(normal[1:] * normal[:-1], axis=1), -1, 1)))


@pytest.mark.parametrize("x", [0.0, 0.04])
def test_transitions_are_smooth(x):
    # a C1 surface: the normal's turn between neighbours shrinks with their distance (a kink would not)
    params = PaperPhantomParams()
    coarse, fine = _max_normal_turn_rad(params, x, 1e-4), _max_normal_turn_rad(params, x, 5e-5)
    assert fine == pytest.approx(coarse / 2, rel=0.05)
    if x == 0.0:
        assert np.degrees(coarse) < 0.1 * 6  # on the centre line, at most 6 degrees per mm


def test_labels_match_the_mesh_and_hold_the_inclusions(mesh):
    start = time.perf_counter()
    model = build_paper_phantom()
    assert time.perf_counter() - start < 2.0
    voxel = model.spacing_m[0]
    body_volume = np.count_nonzero(model.labels) * voxel ** 3
    assert body_volume == pytest.approx(mesh.volume, rel=0.01)
    for name in ("cyst", "lesion", "pvc_graphite"):
        assert model.label_at(model.landmarks_m[name][None])[0] == LABEL[name]
        assert np.any(model.labels == LABEL[name])
    # just inside the scanned face is PVC, just outside is air
    rng = np.random.default_rng(0)
    faces = rng.choice(np.flatnonzero(mesh.face_normals[:, 2] < -0.3), 500)
    on_surface = mesh.triangles_center[faces]
    normal = mesh.face_normals[faces]
    inside = model.label_at(on_surface - 1.5 * voxel * normal)
    outside = model.label_at(on_surface + 1.5 * voxel * normal)
    assert np.all(inside != LABEL["air"]) and np.all(outside == LABEL["air"])


def test_overlapping_sections_are_refused():
    with pytest.raises(ConfigError, match="overlap"):
        build(PaperPhantomParams, {"tilt_section_m": [-0.09, 0.0], "height_section_m": [-0.01, 0.09]})
    with pytest.raises(ConfigError, match="thick"):
        build(PaperPhantomParams, {"thickness_m": 0.02, "height_amplitude_m": 0.02})


def test_tilt_parameter_sets_the_tilt():
    params = build(PaperPhantomParams, {"max_tilt_rad": math.radians(10)})
    vertices, faces = phantom_mesh(params)
    normals = trimesh.Trimesh(vertices, faces, process=False).face_normals
    down = normals[normals[:, 2] < -0.3]
    assert np.degrees(np.arctan2(down[:, 0], -down[:, 2])).max() == pytest.approx(10.0, abs=0.1)
