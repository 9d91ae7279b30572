"""One simulated robot for a scan: the MuJoCo scene behind the FRI-like interface, the SAIP controller
and the pinocchio model, assembled from the run config.

The closed loop uses it in two ways, kept apart:

- as a real system would: :attr:`fri` (read joints, command torques for one period), :attr:`controller`
  (measurements in, torques out) and :attr:`model` (forward kinematics of the measured joints: the
  tracked probe pose);
- as the simulation's truth, which only the simulated scanner and the faults use: the true probe pose,
  the contact (per-line indentation for the ultrasound simulator, the flange force/torque sensor) and
  the tissue's pose (a patient movement moves it).
"""

from __future__ import annotations

import numpy as np

from acquisition.contact import ContactParams, TissueContact, scanline_indentation
from acquisition.fri import MujocoRobot
from acquisition.probe import ProbeParams
from acquisition.robot_model import HOME_Q, RobotModel
from acquisition.saip import SaipController, SaipParams
from acquisition.scene import Scene, SceneParams
from acquisition.tissue import TissueModel

# Control-rate fields of scan.h5 (name -> shape of one row); see :meth:`RobotSession.control_row`.
CONTROL_FIELDS = {"time": (), "q": (7,), "dq": (7,), "tau": (7,), "tau_measured": (7,), "tau_ext": (7,),
                  "kinetic_energy_j": (), "spring_energy_j": (), "total_energy_j": (), "motion_power_w": (),
                  "controller_power_w": (), "lambda": (), "beta": (), "tank_energy_j": (7,),
                  "base_T_desired": (4, 4)}


class RobotSession:
    """The robot, its controller and model for one scan of ``tissue`` placed at ``base_T_phantom`` (true).

    Parameters
    ----------
    tissue : the tissue model (its skin surface is what the probe touches).
    base_T_phantom : the true tissue pose (4, 4).
    probe : probe geometry (the face the contact samples).
    saip, contact, scene : robot-side parameters (defaults if None).
    """

    def __init__(self, tissue: TissueModel, base_T_phantom: np.ndarray, probe: ProbeParams,
                 saip: SaipParams | None = None, contact: ContactParams | None = None,
                 scene: SceneParams | None = None):
        saip = saip or SaipParams()
        self.model = RobotModel()
        self.scene = Scene(scene or SceneParams(), tissue.surface_vertices_m, tissue.surface_faces, base_T_phantom,
                           robot_gravity_compensation=not saip.compensate_gravity)
        self.contact_model = TissueContact(tissue.surface_vertices_m, tissue.surface_faces, probe,
                                           contact or ContactParams())
        self.fri = MujocoRobot(self.scene, saip.control_period_s, self.contact_model)
        self.controller = SaipController(self.model, saip)
        self.q_home = HOME_Q.copy()
        self.columns = probe.columns

    @property
    def control_period_s(self) -> float:
        return self.fri.period_s

    def reset(self, q: np.ndarray) -> None:
        """Robot at rest at ``q`` (rad), controller and tanks reset."""
        self.scene.reset(q)
        self.controller.reset(q)

    def forward_kinematics(self, q: np.ndarray) -> np.ndarray:
        """base_T_probe (4, 4) of joint positions q: what the robot reports as the probe pose."""
        return self.model.base_T_probe(q)

    def control_row(self, measurement, base_T_desired: np.ndarray) -> dict:
        """The control-rate log row of the last controller step (keys of :data:`CONTROL_FIELDS`)."""
        s = self.controller.state
        return {"time": measurement.time_s, "q": measurement.q, "dq": s.velocity, "tau": s.torque_nm,
                "tau_measured": measurement.tau_measured, "tau_ext": measurement.tau_ext,
                "kinetic_energy_j": s.kinetic_energy_j, "spring_energy_j": s.spring_energy_j,
                "total_energy_j": s.total_energy_j, "motion_power_w": s.motion_power_w,
                "controller_power_w": s.controller_power_w, "lambda": s.energy_scale, "beta": s.damping_scale,
                "tank_energy_j": s.tank_energy_j, "base_T_desired": base_T_desired}

    # --- simulation truth (the scanner simulator and fault injection only) ---

    def true_probe_pose(self) -> np.ndarray:
        return self.scene.base_T_probe()

    def true_base_T_phantom(self) -> np.ndarray:
        return self.scene.base_T_phantom

    def move_tissue(self, base_T_phantom: np.ndarray) -> None:
        """A patient movement: the tissue jumps to ``base_T_phantom``."""
        self.scene.set_tissue_pose(base_T_phantom)

    def contact_indentation(self) -> np.ndarray:
        """Contact-model indentation per scan line at the last physics step, m (columns,), >= 0."""
        state = self.fri.contact
        return scanline_indentation(state) if state is not None else np.zeros(self.columns)

    def contact_force_n(self) -> float:
        state = self.fri.contact
        return state.normal_force_n if state is not None else 0.0

    def flange_wrench(self) -> np.ndarray:
        """Flange force/torque sensor reading (f, m), (6,)."""
        return self.fri.flange_force_torque()
