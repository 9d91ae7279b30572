"""``rbus bench skin_surface``: the MRI skin mesh, sub-voxel band marching cubes vs the binary-mask mesh.

On the synthetic breast MRI (1 mm voxels; 2 mm with ``--quick``), the project's
:func:`~acquisition.skin_surface.extract_skin_surface` (Otsu mask, cleaning, marching cubes of the image
at the air/skin half-maximum within a band around the mask, repair, decimation to 100k triangles) is
timed against the obvious alternative: marching cubes at 0.5 of the same Otsu mask's largest component
(binary, hole-filled; no repair, no decimation). Accuracy of both: distances (in voxels) from their
vertices to the labels' own skin surface (marching cubes of the label volume, which neither saw) and
the signed distance to the analytic teardrop the labels were drawn from.
"""

from __future__ import annotations

import numpy as np
import open3d as o3d
import trimesh
from scipy import ndimage
from skimage.filters import threshold_otsu
from skimage.measure import marching_cubes

from acquisition.breast_mri import BreastMRIParams, body_signed_distance_m, synthesize_breast_mri
from acquisition.skin_surface import SkinSurfaceParams, extract_skin_surface, largest_body, voxel_z_mm
from pipeline.bench import median_seconds, note

CROP_Z_M = -0.002  # the hanging breast, capped 2 mm below the bed plane


def binary_mask_surface(image: np.ndarray, affine_mm: np.ndarray,
                        smoothing_voxels: float) -> tuple[np.ndarray, np.ndarray]:
    """The obvious alternative: marching cubes of the Otsu mask's largest component, vertices in metres."""
    smoothed = ndimage.gaussian_filter(image, smoothing_voxels)
    below = voxel_z_mm(affine_mm, image.shape) <= CROP_Z_M * 1e3
    mask = ndimage.binary_fill_holes(largest_body(smoothed, threshold_otsu(smoothed[::2, ::2, ::2]),
                                                  np.broadcast_to(below, image.shape)))
    vertices, faces, _, _ = marching_cubes(np.pad(mask.astype(np.float32), 1), 0.5)
    return ((vertices - 1) @ affine_mm[:3, :3].T + affine_mm[:3, 3]) * 1e-3, faces


def _distances_voxels(points: np.ndarray, mesh: trimesh.Trimesh, voxel_m: float) -> np.ndarray:
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(mesh.vertices.astype(np.float32)),
                        o3d.core.Tensor(mesh.faces.astype(np.uint32)))
    return scene.compute_distance(o3d.core.Tensor(points.astype(np.float32))).numpy() / voxel_m


def _errors(vertices: np.ndarray, truth: trimesh.Trimesh, params: BreastMRIParams) -> dict:
    h = params.voxel_size_m
    to_labels = _distances_voxels(vertices, truth, h)
    below = vertices[:, 2] < CROP_Z_M - 2 * h
    analytic = np.abs(body_signed_distance_m(params, *vertices[below].T)) / h
    return {"max_error_voxels": float(to_labels.max()), "mean_error_voxels": float(to_labels.mean()),
            "max_analytic_error_voxels": float(analytic.max()), "mean_analytic_error_voxels": float(analytic.mean())}


def run(repeat: int | None = None, quick: bool = False) -> dict:
    repeat = repeat or (2 if quick else 5)
    params = BreastMRIParams(voxel_size_m=0.002 if quick else 0.001)
    mri = synthesize_breast_mri(params, seed=0)
    image, affine = mri.image.transpose(2, 1, 0), mri.affine_mm
    note(f"synthetic breast MRI {image.shape} at {params.voxel_size_m * 1e3:.1f} mm")
    skin_params = SkinSurfaceParams(crop_z_m=CROP_Z_M)
    ours_s = median_seconds(lambda: extract_skin_surface(image, affine, skin_params), repeat=repeat)
    note(f"extract_skin_surface: {ours_s:.2f} s")
    sigma = skin_params.smoothing_m / params.voxel_size_m
    base_s = median_seconds(lambda: binary_mask_surface(image, affine, sigma), repeat=repeat)
    note(f"binary-mask marching cubes: {base_s:.2f} s")

    body = (mri.labels != 0).transpose(2, 1, 0).astype(np.float32)
    body[np.broadcast_to(voxel_z_mm(affine, body.shape) > CROP_Z_M * 1e3, body.shape)] = 0.0
    v, f, _, _ = marching_cubes(np.pad(body, 1), 0.5)
    truth = trimesh.Trimesh(((v - 1) @ affine[:3, :3].T + affine[:3, 3]) * 1e-3, f)
    ours = extract_skin_surface(image, affine, skin_params)
    base_vertices, base_faces = binary_mask_surface(image, affine, sigma)
    mesh = trimesh.Trimesh(ours.vertices_m, ours.faces, process=False)
    result = {"voxel_size_mm": params.voxel_size_m * 1e3, "seconds": ours_s, "baseline_seconds": base_s,
              "faces": len(ours.faces), "baseline_faces": len(base_faces),
              "watertight": bool(mesh.is_watertight and mesh.volume > 0)}
    result.update(_errors(ours.vertices_m, truth, params))
    result.update({f"baseline_{k}": v for k, v in _errors(base_vertices, truth, params).items()})
    return result
