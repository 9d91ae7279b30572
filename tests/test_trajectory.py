"""Scan trajectory: phase timing, continuity, the reference speed along the path and input errors."""

from dataclasses import replace

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from acquisition.trajectory import Phase, ScanTrajectory, TrajectoryError, TrajectoryParams, minimum_jerk
from pipeline import se3


def _path(n=6, length=0.05):
    s = np.linspace(0, length, n)
    poses = np.stack([se3.make(Rotation.from_rotvec([0.0, 0.3 * k / n, 0.0]).as_matrix(), (0.5 + x, 0.0, 0.75))
                      for k, x in enumerate(s)])
    return poses, s


def test_phases_follow_their_durations():
    poses, s = _path()
    p = TrajectoryParams(scan_speed_m_s=0.01, approach_height_m=0.03, approach_duration_s=1.0, descend_speed_m_s=0.015,
                         settle_s=0.5, lift_height_m=0.02, lift_speed_m_s=0.02, retract_duration_s=1.5,
                         max_rotation_rate_rad_s=10.0)   # the configured durations (the rate limit: below)
    traj = ScanTrajectory(poses, s, se3.make(translation=(0.4, 0.0, 0.5)), p)
    assert traj.durations[Phase.DESCEND] == pytest.approx(2.0)
    assert traj.durations[Phase.SCAN] == pytest.approx(5.0)
    assert traj.duration_s == pytest.approx(1 + 2 + 0.5 + 5 + 1 + 1.5)
    expected = [(0.0, Phase.APPROACH), (0.99, Phase.APPROACH), (1.01, Phase.DESCEND), (3.2, Phase.SETTLE),
                (3.6, Phase.SCAN), (8.49, Phase.SCAN), (8.6, Phase.LIFT), (9.6, Phase.RETRACT), (11.1, Phase.DONE)]
    for t, phase in expected:
        assert traj.phase_at(t) == phase, t
    # the hover pose is 3 cm back along waypoint 0's probe axis
    hover = traj.reference(1.0).base_T_ref
    assert hover[:3, 3] == pytest.approx(poses[0][:3, 3] - 0.03 * poses[0][:3, 2])
    assert traj.reference(3.0).base_T_ref == pytest.approx(poses[0], abs=1e-9)
    assert traj.reference(11.5).base_T_ref == pytest.approx(traj.base_T_start)


def test_scan_advances_at_the_scan_speed_and_interpolates():
    poses, s = _path()
    traj = ScanTrajectory(poses, s, poses[0], TrajectoryParams(scan_speed_m_s=0.01))
    t0 = traj.starts[Phase.SCAN]
    r1, r2 = traj.reference(t0 + 1.0), traj.reference(t0 + 1.5)
    assert r2.s_m - r1.s_m == pytest.approx(0.005)
    # midway between waypoints 1 and 2: position linear, rotation halfway (slerp about a fixed axis)
    mid = traj.reference(t0 + (s[1] + s[2]) / 2 / 0.01)
    assert mid.base_T_ref[:3, 3] == pytest.approx((poses[1][:3, 3] + poses[2][:3, 3]) / 2)
    angle = Rotation.from_matrix(mid.base_T_ref[:3, :3]).as_rotvec()[1]
    assert angle == pytest.approx(0.3 * 1.5 / 6)


def test_reference_is_continuous():
    poses, s = _path()
    traj = ScanTrajectory(poses, s, se3.make(translation=(0.3, 0.1, 0.4)), TrajectoryParams())
    dt = 1e-3
    t = np.arange(0, traj.duration_s + 1, dt)
    phases, refs, s_ref = traj.sample(t)
    step = np.linalg.norm(np.diff(refs[:, :3, 3], axis=0), axis=1)
    # the fastest segments are approach and retract: minimum-jerk peak speed 15/8 * distance / duration
    distance = max(np.linalg.norm(traj.hover[:3, 3] - traj.base_T_start[:3, 3]),
                   np.linalg.norm(traj.lifted[:3, 3] - traj.base_T_start[:3, 3]))
    assert step.max() <= 15 / 8 * distance / traj.params.approach_duration_s * dt * 1.001
    assert np.all(np.diff(phases) >= 0) and np.all(np.diff(s_ref) >= -1e-15)
    one = traj.reference(t[5000])
    assert one.base_T_ref == pytest.approx(refs[5000]) and one.phase == phases[5000]
    assert minimum_jerk(0.0) == 0 and minimum_jerk(1.0) == 1 and minimum_jerk(0.5) == pytest.approx(0.5)


def test_bad_paths_are_refused():
    poses, s = _path()
    with pytest.raises(TrajectoryError, match="waypoint 3"):
        ScanTrajectory(poses, np.array([0, 0.01, 0.02, 0.02, 0.03, 0.04]), poses[0], TrajectoryParams())
    with pytest.raises(TrajectoryError, match="at least 2"):
        ScanTrajectory(poses[:1], s[:1], poses[0], TrajectoryParams())


def test_exit_lifts_along_the_current_axis_then_retracts():
    from acquisition.trajectory import ExitTrajectory
    poses, _ = _path()
    start = se3.make(translation=(0.3, 0.0, 0.5))
    p = TrajectoryParams(lift_height_m=0.02, lift_speed_m_s=0.02, retract_duration_s=1.0)
    exit_ = ExitTrajectory(poses[2], start, 5.0, p)
    phases, refs, _ = exit_.sample(np.array([5.0, 6.0, 6.5, 7.0, 7.5]))
    assert list(phases) == [Phase.LIFT, Phase.RETRACT, Phase.RETRACT, Phase.DONE, Phase.DONE]
    assert refs[0] == pytest.approx(poses[2])
    assert refs[1][:3, 3] == pytest.approx(poses[2][:3, 3] - 0.02 * poses[2][:3, 2])
    assert refs[3] == pytest.approx(start)


def _two_passes():
    """Two 20 mm passes 10 mm apart, run in opposite directions (a boustrophedon raster), probe up."""
    first = [se3.make(translation=(x, 0.0, 0.8)) for x in np.linspace(0.0, 0.02, 11)]
    flip = se3.rotation_about([0, 0, 1], np.pi)
    second = [se3.make(flip, (x, 0.01, 0.8)) for x in np.linspace(0.02, 0.0, 11)]
    waypoints = np.stack(first + second)
    s = np.concatenate([np.linspace(0.0, 0.02, 11), np.linspace(0.02, 0.04, 11)])
    segment = np.repeat([0, 1], 11)
    return waypoints, s, segment


def test_multi_pass_lifts_between_passes_and_retracts_once():
    from acquisition.trajectory import MultiPassTrajectory

    waypoints, s, segment = _two_passes()
    params = TrajectoryParams(max_rotation_rate_rad_s=10.0)   # the configured durations (the rate limit: below)
    start = se3.make(translation=(0.0, 0.0, 0.7))
    traj = MultiPassTrajectory(waypoints, s, segment, start, params)
    assert traj.length_m == pytest.approx(0.04)
    single = ScanTrajectory(waypoints[:11], s[:11], start, params)
    assert traj.duration_s == pytest.approx(2 * single.duration_s - 2 * params.retract_duration_s
                                            + params.retract_duration_s)
    t = np.arange(0.0, traj.duration_s + 0.5, 0.005)
    phases, poses, s_ref = traj.sample(t)
    scanning = phases == Phase.SCAN
    # both passes are scanned in contact, with s counting along the passes only
    assert s_ref[scanning].min() == pytest.approx(0.0) and s_ref[scanning].max() == pytest.approx(0.04, abs=1e-4)
    assert np.all(np.diff(s_ref) >= -1e-12)
    # between the passes the probe is lifted: never at the surface height while in APPROACH after pass 1
    second_start = traj.t_offsets_s[1]
    transit = (t >= second_start) & (phases == Phase.APPROACH)
    assert transit.any() and np.all(poses[transit, 2, 3] < 0.8 - 0.9 * params.lift_height_m)
    # the phase falls back to APPROACH exactly once (where pass 2 begins), and only the last pass retracts
    assert int(np.sum(np.diff(phases) < 0)) == 1
    assert np.sum(np.diff((phases == Phase.RETRACT).astype(int)) == 1) == 1
    assert np.allclose(poses[-1], start)
    # the reference is continuous (no jumps between passes)
    assert np.max(np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1)) < 0.002
    # the planned pose along the passes matches each pass's own interpolation
    assert np.allclose(traj.path_pose(0.03)[0], traj.passes[1].path_pose(0.01)[0])
    assert np.allclose(traj.path_pose(0.03)[0][:3, 3], [0.01, 0.01, 0.8])


def test_multi_pass_refuses_single_waypoint_passes():
    from acquisition.trajectory import MultiPassTrajectory

    waypoints, s, segment = _two_passes()
    segment = segment.copy()
    segment[-1] = 2
    with pytest.raises(TrajectoryError, match="pass 2 has a single waypoint"):
        MultiPassTrajectory(waypoints, s, segment, np.eye(4), TrajectoryParams())


def test_scan_slows_where_the_plan_turns_faster_than_the_rotation_limit():
    # 10 segments of 2 mm; segments 4 and 5 turn 0.1 rad each about the path-normal axis: at 10 mm/s that
    # would be 0.5 rad/s, so the reference slows to 0.25 rad/s there (0.4 s per segment instead of 0.2 s)
    s = np.linspace(0.0, 0.02, 11)
    angles = np.concatenate([[0.0] * 5, [0.1, 0.2], [0.2] * 4])
    poses = np.stack([se3.make(se3.rotation_about([1, 0, 0], a), (0.5 + x, 0.0, 0.75)) for a, x in zip(angles, s)])
    params = TrajectoryParams(scan_speed_m_s=0.01, max_rotation_rate_rad_s=0.25)
    traj = ScanTrajectory(poses, s, poses[0], params)
    assert traj.durations[Phase.SCAN] == pytest.approx(8 * 0.2 + 2 * 0.4)
    assert traj.speed_at(0.001) == pytest.approx(0.01) and traj.speed_at(0.011) == pytest.approx(0.005)
    t = traj.starts[Phase.SCAN] + np.arange(0.0, traj.durations[Phase.SCAN], 0.01)
    _, refs, s_ref = traj.sample(t)
    turn = np.array([np.arccos(np.clip((np.trace(a[:3, :3].T @ b[:3, :3]) - 1) / 2, -1, 1))
                     for a, b in zip(refs[:-1], refs[1:])])
    assert turn.max() / 0.01 == pytest.approx(0.25, rel=1e-6)          # turns at the limit, never faster
    speed = np.diff(s_ref) / 0.01
    assert speed.max() == pytest.approx(0.01) and speed.min() == pytest.approx(0.005)
    # without the limit it is the plain scan speed
    fast = ScanTrajectory(poses, s, poses[0], replace(params, max_rotation_rate_rad_s=10.0))
    assert fast.durations[Phase.SCAN] == pytest.approx(2.0)


def test_pacer_holds_beyond_the_lag_bound_and_resumes_below_half_of_it():
    from acquisition.trajectory import ReferencePacer

    params = TrajectoryParams(hold_lag_m=0.008, hold_lag_rad=0.06, hold_timeout_s=0.02)
    pacer = ReferencePacer(params, period_s=0.005)
    measured = se3.make(se3.rotation_about([0, 0, 1], 0.3), (0.5, 0.1, 0.8))

    def commanded(across_m=0.0, along_z_m=0.0, angle_rad=0.0):
        return measured @ se3.make(se3.rotation_about([1, 0, 0], angle_rad), (across_m * 0.6, across_m * 0.8, along_z_m))

    assert pacer.lag(measured, commanded(0.005, 0.02, 0.03)) == pytest.approx((0.005, 0.03))
    assert not pacer.hold(measured, commanded(along_z_m=0.03))       # pressing along the axis is no lag
    assert not pacer.hold(measured, commanded(0.0079, angle_rad=0.059))
    assert pacer.hold(measured, commanded(0.0081))                     # beyond the translation bound
    assert pacer.hold(measured, commanded(0.005))                      # still above half of it: keeps waiting
    assert not pacer.hold(measured, commanded(0.0039, angle_rad=0.029)) and pacer.held_s == 0.0
    assert pacer.hold(measured, commanded(angle_rad=0.061))            # beyond the rotation bound
    for _ in range(4):
        pacer.hold(measured, commanded(angle_rad=0.061))
    assert pacer.held_s == pytest.approx(0.025) and pacer.timed_out


def test_point_to_point_phases_turn_no_faster_than_the_rate_limit():
    params = TrajectoryParams(approach_duration_s=1.0, retract_duration_s=1.0, max_rotation_rate_rad_s=0.25)
    waypoints = np.stack([se3.make(np.eye(3), [0.6, 0.0, 0.8]), se3.make(np.eye(3), [0.61, 0.0, 0.8])])
    start = se3.make(se3.rotation_about(np.array([0.0, 0.0, 1.0]), 1.2), [0.6, 0.1, 0.7])   # 1.2 rad from the path's orientation
    trajectory = ScanTrajectory(waypoints, np.array([0.0, 0.01]), start, params)
    assert trajectory.durations[Phase.APPROACH] == pytest.approx(1.875 * 1.2 / 0.25)
    assert trajectory.durations[Phase.RETRACT] == pytest.approx(1.875 * 1.2 / 0.25)
    t = np.arange(0.0, trajectory.duration_s, 0.005)
    _, poses, _ = trajectory.sample(t)
    rates = [se3.distance(a, b)[1] / 0.005 for a, b in zip(poses[:-1], poses[1:])]
    assert max(rates) <= 0.25 * 1.001
    small_turn = ScanTrajectory(waypoints, np.array([0.0, 0.01]), waypoints[0] @ se3.make(np.eye(3), [0, 0, -0.05]), params)
    assert small_turn.durations[Phase.APPROACH] == 1.0   # the configured duration where the turn is slow enough
