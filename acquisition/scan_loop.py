"""The closed-loop acquisition (paper II.D, III.B): reference -> servo -> SAIP -> robot -> images.

Three rates, one simulated clock:

- physics at the simulation step (1 kHz by default, probe-tissue contact every step), run by the
  FRI-like robot while it holds the commanded torques for one period;
- the SAIP controller at the FRI period (5 ms): it reads the measured joints and returns torques for
  the desired pose ``base_T_vs = base_T_ref · ref_T_adj``;
- imaging at 24 Hz: the contact model's per-line indentation goes to the ultrasound simulator, the
  frame to the confidence map, its features to the servo, which updates ``ref_T_adj``; the frame with
  its measured pose (forward kinematics of the measured joints plus tracking noise) is appended to
  ``scan.h5``.

The loop talks to the robot through the FRI-like interface (read joints, command torques for one
period), the controller and the robot model (forward kinematics), and to the scanner through an image
source, as it would on hardware; only the simulated scanner and the faults read simulation truth. The SCAN
reference waits while the measured probe trails the command too far (:class:`ReferencePacer`), so the
loop runs on two clocks: the reference's (the pre-sampled ``ticks``) and the robot's (``t``, ahead by
the time the reference waited). Safety stops (lift off and retract): the image feed is not live for
longer than ``image_timeout_s``; or, with the servo on, contact is lost for longer than
``contact_timeout_s`` while the servo is already at its deviation bound; or the reference has waited
longer than ``hold_timeout_s`` without the robot catching up; or, in any phase, the arm comes closer to
the bed than ``min_bed_clearance_m`` (:mod:`acquisition.clearance`, checked at the image rate on the
measured joints).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from acquisition.clearance import BedClearance, Clearance
from acquisition.faults import FaultSchedule
from acquisition.image_source import ImageSource
from acquisition.posture import reference_postures
from acquisition.reachability import ReachabilityParams
from acquisition.probe import ProbeParams
from acquisition.servo import ServoParams, VisualServo, planar_parameters
from acquisition.servo_features import FEATURE_NAMES, servo_features, top_section_rows
from acquisition.surface_feedforward import SurfaceFeedforward
from acquisition.trajectory import (SERVO_ACTIVE, ExitTrajectory, MultiPassTrajectory, Phase, ReferencePacer,
                                    ScanTrajectory)
from pipeline import se3
from pipeline.params import param

# Indentation stored for a line with no skin within reach ahead of its face (m).
NO_SKIN_M = -1.0
# Frames are acquired and recorded in these phases (the probe near or on the tissue).
RECORDED_PHASES = (Phase.DESCEND, Phase.SETTLE, Phase.SCAN, Phase.LIFT)
_PHASES = tuple(Phase)             # the phase of each value (the loop's sampled phases are ints)
_NO_ADJUSTMENT = np.eye(4)         # ref_T_adj before SETTLE (read only)


@dataclass(frozen=True)
class ScanParams:
    """Rates, tracking noise and safety stops of the closed loop."""

    image_rate_hz: float = param(24.0, lo=1.0, hi=200.0, doc="ultrasound frame (and servo) rate, Hz")
    tracking_noise_m: float = param(2e-4, lo=0.0, hi=0.01, doc="std of the tracked probe position per axis, m")
    tracking_noise_rad: float = param(5e-4, lo=0.0, hi=0.1, doc="std of the tracked probe rotation per axis, rad")
    start_clearance_m: float = param(0.05, lo=0.0, hi=0.5,
                                     doc="the robot starts this far behind the hover pose along the probe axis, m")
    contact_confidence: float = param(0.6, lo=0.0, hi=1.0,
                                      doc="top-section mean confidence below which contact is lost (air ~0.47)")
    contact_timeout_s: float = param(1.5, lo=0.05, hi=60.0, doc="servo on: lost contact at the bound this long stops, s")
    image_timeout_s: float = param(0.5, lo=0.05, hi=60.0, doc="no live image this long stops the scan, s")
    black_level: int = param(8, lo=0, hi=254, doc="a frame whose brightest pixel is <= this is black")
    final_hold_s: float = param(0.5, lo=0.0, hi=60.0, doc="hold the start pose this long after retracting, s")
    min_bed_clearance_m: float = param(0.0, lo=-0.1, hi=0.2,
                                       doc="the arm's collision shapes closer to the bed than this stop the scan, m "
                                           "(0: touching; negative: tolerate that much overlap)")


@dataclass
class ScanResult:
    """What a finished (or stopped) scan reports: why it stopped, frames recorded, simulated time and the
    SCAN-phase series the experiment table uses (:data:`acquisition.experiment_table.SUMMARY_FIELDS`), and
    the arm's closest approach to the bed over the whole run (every phase) and its time on the robot's
    clock, s."""

    stop_reason: str
    n_frames: int
    duration_s: float
    summary: dict = field(default_factory=dict)
    closest_bed: Clearance | None = None
    closest_bed_time_s: float = float("nan")


FRAME_SCALARS = ("phase", "s_m", "image_valid", "tracking_valid", "c_mean", "e_c", "e_theta_rad", "mu_x_m", "mu_z_m",
                 "dz_m", "dtheta_rad", "adj_x_m", "adj_z_m", "adj_theta_rad", "servo_limited", "contact_force_n",
                 "contact_fraction", "arm_bed_clearance_m")


def frame_fields(probe: ProbeParams) -> dict:
    """The per-frame fields of scan.h5 beyond image / base_T_probe (tracked) / time: name -> (shape, dtype).

    confidence (H, W) in [0, 1]; base_T_ref the reference pose, base_T_vs the servo-adjusted pose
    commanded (4, 4); contact_wrench the flange F/T sensor (f N, m N m) in flange axes; indentation_m per
    scan line (C,), m (< 0 a gap to the skin, -1 no skin within reach); coupled (C,) bool; phase
    (:class:`acquisition.trajectory.Phase`); s_m the reference's arc length; image_valid /
    tracking_valid (0/1); the features c_mean, e_c, e_theta_rad, mu_x_m, mu_z_m; the servo's increments
    dz_m, dtheta_rad and accumulated adjustment adj_x_m, adj_z_m, adj_theta_rad (ref_T_adj in the probe's
    x-z plane); servo_limited (at its deviation bound); contact_force_n (magnitude, N); contact_fraction
    (share of lines coupled); arm_bed_clearance_m the last image-rate check of the arm's signed distance to
    the bed (m, < 0 overlapping) and arm_bed_link its closest link (index into
    :data:`acquisition.robot_model.LINK_NAMES`). Simulation truth: ground_truth/base_T_probe,
    ground_truth/base_T_phantom_now.
    """
    shape = (probe.rows, probe.columns)
    fields = {"confidence": (shape, np.float32), "base_T_ref": ((4, 4), np.float64),
              "base_T_vs": ((4, 4), np.float64), "contact_wrench": ((6,), np.float64),
              "indentation_m": ((probe.columns,), np.float32), "coupled": ((probe.columns,), np.bool_),
              "ground_truth/base_T_probe": ((4, 4), np.float64),
              "ground_truth/base_T_phantom_now": ((4, 4), np.float64), "arm_bed_link": ((), np.int8)}
    fields.update({name: ((), np.float64) for name in FRAME_SCALARS})
    return fields


def tracking_noise(rng: np.random.Generator, sigma_m: float, sigma_rad: float) -> np.ndarray:
    """A small rigid error: per-axis Gaussian rotation vector (rad), then translation (m). (4, 4)."""
    r0, r1, r2 = _rotvec_rows(rng.normal(0.0, sigma_rad, 3).tolist())
    tx, ty, tz = rng.normal(0.0, sigma_m, 3).tolist()
    return np.array([[*r0, tx], [*r1, ty], [*r2, tz], [0.0, 0.0, 0.0, 1.0]])


def _rotvec_rows(rotvec: list[float]) -> tuple[tuple[float, float, float], ...]:
    """The rows of the rotation matrix (3 x 3) of a rotation vector (rad): scipy's
    ``Rotation.from_rotvec(v).as_matrix()`` operation for operation (the same bits: checked on 4e5 vectors)."""
    x, y, z = rotvec
    angle = math.sqrt(x * x + y * y + z * z)
    if angle <= 1e-3:
        angle2 = angle * angle
        scale = 0.5 - angle2 / 48 + angle2 * angle2 / 3840
    else:
        scale = math.sin(angle / 2) / angle
    qx, qy, qz, qw = scale * x, scale * y, scale * z, math.cos(angle / 2)
    x2, y2, z2, w2 = qx * qx, qy * qy, qz * qz, qw * qw
    xy, zw, xz, yw, yz, xw = qx * qy, qz * qw, qx * qz, qy * qw, qy * qz, qx * qw
    return ((x2 - y2 - z2 + w2, 2 * (xy - zw), 2 * (xz + yw)),
            (2 * (xy + zw), -x2 + y2 - z2 + w2, 2 * (yz - xw)),
            (2 * (xz - yw), 2 * (yz + xw), -x2 - y2 + z2 + w2))


class ClosedLoopScan:
    """One scan of a planned path.

    Parameters
    ----------
    session : the robot (:class:`acquisition.robot_session.RobotSession`): its FRI-like interface, SAIP
        controller and model, and the simulation truth the scanner needs.
    image_source : frames and confidence maps.
    trajectory : the reference in time.
    servo_params, scan_params, probe : configuration.
    base_T_phantom : the TRUE phantom pose at the start (faults may move it).
    faults : the fault schedule.
    rng : one Generator for electronic and tracking noise.
    feedforward : planned-surface feed-forward (the ``pd_ff`` controller), or None.
    posture_ik : inverse-kinematics settings of the SAIP null-space spring's reference posture
        (:mod:`acquisition.posture`); None, or a spring stiffness of 0: no reference posture.
    """

    def __init__(self, session, image_source: ImageSource, trajectory: ScanTrajectory | MultiPassTrajectory,
                 servo_params: ServoParams, scan_params: ScanParams, probe: ProbeParams,
                 base_T_phantom: np.ndarray, faults: FaultSchedule, rng: np.random.Generator,
                 feedforward: SurfaceFeedforward | None = None, posture_ik: ReachabilityParams | None = None):
        self.session = session
        self.images = image_source
        self.trajectory = trajectory
        self.servo_params = servo_params
        self.params = scan_params
        self.probe = probe
        self.base_T_phantom0 = np.asarray(base_T_phantom, float)
        self.faults = faults
        self.rng = rng
        self.feedforward = feedforward
        self.posture_ik = posture_ik
        self.servo = VisualServo(servo_params, probe)
        self.pacer = ReferencePacer(trajectory.params, session.control_period_s)
        self.top_rows = top_section_rows(probe, servo_params.top_section_depth_m)
        self.bed_clearance = BedClearance(session.scene.params)

    def run(self, on_frame=None, on_control=None, max_duration_s: float | None = None) -> ScanResult:
        """Run to the end of the trajectory (or a safety stop). ``on_frame(dict)`` receives every recorded
        frame (the scan.h5 frame fields), ``on_control(dict)`` every control row."""
        session, p = self.session, self.params
        fri, controller = session.fri, session.controller
        period = session.control_period_s
        image_period = 1.0 / p.image_rate_hz
        ticks = np.arange(0.0, self.trajectory.duration_s + p.final_hold_s + period / 2, period)
        phases, refs, s_ref = self.trajectory.sample(ticks)
        # per period the loop reads Python floats and Phase members (numpy scalars cost ~0.1 us per operation)
        tick_list, phase_list = ticks.tolist(), [_PHASES[v] for v in phases.tolist()]
        q_refs = self._postures(ticks, refs, fri.read().q, self.trajectory.transit_postures(ticks))
        limit = np.inf if max_duration_s is None else max_duration_s   # on the robot's clock
        self._stop_reason = "completed"
        self._last_frame_t = None
        self._last_live_t = 0.0
        self._lost_since = None
        self._measured_pose = None
        self._summary = {name: [] for name in ("s_m", "c_mean", "adj_z_m", "adj_theta_rad", "force_n",
                                               "indentation_m", "contact")}
        self._lag_poses = ([], [])   # true and commanded probe poses of the SCAN frames (lag_m, lag_rad at the end)
        n_frames = 0
        next_image = 0.0
        next_clearance = 0.0
        closest, closest_t = None, float("nan")
        phantom_now = self.base_T_phantom0
        phantom_shifted = False
        k = 0          # index of the reference (its clock: ticks[k])
        waited = 0     # control periods the reference has waited for the robot
        self._held = False
        while k < len(tick_list) and tick_list[k] + waited * period <= limit + 1e-9:
            t = tick_list[k] + waited * period
            phase = phase_list[k]
            if not phantom_shifted and self.faults.phantom_shifted(t):   # a step: checked until it happens
                phantom_shifted = True
                phantom_now = self.faults.phantom_offset(t) @ self.base_T_phantom0
                session.move_tissue(phantom_now)
            if phase == Phase.APPROACH and k > 0 and phase < phase_list[k - 1]:
                self.servo.reset()  # a new pass of a multi-pass scan starts from its own reference
            measurement = fri.read()
            base_T_ref = refs[k]
            ref_T_adj = self.servo.ref_T_adj if phase >= Phase.SETTLE else _NO_ADJUSTMENT
            base_T_vs = base_T_ref @ ref_T_adj
            tau = controller.step(measurement.q, base_T_vs, t, None if q_refs is None else q_refs[k])
            self._held = (phase == Phase.SCAN and self._stop_reason == "completed"
                          and self.pacer.hold(controller.state.base_T_probe, base_T_vs))
            if on_control is not None:
                on_control(session.control_row(measurement, base_T_vs))
            reason = None
            if t + 1e-9 >= next_clearance:
                next_clearance = t + image_period
                self._clearance = self.bed_clearance(measurement.q)
                if closest is None or self._clearance.distance_m < closest.distance_m:
                    closest, closest_t = self._clearance, t
                if self._clearance.distance_m < p.min_bed_clearance_m:
                    reason = (f"arm at the bed: {self._clearance.link_name} {self._clearance.distance_m * 1e3:.1f} mm "
                              f"from it (scan.min_bed_clearance_m {p.min_bed_clearance_m * 1e3:.1f} mm)")
            if t + 1e-9 >= next_image and phase in RECORDED_PHASES:
                next_image = next_image + image_period if next_image + image_period > t else t + image_period
                frame = self._image(t, phase, s_ref[k], controller.state.base_T_probe, base_T_ref, base_T_vs,
                                    phantom_now)
                n_frames += 1
                if on_frame is not None:
                    on_frame(frame)
                if phase == Phase.SCAN:
                    self._collect(frame)
                    reason = reason or self._stop_check(t, frame)
            if reason is not None and self._stop_reason == "completed":
                self._stop_reason = reason
                exit_ = ExitTrajectory(base_T_vs, self.trajectory.base_T_start, t, self.trajectory.params)
                tail = np.arange(t + period, exit_.end_s + p.final_hold_s + period / 2, period)
                new_phases, new_refs, _ = exit_.sample(tail)
                ticks = np.concatenate([ticks[:k + 1], tail - waited * period])
                phases = np.concatenate([phases[:k + 1], new_phases])
                tick_list, phase_list = ticks.tolist(), [_PHASES[v] for v in phases.tolist()]
                refs = np.concatenate([refs[:k + 1], new_refs])
                s_ref = np.concatenate([s_ref[:k + 1], np.full(len(tail), s_ref[k])])
                if q_refs is not None:
                    q_refs = np.concatenate([q_refs[:k + 1], self._postures(tail, new_refs, q_refs[k])])
                self.servo.reset()
                limit = tail[-1]
                self._held = False
            fri.command(tau)
            if self._held:
                waited += 1
            else:
                k += 1
        return ScanResult(stop_reason=self._stop_reason, n_frames=n_frames, duration_s=float(fri.time_s),
                          summary=self._summary_arrays(),
                          closest_bed=closest, closest_bed_time_s=closest_t)

    def _postures(self, times_s, base_T_refs, q0, given=None) -> np.ndarray | None:
        """The null-space spring's reference postures (M, 7) along the reference (``given`` where finite: the
        joint-space transits' own), or None (no spring)."""
        if self.posture_ik is None or self.session.controller.params.nullspace_stiffness_nm_per_rad == 0.0:
            return None
        m = self.session.model
        return reference_postures(m.model, m.data, m.probe_frame, times_s, base_T_refs, q0, self.posture_ik,
                                  given=given)

    def _collect(self, frame: dict) -> None:
        """Keep what the experiment table needs from a SCAN-phase frame."""
        s = self._summary
        for name, key in (("s_m", "s_m"), ("c_mean", "c_mean"), ("adj_z_m", "adj_z_m"),
                          ("adj_theta_rad", "adj_theta_rad"), ("force_n", "contact_force_n"),
                          ("contact", "contact_fraction")):
            s[name].append(float(frame[key]))
        pressed = frame["indentation_m"][frame["coupled"]]
        s["indentation_m"].append(float(np.maximum(pressed, 0.0).sum() / len(pressed)) if len(pressed) else 0.0)
        self._lag_poses[0].append(frame["ground_truth/base_T_probe"])
        self._lag_poses[1].append(frame["base_T_vs"])

    def _summary_arrays(self) -> dict:
        """The SCAN-phase series as arrays, with how far the true probe trailed the commanded pose (evaluation
        only): lag_m translation m, lag_rad angle rad (all frames in one call: 60 us per frame apart)."""
        summary = {name: np.asarray(v, float) for name, v in self._summary.items()}
        summary["lag_m"], summary["lag_rad"] = se3.distances(*self._lag_poses)
        return summary

    def _stop_check(self, t: float, frame: dict) -> str | None:
        """A reason to stop safely now, or None."""
        p = self.params
        if t - self._last_live_t > p.image_timeout_s:
            return "image feed lost"
        lost = frame["c_mean"] < p.contact_confidence and bool(frame["servo_limited"])
        self._lost_since = (self._lost_since if self._lost_since is not None else t) if lost else None
        if self.servo_params.enabled and self._lost_since is not None and t - self._lost_since > p.contact_timeout_s:
            return "contact lost (servo at its bound)"
        if self.pacer.timed_out:
            return "robot cannot follow the reference (held too long)"
        return None

    def _image(self, t, phase, s_m, measured, base_T_ref, base_T_vs, phantom_now) -> dict:
        """Acquire, compute features, step the servo and return the frame's fields; ``measured`` is the probe
        pose by forward kinematics of the measured joints (the controller's, of this period)."""
        session, p = self.session, self.params
        true_pose = session.true_probe_pose()
        src = self.images.frame(phantom_now, true_pose, session.contact_indentation(), self.rng,
                                dropout=self.faults.image_dropout(t))
        if src.valid:
            self._last_live_t = t
        f = servo_features(src.confidence, self.probe, self.top_rows, self.servo_params.c_set)
        tracking_valid = not self.faults.tracking_lost(t)
        tracked = measured @ tracking_noise(self.rng, p.tracking_noise_m, p.tracking_noise_rad)
        if tracking_valid:
            self._measured_pose = tracked
        elif self._measured_pose is not None:
            tracked = self._measured_pose
        dz = dtheta = 0.0
        limited = False
        if self.servo_params.enabled and phase in SERVO_ACTIVE and src.valid:
            dt = t - self._last_frame_t if self._last_frame_t is not None else 1.0 / p.image_rate_hz
            moving = phase == Phase.SCAN and not self._held
            ff = self.feedforward.rate(s_m, moving) if self.feedforward is not None else (0.0, 0.0)
            # how far the measured probe (forward kinematics, no tracking noise) trails the command
            _, lag_z, lag_theta = planar_parameters(se3.inv(measured) @ base_T_vs)
            step = self.servo.step(f, dt, ff, tracking_lag=(lag_z, lag_theta))
            dz, dtheta, limited = step.dz_m, step.dtheta_rad, step.limited
        self._last_frame_t = t
        adj_x, adj_z, adj_theta = planar_parameters(self.servo.ref_T_adj if phase >= Phase.SETTLE else _NO_ADJUSTMENT)
        indentation = src.indentation_m
        frame = {"image": src.image, "confidence": src.confidence, "base_T_probe": tracked, "time": t,
                 "base_T_ref": base_T_ref, "base_T_vs": base_T_vs, "contact_wrench": session.flange_wrench(),
                 "indentation_m": np.where(np.isfinite(indentation), indentation, NO_SKIN_M),
                 "coupled": src.coupled, "ground_truth/base_T_probe": true_pose,
                 "ground_truth/base_T_phantom_now": phantom_now,
                 "phase": int(phase), "s_m": s_m, "image_valid": src.valid, "tracking_valid": tracking_valid,
                 "dz_m": dz, "dtheta_rad": dtheta, "adj_x_m": adj_x, "adj_z_m": adj_z, "adj_theta_rad": adj_theta,
                 "servo_limited": limited, "contact_force_n": session.contact_force_n(),
                 "contact_fraction": np.count_nonzero(src.coupled) / len(src.coupled),   # np.mean's bits
                 "arm_bed_clearance_m": self._clearance.distance_m, "arm_bed_link": self._clearance.link}
        frame.update({name: getattr(f, name) for name in FEATURE_NAMES})
        return frame
