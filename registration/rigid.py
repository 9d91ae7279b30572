"""Rigid registration of skin contact points (base frame) to the MRI skin (phantom frame) with open3d.

Start from the assumed ``base_T_phantom`` (the plan's) or from a global alignment (FPFH features +
RANSAC), then refine by point-to-plane ICP with a robust kernel over a coarse-to-fine schedule of
correspondence distances: far correspondences pull the estimate into the basin, near ones with a
tight kernel fix it without being dragged by outliers (deformed or mis-coupled points).

open3d's ICP runs on one thread (:func:`one_open3d_thread`): it sums each iteration's normal equations
by a TBB parallel reduction, whose partial sums join in whatever order the threads finish, so with two
threads the same points and start gave registrations differing at rounding level from call to call.
"""

from __future__ import annotations

from contextlib import contextmanager
from dataclasses import dataclass

import numpy as np
import open3d as o3d

from pipeline import se3
from registration.skin_target import SkinTarget

reg = o3d.pipelines.registration

DEFAULT_SCHEDULE_M = (0.03, 0.015, 0.008, 0.004, 0.002)


@dataclass(frozen=True, eq=False)
class RigidResult:
    """mri_T_base (4, 4); ICP fitness (inlier fraction) and inlier RMSE (m) at ``correspondence_m``;
    ``start`` names the initial alignment used (``"assumed"`` or ``"global"``)."""

    mri_T_base: np.ndarray
    fitness: float
    inlier_rmse_m: float
    correspondence_m: float
    start: str


@contextmanager
def one_open3d_thread():
    """Limit open3d to one thread (process-wide; on exit back to the count it allowed before), so that its
    reductions add in a fixed order: the same input gives the same bits."""
    previous = o3d.utility.get_max_threads()
    o3d.utility.set_max_threads(1)
    try:
        yield
    finally:
        o3d.utility.set_max_threads(previous)


def point_cloud(points_m: np.ndarray, normals: np.ndarray | None = None) -> o3d.geometry.PointCloud:
    """An open3d cloud of (N, 3) points with optional (N, 3) normals."""
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points_m, float)))
    if normals is not None:
        cloud.normals = o3d.utility.Vector3dVector(np.asarray(normals, float))
    return cloud


def robust_kernel(name: str, scale_m: float):
    """open3d robust loss: ``"tukey"``, ``"huber"`` or ``"none"`` (least squares), at scale ``scale_m``."""
    if name == "tukey":
        return reg.TukeyLoss(k=scale_m)
    if name == "huber":
        return reg.HuberLoss(k=scale_m)
    if name == "none":
        return reg.L2Loss()
    raise ValueError(f"unknown robust kernel {name!r}; use 'tukey', 'huber' or 'none'")


def refine_point_to_plane(source: o3d.geometry.PointCloud, target: SkinTarget, mri_T_base: np.ndarray,
                          schedule_m: tuple[float, ...] = DEFAULT_SCHEDULE_M, kernel: str = "tukey",
                          kernel_ratio: float = 0.5, max_iterations: int = 30) -> tuple[np.ndarray, object]:
    """Point-to-plane ICP over the correspondence distances ``schedule_m`` (m, decreasing), each stage
    with the robust ``kernel`` at ``kernel_ratio`` x the distance. Returns mri_T_base and the last
    open3d result."""
    T = np.asarray(mri_T_base, float)
    result = None
    criteria = reg.ICPConvergenceCriteria(relative_fitness=1e-7, relative_rmse=1e-7, max_iteration=max_iterations)
    for distance in schedule_m:
        estimation = reg.TransformationEstimationPointToPlane(robust_kernel(kernel, kernel_ratio * distance))
        with one_open3d_thread():
            result = reg.registration_icp(source, target.cloud, distance, T, estimation, criteria)
        T = np.asarray(result.transformation)
    return T, result


def point_to_point_icp(points_m: np.ndarray, target: SkinTarget, mri_T_base: np.ndarray,
                       correspondence_m: float = 0.02, max_iterations: int = 100) -> RigidResult:
    """Plain point-to-point ICP (least squares, one correspondence distance): the obvious alternative."""
    with one_open3d_thread():
        result = reg.registration_icp(point_cloud(points_m), target.cloud, correspondence_m,
                                      np.asarray(mri_T_base, float), reg.TransformationEstimationPointToPoint(),
                                      reg.ICPConvergenceCriteria(1e-7, 1e-7, max_iterations))
    return RigidResult(np.asarray(result.transformation), float(result.fitness), float(result.inlier_rmse),
                       correspondence_m, "assumed")


def global_alignment(points_m: np.ndarray, outward_normals: np.ndarray, target: SkinTarget,
                     voxel_m: float = 0.004, seed: int = 0) -> np.ndarray:
    """mri_T_base from FPFH feature matching + RANSAC, independent of any assumed pose."""
    source = point_cloud(points_m, outward_normals).voxel_down_sample(voxel_m)
    goal = target.cloud.voxel_down_sample(voxel_m)
    search = o3d.geometry.KDTreeSearchParamHybrid(radius=5 * voxel_m, max_nn=100)
    source_features = reg.compute_fpfh_feature(source, search)
    goal_features = reg.compute_fpfh_feature(goal, search)
    o3d.utility.random.seed(int(seed) % 2**31)
    result = reg.registration_ransac_based_on_feature_matching(
        source, goal, source_features, goal_features, False, 2 * voxel_m,
        reg.TransformationEstimationPointToPoint(False), 3,
        [reg.CorrespondenceCheckerBasedOnEdgeLength(0.9), reg.CorrespondenceCheckerBasedOnDistance(2 * voxel_m)],
        reg.RANSACConvergenceCriteria(200_000, 0.999))
    return np.asarray(result.transformation)


def symmetry_turns(target: SkinTarget) -> list[np.ndarray]:
    """The identity and the turns by 180 deg about the skin's three principal axes through its centroid
    (MRI frame, 4x4 each): the poses a nearly symmetric skin cannot tell apart by shape."""
    v = target.vertices_m
    centre = v.mean(axis=0)
    _, axes = np.linalg.eigh(np.cov((v - centre).T))
    C = se3.make(translation=centre)
    return [np.eye(4)] + [C @ se3.make(se3.rotation_about(axes[:, i], np.pi)) @ se3.inv(C) for i in range(3)]


def register_rigid(points_m: np.ndarray, outward_normals: np.ndarray, target: SkinTarget,
                   assumed_mri_T_base: np.ndarray | None, start: str = "auto",
                   schedule_m: tuple[float, ...] = DEFAULT_SCHEDULE_M, kernel: str = "tukey",
                   kernel_ratio: float = 0.5, max_iterations: int = 30, min_fitness: float = 0.9,
                   seed: int = 0, max_correction_deg: float = 45.0, max_correction_m: float = 0.1) -> RigidResult:
    """Register contact points (N, 3, base frame) to the skin target; returns mri_T_base.

    ``start``: ``"assumed"`` refines from ``assumed_mri_T_base``; ``"global"`` from a global alignment and
    its turns by 180 deg about the skin's principal axes (:func:`symmetry_turns`: a breast is nearly
    symmetric, so features alone cannot tell upright from turned over); ``"auto"`` from the assumed pose,
    falling back to the global starts when the result's fitness at the finest distance is below
    ``min_fitness`` or it turned the assumed pose by more than ``max_correction_deg`` (the assumed pose
    was too far). The best fit wins; fits within 0.005 of it are tied,
    and the tie goes to the one closest in rotation to the assumed pose. With ``"auto"``, the fits that
    move the assumed pose by more than ``max_correction_m`` / ``max_correction_deg`` (an implausible
    correction, e.g. a skin that also fits turned over) compete only when no other fit is left.
    """
    if start not in ("assumed", "global", "auto"):
        raise ValueError(f"unknown registration start {start!r}; use 'assumed', 'global' or 'auto'")
    if assumed_mri_T_base is None and start != "global":
        start = "global"
    source = point_cloud(points_m)

    def refined(name: str, init: np.ndarray) -> RigidResult:
        T, last = refine_point_to_plane(source, target, init, schedule_m, kernel, kernel_ratio, max_iterations)
        return RigidResult(T, float(last.fitness), float(last.inlier_rmse), schedule_m[-1], name)

    results = []
    if start in ("assumed", "auto"):
        results.append(refined("assumed", se3.check_rigid(assumed_mri_T_base, "assumed mri_T_base")))
    if start == "global" or start == "auto" and (results[0].fitness < min_fitness or np.rad2deg(
            se3.distance(se3.inv(results[0].mri_T_base), se3.inv(assumed_mri_T_base))[1]) > max_correction_deg):
        aligned = global_alignment(points_m, outward_normals, target, seed=seed)
        results += [refined("global", turn @ aligned) for turn in symmetry_turns(target)]
    if start == "auto":
        plausible = [r for r in results if _plausible(r.mri_T_base, assumed_mri_T_base, max_correction_m,
                                                      max_correction_deg)]
        results = plausible or results
    best = max(r.fitness for r in results)
    tied = [r for r in results if r.fitness >= best - 0.005]
    if assumed_mri_T_base is None:
        return min(tied, key=lambda r: r.inlier_rmse_m)
    return min(tied, key=lambda r: se3.distance(se3.inv(r.mri_T_base), se3.inv(assumed_mri_T_base))[1])


def _plausible(mri_T_base: np.ndarray, assumed_mri_T_base: np.ndarray, max_correction_m: float,
               max_correction_deg: float) -> bool:
    """Whether ``mri_T_base`` moves the assumed phantom pose by at most the plausible correction."""
    translation_m, rotation_rad = se3.distance(se3.inv(assumed_mri_T_base), se3.inv(mri_T_base))
    return translation_m <= max_correction_m and np.rad2deg(rotation_rad) <= max_correction_deg


def refine_in_subspace(points_m: np.ndarray, target: SkinTarget, mri_T_base: np.ndarray, basis: np.ndarray,
                       centre_m: np.ndarray, length_m: float, kernels_m: tuple[float, ...],
                       iterations: int = 30) -> np.ndarray:
    """Point-to-plane Gauss-Newton (Tukey-weighted at each of ``kernels_m`` in turn, coarse to fine; exact
    closest points on the mesh) that moves the base
    points only along the columns of ``basis`` (6, k): twists (t, w L) about ``centre_m`` with rotations
    scaled by ``length_m``, as :mod:`registration.observability` gives them. Directions outside the basis
    keep their value of ``mri_T_base``: an under-constrained registration fixes only what it can."""
    T = np.asarray(mri_T_base, float)
    if basis.shape[1] == 0:
        return T
    C = se3.make(translation=centre_m)
    for kernel_m in kernels_m:
        T = _gauss_newton_in_subspace(points_m, target, T, basis, C, centre_m, length_m, kernel_m, iterations)
    return T


def _gauss_newton_in_subspace(points_m, target, T, basis, C, centre_m, length_m, kernel_m, iterations):
    for _ in range(iterations):
        mapped = se3.apply(T, points_m)
        closest, normals = target.closest(mapped)
        r = ((mapped - closest) * normals).sum(axis=1)
        m = normals @ T[:3, :3]                                   # normals in base coordinates
        J = np.hstack([m, np.cross(points_m - centre_m, m) / length_m]) @ basis
        w = np.where(np.abs(r) < kernel_m, (1 - (r / kernel_m) ** 2) ** 2, 0.0)
        H = J.T @ (w[:, None] * J)
        if not np.isfinite(H).all() or np.linalg.matrix_rank(H) < basis.shape[1]:
            break
        x = basis @ np.linalg.solve(H, -J.T @ (w * r))
        x[3:] /= length_m
        T = T @ C @ se3.exp(x) @ se3.inv(C)
        if np.linalg.norm(x[:3]) < 1e-9 and np.linalg.norm(x[3:]) < 1e-9:
            break
    return T
