"""The reference posture of the SAIP null-space spring (:mod:`acquisition.saip`) in time.

The reference poses of the scan are resolved into joint postures by minimum-norm inverse kinematics
(:func:`acquisition.reachability.solve_ik` without its mid-range posture term), each knot warm-started from
the previous one and the first from the start posture: a continuous joint-space branch that follows the
reference with the least joint motion. (The pre-scan check's own solutions are not continuous: it
retries a waypoint from the home posture when the warm start fails, and a pass may start on another
branch than the last one ended on.) Between knots the posture is interpolated linearly in time. Where the
reference is a joint-space transit between passes (:mod:`acquisition.joint_transit`), the posture is the
transit's own, and the branch continues from where it ends.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pinocchio as pin

from acquisition.reachability import ReachabilityParams, solve_ik


def reference_postures(model: pin.Model, data: pin.Data, frame_id: int, times_s: np.ndarray,
                       base_T_refs: np.ndarray, q_start: np.ndarray, params: ReachabilityParams,
                       knot_period_s: float = 0.1, given: np.ndarray | None = None) -> np.ndarray:
    """Postures (M, nq) rad for the reference poses (M, 4, 4) at increasing times (M,) s, from ``q_start``
    (the posture at ``times_s[0]``); knots every ``knot_period_s``. A knot whose IK does not converge keeps
    its best iterate (the reference is a posture to lean towards, not a pose). ``given`` (M, nq): postures
    that hold where their rows are finite (a joint-space transit), NaN elsewhere; the first and last
    instant of each run of them are knots, so the IK resumes from the run's end."""
    times_s = np.asarray(times_s, float)
    ik = replace(params, posture_gain=0.0, iterations=min(params.iterations, 50))
    step = max(1, int(round(knot_period_s / (times_s[1] - times_s[0])))) if len(times_s) > 1 else 1
    knots = np.append(np.arange(0, len(times_s), step), len(times_s) - 1)
    fixed = np.zeros(len(times_s), bool) if given is None else np.isfinite(given).all(axis=1)
    edges = np.flatnonzero(np.diff(fixed.astype(np.int8)))
    knots = np.unique(np.concatenate([knots, edges, edges + 1]))
    q = np.asarray(q_start, float)
    knot_q = [q]
    for i in knots[1:]:
        q = given[i] if fixed[i] else solve_ik(model, data, frame_id, base_T_refs[i], q, ik).q
        knot_q.append(q)
    knot_q = np.array(knot_q)
    postures = np.stack([np.interp(times_s, times_s[knots], knot_q[:, j]) for j in range(knot_q.shape[1])], axis=1)
    if given is not None:
        postures[fixed] = given[fixed]
    return postures
