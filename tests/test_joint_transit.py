"""Joint-space transits between the passes of a multi-pass scan (acquisition/joint_transit.py): inside the
joint limits where the Cartesian interpolation between the same poses is not, exact end poses, minimum-jerk
ends, durations within the rotation rate limit, and the transits a multi-pass trajectory gets (the posture
reference continuous into them, the bed kept clear)."""

from dataclasses import replace

import numpy as np
import pytest

from acquisition.clearance import BedClearance
from acquisition.joint_transit import JointTransit, clear_route, joint_transits, transit_duration_s
from acquisition.posture import reference_postures
from acquisition.reachability import ReachabilityParams, solve_ik
from acquisition.robot_model import HOME_Q, RobotModel
from acquisition.scene import SceneParams
from acquisition.trajectory import MultiPassTrajectory, Phase, ScanTrajectory, TrajectoryError, TrajectoryParams
from pipeline import se3

# Two postures inside the limits (A2 and A6 0.2 rad from theirs, as along the breast default's passes) whose
# probe poses are 84 mm / 47 deg apart: the Cartesian interpolation between the poses, followed by
# minimum-norm IK from the first, needs a joint 0.13 rad past its limit (found by a seeded search).
Q_A = np.array([0.072, 1.894, 1.327, 1.713, 1.68, 1.894, -0.501])
Q_B = np.array([-0.533, 1.894, 0.458, 1.52, 1.951, 1.894, 0.0])
Q_FAR_A = np.array([0.465, 1.143, 1.776, 1.894, 1.348, 1.436, -0.24])
Q_FAR_B = np.array([0.256, 1.894, 0.734, 0.258, 1.642, 1.217, -1.333])
Q_LOW = np.array([0.721, 1.543, 1.517, 1.442, 1.55, 1.514, -1.046])


@pytest.fixture(scope="module")
def robot():
    return RobotModel()


def _transit(robot, knots, durations, residual_m=0.0):
    """A transit through ``knots`` whose end poses are their forward kinematics moved ``residual_m`` along x."""
    shift = se3.make(translation=(residual_m, 0.0, 0.0))
    return JointTransit(robot, np.array(knots), np.array(durations), robot.base_T_probe(knots[0]) @ shift,
                        robot.base_T_probe(knots[-1]) @ shift)


def test_cartesian_interpolation_leaves_the_joint_box_where_the_joint_line_does_not(robot):
    ik = replace(ReachabilityParams(), posture_gain=0.0, iterations=100)
    base_T_a, base_T_b = robot.base_T_probe(Q_A), robot.base_T_probe(Q_B)
    q, worst = Q_A, np.inf
    for base_T in se3.interpolate(np.stack([base_T_a, base_T_b]), np.array([0.0, 1.0]), np.linspace(0, 1, 41))[1:]:
        result = solve_ik(robot.model, robot.data, robot.probe_frame, base_T, q, ik, respect_limits=False)
        assert result.converged
        q = result.q
        worst = min(worst, float(np.min(np.minimum(q - robot.q_min, robot.q_max - q))))
    assert worst < -0.1                                  # past a limit by more than 0.1 rad
    transit = _transit(robot, [Q_A, Q_B], [10.0])
    postures = transit.postures(np.linspace(0.0, 10.0, 201))
    margin = np.minimum(postures - robot.q_min, robot.q_max - postures)
    assert margin.min() >= 0.2 - 1e-12                  # the box of its ends' margins
    np.testing.assert_allclose(postures[[0, -1]], [Q_A, Q_B], atol=1e-15)
    np.testing.assert_allclose(transit.poses(np.array([0.0, 10.0])), [base_T_a, base_T_b], atol=1e-12)


def test_poses_are_forward_kinematics_with_the_end_residuals_blended_out(robot):
    transit = _transit(robot, [Q_A, Q_B], [10.0], residual_m=1e-4)
    ends = transit.poses(np.array([0.0, 10.0]))
    np.testing.assert_allclose(ends, [transit.base_T_from, transit.base_T_to], atol=1e-12)
    t = np.linspace(0.0, 10.0, 21)
    fk = np.stack([robot.base_T_probe(q) for q in transit.postures(t)])
    offsets = [se3.distance(a, b)[0] for a, b in zip(fk, transit.poses(t))]
    np.testing.assert_allclose(offsets, 1e-4, rtol=1e-6)    # FK everywhere, up to the end poses' offset


def test_minimum_jerk_ends_and_via_posture(robot):
    """Zero velocity and acceleration at the ends and at the via posture (finite differences); the peak
    joint rate of a line is 1.875 times its mean."""
    transit = _transit(robot, [Q_A, HOME_Q, Q_B], [6.0, 4.0])
    h = 1e-4
    for t in (0.0, 6.0, 10.0):
        before, at, after = transit.postures(np.array([t - h, t, t + h]))
        if 0.0 < t < 10.0:   # inside: central differences
            assert np.abs((after - before) / (2 * h)).max() < 1e-6
            assert np.abs((after - 2 * at + before) / h**2).max() < 1e-2
        # one-sided differences over a short step: velocity O(h^2), acceleration O(h)
        side = after if t < 10.0 else before
        assert np.abs((side - at) / h).max() < 1e-6
    np.testing.assert_allclose(transit.postures(np.array([6.0]))[0], HOME_Q, atol=1e-15)
    rate = np.diff(transit.postures(np.linspace(0.0, 6.0, 6001)), axis=0) / 1e-3
    np.testing.assert_allclose(np.abs(rate).max(axis=0), 1.875 * np.abs(HOME_Q - Q_A) / 6.0, rtol=1e-4)


def test_duration_keeps_the_joints_and_the_probe_within_the_rotation_rate(robot):
    params = TrajectoryParams(max_rotation_rate_rad_s=0.25)
    duration = transit_duration_s(robot, Q_A, Q_B, 1.0, params)
    assert duration > 1.0
    t = np.linspace(0.0, duration, 4001)
    transit = _transit(robot, [Q_A, Q_B], [duration])
    postures = transit.postures(t)
    dt = t[1] - t[0]
    assert np.abs(np.diff(postures, axis=0)).max() / dt <= 0.25 * (1 + 1e-3)
    rotations = np.stack([robot.base_T_probe(q)[:3, :3] for q in postures])
    relative = np.einsum("nji,njk->nik", rotations[:-1], rotations[1:])
    angles = np.arccos(np.clip((np.trace(relative, axis1=1, axis2=2) - 1) / 2, -1, 1))
    assert angles.max() / dt <= 0.25 * 1.02              # sampled along the line: a bound up to its sampling
    assert transit_duration_s(robot, Q_A, Q_B, 100.0, params) == 100.0


def _two_pass_plan(robot):
    """Two 20 mm passes of the probe pointing up near the home posture, 40 mm apart in y, the second turned
    40 deg about the vertical, reachable on the default scene."""
    home = robot.base_T_probe(HOME_Q)
    turn = se3.make(se3.rotation_about(np.array([0.0, 0.0, 1.0]), np.deg2rad(40.0)))
    first = [se3.make(translation=(x, -0.02, 0.0)) @ home for x in np.linspace(-0.01, 0.01, 11)]
    second = [se3.make(translation=(x, 0.02, 0.0)) @ home @ turn for x in np.linspace(0.01, -0.01, 11)]
    s = np.concatenate([np.linspace(0.0, 0.02, 11), np.linspace(0.02, 0.04, 11)])
    return np.stack(first + second), s, np.repeat([0, 1], 11)


def _plan_transits(robot, params, scene=SceneParams()):
    waypoints, s, segment = _two_pass_plan(robot)
    ik = ReachabilityParams()
    q_start = solve_ik(robot.model, robot.data, robot.probe_frame, waypoints[0] @ se3.make(translation=(0, 0, -0.03)),
                       HOME_Q, ik).q
    postures = np.array([solve_ik(robot.model, robot.data, robot.probe_frame, w, HOME_Q, ik).q for w in waypoints])
    cartesian = MultiPassTrajectory(waypoints, s, segment, robot.base_T_probe(q_start), params)
    transits = joint_transits(robot, cartesian, q_start, postures, 0.005, ik, 0.17, BedClearance(scene))
    return waypoints, s, segment, q_start, cartesian, transits


def test_multi_pass_transit_joins_the_passes_and_the_posture_reference(robot):
    params = TrajectoryParams(transit_bed_clearance_m=0.0)
    waypoints, s, segment, q_start, cartesian, transits = _plan_transits(robot, params)
    assert len(transits) == 1
    transit = transits[0]
    np.testing.assert_allclose(transit.base_T_from, cartesian.passes[0].lifted, atol=1e-15)
    np.testing.assert_allclose(transit.base_T_to, cartesian.passes[1].hover, atol=1e-15)
    margin = np.minimum(transit.q_to - robot.q_min, robot.q_max - transit.q_to)
    assert margin.min() >= 0.17 - 1e-12
    assert se3.distance(robot.base_T_probe(transit.q_to), transit.base_T_to)[0] < 1e-4
    traj = MultiPassTrajectory(waypoints, s, segment, cartesian.base_T_start, params, transits)
    assert traj.passes[1].durations[Phase.APPROACH] == transit.duration_s
    ticks = np.arange(0.0, traj.duration_s, 0.005)
    phases, poses, _ = traj.sample(ticks)
    inside = (ticks >= traj.t_offsets_s[1]) & (ticks < traj.t_offsets_s[1] + transit.duration_s)
    assert np.all(phases[inside] == Phase.APPROACH)
    np.testing.assert_allclose(poses[inside], transit.poses(ticks[inside] - traj.t_offsets_s[1]), atol=1e-12)
    steps = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1)
    assert steps.max() < 0.001                           # continuous into and out of the transit
    given = traj.transit_postures(ticks)
    np.testing.assert_array_equal(np.isfinite(given).all(axis=1), inside)
    # the scan loop's posture reference (the same ticks, IK and transit) runs into the transit without a step
    postures = reference_postures(robot.model, robot.data, robot.probe_frame, ticks, poses, q_start,
                                  ReachabilityParams(), given=given)
    first = int(np.argmax(inside))
    np.testing.assert_array_equal(postures[inside], given[inside])
    np.testing.assert_array_equal(postures[first - 1], transit.q_from)
    assert np.abs(np.diff(postures, axis=0)).max() < 0.01


def test_a_line_too_close_to_the_bed_goes_through_the_start_posture_or_is_not_taken():
    """On the default scene the line between Q_FAR_A and Q_FAR_B takes the probe holder 13 mm into the bed
    (its ends 116 and 394 mm from it); through a posture 150 mm below the home posture's probe it keeps 82
    mm (seeded search); Q_A -> Q_B keeps 141 mm."""
    bed = BedClearance(SceneParams())
    assert clear_route(bed, Q_A, Q_B, Q_LOW, 0.02) == [Q_A, Q_B]
    route = clear_route(bed, Q_FAR_A, Q_FAR_B, Q_LOW, 0.02)
    assert len(route) == 3 and route[1] is Q_LOW
    line = [bed(q).distance_m for q in Q_FAR_A + np.linspace(0.0, 1.0, 65)[:, None] * (Q_FAR_B - Q_FAR_A)]
    assert min(line) < 0.0 < min(line[0], line[-1]) - 0.1
    assert clear_route(bed, Q_FAR_A, Q_FAR_B, Q_LOW, 0.1) is None


def test_no_clear_route_leaves_the_approach_cartesian(robot):
    params = TrajectoryParams(transit_bed_clearance_m=0.4)     # further than the bed is from anything here
    waypoints, s, segment, _, cartesian, transits = _plan_transits(robot, params)
    assert transits == [None]
    traj = MultiPassTrajectory(waypoints, s, segment, cartesian.base_T_start, params, transits)
    t = np.linspace(0.0, traj.duration_s, 500)
    np.testing.assert_array_equal(traj.sample(t)[1], cartesian.sample(t)[1])
    assert not np.isfinite(traj.transit_postures(t)).any()


def test_a_transit_that_does_not_join_the_pass_is_refused(robot):
    params = TrajectoryParams(transit_bed_clearance_m=0.0)
    waypoints, s, segment, _, cartesian, transits = _plan_transits(robot, params)
    with pytest.raises(TrajectoryError, match="hover pose"):
        MultiPassTrajectory(waypoints, s, segment, cartesian.base_T_start,
                            replace(params, approach_height_m=0.02), transits)
    with pytest.raises(TrajectoryError, match="one per"):
        MultiPassTrajectory(waypoints, s, segment, cartesian.base_T_start, params, transits * 2)


def test_the_scan_stage_plans_joint_transits_for_a_raster_and_none_for_a_line():
    """The paper phantom scanned by two 20 mm raster passes (tests/test_scan_loop.py's short settings): the
    scan stage's reference approaches the second pass along a joint-space transit from the first's lifted
    pose, and the closed loop completes through it within E_max / P_max (~18 s); off, or for a single
    line, there is no transit."""
    from pipeline.stages.scan import prepare
    from tests.planned_phantom import planned_phantom
    from tests.test_scan_loop import _config, _limits_held

    cfg = _config(plan={"path": "raster", "length_m": 0.02, "width_m": 0.01, "line_spacing_m": 0.01})
    tissue, truth, plan = planned_phantom(cfg)
    assert len(np.unique(plan.segment)) == 2
    loop = prepare(cfg, plan, tissue, truth, seed=3)
    trajectory = loop.trajectory
    transit = trajectory.passes[1].approach
    assert isinstance(transit, JointTransit)
    np.testing.assert_array_equal(transit.base_T_from, trajectory.passes[0].lifted)
    control = []
    result = loop.run(on_control=control.append)
    assert result.stop_reason == "completed"
    _limits_held(control, loop)
    cartesian = prepare(replace(cfg, trajectory=replace(cfg.trajectory, joint_transits=False)), plan, tissue, truth,
                        seed=3).trajectory
    assert cartesian.passes[1].approach is None
    line_tissue, line_truth, line_plan = planned_phantom(_config())
    single = prepare(_config(), line_plan, line_tissue, line_truth, seed=3).trajectory
    assert isinstance(single, ScanTrajectory) and single.approach is None
