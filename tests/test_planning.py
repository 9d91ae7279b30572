"""Path planning: waypoint frames per the paper, even spacing, path kinds, the four variants, misses."""

import dataclasses
from pathlib import Path

import numpy as np
import pytest
import trimesh

from acquisition.placement import PlacementParams, assumed_base_T_phantom, true_base_T_phantom
from acquisition.planning import PlanError, PlanParams, apply_variant, plan_path
from pipeline import se3
from pipeline.params import ConfigError, build

SPACING = 0.002


def underside_heightfield(height, half_x=0.1, half_y=0.04, n=(121, 49)):
    """An open surface z = height(x, y) seen from below (outward normals point down, -z), metres."""
    xs, ys = np.linspace(-half_x, half_x, n[0]), np.linspace(-half_y, half_y, n[1])
    X, Y = np.meshgrid(xs, ys, indexing="ij")
    vertices = np.column_stack([X.ravel(), Y.ravel(), height(X, Y).ravel()])
    idx = np.arange(n[0] * n[1]).reshape(n)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()
    faces = np.vstack([np.column_stack([a, c, b]), np.column_stack([a, d, c])])   # clockwise from above
    return vertices, faces


def wavy(X, Y):
    """Sections that rise and fall along x and tilt laterally along y, like the paper's phantom."""
    return -0.06 + 0.012 * np.sin(2 * np.pi * X / 0.1) + 0.25 * Y * np.cos(2 * np.pi * X / 0.2)


def triangle_normals_in(vertices, faces, triangle):
    a, b, c = (vertices[faces[triangle, k]] for k in range(3))
    n = -np.cross(b - a, c - a)
    return n / np.linalg.norm(n, axis=1, keepdims=True)


def assert_paper_frames(planned, vertices, faces):
    T = planned.phantom_T_probe
    R = T[:, :3, :3]
    assert np.abs(np.einsum("nji,njk->nik", R, R) - np.eye(3)).max() < 1e-12
    assert np.abs(np.linalg.det(R) - 1).max() < 1e-12
    x, y, z, p = T[:, :3, 0], T[:, :3, 1], T[:, :3, 2], T[:, :3, 3]
    # z: the normal of the hit triangle from its vertices, into the tissue (upwards into the underside).
    normal = triangle_normals_in(vertices, faces, planned.triangle)
    assert np.arccos(np.clip(np.einsum("ij,ij->i", z, normal), -1, 1)).max() <= 1e-7
    assert np.linalg.norm(np.cross(z, normal), axis=1).max() <= 1e-9
    # x perpendicular to the direction of travel (to the next waypoint; the last keeps the previous one).
    for seg in np.unique(planned.segment):
        i = np.flatnonzero(planned.segment == seg)
        travel = np.diff(p[i], axis=0)
        travel = np.vstack([travel, travel[-1:]])
        travel /= np.linalg.norm(travel, axis=1, keepdims=True)
        assert np.abs(np.einsum("ij,ij->i", x[i], travel)).max() <= 1e-9
        # and x = z × travel (not minus it): y points back along the travel.
        assert (np.einsum("ij,ij->i", np.cross(z[i], travel), x[i]) > 0).all()
    assert np.abs(np.cross(z, x) - y).max() < 1e-12


@pytest.fixture(scope="module")
def wavy_surface():
    return underside_heightfield(wavy)


@pytest.mark.parametrize("kind", ["line", "spiral", "raster"])
def test_waypoint_frames_follow_the_paper(wavy_surface, kind):
    vertices, faces = wavy_surface
    planned = plan_path(vertices, faces, PlanParams(path=kind, waypoint_spacing_m=SPACING))
    assert len(planned) > 20 and planned.rays_missed == 0
    assert_paper_frames(planned, vertices, faces)
    # Every waypoint lies on its triangle and on the surface (heightfield within tessellation error).
    p = planned.phantom_T_probe[:, :3, 3]
    a = vertices[faces[planned.triangle, 0]]
    normal = triangle_normals_in(vertices, faces, planned.triangle)
    assert np.abs(np.einsum("ij,ij->i", p - a, normal)).max() <= 1e-12
    assert np.abs(p[:, 2] - wavy(p[:, 0], p[:, 1])).max() < 2e-4
    # Even arc length: s steps by exactly the spacing within a pass; chords match it on this smooth surface.
    same = np.diff(planned.segment) == 0
    assert np.allclose(np.diff(planned.s)[same], SPACING, rtol=0, atol=1e-12)
    chords = np.linalg.norm(np.diff(p, axis=0), axis=1)[same]
    assert chords.max() <= SPACING * 1.002
    if kind != "spiral":                          # a spiral's centre turns sharply: chord < arc there
        assert chords.min() >= SPACING * 0.99


def test_line_on_flat_underside_is_analytic():
    vertices, faces = underside_heightfield(lambda X, Y: np.full_like(X, -0.05))
    planned = plan_path(vertices, faces, PlanParams(path="line", margin_m=0.01, waypoint_spacing_m=SPACING))
    T = planned.phantom_T_probe
    # Along the longer side (x), from -90 mm to +90 mm, every 2 mm; frames exactly x=+y, y=-x, z=+z.
    assert np.allclose(T[:, :3, 3], np.column_stack([-0.09 + SPACING * np.arange(91), np.zeros(91),
                                                     np.full(91, -0.05)]), atol=1e-12)
    assert np.allclose(T[:, :3, :3], np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1.0]]), atol=1e-12)
    assert np.allclose(planned.s, SPACING * np.arange(91), atol=1e-12)


def test_spiral_is_archimedean_and_within_radius(wavy_surface):
    vertices, faces = wavy_surface
    params = PlanParams(path="spiral", centre_m=(0.01, 0.0), radius_m=0.03, turns=2.0)
    planned = plan_path(vertices, faces, params)
    uv = planned.phantom_T_probe[:, :2, 3] - [0.01, 0.0]
    r = np.linalg.norm(uv, axis=1)
    theta = np.unwrap(np.arctan2(uv[1:, 1], uv[1:, 0]))
    assert r[0] < 1e-12 and r.max() <= 0.03 + 1e-9
    # Archimedean: r grows linearly with the swept angle, 0.03 m over 2 turns.
    assert np.allclose(r[1:], 0.03 * (theta - theta[0] + np.arctan2(uv[1, 1], uv[1, 0])) / (4 * np.pi),
                       atol=2e-4)
    assert np.all(np.diff(planned.segment) == 0)


def test_raster_passes_are_boustrophedon_segments(wavy_surface):
    vertices, faces = wavy_surface
    params = PlanParams(path="raster", line_spacing_m=0.01, margin_m=0.005)
    planned = plan_path(vertices, faces, params)
    # Passes along x (the longer side), across y in [-35, 35] mm every 10 mm: 8 passes.
    assert np.unique(planned.segment).tolist() == list(range(8))
    p = planned.phantom_T_probe[:, :3, 3]
    for k in range(8):
        i = np.flatnonzero(planned.segment == k)
        assert np.allclose(p[i, 1], -0.035 + 0.01 * k, atol=1e-12)
        heading = np.sign(p[i[-1], 0] - p[i[0], 0])
        assert heading == (1 if k % 2 == 0 else -1)
        # The predefined pass lies in the ray-origin plane below the surface; the waypoints lie above it.
        pre = planned.predefined_m[planned.predefined_pass == k]
        assert np.allclose(pre[:, 2], vertices[:, 2].min() - 0.01) and np.allclose(pre[:, 1], p[i[0], 1])
        assert pre[:, 0].min() - 1e-12 <= p[i, 0].min() and p[i, 0].max() <= pre[:, 0].max() + 1e-12
    assert np.all(np.diff(planned.s) >= 0)


def test_ray_direction_is_configurable():
    """A surface facing +x, planned with rays travelling -x."""
    vertices, faces = underside_heightfield(wavy)
    turn = se3.rotation_about([0, 1, 0], -np.pi / 2)         # maps the underside (-z facing) to +x facing
    vertices = vertices @ turn.T
    params = PlanParams(path="line", ray_direction=(-1.0, 0.0, 0.0))
    planned = plan_path(vertices, faces, params)
    assert_paper_frames(planned, vertices, faces)
    assert (planned.phantom_T_probe[:, 0, 2] < 0).all()      # z into the tissue: along the rays


@pytest.fixture(scope="module")
def planned_wavy(wavy_surface):
    vertices, faces = wavy_surface
    return plan_path(vertices, faces, PlanParams(path="raster", line_spacing_m=0.02))


def test_variant_1_is_the_plan(planned_wavy):
    T = planned_wavy.phantom_T_probe
    assert np.array_equal(apply_variant(T, 1, (0, 0, 1)), T)


@pytest.mark.parametrize("ray", [(0, 0, 1.0), (0.2, -0.1, 1.0)])
def test_variants_2_to_4_hold_exactly_what_the_paper_holds(planned_wavy, ray):
    T = planned_wavy.phantom_T_probe
    d = np.asarray(ray) / np.linalg.norm(ray)
    height = T[:, :3, 3] @ d
    in_plane = T[:, :3, 3] - height[:, None] * d
    assert np.ptp(height) > 0.01 and np.ptp(T[:, :3, 2], axis=0).max() > 0.2   # the plan varies in both
    v2, v3, v4 = (apply_variant(T, v, ray) for v in (2, 3, 4))
    for v in (v2, v3, v4):
        se3.check_rigid(v)
    # 2: rotation of the first waypoint everywhere, positions as planned.
    assert np.array_equal(v2[:, :3, :3], np.broadcast_to(T[0, :3, :3], T[:, :3, :3].shape))
    assert np.array_equal(v2[:, :3, 3], T[:, :3, 3])
    # 3: rotation as planned; height along the ray that of the first waypoint; in-plane position as planned.
    assert np.array_equal(v3[:, :3, :3], T[:, :3, :3])
    assert np.abs(v3[:, :3, 3] @ d - height[0]).max() < 1e-15
    assert np.abs((v3[:, :3, 3] - (v3[:, :3, 3] @ d)[:, None] * d) - in_plane).max() < 1e-15
    # 4: both constant; only the in-plane position follows the plan.
    assert np.array_equal(v4[:, :3, :3], v2[:, :3, :3])
    assert np.array_equal(v4[:, :3, 3], v3[:, :3, 3])


def test_unknown_variant_is_refused(planned_wavy):
    with pytest.raises(PlanError, match="variant 5"):
        apply_variant(planned_wavy.phantom_T_probe, 5, (0, 0, 1))


def test_misses_fail_with_count_and_place_or_are_dropped():
    sphere = trimesh.creation.icosphere(subdivisions=4, radius=0.05)
    sphere.apply_translation([0, 0, -0.06])
    params = PlanParams(path="raster", line_spacing_m=0.01)
    with pytest.raises(PlanError, match=r"^\d+ of \d+ raster path rays .* missed the surface; ray origins "
                                        r"\(phantom mm\) e\.g\. \(-45\.0, -45\.0"):
        plan_path(sphere.vertices, sphere.faces, params)
    planned = plan_path(sphere.vertices, sphere.faces, PlanParams(path="raster", line_spacing_m=0.01,
                                                                   drop_misses=True))
    assert planned.rays_missed > 0
    assert np.unique(planned.segment).tolist() == list(range(10))   # each pass clipped to the sphere
    assert_paper_frames(planned, sphere.vertices, sphere.faces)
    with pytest.raises(PlanError, match="missed"):
        plan_path(sphere.vertices, sphere.faces, PlanParams(path="line", centre_m=(0.0, 0.2)))


def test_plan_params_validation():
    with pytest.raises(ConfigError, match="plan.path"):
        build(PlanParams, {"path": "zigzag"}, "x.toml", "plan")
    with pytest.raises(ConfigError, match="ray_direction"):
        build(PlanParams, {"ray_direction": [0, 0, 0]}, "x.toml", "plan")
    assert build(PlanParams, {"centre_m": [0.01, 0.02]}, "x.toml", "plan").centre_m == (0.01, 0.02)


def test_assumed_pose_carries_exactly_the_calibration_error():
    params = PlacementParams(calibration_error_mm=2.0, calibration_error_deg=1.5,
                             rotation_rpy_deg=(0.0, 10.0, 30.0))
    true = true_base_T_phantom(params)
    assert np.allclose(true[:3, 3], (0.55, 0.0, 0.80))
    a = assumed_base_T_phantom(params, np.random.default_rng(7))
    b = assumed_base_T_phantom(params, np.random.default_rng(7))
    assert np.array_equal(a, b)
    dt, dr = se3.distance(true, a)
    assert dt == pytest.approx(0.002, abs=1e-12) and dr == pytest.approx(np.deg2rad(1.5), abs=1e-12)
    explicit = PlacementParams(assumed_translation_m=(0.5, 0.1, 0.8), assumed_rotation_rpy_deg=(0, 0, 90))
    T = assumed_base_T_phantom(explicit, np.random.default_rng(0))
    assert np.allclose(T[:3, 3], (0.5, 0.1, 0.8)) and np.allclose(T[:3, 0], (0, 1, 0))
    with pytest.raises(ConfigError, match="both"):
        build(PlacementParams, {"assumed_translation_m": [0.5, 0, 0.8]}, "x.toml", "placement")


def test_inward_facing_surface_is_refused(wavy_surface):
    vertices, faces = wavy_surface
    with pytest.raises(PlanError, match="from inside"):
        plan_path(vertices, faces[:, ::-1], PlanParams(path="line"))
    with pytest.raises(PlanError, match="from inside"):      # rays travelling down meet the underside's back
        plan_path(vertices, faces, PlanParams(path="line", ray_direction=(0.0, 0.0, -1.0)))


def test_planning_is_deterministic(wavy_surface):
    vertices, faces = wavy_surface
    a, b = (plan_path(vertices, faces, PlanParams(path="spiral")) for _ in range(2))
    assert np.array_equal(a.phantom_T_probe, b.phantom_T_probe) and np.array_equal(a.s, b.s)


def paraboloid(X, Y):
    """A bowl seen from below, lowest at the origin: tilt atan(2 k r) from the vertical at radius r."""
    return -0.06 + 10.0 * (X**2 + Y**2)


def test_radial_passes_are_diameters_through_the_centre_each_starting_near_the_last_end():
    vertices, faces = underside_heightfield(paraboloid, half_x=0.05, half_y=0.05, n=(81, 81))
    params = PlanParams(path="radial", radial_passes=3, radius_m=0.03, waypoint_spacing_m=SPACING)
    planned = plan_path(vertices, faces, params)
    assert np.unique(planned.segment).tolist() == [0, 1, 2] and planned.rays_missed == 0
    assert_paper_frames(planned, vertices, faces)
    p = planned.phantom_T_probe[:, :3, 3]
    ends = []
    for k, angle in enumerate(np.deg2rad([0.0, 60.0, 120.0])):
        uv = p[planned.segment == k, :2]
        direction = np.array([np.cos(angle), np.sin(angle)])
        assert np.abs(uv @ np.array([-direction[1], direction[0]])).max() < 1e-9   # on the diameter
        along = uv @ direction
        assert np.isclose(np.abs(along).max(), 0.03, atol=SPACING) and along.min() < -0.028 < 0.028 < along.max()
        ends.append((uv[0], uv[-1]))
    for (_, previous_end), (start, end) in zip(ends[:-1], ends[1:]):
        assert np.linalg.norm(start - previous_end) < np.linalg.norm(end - previous_end)


def test_waypoints_tilted_past_the_limit_are_dropped_and_counted():
    vertices, faces = underside_heightfield(paraboloid, half_x=0.05, half_y=0.05, n=(81, 81))
    full = plan_path(vertices, faces, PlanParams(path="radial", radial_passes=2, radius_m=0.04))
    limited = plan_path(vertices, faces, PlanParams(path="radial", radial_passes=2, radius_m=0.04, max_tilt_deg=30.0))
    tilt = lambda planned: np.rad2deg(np.arccos(planned.phantom_T_probe[:, 2, 2]))  # from the +z rays
    assert tilt(full).max() > 35.0 and tilt(limited).max() <= 30.0
    # exactly the waypoints beyond 30 deg are gone (atan(2 k r) = 30 deg at r = 28.9 mm), each counted
    assert limited.tilt_dropped == int((tilt(full) > 30.0).sum()) > 0
    assert len(limited) == len(full) - limited.tilt_dropped
    r = np.linalg.norm(limited.phantom_T_probe[:, :2, 3], axis=1)
    assert r.max() <= np.tan(np.deg2rad(30.0)) / 20.0 + 1e-4
    with pytest.raises(PlanError, match="max_tilt_deg"):
        plan_path(vertices, faces, PlanParams(path="radial", radius_m=0.04, centre_m=(0.03, 0.0), max_tilt_deg=1.0,
                                              radial_passes=1, direction_deg=90.0))


def _normal_roughness_deg(path) -> float:
    """Mean second difference of the probe z axis from waypoint to waypoint within a pass, deg."""
    rough = []
    for k in np.unique(path.segment):
        z = path.phantom_T_probe[path.segment == k, :3, 2]
        rough.append(np.linalg.norm(z[2:] - 2 * z[1:-1] + z[:-2], axis=1))
    return float(np.degrees(np.concatenate(rough).mean()))


def test_mean_skin_normal_smooths_the_orientation_on_the_breast_mri():
    from acquisition.tissue_models import load_tissue_model
    from pipeline.config import load_config
    cfg = load_config(Path(__file__).resolve().parents[1] / "data" / "configs" / "default.toml")
    tissue = load_tissue_model(cfg)
    params = dataclasses.replace(cfg.plan, drop_unreachable=False, radial_passes=2, max_tilt_deg=90.0,
                                 normal_radius_m=0.0)
    single = plan_path(tissue.surface_vertices_m, tissue.surface_faces, params)
    footprint = plan_path(tissue.surface_vertices_m, tissue.surface_faces,
                          dataclasses.replace(params, normal_radius_m=0.005))
    # the same hits, only z differs; the triangles' normals jump several degrees per 2 mm step
    assert np.array_equal(single.phantom_T_probe[:, :3, 3], footprint.phantom_T_probe[:, :3, 3])
    assert _normal_roughness_deg(single) > 3.0
    assert _normal_roughness_deg(footprint) < 0.25 * _normal_roughness_deg(single)
    for pose in footprint.phantom_T_probe[:5]:
        assert np.allclose(pose[:3, :3].T @ pose[:3, :3], np.eye(3), atol=1e-12)


def test_arc_length_never_decreases_where_a_pass_splits(tmp_path):
    """A pass split by the tilt limit starts its next piece at the previous piece's end s: on this sphere
    (s_end + s_k) - s_k rounded 2.8e-17 below s_end, and write_plan refused the plan ('arc length s ...
    must not decrease'), as `rbus plan --surface breast_mri.nii.gz` did on the synthetic breast MRI."""
    from pipeline.stages.plan import make_plan
    from pipeline.store.plan import read_plan, write_plan
    sphere = trimesh.creation.icosphere(subdivisions=4, radius=0.05)
    for path, spacing in (("raster", 0.003), ("raster", 0.0025), ("spiral", 0.0017)):
        params = PlanParams(path=path, max_tilt_deg=50.0, waypoint_spacing_m=spacing, drop_misses=True)
        planned = plan_path(sphere.vertices, sphere.faces, params)
        assert planned.tilt_dropped > 0 and len(np.unique(planned.segment)) > 1
        assert np.all(np.diff(planned.s) >= 0), (path, spacing)
        plan = make_plan(sphere.vertices, sphere.faces, params, np.eye(4))
        np.testing.assert_array_equal(read_plan(write_plan(tmp_path / f"{path}{spacing}.h5", plan)).s, planned.s)
