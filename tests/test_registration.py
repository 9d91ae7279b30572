"""Registration of skin contact points to the MRI skin: recovery of injected calibration errors, the
indentation correction, contact geometry against the probe's own, metrics against analytic values."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from acquisition.probe import ProbeParams
from pipeline import se3
from registration import metrics, rigid
from registration.contact_points import ContactError, contact_points, face_points, line_coupling, shift_along_normals
from registration.montecarlo import run_montecarlo
from registration.register import RegisterParams, evaluate, register_scan, scan_contacts
from registration.skin_target import SkinTarget
from registration.synthetic_scan import SyntheticScanParams, default_case

PARAMS = RegisterParams()


@pytest.fixture(scope="module")
def ellipsoid_case():
    return default_case(np.random.default_rng(1), "ellipsoid", SyntheticScanParams(frame_spacing_m=0.002))


@pytest.fixture(scope="module")
def ellipsoid_target(ellipsoid_case):
    return SkinTarget(ellipsoid_case.vertices_m, ellipsoid_case.faces)


@pytest.fixture(scope="module")
def mri_case():
    pytest.importorskip("acquisition.skin_surface")
    return default_case(np.random.default_rng(2), "mri", SyntheticScanParams(frame_spacing_m=0.0015))


def _contacts(case, **kw):
    return scan_contacts(case.scan, dataclasses.replace(PARAMS, **kw))


def test_breast_mri_scan_recovers_errors_up_to_10mm_10deg(mri_case):
    """The issue's requirement on the synthetic breast MRI's skin: 10 random initial errors up to
    10 mm / 10 deg (the short Monte Carlo) all recovered within 0.5 mm / 0.5 deg, lesion TRE <= 1 mm."""
    target = SkinTarget(mri_case.vertices_m, mri_case.faces)
    result = run_montecarlo(_contacts(mri_case), target, mri_case.true_base_T_phantom, mri_case.landmarks_m,
                            np.random.default_rng(3), trials=10, max_translation_m=0.01, max_rotation_deg=10.0)
    assert {"lesion", "cyst"} <= set(mri_case.landmarks_m)
    for row in result["results"]:
        assert row["status"] == "registered"
        assert row["translation_error_mm"] <= 0.5, row
        assert row["rotation_error_deg"] <= 0.5, row
        assert row["lesion_tre_max_mm"] <= 1.0, row
    assert result["success_rate"] == 1.0
    assert result["converged_rate"] == 1.0
    assert max(r["initial_translation_mm"] for r in result["results"]) > 5.0


def test_ellipsoid_scan_recovers_worst_case_error(ellipsoid_case, ellipsoid_target):
    """The largest injected error (10 mm and 10 deg at once) from the ellipsoidal breast, in several
    directions; the plain alternative (point-to-point ICP) does not reach the tolerance."""
    truth = ellipsoid_case.true_base_T_phantom
    rng = np.random.default_rng(4)
    for _ in range(3):
        assumed = truth @ se3.random_perturbation(rng, 0.010, np.deg2rad(10.0))
        reg = register_scan(ellipsoid_case.scan, ellipsoid_target, se3.inv(assumed), PARAMS)
        ev = evaluate(reg, ellipsoid_target, truth, ellipsoid_case.landmarks_m)
        assert ev["success"], ev["pose_error"]
        assert ev["initial_pose_error"]["translation_mm"] == pytest.approx(10.0, rel=1e-6)
        assert ev["surface_distance_after"]["mean_mm"] < 0.4 < ev["surface_distance_before"]["mean_mm"]


def test_measured_indentation_is_accounted_for(ellipsoid_target):
    """Points on the compressed skin (no indentation recorded) bias the registration by millimetres;
    per-line indentation removes the bias, one indentation per frame removes most of it."""
    errors = {}
    for mode in ("line", "frame", "none"):
        case = default_case(np.random.default_rng(5), "ellipsoid", SyntheticScanParams(frame_spacing_m=0.003),
                            indentation=mode)
        reg = register_scan(case.scan, ellipsoid_target, se3.inv(case.true_base_T_phantom), PARAMS)
        assert reg.contacts.indentation_source == mode
        tre = metrics.target_registration_errors_mm(reg.mri_T_base, case.true_base_T_phantom, case.landmarks_m)
        errors[mode] = max(tre.values())
    assert errors["line"] < 0.5
    assert errors["line"] < errors["frame"] < errors["none"]
    assert errors["none"] > 1.5


def test_contact_points_lie_on_the_rest_skin_without_noise(ellipsoid_case, ellipsoid_target):
    """With exact tracking and indentation, each coupled line's face point shifted back by its indentation
    along the skin normal lies on the mesh; along the probe axis (the guess before registration) nearly."""
    quiet = SyntheticScanParams(frame_spacing_m=0.01, tracking_noise_m=0.0, tracking_noise_rad=0.0, indentation_noise_m=0.0)
    case = default_case(np.random.default_rng(6), "ellipsoid", quiet)
    phantom_T_base = se3.inv(case.true_base_T_phantom)
    contacts = contact_points(case.scan, line_stride=1)
    assert len(contacts) > 1000
    along_axis = ellipsoid_target.distance(se3.apply(phantom_T_base, contacts.points_m))
    assert np.percentile(along_axis, 95) < 2e-4
    _, normals = ellipsoid_target.closest(se3.apply(phantom_T_base, contacts.face_m))
    exact = shift_along_normals(contacts, normals @ phantom_T_base[:3, :3])
    assert ellipsoid_target.distance(se3.apply(phantom_T_base, exact.points_m)).max() < 2e-5
    raw = contact_points(case.scan, line_stride=1, correct_indentation=False)
    assert raw.indentation_source == "none"
    inside = ellipsoid_target.distance(se3.apply(phantom_T_base, raw.points_m))
    assert np.median(inside) > 5e-4          # the face points are pressed ~1-3 mm into the skin


def test_face_points_follow_the_probe_geometry():
    probe = ProbeParams()
    face = face_points(probe.probe_T_image(), probe.columns)
    np.testing.assert_allclose(face[:, 0], probe.line_x_m(), atol=1e-12)
    np.testing.assert_allclose(face[:, 1:], 0.0, atol=1e-12)


def test_coupling_reads_a_band_below_the_face():
    """Every line's confidence is ~1 right under the face; coupling is decided a few millimetres down."""
    probe = ProbeParams()
    depth = probe.row_z_m()[None, :, None]
    conf = np.repeat(np.exp(-depth / 0.01), 2, axis=0) * np.ones((2, 1, probe.columns))   # uncoupled: falls fast
    conf[0, :, 10:20] = np.exp(-depth[0] / 0.2)           # lines 10-19 of frame 0 keep confident: coupled
    coupled = line_coupling(conf, probe.probe_T_image(), band_m=(0.005, 0.015), threshold=0.9)
    assert coupled[0].nonzero()[0].tolist() == list(range(10, 20))
    assert not coupled[1].any()
    assert line_coupling(conf, probe.probe_T_image(), band_m=(0.0, 0.0005), threshold=0.9).all()


def test_scan_without_confidence_is_refused(ellipsoid_case):
    frames = {k: v for k, v in ellipsoid_case.scan.frames.items() if k != "confidence"}
    with pytest.raises(ContactError, match="confidence"):
        contact_points(dataclasses.replace(ellipsoid_case.scan, frames=frames))


def test_global_start_recovers_a_pose_far_outside_the_local_basin(ellipsoid_case, ellipsoid_target):
    truth = ellipsoid_case.true_base_T_phantom
    assumed = truth @ se3.random_perturbation(np.random.default_rng(7), 0.05, np.deg2rad(60.0))
    params = dataclasses.replace(PARAMS, start="global")
    reg = register_scan(ellipsoid_case.scan, ellipsoid_target, se3.inv(assumed), params)
    ev = evaluate(reg, ellipsoid_target, truth, ellipsoid_case.landmarks_m, params)
    assert reg.icp.start == "global"
    assert ev["success"], ev["pose_error"]


def test_assumed_start_never_falls_back_to_the_global_one(ellipsoid_case, ellipsoid_target, monkeypatch):
    """start 'assumed' refines from the assumed pose only, however poor its fit: the fallback to the global
    starts is auto's (d8a6540 had made it run for 'assumed' too, so --start assumed could return a fit
    turned 180 deg)."""
    def no_global(*args, **kwargs):
        raise AssertionError("global alignment computed for start='assumed'")
    monkeypatch.setattr(rigid, "global_alignment", no_global)
    contacts = _contacts(ellipsoid_case)
    assumed = se3.inv(ellipsoid_case.true_base_T_phantom)
    result = rigid.register_rigid(contacts.points_m, -contacts.probe_axis, ellipsoid_target, assumed, "assumed",
                                  min_fitness=1.01, max_correction_deg=0.0)
    assert result.start == "assumed"
    with pytest.raises(AssertionError, match="global alignment"):
        rigid.register_rigid(contacts.points_m, -contacts.probe_axis, ellipsoid_target, assumed, "auto",
                             min_fitness=1.01)


def test_auto_start_prefers_a_plausible_fit_to_a_better_one_turned_over(ellipsoid_case, ellipsoid_target,
                                                                         monkeypatch):
    """auto: when the assumed pose's fit is poor (fitness below min_fitness) and a global start fits better
    turned by 180 deg, the turned fit would be reported implausible; a fit within the plausible correction
    wins instead (the own-MRI job: the whole image's skin includes the chest wall, the assumed fit had 0.81,
    a fit turned 179.7 deg won and the registration was refused). Fits are scored here by their turn from
    the assumed pose: 1.0 beyond 90 deg, 0.8 within."""
    assumed = se3.inv(ellipsoid_case.true_base_T_phantom)
    turned = se3.make(se3.rotation_about([0.0, 1.0, 0.0], np.pi)) @ assumed

    def scored(source, target, mri_T_base, *args, **kwargs):
        rotation_deg = np.rad2deg(se3.distance(se3.inv(assumed), se3.inv(mri_T_base))[1])
        return mri_T_base, type("Fit", (), {"fitness": 1.0 if rotation_deg > 90 else 0.8, "inlier_rmse": 1e-4})
    monkeypatch.setattr(rigid, "refine_point_to_plane", scored)
    monkeypatch.setattr(rigid, "global_alignment", lambda *args, **kwargs: turned)
    contacts = _contacts(ellipsoid_case)
    result = rigid.register_rigid(contacts.points_m, -contacts.probe_axis, ellipsoid_target, assumed, "auto")
    assert np.rad2deg(se3.distance(se3.inv(assumed), se3.inv(result.mri_T_base))[1]) <= 45.0
    # with a plausible correction allowed to be anything, the better (turned) fit wins as before
    result = rigid.register_rigid(contacts.points_m, -contacts.probe_axis, ellipsoid_target, assumed, "auto",
                                  max_correction_deg=180.0)
    assert result.fitness == 1.0


def test_metrics_against_analytic_values():
    truth = se3.make(translation=(0.55, 0.0, 0.8))
    error = se3.make(se3.rotation_about([0, 0, 1], np.deg2rad(2.0)), (0.003, 0.0, 0.0))
    mri_T_base = se3.inv(truth @ error)
    pose = metrics.pose_error(mri_T_base, truth)
    assert pose["translation_mm"] == pytest.approx(3.0) and pose["rotation_deg"] == pytest.approx(2.0)
    # a point at phantom p maps to error^-1 p: for p on the rotation axis only the translation remains
    tre = metrics.target_registration_errors_mm(mri_T_base, truth, {"on_axis": np.array([0.0, 0.0, -0.05]),
                                                                   "lesion_off": np.array([0.01, 0.0, 0.0])})
    assert tre["on_axis"] == pytest.approx(3.0)
    expected = np.linalg.norm(se3.apply(se3.inv(error), np.array([[0.01, 0.0, 0.0]]))[0] - [0.01, 0, 0]) * 1e3
    assert tre["lesion_off"] == pytest.approx(expected)
    assert metrics.landmark_kind("lesion_off") == "lesion" and metrics.landmark_kind("nipple") == "fiducial"


def test_surface_distances_on_a_sphere():
    import trimesh
    sphere = trimesh.creation.icosphere(subdivisions=6, radius=0.05)
    target = SkinTarget(sphere.vertices, sphere.faces)
    rng = np.random.default_rng(8)
    d = rng.normal(size=(500, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    offsets = rng.uniform(0.0, 0.002, 500)
    points = d * (0.05 + offsets[:, None])
    out = metrics.surface_distances_mm(points, np.eye(4), target)
    chord = 0.05 * (1 - np.cos(np.deg2rad(1.2)))          # facets lie inside the sphere by at most this
    assert out["mean_mm"] == pytest.approx(1e3 * offsets.mean(), abs=1e3 * chord)
    assert out["max_mm"] == pytest.approx(1e3 * offsets.max(), abs=1e3 * chord)


def test_correction_beyond_the_plausible_is_flagged(ellipsoid_case, ellipsoid_target):
    """A fit far from the assumed pose (as a symmetric skin turned over gives) is reported implausible."""
    truth = ellipsoid_case.true_base_T_phantom
    assumed = truth @ se3.make(se3.rotation_about([0, 0, 1], np.deg2rad(8.0)))
    params = dataclasses.replace(PARAMS, max_correction_deg=3.0)
    reg = register_scan(ellipsoid_case.scan, ellipsoid_target, se3.inv(assumed), params)
    ev = evaluate(reg, ellipsoid_target, truth, ellipsoid_case.landmarks_m, params)
    assert reg.status == "implausible" and "8.0 deg" in reg.implausible
    assert ev["correction"]["rotation_deg"] == pytest.approx(8.0, abs=0.5)
    assert not ev["success"]


def test_lines_without_a_valid_indentation_are_left_out(ellipsoid_case):
    """The scan loop marks lines out of contact with indentation -1: such a line, if its confidence
    says coupled, has no usable indentation and gives no contact point."""
    frames = dict(ellipsoid_case.scan.frames)
    marked = frames["indentation_m"].copy()
    marked[:, :50] = -1.0
    scan = dataclasses.replace(ellipsoid_case.scan, frames={**frames, "indentation_m": marked})
    full = contact_points(ellipsoid_case.scan, line_stride=1)
    kept = contact_points(scan, line_stride=1)
    assert kept.line.min() >= 50 and 0 < len(kept) < len(full)
    np.testing.assert_allclose(kept.points_m, full.points_m[full.line >= 50])


def test_icp_gives_the_same_bits_on_every_call(ellipsoid_case, ellipsoid_target):
    """Same points and start, same registration to the bit: with several threads open3d's ICP summed its
    normal equations in whatever order its threads finished (results differed at rounding level)."""
    contacts = _contacts(ellipsoid_case)
    start = se3.make(se3.rotation_about(np.array([1.0, 2.0, 3.0]) / np.sqrt(14.0), np.deg2rad(3.0)),
                     np.array([0.002, -0.001, 0.003])) @ ellipsoid_case.true_base_T_phantom
    source = rigid.point_cloud(contacts.points_m)
    results = [rigid.refine_point_to_plane(source, ellipsoid_target, se3.inv(start))[0] for _ in range(6)]
    for T in results[1:]:
        assert np.array_equal(T, results[0]), np.abs(T - results[0]).max()
