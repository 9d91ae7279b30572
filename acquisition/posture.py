"""The reference posture of the SAIP null-space spring (:mod:`acquisition.saip`) in time.

The reference poses of the scan are resolved into joint postures by minimum-norm inverse kinematics
(:func:`acquisition.reachability.solve_ik` without its mid-range posture term), each knot warm-started from
the previous one and the first from the start posture: a continuous joint-space branch that follows the
reference with the least joint motion. (The pre-scan check's own solutions are not continuous: it
retries a waypoint from the home posture when the warm start fails, and a pass may start on another
branch than the last one ended on.) Between knots the posture is interpolated linearly in time.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pinocchio as pin

from acquisition.reachability import ReachabilityParams, solve_ik


def reference_postures(model: pin.Model, data: pin.Data, frame_id: int, times_s: np.ndarray,
                       base_T_refs: np.ndarray, q_start: np.ndarray, params: ReachabilityParams,
                       knot_period_s: float = 0.1) -> np.ndarray:
    """Postures (M, nq) rad for the reference poses (M, 4, 4) at increasing times (M,) s, from ``q_start``
    (the posture at ``times_s[0]``); knots every ``knot_period_s``. A knot whose IK does not converge keeps
    its best iterate (the reference is a posture to lean towards, not a pose)."""
    times_s = np.asarray(times_s, float)
    ik = replace(params, posture_gain=0.0, iterations=min(params.iterations, 50))
    step = max(1, int(round(knot_period_s / (times_s[1] - times_s[0])))) if len(times_s) > 1 else 1
    knots = np.unique(np.append(np.arange(0, len(times_s), step), len(times_s) - 1))
    q = np.asarray(q_start, float)
    knot_q = [q]
    for i in knots[1:]:
        q = solve_ik(model, data, frame_id, base_T_refs[i], q, ik).q
        knot_q.append(q)
    knot_q = np.array(knot_q)
    return np.stack([np.interp(times_s, times_s[knots], knot_q[:, j]) for j in range(knot_q.shape[1])], axis=1)
