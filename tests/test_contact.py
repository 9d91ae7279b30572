"""Probe-tissue contact: flat-punch force, Hunt-Crossley damping, friction, F/T sensor, and in the loop."""

import mujoco
import numpy as np
import pytest
import trimesh

from acquisition.contact import (ContactMeshError, ContactParams, TissueContact, flange_wrench,
                                 flat_punch_force, scanline_indentation)
from acquisition.fri import MujocoRobot
from acquisition.probe import ProbeParams
from acquisition.robot_model import HOME_Q, RobotModel
from acquisition.saip import SaipController, SaipParams
from acquisition.scene import Scene, SceneParams
from pipeline import se3

PROBE = ProbeParams()
FACE_AREA = PROBE.aperture_m * PROBE.elevation_m


def slab():
    """A 0.2 x 0.2 x 0.1 m box whose bottom face (the skin the probe presses from below) is z = 0."""
    box = trimesh.creation.box((0.2, 0.2, 0.1))
    box.apply_translation([0, 0, 0.05])
    return box


def probe_at(z, tilt_rad=0.0):
    """Probe pointing up (+z, into the slab) with its face centre at height z, tilted about its y axis."""
    return se3.make(se3.rotation_about([0, 1, 0], tilt_rad), [0.0, 0.0, z])


def test_uniform_indentation_gives_the_flat_punch_force():
    params = ContactParams()
    contact = TissueContact(slab().vertices, slab().faces, PROBE, params)
    for depth in (0.001, 0.004, 0.01):
        state = contact.evaluate(probe_at(depth))
        a = np.sqrt(FACE_AREA / np.pi)
        expected = 2 * a * params.elastic_modulus_pa / (1 - params.poisson_ratio ** 2) * depth  # Sneddon
        assert state.force_phantom_n == pytest.approx([0, 0, -expected], abs=1e-9 * expected)
        assert np.allclose(state.torque_phantom_nm, 0, atol=1e-12)
        assert np.allclose(scanline_indentation(state), depth, atol=1e-9)
        assert scanline_indentation(state).shape == (PROBE.columns,)
    assert contact.evaluate(probe_at(-0.001)).normal_force_n == 0.0


def test_inward_facing_surface_is_refused():
    box = slab()
    with pytest.raises(ContactMeshError, match="inwards"):
        TissueContact(box.vertices, box.faces[:, ::-1])
    with pytest.raises(ContactMeshError, match="triangles"):
        TissueContact(box.vertices, np.zeros((0, 3), int))


def test_tilted_probe_penetrates_as_the_plane_says_and_torques_towards_flat():
    contact = TissueContact(slab().vertices, slab().faces, PROBE)
    tilt = np.radians(5)
    T = probe_at(0.001, tilt)
    state = contact.evaluate(T)
    points = se3.apply(T, contact.face_points_m)
    expected = np.maximum(points[:, 2], 0.0).reshape(contact.face_points_shape)
    assert np.allclose(state.penetration_m, expected, atol=1e-9)
    assert 0 < (expected > 0).mean() < 1  # partial contact
    # the pressed end is on +x of the probe after the tilt: the moment about probe y turns it back
    moment_probe = T[:3, :3].T @ state.torque_phantom_nm
    assert moment_probe[1] * tilt < 0


def test_a_probe_far_below_the_paper_phantom_is_not_in_contact():
    # 45-60 mm below the phantom's tilted section the nearest surface points lie on edges, and the face
    # points lie below those triangles' planes although they are outside the tissue.
    from acquisition.paper_phantom import PaperPhantomParams, build_paper_phantom

    phantom = build_paper_phantom(PaperPhantomParams())
    contact = TissueContact(phantom.surface_vertices_m, phantom.surface_faces)
    far = se3.make(np.diag([-1.0, -1.0, 1.0]), (0.0062, -0.05, -0.11))
    state = contact.evaluate(far)
    assert state.penetration_m.max() == 0.0 and np.linalg.norm(state.force_phantom_n) == 0.0


def test_damping_and_friction():
    params = ContactParams(hunt_crossley_alpha_s_per_m=0.5, friction_coefficient=0.2)
    contact = TissueContact(slab().vertices, slab().faces, PROBE, params)
    T = probe_at(0.005)
    static = contact.evaluate(T).force_phantom_n[2]
    pressing = contact.evaluate(T, np.array([0, 0, 0.02, 0, 0, 0])).force_phantom_n[2]
    assert pressing == pytest.approx(static * (1 + 1.5 * 0.5 * 0.02))
    sliding = contact.evaluate(T, np.array([0.05, 0, 0, 0, 0, 0])).force_phantom_n
    # sliding along +x: Coulomb friction mu |F_n| against the motion (regularised below 1 mm/s)
    slip = 0.05 / np.hypot(0.05, params.friction_velocity_m_per_s)
    assert sliding[0] == pytest.approx(-0.2 * abs(static) * slip)
    assert sliding[2] == pytest.approx(static)


@pytest.mark.parametrize("requery_m", [2e-3, 0.0])   # 0: a query at every evaluation
def test_curved_surface_follows_the_exact_distance_within_tolerance(requery_m):
    sphere = trimesh.creation.icosphere(subdivisions=5, radius=0.08)
    contact = TissueContact(sphere.vertices, sphere.faces, PROBE, ContactParams(requery_distance_m=requery_m))
    exact = trimesh.proximity.ProximityQuery(sphere)
    for x in np.linspace(0.0, 0.02, 41):  # slide under the sphere's bottom, 0.5 mm per step
        T = se3.make(None, [x, 0.0, -0.08 + 0.004])
        state = contact.evaluate(T)
        points = se3.apply(T, contact.face_points_m)
        depth = np.maximum(exact.signed_distance(points), 0.0)  # trimesh: positive inside
        assert np.abs(state.penetration_m.ravel() - depth).max() < 1e-4  # 0.1 mm on 2.5 mm facets
    if requery_m > 0:
        assert 3 < contact.queries < 20  # the nearest points were re-queried only when needed


def test_away_from_the_skin_the_wrench_is_zero_without_queries():
    sphere = trimesh.creation.icosphere(subdivisions=5, radius=0.08)
    contact = TissueContact(sphere.vertices, sphere.faces, PROBE, ContactParams(requery_distance_m=2e-3))
    exact = trimesh.proximity.ProximityQuery(sphere)
    assert contact.evaluate(se3.make(None, [0.0, 0.0, -0.15])).normal_force_n == 0.0
    assert contact.queries == 0  # outside the skin's bounding box: nothing to ask
    # approach the sphere's bottom from 60 mm, drifting sideways 0.4 mm per step (20 mm in all): the
    # tangent planes alone would need a query every 2 mm of drift
    forces, clear = [], []
    for k, z in enumerate(np.linspace(-0.14, -0.077, 51)):
        T = se3.make(None, [0.01 + 0.0004 * k, 0.0, z])
        state = contact.evaluate(T)
        points = se3.apply(T, contact.face_points_m)
        clear.append(exact.signed_distance(points).max() < 0.0)  # trimesh: positive inside
        if clear[-1]:
            assert state.normal_force_n == 0.0 and state.penetration_m.max() == 0.0
        forces.append(state.normal_force_n)
    assert sum(clear) > 40 and forces[-1] > 0.1  # it did reach the skin
    assert contact.queries <= 6


def test_flange_sensor_moves_the_moment_to_the_flange():
    state_force = np.array([1.0, 0.0, -5.0])
    model = RobotModel()
    base_T_flange = model.base_T_flange(HOME_Q)
    base_T_probe = model.base_T_probe(HOME_Q)
    from acquisition.contact import ContactState
    state = ContactState(np.zeros((PROBE.columns, 3)), state_force, np.zeros(3))
    w = flange_wrench(base_T_flange, np.eye(4), base_T_probe, state)
    R = base_T_flange[:3, :3]
    assert np.allclose(R @ w[:3], state_force)
    lever = base_T_probe[:3, 3] - base_T_flange[:3, 3]
    assert np.allclose(R @ w[3:], np.cross(lever, state_force))
    assert np.linalg.norm(lever) == pytest.approx(0.2)


def press(params, contact_params, seconds, move=None):
    """The robot at home presses into a slab whose skin is 10 mm above the probe; the reference is 15 mm
    inside the skin. ``move`` = (start_s, duration_s, distance_m) moves the slab down towards the probe."""
    model = RobotModel()
    home = model.base_T_probe(HOME_Q)
    skin_z = home[2, 3] + 0.010
    base_T_phantom = se3.make(None, [home[0, 3], home[1, 3], skin_z])
    box = slab()
    scene = Scene(SceneParams(), box.vertices, box.faces, base_T_phantom)
    contact = TissueContact(box.vertices, box.faces, PROBE, contact_params)
    robot = MujocoRobot(scene, params.control_period_s, contact)
    controller = SaipController(model, params)
    controller.reset(robot.read().q)
    desired = home.copy()
    desired[2, 3] = skin_z + 0.015
    forces, sensor, states = [], [], []
    for k in range(int(round(seconds / params.control_period_s))):
        m = robot.read()
        if move is not None:
            start, duration, distance = move
            s = np.clip((m.time_s - start) / duration, 0.0, 1.0)
            scene.set_tissue_pose(se3.make(None, base_T_phantom[:3, 3] - [0, 0, distance * s]))
        robot.command(controller.step(m.q, desired, m.time_s))
        forces.append(robot.contact.normal_force_n)
        sensor.append(robot.flange_force_torque())
        states.append(controller.state)
    return np.array(forces), np.array(sensor), robot, states


def test_fixed_commanded_indentation_gives_the_predicted_force():
    params, contact_params = SaipParams(), ContactParams()
    forces, sensor, robot, _ = press(params, contact_params, 3.0)
    indentation = scanline_indentation(robot.contact).mean()
    # the tissue model's force for the indentation reached ...
    assert forces[-1] == pytest.approx(flat_punch_force(indentation, FACE_AREA, contact_params), rel=1e-3)
    # ... and the indentation the series springs predict (spring Kt, tissue 2 a E*), 15 mm commanded
    k_tissue = flat_punch_force(1.0, FACE_AREA, contact_params)
    kt = params.translational_stiffness_n_per_m[2]
    assert indentation == pytest.approx(kt * 0.015 / (kt + k_tissue), rel=0.01)
    # the flange sensor reads the same load: along the probe axis, pushing the probe back down
    assert -sensor[-1][2] == pytest.approx(forces[-1], rel=1e-3)
    assert np.ptp(forces[-40:]) < 0.01 * forces[-1]  # settled


def test_patient_movement_into_the_probe_keeps_the_force_bounded_by_the_energy_limit():
    contact_params = ContactParams(elastic_modulus_pa=60e3)  # a stiff phantom: 1.7 kN/m under the face
    limited = SaipParams(max_energy_j=0.05)
    bound = np.sqrt(2 * limited.translational_stiffness_n_per_m[2] * limited.max_energy_j)  # 10 N
    k_tissue = flat_punch_force(1.0, FACE_AREA, contact_params)
    move = (1.5, 0.1, 0.010)  # 10 mm towards the probe in 0.1 s
    forces, _, _, states = press(limited, contact_params, 3.0, move)
    free, _, _, _ = press(SaipParams(energy_limit=False), contact_params, 3.0, move)
    during, after = slice(300, 340), slice(340, None)  # control steps of 5 ms
    assert forces[:300].max() > 0.5 * bound  # it was pressing before the movement
    # while the tissue moves in, the arm's inertia lets the force rise, but by less than a rigid robot's
    # (the tissue's stiffness times the movement)
    assert forces[during].max() < forces[299] + k_tissue * 0.010
    # afterwards the energy limit holds the force below sqrt(2 Kt Emax)
    assert forces[after].max() <= bound * 1.02
    assert min(s.energy_scale for s in states[300:]) < 0.1
    assert free[-1] > 1.4 * bound  # without the limit the probe keeps pressing much harder


def test_the_compiled_physics_loop_steps_as_mujocos_python_calls_do():
    # two copies of the pressing scene: one run by MujocoRobot (ContactStepper: mj_objectVelocity, mj_step and
    # mj_applyFT called from compiled code), one stepped here through MuJoCo's Python bindings
    model = RobotModel()
    home = model.base_T_probe(HOME_Q)
    base_T_phantom = se3.make(None, [home[0, 3], home[1, 3], home[2, 3] - 0.002])   # the face 2 mm inside
    box = slab()
    scenes = [Scene(SceneParams(), box.vertices, box.faces, base_T_phantom) for _ in range(2)]
    contacts = [TissueContact(box.vertices, box.faces, PROBE) for _ in range(2)]
    for scene in scenes:
        scene.reset(HOME_Q)
    robot = MujocoRobot(scenes[0], 0.005, contacts[0])
    m, d = scenes[1].model, scenes[1].data
    body = scenes[1].probe_body
    velocity = np.zeros(6)
    R, p = np.ascontiguousarray(base_T_phantom[:3, :3]), np.ascontiguousarray(base_T_phantom[:3, 3])
    rng = np.random.default_rng(3)
    forces = []
    for _ in range(40):
        tau = model.dynamics(d.qpos, np.zeros(7)).gravity + rng.normal(0.0, 2.0, 7)   # holding, jittered
        robot.command(tau)
        d.ctrl[:] = tau
        for _ in range(5):
            mujoco.mj_objectVelocity(m, d, mujoco.mjtObj.mjOBJ_BODY, body, velocity, 0)
            d.xfrc_applied[body] = contacts[1].wrench_in_base(d.xmat[body].reshape(3, 3), d.xpos[body],
                                                              velocity[:3], velocity[3:], R, p)
            mujoco.mj_step(m, d)
        assert np.array_equal(scenes[0].data.qpos, d.qpos) and np.array_equal(scenes[0].data.qvel, d.qvel)
        tau_ext = np.zeros(7)
        mujoco.mj_applyFT(m, d, d.xfrc_applied[body][:3], d.xfrc_applied[body][3:], d.xpos[body], body, tau_ext)
        assert np.array_equal(robot.read().tau_ext, tau_ext)
        assert np.array_equal(robot.contact.penetration_m, contacts[1].last_state().penetration_m)
        forces.append(robot.contact.normal_force_n)
    assert max(forces) > 0.5 and scenes[0].data.time == pytest.approx(0.2)
    assert contacts[0].queries == contacts[1].queries > 0
