"""``rbus register`` and ``rbus register-montecarlo`` end to end on small files."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import trimesh

from pipeline import se3
from pipeline.cli import main
from acquisition.planning import PlanParams
from pipeline.stages.plan import make_plan
from pipeline.store.plan import write_plan
from pipeline.summary import registration_figures
from pipeline.store.volume import Volume, write_volume
from registration.register import ASSUMED_POSE_ATTR
from registration.report import read_registered_pose
from registration.synthetic_scan import SyntheticScanParams, default_case, write_scan

SMALL = SyntheticScanParams(frame_spacing_m=0.004, line_spacing_m=0.012, tracking_noise_m=0.0001)  # few frames: less noise


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    """A small synthetic scan (assumed pose off by 6 mm / 6 deg), its skin as STL (mm), landmarks (JSON mm)."""
    root = tmp_path_factory.mktemp("register")
    rng = np.random.default_rng(0)
    case = default_case(rng, "ellipsoid", SMALL)
    assumed = case.true_base_T_phantom @ se3.random_perturbation(rng, 0.006, np.deg2rad(6.0))
    scan = dataclasses.replace(case.scan, attrs={**case.scan.attrs, ASSUMED_POSE_ATTR: json.dumps(assumed.tolist())})
    write_scan(root / "scan.h5", scan)
    trimesh.Trimesh(case.vertices_m * 1e3, case.faces).export(root / "skin.stl")
    (root / "landmarks.json").write_text(json.dumps({k: (1e3 * v).tolist() for k, v in case.landmarks_m.items()}))
    truthless = dataclasses.replace(scan, ground_truth={})
    write_scan(root / "user_scan.h5", truthless)
    return root, case, assumed


def test_register_end_to_end(files):
    root, case, assumed = files
    out = root / "out" / "registration.json"
    code = main(["register", "--scan", str(root / "scan.h5"), "--mri", str(root / "skin.stl"),
                 "--landmarks", str(root / "landmarks.json"), "--out", str(out)])
    assert code == 0
    doc = json.loads(out.read_text())
    mri_T_base = np.array(doc["mri_T_base"])
    se3.check_rigid(mri_T_base)
    assert doc["status"] == "registered" and doc["success"]
    assert doc["initial_pose_error"]["translation_mm"] == pytest.approx(6.0, rel=1e-6)
    assert doc["pose_error"]["translation_mm"] < 0.5 and doc["pose_error"]["rotation_deg"] < 0.5
    assert all(v["tre_mm"] < 1.0 for v in doc["tre_mm"].values())
    assert doc["surface_distance_after"]["p95_mm"] < doc["surface_distance_before"]["p95_mm"]
    assert doc["unavailable"] == {}
    report = (root / "out" / "registration.md").read_text()
    assert "recovered calibration error" in report and "lesion_1" in report
    for name in doc["figures"].values():
        assert (root / "out" / name).stat().st_size > 10_000
    assert (root / "out" / "run.rrd").stat().st_size > 0
    np.testing.assert_allclose(read_registered_pose(out), se3.inv(mri_T_base), atol=1e-12)


def test_without_simulation_truth_the_report_says_what_it_cannot_give(files):
    root, _, _ = files
    out = root / "user" / "registration.json"
    assert main(["register", "--scan", str(root / "user_scan.h5"), "--mri", str(root / "skin.stl"),
                 "--out", str(out)]) == 0
    doc = json.loads(out.read_text())
    assert doc["status"] == "registered"
    assert {"pose_error", "tre_mm", "success"} <= set(doc["unavailable"])
    assert "pose_error" not in doc and "tre_mm" not in doc
    report = (root / "user" / "registration.md").read_text()
    assert "## Not available" in report and "no simulation truth" in report


def test_defaults_come_from_the_plan(files, tmp_path):
    """Without --mri, the plan next to the scan gives the skin mesh and the assumed pose."""
    root, case, assumed = files
    plan = make_plan(case.vertices_m, case.faces, PlanParams(path="raster", line_spacing_m=0.02, drop_misses=True),
                     base_T_phantom=assumed)
    write_plan(tmp_path / "plan.h5", plan)
    (tmp_path / "scan.h5").write_bytes((root / "scan.h5").read_bytes())
    assert main(["register", "--scan", str(tmp_path / "scan.h5"), "--out", str(tmp_path)]) == 0
    doc = json.loads((tmp_path / "registration.json").read_text())
    assert doc["inputs"]["mri_mesh"].endswith("plan.h5 /surface")
    assert doc["inputs"]["assumed_base_T_phantom"].endswith("plan.h5 /base_T_phantom")
    assert doc["success"]


def test_volume_gives_mri_T_volume_and_a_resliced_view(files, tmp_path):
    """A synthetic volume (tissue bright inside the skin at the true pose) registered with the scan: the
    result maps the volume frame into MRI coordinates."""
    root, case, _ = files
    spacing = 0.002
    origin = case.true_base_T_phantom[:3, 3] + [-0.07, -0.06, -0.09]
    shape = (50, 60, 70)                                   # (Z, Y, X) voxels of 2 mm
    k, j, i = np.indices(shape)
    base = origin + spacing * np.stack([i, j, k], axis=-1).reshape(-1, 3)
    mesh = trimesh.Trimesh(case.vertices_m, case.faces)
    inside = mesh.contains(se3.apply(se3.inv(case.true_base_T_phantom), base)).reshape(shape)
    volume = Volume(data=np.where(inside, 120.0, 5.0).astype(np.float32), weight=inside.astype(np.float32),
                    mask=inside, spacing_m=np.full(3, spacing), origin_m=origin, filled=np.zeros(shape, bool))
    write_volume(tmp_path / "volume.h5", volume)
    out = tmp_path / "registration.json"
    assert main(["register", "--scan", str(root / "scan.h5"), "--volume", str(tmp_path / "volume.h5"),
                 "--mri", str(root / "skin.stl"), "--out", str(out)]) == 0
    doc = json.loads(out.read_text())
    mri_T_volume = np.array(doc["mri_T_volume"])
    np.testing.assert_allclose(mri_T_volume, np.array(doc["mri_T_base"]) @ volume.base_T_volume, atol=1e-12)
    # the volume's first voxel lands where the true pose puts it in the MRI frame (within the registration error)
    true_mri = se3.apply(se3.inv(case.true_base_T_phantom), origin[None])[0]
    assert np.linalg.norm(mri_T_volume[:3, 3] - true_mri) < 1e-3
    assert (tmp_path / doc["figures"]["volume in MRI coordinates"]).stat().st_size > 10_000
    assert "mri_T_volume" in (tmp_path / "registration.md").read_text()


def test_bad_inputs_fail_with_one_line(files, tmp_path, capsys):
    root, _, _ = files
    assert main(["register", "--scan", str(tmp_path / "missing.h5"), "--mri", str(root / "skin.stl"),
                 "--out", str(tmp_path / "r.json")]) == 2
    assert "does not exist" in capsys.readouterr().err
    assert main(["register", "--scan", str(root / "scan.h5"), "--mri", str(tmp_path / "nope.stl"),
                 "--out", str(tmp_path / "r.json")]) == 2
    assert "nope.stl" in capsys.readouterr().err
    bad = tmp_path / "landmarks.json"
    bad.write_text(json.dumps({"lesion": [1, 2]}))
    assert main(["register", "--scan", str(root / "scan.h5"), "--mri", str(root / "skin.stl"),
                 "--landmarks", str(bad), "--out", str(tmp_path / "r.json")]) == 2
    assert "three finite numbers" in capsys.readouterr().err


def test_montecarlo_command_writes_json_and_figure(files, tmp_path):
    root, _, _ = files
    code = main(["register-montecarlo", "--scan", str(root / "scan.h5"), "--mri", str(root / "skin.stl"),
                 "--landmarks", str(root / "landmarks.json"), "--trials", "4", "--out", str(tmp_path)])
    assert code == 0
    result = json.loads((tmp_path / "montecarlo.json").read_text())
    assert result["trials"] == 4 and len(result["results"]) == 4
    assert result["success_rate"] == 1.0
    assert all(r["initial_translation_mm"] <= 10.0 and r["initial_rotation_deg"] <= 10.0 for r in result["results"])
    assert (tmp_path / "montecarlo.png").stat().st_size > 10_000


def test_a_damaged_scan_config_or_assumed_pose_is_named():
    """The scan's @config / assumed-pose attributes not JSON: landmarks give way with the reason, the pose
    is a StoreError naming it (a bare 'Expecting property name ...' from `rbus register` before)."""
    from pipeline.stages.register import assumed_from_scan, landmarks_from_scan
    from pipeline.store import StoreError
    from registration.register import ASSUMED_POSE_ATTR
    landmarks, why = landmarks_from_scan({"config": "{not json"})
    assert landmarks is None and "the scan's @config is not valid JSON" in why and "--landmarks" in why
    landmarks, why = landmarks_from_scan({"config": "[1]"})
    assert landmarks is None and "not a JSON object" in why
    with pytest.raises(StoreError, match=f"scan @{ASSUMED_POSE_ATTR} is not a 4x4 JSON matrix"):
        assumed_from_scan({ASSUMED_POSE_ATTR: "[[1, 0"})
    assert assumed_from_scan({}) is None


def test_a_relative_plan_file_of_the_scan_is_not_read_from_here(files, tmp_path, monkeypatch):
    """A scan written with a relative @plan_file ('plan.h5', relative to the folder the scan ran in)
    registered from another folder holding some other plan.h5: that plan's pose and surface were taken
    silently (970 mm of 'calibration error' on a golden scan); now only an absolute @plan_file counts."""
    root, case, assumed = files
    scan = dataclasses.replace(case.scan, attrs={**case.scan.attrs, ASSUMED_POSE_ATTR: json.dumps(assumed.tolist()),
                                                 "plan_file": "plan.h5"})
    write_scan(tmp_path / "scan.h5", scan)
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    decoy = make_plan(case.vertices_m, case.faces, PlanParams(path="line", length_m=0.02, drop_misses=True),
                      se3.make(np.eye(3), [1.0, 0.0, 0.0]))
    write_plan(elsewhere / "plan.h5", decoy)
    monkeypatch.chdir(elsewhere)
    out = tmp_path / "out" / "registration.json"
    assert main(["register", "--scan", str(tmp_path / "scan.h5"), "--mri", str(root / "skin.stl"),
                 "--out", str(out)]) == 0
    doc = json.loads(out.read_text())
    assert "plan.h5" not in doc["inputs"]["assumed_base_T_phantom"]   # the decoy's pose was the start
    assert doc["initial_pose_error"]["translation_mm"] == pytest.approx(6.0, rel=1e-6)   # the scan's own start


def test_a_scan_that_never_coupled_is_reported_not_a_traceback(files, tmp_path):
    """No frame coupled (confidence 0 everywhere: the probe never touched the skin): 0 contact points, the
    assumed pose kept, status under-constrained with the reason, and the figures drawn (an IndexError from
    np.percentile of no distances in the overlay figure before)."""
    root, case, assumed = files
    frames = {**case.scan.frames, "confidence": np.zeros_like(case.scan.frames["confidence"])}
    scan = dataclasses.replace(case.scan, frames=frames,
                               attrs={**case.scan.attrs, ASSUMED_POSE_ATTR: json.dumps(assumed.tolist())})
    write_scan(tmp_path / "scan.h5", scan)
    out = tmp_path / "out" / "registration.json"
    assert main(["register", "--scan", str(tmp_path / "scan.h5"), "--mri", str(root / "skin.stl"),
                 "--out", str(out)]) == 0
    doc = json.loads(out.read_text(), parse_constant=_refuse)   # standard JSON: no NaN (jq, JavaScript)
    assert doc["status"] == "under-constrained" and doc["contact_points"]["n"] == 0
    assert doc["icp"]["inlier_rmse_mm"] is None and registration_figures(doc)["icp_inlier_rmse_m"] is None
    np.testing.assert_allclose(np.array(doc["mri_T_base"]), se3.inv(assumed), atol=1e-12)
    assert "only 0 contact points" in (tmp_path / "out" / "registration.md").read_text()
    for name in doc["figures"].values():
        assert (tmp_path / "out" / name).stat().st_size > 1000


def _refuse(constant):
    raise ValueError(f"{constant} is not standard JSON")
