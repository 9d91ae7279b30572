"""The skin surface of an MRI volume, segmented from its intensities and tessellated by marching cubes.

1. Smooth the image (Gaussian) and split air from tissue with Otsu's threshold on the smoothed
   intensities: the body is bright against air whatever the bias field does to tissue contrast.
2. Clean the body mask: optionally drop everything above a crop plane (``crop_z_m``, e.g. just below
   the bed plane, so only the hanging breast remains and the surface is capped there), keep the largest
   connected component, close small gaps morphologically and fill enclosed holes (dark cysts, vessels).
3. Tessellate with marching cubes (scikit-image) the lightly smoothed image at the half-maximum of the
   air/skin step, but only in a band of a few voxels around the cleaned mask's boundary (inside it the
   field is +1, outside -1), so the skin is placed with sub-voxel accuracy and no inner structure makes
   a surface. The volume is padded with air, so the surface is closed at the crop plane and at the
   field of view's border.
4. Map the vertices through the volume's affine, smooth away the marching-cubes staircase (Taubin),
   decimate (open3d quadric decimation) to at most ``max_faces`` and repair into a watertight outward mesh in metres (:mod:`acquisition.mesh_repair`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import trimesh
import open3d as o3d
from scipy import ndimage
from skimage.filters import threshold_otsu
from skimage.measure import marching_cubes

from acquisition.mesh_repair import MeshError, repair_surface
from pipeline.params import param

BAND_VOXELS = 2  # half-width of the band around the mask boundary where the image places the surface


@dataclass(frozen=True)
class SkinSurfaceParams:
    """How the skin is segmented from an MRI volume and meshed."""

    smoothing_m: float = param(0.001, lo=0.0, hi=0.01, doc="Gaussian sigma of the smoothing before the threshold, m")
    closing_m: float = param(0.002, lo=0.0, hi=0.02, doc="radius of the morphological closing of the body mask, m")
    crop_z_m: float | None = param(None, lo=-10.0, hi=10.0,
                                   doc="keep only the body below this z of the volume's frame (m), capped there")
    max_faces: int = param(100_000, lo=1_000, hi=5_000_000, doc="decimate the mesh to at most this many triangles")
    taubin_iterations: int = param(6, lo=0, hi=200,
                                   doc="Taubin smoothing passes removing the marching-cubes staircase (whose "
                                       "triangle normals scatter by ~25 deg; 6 passes: 90 % within ~3 deg), so planned probe "
                                       "orientations are smooth; it keeps the volume and moves the surface ~0.1 mm")


@dataclass(frozen=True, eq=False)
class SkinSurface:
    """The skin mesh (metres, the volume's world frame), the Otsu air/tissue threshold and the repairs done."""

    vertices_m: np.ndarray
    faces: np.ndarray
    threshold: float
    repairs: tuple[str, ...]


def voxel_sizes_mm(affine_mm: np.ndarray) -> np.ndarray:
    """Voxel size (mm) along the i, j, k array axes of a 4x4 voxel-to-mm affine."""
    return np.linalg.norm(np.asarray(affine_mm, float)[:3, :3], axis=0)


def largest_body(smoothed: np.ndarray, threshold: float, below_crop: np.ndarray | None) -> np.ndarray:
    """The largest connected component of ``smoothed > threshold`` (below the crop plane)."""
    mask = smoothed > threshold
    if below_crop is not None:
        mask &= below_crop
    components, count = ndimage.label(mask)
    if count == 0:
        raise MeshError("no voxel of the volume is above the air/tissue threshold (below the crop plane); "
                        "check the volume and crop_z_m")
    sizes = np.bincount(components.ravel())
    sizes[0] = 0
    return components == np.argmax(sizes)


def close_and_fill(mask: np.ndarray, radius_voxels: np.ndarray) -> np.ndarray:
    """Morphological closing by an ellipsoid of ``radius_voxels`` (per axis), then 3D hole filling."""
    if np.any(radius_voxels > 0):
        pad = tuple((int(r) + 1, int(r) + 1) for r in radius_voxels)
        grid = np.ogrid[tuple(slice(-int(r), int(r) + 1) for r in radius_voxels)]
        ball = sum((g / max(int(r), 1)) ** 2 for g, r in zip(grid, radius_voxels)) <= 1.0
        mask = ndimage.binary_closing(np.pad(mask, pad), ball)[tuple(slice(p, -p) for p, _ in pad)]
    return ndimage.binary_fill_holes(mask)


def voxel_z_mm(affine_mm: np.ndarray, shape: tuple[int, int, int]) -> np.ndarray:
    """World z (mm) of every voxel centre of an (i, j, k) volume, broadcastable to ``shape``."""
    a = np.asarray(affine_mm, float)
    i, j, k = np.ogrid[:shape[0], :shape[1], :shape[2]]
    return a[2, 0] * i + a[2, 1] * j + a[2, 2] * k + a[2, 3]


def surface_level(image: np.ndarray, mask: np.ndarray) -> tuple[float, np.ndarray]:
    """The intensity half-way between air and the outermost tissue, and the lightly smoothed image.

    Air is the median outside the mask, the outer tissue (skin) the median of the mask's boundary layer;
    their mean is the half-maximum of the air/skin step, where the boundary lies. The image is smoothed by
    half a voxel (noise) rather than by ``smoothing_m``, which would blur the step and shift the surface.
    """
    light = ndimage.gaussian_filter(image, 0.5)
    outer_layer = mask & ~ndimage.binary_erosion(mask)
    air = float(np.median(light[~ndimage.binary_dilation(mask, iterations=BAND_VOXELS)]))
    skin = float(np.median(light[outer_layer]))
    return 0.5 * (air + skin), light


def extract_skin_surface(image: np.ndarray, affine_mm: np.ndarray,
                         params: SkinSurfaceParams | None = None) -> SkinSurface:
    """Segment the skin of an MRI volume and mesh it.

    Parameters
    ----------
    image : (I, J, K) intensities indexed like NIfTI data (i, j, k).
    affine_mm : 4x4 map from voxel indices (i, j, k, 1) to world millimetres.
    params : segmentation and meshing options.

    Returns
    -------
    SkinSurface with vertices in metres of the world frame and outward-oriented faces.
    """
    params = params or SkinSurfaceParams()
    image = np.asarray(image, dtype=np.float32)
    if image.ndim != 3 or min(image.shape) < 4:
        raise MeshError(f"an MRI volume must be 3D with at least 4 voxels per axis, got shape {image.shape}")
    if not np.isfinite(image).all():
        raise MeshError("the MRI volume contains NaN or infinite intensities; export it again")
    affine_mm = np.asarray(affine_mm, float)
    if not np.isfinite(affine_mm).all() or abs(np.linalg.det(affine_mm[:3, :3])) < 1e-12:
        raise MeshError("the MRI volume's affine is singular or not finite; fix its header (voxel spacing, axes)")
    voxel_mm = voxel_sizes_mm(affine_mm)
    smoothed = ndimage.gaussian_filter(image, params.smoothing_m * 1e3 / voxel_mm) if params.smoothing_m > 0 else image
    threshold = float(threshold_otsu(smoothed[::2, ::2, ::2]))
    below_crop = None
    if params.crop_z_m is not None:
        below_crop = np.broadcast_to(voxel_z_mm(affine_mm, image.shape) <= params.crop_z_m * 1e3, image.shape)
    body = largest_body(smoothed, threshold, below_crop)

    # everything else happens in the body's bounding box, grown by what closing and the band reach
    radius = np.maximum(np.rint(params.closing_m * 1e3 / voxel_mm).astype(int), 0)
    grow = radius + BAND_VOXELS + 2
    box = tuple(slice(max(int(ix.min()) - g, 0), min(int(ix.max()) + g + 1, n))
                for ix, g, n in zip(np.nonzero(body), grow, image.shape))
    mask = close_and_fill(body[box], radius)
    level, light = surface_level(image[box], mask)
    field = np.clip((light - level) / level, -1.0, 1.0)
    field[ndimage.binary_erosion(mask, iterations=BAND_VOXELS)] = 1.0
    field[~ndimage.binary_dilation(mask, iterations=BAND_VOXELS)] = -1.0
    if below_crop is not None:
        field[~below_crop[box]] = -1.0
    field = np.pad(field, 1, constant_values=-1.0)
    # scikit-image winds faces with normals towards decreasing values for a field high inside: flip them
    vertices_ijk, faces, _, _ = marching_cubes(field, level=0.0, allow_degenerate=False)
    faces = faces[:, ::-1]
    vertices_ijk += np.array([sl.start for sl in box]) - 1.0
    vertices_mm = vertices_ijk @ affine_mm[:3, :3].T + affine_mm[:3, 3]
    if np.linalg.det(affine_mm[:3, :3]) < 0:  # a mirroring affine turns the winding inside out
        faces = faces[:, ::-1]
    if params.taubin_iterations:
        mesh = trimesh.Trimesh(vertices_mm, faces, process=False)
        trimesh.smoothing.filter_taubin(mesh, lamb=0.5, nu=-0.53, iterations=params.taubin_iterations)
        vertices_mm = np.asarray(mesh.vertices)
    repairs: tuple[str, ...] = ()
    if len(faces) > params.max_faces:
        before = len(faces)
        vertices_mm, faces = _decimate(vertices_mm, faces, params.max_faces)
        repairs = (f"decimated {before} triangles to {len(faces)}",)
    surface = repair_surface(vertices_mm * 1e-3, faces, "MRI skin surface")
    return SkinSurface(surface.vertices, surface.faces, threshold, surface.repairs + repairs)


def _decimate(vertices: np.ndarray, faces: np.ndarray, max_faces: int) -> tuple[np.ndarray, np.ndarray]:
    """Quadric decimation (open3d) to at most ``max_faces`` triangles (the caller repairs the result)."""
    mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(vertices),
                                     o3d.utility.Vector3iVector(faces.astype(np.int32)))
    mesh = mesh.simplify_quadric_decimation(target_number_of_triangles=int(max_faces * 0.98))
    return np.asarray(mesh.vertices), np.asarray(mesh.triangles, np.int64)
