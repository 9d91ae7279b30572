"""plan.h5 (rbus.plan/1): round trip, ground truth kept apart, refusal of wrong/newer schemas and bad poses."""

import dataclasses

import h5py
import numpy as np
import pytest
import trimesh

from acquisition.planning import PlanParams, plan_path
from pipeline import se3
from pipeline.params import to_dict
from pipeline.store import StoreError
from pipeline.store.plan import Plan, read_plan, write_plan


@pytest.fixture(scope="module")
def plan():
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=0.05)
    sphere.apply_translation([0, 0, -0.06])
    params = PlanParams(path="spiral", radius_m=0.03, turns=2.0)
    planned = plan_path(sphere.vertices, sphere.faces, params)
    base_T_phantom = se3.make(se3.rotation_about([0, 0, 1], 0.1), [0.55, 0.0, 0.80])
    return Plan(base_T_probe=base_T_phantom @ planned.phantom_T_probe, phantom_T_probe=planned.phantom_T_probe,
                s=planned.s, segment=planned.segment, surface_vertices_m=sphere.vertices,
                surface_faces=sphere.faces, base_T_phantom=base_T_phantom, path_kind="spiral",
                path_params=to_dict(params), variant=1, variant_name="as planned",
                surface_name="sphere", rays_missed=0, predefined_m=planned.predefined_m,
                predefined_pass=planned.predefined_pass, true_base_T_phantom=se3.make(translation=[0.55, 0, 0.8]))


def test_round_trip(tmp_path, plan):
    path = write_plan(tmp_path / "plan.h5", plan)
    back = read_plan(path, with_ground_truth=True)
    for name in ("base_T_probe", "phantom_T_probe", "s", "segment", "surface_vertices_m", "surface_faces",
                 "base_T_phantom", "true_base_T_phantom", "predefined_m", "predefined_pass"):
        assert np.array_equal(getattr(back, name), getattr(plan, name)), name
    assert back.path_params == plan.path_params and back.path_params["radius_m"] == 0.03
    assert (back.path_kind, back.variant, back.variant_name, back.surface_name) == ("spiral", 1, "as planned",
                                                                                    "sphere")
    with h5py.File(path) as f:
        assert f.attrs["schema"] == "rbus.plan/1"
        assert f["waypoints/base_T_probe"].shape == (len(plan), 4, 4)
        assert "ground_truth/base_T_phantom" in f


def test_ground_truth_only_on_request(tmp_path, plan):
    path = write_plan(tmp_path / "plan.h5", plan)
    assert read_plan(path).true_base_T_phantom is None
    no_truth = dataclasses.replace(plan, true_base_T_phantom=None)
    with h5py.File(write_plan(tmp_path / "real.h5", no_truth)) as f:
        assert "ground_truth" not in f


def test_optional_predefined_path(tmp_path, plan):
    bare = dataclasses.replace(plan, predefined_m=None, predefined_pass=None)
    back = read_plan(write_plan(tmp_path / "plan.h5", bare))
    assert back.predefined_m is None and back.predefined_pass is None


def test_newer_and_wrong_schema_refused(tmp_path, plan):
    path = write_plan(tmp_path / "plan.h5", plan)
    with h5py.File(path, "a") as f:
        f.attrs["schema"] = "rbus.plan/2"
    with pytest.raises(StoreError, match="newer"):
        read_plan(path)
    with h5py.File(path, "a") as f:
        f.attrs["schema"] = "rbus.scan/1"
    with pytest.raises(StoreError, match="not rbus.plan"):
        read_plan(path)


def test_inconsistent_or_non_rigid_poses_refused(tmp_path, plan):
    shifted = dataclasses.replace(plan, base_T_phantom=se3.make(translation=[0.6, 0, 0.8]))
    with pytest.raises(ValueError, match="base_T_phantom @ phantom_T_probe"):
        write_plan(tmp_path / "a.h5", shifted)
    scaled = plan.phantom_T_probe.copy()
    scaled[3, :3, :3] *= 1.01
    with pytest.raises(se3.TransformError, match="not rigid"):
        write_plan(tmp_path / "b.h5", dataclasses.replace(plan, phantom_T_probe=scaled))
    assert not (tmp_path / "a.h5").exists() and not (tmp_path / "b.h5").exists()
    path = write_plan(tmp_path / "plan.h5", plan)
    with h5py.File(path, "a") as f:
        f["waypoints/base_T_probe"][0, 0, 0] = np.nan
    with pytest.raises(StoreError, match="NaN"):
        read_plan(path)
