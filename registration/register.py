"""The registration of a scan to the MRI skin, and its evaluation against simulation truth where there is some.

Contact points (shifted back by the measured indentation along the probe axis) -> rigid ICP -> the
points re-shifted along the MRI skin normal at the estimate (the direction scan.h5's indentation is
measured in) and the fit refined, ``normal_passes`` times -> observability check at the result.

When the contact points cannot fix all six degrees of freedom, the result says so and which directions,
and the estimate is refitted from the assumed pose moving only along the directions the points fix (too
few points: the assumed pose entirely), instead of reporting whatever ICP slid to along the others.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline import se3
from pipeline.params import param
from pipeline.store.scan import Scan
from registration import metrics, observability, rigid
from registration.contact_points import ContactError, ContactPoints, contact_points, shift_along_normals
from registration.skin_target import SkinTarget

ASSUMED_POSE_ATTR = "assumed_base_T_phantom"  # scan attribute: the assumed (planning) pose, JSON 4x4, metres


@dataclass(frozen=True)
class RegisterParams:
    """Parameters of ``rbus register`` (config section ``[register]``), SI units."""

    start: str = param("auto", choices=("auto", "assumed", "global"),
                       doc="initial alignment: the assumed base_T_phantom, a global FPFH+RANSAC one, or auto")
    schedule_m: tuple[float, ...] = param((0.03, 0.015, 0.008, 0.004, 0.002), lo=1e-4, hi=0.2,
                                          doc="ICP correspondence distances, coarse to fine, m")
    kernel: str = param("tukey", choices=("tukey", "huber", "none"), doc="robust ICP kernel")
    kernel_ratio: float = param(0.5, lo=0.05, hi=5.0, doc="kernel scale / correspondence distance")
    max_iterations: int = param(30, lo=1, hi=1000, doc="ICP iterations per schedule stage")
    min_fitness: float = param(0.9, lo=0.0, hi=1.0, doc="auto start: below this fitness try the global start")
    target_spacing_m: float = param(0.001, lo=1e-4, hi=0.01, doc="spacing of the sampled MRI skin target, m")
    voxel_m: float = param(0.001, lo=0.0, hi=0.01, doc="voxel size the contact points are thinned to, m (0: none)")
    coupling_band_m: tuple[float, float] = param((0.005, 0.015), lo=0.0, hi=0.2,
                                                 doc="depths under the face whose mean confidence decides coupling, m")
    coupling_threshold: float = param(0.9, lo=0.0, hi=1.0, doc="mean band confidence above which a line is coupled")
    line_stride: int = param(4, lo=1, hi=256, doc="use every n-th scan line")
    correct_indentation: bool = param(True, doc="shift contact points back by the measured indentation")
    indentation_direction: str = param("normal", choices=("normal", "probe_axis"),
                                       doc="direction the indentation is measured in: the skin normal (scan.h5's "
                                           "contact-model depth) or the probe axis (a depth along the beam)")
    normal_passes: int = param(2, lo=0, hi=10, doc="re-shifts along the MRI skin normal, each refined by the "
                                                    "last two schedule stages")
    min_points: int = param(50, lo=6, hi=10**7, doc="fewer contact points than this is under-constrained")
    min_eigenvalue: float = param(5e-4, lo=0.0, hi=1.0, doc="normalised Hessian eigenvalue below which a direction is free")
    max_predicted_error_m: float = param(0.0005, lo=0.0, hi=1.0,
                                         doc="a direction the data fix worse than this in translation (residual / "
                                             "sqrt(eigenvalue x frames)), m, is free")
    max_predicted_rotation_deg: float = param(0.5, lo=0.0, hi=90.0,
                                              doc="a direction the data fix worse than this in rotation, deg, is free")
    min_radius_m: float = param(0.02, lo=0.0, hi=1.0,
                                doc="a contact patch of smaller RMS radius leaves its rotations free, m")
    max_correction_m: float = param(0.1, lo=0.0, hi=10.0,
                                    doc="a correction of the assumed pose beyond this translation is implausible, m")
    max_correction_deg: float = param(45.0, lo=0.0, hi=180.0,
                                      doc="a correction beyond this rotation is implausible (e.g. a symmetric skin flipped), deg")
    success_translation_m: float = param(0.0005, lo=0.0, hi=0.1, doc="success: pose translation error below, m")
    success_rotation_deg: float = param(0.5, lo=0.0, hi=90.0, doc="success: pose rotation error below, deg")
    success_tre_m: float = param(0.001, lo=0.0, hi=0.1, doc="success: lesion TRE below, m")
    montecarlo_trials: int = param(100, lo=1, hi=100000, doc="random initial errors in the Monte Carlo")
    montecarlo_translation_m: float = param(0.01, lo=0.0, hi=0.2, doc="Monte Carlo: largest initial translation, m")
    montecarlo_rotation_deg: float = param(10.0, lo=0.0, hi=90.0, doc="Monte Carlo: largest initial rotation, deg")


@dataclass(frozen=True, eq=False)
class Registration:
    """mri_T_base (4, 4): the result (phantom = MRI coordinates); icp: the unrestricted ICP result;
    observability: at the ICP estimate; contacts: the (thinned) contact points used;
    assumed_mri_T_base: the start, or None; implausible: why the correction of the assumed pose is
    not believable (empty when it is)."""

    mri_T_base: np.ndarray
    icp: rigid.RigidResult
    observability: observability.Observability
    contacts: ContactPoints
    assumed_mri_T_base: np.ndarray | None
    implausible: str = ""

    @property
    def status(self) -> str:
        if not self.observability.constrained:
            return "under-constrained"
        return "implausible" if self.implausible else "registered"

    @property
    def correction(self) -> dict | None:
        """How far the result moved the assumed phantom pose (translation mm, rotation deg), or None."""
        if self.assumed_mri_T_base is None:
            return None
        return metrics.pose_error(self.mri_T_base, se3.inv(self.assumed_mri_T_base))


def thin(contacts: ContactPoints, voxel_m: float) -> ContactPoints:
    """Keep one contact point per ``voxel_m`` cube (the first); 0 keeps all."""
    if voxel_m <= 0 or not len(contacts):
        return contacts
    keys = np.floor(contacts.points_m / voxel_m).astype(np.int64)
    _, first = np.unique(keys, axis=0, return_index=True)
    keep = np.sort(first)
    return contacts.subset(keep)


def register_contacts(contacts: ContactPoints, target: SkinTarget, assumed_mri_T_base: np.ndarray | None,
                      params: RegisterParams = RegisterParams(), seed: int = 0) -> Registration:
    """Register contact points (base frame) to the skin target; see the module docstring."""
    if len(contacts) < 6:
        if assumed_mri_T_base is None:
            raise ContactError(f"only {len(contacts)} coupled contact points and no assumed base_T_phantom: "
                               f"nothing to register; scan with the probe coupled to the skin")
        obs = observability.analyse(contacts.points_m, -contacts.probe_axis, params.min_points, params.min_eigenvalue)
        icp = rigid.RigidResult(np.asarray(assumed_mri_T_base, float), 0.0, float("nan"), params.schedule_m[-1], "assumed")
        return Registration(icp.mri_T_base, icp, obs, contacts, assumed_mri_T_base)
    icp = rigid.register_rigid(contacts.points_m, -contacts.probe_axis, target, assumed_mri_T_base, params.start,
                               params.schedule_m, params.kernel, params.kernel_ratio, params.max_iterations,
                               params.min_fitness, seed, params.max_correction_deg, params.max_correction_m)
    if params.indentation_direction == "normal" and contacts.indentation_source != "none":
        for _ in range(params.normal_passes):
            _, normals = target.closest(se3.apply(icp.mri_T_base, contacts.face_m))
            contacts = shift_along_normals(contacts, normals @ icp.mri_T_base[:3, :3])
            T, last = rigid.refine_point_to_plane(rigid.point_cloud(contacts.points_m), target, icp.mri_T_base,
                                                  params.schedule_m[-2:], params.kernel, params.kernel_ratio,
                                                  params.max_iterations)
            icp = rigid.RigidResult(T, float(last.fitness), float(last.inlier_rmse), params.schedule_m[-1], icp.start)
    mapped = se3.apply(icp.mri_T_base, contacts.points_m)
    closest, normals = target.closest(mapped)
    distance = np.abs(((mapped - closest) * normals).sum(axis=1))
    inliers = distance[distance <= params.schedule_m[-1]]
    residual = float(np.sqrt(np.mean(inliers**2))) if len(inliers) else float(params.schedule_m[-1])
    obs = observability.analyse(contacts.points_m, normals @ icp.mri_T_base[:3, :3], params.min_points,
                                params.min_eigenvalue, max(residual, 1e-6), len(np.unique(contacts.frame)),
                                params.max_predicted_error_m, np.deg2rad(params.max_predicted_rotation_deg),
                                params.min_radius_m)
    result = icp.mri_T_base
    if not obs.constrained and assumed_mri_T_base is not None:
        result = np.asarray(assumed_mri_T_base, float)
        if obs.n_points >= params.min_points:
            result = rigid.refine_in_subspace(contacts.points_m, target, result, obs.eigenvectors[:, ~obs.free_mask],
                                              obs.centre_m, obs.length_m,
                                              tuple(params.kernel_ratio * d for d in params.schedule_m))
    reg = Registration(result, icp, obs, contacts, assumed_mri_T_base)
    c = reg.correction if params.start != "global" else None   # a requested global start ignores the assumed pose
    if c is not None and (c["translation_mm"] > 1e3 * params.max_correction_m or c["rotation_deg"] > params.max_correction_deg):
        reg = Registration(result, icp, obs, contacts, assumed_mri_T_base,
                           f"the registration moved the assumed pose by {c['translation_mm']:.1f} mm and "
                           f"{c['rotation_deg']:.1f} deg, beyond the plausible {1e3 * params.max_correction_m:.0f} mm / "
                           f"{params.max_correction_deg:.0f} deg (a symmetric skin can fit turned over); check the "
                           f"assumed base_T_phantom or raise [register] max_correction_*")
    return reg


def scan_contacts(scan: Scan, params: RegisterParams = RegisterParams()) -> ContactPoints:
    """The contact points of ``scan`` as ``params`` select them, thinned to ``params.voxel_m``."""
    return thin(contact_points(scan, params.coupling_band_m, params.coupling_threshold, params.line_stride,
                               params.correct_indentation), params.voxel_m)


def register_scan(scan: Scan, target: SkinTarget, assumed_mri_T_base: np.ndarray | None,
                  params: RegisterParams = RegisterParams(), seed: int = 0) -> Registration:
    """Contact points of ``scan`` (thinned) registered to ``target``."""
    return register_contacts(scan_contacts(scan, params), target, assumed_mri_T_base, params, seed)


def evaluate(registration: Registration, target: SkinTarget, true_base_T_phantom: np.ndarray | None = None,
             landmarks_m: dict[str, np.ndarray] | None = None, params: RegisterParams = RegisterParams()) -> dict:
    """The figures of a registration (report units: mm, deg). Keys whose truth is missing are absent and
    listed under ``unavailable`` with the reason."""
    reg = registration
    out = {"status": reg.status, "mri_T_base": reg.mri_T_base.tolist(), "start": reg.icp.start,
           "implausible": reg.implausible, "correction": reg.correction,
           "icp": {"fitness": reg.icp.fitness, "inlier_rmse_mm": 1e3 * reg.icp.inlier_rmse_m,
                   "correspondence_mm": 1e3 * reg.icp.correspondence_m},
           "contact_points": {"n": len(reg.contacts), "indentation": reg.contacts.indentation_source,
                              "coupled_fraction": reg.contacts.coupled_fraction,
                              "indentation_mean_mm": float(1e3 * np.mean(reg.contacts.indentation_m)) if len(reg.contacts) else None},
           "observability": reg.observability.to_dict(), "unavailable": {}}
    if len(reg.contacts):
        out["surface_distance_after"] = metrics.surface_distances_mm(reg.contacts.points_m, reg.mri_T_base, target)
        if reg.assumed_mri_T_base is not None:
            out["surface_distance_before"] = metrics.surface_distances_mm(reg.contacts.points_m, reg.assumed_mri_T_base, target)
    if true_base_T_phantom is None:
        why = "no simulation truth (/ground_truth/base_T_phantom) in the scan"
        for key in ("pose_error", "initial_pose_error", "tre_mm", "success"):
            out["unavailable"][key] = why
        return out
    out["pose_error"] = metrics.pose_error(reg.mri_T_base, true_base_T_phantom)
    if reg.assumed_mri_T_base is not None:
        out["initial_pose_error"] = metrics.pose_error(reg.assumed_mri_T_base, true_base_T_phantom)
    if landmarks_m:
        tre = metrics.target_registration_errors_mm(reg.mri_T_base, true_base_T_phantom, landmarks_m)
        out["tre_mm"] = {name: {"kind": metrics.landmark_kind(name), "tre_mm": v} for name, v in tre.items()}
    else:
        out["unavailable"]["tre_mm"] = "no landmarks (lesion centroids, fiducials) given; pass --landmarks (JSON mm or an rbus tissue .h5)"
    lesion_tre = [v["tre_mm"] for v in out.get("tre_mm", {}).values() if v["kind"] == "lesion"]
    out["success"] = bool(reg.status == "registered"
                          and out["pose_error"]["translation_mm"] <= 1e3 * params.success_translation_m
                          and out["pose_error"]["rotation_deg"] <= params.success_rotation_deg
                          and all(t <= 1e3 * params.success_tre_m for t in lesion_tre))
    return out
