"""The tissue model of a config: every kind, the cache, voxelising a user mesh, and the Rerun view."""

from __future__ import annotations

import subprocess

import numpy as np
import pytest
import trimesh

from acquisition.breast_mri import BreastMRIParams, write_breast_mri
from acquisition.paper_phantom import PHANTOM_STL
from acquisition.tissue import LABEL, read_tissue
from acquisition.tissue_models import TissueParams, load_tissue_model, voxelise_as_fat
from acquisition.tissue_rerun import inner_structure_points, log_tissue
from pipeline.config import PHANTOM_CONFIG, load_config
from pipeline.errors import InputError
from pipeline.params import ConfigError, build
from pipeline.recording import rerun_cli, stage_recording

COARSE_BREAST = {"kind": "breast_mri", "breast_mri": {"voxel_size_m": 0.002}}


def closed_outward(model) -> bool:
    mesh = trimesh.Trimesh(model.surface_vertices_m, model.surface_faces, process=False)
    return mesh.is_watertight and mesh.is_winding_consistent and mesh.volume > 0


def test_phantom_config_is_the_paper_phantom():
    config = load_config(PHANTOM_CONFIG)
    assert config.tissue.kind == "paper_phantom"
    model = load_tissue_model(config)
    assert model.name == "paper_phantom" and closed_outward(model)
    assert set(model.landmarks_m) == {"cyst", "lesion", "pvc_graphite"}


def test_breast_mri_plans_on_the_segmented_skin_and_images_the_labels():
    model = load_tissue_model(build(TissueParams, COARSE_BREAST), seed=4)
    assert closed_outward(model)
    assert model.surface_vertices_m[:, 2].max() == pytest.approx(-0.002, abs=0.002)  # capped below the bed
    for name in ("cyst", "lesion"):
        assert model.label_at(model.landmarks_m[name][None])[0] == LABEL[name]
    # the skin mesh is the MRI's, not the labels': its vertices are not on voxel faces of the label grid
    offsets = (model.surface_vertices_m - model.origin_m) / model.spacing_m % 0.5
    assert np.mean(np.isclose(offsets, 0.0, atol=1e-6).all(axis=1)) < 0.01


def test_a_user_mesh_is_voxelised_as_fat(tmp_path):
    params = build(TissueParams, {"kind": "mesh", "path": str(PHANTOM_STL), "voxel_size_m": 0.002})
    model = load_tissue_model(params)
    assert closed_outward(model) and model.landmarks_m == {}
    assert set(np.unique(model.labels)) == {LABEL["air"], LABEL["fat"]}
    volume = trimesh.Trimesh(model.surface_vertices_m, model.surface_faces).volume
    assert np.count_nonzero(model.labels) * 0.002 ** 3 == pytest.approx(volume, rel=0.03)


def test_a_user_mri_plans_on_its_skin_and_is_voxelised_as_fat(tmp_path):
    files = write_breast_mri(tmp_path, build(BreastMRIParams, {"voxel_size_m": 0.002}), seed=0)
    params = build(TissueParams, {"kind": "mri", "path": str(files.image), "voxel_size_m": 0.002,
                                  "skin": {"crop_z_m": -0.002}})
    model = load_tissue_model(params)
    assert closed_outward(model) and model.name == "breast_mri.nii.gz"
    assert model.surface_vertices_m[:, 2].min() == pytest.approx(-0.110, abs=0.002)  # the nipple
    assert set(np.unique(model.labels)) == {LABEL["air"], LABEL["fat"]}


def test_voxelising_a_sphere_matches_its_volume():
    sphere = trimesh.creation.icosphere(subdivisions=4, radius=0.03)
    labels, origin = voxelise_as_fat(sphere.vertices, sphere.faces, 0.001)
    assert np.count_nonzero(labels == LABEL["fat"]) * 1e-9 == pytest.approx(sphere.volume, rel=0.01)
    centre = np.rint((np.zeros(3) - origin) / 0.001).astype(int)
    assert labels[centre[2], centre[1], centre[0]] == LABEL["fat"] and labels[0, 0, 0] == LABEL["air"]


def test_user_files_must_match_the_kind(tmp_path):
    with pytest.raises(ConfigError, match="needs path"):
        build(TissueParams, {"kind": "mesh"})
    with pytest.raises(InputError, match="set kind to match"):
        load_tissue_model(build(TissueParams, {"kind": "mri", "path": str(PHANTOM_STL)}))


def test_the_cache_gives_back_the_same_model(tmp_path):
    params = build(TissueParams, COARSE_BREAST)
    first = load_tissue_model(params, seed=1, cache_dir=tmp_path)
    files = list(tmp_path.glob("tissue-breast_mri-*.h5"))
    assert len(files) == 1
    again = load_tissue_model(params, seed=1, cache_dir=tmp_path)
    assert np.array_equal(again.labels, first.labels)
    np.testing.assert_array_equal(again.surface_vertices_m, first.surface_vertices_m)
    assert again.landmarks_m.keys() == first.landmarks_m.keys()
    load_tissue_model(params, seed=2, cache_dir=tmp_path)  # another seed is another model
    assert len(list(tmp_path.glob("*.h5"))) == 2
    assert read_tissue(files[0]).name == first.name


def test_log_tissue_writes_the_mesh_labels_and_landmarks(tmp_path):
    model = load_tissue_model(build(TissueParams, {}))
    points, values = inner_structure_points(model, max_points=5000)
    assert len(points) <= 5000 * 1.5 and set(values) == {LABEL["cyst"], LABEL["lesion"], LABEL["pvc_graphite"]}
    np.testing.assert_array_equal(model.label_at(points), values)
    base_T_phantom = np.eye(4)
    base_T_phantom[:3, 3] = (0.55, 0.0, 0.8)
    with stage_recording(tmp_path, "tissue") as rec:
        log_tissue(rec, model, base_T_phantom)
    printed = subprocess.run([rerun_cli(), "rrd", "print", str(tmp_path / "run.rrd")], capture_output=True,
                             text=True, check=True).stdout
    for entity in ("/world/phantom/surface", "/world/phantom/labels", "/world/phantom/landmarks"):
        assert entity in printed


def test_default_config_is_the_breast_mri_job():
    config = load_config()
    assert config.tissue.kind == "breast_mri"
    assert config.plan.path == "radial" and config.plan.drop_unreachable
    # a hand calibration's error, and no IK solution inside the SAIP joint-limit springs' zone
    assert config.placement.calibration_error_mm >= 2.0 and config.placement.calibration_error_deg >= 1.0
    assert config.reachability.limit_margin_rad > config.saip.joint_limit_margin_rad
