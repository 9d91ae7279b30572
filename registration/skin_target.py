"""The MRI skin mesh as a registration target: a dense point sample with normals for open3d's ICP, and
exact closest points / distances on the triangles (open3d's Embree scene) for metrics and observability."""

from __future__ import annotations

import numpy as np
import open3d as o3d

from pipeline.errors import InputError


class SkinTarget:
    """The skin surface in the MRI (phantom) frame, metres.

    Parameters
    ----------
    vertices_m (V, 3), faces (F, 3): the mesh; outward-oriented normals are assumed.
    spacing_m : mean spacing of the ICP target samples (area / spacing^2 points).
    seed : seed of the sampling (open3d samples with its own generator, seeded here).
    """

    def __init__(self, vertices_m: np.ndarray, faces: np.ndarray, spacing_m: float = 0.001, seed: int = 0):
        vertices_m = np.asarray(vertices_m, float)
        faces = np.asarray(faces, np.int64)
        if vertices_m.ndim != 2 or vertices_m.shape[1] != 3 or faces.ndim != 2 or faces.shape[1] != 3 or not len(faces):
            raise InputError(f"the MRI skin mesh must have (V, 3) vertices and (F, 3) faces, got "
                             f"{vertices_m.shape} and {faces.shape}; pass a triangle mesh")
        if not np.isfinite(vertices_m).all():
            raise InputError("the MRI skin mesh has NaN or infinite vertices; repair or re-export it")
        self.vertices_m = vertices_m
        self.faces = faces
        mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(vertices_m), o3d.utility.Vector3iVector(faces))
        mesh.compute_triangle_normals()
        area = mesh.get_surface_area()
        if not area > 0:
            raise InputError("the MRI skin mesh has zero area; pass the skin surface, not an empty or flat mesh")
        o3d.utility.random.seed(int(seed) % 2**31)
        n = int(np.clip(area / spacing_m**2, 1000, 2_000_000))
        self.cloud = mesh.sample_points_uniformly(number_of_points=n, use_triangle_normal=True)
        self.scene = o3d.t.geometry.RaycastingScene()
        self.scene.add_triangles(o3d.core.Tensor(vertices_m.astype(np.float32)), o3d.core.Tensor(faces.astype(np.uint32)))
        self.extent_m = float(np.linalg.norm(vertices_m.max(axis=0) - vertices_m.min(axis=0)))

    def closest(self, points_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Closest surface points (N, 3) and the unit outward normals of their triangles (N, 3)."""
        out = self.scene.compute_closest_points(o3d.core.Tensor(np.asarray(points_m, np.float32)))
        normals = out["primitive_normals"].numpy().astype(float)
        return out["points"].numpy().astype(float), normals / np.linalg.norm(normals, axis=1, keepdims=True)

    def distance(self, points_m: np.ndarray) -> np.ndarray:
        """Unsigned distance (N,) m from each point to the surface."""
        return self.scene.compute_distance(o3d.core.Tensor(np.asarray(points_m, np.float32))).numpy().astype(float)
