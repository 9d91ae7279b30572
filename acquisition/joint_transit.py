"""Transits between the passes of a multi-pass scan, planned in joint space.

Between pass k's lifted pose and pass k+1's hover pose the probe swings around the breast (up to ~1.5
rad). Interpolated in Cartesian space (linear position, slerp), the poses in between need not have a
posture inside the joint limits on the arm's branch: on the breast default with smoothed skin normals a
pass ends with A5 in its limit spring, the slerp to the next pass needs A5 further, the limit spring
fills E_max and the arm coasts into the bed. The joint limits form a box, and a straight line between two
postures inside the box stays inside it. A :class:`JointTransit` therefore moves along straight
joint-space lines with a minimum-jerk profile (zero velocity and acceleration at each end); the
Cartesian reference the SAIP spring pulls to is its forward kinematics and the null-space posture
reference (:mod:`acquisition.posture`) is the line itself. The scan loop and the controller are
unchanged: a transit is one more way of filling the APPROACH phase of the reference
(:class:`acquisition.trajectory.ScanTrajectory`).

Its postures (:func:`joint_transits`):

- from: the posture reference at the end of pass k's LIFT, the minimum-norm IK branch the arm follows
  (without the null-space spring, within 0.03-0.05 rad at four of the five transits of the breast
  default's two plans, 0.31 rad where it drifted into A5's limit spring) and the null-space spring holds
  it on (:func:`acquisition.posture.reference_postures`, on the control ticks the scan loop uses, so that
  the loop's own posture reference reaches exactly this posture there);
- to: where that branch would arrive along the Cartesian approach, solved onto the hover pose with
  minimum-norm steps and kept out of the SAIP's joint-limit springs (``saip.joint_limit_margin_rad``):
  the posture the arm would have reached, without the postures past a limit on the way; failing that,
  the IK from the pre-scan check's posture of the next pass's first waypoint;
- a line whose arm would pass closer to the bed than ``transit_bed_clearance_m`` (its link shapes at
  samples along it, :class:`acquisition.clearance.BedClearance`) is replaced by two, through the scan's
  start posture (under the breast, away from the bed); where that is not clear either (or the hover pose
  has no posture in the margin) the approach stays Cartesian. On the breast default the direct line
  from pass 2 to pass 3 would take the probe holder 26 mm into the bed.

The end postures' residual from the end poses is blended out along the transit, so it starts and ends
exactly at the lifted and hover poses (< 0.1 mm on the breast default, but 1.7 mm / 0.4 deg at the
lifted pose before its third transit, where the posture reference holds A6 at the check's margin).
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from acquisition.clearance import BedClearance
from acquisition.posture import reference_postures
from acquisition.reachability import ReachabilityParams, solve_ik
from acquisition.robot_model import RobotModel
from acquisition.trajectory import MINIMUM_JERK_PEAK_RATE, MultiPassTrajectory, Phase, TrajectoryParams, minimum_jerk
from pipeline import se3

# The hover postures are solved with this many times the check's iterations: a joint held at its clamp (A6
# along the breast default's passes) slows the damped least squares (400: 0.1 mm left after one solve).
_ITERATIONS_FACTOR = 5
# Samples per line at which its probe rotation rate and its bed clearance are evaluated.
_LINE_SAMPLES = 64


class JointTransit:
    """Minimum-jerk moves along straight joint-space lines through ``knots``, one after the other.

    Parameters
    ----------
    robot : the arm's model (forward kinematics of the probe frame).
    knots : (K, 7) postures, rad, K >= 2: the first and last are the ends.
    durations_s : (K - 1,) duration of each line, s.
    base_T_from, base_T_to : (4, 4) the poses the transit starts and ends at (the end postures' forward
        kinematics within the IK's residual, which is blended out along the transit).
    """

    def __init__(self, robot: RobotModel, knots: np.ndarray, durations_s: np.ndarray, base_T_from: np.ndarray,
                 base_T_to: np.ndarray):
        self.robot = robot
        self.knots = np.asarray(knots, float)
        self.durations_s = np.asarray(durations_s, float)
        self.knot_times_s = np.concatenate([[0.0], np.cumsum(self.durations_s)])
        self.duration_s = float(self.knot_times_s[-1])
        self.base_T_from = np.asarray(base_T_from, float)
        self.base_T_to = np.asarray(base_T_to, float)
        # what the end postures' forward kinematics miss of the end poses (probe frame)
        self._residuals = np.stack([se3.inv(robot.base_T_probe(self.knots[0])) @ self.base_T_from,
                                    se3.inv(robot.base_T_probe(self.knots[-1])) @ self.base_T_to])

    @property
    def q_from(self) -> np.ndarray:
        return self.knots[0]

    @property
    def q_to(self) -> np.ndarray:
        return self.knots[-1]

    def postures(self, t_s: np.ndarray) -> np.ndarray:
        """Joint postures (M, 7) rad at times ``t_s`` (M,) s from the transit's start (clamped to it)."""
        t = np.clip(np.atleast_1d(np.asarray(t_s, float)), 0.0, self.duration_s)
        k = np.clip(np.searchsorted(self.knot_times_s, t, side="right") - 1, 0, len(self.durations_s) - 1)
        u = minimum_jerk((t - self.knot_times_s[k]) / self.durations_s[k])
        return self.knots[k] + u[:, None] * (self.knots[k + 1] - self.knots[k])

    def poses(self, t_s: np.ndarray) -> np.ndarray:
        """Probe poses base_T_probe (M, 4, 4): forward kinematics of :meth:`postures` with the end residuals
        blended out (exactly ``base_T_from`` at 0 and ``base_T_to`` at the duration)."""
        t = np.atleast_1d(np.asarray(t_s, float))
        blend = minimum_jerk(t / self.duration_s)
        correction = se3.interpolate(self._residuals, np.array([0.0, 1.0]), blend)
        return np.stack([self.robot.base_T_probe(q) for q in self.postures(t)]) @ correction


def transit_duration_s(robot: RobotModel, q_from: np.ndarray, q_to: np.ndarray, minimum_s: float,
                       params: TrajectoryParams) -> float:
    """Duration of the minimum-jerk line from ``q_from`` to ``q_to`` (7,) rad: ``minimum_s``, or longer so
    that at the profile's peak no joint turns faster than ``max_rotation_rate_rad_s`` (nor its velocity
    limit) and the probe not either (the SAIP kinetic budget, as for the Cartesian phases), s.

    The probe's rotation along the line is not uniform (it is forward kinematics of the line): its rate
    per unit of the line is taken between :data:`_LINE_SAMPLES` + 1 postures, each at the profile's peak.
    """
    q_from, q_to = np.asarray(q_from, float), np.asarray(q_to, float)
    joint_rate = np.minimum(params.max_rotation_rate_rad_s, robot.dq_max)
    joint_s = MINIMUM_JERK_PEAK_RATE * float(np.max(np.abs(q_to - q_from) / joint_rate))
    rotations = np.stack([robot.base_T_probe(q)[:3, :3] for q in _line(q_from, q_to)])
    relative = np.einsum("nji,njk->nik", rotations[:-1], rotations[1:])
    angles = np.arccos(np.clip((np.trace(relative, axis1=1, axis2=2) - 1.0) / 2.0, -1.0, 1.0))
    probe_s = MINIMUM_JERK_PEAK_RATE * float(np.max(angles)) * _LINE_SAMPLES / params.max_rotation_rate_rad_s
    return max(minimum_s, joint_s, probe_s)


def joint_transits(robot: RobotModel, trajectory: MultiPassTrajectory, q_start: np.ndarray,
                   waypoint_postures: np.ndarray, period_s: float, ik: ReachabilityParams,
                   limit_margin_rad: float, bed: BedClearance) -> list[JointTransit | None]:
    """One transit per pass boundary of ``trajectory`` (planned with Cartesian approaches), from pass k's
    lifted pose to pass k+1's hover pose (the module docstring says how).

    Parameters
    ----------
    robot : the arm's model.
    trajectory : the multi-pass reference without transits (its passes' poses and timing).
    q_start : (7,) the posture the scan starts at, rad.
    waypoint_postures : (N, 7) the pre-scan check's IK solutions of the plan's waypoints
        (:func:`acquisition.reachability.check_path`).
    period_s : the control period (the ticks the posture reference is resolved on), s.
    ik : the settings of the posture reference's IK (:class:`acquisition.scan_loop.ClosedLoopScan`'s
        ``posture_ik``) and of the hover postures' (tolerances, iterations, posture gain).
    limit_margin_rad : the hover postures keep this far from every joint limit (the SAIP's limit springs
        start there), rad.
    bed : the arm's clearance to the bed.

    Returns one entry per pass boundary: the transit, or None where the hover pose has no posture within
    the margin or no route keeps ``transit_bed_clearance_m`` from the bed (that approach stays Cartesian).
    """
    params = trajectory.params
    hover_ik = replace(ik, limit_margin_rad=limit_margin_rad, iterations=_ITERATIONS_FACTOR * ik.iterations,
                       check_offsets_m=(0.0,))
    firsts = np.flatnonzero(np.diff(trajectory.segment)) + 1       # first waypoint of passes 1, 2, ...
    transits: list[JointTransit | None] = [None] * (len(trajectory.passes) - 1)
    for k in range(len(transits)):
        planned = MultiPassTrajectory(trajectory.waypoints, trajectory.s_m, trajectory.segment,
                                      trajectory.base_T_start, params, transits)
        # the control ticks up to the last one before pass k+1 starts (np.arange's ticks are i * period,
        # the scan loop's ticks too), and the posture reference there
        ticks = np.arange(0.0, planned.t_offsets_s[k + 1] - 1e-9, period_s)
        _, refs, _ = planned.sample(ticks)
        q_from = reference_postures(robot.model, robot.data, robot.probe_frame, ticks, refs, q_start, ik,
                                    given=planned.transit_postures(ticks))[-1]
        previous, following = planned.passes[k], planned.passes[k + 1]
        # where that branch would arrive at the hover pose along the Cartesian approach
        approach = np.arange(0.0, following.durations[Phase.APPROACH] + period_s / 2, period_s)
        _, refs, _ = following.sample(approach)
        q_arrival = reference_postures(robot.model, robot.data, robot.probe_frame, approach, refs, q_from, ik)[-1]
        q_to = _hover_posture(robot, following.hover, q_arrival, waypoint_postures[firsts[k]], hover_ik)
        knots = None if q_to is None else clear_route(bed, q_from, q_to, q_start, params.transit_bed_clearance_m)
        if knots is None:
            continue          # no hover posture in the margin, or no clear line: this transit stays Cartesian
        durations = [transit_duration_s(robot, a, b, params.approach_duration_s / (len(knots) - 1), params)
                     for a, b in zip(knots[:-1], knots[1:])]
        transits[k] = JointTransit(robot, np.array(knots), np.array(durations), previous.lifted, following.hover)
    return transits


def _line(q_from: np.ndarray, q_to: np.ndarray) -> np.ndarray:
    """:data:`_LINE_SAMPLES` + 1 postures (n, 7) evenly along the line from ``q_from`` to ``q_to``."""
    return q_from + np.linspace(0.0, 1.0, _LINE_SAMPLES + 1)[:, None] * (q_to - q_from)


def _hover_posture(robot: RobotModel, base_T_hover: np.ndarray, q_arrival: np.ndarray, q_check: np.ndarray,
                   ik: ReachabilityParams) -> np.ndarray | None:
    """The hover pose's posture (7,): minimum-norm IK from ``q_arrival``, else IK from the check's posture
    ``q_check`` with the mid-range term, within the limits' margin; None if neither converges."""
    for q_warm, settings in ((q_arrival, replace(ik, posture_gain=0.0)), (q_check, ik)):
        result = solve_ik(robot.model, robot.data, robot.probe_frame, base_T_hover, q_warm, settings)
        if result.converged:
            return result.q
    return None


def clear_route(bed: BedClearance, q_from: np.ndarray, q_to: np.ndarray, q_via: np.ndarray,
                clearance_m: float) -> list[np.ndarray] | None:
    """The postures of a transit from ``q_from`` to ``q_to`` (7,) rad whose lines keep ``clearance_m`` from
    the bed (at :data:`_LINE_SAMPLES` + 1 postures each): the two ends, else the ends through ``q_via``
    (the scan's start posture), else None."""
    for route in ([q_from, q_to], [q_from, q_via, q_to]):
        if all(bed(q).distance_m >= clearance_m for a, b in zip(route[:-1], route[1:]) for q in _line(a, b)):
            return route
    return None
