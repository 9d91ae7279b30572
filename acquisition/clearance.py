"""Clearance of the arm to the bed: the signed distance of the arm's collision shapes to the bed slabs.

The arm's shapes are the URDF's ``<collision>`` geometry (cylinders per link, a box for the probe
holder), placed by pinocchio's forward kinematics; the bed is the four slabs around the breast hole of
:class:`acquisition.scene.SceneParams` (the slabs the MuJoCo scene draws). Distances are coal's (GJK,
and EPA for the penetration depth when shapes overlap), so the clearance is negative when a link is in
the bed. MuJoCo contacts are off in the scene, so this is what notices the arm touching the bed.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import coal
import numpy as np
import pinocchio as pin

from acquisition.robot_model import LINK_NAMES, URDF_PATH
from acquisition.scene import SceneParams, bed_slabs


@dataclass(frozen=True)
class Clearance:
    """The arm's closest approach to the bed at one configuration.

    distance_m : signed distance, m (< 0: the shapes overlap by that much).
    link : index into :data:`acquisition.robot_model.LINK_NAMES` of the closest link.
    """

    distance_m: float
    link: int

    @property
    def link_name(self) -> str:
        return LINK_NAMES[self.link]


class BedClearance:
    """Signed distance of the arm's collision shapes to the bed, per joint configuration.

    Parameters
    ----------
    scene : bed and hole geometry.
    urdf_path : the robot description (its collision shapes).
    """

    def __init__(self, scene: SceneParams, urdf_path: Path = URDF_PATH):
        self.model = pin.buildModelFromUrdf(str(urdf_path))
        self.geometry = pin.buildGeomFromUrdf(self.model, str(urdf_path), pin.GeometryType.COLLISION)
        arm = list(range(self.geometry.ngeoms))
        if not arm:
            raise ValueError(f"{urdf_path} has no <collision> shapes; add one per link to check the bed clearance")
        for i, (centre, size) in enumerate(bed_slabs(scene)):   # fixed to the universe (joint 0, frame 0)
            self.geometry.addGeometryObject(pin.GeometryObject(f"bed_{i}", 0, 0, pin.SE3(np.eye(3), centre),
                                                               coal.Box(*size)))
        bed = range(len(arm), self.geometry.ngeoms)
        for a in arm:
            for b in bed:
                self.geometry.addCollisionPair(pin.CollisionPair(a, b))
        self._pair_link = []
        for pair in self.geometry.collisionPairs:
            frame = self.model.frames[self.geometry.geometryObjects[pair.first].parentFrame].name
            if frame not in LINK_NAMES:
                raise ValueError(f"collision shape of {frame!r} in {urdf_path} is not on a link of LINK_NAMES")
            self._pair_link.append(LINK_NAMES.index(frame))
        self.data = self.model.createData()
        self.geometry_data = pin.GeometryData(self.geometry)

    def __call__(self, q: np.ndarray) -> Clearance:
        """The closest approach at joint angles q (7,), rad."""
        # pinocchio returns the index of the first pair at the smallest distance (np.argmin's choice)
        k = pin.computeDistances(self.model, self.data, self.geometry, self.geometry_data, np.asarray(q, float))
        return Clearance(float(self.geometry_data.distanceResults[k].min_distance), self._pair_link[k])
