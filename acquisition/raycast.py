"""Ray casting on a triangle surface: Embree (open3d) finds the hit triangle, float64 refines the hit.

open3d's :class:`open3d.t.geometry.RaycastingScene` (Embree) casts millions of rays per second but works
in float32, so each hit is solved again in float64 with the exact Möller–Trumbore ray/triangle test on
the triangle Embree reported (Möller & Trumbore 1997, the test the paper used). The hit point then lies
on that triangle's plane to float64 precision, and the normal comes from the triangle's vertices (not
interpolated), as in the paper.

Normals point INTO the tissue: against the outward face normal of an outward-oriented surface, which
is the direction of the probe's z axis on the skin.
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np
import open3d as o3d
from scipy.spatial import cKDTree

from pipeline.errors import InputError

_INVALID_ID = np.uint32(o3d.t.geometry.RaycastingScene.INVALID_ID)


class SurfaceError(InputError):
    """A surface mesh cannot be ray cast (empty, non-finite, bad indices); the message says why."""


@dataclass(frozen=True, eq=False)
class RayHits:
    """Result of casting N rays.

    Attributes
    ----------
    hit : (N,) bool, the ray met the surface.
    distance_m : (N,) float64, ray parameter of the hit (metres for unit directions); inf on a miss.
    points_m : (N, 3) float64 hit points; NaN on a miss.
    triangle : (N,) int64 index into the mesh's faces of the hit triangle; -1 on a miss.
    normal_in : (N, 3) float64 unit normal of the hit triangle pointing into the tissue
        (minus the outward face normal); NaN on a miss.
    """

    hit: np.ndarray
    distance_m: np.ndarray
    points_m: np.ndarray
    triangle: np.ndarray
    normal_in: np.ndarray


class SurfaceRaycaster:
    """Cast rays onto a triangle mesh (vertices in metres, faces outward-oriented).

    Parameters
    ----------
    vertices_m : (V, 3) float vertex positions.
    faces : (F, 3) int vertex indices, counter-clockwise seen from outside (outward normals).

    Zero-area triangles cannot be hit meaningfully (their normal is undefined) and are left out of the
    scene; reported triangle indices always refer to the original ``faces``.
    """

    def __init__(self, vertices_m: np.ndarray, faces: np.ndarray):
        vertices = np.asarray(vertices_m, dtype=np.float64)
        faces = np.asarray(faces)
        if vertices.ndim != 2 or vertices.shape[1] != 3 or len(vertices) == 0:
            raise SurfaceError(f"surface vertices must be a non-empty (V, 3) array, got shape {vertices.shape}")
        if faces.ndim != 2 or faces.shape[1] != 3 or len(faces) == 0:
            raise SurfaceError(f"surface faces must be a non-empty (F, 3) array of vertex indices, "
                               f"got shape {faces.shape}; the mesh has no triangles")
        if not np.isfinite(vertices).all():
            raise SurfaceError("surface vertices contain NaN or inf; repair the mesh before planning")
        if not np.issubdtype(faces.dtype, np.integer) or faces.min() < 0 or faces.max() >= len(vertices):
            raise SurfaceError(f"surface faces must be integer indices in [0, {len(vertices) - 1}]")
        self.vertices_m = vertices
        self.faces = faces.astype(np.int64)
        a, b, c = (vertices[self.faces[:, k]] for k in range(3))
        cross = np.cross(b - a, c - a)
        area2 = np.linalg.norm(cross, axis=1)
        scale = np.ptp(vertices, axis=0).max()
        usable = area2 > (1e-12 * scale) ** 2
        if not usable.any():
            raise SurfaceError("every surface triangle has zero area; the mesh is degenerate")
        self._scene_faces = np.flatnonzero(usable)
        self.outward_normals = np.full_like(cross, np.nan)
        self.outward_normals[usable] = cross[usable] / area2[usable, None]
        # Embree runs in float32: shift to the mesh centre so float32 keeps the most digits near it.
        self._centre = 0.5 * (vertices.min(axis=0) + vertices.max(axis=0))
        self._centroids: cKDTree | None = None   # of the usable triangles, for mean_normal_in (built on use)
        self._area_normals_in = np.zeros((0, 3))   # area x inward normal of the usable triangles, m^2
        self._scene = o3d.t.geometry.RaycastingScene()
        self._scene.add_triangles(o3d.core.Tensor((vertices - self._centre).astype(np.float32)),
                                  o3d.core.Tensor(self.faces[self._scene_faces].astype(np.uint32)))

    def cast(self, origins_m: np.ndarray, directions: np.ndarray, threads: int = 0) -> RayHits:
        """First intersection of each ray ``origin + t * direction`` (t > 0) with the surface.

        Parameters
        ----------
        origins_m : (N, 3) ray origins.
        directions : (N, 3) or (3,) ray directions (normalised here).
        threads : Embree threads (0: all cores).
        """
        origins = np.atleast_2d(np.asarray(origins_m, dtype=np.float64))
        directions = np.broadcast_to(np.asarray(directions, dtype=np.float64), origins.shape)
        norms = np.linalg.norm(directions, axis=1)
        if not (np.isfinite(origins).all() and np.isfinite(directions).all()) or (norms == 0).any():
            raise InputError("ray origins and directions must be finite, with non-zero directions")
        directions = directions / norms[:, None]
        rays = np.empty((len(origins), 6), dtype=np.float32)
        rays[:, :3] = origins - self._centre
        rays[:, 3:] = directions
        found = self._scene.cast_rays(o3d.core.Tensor(rays), nthreads=threads)
        ids = found["primitive_ids"].numpy()
        hit = ids != _INVALID_ID
        distance, points, normal_in, triangle = _refine_hits(
            origins, directions, ids, found["t_hit"].numpy(), self._scene_faces, self.faces, self.vertices_m,
            self.outward_normals)
        return RayHits(hit=hit, distance_m=distance, points_m=points, triangle=triangle, normal_in=normal_in)

    def mean_normal_in(self, points_m: np.ndarray, triangle: np.ndarray, radius_m: float) -> np.ndarray:
        """The skin's mean inward normal around surface points: (N, 3) unit vectors.

        For each point (N, 3) on the surface and its triangle (N,), the area-weighted mean of the inward
        normals of its own triangle and of the triangles whose centroid lies within ``radius_m`` of the
        point and which face the same side (normals less than 90 deg from its own, so a thin fold's far
        side does not count). On a voxel-derived (MRI) surface a single triangle's normal carries the
        voxel staircase; the mean over the probe's footprint is the surface the probe face rests on.
        """
        if self._centroids is None:
            a, b, c = (self.vertices_m[self.faces[self._scene_faces, k]] for k in range(3))
            self._centroids = cKDTree((a + b + c) / 3.0)
            area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
            self._area_normals_in = -area[:, None] * self.outward_normals[self._scene_faces]
        points = np.atleast_2d(np.asarray(points_m, float))
        triangle = np.asarray(triangle, np.int64)
        own = np.searchsorted(self._scene_faces, triangle)   # hit triangles are usable ones
        mean = np.empty_like(points)
        for i, near in enumerate(self._centroids.query_ball_point(points, radius_m)):
            near = np.union1d(near, own[i]).astype(np.int64)
            normals = self._area_normals_in[near]
            total = normals[normals @ self._area_normals_in[own[i]] > 0.0].sum(axis=0)
            mean[i] = total / np.linalg.norm(total)
        return mean


@numba.njit(cache=True, nogil=True)
def _refine_hits(origins, directions, ids, t_embree, scene_faces, faces, vertices, outward_normals):
    """Float64 hits of rays on the triangles Embree found (ids into scene_faces; INVALID_ID = miss).

    The Möller–Trumbore solve of the ray against the hit triangle's plane; the barycentric bounds are not
    enforced, because the triangle is known to be hit and Embree's float32 test may land a hair outside
    its edges. A grazing ray (parallel to the plane) keeps Embree's distance.
    Returns distance (N,), points (N, 3), normal_in (N, 3), triangle (N,) with inf / NaN / -1 on misses.
    """
    n = len(origins)
    distance = np.full(n, np.inf)
    points = np.full((n, 3), np.nan)
    normal_in = np.full((n, 3), np.nan)
    triangle = np.full(n, -1, dtype=np.int64)
    for i in range(n):
        if ids[i] == _INVALID_ID:
            continue
        f = scene_faces[ids[i]]
        triangle[i] = f
        a, b, c = faces[f, 0], faces[f, 1], faces[f, 2]
        e1 = vertices[b] - vertices[a]
        e2 = vertices[c] - vertices[a]
        w = origins[i] - vertices[a]
        d = directions[i]
        p = _cross(d, e2)
        q = _cross(w, e1)
        nrm = outward_normals[f]
        grazing = abs(d[0] * nrm[0] + d[1] * nrm[1] + d[2] * nrm[2]) < 1e-6
        t = float(t_embree[i]) if grazing else (e2[0] * q[0] + e2[1] * q[1] + e2[2] * q[2]) / (
            e1[0] * p[0] + e1[1] * p[1] + e1[2] * p[2])
        distance[i] = t
        for k in range(3):
            points[i, k] = origins[i, k] + t * d[k]
            normal_in[i, k] = -nrm[k]
    return distance, points, normal_in, triangle


@numba.njit(cache=True, inline="always")
def _cross(u, v):
    return (u[1] * v[2] - u[2] * v[1], u[2] * v[0] - u[0] * v[2], u[0] * v[1] - u[1] * v[0])
