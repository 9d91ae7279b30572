"""The KUKA LBR Med 7 R800 rigid-body model (pinocchio) from the one robot description in ``data/robot``.

:class:`RobotModel` answers what the controller needs per cycle in one pass: mass matrix ``M(q)``,
Coriolis/centrifugal torques ``C(q, dq) dq``, gravity torques ``g(q)``, the probe pose ``base_T_probe``,
the probe Jacobian (body frame) and the kinetic energy. MuJoCo loads the same URDF
(:mod:`acquisition.scene`), and ``tests/test_robot_model.py`` checks that both agree.

Frames: ``base`` (the robot base, = world), ``flange`` (the media flange), ``probe`` (centre of the
transducer face, z along the beam). Joint order A1..A7; angles in rad, torques in N m.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

import numba
import numpy as np
import pinocchio as pin

URDF_PATH = Path(__file__).resolve().parent.parent / "data" / "robot" / "lbr_med7_r800.urdf"
JOINT_NAMES = ("A1", "A2", "A3", "A4", "A5", "A6", "A7")
LINK_NAMES = ("link_0", "link_1", "link_2", "link_3", "link_4", "link_5", "link_6", "link_7", "probe_holder")

# Home configuration (rad): the probe under the bed hole at base (0.60, 0.00, 0.85) m pointing straight
# up (probe z = base z within 0.005 deg), every joint at most 64 % of its range from zero (found by a
# margin-maximising inverse kinematics search; see tests/test_robot_model.py for the checks).
HOME_Q = np.array([0.6909, 1.3387, 1.3828, 1.3379, 1.3829, 1.3387, -1.0771])


def rotor_inertias(urdf_path: Path = URDF_PATH) -> np.ndarray:
    """Reflected rotor inertia (kg m^2) of joints A1..A7 from the ``<rotor_inertia>`` tags of the URDF."""
    root = ET.parse(urdf_path).getroot()
    values = {}
    for joint in root.iter("joint"):
        tag = joint.find("rotor_inertia")
        if tag is not None:
            values[joint.get("name")] = float(tag.get("value"))
    missing = [n for n in JOINT_NAMES if n not in values]
    if missing:
        raise ValueError(f"{urdf_path}: joints {missing} have no <rotor_inertia value=...>; add one per joint")
    return np.array([values[n] for n in JOINT_NAMES])


@numba.njit(cache=True)
def _joint_space_terms(M_upper, nle, Ag, gravity_field, dq):
    """From pinocchio's upper triangle of M (n, n), nonlinear effects (n,), centroidal map Ag (6, n),
    the gravity field (3,) and dq (n,): the full M, C(q, dq) dq, g(q) = -Ag_linear^T g0 (as
    ``computeAllTerms`` forms it) and the kinetic energy 1/2 dq^T M dq."""
    n = dq.shape[0]
    M = np.empty((n, n))
    for i in range(n):
        for j in range(i, n):
            M[i, j] = M[j, i] = M_upper[i, j]
    gravity = np.empty(n)
    for j in range(n):
        gravity[j] = -(Ag[0, j] * gravity_field[0] + Ag[1, j] * gravity_field[1] + Ag[2, j] * gravity_field[2])
    kinetic = 0.0
    for i in range(n):
        row = 0.0
        for j in range(n):
            row += M[i, j] * dq[j]
        kinetic += dq[i] * row
    return M, nle - gravity, gravity, 0.5 * kinetic


@dataclass(frozen=True)
class Dynamics:
    """The model evaluated at one (q, dq).

    M : (7, 7) joint-space inertia (with rotor inertia), kg m^2.
    coriolis : (7,) C(q, dq) dq, N m.
    gravity : (7,) g(q), the torque that holds the arm still, N m.
    base_T_probe : (4, 4) probe pose.
    jacobian : (6, 7) probe body Jacobian, rows (v, w) in the probe frame: twist = J dq.
    kinetic_energy : 1/2 dq^T M dq, J.
    """

    M: np.ndarray
    coriolis: np.ndarray
    gravity: np.ndarray
    base_T_probe: np.ndarray
    jacobian: np.ndarray
    kinetic_energy: float


class RobotModel:
    """pinocchio model of the arm, its end effector and probe, loaded from ``urdf_path``."""

    def __init__(self, urdf_path: str | Path = URDF_PATH):
        self.urdf_path = Path(urdf_path)
        if not self.urdf_path.is_file():
            raise FileNotFoundError(f"robot description {self.urdf_path} not found; it ships in data/robot/")
        self.model = pin.buildModelFromUrdf(str(self.urdf_path))
        if self.model.nq != len(JOINT_NAMES):
            raise ValueError(f"{self.urdf_path}: expected {len(JOINT_NAMES)} joints, found {self.model.nq}")
        self.model.armature[:] = rotor_inertias(self.urdf_path)
        self.data = self.model.createData()
        self.probe_frame = self.model.getFrameId("probe")
        self.flange_frame = self.model.getFrameId("flange")
        self._zero = np.zeros(self.model.nv)
        self._gravity = self.model.gravity.linear.copy()
        self._link_frames = [self.model.getFrameId(n) for n in LINK_NAMES]
        self.q_min = self.model.lowerPositionLimit.copy()
        self.q_max = self.model.upperPositionLimit.copy()
        self.dq_max = self.model.velocityLimit.copy()
        self.tau_max = self.model.effortLimit.copy()
        self.flange_T_probe = self.frame_pose(np.zeros(7), self.flange_frame, self.probe_frame)

    def frame_pose(self, q: np.ndarray, reference: int, frame: int) -> np.ndarray:
        """reference_T_frame (4, 4) between two pinocchio frames at configuration q."""
        pin.framesForwardKinematics(self.model, self.data, np.asarray(q, float))
        ref = self.data.oMf[reference]
        return (ref.inverse() * self.data.oMf[frame]).homogeneous

    def dynamics(self, q: np.ndarray, dq: np.ndarray) -> Dynamics:
        """Everything the controller needs at (q, dq) (rad, rad/s): the composite-rigid-body pass (world
        convention) gives M, the joint Jacobians and the centroidal map Ag, RNEA the nonlinear effects: M,
        C dq and g bit for bit what ``computeAllTerms`` gives, without its centroidal momentum, its derivative
        and the centre of mass, which the controller does not use."""
        m, d = self.model, self.data
        q = np.asarray(q, float)
        dq = np.asarray(dq, float)
        pin.crba(m, d, q, pin.Convention.WORLD)      # M (upper triangle), joint Jacobians, Ag
        nle = pin.rnea(m, d, q, dq, self._zero)      # C(q, dq) dq + g(q)
        pin.updateFramePlacement(m, d, self.probe_frame)
        M, coriolis, gravity, kinetic_energy = _joint_space_terms(d.M, nle, d.Ag, self._gravity, dq)
        return Dynamics(M=M, coriolis=coriolis, gravity=gravity, base_T_probe=d.oMf[self.probe_frame].homogeneous,
                        jacobian=pin.getFrameJacobian(m, d, self.probe_frame, pin.LOCAL),
                        kinetic_energy=kinetic_energy)

    def base_T_probe(self, q: np.ndarray) -> np.ndarray:
        """Probe pose (4, 4) at configuration q."""
        return self.frame_pose(q, 0, self.probe_frame)

    def base_T_flange(self, q: np.ndarray) -> np.ndarray:
        """Flange pose (4, 4) at configuration q."""
        return self.frame_pose(q, 0, self.flange_frame)

    def base_T_links(self, q: np.ndarray) -> np.ndarray:
        """Poses of ``LINK_NAMES`` (link_0 .. link_7, probe_holder) at q, shape (9, 4, 4)."""
        pin.framesForwardKinematics(self.model, self.data, np.asarray(q, float))
        return np.stack([self.data.oMf[f].homogeneous for f in self._link_frames])

    def check_configuration(self, q: np.ndarray) -> np.ndarray:
        """Return q (7,) as float if it is finite and within the position limits, else raise ValueError."""
        q = np.asarray(q, float)
        if q.shape != (7,) or not np.isfinite(q).all():
            raise ValueError(f"joint configuration must be 7 finite angles in rad, got {q!r}")
        bad = np.flatnonzero((q < self.q_min) | (q > self.q_max))
        if bad.size:
            n = int(bad[0])
            raise ValueError(f"joint {JOINT_NAMES[n]} = {np.degrees(q[n]):.1f} deg is outside its limits "
                             f"+-{np.degrees(self.q_max[n]):.0f} deg; choose a configuration inside them")
        return q
