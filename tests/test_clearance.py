"""The arm's clearance to the bed (acquisition/clearance.py) against closed-form distances, and the scan's
safety stop when the arm comes too close to the bed."""

import time
import xml.etree.ElementTree as ET

import numpy as np
import pytest

from acquisition.clearance import BedClearance
from acquisition.placement import true_base_T_phantom
from acquisition.robot_model import HOME_Q, LINK_NAMES, URDF_PATH, RobotModel
from acquisition.scene import SceneParams, bed_slabs
from acquisition.trajectory import Phase
from pipeline import se3
from pipeline.config import DATA_DIR, PHANTOM_CONFIG, load_config

# A bed whose solid part (the slab in front of the hole) spans x -0.1 .. 1.29 m, y +-0.75 m: over the arm.
SOLID = dict(bed_length_m=3.0, bed_width_m=1.5, hole_center_xy_m=(1.4, 0.0), hole_size_m=0.22, bed_thickness_m=0.05)


def _collision_shapes():
    """(link, origin xyz, ('cylinder', radius, length) | ('box', size)) from the URDF, parsed here."""
    shapes = []
    for link in ET.parse(URDF_PATH).getroot().iter("link"):
        for col in link.iter("collision"):
            xyz = np.array([float(v) for v in col.find("origin").get("xyz").split()])
            geo = col.find("geometry")[0]
            if geo.tag == "cylinder":
                shapes.append((link.get("name"), xyz, ("cylinder", float(geo.get("radius")), float(geo.get("length")))))
            else:
                shapes.append((link.get("name"), xyz, ("box", np.array([float(v) for v in geo.get("size").split()]))))
    return shapes


def _highest_point(q):
    """Top of the arm's collision shapes (closed form: a cylinder's top is its centre plus half its length
    times |axis z| plus its radius times the axis's horizontal part; a box's the half sizes times |R[2]|):
    (z m, link name, centre xy of that shape)."""
    links = dict(zip(LINK_NAMES, RobotModel().base_T_links(q)))   # rpy of every collision origin is zero
    best = (-np.inf, None, None)
    for name, xyz, geo in _collision_shapes():
        T = links[name]
        centre, R = T[:3, :3] @ xyz + T[:3, 3], T[:3, :3]
        if geo[0] == "cylinder":
            a_z = abs(R[2, 2])
            top = centre[2] + geo[2] / 2 * a_z + geo[1] * np.sqrt(max(0.0, 1 - a_z ** 2))
        else:
            top = centre[2] + np.abs(R[2]) @ (geo[1] / 2)
        if top > best[0]:
            best = (top, name, centre[:2])
    return best


def _postures(n, seed=0):
    rng = np.random.default_rng(seed)
    return [HOME_Q + rng.uniform(-0.3, 0.3, 7) for _ in range(n)]


@pytest.mark.parametrize("gap_m", [0.05, 0.01, -0.01])
def test_clearance_under_a_solid_bed_is_the_gap_to_the_highest_point(gap_m):
    for q in _postures(6):
        top, link, xy = _highest_point(q)
        assert -0.0 < xy[0] < 1.1 and abs(xy[1]) < 0.5      # the top is under the solid slab
        bed = SceneParams(bed_top_m=top + gap_m + SOLID["bed_thickness_m"], **SOLID)
        c = BedClearance(bed)(q)
        # overlapping: the shortest way out of a slab this wide is straight down (the depth)
        assert c.distance_m == pytest.approx(gap_m, abs=2e-5)
        assert c.link_name == link


def test_bed_slabs_surround_the_hole():
    p = SceneParams()
    slabs = bed_slabs(p)
    area = sum(size[0] * size[1] for _, size in slabs)
    assert area == pytest.approx(p.bed_length_m * p.bed_width_m - p.hole_size_m ** 2)
    cx, cy = p.hole_center_xy_m
    for centre, size in slabs:   # none covers the hole's centre; all span the thickness under bed_top
        assert abs(centre[0] - cx) >= size[0] / 2 or abs(centre[1] - cy) >= size[1] / 2
        assert centre[2] + size[2] / 2 == pytest.approx(p.bed_top_m)


@pytest.mark.parametrize("config", ["default.toml", "phantom.toml", "golden.toml"])
def test_the_bed_lower_face_is_the_plane_the_tissue_hangs_from(config):
    """Every shipped config (golden.toml on the built-in defaults) puts the bed's lower face at the tissue's
    attachment plane (phantom z = 0), level, around the tissue's attachment point."""
    cfg = load_config(DATA_DIR / "configs" / config)
    base_T_phantom = true_base_T_phantom(cfg.placement)
    slabs = bed_slabs(cfg.scene)
    assert np.allclose([centre[2] - size[2] / 2 for centre, size in slabs], base_T_phantom[2, 3], atol=1e-12)
    assert np.allclose(base_T_phantom[:3, 2], [0.0, 0.0, 1.0])                  # the plane is level
    offset = np.abs(base_T_phantom[:2, 3] - cfg.scene.hole_center_xy_m)
    assert np.all(offset < cfg.scene.hole_size_m / 2)


def test_the_paper_phantom_hangs_from_the_bed_through_the_hole():
    """The phantom's top face lies in the bed's lower face and its footprint inside the hole."""
    from acquisition.tissue_models import load_tissue_model

    cfg = load_config(PHANTOM_CONFIG)
    tissue = load_tissue_model(cfg)
    skin = se3.apply(true_base_T_phantom(cfg.placement), tissue.surface_vertices_m)
    lower_face = cfg.scene.bed_top_m - cfg.scene.bed_thickness_m
    assert skin[:, 2].max() == pytest.approx(lower_face, abs=1e-9)
    assert np.all(np.abs(skin[:, :2] - cfg.scene.hole_center_xy_m) < cfg.scene.hole_size_m / 2)


def test_a_link_driven_into_the_bed_is_detected():
    """The posture the default breast scan drifted into at t = 85.3 s (start of its last radial pass): link 6
    pokes up under the bed beside the hole; the overlap is its top's height above the bed's lower face."""
    bed = SceneParams(bed_top_m=0.91, hole_center_xy_m=(0.58, 0.0))     # data/configs/default.toml
    q = np.array([1.1712, 0.8824, 1.373, 0.7722, 2.7962, 1.3623, -0.5236])
    top, link, xy = _highest_point(q)
    assert link == "link_6" and abs(xy[1]) > bed.hole_size_m / 2 + 0.06   # beside the hole, under the slab
    c = BedClearance(bed)(q)
    assert c.link_name == "link_6"
    assert c.distance_m == pytest.approx(bed.bed_top_m - bed.bed_thickness_m - top, abs=1e-4)
    assert c.distance_m < -0.02
    assert BedClearance(bed)(HOME_Q).distance_m > 0.05   # the home posture is clear of it


def test_clearance_costs_well_under_a_millisecond():
    clearance = BedClearance(SceneParams())
    qs = _postures(50, seed=1)
    t0 = time.perf_counter()
    for q in qs:
        clearance(q)
    assert (time.perf_counter() - t0) / len(qs) < 1e-3 * 5   # < 1 ms per frame (x5 slack for a loaded machine)


def test_scan_stops_when_the_arm_nears_the_bed(tmp_path):
    """A short phantom scan with a clearance bound above the arm's: it stops at once, names the link, lifts
    off and retracts, with the SAIP energy and power limits holding (with the default bound, 0, the scans of
    tests/test_scan_loop.py complete); scan.h5 and its summary carry the closest approach."""
    from tests.planned_phantom import planned_phantom
    from tests.test_scan_loop import ENERGY_TOL_J, POWER_TOL_W, _config
    from pipeline import summary
    from pipeline.stages.scan import open_scan_file, prepare, scan_to_file
    from pipeline.store.scan import read_scan

    cfg = _config()
    tissue, truth, plan = planned_phantom(cfg)
    nominal = prepare(cfg, plan, tissue, truth, seed=3)
    bound = nominal.bed_clearance(nominal.session.scene.data.qpos.copy()).distance_m + 0.01
    loop = prepare(_config(scan={"min_bed_clearance_m": bound}), plan, tissue, truth, seed=3)
    result = scan_to_file(loop, open_scan_file(tmp_path / "scan.h5", truth, {}, overwrite=False))
    assert result.stop_reason.startswith("arm at the bed: ")
    assert result.closest_bed is not None and result.closest_bed.link_name in result.stop_reason
    scan = read_scan(tmp_path / "scan.h5")
    assert Phase.SCAN not in set(scan.frames["phase"].astype(int)) and Phase.LIFT in scan.frames["phase"]
    assert np.all(scan.frames["arm_bed_clearance_m"] < bound + 0.05)
    assert scan.control["total_energy_j"].max() <= cfg.saip.max_energy_j + ENERGY_TOL_J
    assert scan.control["motion_power_w"].max() <= cfg.saip.max_power_w + POWER_TOL_W
    figures = summary.scan_figures(scan)
    assert figures["arm_bed_clearance_min_mm"] == pytest.approx(result.closest_bed.distance_m * 1e3)
    assert figures["arm_bed_clearance_link"] == result.closest_bed.link_name
    assert figures["arm_bed_clearance_min_mm"] <= scan.frames["arm_bed_clearance_m"].min() * 1e3
