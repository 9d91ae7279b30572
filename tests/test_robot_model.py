"""The robot description: pinocchio and MuJoCo agree on it, and it says what the data sheet says."""

import mujoco
import numpy as np
import pinocchio as pin
import pytest

from acquisition.robot_model import HOME_Q, LINK_NAMES, URDF_PATH, RobotModel
from acquisition.scene import Scene, SceneParams


@pytest.fixture(scope="module")
def model():
    return RobotModel()


@pytest.fixture(scope="module")
def scene():
    return Scene(SceneParams())


def test_pinocchio_and_mujoco_agree_at_random_configurations(model, scene):
    m, d = scene.model, scene.data
    rng = np.random.default_rng(4)
    for _ in range(20):
        q = rng.uniform(model.q_min, model.q_max)
        dq = rng.normal(size=7)
        d.qpos[:] = q
        d.qvel[:] = 0.0
        mujoco.mj_forward(m, d)
        dyn = model.dynamics(q, np.zeros(7))
        M = np.zeros((7, 7))
        mujoco.mj_fullM(m, d, M)
        assert np.abs(M - dyn.M).max() <= 1e-6
        assert np.abs(d.qfrc_bias - dyn.gravity).max() <= 1e-6
        for body, pose in (("probe", dyn.base_T_probe), ("flange", model.base_T_flange(q))):
            assert np.abs(scene.body_pose(m.body(body).id) - pose).max() <= 1e-6
        for name, pose in zip(LINK_NAMES, model.base_T_links(q)):
            assert np.abs(scene.body_pose(m.body(name).id) - pose).max() <= 1e-6
        jp, jr = np.zeros((3, 7)), np.zeros((3, 7))
        mujoco.mj_jacBody(m, d, jp, jr, scene.probe_body)
        J_world = pin.computeFrameJacobian(model.model, model.data, q, model.probe_frame, pin.LOCAL_WORLD_ALIGNED)
        assert np.abs(np.vstack([jp, jr]) - J_world).max() <= 1e-6
        # the body Jacobian the controller uses is the same map seen from the probe frame
        R = dyn.base_T_probe[:3, :3]
        assert np.abs(np.vstack([R.T @ jp, R.T @ jr]) - dyn.jacobian).max() <= 1e-6
        d.qvel[:] = dq
        mujoco.mj_forward(m, d)
        dyn = model.dynamics(q, dq)
        assert np.abs(d.qfrc_bias - (dyn.gravity + dyn.coriolis)).max() <= 1e-6
        assert dyn.kinetic_energy == pytest.approx(0.5 * dq @ M @ dq, rel=1e-9)


def test_dynamics_are_pinocchios_compute_all_terms(model):
    data = model.model.createData()
    rng = np.random.default_rng(5)
    for _ in range(50):
        q, dq = rng.uniform(model.q_min, model.q_max), rng.normal(size=7)
        dyn = model.dynamics(q, dq)
        pin.computeAllTerms(model.model, data, q, dq)
        pin.updateFramePlacement(model.model, data, model.probe_frame)
        M = np.triu(data.M) + np.triu(data.M, 1).T
        # the same arithmetic: bit for bit
        assert np.array_equal(dyn.M, M) and np.array_equal(dyn.gravity, data.g)
        assert np.array_equal(dyn.coriolis, data.nle - data.g)
        assert np.array_equal(dyn.base_T_probe, data.oMf[model.probe_frame].homogeneous)
        assert np.array_equal(dyn.jacobian, pin.getFrameJacobian(model.model, data, model.probe_frame, pin.LOCAL))
        assert dyn.kinetic_energy == pytest.approx(0.5 * dq @ M @ dq, rel=1e-12)


def test_description_matches_the_data_sheet(model):
    assert np.allclose(np.degrees(model.q_max), [170, 120, 170, 120, 170, 120, 175], atol=1e-4)
    assert np.allclose(model.q_min, -model.q_max)
    assert np.allclose(np.degrees(model.dq_max), [98, 98, 100, 130, 140, 180, 180], atol=1e-4)
    assert np.allclose(model.tau_max, [176, 176, 110, 110, 110, 40, 40])
    # link offsets 0.34 / 0.40 / 0.40 / 0.126 m: stretched straight up, the flange is at 1.266 m
    assert np.allclose(model.base_T_flange(np.zeros(7))[:3, 3], [0, 0, 1.266], atol=1e-9)
    assert np.allclose(model.flange_T_probe, [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0.2], [0, 0, 0, 1]])
    arm_mass = sum(model.model.inertias[j].mass for j in range(1, 8))
    assert 18.0 < arm_mass + 7.143 < 27.0  # the LBR Med 7 weighs about 25.5 kg, plus the probe holder


def test_home_holds_the_probe_up_in_the_bed_hole(model):
    params = SceneParams()
    T = model.base_T_probe(HOME_Q)
    assert T[:3, 2] @ [0, 0, 1] > np.cos(np.radians(0.01))
    assert np.allclose(T[:2, 3], params.hole_center_xy_m, atol=1e-3)
    lower_face = params.bed_top_m - params.bed_thickness_m
    assert lower_face - 0.2 < T[2, 3] < params.bed_top_m + 1e-3     # under the hole or in it, not above the bed
    assert np.all(np.abs(HOME_Q) < 0.7 * model.q_max)  # well away from the joint limits
    sv = np.linalg.svd(model.dynamics(HOME_Q, np.zeros(7)).jacobian, compute_uv=False)
    assert sv.min() > 0.1  # not near a singularity


def test_configuration_out_of_limits_is_refused(model):
    q = HOME_Q.copy()
    q[3] = np.radians(130)
    with pytest.raises(ValueError, match="A4"):
        model.check_configuration(q)


def test_skipping_the_zero_passive_forces_changes_no_bit():
    """The scene skips mj_passive when it has nothing to add (no springs, dampers, gravity compensation):
    the same states, bit for bit, as with it; a gravity-compensated robot keeps it."""
    skip = mujoco.mjtDisableBit.mjDSBL_SPRING | mujoco.mjtDisableBit.mjDSBL_DAMPER
    assert Scene(robot_gravity_compensation=True).model.opt.disableflags & skip == 0
    states = []
    for keep_passive in (False, True):
        scene = Scene(SceneParams())
        assert scene.model.opt.disableflags & skip == skip
        if keep_passive:
            scene.model.opt.disableflags &= ~skip
        scene.data.ctrl[:] = np.linspace(-20.0, 20.0, 7)
        for _ in range(300):
            mujoco.mj_step(scene.model, scene.data)
        states.append(np.concatenate([scene.data.qpos, scene.data.qvel, scene.data.qacc, scene.data.xpos.ravel()]))
    np.testing.assert_array_equal(states[0].view(np.int64), states[1].view(np.int64))


def test_the_scene_holds_the_bed_and_the_tissue_without_touching_the_robot():
    """The floor, bed slabs and tissue surface are in MuJoCo's model (its URDF import would discard them:
    they have no collisions), and the robot moves with the tissue surface as without it, bit for bit."""
    import trimesh
    sphere = trimesh.creation.icosphere(subdivisions=2, radius=0.05)
    scene = Scene(SceneParams(), sphere.vertices, sphere.faces, np.eye(4))
    names = {scene.model.geom(i).name for i in range(scene.model.ngeom)}
    assert {"floor", "bed_0", "bed_1", "bed_2", "bed_3"} <= names and scene.model.nmesh == 1
    plain = Scene(SceneParams())
    spec = mujoco.MjSpec.from_file(str(URDF_PATH))
    robot_only = spec.compile()   # the URDF alone, as MuJoCo imports it
    assert plain.model.ngeom == robot_only.ngeom + 5
    states = []
    for s in (scene, plain):
        s.data.ctrl[:] = np.linspace(-20.0, 20.0, 7)
        for _ in range(300):
            mujoco.mj_step(s.model, s.data)
        states.append(np.concatenate([s.data.qpos, s.data.qvel, s.data.qacc]))
    np.testing.assert_array_equal(states[0].view(np.int64), states[1].view(np.int64))
