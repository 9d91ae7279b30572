"""Pre-scan reachability: IK on the robot model finds reachable paths and names the bad waypoint."""

from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest

from acquisition.reachability import ReachabilityError, ReachabilityParams, check_path, solve_ik

URDF = Path(__file__).resolve().parents[1] / "data" / "robot" / "lbr_med7_r800.urdf"
Q_ELBOW_SIDE = np.array([-0.76, 1.06, -1.88, 1.6, -1.04, 1.86, 2.46])


@pytest.fixture(scope="module")
def robot():
    model = pin.buildModelFromUrdf(str(URDF))
    return model, model.createData(), model.getFrameId("probe")


def _fk(robot, q):
    model, data, fid = robot
    pin.forwardKinematics(model, data, q)
    return pin.updateFramePlacement(model, data, fid).homogeneous.copy()


def test_path_generated_by_forward_kinematics_is_reachable(robot):
    model, data, fid = robot
    qs = Q_ELBOW_SIDE + np.linspace(0, 1, 6)[:, None] * np.array([0.2, -0.1, 0.1, 0.15, 0.0, -0.1, 0.2])
    waypoints = np.stack([_fk(robot, q) for q in qs])
    s = np.r_[0, np.cumsum(np.linalg.norm(np.diff(waypoints[:, :3, 3], axis=0), axis=1))]
    params = ReachabilityParams(check_offsets_m=(0.0, -0.02, 0.02))
    solutions = check_path(model, data, fid, waypoints, s, Q_ELBOW_SIDE, params)
    for q, target in zip(solutions, waypoints):
        reached = _fk(robot, q)
        assert np.linalg.norm(reached[:3, 3] - target[:3, 3]) < params.position_tolerance_m
        assert np.all(q >= model.lowerPositionLimit) and np.all(q <= model.upperPositionLimit)


def test_waypoint_out_of_reach_is_named(robot):
    model, data, fid = robot
    waypoints = np.stack([_fk(robot, Q_ELBOW_SIDE)] * 3)
    waypoints[2, :3, 3] = (1.4, 0.0, 0.7)   # 1.4 m from the base: beyond the 0.8 m arm + tool
    s = np.array([0.0, 0.01, 0.02])
    with pytest.raises(ReachabilityError, match=r"waypoint 2 \(s = 20.0 mm.*out of the robot's reach"):
        check_path(model, data, fid, waypoints, s, Q_ELBOW_SIDE, ReachabilityParams())


def test_waypoint_past_a_joint_limit_is_named(robot):
    model, data, fid = robot
    limited = model.copy()
    limited.lowerPositionLimit[0], limited.upperPositionLimit[0] = -0.9, -0.6  # A1 within [-52, -34] deg
    target = _fk(robot, Q_ELBOW_SIDE)
    ok = solve_ik(limited, limited.createData(), fid, target, Q_ELBOW_SIDE, ReachabilityParams())
    assert ok.converged
    # the same pose turned 90 deg about the base axis needs A1 far outside that range
    Rz = np.eye(4)
    Rz[:2, :2] = [[0, -1], [1, 0]]
    with pytest.raises(ReachabilityError, match=r"waypoint 1 .*joint A1"):
        check_path(limited, limited.createData(), fid, np.stack([target, Rz @ target]), np.array([0, 0.5]),
                   Q_ELBOW_SIDE, ReachabilityParams())


def test_posture_term_keeps_joints_away_from_limits_at_the_same_pose():
    from acquisition.robot_model import HOME_Q, RobotModel

    robot = RobotModel()
    target = robot.base_T_probe(HOME_Q)
    q_start = HOME_Q + np.array([0.0, 0.0, 0.8, 0.0, 0.0, 0.0, 0.0])  # the redundant joint A3 turned aside
    plain = solve_ik(robot.model, robot.data, robot.probe_frame, target, q_start, ReachabilityParams(posture_gain=0.0))
    posture = solve_ik(robot.model, robot.data, robot.probe_frame, target, q_start, ReachabilityParams(posture_gain=0.1))
    assert plain.converged and posture.converged
    assert np.allclose(robot.base_T_probe(posture.q), target, atol=1e-3)
    middle = 0.5 * (robot.model.lowerPositionLimit + robot.model.upperPositionLimit)
    # the null-space step descends the squared distance to mid-range without moving the probe
    assert np.sum((posture.q - middle) ** 2) < 0.98 * np.sum((plain.q - middle) ** 2)


def test_reachable_mask_leaves_out_refused_waypoints_and_the_rest_passes_check_path(robot):
    from acquisition.reachability import reachable_mask

    model, data, fid = robot
    qs = Q_ELBOW_SIDE + np.linspace(0, 1, 5)[:, None] * np.array([0.2, -0.1, 0.1, 0.15, 0.0, -0.1, 0.2])
    waypoints = np.stack([_fk(robot, q) for q in qs])
    waypoints[2, :3, 3] = (1.4, 0.0, 0.7)   # out of reach
    params = ReachabilityParams(check_offsets_m=(0.0, 0.01))
    keep, reasons = reachable_mask(model, data, fid, waypoints, Q_ELBOW_SIDE, params)
    assert keep.tolist() == [True, True, False, True, True]
    assert len(reasons) == 1 and "out of the robot's reach" in reasons[0]
    s = np.arange(int(keep.sum())) * 0.01
    assert check_path(model, data, fid, waypoints[keep], s, Q_ELBOW_SIDE, params).shape == (4, 7)


def test_an_accepted_path_is_not_solved_again(robot, monkeypatch):
    import acquisition.reachability as reachability

    model, data, fid = robot
    waypoints = np.stack([_fk(robot, Q_ELBOW_SIDE + d) for d in (0.0, 0.05)])
    s = np.array([0.0, 0.01])
    params = ReachabilityParams(check_offsets_m=(0.0, 0.01))
    first = check_path(model, data, fid, waypoints, s, Q_ELBOW_SIDE, params)
    calls = []
    real_solve = reachability.solve_ik
    monkeypatch.setattr(reachability, "solve_ik", lambda *a, **k: calls.append(1) or real_solve(*a, **k))
    again = check_path(model, model.createData(), fid, waypoints.copy(), s, Q_ELBOW_SIDE.copy(), params)
    assert not calls and np.array_equal(again, first)
    again[:] = 0.0   # the caller's copy: the kept solutions are unchanged
    assert np.array_equal(check_path(model, data, fid, waypoints, s, Q_ELBOW_SIDE, params), first) and not calls
    # any input the solutions depend on solves again: the start, the waypoints, the settings, the model
    changed = model.copy()
    changed.upperPositionLimit[6] -= 0.01
    for args in ((model, waypoints, Q_ELBOW_SIDE + 0.01, params), (model, waypoints[::-1], Q_ELBOW_SIDE, params),
                 (model, waypoints, Q_ELBOW_SIDE, ReachabilityParams(check_offsets_m=(0.0,))),
                 (changed, waypoints, Q_ELBOW_SIDE, params)):
        calls.clear()
        m, w, q0, p = args
        check_path(m, m.createData(), fid, w, s, q0, p)
        assert calls
