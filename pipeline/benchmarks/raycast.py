"""``rbus bench raycast``: rays per second on a ~100k-triangle surface, the planner's caster vs plain trimesh.

The surface is a sphere of radius 50 mm with smooth radial bumps (a UV sphere, 99,840 triangles); rays
travel +z from a grid below it, as the planner casts them. The project's :class:`SurfaceRaycaster`
(Embree via open3d + float64 refinement, one thread) is timed against the obvious alternative, trimesh's
pure-NumPy ``ray_triangle.RayMeshIntersector`` (no Embree), on the same rays in the same process;
trimesh with Embree (embreex, which also re-solves its hit points in float64) is reported too.
Agreement: the hit masks, and the largest distance between the project's (and embreex's) hit points and
the float64 baseline's.
"""

from __future__ import annotations

import numpy as np
import trimesh
from trimesh.ray.ray_pyembree import RayMeshIntersector as EmbreexIntersector
from trimesh.ray.ray_triangle import RayMeshIntersector

from acquisition.raycast import SurfaceRaycaster
from pipeline.bench import median_seconds, note

RADIUS_M = 0.05
UV_COUNT = 160          # UV sphere resolution: 160 x 160 -> 99,840 triangles


def bumpy_sphere() -> trimesh.Trimesh:
    """A sphere (radius 50 mm) with radial bumps of 3 mm, ~100k triangles, metres."""
    mesh = trimesh.creation.uv_sphere(radius=RADIUS_M, count=[UV_COUNT, UV_COUNT])
    v = mesh.vertices
    unit = v / np.linalg.norm(v, axis=1, keepdims=True)
    bumps = 0.003 * np.sin(5 * np.arctan2(unit[:, 1], unit[:, 0])) * np.sin(4 * np.arccos(unit[:, 2]))
    return trimesh.Trimesh(unit * (RADIUS_M + bumps)[:, None], mesh.faces, process=False)


def grid_rays(n: int) -> tuple[np.ndarray, np.ndarray]:
    """About n rays travelling +z from a square grid 0.2 m below the centre, covering 90% of the radius."""
    side = int(np.ceil(np.sqrt(n)))
    g = np.linspace(-0.9 * RADIUS_M, 0.9 * RADIUS_M, side)
    X, Y = np.meshgrid(g, g)
    origins = np.column_stack([X.ravel(), Y.ravel(), np.full(X.size, -0.2)])
    return origins, np.tile([0.0, 0.0, 1.0], (len(origins), 1))


def run(repeat: int | None = None, quick: bool = False) -> dict:
    repeat = repeat or (3 if quick else 7)
    mesh = bumpy_sphere()
    origins, directions = grid_rays(20_000 if quick else 200_000)
    baseline_n = 500 if quick else 4_000          # the pure-NumPy caster is timed on a subset
    note(f"mesh: {len(mesh.faces)} triangles; {len(origins)} rays (baseline {baseline_n})")
    caster = SurfaceRaycaster(mesh.vertices, mesh.faces)
    ours_s = median_seconds(lambda: caster.cast(origins, directions, threads=1), repeat=repeat)
    note(f"SurfaceRaycaster: {ours_s:.3f} s")
    embreex = EmbreexIntersector(mesh)
    embreex_s = median_seconds(lambda: embreex.intersects_location(origins, directions, multiple_hits=False),
                               repeat=repeat)
    note(f"trimesh + embreex: {embreex_s:.3f} s")
    pick = np.linspace(0, len(origins) - 1, baseline_n).astype(int)
    baseline = RayMeshIntersector(mesh)
    base_o, base_d = origins[pick], directions[pick]
    base_s = median_seconds(lambda: baseline.intersects_location(base_o, base_d, multiple_hits=False),
                            repeat=max(1, repeat // 2))
    note(f"trimesh ray_triangle: {base_s:.3f} s")

    hits = caster.cast(base_o, base_d)
    ref_points, ref_ray, _ = baseline.intersects_location(base_o, base_d, multiple_hits=False)
    ref_hit = np.zeros(len(base_o), bool)
    ref_hit[ref_ray] = True
    both = hits.hit[ref_ray]
    deviation = np.linalg.norm(hits.points_m[ref_ray][both] - ref_points[both], axis=1)
    emb_points, emb_ray, _ = embreex.intersects_location(base_o, base_d, multiple_hits=False)
    emb_by_ray = dict(zip(emb_ray.tolist(), emb_points))
    emb_deviation = [np.linalg.norm(emb_by_ray[r] - p) for r, p in zip(ref_ray.tolist(), ref_points)
                     if r in emb_by_ray]
    rays_per_s = len(origins) / ours_s
    baseline_rays_per_s = baseline_n / base_s
    return {
        "triangles": int(len(mesh.faces)),
        "rays": int(len(origins)),
        "baseline_rays": int(baseline_n),
        "rays_per_s": round(rays_per_s),
        "baseline_rays_per_s": round(baseline_rays_per_s),
        "speedup": round(rays_per_s / baseline_rays_per_s, 1),
        "trimesh_embreex_rays_per_s": round(len(origins) / embreex_s),
        "hit_agreement": float(np.mean(hits.hit == ref_hit)),
        "max_hit_point_difference_m": float(deviation.max()) if len(deviation) else None,
        "trimesh_embreex_max_hit_point_difference_m": float(max(emb_deviation)) if emb_deviation else None,
        "threads": 1,
    }
