"""An interface shaped like KUKA's Fast Research Interface (FRI), and its MuJoCo implementation.

A :class:`Robot` is read and commanded once per fixed period: :meth:`Robot.read` gives the measured joint
positions, the measured joint torques and the robot's external-torque estimate; :meth:`Robot.command`
sends joint torques, which are held for one period (FRI torque mode). The controller sees nothing else,
so the same controller would run on the real robot behind an FRI client.

:class:`MujocoRobot` runs the physics of :class:`acquisition.scene.Scene` underneath at its own time step
(1 kHz by default, a whole number of steps per period) and, if given a tissue contact model, applies the
probe-tissue wrench to the probe body every physics step. Its external-torque estimate is the exact
joint-space image of that wrench; its simulated force/torque sensor at the flange reports the wrench.

With contact, one period's physics steps run in one compiled loop
(:class:`acquisition.contact.ContactStepper`), which leaves it only when the contact wants a
nearest-point query. A physics step on a bad state (NaN, inf or a huge value: MuJoCo then silently resets
the simulation, or zeroes a bad torque) ends :meth:`MujocoRobot.command` with
:class:`acquisition.contact.SimulationUnstableError`, with or without contact.
"""

from __future__ import annotations

from typing import NamedTuple, Protocol

import mujoco
import numpy as np

from acquisition.contact import (ContactState, ContactStepper, SimulationUnstableError, TissueContact,
                                 flange_wrench, new_bad_state_warning)
from acquisition.scene import Scene


class JointMeasurement(NamedTuple):
    """One FRI measurement: time (s), q (7,) rad, tau_measured (7,) N m, tau_ext (7,) N m."""

    time_s: float
    q: np.ndarray
    tau_measured: np.ndarray
    tau_ext: np.ndarray


class Robot(Protocol):
    """The FRI-like robot: read, then command, once per ``period_s``."""

    period_s: float

    def read(self) -> JointMeasurement:
        """The latest measurement."""
        ...

    def command(self, tau: np.ndarray) -> None:
        """Hold joint torques ``tau`` (7,) N m for one period (returns when the period is over)."""
        ...


class PeriodError(ValueError):
    """The control period is not a whole number of physics steps."""


class MujocoRobot:
    """The simulated LBR Med 7 behind the FRI-like interface.

    Parameters
    ----------
    scene : the MuJoCo scene (robot, bed, tissue).
    period_s : control period, a whole multiple of the scene's physics step.
    contact : probe-tissue contact model, or None for free space.
    """

    def __init__(self, scene: Scene, period_s: float, contact: TissueContact | None = None):
        dt = scene.model.opt.timestep
        steps = round(period_s / dt)
        if steps < 1 or abs(steps * dt - period_s) > 1e-9:
            raise PeriodError(f"control period {period_s} s is not a whole multiple of the physics step "
                              f"{dt} s; choose e.g. {max(steps, 1) * dt:g} s")
        self.scene = scene
        self.period_s = period_s
        self.steps_per_period = steps
        self.contact_model = contact
        self._contact: ContactState | None = None
        self._contact_pending = False              # the last period's contact state is not built yet
        self._tau_ext = np.zeros(scene.model.nv)   # J^T of the contact wrench (applied at the last step)
        self._step = None if contact is None else ContactStepper(scene.model, scene.data, scene.probe_body,
                                                                 contact.buffers)
        self._tissue = (None, None, None)          # base_T_phantom, its rotation and translation (contiguous)
        self._measured = (scene.data.qpos, scene.data.actuator_force)   # views of the data's arrays, looked up once

    @property
    def contact(self) -> ContactState | None:
        """Ground truth: the contact at the last physics step (None before the first period or without a
        contact model); built when first asked for after a period (the loop needs it per frame only)."""
        if self._contact_pending:
            self._contact = self.contact_model.last_state()
            self._contact_pending = False
        return self._contact

    @property
    def time_s(self) -> float:
        """Simulated time, s."""
        return float(self.scene.data.time)

    def read(self) -> JointMeasurement:
        qpos, actuator_force = self._measured
        return JointMeasurement(float(self.scene.data.time), qpos.copy(), actuator_force.copy(), self._tau_ext.copy())

    def command(self, tau: np.ndarray) -> None:
        if self._step is None:
            m, d = self.scene.model, self.scene.data
            d.ctrl[:] = tau
            start_s, counts = d.time, d.warning.number
            before = counts.copy()
            for k in range(self.steps_per_period):
                mujoco.mj_step(m, d)
                warning = new_bad_state_warning(counts, before)
                if warning >= 0:
                    raise SimulationUnstableError.of(d, warning, start_s + k * m.opt.timestep)
            return
        base_T_phantom, base_R_phantom, base_p_phantom = self._tissue
        if base_T_phantom is not self.scene.base_T_phantom:   # the scene replaces it when the tissue moves
            base_T_phantom = self.scene.base_T_phantom
            base_R_phantom = np.ascontiguousarray(base_T_phantom[:3, :3])
            base_p_phantom = np.ascontiguousarray(base_T_phantom[:3, 3])
            self._tissue = base_T_phantom, base_R_phantom, base_p_phantom
        steps = self.steps_per_period
        done = self._step(steps, tau, base_R_phantom, base_p_phantom, self._tau_ext)
        while done < steps:
            self.contact_model.requery()
            done += self._step(steps - done, tau, base_R_phantom, base_p_phantom, self._tau_ext)
        self._contact_pending = True

    def flange_force_torque(self) -> np.ndarray:
        """The flange force/torque sensor: contact (f, m) on the probe in flange coordinates, (6,)."""
        if self.contact is None:
            return np.zeros(6)
        s = self.scene
        return flange_wrench(s.body_pose(s.flange_body), s.base_T_phantom, s.body_pose(s.probe_body),
                             self.contact)
