"""The scan's reference trajectory: phases in time and the planned path at the scan speed.

Phases, in order (:class:`Phase`)::

    APPROACH  start pose -> hover pose ``approach_height_m`` back along the probe axis from waypoint 0
    DESCEND   hover -> waypoint 0 at ``descend_speed_m_s``
    SETTLE    hold waypoint 0 for ``settle_s`` (the servo finds contact)
    SCAN      the reference advances along the path at ``scan_speed_m_s``, slower where the plan turns
              faster than ``max_rotation_rate_rad_s`` at that speed (:func:`scan_timing`), and waits
              while the robot trails it too far (:class:`ReferencePacer`)
    LIFT      back along the probe axis by ``lift_height_m`` from the last waypoint
    RETRACT   lifted pose -> start pose
    DONE      hold the start pose

A plan of several passes (raster lines) is a :class:`MultiPassTrajectory`: one :class:`ScanTrajectory`
per pass, each approaching from where the previous one lifted off, and only the last one retracting. The
approach between two passes is a transit in joint space (:mod:`acquisition.joint_transit`, where the
scan stage plans it: ``joint_transits``) or, without one, a Cartesian point-to-point phase.

Point-to-point phases (APPROACH, RETRACT) take their configured duration, or longer where their turn would
peak above ``max_rotation_rate_rad_s`` (:func:`point_to_point_s`): between the passes of a radial plan the
probe turns by up to ~1.5 rad, which in 4 s would cost more kinetic energy than E_max holds, the energy
limit would take the spring's stiffness and the arm would coast (on the breast default, into the bed).
They follow a quintic (minimum-jerk) time profile; poses between two poses are
interpolated linearly in position and by slerp in rotation (:func:`pipeline.se3.interpolate`), so the
reference is continuous with zero velocity at phase boundaries (except SCAN, which moves at a speed
constant between waypoints). The servo adjusts the reference in SETTLE and SCAN and holds its adjustment
afterwards.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from pipeline import se3
from pipeline.errors import InputError
from pipeline.params import param

if TYPE_CHECKING:
    from acquisition.joint_transit import JointTransit


@dataclass(frozen=True)
class TrajectoryParams:
    """Timing of the scan phases and the scan speed."""

    scan_speed_m_s: float = param(0.01, lo=1e-4, hi=0.1, doc="speed of the reference along the path, m/s")
    max_rotation_rate_rad_s: float = param(
        0.25, lo=0.01, hi=10.0,
        doc="the reference turns no faster than this: it slows below the scan speed where the plan turns sharply, rad/s")
    hold_lag_m: float = param(0.008, lo=1e-4, hi=0.1,
                              doc="the SCAN reference waits while the probe trails it across its axis by more, m")
    hold_lag_rad: float = param(0.06, lo=1e-3, hi=1.0,
                                doc="the SCAN reference waits while the probe trails it in rotation by more, rad")
    hold_timeout_s: float = param(3.0, lo=0.1, hi=60.0,
                                  doc="a reference held this long without the robot catching up stops the scan, s")
    approach_height_m: float = param(0.015, lo=0.0, hi=0.3, doc="hover distance before the first waypoint, m")
    approach_duration_s: float = param(1.5, lo=0.1, hi=60.0,
                                       doc="time from the start pose to the hover pose, s (longer where the turn "
                                           "would exceed max_rotation_rate_rad_s)")
    descend_speed_m_s: float = param(0.015, lo=1e-3, hi=0.2, doc="speed of the descent to contact, m/s")
    settle_s: float = param(0.5, lo=0.0, hi=30.0, doc="dwell at the first waypoint before scanning, s")
    lift_height_m: float = param(0.015, lo=0.0, hi=0.3, doc="lift-off distance along the probe axis, m")
    lift_speed_m_s: float = param(0.02, lo=1e-3, hi=0.2, doc="lift-off speed, m/s")
    retract_duration_s: float = param(1.5, lo=0.1, hi=60.0,
                                      doc="time from the lifted pose to the start pose, s (longer where the turn "
                                          "would exceed max_rotation_rate_rad_s)")
    joint_transits: bool = param(True,
                                 doc="between the passes of a multi-pass plan, move along straight lines in joint "
                                     "space (they stay inside the joint limits; acquisition/joint_transit.py) "
                                     "instead of a Cartesian interpolation; at least approach_duration_s")
    transit_bed_clearance_m: float = param(
        0.02, lo=0.0, hi=0.5, doc="a joint-space transit whose arm would pass closer to the bed than this goes "
                                  "through the start posture instead, m")


class Phase(enum.IntEnum):
    APPROACH = 0
    DESCEND = 1
    SETTLE = 2
    SCAN = 3
    LIFT = 4
    RETRACT = 5
    DONE = 6


SERVO_ACTIVE = (Phase.SETTLE, Phase.SCAN)


class TrajectoryError(InputError):
    """The planned path cannot be followed as given (too few waypoints, non-increasing s)."""


@dataclass(frozen=True)
class Reference:
    """The reference at one instant."""

    phase: Phase
    base_T_ref: np.ndarray
    s_m: float          # arc length of the reference along the path (0 before SCAN, path length after)


def minimum_jerk(u: np.ndarray | float) -> np.ndarray | float:
    """Quintic profile 10u^3 - 15u^4 + 6u^5 on u clipped to [0, 1]: 0 -> 1 with zero end velocity/acceleration."""
    u = np.clip(u, 0.0, 1.0)
    return u**3 * (10 - 15 * u + 6 * u**2)


MINIMUM_JERK_PEAK_RATE = 1.875  # peak / mean rate of the minimum-jerk profile (its derivative at u = 1/2)


def point_to_point_s(base_T_a: np.ndarray, base_T_b: np.ndarray, minimum_s: float, params: TrajectoryParams) -> float:
    """Duration of a minimum-jerk move from pose a to pose b: ``minimum_s``, or longer where the turn between
    them would otherwise peak above ``max_rotation_rate_rad_s`` (the SAIP kinetic budget), s."""
    angle = se3.distance(base_T_a, base_T_b)[1]
    return max(minimum_s, MINIMUM_JERK_PEAK_RATE * angle / params.max_rotation_rate_rad_s)


def along_axis(base_T_probe: np.ndarray, distance_m: float) -> np.ndarray:
    """The pose moved ``distance_m`` along its own z axis (negative: back out of the tissue)."""
    return base_T_probe @ se3.make(translation=(0.0, 0.0, distance_m))


class ScanTrajectory:
    """Reference poses of one scan in time.

    Parameters
    ----------
    waypoints : (N, 4, 4) planned base_T_probe along the path, N >= 2.
    s_m : (N,) increasing arc length of the waypoints, m.
    base_T_start : the probe pose the robot starts (and ends) at.
    params : phase timing and scan speed.
    base_T_end : where RETRACT goes (default ``base_T_start``).
    retract : False ends the trajectory lifted off (RETRACT takes no time, DONE holds the lifted pose):
        a pass that another pass follows.
    approach : a joint-space transit (:class:`acquisition.joint_transit.JointTransit`) from
        ``base_T_start`` to the hover pose that is the APPROACH (its duration, its poses), or None: the
        Cartesian point-to-point phase.
    """

    def __init__(self, waypoints: np.ndarray, s_m: np.ndarray, base_T_start: np.ndarray, params: TrajectoryParams,
                 base_T_end: np.ndarray | None = None, retract: bool = True, approach: JointTransit | None = None):
        waypoints = se3.check_rigid(waypoints, "plan waypoints")
        s_m = np.asarray(s_m, float)
        if waypoints.ndim != 3 or len(waypoints) < 2 or s_m.shape != (len(waypoints),):
            raise TrajectoryError(f"a scan needs at least 2 waypoints with one arc length each; got "
                                  f"{waypoints.shape[:-2]} poses and {s_m.shape} arc lengths")
        if np.any(np.diff(s_m) <= 0):
            k = int(np.argmax(np.diff(s_m) <= 0))
            raise TrajectoryError(f"waypoint arc lengths must increase; waypoint {k + 1} has s = {s_m[k + 1]:.4f} m "
                                  f"after {s_m[k]:.4f} m; replan the path")
        self.waypoints = waypoints
        self.s_m = s_m - s_m[0]
        self.length_m = float(self.s_m[-1])
        self.params = params
        self.scan_times_s = scan_timing(waypoints, self.s_m, params)
        self.base_T_start = se3.check_rigid(base_T_start, "start pose")
        self.hover = along_axis(waypoints[0], -params.approach_height_m)
        self.lifted = along_axis(waypoints[-1], -params.lift_height_m)
        if approach is not None and not (np.allclose(approach.base_T_from, self.base_T_start, atol=1e-9)
                                         and np.allclose(approach.base_T_to, self.hover, atol=1e-9)):
            raise TrajectoryError("the joint-space approach does not run from the start pose to the pass's hover "
                                  "pose; plan it for these poses (acquisition.joint_transit.joint_transits)")
        self.approach = approach
        if not retract:
            self.base_T_end = self.lifted
        else:
            self.base_T_end = self.base_T_start if base_T_end is None else se3.check_rigid(base_T_end, "end pose")
        durations = {
            Phase.APPROACH: point_to_point_s(self.base_T_start, self.hover, params.approach_duration_s, params)
            if approach is None else approach.duration_s,
            Phase.DESCEND: params.approach_height_m / params.descend_speed_m_s,
            Phase.SETTLE: params.settle_s,
            Phase.SCAN: float(self.scan_times_s[-1]),
            Phase.LIFT: params.lift_height_m / params.lift_speed_m_s,
            Phase.RETRACT: point_to_point_s(self.lifted, self.base_T_end, params.retract_duration_s, params)
            if retract else 0.0,
        }
        self.durations = durations
        self.starts = {}
        t = 0.0
        for phase in durations:
            self.starts[phase] = t
            t += durations[phase]
        self.duration_s = t

    def phase_at(self, t_s: float) -> Phase:
        """The phase at time ``t_s`` (s from the start of the approach)."""
        return Phase(int(self.phases_at(np.array([t_s]))[0]))

    def phases_at(self, times_s: np.ndarray) -> np.ndarray:
        """The phases (M,) int at ``times_s`` (M,): the last phase started by then (APPROACH before 0, DONE
        from the end on); a phase of no duration is never current."""
        ends = np.array([self.starts[phase] for phase in self.durations] + [self.duration_s])
        return np.maximum(np.searchsorted(ends, times_s, side="right") - 1, 0).astype(np.int64)

    def path_pose(self, s_m: float | np.ndarray) -> np.ndarray:
        """Planned pose(s) at arc length(s) ``s_m`` (clamped to the path), shape (M, 4, 4)."""
        return se3.interpolate(self.waypoints, self.s_m, s_m)

    def speed_at(self, s_m: float) -> float:
        """ds/dt of the SCAN reference at arc length ``s_m`` (that of the segment holding it), m/s."""
        k = int(np.clip(np.searchsorted(self.s_m, s_m, side="right") - 1, 0, len(self.s_m) - 2))
        return float((self.s_m[k + 1] - self.s_m[k]) / (self.scan_times_s[k + 1] - self.scan_times_s[k]))

    def reference(self, t_s: float) -> Reference:
        """The reference pose and phase at ``t_s``."""
        phases, poses, s = self.sample(np.array([t_s]))
        return Reference(Phase(int(phases[0])), poses[0], float(s[0]))

    def sample(self, times_s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Vectorised reference at many instants (one slerp per phase, not per instant).

        Returns phases (M,) int, base_T_ref (M, 4, 4) and arc length s (M,) in m.
        """
        t = np.asarray(times_s, float)
        phases = self.phases_at(t)
        poses = np.tile(self.base_T_end, (len(t), 1, 1))
        s = np.where(phases >= Phase.SCAN, self.length_m, 0.0)
        segments = {Phase.APPROACH: (self.base_T_start, self.hover), Phase.DESCEND: (self.hover, self.waypoints[0]),
                    Phase.SETTLE: (self.waypoints[0], self.waypoints[0]),
                    Phase.LIFT: (self.waypoints[-1], self.lifted), Phase.RETRACT: (self.lifted, self.base_T_end)}
        if self.approach is not None:
            del segments[Phase.APPROACH]
            sel = phases == Phase.APPROACH
            if sel.any():
                poses[sel] = self.approach.poses(t[sel] - self.starts[Phase.APPROACH])
        _blend_segments(t, phases, poses, segments, self.starts, self.durations)
        sel = phases == Phase.SCAN
        if sel.any():
            s[sel] = np.interp(t[sel] - self.starts[Phase.SCAN], self.scan_times_s, self.s_m)
            poses[sel] = self.path_pose(s[sel])
        return phases, poses, s

    def transit_postures(self, times_s: np.ndarray) -> np.ndarray:
        """Joint postures (M, 7) rad of the joint-space approach at ``times_s`` (M,), NaN where there is none
        (the null-space posture reference there, :func:`acquisition.posture.reference_postures`)."""
        t = np.asarray(times_s, float)
        out = np.full((len(t), 7), np.nan)
        if self.approach is not None:
            start = self.starts[Phase.APPROACH]
            sel = (t >= start) & (t < start + self.durations[Phase.APPROACH])
            out[sel] = self.approach.postures(t[sel] - start)
        return out


class MultiPassTrajectory:
    """Reference poses of a scan of several passes (a raster), with the interface of :class:`ScanTrajectory`.

    Pass k runs APPROACH (from pass k-1's lifted pose, or the start pose) ... LIFT; the last pass then
    RETRACTs to the start pose. Arc length ``s`` counts along the passes only, as in the plan. The phase
    falls back to APPROACH where a new pass begins (the servo starts afresh there).

    Parameters
    ----------
    waypoints : (N, 4, 4) planned base_T_probe; s_m : (N,) arc length, increasing within each pass.
    segment : (N,) pass index of each waypoint (non-decreasing; each pass at least 2 waypoints).
    base_T_start, params : as for :class:`ScanTrajectory`.
    transits : one joint-space transit per pass boundary (:func:`acquisition.joint_transit.joint_transits`):
        the APPROACH of passes 1, 2, ...; None (or a None entry): Cartesian approaches.
    """

    def __init__(self, waypoints: np.ndarray, s_m: np.ndarray, segment: np.ndarray, base_T_start: np.ndarray,
                 params: TrajectoryParams, transits: list[JointTransit | None] | None = None):
        segment = np.asarray(segment)
        if segment.shape != (len(waypoints),) or np.any(np.diff(segment) < 0):
            raise TrajectoryError(f"pass indices must be one per waypoint and non-decreasing; got {segment.shape} "
                                  f"for {len(waypoints)} waypoints; replan the path")
        s_m = np.asarray(s_m, float)
        self.waypoints, self.s_m, self.segment = waypoints, s_m, segment
        bounds = np.flatnonzero(np.diff(segment)) + 1
        pieces = np.split(np.arange(len(waypoints)), bounds)
        if transits is not None and len(transits) != len(pieces) - 1:
            raise TrajectoryError(f"{len(transits)} joint-space transits for {len(pieces)} passes; plan one per "
                                  f"pass boundary (acquisition.joint_transit.joint_transits)")
        self.passes: list[ScanTrajectory] = []
        start = base_T_start
        for k, idx in enumerate(pieces):
            if len(idx) < 2:
                raise TrajectoryError(f"pass {int(segment[idx[0]])} has a single waypoint ({int(idx[0])}); a pass needs "
                                      f"at least 2: replan with a longer pass or drop it")
            last = k == len(pieces) - 1
            approach = transits[k - 1] if transits is not None and k > 0 else None
            trajectory = ScanTrajectory(waypoints[idx], s_m[idx], start, params, base_T_end=base_T_start, retract=last,
                                        approach=approach)
            self.passes.append(trajectory)
            start = trajectory.lifted
        self.s_offsets_m = np.array([s_m[idx[0]] - s_m[0] for idx in pieces])
        self.t_offsets_s = np.cumsum([0.0] + [t.duration_s for t in self.passes[:-1]])
        self.params = params
        self.base_T_start = self.passes[0].base_T_start
        self.starts = self.passes[0].starts
        self.duration_s = float(self.t_offsets_s[-1] + self.passes[-1].duration_s)
        self.length_m = float(self.s_offsets_m[-1] + self.passes[-1].length_m)

    def path_pose(self, s_m: float | np.ndarray) -> np.ndarray:
        """Planned pose(s) at arc length(s) ``s_m`` along the passes, shape (M, 4, 4)."""
        s = np.atleast_1d(np.asarray(s_m, float))
        k = np.clip(np.searchsorted(self.s_offsets_m, s, side="right") - 1, 0, len(self.passes) - 1)
        out = np.empty((len(s), 4, 4))
        for j in np.unique(k):
            out[k == j] = self.passes[j].path_pose(s[k == j] - self.s_offsets_m[j])
        return out

    def speed_at(self, s_m: float) -> float:
        """ds/dt of the SCAN reference at arc length ``s_m`` along the passes, m/s."""
        k = int(np.clip(np.searchsorted(self.s_offsets_m, s_m, side="right") - 1, 0, len(self.passes) - 1))
        return self.passes[k].speed_at(s_m - self.s_offsets_m[k])

    def sample(self, times_s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Phases (M,), base_T_ref (M, 4, 4) and arc length s (M,) at ``times_s``."""
        t = np.asarray(times_s, float)
        k = np.clip(np.searchsorted(self.t_offsets_s, t, side="right") - 1, 0, len(self.passes) - 1)
        phases = np.empty(len(t), np.int64)
        poses = np.empty((len(t), 4, 4))
        s = np.empty(len(t))
        for j in np.unique(k):
            sel = k == j
            phases[sel], poses[sel], s[sel] = self.passes[j].sample(t[sel] - self.t_offsets_s[j])
            s[sel] += self.s_offsets_m[j]
        return phases, poses, s

    def transit_postures(self, times_s: np.ndarray) -> np.ndarray:
        """Joint postures (M, 7) rad of the joint-space transits at ``times_s`` (M,), NaN outside them."""
        t = np.asarray(times_s, float)
        k = np.clip(np.searchsorted(self.t_offsets_s, t, side="right") - 1, 0, len(self.passes) - 1)
        out = np.full((len(t), 7), np.nan)
        for j in np.unique(k):
            out[k == j] = self.passes[j].transit_postures(t[k == j] - self.t_offsets_s[j])
        return out


def scan_timing(waypoints: np.ndarray, s_m: np.ndarray, params: TrajectoryParams) -> np.ndarray:
    """When the SCAN reference reaches each waypoint, s after SCAN starts, shape (N,).

    Each segment between waypoints takes its length at ``scan_speed_m_s``, or longer so that its rotation
    (slerp, a constant rate within the segment) runs at most ``max_rotation_rate_rad_s``. Following a
    turn of the probe about its face means swinging the arm (up to 1.5 kg m^2 about the face in the scan
    postures): at 1 rad/s that is ~0.75 J of kinetic energy, beyond the SAIP budget, so the robot would
    lag and the energy limit would cut the spring (see :class:`acquisition.saip.SaipParams`).
    """
    rel = np.einsum("nji,njk->nik", waypoints[:-1, :3, :3], waypoints[1:, :3, :3])
    angle = np.arccos(np.clip((np.trace(rel, axis1=1, axis2=2) - 1.0) / 2.0, -1.0, 1.0))
    dt = np.maximum(np.diff(s_m) / params.scan_speed_m_s, angle / params.max_rotation_rate_rad_s)
    return np.concatenate([[0.0], np.cumsum(dt)])


def _blend_segments(t: np.ndarray, phases: np.ndarray, poses: np.ndarray, segments: dict, starts: dict,
                    durations: dict) -> None:
    """Fill ``poses`` where ``phases`` is a point-to-point phase: minimum-jerk blend between its two poses
    (all phases in one :func:`pipeline.se3.interpolate_pairs`: scipy's overhead, ~0.7 ms a call, once)."""
    ticks, pair, u, from_T, to_T = [], [], [], [], []
    for phase, (a_T, b_T) in segments.items():
        sel = np.flatnonzero(phases == phase)
        if len(sel):
            duration = durations[phase]
            ticks.append(sel)
            pair.append(np.full(len(sel), len(from_T)))
            u.append((t[sel] - starts[phase]) / duration if duration > 0 else np.ones(len(sel)))
            from_T.append(a_T)
            to_T.append(b_T)
    if ticks:
        poses[np.concatenate(ticks)] = se3.interpolate_pairs(np.stack(from_T), np.stack(to_T), np.concatenate(pair),
                                                             minimum_jerk(np.concatenate(u)))


class ReferencePacer:
    """Holds the SCAN reference while the robot trails it too far: the reference waits for the robot.

    The lag is the commanded probe pose seen from the measured one: its translation across the probe
    axis (x, y; along z the probe presses into the skin on purpose, and the servo's anti-windup bounds
    that) and its rotation angle. The reference stops once either exceeds ``hold_lag_m`` /
    ``hold_lag_rad`` and moves on when both are back below half of that. The bounds keep the SAIP spring
    at full stiffness: at 8 mm and 0.06 rad the spring holds 0.5 * 1000 * 0.008^2 + 50 (1 - cos 0.06) =
    0.12 J, with the kinetic energy of the fastest reference turn (<= 0.047 J, see
    :class:`acquisition.saip.SaipParams`) below Emax = 0.2 J, so lambda stays 1 while the reference moves.
    Nominal scans of the paper phantom trail by at most ~5 mm / 2 deg and are never held.

    Parameters
    ----------
    params : the bounds and the hold timeout.
    period_s : how often :meth:`hold` is called (the control period), s.
    """

    def __init__(self, params: TrajectoryParams, period_s: float):
        self.params = params
        self.period_s = period_s
        self.holding = False
        self.held_s = 0.0     # how long the reference has waited without the robot catching up, s

    def lag(self, base_T_measured: np.ndarray, base_T_commanded: np.ndarray) -> tuple[float, float]:
        """(across-axis translation m, rotation angle rad) of the commanded pose from the measured one.

        The x, y translation and the trace of ``inv(measured) @ commanded`` in scalar arithmetic (4 us; 14
        us through the 4x4 inverse and product, called every control period while scanning)."""
        (a00, a01, a02, a03), (a10, a11, a12, a13), (a20, a21, a22, a23), _ = base_T_measured.tolist()
        (b00, b01, b02, b03), (b10, b11, b12, b13), (b20, b21, b22, b23), _ = base_T_commanded.tolist()
        dx, dy, dz = b03 - a03, b13 - a13, b23 - a23
        across_x = a00 * dx + a10 * dy + a20 * dz
        across_y = a01 * dx + a11 * dy + a21 * dz
        trace = (a00 * b00 + a10 * b10 + a20 * b20) + (a01 * b01 + a11 * b11 + a21 * b21) \
            + (a02 * b02 + a12 * b12 + a22 * b22)
        angle = math.acos(min(1.0, max(-1.0, (trace - 1.0) / 2.0)))
        return math.hypot(across_x, across_y), angle

    def hold(self, base_T_measured: np.ndarray, base_T_commanded: np.ndarray) -> bool:
        """Whether the reference waits this period, from the measured and commanded probe poses (4, 4)."""
        p = self.params
        across, angle = self.lag(base_T_measured, base_T_commanded)
        if self.holding:
            self.holding = across > 0.5 * p.hold_lag_m or angle > 0.5 * p.hold_lag_rad
        else:
            self.holding = across > p.hold_lag_m or angle > p.hold_lag_rad
        self.held_s = self.held_s + self.period_s if self.holding else 0.0
        return self.holding

    @property
    def timed_out(self) -> bool:
        """The reference has waited longer than ``hold_timeout_s``: the robot cannot follow."""
        return self.held_s > self.params.hold_timeout_s


class ExitTrajectory:
    """A safety stop at ``t0_s``: LIFT back along the probe axis of ``base_T_from`` by the lift height, then
    RETRACT to ``base_T_start``, then DONE.

    Parameters
    ----------
    base_T_from : the pose the probe is commanded to when the stop is decided.
    base_T_start : where the robot retracts to.
    t0_s : time of the stop, s.
    params : lift height/speed and retract duration.
    """

    def __init__(self, base_T_from: np.ndarray, base_T_start: np.ndarray, t0_s: float, params: TrajectoryParams):
        self.base_T_from = np.asarray(base_T_from, float)
        self.base_T_start = np.asarray(base_T_start, float)
        self.lifted = along_axis(self.base_T_from, -params.lift_height_m)
        self.durations = {Phase.LIFT: params.lift_height_m / params.lift_speed_m_s,
                          Phase.RETRACT: point_to_point_s(self.lifted, self.base_T_start, params.retract_duration_s,
                                                          params)}
        self.starts = {Phase.LIFT: t0_s, Phase.RETRACT: t0_s + self.durations[Phase.LIFT]}
        self.end_s = self.starts[Phase.RETRACT] + self.durations[Phase.RETRACT]

    def sample(self, times_s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Phases (M,), poses (M, 4, 4) and zeros for s (M,) at ``times_s`` (all >= t0_s)."""
        t = np.asarray(times_s, float)
        phases = np.where(t < self.starts[Phase.RETRACT], Phase.LIFT,
                          np.where(t < self.end_s, Phase.RETRACT, Phase.DONE)).astype(np.int64)
        poses = np.tile(self.base_T_start, (len(t), 1, 1))
        _blend_segments(t, phases, poses, {Phase.LIFT: (self.base_T_from, self.lifted),
                                           Phase.RETRACT: (self.lifted, self.base_T_start)},
                        self.starts, self.durations)
        return phases, poses, np.zeros(len(t))
