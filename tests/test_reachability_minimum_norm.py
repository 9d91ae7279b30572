"""Reachability: before refusing a waypoint the check retries with minimum-norm steps (no posture term).

The pose is waypoint 170 of the breast default job's smoothed-normal plan (normal_radius_m 5 mm), the
start of its long pass at the chest wall (37 mm under the bed, probe tilted 76 deg): the mid-range
posture term drives A6 onto its margin-reduced bound (108.5 deg) and the clamped steps do not converge
within the iterations, while minimum-norm steps from the same start reach it with A6 at 104 deg.
"""

import dataclasses

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from acquisition.placement import assumed_base_T_phantom, true_base_T_phantom
from acquisition.reachability import ReachabilityError, ReachabilityParams, check_path, solve_ik
from acquisition.robot_model import HOME_Q, RobotModel
from acquisition.tissue_models import load_tissue_model
from pipeline.config import load_config
from pipeline.stages import plan as plan_stage

# base_T_probe of that waypoint (assumed placement of seed 0), rounded; re-orthonormalised below
_ROWS = np.array([[-0.999384, -0.012936, 0.032615, 0.579119],
                  [0.034803, -0.247503, 0.968262, -0.050627],
                  [-0.004453, 0.968801, 0.247800, 0.816299]])
PARAMS = ReachabilityParams(limit_margin_rad=0.2)   # the default job's margin


@pytest.fixture(scope="module")
def robot():
    return RobotModel()


@pytest.fixture(scope="module")
def chest_wall_pose():
    pose = np.eye(4)
    pose[:3, :3] = Rotation.from_matrix(_ROWS[:, :3]).as_matrix()
    pose[:3, 3] = _ROWS[:, 3]
    return pose


def test_the_posture_term_alone_does_not_reach_the_pose_but_minimum_norm_steps_do(robot, chest_wall_pose):
    m = robot.model
    with_posture = solve_ik(m, robot.data, robot.probe_frame, chest_wall_pose, HOME_Q, PARAMS)
    plain = solve_ik(m, robot.data, robot.probe_frame, chest_wall_pose, HOME_Q,
                     dataclasses.replace(PARAMS, posture_gain=0.0))
    assert not with_posture.converged
    upper = m.upperPositionLimit - PARAMS.limit_margin_rad
    assert with_posture.q[5] == pytest.approx(upper[5], abs=1e-9)       # A6 held at its bound
    assert plain.converged and np.all(plain.q < upper) and np.all(plain.q > m.lowerPositionLimit + 0.2)


def test_check_path_accepts_it_and_its_solution_reaches_it_within_the_margins(robot, chest_wall_pose):
    solutions = check_path(robot.model, robot.data, robot.probe_frame, chest_wall_pose[None], np.zeros(1),
                           HOME_Q, PARAMS)
    q = solutions[0]
    reached = robot.base_T_probe(q)       # pinocchio's forward kinematics, not the solver's iterate
    assert np.linalg.norm(reached[:3, 3] - chest_wall_pose[:3, 3]) < PARAMS.position_tolerance_m
    angle = Rotation.from_matrix(reached[:3, :3].T @ chest_wall_pose[:3, :3]).magnitude()
    assert angle < PARAMS.rotation_tolerance_rad
    assert np.all(q <= robot.model.upperPositionLimit - PARAMS.limit_margin_rad + 1e-12)
    assert np.all(q >= robot.model.lowerPositionLimit + PARAMS.limit_margin_rad - 1e-12)


def test_a_pose_no_posture_reaches_within_the_limits_is_still_refused(robot, chest_wall_pose):
    # with A6 limited to +-100 deg (+-88.5 with the margin) neither branch reaches the pose: refused, a joint named
    tight = robot.model.copy()
    tight.lowerPositionLimit[5], tight.upperPositionLimit[5] = -np.deg2rad(100.0), np.deg2rad(100.0)
    with pytest.raises(ReachabilityError, match=r"waypoint 0 .*needs joint A\d .*past its limit"):
        check_path(tight, tight.createData(), robot.probe_frame, chest_wall_pose[None], np.zeros(1), HOME_Q,
                   PARAMS)


def test_the_breast_default_plan_keeps_the_chest_wall_start_of_its_long_pass():
    # with the posture term alone its first 5 waypoints (37.5-45.2 mm under the bed) were refused for A6
    cfg = load_config()
    assert cfg.plan.normal_radius_m > 0 and cfg.plan.drop_unreachable
    tissue = load_tissue_model(cfg)
    rng = np.random.default_rng([cfg.seed, plan_stage._PLACEMENT_STREAM])
    planned = plan_stage.make_plan(tissue.surface_vertices_m, tissue.surface_faces, cfg.plan,
                                   assumed_base_T_phantom(cfg.placement, rng),
                                   true_base_T_phantom=true_base_T_phantom(cfg.placement))
    kept = plan_stage.drop_unreachable(planned, cfg)
    # the highest waypoint of the plan (the long pass's first, at the chest wall) is kept, and no pass splits
    assert kept.phantom_T_probe[:, 2, 3].max() == planned.phantom_T_probe[:, 2, 3].max()
    assert kept.segment.max() == planned.segment.max()
