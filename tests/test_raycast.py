"""Ray casting against analytic surfaces: a plane, convex polytopes (a cylinder's prism), a sphere."""

import numpy as np
import pytest
import trimesh

from acquisition.raycast import SurfaceError, SurfaceRaycaster


def angle_between(a, b):
    """Angle (rad) between rows of a and b, accurate near zero."""
    a = a / np.linalg.norm(a, axis=1, keepdims=True)
    b = b / np.linalg.norm(b, axis=1, keepdims=True)
    return np.arctan2(np.linalg.norm(np.cross(a, b), axis=1), np.einsum("ij,ij->i", a, b))


def random_directions(rng, n, towards, max_angle_rad=1.0):
    """Unit directions at uniformly random angles up to ``max_angle_rad`` from the unit ``towards``."""
    tilt = rng.uniform(0, max_angle_rad, n)
    side = np.cross(towards, rng.normal(size=(n, 3)))
    side /= np.linalg.norm(side, axis=1, keepdims=True)
    return np.cos(tilt)[:, None] * towards + np.sin(tilt)[:, None] * side


def test_tilted_plane_exact():
    rng = np.random.default_rng(1)
    normal_out = np.array([0.3, -0.2, -1.0])
    normal_out /= np.linalg.norm(normal_out)
    point = np.array([0.55, -0.02, 0.78])          # far from the origin: float32 alone would lose ~1e-8 m
    u = np.cross(normal_out, [1.0, 0, 0])
    u /= np.linalg.norm(u)
    v = np.cross(normal_out, u)
    corners = point + 0.5 * np.array([-u - v, u - v, u + v, -u + v])
    faces = np.array([[0, 1, 2], [0, 2, 3]])
    if np.cross(corners[1] - corners[0], corners[2] - corners[0]) @ normal_out < 0:
        faces = faces[:, ::-1]
    caster = SurfaceRaycaster(corners, faces)
    origins = point + rng.uniform(-0.05, 0.05, (500, 3)) + 0.2 * normal_out
    directions = random_directions(rng, 500, -normal_out)
    hits = caster.cast(origins, directions)
    assert hits.hit.all()
    t_exact = ((point - origins) @ normal_out) / (directions @ normal_out)
    exact = origins + t_exact[:, None] * directions
    assert np.abs(hits.points_m - exact).max() <= 1e-9
    assert np.abs(hits.distance_m - t_exact).max() <= 1e-9
    # The normal points into the tissue: against the outward face normal.
    assert angle_between(hits.normal_in, np.tile(-normal_out, (500, 1))).max() <= 1e-9


def convex_entry(origins, directions, plane_normals, plane_offsets):
    """Analytic entry of rays into the convex polytope {x : n_k . x <= h_k}: (t, index of entry plane)."""
    nd = directions @ plane_normals.T
    no = origins @ plane_normals.T
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (plane_offsets - no) / nd
    t_enter = np.where(nd < 0, t, -np.inf)
    t_leave = np.where(nd > 0, t, np.inf)
    entry, leave = t_enter.max(axis=1), t_leave.min(axis=1)
    return entry, t_enter.argmax(axis=1), entry < leave


def test_cylinder_prism_exact_against_its_planes():
    """A tessellated cylinder is exactly a prism: the first hit is the analytic entry into the polytope."""
    sections, radius, height = 64, 0.04, 0.1
    centre = np.array([0.55, 0.0, 0.75])
    mesh = trimesh.creation.cylinder(radius=radius, height=height, sections=sections)
    mesh.apply_translation(centre)
    caster = SurfaceRaycaster(mesh.vertices, mesh.faces)
    # The prism's faces: the sides (normals at mid-angles of the sections) and the two caps.
    angles = np.unique(np.round(np.arctan2(mesh.face_normals[:, 1], mesh.face_normals[:, 0]), 9))
    side = mesh.face_normals[np.abs(mesh.face_normals[:, 2]) < 0.5]
    side = np.unique(np.round(side, 12), axis=0)
    assert len(side) == sections and len(angles) >= sections
    normals = np.vstack([side, [[0, 0, 1.0], [0, 0, -1.0]]])
    offsets = np.concatenate([side @ centre + radius * np.cos(np.pi / sections),
                              [centre[2] + height / 2, -(centre[2] - height / 2)]])
    rng = np.random.default_rng(2)
    aim = centre + rng.uniform(-0.025, 0.025, (2000, 3))
    directions = rng.normal(size=(2000, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    origins = aim - 0.3 * directions
    t_exact, plane, inside = convex_entry(origins, directions, normals, offsets)
    hits = caster.cast(origins, directions)
    assert (hits.hit == inside).all() and inside.all()
    assert np.abs(hits.distance_m - t_exact).max() <= 1e-9
    assert np.abs(hits.points_m - (origins + t_exact[:, None] * directions)).max() <= 1e-9
    assert angle_between(hits.normal_in, -normals[plane]).max() <= 1e-9


def test_sphere_within_tessellation_error_and_on_hit_triangle_plane():
    radius = 0.05
    mesh = trimesh.creation.icosphere(subdivisions=5, radius=radius)
    caster = SurfaceRaycaster(mesh.vertices, mesh.faces)
    rng = np.random.default_rng(3)
    n = 3000
    origins = np.column_stack([rng.uniform(-0.035, 0.035, (n, 2)), np.full(n, -0.2)])
    hits = caster.cast(origins, np.array([0, 0, 1.0]))
    assert hits.hit.all()
    # Exact: on the plane of the triangle it reports (independent plane solve from the vertices).
    a, b, c = (mesh.vertices[mesh.faces[hits.triangle, k]] for k in range(3))
    n_tri = np.cross(b - a, c - a)
    n_tri /= np.linalg.norm(n_tri, axis=1, keepdims=True)
    t_plane = np.einsum("ij,ij->i", a - origins, n_tri) / n_tri[:, 2]
    assert np.abs(hits.distance_m - t_plane).max() <= 1e-9
    assert angle_between(hits.normal_in, -n_tri).max() <= 1e-9
    # Inside the triangle (barycentric coordinates within float32 slack of [0, 1]).
    p = hits.points_m
    area = np.linalg.norm(np.cross(b - a, c - a), axis=1)
    for e0, e1 in ((a, b), (b, c), (c, a)):
        sub = np.einsum("ij,ij->i", np.cross(e1 - e0, p - e0), n_tri) / area
        assert sub.min() > -1e-5
    # Against the analytic sphere: between the innermost facet plane and the sphere.
    facet_depth = radius - (np.einsum("ij,ij->i", mesh.vertices[mesh.faces[:, 0]], mesh.face_normals)).min()
    r_hit = np.linalg.norm(p, axis=1)
    assert (r_hit <= radius + 1e-12).all() and (r_hit >= radius - facet_depth - 1e-12).all()
    t_sphere = -origins[:, 2] - np.sqrt(radius**2 - (origins[:, :2] ** 2).sum(axis=1))
    cos_incidence = np.sqrt(radius**2 - (origins[:, :2] ** 2).sum(axis=1)) / radius
    assert (np.abs(hits.distance_m - t_sphere) <= facet_depth / cos_incidence + 1e-12).all()
    # Normal: into the sphere, within the angular size of one facet.
    edge = mesh.edges_unique_length.max()
    assert angle_between(hits.normal_in, -p).max() <= edge / radius


def test_agrees_with_trimesh_reference():
    mesh = trimesh.creation.icosphere(subdivisions=3, radius=0.05)
    mesh.apply_translation([0.55, 0.0, 0.8])
    rng = np.random.default_rng(4)
    origins = np.column_stack([0.55 + rng.uniform(-0.04, 0.04, 300), rng.uniform(-0.04, 0.04, 300),
                               np.full(300, 0.6)])
    direction = np.array([0, 0, 1.0])
    hits = SurfaceRaycaster(mesh.vertices, mesh.faces).cast(origins, direction)
    reference = trimesh.ray.ray_triangle.RayMeshIntersector(mesh)
    ref_points, ref_ray, ref_tri = reference.intersects_location(origins, np.tile(direction, (300, 1)),
                                                                 multiple_hits=False)
    assert set(ref_ray) == set(np.flatnonzero(hits.hit))
    assert np.abs(hits.points_m[ref_ray] - ref_points).max() <= 1e-9
    assert (hits.triangle[ref_ray] == ref_tri).mean() > 0.99   # ties on shared edges may differ


def test_misses_are_reported():
    mesh = trimesh.creation.icosphere(subdivisions=2, radius=0.05)
    caster = SurfaceRaycaster(mesh.vertices, mesh.faces)
    origins = np.array([[0, 0, -0.2], [0.2, 0, -0.2], [0, 0, -0.2]])
    directions = np.array([[0, 0, 1.0], [0, 0, 1.0], [0, 0, -1.0]])
    hits = caster.cast(origins, directions)
    assert hits.hit.tolist() == [True, False, False]
    assert np.isinf(hits.distance_m[1:]).all() and np.isnan(hits.points_m[1:]).all()
    assert (hits.triangle[1:] == -1).all() and np.isnan(hits.normal_in[1:]).all()


@pytest.mark.parametrize("vertices, faces, message", [
    (np.zeros((0, 3)), np.zeros((0, 3), int), "non-empty"),
    (np.eye(3), np.zeros((0, 3), int), "no triangles"),
    (np.array([[0, 0, 0], [1, 0, 0], [0, np.nan, 0]]), np.array([[0, 1, 2]]), "NaN"),
    (np.eye(3), np.array([[0, 1, 3]]), "indices"),
    (np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0]]), np.array([[0, 1, 2]]), "zero area"),
])
def test_bad_meshes_are_refused(vertices, faces, message):
    with pytest.raises(SurfaceError, match=message):
        SurfaceRaycaster(vertices, faces)


def test_degenerate_triangles_are_skipped_with_original_indices():
    vertices = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [2, 0, 0]], float)
    faces = np.array([[0, 1, 3], [0, 1, 2]])          # the first is degenerate (collinear)
    hits = SurfaceRaycaster(vertices, faces).cast(np.array([[0.2, 0.2, -1]]), np.array([0, 0, 1.0]))
    assert hits.hit[0] and hits.triangle[0] == 1


def test_mean_normal_on_a_sphere_is_radial_and_on_a_voxel_staircase_is_the_plane():
    # sphere: the mean over any radius is the inward radial direction (up to the tessellation)
    sphere = trimesh.creation.icosphere(subdivisions=5, radius=0.06)
    raycaster = SurfaceRaycaster(sphere.vertices, sphere.faces)
    rng = np.random.default_rng(4)
    directions = random_directions(rng, 40, np.array([0.0, 0.0, 1.0]), 1.2)
    hits = raycaster.cast(-0.2 * directions, directions)
    for radius in (0.005, 0.01):
        mean = raycaster.mean_normal_in(hits.points_m, hits.triangle, radius)
        assert np.degrees(angle_between(mean, -hits.points_m)).max() < 0.5   # the cap's ragged rim
    # a plane tilted 20 deg, voxelised on a 1 mm grid and tessellated by marching cubes: single triangles
    # follow the staircase (steps every 2.7 mm), the mean over 5 mm follows the plane
    from skimage.measure import marching_cubes
    normal_out = np.array([np.sin(np.radians(20.0)), 0.0, -np.cos(np.radians(20.0))])
    grid = np.mgrid[0:40, 0:40, 0:40].transpose(1, 2, 3, 0) * 1e-3 - 0.02
    inside = (grid @ normal_out < 0.0).astype(float)   # a voxel mask, as an MRI segmentation gives
    verts, faces, _, _ = marching_cubes(inside, level=0.5, spacing=(1e-3,) * 3)
    verts -= 0.02
    if np.mean(np.cross(verts[faces[:, 1]] - verts[faces[:, 0]], verts[faces[:, 2]] - verts[faces[:, 0]])
               @ normal_out) < 0:
        faces = faces[:, ::-1]                      # outward = towards +normal_out (out of the mask)
    staircase = SurfaceRaycaster(verts, faces)
    uv = rng.uniform(-0.008, 0.008, (30, 2))
    hits = staircase.cast(np.column_stack([uv, np.full(30, -0.05)]), np.array([0.0, 0.0, 1.0]))
    assert hits.hit.all()
    single = np.degrees(angle_between(hits.normal_in, np.broadcast_to(-normal_out, (30, 3))))
    mean = staircase.mean_normal_in(hits.points_m, hits.triangle, 0.005)
    assert single.max() > 10.0
    assert single.max() > 20.0                      # the staircase's facets: 45 deg from the grid axes
    assert np.degrees(angle_between(mean, np.broadcast_to(-normal_out, (30, 3)))).max() < 2.5


def test_mean_normal_leaves_out_the_far_side_of_a_thin_fold():
    # a 1 mm thin box: the top face's mean normal over 5 mm does not mix in the bottom face
    slab = trimesh.creation.box(extents=(0.04, 0.04, 0.001))
    raycaster = SurfaceRaycaster(slab.vertices, slab.faces)
    hits = raycaster.cast(np.array([[0.003, -0.002, -0.05]]), np.array([0.0, 0.0, 1.0]))
    mean = raycaster.mean_normal_in(hits.points_m, hits.triangle, 0.005)
    assert np.allclose(mean, [[0.0, 0.0, 1.0]], atol=1e-12)
