"""The MRI-derived skin mesh against the synthetic MRI's true skin (its labels, which it never saw)."""

from __future__ import annotations

import numpy as np
import open3d as o3d
import pytest
import trimesh
from skimage.measure import marching_cubes

from acquisition.breast_mri import BreastMRIParams, body_signed_distance_m, synthesize_breast_mri
from acquisition.mesh_repair import MeshError
from acquisition.skin_surface import SkinSurfaceParams, extract_skin_surface, voxel_z_mm
from pipeline.params import build

CROP = SkinSurfaceParams(crop_z_m=-0.002)  # just below the bed plane: the hanging breast only


def mri_at(voxel_size_m: float, seed: int = 0, **overrides):
    return synthesize_breast_mri(build(BreastMRIParams, {"voxel_size_m": voxel_size_m, **overrides}), seed)


def label_surface(mri, crop_z_m: float) -> trimesh.Trimesh:
    """Marching cubes of the labels' body (everything but air) below the crop plane, in metres."""
    body = (mri.labels != 0).transpose(2, 1, 0).astype(np.float32)
    body[np.broadcast_to(voxel_z_mm(mri.affine_mm, body.shape) > crop_z_m * 1e3, body.shape)] = 0.0
    vertices, faces, _, _ = marching_cubes(np.pad(body, 1), 0.5)
    a = mri.affine_mm
    return trimesh.Trimesh(((vertices - 1) @ a[:3, :3].T + a[:3, 3]) * 1e-3, faces)


def distances_m(points: np.ndarray, mesh: trimesh.Trimesh) -> np.ndarray:
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(mesh.vertices.astype(np.float32)),
                        o3d.core.Tensor(mesh.faces.astype(np.uint32)))
    return scene.compute_distance(o3d.core.Tensor(points.astype(np.float32))).numpy()


@pytest.mark.parametrize("voxel_size_m, seed, bias", [(0.002, 0, 0.15), (0.0015, 1, 0.15), (0.002, 2, 0.4)])
def test_skin_mesh_lies_within_one_voxel_of_the_true_skin(voxel_size_m, seed, bias):
    mri = mri_at(voxel_size_m, seed, bias_amplitude=bias)
    skin = extract_skin_surface(mri.image.transpose(2, 1, 0), mri.affine_mm, CROP)
    truth = label_surface(mri, CROP.crop_z_m)
    mesh = trimesh.Trimesh(skin.vertices_m, skin.faces, process=False)
    to_truth = distances_m(mesh.vertices, truth) / voxel_size_m
    from_truth = distances_m(truth.vertices, mesh) / voxel_size_m
    assert to_truth.max() <= 1.0 and from_truth.max() <= 1.0
    assert to_truth.mean() < 0.25
    # and against the analytic teardrop the labels were drawn from (away from the crop cap)
    params = build(BreastMRIParams, {"voxel_size_m": voxel_size_m})
    below = skin.vertices_m[:, 2] < CROP.crop_z_m - 2 * voxel_size_m
    signed = body_signed_distance_m(params, *skin.vertices_m[below].T)
    assert np.abs(signed).max() <= voxel_size_m


def test_skin_mesh_is_watertight_and_outward():
    mri = mri_at(0.002)
    skin = extract_skin_surface(mri.image.transpose(2, 1, 0), mri.affine_mm, CROP)
    mesh = trimesh.Trimesh(skin.vertices_m, skin.faces, process=False)
    assert mesh.is_watertight and mesh.is_winding_consistent and mesh.volume > 0
    assert skin.repairs == ()  # marching cubes on the padded band field needs no repair
    lowest = np.argmin(mesh.triangles_center[:, 2])
    assert mesh.face_normals[lowest, 2] < -0.9  # the nipple's triangles look down, out of the body
    assert mesh.bounds[1, 2] == pytest.approx(CROP.crop_z_m, abs=0.002)  # capped at the crop plane


def test_without_a_crop_the_surface_closes_at_the_field_of_view():
    mri = mri_at(0.002)
    skin = extract_skin_surface(mri.image.transpose(2, 1, 0), mri.affine_mm)
    mesh = trimesh.Trimesh(skin.vertices_m, skin.faces, process=False)
    assert mesh.is_watertight and mesh.volume > 0
    assert mesh.bounds[1, 2] > 0.03  # includes the chest up to the top of the volume


def test_decimation_keeps_it_closed_and_close():
    mri = mri_at(0.002)
    skin = extract_skin_surface(mri.image.transpose(2, 1, 0), mri.affine_mm,
                                SkinSurfaceParams(crop_z_m=-0.002, max_faces=5000))
    assert len(skin.faces) <= 5000 and any("decimated" in r for r in skin.repairs)
    mesh = trimesh.Trimesh(skin.vertices_m, skin.faces, process=False)
    assert mesh.is_watertight and mesh.is_winding_consistent and mesh.volume > 0
    assert distances_m(mesh.vertices, label_surface(mri, -0.002)).max() <= 0.002


def test_a_mirroring_affine_gives_the_same_outward_surface():
    mri = mri_at(0.002)
    image = mri.image.transpose(2, 1, 0)
    flipped = image[::-1]  # i runs towards -x
    affine = mri.affine_mm.copy()
    affine[:3, 3] += affine[:3, 0] * (image.shape[0] - 1)
    affine[:3, 0] *= -1
    plain = extract_skin_surface(image, mri.affine_mm, CROP)
    mirrored = extract_skin_surface(flipped, affine, CROP)
    mesh = trimesh.Trimesh(mirrored.vertices_m, mirrored.faces, process=False)
    assert mesh.volume > 0 and mesh.is_watertight
    assert mesh.volume == pytest.approx(trimesh.Trimesh(plain.vertices_m, plain.faces).volume, rel=1e-3)


def test_a_volume_without_tissue_is_refused():
    image = np.zeros((20, 20, 20), np.float32)
    with pytest.raises(MeshError):
        extract_skin_surface(image, np.eye(4))
    with pytest.raises(MeshError, match="NaN"):
        extract_skin_surface(np.full((20, 20, 20), np.nan, np.float32), np.eye(4))


def test_smoothing_removes_the_staircase_so_normals_are_smooth():
    mri = mri_at(0.002)
    image = mri.image.transpose(2, 1, 0)

    def roughness_deg(iterations):
        skin = extract_skin_surface(image, mri.affine_mm, SkinSurfaceParams(crop_z_m=-0.002, taubin_iterations=iterations))
        mesh = trimesh.Trimesh(skin.vertices_m, skin.faces, process=False)
        return np.percentile(np.degrees(mesh.face_adjacency_angles), 90)

    raw, smoothed = roughness_deg(0), roughness_deg(6)
    assert raw > 15.0 and smoothed < raw / 3
