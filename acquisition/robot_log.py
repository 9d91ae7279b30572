"""Rerun logging of the robot: link poses and geometry under ``world/robot/...``, and the SAIP controller's
control-rate time series under ``plots/...``.

- :func:`log_robot_geometry` (static): a cylinder per link in its own frame, the probe holder box.
- :func:`log_robot_pose`: every link frame and the probe frame as a transform in the base frame.
- :func:`log_control_state`: T, lambda V, E_tot, P_m, P_c, lambda, beta, each tank's energy, commanded and
  measured joint torques (and the external-torque estimate), at the controller's time stamp.
"""

from __future__ import annotations

import numpy as np
import rerun as rr

from acquisition.fri import JointMeasurement
from acquisition.robot_model import JOINT_NAMES, LINK_NAMES, RobotModel
from acquisition.saip import SaipState

# Link shapes in each link's frame: (radius, length along z) of a cylinder starting at the frame origin,
# matching the collision cylinders of the URDF; the probe holder is a box.
_LINK_CYLINDERS = {"link_0": (0.09, 0.1475), "link_1": (0.07, 0.1925), "link_2": (0.07, 0.2075),
                   "link_3": (0.065, 0.1925), "link_4": (0.065, 0.2075), "link_5": (0.06, 0.1925),
                   "link_6": (0.06, 0.091), "link_7": (0.045, 0.035)}
_ORANGE, _GREY = (255, 120, 0), (190, 190, 190)


def log_robot_geometry(rec: rr.RecordingStream) -> None:
    """Static link shapes, each under its link's entity (moved by :func:`log_robot_pose`)."""
    for i, (name, (radius, length)) in enumerate(_LINK_CYLINDERS.items()):
        rec.log(f"world/robot/{name}/shape", rr.Cylinders3D(lengths=[length], radii=[radius],
                                                             centers=[[0, 0, length / 2]],
                                                             colors=[_ORANGE if i % 2 else _GREY]), static=True)
    rec.log("world/robot/probe_holder/shape", rr.Boxes3D(half_sizes=[[0.0225, 0.0075, 0.1]], centers=[[0, 0, 0.1]],
                                                         colors=[[60, 60, 60]]), static=True)


def log_robot_pose(rec: rr.RecordingStream, model: RobotModel, q: np.ndarray) -> None:
    """Link frames (``world/robot/<link>``) and the probe frame (``world/robot/probe``) at configuration q."""
    for name, T in zip(LINK_NAMES, model.base_T_links(q)):
        rec.log(f"world/robot/{name}", rr.Transform3D(translation=T[:3, 3], mat3x3=T[:3, :3]))
    T = model.base_T_probe(q)
    rec.log("world/robot/probe", rr.Transform3D(translation=T[:3, 3], mat3x3=T[:3, :3]),
            rr.TransformAxes3D(axis_length=0.03))


def log_control_state(rec: rr.RecordingStream, state: SaipState, measurement: JointMeasurement) -> None:
    """One control period's quantities as scalars at ``time`` = the controller's time stamp (s)."""
    rec.set_time("time", duration=state.time_s)
    for path, value in (("plots/energy/kinetic_T_j", state.kinetic_energy_j),
                        ("plots/energy/spring_lambda_V_j", state.spring_energy_j),
                        ("plots/energy/total_E_tot_j", state.total_energy_j),
                        ("plots/power/motion_P_m_w", state.motion_power_w),
                        ("plots/power/controller_P_c_w", state.controller_power_w),
                        ("plots/saip/lambda", state.energy_scale), ("plots/saip/beta", state.damping_scale)):
        rec.log(path, rr.Scalars(float(value)))
    for n, name in enumerate(JOINT_NAMES):
        rec.log(f"plots/tanks/{name}_j", rr.Scalars(float(state.tank_energy_j[n])))
        rec.log(f"plots/torque/commanded/{name}_nm", rr.Scalars(float(state.torque_nm[n])))
        rec.log(f"plots/torque/measured/{name}_nm", rr.Scalars(float(measurement.tau_measured[n])))
        rec.log(f"plots/torque/external/{name}_nm", rr.Scalars(float(measurement.tau_ext[n])))
