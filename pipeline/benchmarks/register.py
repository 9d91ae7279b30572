"""``rbus bench register``: one registration of a default-like scan (the synthetic breast MRI's skin,
raster over the lower breast, 1-3 mm indentation, 0.2 mm tracking noise) from a 5 mm / 5 deg calibration
error, against plain point-to-point ICP from the same assumed pose; both with their errors."""

from __future__ import annotations

import time

import numpy as np

from pipeline import se3
from pipeline.bench import median_seconds, note
from registration import metrics
from registration.register import RegisterParams, register_scan, scan_contacts
from registration.rigid import point_to_point_icp
from registration.skin_target import SkinTarget
from registration.synthetic_scan import default_case

INITIAL_ERROR_M, INITIAL_ERROR_DEG = 0.005, 5.0


def _errors(mri_T_base: np.ndarray, truth: np.ndarray, landmarks: dict) -> dict:
    pose = metrics.pose_error(mri_T_base, truth)
    tre = metrics.target_registration_errors_mm(mri_T_base, truth, landmarks)
    lesions = [v for k, v in tre.items() if metrics.landmark_kind(k) == "lesion"]
    return {**pose, "lesion_tre_max_mm": max(lesions) if lesions else None, "tre_max_mm": max(tre.values())}


def run(repeat: int | None = None, quick: bool = False) -> dict:
    repeat = repeat or (2 if quick else 5)
    rng = np.random.default_rng(0)
    note("building the synthetic breast scan")
    case = default_case(rng, "ellipsoid" if quick else "mri")
    truth = case.true_base_T_phantom
    assumed = se3.inv(truth @ se3.random_perturbation(rng, INITIAL_ERROR_M, np.deg2rad(INITIAL_ERROR_DEG)))
    params = RegisterParams()
    t0 = time.perf_counter()
    target = SkinTarget(case.vertices_m, case.faces, spacing_m=params.target_spacing_m)
    target_seconds = time.perf_counter() - t0
    note("timing rbus registration (contacts + robust point-to-plane ICP + observability)")
    seconds = median_seconds(lambda: register_scan(case.scan, target, assumed, params), repeat=repeat)
    result = register_scan(case.scan, target, assumed, params)
    contacts = scan_contacts(case.scan, params)
    note("timing plain point-to-point ICP from the assumed pose")
    baseline_seconds = median_seconds(lambda: point_to_point_icp(contacts.points_m, target, assumed), repeat=repeat)
    baseline = point_to_point_icp(contacts.points_m, target, assumed)
    return {"seconds": seconds, "baseline_seconds": baseline_seconds,
            "errors": {**_errors(result.mri_T_base, truth, case.landmarks_m), "status": result.status},
            "baseline_errors": _errors(baseline.mri_T_base, truth, case.landmarks_m),
            "initial_error": {"translation_mm": 1e3 * INITIAL_ERROR_M, "rotation_deg": INITIAL_ERROR_DEG},
            "target_build_seconds": target_seconds, "contact_points": len(result.contacts),
            "frames": case.scan.n_frames, "surface": case.surface_name, "repeat": repeat,
            "method": "robust (Tukey) point-to-plane ICP, coarse-to-fine, from the assumed pose",
            "baseline": "open3d point-to-point ICP, 20 mm correspondences, from the assumed pose"}
