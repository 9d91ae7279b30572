"""A physics step on a bad state (NaN, inf, |x| > 1e10): MuJoCo resets the simulation and carries on, in its
Python bindings and in the compiled physics loop alike; the robot raises SimulationUnstableError instead, and
a scan stops there with every frame written so far readable."""

import mujoco
import numpy as np
import pytest
import trimesh

from acquisition.contact import ContactStepper, SimulationUnstableError, TissueContact
from acquisition.fri import MujocoRobot
from acquisition.robot_model import HOME_Q
from acquisition.scene import Scene
from acquisition.trajectory import Phase
from pipeline.stages.scan import open_scan_file, prepare, scan_to_file
from pipeline.store.scan import read_scan
from tests.planned_phantom import short_scan


@pytest.fixture(autouse=True)
def _mujoco_log_in_tmp(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)   # MuJoCo appends its warnings to MUJOCO_LOG.TXT in the working directory


def _far_tissue() -> TissueContact:
    """A contact model whose tissue (a 1 m cube 5 m away) the probe never comes near."""
    box = trimesh.creation.box(extents=(1.0, 1.0, 1.0))
    box.apply_translation((5.0, 5.0, 5.0))
    return TissueContact(box.vertices, box.faces)


def _moving_scene() -> Scene:
    scene = Scene()
    scene.reset(HOME_Q)
    scene.data.time = 2.0
    scene.data.qvel[:] = 0.1
    return scene


def test_the_compiled_loop_stops_at_the_step_where_mujoco_reset_a_bad_state():
    by_python, compiled = _moving_scene(), _moving_scene()
    for scene in (by_python, compiled):
        scene.data.qvel[3] = np.nan
    mujoco.mj_step(by_python.model, by_python.data)       # the bindings: a warning on stdout, no exception
    assert by_python.data.time == by_python.model.opt.timestep      # reset to t = 0, then stepped
    assert np.abs(by_python.data.qpos).max() < 1e-6                  # near the model's initial pose (zeros)
    assert by_python.data.warning.number[mujoco.mjtWarning.mjWARN_BADQVEL] == 1
    contact = _far_tissue()
    with pytest.raises(SimulationUnstableError, match=r"t = 2\.000 s: .* in qvel of joint A4; MuJoCo reset"):
        ContactStepper(compiled.model, compiled.data, compiled.probe_body, contact.buffers)(
            5, compiled.data.ctrl.copy(), np.eye(3), np.zeros(3), np.zeros(7))
    # the same C step, stopped right after it: the state equals the bindings' bit for bit
    for name in ("time", "qpos", "qvel", "qacc"):
        assert np.array_equal(getattr(compiled.data, name), getattr(by_python.data, name)), name


@pytest.mark.parametrize("with_contact", [False, True])
def test_a_nan_torque_is_refused_naming_its_joint(with_contact):
    scene = _moving_scene()
    robot = MujocoRobot(scene, 0.005, _far_tissue() if with_contact else None)
    robot.command(np.zeros(7))
    robot.command(np.zeros(7))                              # warnings of earlier periods do not count again
    tau = np.zeros(7)
    tau[5] = np.nan
    with pytest.raises(SimulationUnstableError, match=r"t = 2\.010 s: .* in ctrl of joint A6; MuJoCo zeroed"):
        robot.command(tau)
    assert scene.data.time == pytest.approx(2.011)          # stopped after the first physics step of the period


def test_a_diverging_free_space_step_is_refused():
    scene = _moving_scene()
    robot = MujocoRobot(scene, 0.005)
    scene.data.xfrc_applied[scene.probe_body, 2] = 1e30     # a force that no torque limit bounds
    with pytest.raises(SimulationUnstableError, match=r"in qacc of joint A\d; MuJoCo reset") as error:
        robot.command(np.zeros(7))
    assert isinstance(error.value, ValueError)              # the CLI prints it as one line, exit status 2


def test_a_scan_whose_physics_fails_stops_there_with_every_frame_readable(tmp_path):
    cfg, phantom = short_scan(tmp_path)
    loop = prepare(cfg, phantom.plan, phantom.tissue, phantom.true_base_T_phantom, cfg.seed)
    fault_s = loop.trajectory.starts[Phase.SCAN] + 0.5
    fri = loop.session.fri
    command = fri.command
    faulted_at = []

    def command_with_a_bad_state(tau):   # the simulated joint A3's velocity turns NaN once, in the SCAN phase
        if fri.time_s >= fault_s and not faulted_at:
            faulted_at.append(fri.time_s)
            fri.scene.data.qvel[2] = np.nan
        command(tau)

    fri.command = command_with_a_bad_state
    writer = open_scan_file(tmp_path / "scan.h5", phantom.true_base_T_phantom, {}, overwrite=False)
    with pytest.raises(SimulationUnstableError, match="in qvel of joint A3"):
        scan_to_file(loop, writer)
    scan = read_scan(tmp_path / "scan.h5")
    assert not scan.complete
    assert scan.attrs["stop_reason"].startswith(f"physics unstable at t = {faulted_at[0]:.3f} s")
    assert scan.n_frames >= 0.5 * cfg.scan.image_rate_hz
    assert np.all(np.diff(scan.frames["time"]) > 0) and scan.frames["time"][-1] <= faulted_at[0]
    assert Phase.SCAN in scan.frames["phase"]
    # the control log reaches the failed period, and no row after the reset (t = 0) was written
    assert scan.control["time"][-1] == pytest.approx(faulted_at[0])
    assert np.all(np.diff(scan.control["time"]) > 0)
