"""The SAIP null-space posture spring (acquisition/saip.py) and its reference posture in time
(acquisition/posture.py): torque without a probe wrench, its energy under the limit, the arm held in its
redundant direction, a continuous reference, and a short closed-loop scan with the spring on within
Emax / Pmax."""

from dataclasses import replace

import numpy as np
import pytest
from scipy.linalg import null_space
from scipy.spatial.transform import Rotation

from acquisition.fri import MujocoRobot
from acquisition.posture import reference_postures
from acquisition.reachability import ReachabilityParams
from acquisition.robot_model import HOME_Q, RobotModel
from acquisition.saip import SaipController, SaipParams
from acquisition.scene import Scene, SceneParams
from pipeline import se3


@pytest.fixture(scope="module")
def model():
    return RobotModel()


def _self_motion(model, q):
    """Unit joint direction (7,) that leaves the probe pose unchanged at q (the Jacobian's null space)."""
    n = null_space(model.dynamics(q, np.zeros(7)).jacobian)
    assert n.shape == (7, 1)
    return n[:, 0]


def test_posture_torque_is_the_null_space_part_of_the_error_and_exerts_no_probe_wrench(model):
    K = 5.0
    params = replace(SaipParams(), nullspace_stiffness_nm_per_rad=K, compensate_gravity=False, tanks=False)
    controller = SaipController(model, params)
    controller.reset(HOME_Q)
    rng = np.random.default_rng(0)
    e = rng.normal(0.0, 0.05, 7)
    tau = controller.step(HOME_Q, model.base_T_probe(HOME_Q), 0.0, q_posture=HOME_Q + e)
    n = _self_motion(model, HOME_Q)
    # at rest, the desired pose = the probe pose: the torque is K (n n^T) e, the null-space part
    np.testing.assert_allclose(tau, K * n * (n @ e), atol=1e-9)
    J = model.dynamics(HOME_Q, np.zeros(7)).jacobian
    np.testing.assert_allclose(np.linalg.pinv(J.T) @ tau, 0.0, atol=1e-9)   # no wrench at the probe
    assert controller.state.spring_energy_j == pytest.approx(0.5 * K * (n @ e) ** 2)
    off = SaipController(model, replace(params, nullspace_stiffness_nm_per_rad=0.0))
    off.reset(HOME_Q)
    np.testing.assert_allclose(off.step(HOME_Q, model.base_T_probe(HOME_Q), 0.0, q_posture=HOME_Q + e), 0.0,
                               atol=1e-12)


def test_posture_energy_is_under_the_energy_limit(model):
    params = replace(SaipParams(), nullspace_stiffness_nm_per_rad=50.0)
    controller = SaipController(model, params)
    controller.reset(HOME_Q)
    far = HOME_Q + 1.0 * _self_motion(model, HOME_Q)     # 25 J of posture spring unscaled
    controller.step(HOME_Q, model.base_T_probe(HOME_Q), 0.0, q_posture=far)
    assert controller.state.total_energy_j <= params.max_energy_j + 1e-9
    assert controller.state.energy_scale < 0.01


def _hold(model, params, q0, q_posture, seconds):
    """Hold the probe pose of q0 from q0 with the posture reference q_posture; the final q."""
    scene = Scene(SceneParams())
    scene.reset(q0)
    robot = MujocoRobot(scene, params.control_period_s)
    controller = SaipController(model, params)
    controller.reset(robot.read().q)
    desired = model.base_T_probe(q0)
    energies, powers = [], []
    for _ in range(int(round(seconds / params.control_period_s))):
        m = robot.read()
        robot.command(controller.step(m.q, desired, m.time_s, q_posture=q_posture))
        energies.append(controller.state.total_energy_j)
        powers.append(controller.state.motion_power_w)
    return robot.read().q, max(energies), max(powers)


def test_posture_spring_moves_the_arm_along_its_self_motion_towards_the_reference(model):
    """From a posture 0.1 rad along the self-motion from the reference, holding the probe still: the spring
    brings the arm most of the way back within 4 s, the probe stays put; off, the arm stays where it is."""
    n = _self_motion(model, HOME_Q)
    q0 = HOME_Q + 0.1 * n
    for _ in range(20):   # onto the self-motion manifold of HOME_Q's pose (a few Newton steps)
        J = model.dynamics(q0, np.zeros(7)).jacobian
        err = se3.inv(model.base_T_probe(q0)) @ model.base_T_probe(HOME_Q)
        twist = np.concatenate([err[:3, 3], Rotation.from_matrix(err[:3, :3]).as_rotvec()])
        q0 = q0 + np.linalg.pinv(J) @ twist
    on = replace(SaipParams(), nullspace_stiffness_nm_per_rad=5.0)
    q_on, e_max, p_max = _hold(model, on, q0, HOME_Q, 4.0)
    q_off, _, _ = _hold(model, replace(on, nullspace_stiffness_nm_per_rad=0.0), q0, HOME_Q, 4.0)
    start = abs(n @ (q0 - HOME_Q))
    assert start > 0.08
    assert abs(n @ (q_on - HOME_Q)) < 0.3 * start
    assert abs(n @ (q_off - HOME_Q)) > 0.8 * start
    assert np.linalg.norm(model.base_T_probe(q_on)[:3, 3] - model.base_T_probe(HOME_Q)[:3, 3]) < 0.002
    assert e_max <= on.max_energy_j + 1e-6 and p_max <= on.max_power_w + 1e-6


def test_reference_postures_follow_the_reference_continuously(model):
    """Poses of a smooth joint motion, resolved from its first posture: every posture reaches its pose, and
    consecutive ticks move the joints little (one branch, no jumps)."""
    times = np.arange(0.0, 3.0, 0.005)
    q_true = HOME_Q + 0.3 * np.sin(np.outer(times, [0.5, 0.7, 0.3, 0.9, 0.4, 0.6, 0.8]))
    refs = np.array([model.base_T_probe(q) for q in q_true])
    postures = reference_postures(model.model, model.data, model.probe_frame, times, refs, q_true[0],
                                  ReachabilityParams())
    assert postures.shape == (len(times), 7)
    np.testing.assert_allclose(postures[0], q_true[0])
    knots = np.arange(0, len(times), 20)
    reached = np.array([model.base_T_probe(q)[:3, 3] for q in postures[knots]])
    assert np.abs(reached - refs[knots, :3, 3]).max() < 1e-3
    assert np.abs(np.diff(postures, axis=0)).max() < 0.01


def test_scan_with_the_posture_spring_stays_within_the_limits():
    """The short phantom scan of tests/test_scan_loop.py with the spring on: it completes, E_tot <= Emax
    and P_m <= Pmax throughout."""
    from tests.planned_phantom import planned_phantom
    from tests.test_scan_loop import ENERGY_TOL_J, POWER_TOL_W, _config
    from pipeline.stages.scan import prepare

    cfg = _config(saip={"nullspace_stiffness_nm_per_rad": 5.0})
    tissue, truth, plan = planned_phantom(cfg)
    loop = prepare(cfg, plan, tissue, truth, seed=3)
    control = []
    result = loop.run(on_control=control.append)
    assert result.stop_reason == "completed"
    assert max(r["total_energy_j"] for r in control) <= cfg.saip.max_energy_j + ENERGY_TOL_J
    assert max(r["motion_power_w"] for r in control) <= cfg.saip.max_power_w + POWER_TOL_W
