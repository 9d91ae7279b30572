"""The SAIP controller in the MuJoCo scene: spring, energy and power limits, tanks, tracking, limits."""

from dataclasses import replace

import numpy as np
import pinocchio as pin
import pytest

from acquisition.fri import MujocoRobot, PeriodError
from acquisition.robot_model import HOME_Q, RobotModel
from acquisition.saip import SaipController, SaipParams
from acquisition.scene import Scene, SceneParams
from acquisition.spatial_spring import SpatialSpring
from pipeline import se3


@pytest.fixture(scope="module")
def model():
    return RobotModel()


def simulate(model, params, desired, seconds, disturbance=None, q0=HOME_Q, qvel0=None):
    """Run the controller in free space; ``desired(t)`` gives base_T_desired, ``disturbance(t)`` a wrench
    (f, m) in world coordinates on the probe body. Returns the controller states, the measured q at each
    step, the controller, and the true joint velocities at the end of each period."""
    scene = Scene(SceneParams())
    scene.reset(q0)
    if qvel0 is not None:
        scene.data.qvel[:] = qvel0
    robot = MujocoRobot(scene, params.control_period_s)
    controller = SaipController(model, params)
    controller.reset(robot.read().q)
    states, qs = [], []
    qvels = []
    for k in range(int(round(seconds / params.control_period_s))):
        m = robot.read()
        tau = controller.step(m.q, desired(m.time_s), m.time_s)
        if disturbance is not None:
            scene.data.xfrc_applied[scene.probe_body] = disturbance(m.time_s)
        robot.command(tau)
        states.append(controller.state)
        qs.append(m.q)
        qvels.append(scene.data.qvel.copy())  # MuJoCo's true velocity at the end of the period
    return states, np.array(qs), controller, np.array(qvels)


def series(states, name):
    return np.array([getattr(s, name) for s in states])


HOME_POSE = RobotModel().base_T_probe(HOME_Q)
BIG_STEP = HOME_POSE @ se3.make(se3.rotation_about([1, 0, 0], np.radians(20)), [0.10, 0.05, -0.05])


def test_spring_wrench_is_the_gradient_of_its_energy():
    rng = np.random.default_rng(2)

    def spd(scale):
        A = rng.normal(size=(3, 3))
        return scale * (A @ A.T + np.eye(3))

    spring = SpatialSpring(spd(5.0), spd(300.0), spd(2.0))
    for _ in range(5):
        d_T_c = se3.random_perturbation(rng, 0.05, 0.5)
        grad = np.zeros(6)
        for i in range(6):
            xi = np.zeros(6)
            xi[i] = 1e-6
            grad[i] = (spring.potential(d_T_c @ se3.exp(xi)) - spring.potential(d_T_c @ se3.exp(-xi))) / 2e-6
        assert np.allclose(spring.wrench(d_T_c), -grad, atol=1e-5)
    assert spring.potential(np.eye(4)) == pytest.approx(0.0, abs=1e-12)
    # isotropic: V = kt |p|^2 / 2 + ko (1 - cos theta)
    iso = SpatialSpring.diagonal((40.0,) * 3, (900.0,) * 3)
    d_T_c = se3.make(se3.rotation_about([0, 1, 1], 0.3), [0.01, -0.02, 0.03])
    assert iso.potential(d_T_c) == pytest.approx(450.0 * 0.0014 + 40.0 * (1 - np.cos(0.3)))


def test_without_limits_it_is_the_plain_impedance_law_and_converges(model):
    params = SaipParams(energy_limit=False, power_limit=False, tanks=False)
    target = HOME_POSE @ se3.make(se3.rotation_about([0, 1, 0], np.radians(8)), [0.03, -0.02, 0.02])
    states, qs, _, _ = simulate(model, params, lambda t: target, 4.0)
    assert np.all(series(states, "energy_scale") == 1.0) and np.all(series(states, "damping_scale") == 1.0)
    # the torque is J^T W - B dq + C dq + g, with the isotropic spring written out independently
    s, q = states[50], qs[50]
    kt, ko = params.translational_stiffness_n_per_m[0], params.rotational_stiffness_nm_per_rad[0]
    d_T_c = se3.inv(target) @ model.base_T_probe(q)
    R, p = d_T_c[:3, :3], d_T_c[:3, 3]
    wrench = np.concatenate([-kt * R.T @ p, -ko * 0.5 * np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0],
                                                                 R[1, 0] - R[0, 1]])])
    J = pin.computeFrameJacobian(model.model, model.data, q, model.probe_frame, pin.LOCAL)
    dq = s.velocity
    nle = pin.nonLinearEffects(model.model, model.data, q, dq)
    expected = J.T @ wrench - np.array(params.joint_damping_nms_per_rad) * dq + nle
    assert np.allclose(s.torque_nm, expected, atol=1e-9)
    position_error, angle_error = se3.distance(target, states[-1].base_T_probe)
    assert position_error < 1e-3 and angle_error < np.radians(0.5)


def test_step_uses_the_robot_models_dynamics_bit_for_bit(model):
    """The step calls pinocchio itself and forms M, C dq, g and T in its kernel: the same values as
    RobotModel.dynamics, so the plain impedance law's torque is theirs and T is identical."""
    params = SaipParams(energy_limit=False, power_limit=False, tanks=False, compensate_gravity=True,
                        joint_limit_margin_rad=0.0)
    rng = np.random.default_rng(11)
    for _ in range(5):
        controller = SaipController(model, params)
        q0 = rng.uniform(0.6 * model.q_min, 0.6 * model.q_max)
        controller.reset(q0)
        q = q0 + rng.normal(0.0, 2e-3, 7)
        tau = controller.step(q, model.base_T_probe(q))
        state = controller.state
        dyn = model.dynamics(q, state.velocity)
        assert np.array_equal(state.velocity, (q - q0) / params.control_period_s)
        assert state.kinetic_energy_j == dyn.kinetic_energy
        assert np.array_equal(state.base_T_probe, dyn.base_T_probe)
        damping = np.asarray(params.joint_damping_nms_per_rad)
        expected = dyn.jacobian.T @ state.spring_wrench - damping * state.velocity + dyn.coriolis + dyn.gravity
        assert np.allclose(tau, np.clip(expected, -model.tau_max, model.tau_max), rtol=0.0, atol=1e-12)


def test_energy_stays_below_emax_through_a_large_step(model):
    params = SaipParams()
    states, qs, controller, qvels = simulate(model, params, lambda t: BIG_STEP, 6.0)
    energy = series(states, "total_energy_j")
    lam = series(states, "energy_scale")
    assert lam.min() < 0.1  # the limit was active: the unscaled spring holds ~10 J
    assert energy.max() <= params.max_energy_j * (1 + 1e-9)  # as the controller computes it
    # from MuJoCo's true state at the end of each period (the spring scaled by that period's lambda),
    # within the integration tolerance of one 5 ms period
    spring = params.spring()
    true_energy = []
    for k in range(len(states) - 1):
        q, dq = qs[k + 1], qvels[k]
        dyn = model.dynamics(q, dq)
        true_energy.append(dyn.kinetic_energy + lam[k] * spring.potential(se3.inv(BIG_STEP) @ dyn.base_T_probe))
    assert max(true_energy) <= params.max_energy_j * 1.05
    position_error, angle_error = se3.distance(BIG_STEP, states[-1].base_T_probe)
    assert position_error < 2e-3 and angle_error < np.radians(1.0)  # it still gets there, slowly
    assert np.all(series(states, "tank_energy_j") >= 0.0)


def test_power_stays_below_pmax_when_the_limit_acts(model):
    params = SaipParams(energy_limit=False, max_power_w=0.2)
    states, _, _, _ = simulate(model, params, lambda t: BIG_STEP, 3.0)
    beta = series(states, "damping_scale")
    power = series(states, "motion_power_w")
    active = beta > 1.0
    assert active.sum() > 20
    assert power[active].max() <= params.max_power_w * (1 + 1e-9)
    unlimited, _, _, _ = simulate(model, replace(params, power_limit=False), lambda t: BIG_STEP, 0.5)
    assert series(unlimited, "motion_power_w").max() > 10 * params.max_power_w


def test_tanks_never_go_negative_and_never_give_more_than_they_held(model):
    params = SaipParams(tank_initial_energy_j=0.05, tank_max_energy_j=0.1)
    rng = np.random.default_rng(7)
    pulses = rng.normal(scale=[15, 15, 15, 1, 1, 1], size=(40, 6))

    def disturbance(t):  # 40 random wrench pulses of 50 ms, one every 150 ms
        k = int(t / 0.15)
        return pulses[k % 40] if (t % 0.15) < 0.05 else np.zeros(6)

    def desired(t):  # a target that keeps jumping, so the controller keeps asking for energy
        k = int(t / 1.0)
        return HOME_POSE @ se3.make(se3.rotation_about([0, 0, 1], 0.3 * (-1) ** k), [0.05 * (-1) ** k, 0, 0])

    states, _, controller, _ = simulate(model, params, desired, 6.0, disturbance)
    tanks = series(states, "tank_energy_j")
    assert tanks.min() >= 0.0
    assert tanks.min() < params.tank_threshold_j  # some tank was drained to its threshold
    held = params.tank_initial_energy_j + controller.energy_received
    assert np.all(controller.energy_delivered <= held + 1e-12)


def test_a_nearly_empty_tank_scales_its_torque_by_h_over_epsilon(model):
    """Eq. 13: below epsilon the transmission passes tau_c H / epsilon, a small but non-zero action."""
    params = SaipParams()
    eps = params.tank_threshold_j
    target = HOME_POSE @ se3.make(None, [0.002, -0.001, 0.001])
    q1 = HOME_Q + 1e-4 * np.arange(1, 8)   # a small motion in the first period: a velocity to damp
    plain, tanked = SaipController(model, replace(params, tanks=False)), SaipController(model, params)
    levels = np.array([0.5, 0.25, 0.1, 2.0, 1.0, 0.75, 1.5]) * eps
    for c in (plain, tanked):
        c.reset(HOME_Q)
    tanked.tank_energy[:] = levels
    gravity = model.dynamics(q1, np.zeros(7)).gravity
    tau_c = plain.step(q1, target) - gravity
    tau_o = tanked.step(q1, target) - gravity
    assert np.all(np.abs(tau_c) > 1e-3)
    assert np.allclose(tau_o, tau_c * np.minimum(levels / eps, 1.0), rtol=1e-9, atol=1e-12)


def test_slow_line_is_tracked_within_1_mm_and_half_a_degree(model):
    velocity = np.array([0.01, 0.0, 0.0])  # 10 mm/s along base x

    def desired(t):
        T = HOME_POSE.copy()
        T[:3, 3] += velocity * t
        return T

    states, _, _, _ = simulate(model, SaipParams(), desired, 4.0)
    for s in states:
        position_error, angle_error = se3.distance(desired(s.time_s), s.base_T_probe)
        assert position_error <= 1e-3 and angle_error <= np.radians(0.5)


def test_joint_limits_are_respected(model):
    params = SaipParams(energy_limit=False)
    q0 = HOME_Q.copy()
    q0[6] = np.radians(-150)
    # 40 deg further about the probe axis needs A7 at -190 deg, beyond its -175 deg limit
    target = model.base_T_probe(q0) @ se3.make(se3.rotation_about([0, 0, 1], np.radians(-40)))
    states, qs, _, _ = simulate(model, params, lambda t: target, 3.0, q0=q0)
    assert np.all(qs >= model.q_min) and np.all(qs <= model.q_max)
    tau = series(states, "torque_nm")
    assert np.all(np.abs(tau) <= model.tau_max + 1e-12)
    assert qs[:, 6].min() < model.q_min[6] + params.joint_limit_margin_rad  # it went into the margin


def test_stable_at_5_ms_control_and_1_ms_physics(model):
    rng = np.random.default_rng(3)
    states, _, _, _ = simulate(model, SaipParams(), lambda t: HOME_POSE, 3.0, qvel0=rng.normal(scale=0.05, size=7))
    energy = series(states, "total_energy_j")
    assert energy[-1] < 1e-4 and energy[-1] < 1e-2 * energy[:20].max()
    assert np.abs(series(states, "velocity")[-20:]).max() < 1e-3


def test_gravity_compensated_by_the_robot_or_by_the_controller(model):
    """On a KUKA in FRI torque mode the robot compensates gravity; in simulation the controller can."""

    def hold_error(robot_does_it, controller_does_it):
        scene = Scene(SceneParams(), robot_gravity_compensation=robot_does_it)
        robot = MujocoRobot(scene, 0.005)
        controller = SaipController(model, SaipParams(compensate_gravity=controller_does_it))
        controller.reset(robot.read().q)
        for _ in range(200):
            m = robot.read()
            robot.command(controller.step(m.q, HOME_POSE, m.time_s))
        return se3.distance(HOME_POSE, scene.base_T_probe())[0]

    assert hold_error(robot_does_it=False, controller_does_it=True) < 1e-4
    assert hold_error(robot_does_it=True, controller_does_it=False) < 1e-4
    assert hold_error(robot_does_it=False, controller_does_it=False) > 5e-3  # sags against the spring


def test_bad_inputs_are_refused(model):
    controller = SaipController(model)
    with pytest.raises(RuntimeError, match="reset"):
        controller.step(HOME_Q, HOME_POSE)
    controller.reset(HOME_Q)
    bad = HOME_POSE.copy()
    bad[0, 3] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        controller.step(HOME_Q, bad)
    with pytest.raises(ValueError, match="A2"):
        controller.reset(np.where(np.arange(7) == 1, 2.5, HOME_Q))


def test_period_must_be_a_multiple_of_the_physics_step():
    with pytest.raises(PeriodError, match="whole multiple"):
        MujocoRobot(Scene(SceneParams()), 0.0025)


# Postures the robot took on the paper phantom's planned path (scan.h5 /control/q at s = 0, 90, 130, 180 mm), deg.
SCAN_POSTURES_DEG = ([34.7, 84.7, 83.0, 89.6, 84.2, 83.7, 55.4], [18.0, 85.8, 72.3, 78.7, 72.5, 107.5, 61.9],
                     [63.2, 79.2, 83.7, 83.0, 112.4, 71.5, 14.1], [50.6, 88.2, 77.4, 90.6, 85.6, 79.0, 40.7])


def test_turning_at_the_reference_rate_limit_leaves_most_of_the_energy_budget_to_the_spring(model):
    """The SaipParams argument: a probe turn about its face at the trajectory's max_rotation_rate costs
    under a quarter of Emax in kinetic energy (operational-space inertia of the pinocchio model), while
    the paper phantom's planned turn rate at 10 mm/s (0.95 rad/s) would exceed Emax by itself."""
    from acquisition.trajectory import TrajectoryParams

    rate, emax = TrajectoryParams().max_rotation_rate_rad_s, SaipParams().max_energy_j
    for q_deg in SCAN_POSTURES_DEG:
        dyn = model.dynamics(np.radians(q_deg), np.zeros(7))
        J = dyn.jacobian
        inertia = np.linalg.inv(J @ np.linalg.solve(dyn.M, J.T))   # (6, 6) about the probe frame
        for axis in (3, 4):                                          # about probe x (out of plane), y (in plane)
            twist = np.zeros(6)
            twist[axis] = rate
            dq = np.linalg.solve(dyn.M, J.T @ inertia @ twist)       # the least-energy joint motion for it
            assert J @ dq == pytest.approx(twist, abs=1e-9)
            kinetic = 0.5 * dq @ dyn.M @ dq
            assert kinetic < emax / 4
            assert kinetic * (0.95 / rate) ** 2 > emax or axis == 4


@pytest.mark.parametrize("stiffness", [0.0, 10.0])
def test_a_tank_holds_its_start_plus_the_damping_dissipated_minus_the_spring_work(model, stiffness):
    """Eqs. 12-14 on one moving joint: A7 turns back at a constant rate omega from theta0 towards the desired
    pose (only the rotational spring, Ko = k I: its torque on A7 is -k sin theta). Each period the tank books
    the torque held in the last one: the damping's B7 omega^2 dt flows in, the spring's k sin(theta) omega dt
    out; the joints that do not move exchange nothing."""
    dt, omega, theta0, steps = 0.005, 0.5, 0.3, 121
    params = SaipParams(translational_stiffness_n_per_m=(0.0, 0.0, 0.0),
                        rotational_stiffness_nm_per_rad=(stiffness,) * 3, energy_limit=False, power_limit=False)
    damping = params.joint_damping_nms_per_rad[6]
    thetas = theta0 - omega * dt * np.arange(steps)
    qs = np.tile(HOME_Q, (steps, 1))
    qs[:, 6] += thetas
    controller = SaipController(model, params)
    controller.reset(qs[0])
    for q in qs[1:]:
        controller.step(q, HOME_POSE)
    # booked: the torques of steps 1 .. steps-2 (the last one is held in a period not yet over)
    dissipated = (steps - 2) * damping * omega ** 2 * dt
    injected = stiffness * omega * dt * np.sum(np.sin(thetas[1:-1]))
    tank = controller.tank_energy
    assert tank[6] == pytest.approx(params.tank_initial_energy_j + dissipated - injected, abs=1e-9)
    assert np.all(tank[:6] == params.tank_initial_energy_j)
    # the spring's work is the energy it released, k (1 - cos theta) between the ends, to O(omega dt)
    released = stiffness * (np.cos(thetas[-2]) - np.cos(thetas[0]))
    assert injected == pytest.approx(released, rel=0.02)
