"""Robot logging: link poses and the control-rate series land in the recording under the agreed paths."""

import subprocess

import numpy as np
import rerun as rr

from acquisition.fri import MujocoRobot
from acquisition.robot_log import log_control_state, log_robot_geometry, log_robot_pose
from acquisition.robot_model import JOINT_NAMES, LINK_NAMES, RobotModel
from acquisition.saip import SaipController
from acquisition.scene import Scene
from pipeline.recording import rerun_cli


def test_robot_and_controller_series_are_logged(tmp_path):
    model = RobotModel()
    robot = MujocoRobot(Scene(), 0.005)
    controller = SaipController(model)
    controller.reset(robot.read().q)
    target = model.base_T_probe(robot.read().q)
    target[0, 3] += 0.02
    path = tmp_path / "robot.rrd"
    rec = rr.RecordingStream("rbus-test")
    rec.save(path)
    log_robot_geometry(rec)
    for _ in range(20):
        m = robot.read()
        robot.command(controller.step(m.q, target, m.time_s))
        log_control_state(rec, controller.state, m)
        log_robot_pose(rec, model, m.q)
    rec.flush()
    rec.disconnect()
    printed = subprocess.run([rerun_cli(), "rrd", "print", str(path)], capture_output=True, text=True,
                             check=True).stdout
    expected = [f"/world/robot/{name}" for name in LINK_NAMES] + ["/world/robot/probe", "/world/robot/link_3/shape"]
    expected += [f"/plots/energy/{k}" for k in ("kinetic_T_j", "spring_lambda_V_j", "total_E_tot_j")]
    expected += ["/plots/power/motion_P_m_w", "/plots/power/controller_P_c_w", "/plots/saip/lambda",
                 "/plots/saip/beta"]
    expected += [f"/plots/{kind}/{n}" for n in JOINT_NAMES
                 for kind in ("tanks", "torque/commanded", "torque/measured", "torque/external")]
    missing = [e for e in expected if e not in printed]
    assert not missing
    assert np.all(controller.state.tank_energy_j >= 0)
