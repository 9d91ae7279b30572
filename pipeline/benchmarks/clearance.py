"""``rbus bench clearance``: the arm-bed clearance check per image frame (:mod:`acquisition.clearance`).

The project's :class:`acquisition.clearance.BedClearance` (pinocchio's ``computeDistances`` over every
arm-shape / bed-slab pair, one C++ call) against the obvious alternative: the same shapes placed by
pinocchio and a Python loop calling coal's ``distance`` per pair. Both on the same postures (the home
posture perturbed by up to 0.3 rad per joint, seeded), in the default breast scene; the median time per
posture, their ratio, the largest difference of the two distances, and the check's share of a 24 Hz
frame period.
"""

from __future__ import annotations

import coal
import numpy as np
import pinocchio as pin

from acquisition.clearance import BedClearance
from acquisition.robot_model import HOME_Q
from pipeline.bench import median_seconds, note
from pipeline.config import load_config


def _per_pair(clearance: BedClearance, q: np.ndarray) -> float:
    """The smallest signed distance by a Python loop of coal.distance over the collision pairs."""
    geometry, data = clearance.geometry, clearance.geometry_data
    pin.forwardKinematics(clearance.model, clearance.data, q)
    pin.updateGeometryPlacements(clearance.model, clearance.data, geometry, data)
    request, result = coal.DistanceRequest(), coal.DistanceResult()
    best = np.inf
    for pair in geometry.collisionPairs:
        a, b = pair.first, pair.second
        result.clear()
        d = coal.distance(geometry.geometryObjects[a].geometry, coal.Transform3s(data.oMg[a].rotation, data.oMg[a].translation),
                          geometry.geometryObjects[b].geometry, coal.Transform3s(data.oMg[b].rotation, data.oMg[b].translation),
                          request, result)
        best = min(best, d)
    return best


def run(repeat: int | None = None, quick: bool = False) -> dict:
    repeat = repeat or (3 if quick else 7)
    clearance = BedClearance(load_config().scene)
    rng = np.random.default_rng(0)
    postures = [HOME_Q + rng.uniform(-0.3, 0.3, 7) for _ in range(20 if quick else 100)]
    note(f"clearance: {len(postures)} postures, {len(clearance.geometry.collisionPairs)} shape pairs")
    ours = median_seconds(lambda: [clearance(q) for q in postures], repeat=repeat) / len(postures)
    loop = median_seconds(lambda: [_per_pair(clearance, q) for q in postures], repeat=repeat) / len(postures)
    difference = max(abs(clearance(q).distance_m - _per_pair(clearance, q)) for q in postures)
    return {"postures": len(postures), "pairs": len(clearance.geometry.collisionPairs),
            "bed_clearance_s": ours, "python_pair_loop_s": loop, "speedup": loop / ours,
            "max_difference_m": float(difference), "share_of_24hz_frame": ours * 24.0}
