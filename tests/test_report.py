"""report.md and the key figures behind it, on small run folders made with the real writers: known
numbers come back (plan geometry, scan forces/energies, volume hits, registration errors), coverage of
a known case, and every section degrades to "stage not run" when its file is absent."""

from __future__ import annotations

import json
import re
from pathlib import Path

import h5py
import numpy as np
import pytest

from acquisition.tissue import LABEL, TissueModel
from acquisition.trajectory import Phase
from pipeline import cli, se3
from pipeline.config import PHANTOM_CONFIG, load_config
from pipeline.params import to_dict
from pipeline.benchmarks.coverage import mapped_coverage
from pipeline.report import write_report
from pipeline.store.plan import Plan, write_plan
from pipeline.store.scan import ScanWriter
from pipeline.store.volume import Volume, write_volume
from pipeline.summary import run_summary, tissue_coverage
from pipeline.errors import InputError
from registration.report import read_registered_pose, write_json

TILT_DEG = 30.0
FORCES_N = np.array([0.0, 0.0, 2.0, 5.5, 3.0, 1.0, 0.0, 0.0])
PHASES = [Phase.DESCEND, Phase.SETTLE, Phase.SCAN, Phase.SCAN, Phase.SCAN, Phase.SCAN, Phase.SCAN, Phase.LIFT]
C_MEAN = np.array([0.1, 0.5, 0.8, 0.9, 0.7, 0.6, 0.1, 0.1])
ENERGY_J = np.array([0.0, 0.05, 0.15, 0.12, 0.02])
BASE_T_PHANTOM = se3.make(se3.rotation_about([0, 0, 1], 0.3), [0.55, 0.0, 0.80])


def _plan() -> Plan:
    """Two passes of 5 waypoints each along phantom x, 2 mm apart, the probe tilted 30 deg about x on
    the second pass, heights -40 mm (first pass) and -45 mm (second)."""
    poses, s = [], []
    for k, (height, tilt) in enumerate(((-0.040, 0.0), (-0.045, np.deg2rad(TILT_DEG)))):
        for i in range(5):
            poses.append(se3.make(se3.rotation_about([1, 0, 0], tilt), [0.002 * i, 0.01 * k, height]))
            s.append(0.002 * (5 * k + i))
    phantom_T_probe = np.array(poses)
    assumed = se3.make(translation=[0.551, 0.0, 0.80])
    return Plan(base_T_probe=assumed @ phantom_T_probe, phantom_T_probe=phantom_T_probe, s=np.array(s),
                segment=np.repeat([0, 1], 5), surface_vertices_m=np.array([[0, 0, 0], [0.01, 0, 0], [0, 0.01, 0.0]]),
                surface_faces=np.array([[0, 1, 2]]), base_T_phantom=assumed, path_kind="raster",
                path_params={"ray_direction": [0.0, 0.0, 1.0]}, variant=1, variant_name="as planned",
                surface_name="triangle")


def _write_scan(path: Path, config: dict, complete: bool = True) -> None:
    frame_fields = {"c_mean": ((), np.float64), "contact_force_n": ((), np.float64), "phase": ((), np.float64),
                    "contact_fraction": ((), np.float64)}
    control_fields = {name: ((), np.float64) for name in ("time", "total_energy_j", "motion_power_w", "lambda",
                                                            "beta")}
    control_fields["tank_energy_j"] = ((7,), np.float64)
    w = ScanWriter(path, (6, 4), np.eye(4), (1e-3, 1e-3), frame_fields=frame_fields, control_fields=control_fields,
                   attrs={"config": config, "stop_reason": "completed"},
                   ground_truth={"base_T_phantom": BASE_T_PHANTOM})
    for i, (force, phase, c) in enumerate(zip(FORCES_N, PHASES, C_MEAN)):
        w.append_frame({"image": np.full((6, 4), 10 * i, np.uint8), "base_T_probe": np.eye(4),
                        "time": 0.1 * i, "c_mean": c, "contact_force_n": force, "phase": int(phase),
                        "contact_fraction": 0.5})
    for i, energy in enumerate(ENERGY_J):
        w.append_control({"time": 0.2 * i, "total_energy_j": energy, "motion_power_w": [0.1, 0.7, 0.3, 0.2, 0.1][i],
                          "lambda": [1, 1, 0.5, 1, 1][i], "beta": [1, 1, 1, 2.0, 1][i],
                          "tank_energy_j": np.array([1.0, 1.0, 1.0 - 0.2475 * i, 1.0, 0.9, 1.0, 1.0])})
    w.close(complete=complete)


def _write_volume(path: Path, mask: np.ndarray, origin_m, spacing_m: float) -> None:
    data = np.where(mask, 100.0, 0.0).astype(np.float32)
    filled = np.zeros_like(mask)
    filled[0, 0, :2] = ~mask[0, 0, :2]
    write_volume(path, Volume(data=data, weight=mask.astype(np.float32), mask=mask, filled=filled,
                              spacing_m=np.full(3, spacing_m), origin_m=np.asarray(origin_m, float),
                              method="nearest_mean", parameters={"frames_used": 7, "frames_total": 8}))


def _write_registration(path: Path) -> None:
    evaluation = {"status": "under-constrained", "mri_T_base": np.eye(4).tolist(), "start": "assumed",
                  "icp": {"fitness": 1.0, "inlier_rmse_mm": 0.25, "correspondence_mm": 2.0},
                  "contact_points": {"n": 321, "indentation": "line", "coupled_fraction": 0.6},
                  "observability": {"free_directions": [{"description": "translation along +x (base frame)",
                                                         "eigenvalue": 1e-6}]},
                  "pose_error": {"translation_mm": 0.3, "rotation_deg": 0.2},
                  "initial_pose_error": {"translation_mm": 1.2, "rotation_deg": 0.5},
                  "tre_mm": {"lesion": {"kind": "lesion", "tre_mm": 0.45}}, "figures": {}, "unavailable": {}}
    write_json(path, evaluation, {"scan": "scan.h5"})


@pytest.fixture
def run_dir(tmp_path) -> Path:
    """A run folder with all four stage files; the volume covers the paper phantom's whole label box."""
    config = to_dict(load_config(PHANTOM_CONFIG))
    write_plan(tmp_path / "plan.h5", _plan())
    _write_scan(tmp_path / "scan.h5", config)
    # An axis-aligned volume (base frame) holding the phantom's bounding box at its true pose.
    from acquisition.tissue_models import load_tissue_model
    tissue = load_tissue_model(load_config(PHANTOM_CONFIG))
    corners = tissue.origin_m + np.array([[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 1)]) * \
        (tissue.shape_xyz - 1) * tissue.spacing_m
    base = se3.apply(BASE_T_PHANTOM, corners)
    spacing = 0.002
    lo = base.min(axis=0) - spacing
    shape_xyz = np.ceil((base.max(axis=0) - lo) / spacing).astype(int) + 2
    _write_volume(tmp_path / "volume.h5", np.ones(shape_xyz[::-1], bool), lo, spacing)
    _write_registration(tmp_path / "registration.json")
    return tmp_path


def _row(text: str, label: str) -> str:
    line = next((ln for ln in text.splitlines() if ln.startswith(f"| {label}")), None)
    assert line is not None, f"no row {label!r} in the report"
    return line


def test_report_holds_the_known_numbers(run_dir):
    text = write_report(run_dir).read_text()
    # plan: 10 waypoints, 2 passes, 18 mm of arc length, tilt 0-30 deg, heights -45 to -40 mm
    assert "10 in 2 pass(es)" in _row(text, "waypoints")
    assert "18.0 mm" in _row(text, "path length")
    assert "0.0 to 30.0 deg" in _row(text, "tilt")
    assert "-45.0 to -40.0 mm" in _row(text, "height")
    # scan: 8 frames, 5 in the scan phase, 4 of them with force > 0 (mean (2 + 5.5 + 3 + 1) / 4)
    assert "8 recorded (5 along the path)" in _row(text, "frames |")
    assert "80 %" in _row(text, "frames in contact")
    assert "mean 2.88 N in contact, max 5.50 N" in _row(text, "contact force")
    assert f"{np.mean(C_MEAN[2:7]):.3f}" in _row(text, "mean confidence")
    assert "0.150 J (limit 0.200 J, 75 %)" in _row(text, "energy peak")
    assert "0.700 W (limit 1.000 W, 70 %)" in _row(text, "power peak")
    assert "20.0 % of control steps, lambda min 0.500" in _row(text, "energy limit active")
    assert "20.0 % of control steps, beta max 2.000" in _row(text, "power limit active")
    # A3's tank drains to 0.010 J at 0.8 s, the last of 5 control rows: below epsilon on one
    assert "0.010 J (A3 at 0.8 s); threshold 0.020 J, a tank below it on 20.0 % of control steps" in \
        _row(text, "lowest tank level")
    # reconstruction: the volume holds the whole phantom, so every breast-tissue voxel is covered
    assert "**100.0 %**" in _row(text, "coverage")
    assert "7 of 8" in _row(text, "frames used")
    # registration: the errors from registration.json, in mm and deg
    assert "| 1.200 | 0.500 |" in _row(text, "calibration error before")
    assert "| 0.300 | 0.200 |" in _row(text, "error after registration")
    assert "recovered (translation): 75 %" in text
    assert "| lesion | 0.450 |" in text and "translation along +x (base frame)" in text
    for name in ("plan.png", "scan_confidence_force.png", "scan_energy_power.png", "volume_slices.png"):
        assert f"(figures/{name})" in text
        assert (run_dir / "figures" / name).stat().st_size > 1000
    assert "numpy " in text and "mujoco " in text and "pin " in text


def test_config_snapshot_and_seed(run_dir):
    from dataclasses import replace
    config = replace(load_config(PHANTOM_CONFIG), seed=1234)
    text = write_report(run_dir, config).read_text()
    snapshot = json.loads((run_dir / "config.json").read_text())
    assert snapshot["seed"] == 1234 and snapshot["plan"] == to_dict(config.plan)
    assert "Seed: **1234**" in text and "config from `config.json`" in text


def test_manifests_listed(run_dir):
    (run_dir / ".rbus").mkdir()
    for stage, seconds, output in (("register", 2.0, "registration.json"), ("plan", 1.25, "plan.h5"),
                                   ("scan", 30.0, "scan.h5")):
        (run_dir / ".rbus" / f"{stage}.json").write_text(json.dumps({"stage": stage, "seconds": seconds,
                                                                     "outputs": {output: "abc"}}))
    text = write_report(run_dir).read_text()
    assert "| plan | 1.2 | `plan.h5` |\n| scan | 30.0 | `scan.h5` |\n| register | 2.0 | `registration.json` |" in text


def test_absent_stages_say_not_run(tmp_path):
    write_plan(tmp_path / "plan.h5", _plan())
    text = write_report(tmp_path).read_text()
    assert "## Plan" in text and "10 in 2 pass(es)" in text
    for name in ("scan.h5", "volume.h5", "registration.json"):
        assert f"Stage not run: no `{name}`" in text
    assert "Config: unknown" in text


def test_unreadable_file_is_named(run_dir):
    (run_dir / "scan.h5").write_text("not HDF5")
    text = write_report(run_dir).read_text()
    assert re.search(r"`scan.h5` could not be read: StoreError: .*not a readable HDF5 file", text)
    # coverage needs the scan's true pose: the volume section says why it has none
    assert "not available: the true phantom pose is unknown" in _row(text, "coverage")


def test_interrupted_scan_is_flagged(tmp_path):
    _write_scan(tmp_path / "scan.h5", {}, complete=False)
    text = write_report(tmp_path).read_text()
    assert "8 recorded (5 along the path), INTERRUPTED" in _row(text, "frames |")
    assert "max 5.50 N" in _row(text, "contact force")
    assert "limit" not in _row(text, "energy peak")     # no @config: the limits are unknown, not guessed


def test_tissue_coverage_known_case():
    """A 20 x 10 x 10 mm block of fat (plus an air margin and chest-wall muscle above z = 0) under a
    rotated, shifted pose; a volume whose hit mask holds the block's half x < 0 covers half of it."""
    spacing = 0.001
    labels = np.zeros((14, 12, 22), np.uint8)
    labels[1:11, 1:11, 1:21] = LABEL["fat"]           # z centres -0.0125 .. -0.0035: below the hole plane
    labels[11:13, 1:11, 1:21] = LABEL["muscle"]       # chest wall, not breast
    origin = np.array([-0.0105, -0.0055, -0.0135])
    tissue = TissueModel("block", labels, np.full(3, spacing), origin, np.zeros((3, 3)), np.array([[0, 1, 2]]))
    base_T_phantom = se3.make(se3.rotation_about([1, 2, 3], 0.7), [0.5, -0.1, 0.8])
    # The volume: its own frame rotated differently, 0.5 mm voxels, a cube around the block.
    base_T_volume = base_T_phantom @ se3.make(se3.rotation_about([0, 0, 1], np.pi / 2), [0.02, -0.02, -0.03])
    n, vs = 100, 0.0005
    centres = np.stack(np.meshgrid(*(np.arange(n) * vs,) * 3, indexing="ij"), -1)[..., ::-1]  # (z, y, x) -> xyz
    phantom = se3.apply(se3.inv(base_T_phantom) @ base_T_volume, centres.reshape(-1, 3)).reshape(centres.shape)
    mask = phantom[..., 0] < 0.0
    volume = Volume(data=mask.astype(np.float32), weight=mask.astype(np.float32), mask=mask, filled=~mask,
                    spacing_m=np.full(3, vs), origin_m=base_T_volume[:3, 3], direction=base_T_volume[:3, :3])
    out = tissue_coverage(volume, tissue, base_T_phantom)
    assert out["tissue_voxels"] == 20 * 10 * 10
    assert out["tissue_volume_m3"] == pytest.approx(2000 * spacing ** 3)
    assert out["coverage"] == pytest.approx(0.5, abs=0.01)      # voxel centres at +-0.5 mm: exact split
    assert out["coverage_with_filled"] == pytest.approx(1.0, abs=0.01)  # every voxel hit or filled
    assert mapped_coverage(volume, tissue, base_T_phantom) == out["coverage"]   # the NumPy point mapping
    # At a pose 5 cm away the block is outside the volume.
    assert tissue_coverage(volume, tissue, se3.make(translation=[0.05, 0, 0]) @ base_T_phantom)["coverage"] == 0.0
    # A volume (every voxel hit) whose box ends at phantom x = -0.15 mm holds the block's half x < 0 only:
    # the tissue outside its box counts as uncovered.
    half = np.ones((40, 40, 40), bool)
    base_T_half = base_T_phantom @ se3.make(translation=[-0.0199, -0.01, -0.02])
    box = Volume(data=half.astype(np.float32), weight=half.astype(np.float32), mask=half, spacing_m=np.full(3, vs),
                 origin_m=base_T_half[:3, 3], direction=base_T_half[:3, :3])
    assert tissue_coverage(box, tissue, base_T_phantom)["coverage"] == 0.5


def test_summary_of_an_empty_folder(tmp_path):
    assert run_summary(tmp_path) == {"plan": None, "scan": None, "reconstruct": None, "register": None}


def test_cli(run_dir, tmp_path, capsys):
    assert cli.main(["report", str(run_dir)]) == 0
    assert (run_dir / "report.md").is_file()
    assert cli.main(["report", str(tmp_path / "nowhere")]) == 2
    assert "does not exist" in capsys.readouterr().err


def test_probe_jitter_is_the_deviation_from_the_centred_moving_average():
    from pipeline.summary import probe_jitter_m
    t = np.arange(0.0, 20.0, 1 / 24)                       # 24 Hz frames
    line = np.column_stack([0.01 * t, -0.004 * t, np.full_like(t, 0.8)])
    assert np.abs(probe_jitter_m(t, line)).max() < 1e-12   # a straight path at constant speed: none
    # a 1.5 Hz shake of amplitude 1 mm across it: the 13-frame average keeps sinc-like gain g of it
    k, f, amplitude = 13, 1.5, 1e-3
    shake = line + np.outer(amplitude * np.sin(2 * np.pi * f * t), [0.0, 1.0, 0.0])
    gain = np.sin(np.pi * f * k / 24) / (k * np.sin(np.pi * f / 24))   # the average of k samples of a sine
    rms = np.sqrt(np.mean(np.sum(probe_jitter_m(t, shake) ** 2, axis=1)))
    assert rms == pytest.approx((1 - gain) * amplitude / np.sqrt(2), rel=0.02)
    assert probe_jitter_m(t[:10], line[:10]).shape == (0, 3)   # shorter than a window


def test_damaged_json_is_named_not_a_traceback(run_dir):
    """Valid JSON of the wrong shape (a list) in registration.json, config.json or a manifest, and a scan
    whose @config is not JSON: the report names the damaged file (AttributeError / JSONDecodeError
    tracebacks or a bare 'Expecting property name ...' before)."""
    (run_dir / ".rbus").mkdir()
    (run_dir / ".rbus" / "plan.json").write_text("[3]")
    (run_dir / ".rbus" / "scan.json").write_text(json.dumps({"stage": "scan", "seconds": 1.0, "outputs": {"scan.h5": "a"}}))
    (run_dir / "config.json").write_text("[1]")
    (run_dir / "registration.json").write_text("[1, 2]")
    text = write_report(run_dir).read_text()
    assert re.search(r"`registration.json` could not be read: StoreError: .*registration.json is not a JSON "
                     r"object \(it holds a list\); rerun `rbus register`", text)
    assert "| scan | 1.0 | `scan.h5` |" in text and "config from `scan.h5 @config`" in text
    with h5py.File(run_dir / "scan.h5", "r+") as f:
        f.attrs["config"] = "{not json"
    text = write_report(run_dir).read_text()
    assert re.search(r"`scan.h5` could not be read: StoreError: .*scan.h5 @config is not valid JSON .*rerun `rbus scan`", text)
    with pytest.raises(InputError, match=r"is not a rbus.registration/1 file \(schema 'none: a JSON list'\)"):
        read_registered_pose(run_dir / "registration.json")
    (run_dir / "registration.json").write_text(json.dumps({"schema": "rbus.registration/1", "status": "ok"}))
    with pytest.raises(InputError, match="has no mri_T_base; rerun `rbus register`"):
        read_registered_pose(run_dir / "registration.json")
