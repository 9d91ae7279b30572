"""`rbus plan` end to end, in-process: a user's mesh in mm -> plan.h5 + run.rrd; options; bad input."""

import json
import subprocess

import numpy as np
import pytest
import trimesh

from acquisition.planning import PlanError, PlanParams
from pipeline import se3
from pipeline.cli import main
from pipeline.config import PHANTOM_CONFIG
from pipeline.recording import rerun_cli
from pipeline.stages.plan import make_plan
from pipeline.store.plan import read_plan


@pytest.fixture(scope="module")
def dome_stl(tmp_path_factory):
    """A 50 mm sphere hanging below the bed plane (centre at z = -60 mm), written in millimetres."""
    mesh = trimesh.creation.icosphere(subdivisions=4, radius=50.0)
    mesh.apply_translation([0, 0, -60.0])
    path = tmp_path_factory.mktemp("mesh") / "dome.stl"
    mesh.export(path)
    return path


def test_plan_surface_spiral_end_to_end(tmp_path, dome_stl, capsys):
    out = tmp_path / "x" / "plan.h5"
    assert main(["plan", "--surface", str(dome_stl), "--path", "spiral", "--out", str(out)]) == 0
    plan = read_plan(out, with_ground_truth=True)
    assert plan.path_kind == "spiral" and plan.variant == 1 and plan.surface_name == "dome.stl"
    assert np.array_equal(plan.base_T_phantom, np.eye(4)) and plan.true_base_T_phantom is None
    # Read in millimetres: the surface is a 50 mm sphere in metres; the spiral fills its silhouette.
    assert np.linalg.norm(plan.surface_vertices_m - [0, 0, -0.06], axis=1).max() == pytest.approx(0.05)
    r = np.linalg.norm(plan.phantom_T_probe[:, :2, 3], axis=1)
    assert r[0] < 1e-9 and 0.04 < r.max() <= 0.045 + 1e-9
    assert np.allclose(np.diff(plan.s), 0.002)
    assert (plan.phantom_T_probe[:, 2, 2] > 0).all()      # z into the tissue: upwards into the dome
    printed = subprocess.run([rerun_cli(), "rrd", "print", str(tmp_path / "x" / "run.rrd")],
                             capture_output=True, text=True, check=True).stdout
    for entity in ("/world/plan/surface", "/world/plan/path", "/world/plan/frames", "/world/plan/probe",
                   "/world/plan/predefined", "/world/plan/rays"):
        assert entity in printed
    assert "waypoints" in capsys.readouterr().err


def test_options_pose_units_ray_direction_variant(tmp_path, dome_stl):
    pose = se3.make(se3.rotation_about([0, 0, 1], np.pi / 6), [0.55, 0.01, 0.8])   # --units m: metres
    pose_file = tmp_path / "base_T_phantom.json"
    pose_file.write_text(json.dumps(pose.tolist()))
    mesh_m = trimesh.load(dome_stl)
    mesh_m.apply_scale(1e-3)
    mesh_m.apply_transform(se3.make(se3.rotation_about([0, 1, 0], -np.pi / 2)))   # now faces +x
    mesh_file = tmp_path / "dome_m.ply"
    mesh_m.export(mesh_file)
    # the phantom config's [plan]: no reach check (the default breast job drops what the arm cannot reach)
    assert main(["plan", "--config", str(PHANTOM_CONFIG), "--surface", str(mesh_file), "--units", "m", "--path", "raster", "--ray-direction",
                 "-1", "0", "0", "--variant", "4", "--line-spacing-mm", "15", "--drop-misses",
                 "--base-T-phantom", str(pose_file), "--out", str(tmp_path / "run")]) == 0
    plan = read_plan(tmp_path / "run" / "plan.h5")
    assert np.allclose(plan.base_T_phantom, pose, atol=1e-15)
    assert np.allclose(plan.base_T_probe, pose @ plan.phantom_T_probe, atol=1e-12)
    assert plan.path_params["ray_direction"] == [-1.0, 0.0, 0.0] and plan.variant == 4
    assert plan.segment.max() >= 4 and plan.rays_missed > 0
    # Variant 4: one orientation, one height along the ray (phantom x), the in-plane positions vary.
    assert np.ptp(plan.phantom_T_probe[:, :3, :3], axis=0).max() == 0
    assert np.ptp(plan.phantom_T_probe[:, 0, 3]) < 1e-15
    assert np.ptp(plan.phantom_T_probe[:, 1, 3]) > 0.05 and np.ptp(plan.phantom_T_probe[:, 2, 3]) > 0.05
    assert (tmp_path / "run" / "run.rrd").is_file()


def test_base_T_phantom_text_file_in_millimetres(tmp_path, dome_stl):
    pose_file = tmp_path / "pose.txt"
    np.savetxt(pose_file, se3.make(translation=[550.0, 0.0, 800.0]))
    assert main(["plan", "--surface", str(dome_stl), "--base-T-phantom", str(pose_file), "--out",
                 str(tmp_path / "plan.h5")]) == 0
    plan = read_plan(tmp_path / "plan.h5")
    assert np.allclose(plan.base_T_phantom[:3, 3], [0.55, 0.0, 0.8], atol=1e-15)


@pytest.mark.parametrize("matrix, message", [
    (np.diag([2.0, 1, 1, 1]), "not rigid"),
    (np.full((4, 4), np.nan), "NaN"),
    (np.eye(3), "4x4"),
    (None, "is empty"),   # one line, no numpy warning before it
])
def test_bad_base_T_phantom_is_refused(tmp_path, dome_stl, capsys, matrix, message):
    pose_file = tmp_path / "pose.txt"
    if matrix is None:
        pose_file.write_text("")
    else:
        np.savetxt(pose_file, matrix)
    code = main(["plan", "--surface", str(dome_stl), "--base-T-phantom", str(pose_file), "--out", str(tmp_path)])
    assert code == 2
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1
    assert not (tmp_path / "plan.h5").exists()


def test_misses_fail_on_the_command_line(tmp_path, dome_stl, capsys):
    code = main(["plan", "--config", str(PHANTOM_CONFIG), "--surface", str(dome_stl), "--path", "raster",
                 "--out", str(tmp_path)])   # the phantom config's [plan] does not drop misses
    assert code == 2
    assert "missed the surface" in capsys.readouterr().err and not (tmp_path / "plan.h5").exists()


def test_missing_surface_file_is_named(tmp_path, capsys):
    assert main(["plan", "--surface", str(tmp_path / "none.stl"), "--out", str(tmp_path)]) == 2
    assert "none.stl" in capsys.readouterr().err


def test_make_plan_refuses_non_rigid_pose_and_keeps_truth_apart(dome_stl):
    mesh = trimesh.load(dome_stl)
    vertices = mesh.vertices * 1e-3
    truth = se3.make(translation=[0.55, 0, 0.8])
    assumed = se3.make(se3.rotation_about([1, 0, 0], 0.01), [0.551, 0, 0.8])
    plan = make_plan(vertices, mesh.faces, PlanParams(), assumed, true_base_T_phantom=truth)
    assert np.allclose(plan.base_T_probe, assumed @ plan.phantom_T_probe)
    assert np.array_equal(plan.true_base_T_phantom, truth)
    sheared = np.eye(4)
    sheared[0, 1] = 0.1
    with pytest.raises(se3.TransformError):
        make_plan(vertices, mesh.faces, PlanParams(), sheared)
    with pytest.raises(PlanError):
        make_plan(vertices, mesh.faces, PlanParams(path="raster"), np.eye(4))


def test_plan_on_an_mri_volume(tmp_path):
    """A NIfTI volume (bright ellipsoid hanging below z = 0, 1 mm voxels) plans like a mesh."""
    import nibabel as nib
    shape = (70, 70, 60)
    affine = np.diag([1.0, 1.0, 1.0, 1.0])
    affine[:3, 3] = [-35.0, -35.0, -58.0]                     # mm: voxel (i, j, k) -> x, y, z
    i, j, k = np.indices(shape)
    x, y, z = i - 35.0, j - 35.0, k - 58.0
    body = (x / 28) ** 2 + (y / 24) ** 2 + ((z + 5) / 45) ** 2 <= 1
    rng = np.random.default_rng(0)
    image = np.where(body, 300.0, 10.0) + rng.normal(0, 5, shape)
    nib.save(nib.Nifti1Image(image.astype(np.float32), affine), tmp_path / "mri.nii.gz")
    assert main(["plan", "--surface", str(tmp_path / "mri.nii.gz"), "--path", "line", "--out", str(tmp_path)]) == 0
    plan = read_plan(tmp_path / "plan.h5")
    p = plan.phantom_T_probe[:, :3, 3] * 1e3
    # The line runs along x (the longer axis) over the ellipsoid's underside, within a voxel of it.
    assert np.ptp(p[:, 0]) > 40 and np.abs(p[:, 1]).max() < 1.0
    ellipsoid = (p[:, 0] / 28) ** 2 + (p[:, 1] / 24) ** 2 + ((p[:, 2] + 5) / 45) ** 2
    assert np.abs(np.sqrt(ellipsoid) - 1).max() * 24 < 1.5


def test_plan_from_config_places_the_tissue_with_the_seeded_calibration_error(tmp_path):
    """`rbus plan --config FILE --out DIR`: the config's tissue model, planned with the ASSUMED pose."""
    config = tmp_path / "run.toml"
    config.write_text('seed = 5\n[plan]\npath = "line"\nvariant = 3\n'
                      '[placement]\ncalibration_error_mm = 2.0\ncalibration_error_deg = 1.0\n')
    assert main(["plan", "--config", str(config), "--out", str(tmp_path / "a")]) == 0
    assert main(["plan", "--config", str(config), "--out", str(tmp_path / "b")]) == 0
    a = read_plan(tmp_path / "a" / "plan.h5", with_ground_truth=True)
    b = read_plan(tmp_path / "b" / "plan.h5", with_ground_truth=True)
    assert np.array_equal(a.base_T_probe, b.base_T_probe)                    # same seed, same plan
    assert np.allclose(a.true_base_T_phantom, se3.make(translation=[0.55, 0.0, 0.80]))
    dt, dr = se3.distance(a.true_base_T_phantom, a.base_T_phantom)
    assert dt == pytest.approx(0.002, abs=1e-12) and dr == pytest.approx(np.deg2rad(1.0), abs=1e-12)
    assert np.allclose(a.base_T_probe, a.base_T_phantom @ a.phantom_T_probe, atol=1e-12)
    assert a.variant == 3 and np.ptp(a.phantom_T_probe[:, 2, 3]) < 1e-15
    assert (tmp_path / "a" / "run.rrd").is_file()


def test_a_plan_on_another_surface_is_not_scanned(tmp_path, dome_stl, capsys):
    """`rbus plan --surface dome.stl` then `rbus scan --plan` with a config whose tissue is the paper phantom:
    the scan images the config's tissue, so it would follow a path planned on the dome over the phantom
    (the README's flow with the default config scanned the breast MRI: 0 % contact). It is refused before
    the robot moves; a config naming the same file passes the check."""
    from acquisition.tissue_models import load_tissue_model
    from pipeline.config import load_config
    from pipeline.stages.scan import check_plan_tissue

    assert main(["plan", "--surface", str(dome_stl), "--path", "line", "--out", str(tmp_path)]) == 0
    capsys.readouterr()
    code = main(["scan", "--plan", str(tmp_path / "plan.h5"), "--config", str(PHANTOM_CONFIG), "--out", str(tmp_path)])
    err = capsys.readouterr().err
    assert code == 2
    assert "planned on 'dome.stl'" in err and "'paper_phantom'" in err and "[tissue]" in err, err
    assert not (tmp_path / "scan.h5").exists()
    (tmp_path / "scan.h5").write_text("an earlier scan")   # --force does not lose it to a refused plan
    assert main(["scan", "--plan", str(tmp_path / "plan.h5"), "--config", str(PHANTOM_CONFIG), "--out", str(tmp_path),
                 "--force"]) == 2
    assert (tmp_path / "scan.h5").read_text() == "an earlier scan"
    config = tmp_path / "dome.toml"
    config.write_text(f'[tissue]\nkind = "mesh"\npath = "{dome_stl}"\n')
    check_plan_tissue(read_plan(tmp_path / "plan.h5"), load_tissue_model(load_config(config), cache_dir=None))
