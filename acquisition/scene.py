"""The MuJoCo scene: a prone-patient bed with a hole, the LBR Med 7 underneath, the tissue above.

The robot comes from the same URDF pinocchio loads (``data/robot/lbr_med7_r800.urdf``); this module adds,
at load time, the floor, the bed (four slabs around the hole), one torque motor per joint and a mocap body
carrying the tissue surface at its true pose ``base_T_phantom`` (ground truth: only the simulation and
contact read it). The robot base frame is the world frame. MuJoCo contacts are off: probe-tissue contact
is computed by :mod:`acquisition.contact` and applied as an external wrench.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np
from scipy.spatial.transform import Rotation

from acquisition.robot_model import HOME_Q, JOINT_NAMES, URDF_PATH, rotor_inertias
from pipeline import se3
from pipeline.params import param


@dataclass(frozen=True)
class SceneParams:
    """Bed, hole and physics step. Defaults: the bed's top 0.85 m above the robot base, so that its lower
    face (0.80 m) is the plane where the default placement (:class:`acquisition.placement.PlacementParams`)
    attaches the tissue; the hole 0.60 m in front of the base, where the home configuration holds the
    probe pointing up into the hole. A tissue attached at another height wants ``bed_top_m`` = that
    height + ``bed_thickness_m``."""

    physics_dt_s: float = param(0.001, lo=1e-4, hi=0.002,
                                doc="MuJoCo time step, s (1 kHz; the FRI period is a whole multiple)")
    bed_top_m: float = param(0.85, lo=0.5, hi=1.5, doc="height of the bed surface above the base, m")
    bed_thickness_m: float = param(0.05, lo=0.01, hi=0.3, doc="bed slab thickness, m")
    bed_length_m: float = param(2.0, lo=0.5, hi=3.0, doc="bed length along base x, m")
    bed_width_m: float = param(0.7, lo=0.3, hi=1.5, doc="bed width along base y, m")
    hole_center_xy_m: tuple[float, float] = param((0.60, 0.0), lo=-1.5, hi=1.5,
                                                  doc="centre of the breast hole in base x, y, m")
    hole_size_m: float = param(0.22, lo=0.05, hi=0.5, doc="side of the square breast hole, m")

    def validate(self) -> None:
        if self.hole_size_m >= min(self.bed_length_m, self.bed_width_m):
            raise ValueError(f"hole_size_m = {self.hole_size_m} must be smaller than the bed "
                             f"({self.bed_length_m} x {self.bed_width_m} m)")


def _quat_wxyz(R: np.ndarray) -> np.ndarray:
    x, y, z, w = Rotation.from_matrix(R).as_quat()
    return np.array([w, x, y, z])


def bed_slabs(params: SceneParams) -> list[tuple[np.ndarray, np.ndarray]]:
    """The bed as four boxes around the square hole: (centre (3,), full size (3,)) in the base frame, m."""
    cx, cy = params.hole_center_xy_m
    z = params.bed_top_m - params.bed_thickness_m / 2
    half_l, half_w, h = params.bed_length_m / 2, params.bed_width_m / 2, params.hole_size_m / 2
    x0, x1, y0, y1 = cx - half_l, cx + half_l, cy - half_w, cy + half_w
    ranges = [((x0, cx - h), (y0, y1)), ((cx + h, x1), (y0, y1)),   # in front of / behind the hole
              ((cx - h, cx + h), (y0, cy - h)), ((cx - h, cx + h), (cy + h, y1))]   # left / right of it
    return [(np.array([(xa + xb) / 2, (ya + yb) / 2, z]), np.array([xb - xa, yb - ya, params.bed_thickness_m]))
            for (xa, xb), (ya, yb) in ranges]


def has_passive_forces(model: mujoco.MjModel) -> bool:
    """Whether MuJoCo's passive forces (``mj_passive``: joint springs and dampers, tendons, flexes, body
    gravity compensation, fluid drag) can be non-zero in ``model``."""
    return bool(model.jnt_stiffness.any() or model.dof_damping.any() or model.ntendon or model.nflex
                or model.body_gravcomp.any() or model.opt.viscosity or model.opt.density or model.nplugin)


class Scene:
    """MuJoCo model and data of the robot, bed and tissue.

    Parameters
    ----------
    params : bed, hole and physics step.
    tissue_vertices_m, tissue_faces : the tissue skin surface (V, 3) / (F, 3) in the phantom frame, or
        None for a scene without tissue (free-space tests).
    base_T_phantom : true tissue pose (4, 4).
    robot_gravity_compensation : True simulates a robot whose own controller compensates gravity (the
        real KUKA in FRI torque mode); False leaves it to the commanded torques (rbus's SAIP default).
    """

    def __init__(self, params: SceneParams = SceneParams(), tissue_vertices_m: np.ndarray | None = None,
                 tissue_faces: np.ndarray | None = None, base_T_phantom: np.ndarray = np.eye(4),
                 robot_gravity_compensation: bool = False):
        self.params = params
        spec = mujoco.MjSpec.from_file(str(URDF_PATH))
        # keep the geoms without collisions (MuJoCo's URDF import discards them): the floor, bed and tissue
        # added below are what the model shows in MuJoCo's viewer; they do not change the dynamics
        spec.compiler.discardvisual = False
        spec.option.timestep = params.physics_dt_s
        spec.option.disableflags |= mujoco.mjtDisableBit.mjDSBL_CONTACT
        armature = rotor_inertias()
        for name, value in zip(JOINT_NAMES, armature):
            joint = spec.joint(name)
            joint.armature = value
            effort = float(joint.actfrcrange[1])  # the URDF effort limit, N m
            spec.add_actuator(name=f"motor_{name}", target=name, trntype=mujoco.mjtTrn.mjTRN_JOINT,
                              ctrllimited=True, ctrlrange=[-effort, effort])
        if robot_gravity_compensation:
            for body in spec.bodies:
                if body.name.startswith(("link_", "flange", "probe")):
                    body.gravcomp = 1.0
        self._add_environment(spec)
        tissue = spec.worldbody.add_body(name="tissue", mocap=True)
        if tissue_vertices_m is not None:
            spec.add_mesh(name="tissue_surface", uservert=np.asarray(tissue_vertices_m, float).ravel(),
                          userface=np.asarray(tissue_faces, np.int32).ravel(),
                          inertia=mujoco.mjtMeshInertia.mjMESH_INERTIA_SHELL)
            tissue.add_geom(type=mujoco.mjtGeom.mjGEOM_MESH, meshname="tissue_surface", contype=0,
                            conaffinity=0, rgba=[0.95, 0.75, 0.7, 0.6])
        self.model = spec.compile()
        if not has_passive_forces(self.model):
            # mj_passive would add only zeros: skip it (0.18 us of a 9.3 us physics step; the same bits)
            self.model.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_SPRING | mujoco.mjtDisableBit.mjDSBL_DAMPER
        self.data = mujoco.MjData(self.model)
        self.probe_body = self.model.body("probe").id
        self.flange_body = self.model.body("flange").id
        self._tissue_mocap = self.model.body("tissue").mocapid[0]
        self.set_tissue_pose(base_T_phantom)
        self.reset(HOME_Q)

    def _add_environment(self, spec: mujoco.MjSpec) -> None:
        p = self.params
        world = spec.worldbody
        world.add_geom(name="floor", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[2, 2, 0.01], contype=0,
                       conaffinity=0, rgba=[0.8, 0.8, 0.8, 1])
        for i, (centre, size) in enumerate(bed_slabs(p)):
            world.add_geom(name=f"bed_{i}", type=mujoco.mjtGeom.mjGEOM_BOX, size=size / 2, pos=centre,
                           contype=0, conaffinity=0, rgba=[0.3, 0.45, 0.6, 1])

    def reset(self, q: np.ndarray) -> None:
        """Put the robot at rest at configuration q (rad)."""
        self.data.qpos[:] = q
        self.data.qvel[:] = 0.0
        self.data.ctrl[:] = 0.0
        self.data.qfrc_applied[:] = 0.0
        mujoco.mj_forward(self.model, self.data)

    def set_tissue_pose(self, base_T_phantom: np.ndarray) -> None:
        """Move the tissue (mocap body) to ``base_T_phantom`` (4, 4); e.g. a patient movement."""
        T = se3.check_rigid(base_T_phantom, "base_T_phantom")
        self.data.mocap_pos[self._tissue_mocap] = T[:3, 3]
        self.data.mocap_quat[self._tissue_mocap] = _quat_wxyz(T[:3, :3])
        self._base_T_phantom = T.copy()

    @property
    def base_T_phantom(self) -> np.ndarray:
        """True tissue pose (4, 4); a new array after every :meth:`set_tissue_pose` (so a user may keep what it
        derives from it while the array stays the same object)."""
        return self._base_T_phantom

    def body_pose(self, body: int) -> np.ndarray:
        """base_T_body (4, 4) of a MuJoCo body id at the current state."""
        T = np.eye(4)
        T[:3, :3] = self.data.xmat[body].reshape(3, 3)
        T[:3, 3] = self.data.xpos[body]
        return T

    def base_T_probe(self) -> np.ndarray:
        """True probe pose (4, 4)."""
        return self.body_pose(self.probe_body)
