"""Check a planned path against the robot BEFORE it moves: every waypoint reachable, within joint limits.

Inverse kinematics by damped least squares on pinocchio's frame Jacobian (local frame), warm-started
from the previous waypoint's solution so the whole path is one continuous joint-space branch. The arm
has 7 joints for a 6-DoF pose: the redundancy is spent, in the Jacobian's null space, on moving every
joint towards the middle of its range, so the solver does not run into a limit a better posture avoids. Joint limits are enforced while iterating (clamped, with a margin); a waypoint is refused when,
from the warm start and from the home posture, with the posture term and with minimum-norm steps alone,

- the pose cannot be reached (residual above the tolerance after the iterations), or
- reaching it needs a joint within ``limit_margin_rad`` of its limit.

The error names the waypoint (index, arc length, position) and the reason. Accepted paths are
remembered per process (:func:`check_path`): the repeated scans of one plan (an experiment's
repetitions) do not solve the same inverse kinematics again (~2 s per scan of the paper phantom).
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, replace

import numpy as np
import pinocchio as pin

from acquisition.robot_model import HOME_Q
from pipeline.errors import InputError
from pipeline.params import param


# check_path's accepted paths by the digest of their inputs, oldest first (this process only)
_ACCEPTED: dict[bytes, np.ndarray] = {}
_ACCEPTED_MAX = 32


class ReachabilityError(InputError):
    """A waypoint is out of reach or past a joint limit; the message names the waypoint and the fix."""


@dataclass(frozen=True)
class ReachabilityParams:
    """Inverse-kinematics settings of the pre-scan reachability check."""

    position_tolerance_m: float = param(1e-4, lo=1e-7, hi=0.01, doc="accepted position residual, m")
    rotation_tolerance_rad: float = param(1e-3, lo=1e-6, hi=0.1, doc="accepted rotation residual, rad")
    limit_margin_rad: float = param(0.1, lo=0.0, hi=0.5, doc="required distance from every joint limit, rad")
    damping: float = param(0.05, lo=1e-6, hi=10.0, doc="damped-least-squares damping (m, rad scale)")
    iterations: int = param(400, lo=1, hi=10000, doc="largest number of IK iterations per waypoint")
    posture_gain: float = param(0.1, lo=0.0, hi=1.0,
                                doc="null-space step towards mid-range joints per iteration, for the first half "
                                    "of the iterations (0: minimum-norm steps only)")
    check_offsets_m: tuple[float, ...] = param((0.0,), lo=-0.3, hi=0.3,
                                               doc="also check each waypoint moved by these distances along its "
                                                   "probe axis (e.g. the servo's bound), m")


@dataclass(frozen=True)
class IKResult:
    q: np.ndarray
    position_error_m: float
    rotation_error_rad: float
    converged: bool


def solve_ik(model: pin.Model, data: pin.Data, frame_id: int, base_T_target: np.ndarray, q_start: np.ndarray,
             params: ReachabilityParams, respect_limits: bool = True) -> IKResult:
    """Joint positions placing frame ``frame_id`` at ``base_T_target`` (4x4), starting from ``q_start``;
    ``respect_limits=False`` ignores the joint limits (to tell "out of reach" from "past a limit")."""
    target = pin.SE3(base_T_target[:3, :3], base_T_target[:3, 3])
    lo = model.lowerPositionLimit + params.limit_margin_rad if respect_limits else np.full(model.nq, -np.inf)
    hi = model.upperPositionLimit - params.limit_margin_rad if respect_limits else np.full(model.nq, np.inf)
    q = np.clip(np.asarray(q_start, float).copy(), lo, hi)
    middle = 0.5 * (model.lowerPositionLimit + model.upperPositionLimit)
    damping = params.damping**2 * np.eye(6)
    identity = np.eye(model.nv)
    for iteration in range(params.iterations):
        pin.forwardKinematics(model, data, q)
        current = pin.updateFramePlacement(model, data, frame_id)
        err = pin.log6(current.actInv(target)).vector
        posture = iteration < params.iterations // 2 and params.posture_gain > 0
        if (not posture and np.linalg.norm(err[:3]) < params.position_tolerance_m
                and np.linalg.norm(err[3:]) < params.rotation_tolerance_rad):
            break
        # d err / dq = -Jlog6(target^-1 current) J_local (pinocchio's IK example); step against it
        J = pin.Jlog6(target.actInv(current)) @ pin.computeFrameJacobian(model, data, q, frame_id, pin.LOCAL)
        J_pinv = J.T @ np.linalg.inv(J @ J.T + damping)
        dq = J_pinv @ err
        if posture:  # the first half; then converge on the pose alone (damping leaks the null space)
            dq += (identity - J_pinv @ J) @ (params.posture_gain * (middle - q))
        q = np.minimum(np.maximum(pin.integrate(model, q, dq), lo), hi)   # np.clip's result, 3 us sooner
    pin.forwardKinematics(model, data, q)
    current = pin.updateFramePlacement(model, data, frame_id)
    err = pin.log6(current.actInv(target)).vector
    pos, rot = float(np.linalg.norm(err[:3])), float(np.linalg.norm(err[3:]))
    return IKResult(q=q, position_error_m=pos, rotation_error_rad=rot,
                    converged=pos < params.position_tolerance_m and rot < params.rotation_tolerance_rad)


def check_path(model: pin.Model, data: pin.Data, frame_id: int, waypoints: np.ndarray, s_m: np.ndarray,
               q_start: np.ndarray, params: ReachabilityParams) -> np.ndarray:
    """Joint solutions (N, nq) for every waypoint (N, 4, 4); raises :class:`ReachabilityError` naming the
    first waypoint that is out of reach or needs a joint past its limit (minus the margin).

    The solutions of an accepted path are kept (per process, the last 32): the same model (its serialised
    kinematics, limits and inertias), frame, waypoints, start and settings return a copy of them without
    solving again; ``s_m`` only names a refused waypoint.
    """
    key = _inputs_digest(model, frame_id, waypoints, q_start, params)
    if key in _ACCEPTED:
        return _ACCEPTED[key].copy()
    solutions = []
    q = np.asarray(q_start, float)
    for i, base_T_probe in enumerate(waypoints):
        q, refusal = _check_waypoint(model, data, frame_id, base_T_probe, q, params)
        if refusal is not None:
            offset, reason = refusal
            where = (f"waypoint {i} (s = {s_m[i] * 1e3:.1f} mm, position "
                     f"{np.array2string(base_T_probe[:3, 3] + offset * base_T_probe[:3, 2], precision=3)} m"
                     + (f", moved {offset * 1e3:+.1f} mm along the probe axis" if offset else "") + ")")
            raise ReachabilityError(f"{where}: {reason}; move the phantom/patient within reach or replan "
                                    f"the path (the robot has not moved)")
        solutions.append(q)
    solutions = np.array(solutions)
    if len(_ACCEPTED) >= _ACCEPTED_MAX:
        del _ACCEPTED[next(iter(_ACCEPTED))]
    _ACCEPTED[key] = solutions.copy()
    return solutions


def _inputs_digest(model: pin.Model, frame_id: int, waypoints: np.ndarray, q_start: np.ndarray,
                   params: ReachabilityParams) -> bytes:
    """SHA-1 of everything :func:`check_path`'s solutions depend on (2 ms, mostly serialising the model)."""
    h = hashlib.sha1(model.saveToString().encode())
    for part in (np.int64(frame_id), np.ascontiguousarray(waypoints, float), np.ascontiguousarray(q_start, float)):
        h.update(part.tobytes())
    h.update(repr(params).encode())
    return h.digest()


def reachable_mask(model: pin.Model, data: pin.Data, frame_id: int, waypoints: np.ndarray, q_start: np.ndarray,
                   params: ReachabilityParams) -> tuple[np.ndarray, list[str]]:
    """Which waypoints (N, 4, 4) :func:`check_path` accepts when the refused ones are left out.

    The path is walked as :func:`check_path` walks it (each IK warm-started from the last accepted
    waypoint's solution), so the accepted waypoints, in order, pass :func:`check_path` from the same
    ``q_start``. Returns the mask (N,) bool and the reason for each refused waypoint, in order.
    """
    keep = np.zeros(len(waypoints), bool)
    reasons = []
    q = np.asarray(q_start, float)
    for i, base_T_probe in enumerate(waypoints):
        q_next, refusal = _check_waypoint(model, data, frame_id, base_T_probe, q, params)
        if refusal is None:
            keep[i], q = True, q_next
        else:
            reasons.append(refusal[1])
    return keep, reasons


def _check_waypoint(model: pin.Model, data: pin.Data, frame_id: int, base_T_probe: np.ndarray, q: np.ndarray,
                    params: ReachabilityParams) -> tuple[np.ndarray, tuple[float, str] | None]:
    """IK of one waypoint (and of it moved by each of ``params.check_offsets_m`` along its probe axis) from
    ``q``: (the solution at the first offset, None), or (q, (offset, reason)) for the first refused offset."""
    q_next = q
    for offset in params.check_offsets_m:
        target = base_T_probe.copy()
        target[:3, 3] += offset * base_T_probe[:3, 2]
        result = _first_converged(model, data, frame_id, target, q, params)
        if not result.converged:
            free = solve_ik(model, data, frame_id, target, q, params, respect_limits=False)
            near = _near_limit(model, result.q, params.limit_margin_rad) if free.converged else None
            reason = (f"it needs joint {near} past its limit" if near else
                      f"it is out of the robot's reach (residual {result.position_error_m * 1e3:.1f} mm, "
                      f"{np.rad2deg(result.rotation_error_rad):.1f} deg)")
            return q, (offset, reason)
        if offset == params.check_offsets_m[0]:
            q_next = result.q
    return q_next, None


def _first_converged(model: pin.Model, data: pin.Data, frame_id: int, base_T_target: np.ndarray, q: np.ndarray,
                     params: ReachabilityParams) -> IKResult:
    """IK of one pose from the warm start ``q``, then from the home posture (the warm start may sit in a poor
    posture), then both again with minimum-norm steps alone (``posture_gain`` 0, the branch the scan's posture
    reference follows, :mod:`acquisition.posture`): the mid-range posture term can pull a joint onto its
    margin where the pose needs it a little further, and the clamped steps then slide along that bound too
    slowly to converge within the iterations. Returns the first converged result, else the home posture's
    with the posture term (whose joint at its bound names the refusal)."""
    result = solve_ik(model, data, frame_id, base_T_target, q, params)
    if result.converged:
        return result
    home = solve_ik(model, data, frame_id, base_T_target, HOME_Q, params)
    if home.converged or params.posture_gain == 0:
        return home
    plain = replace(params, posture_gain=0.0)
    for q_start in (q, HOME_Q):
        result = solve_ik(model, data, frame_id, base_T_target, q_start, plain)
        if result.converged:
            return result
    return home


def _near_limit(model: pin.Model, q: np.ndarray, margin: float) -> str | None:
    """Name of the first joint at (within 1e-9 of) its margin-reduced limit, or None."""
    lo = model.lowerPositionLimit + margin
    hi = model.upperPositionLimit - margin
    at = np.flatnonzero((q <= lo + 1e-9) | (q >= hi - 1e-9))
    if not len(at):
        return None
    k = int(at[0])
    return f"{model.names[k + 1]} (q = {np.rad2deg(q[k]):.1f} deg, limit ±{np.rad2deg(model.upperPositionLimit[k]):.0f} deg)"
