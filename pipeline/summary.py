"""Key figures of each stage of a run, computed from the run folder's files only.

One function per stage turns that stage's output into a flat dict of numbers (SI units inside, the
keys say the unit: ``_m``, ``_s``, ``_n``, ``_j``, ``_w``, ``_rad``): the report prints them and the
golden regression tests compare them. :func:`load_run` reads each stage's file once and
:func:`summarize` computes the figures (:func:`run_summary` does both); a stage whose file is absent
is ``None``, a stage whose file cannot be read carries the reason under ``"error"``.

Coverage (:func:`tissue_coverage`) is the fraction of the breast tissue volume that the reconstruction
covers: the tissue model's voxels of breast tissue (every label but air, gel, muscle and bone, below
the bed-hole plane z = 0 of the phantom frame), placed at the TRUE ``base_T_phantom`` (scan.h5
``/ground_truth``), that fall into a voxel the compounding hit.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from scipy import ndimage

from acquisition.robot_model import LINK_NAMES
from acquisition.tissue import LABEL, TissueModel
from acquisition.trajectory import Phase
from pipeline import se3
from pipeline.store import StoreError, json_object
from pipeline.store.plan import Plan, read_plan
from pipeline.store.scan import Scan, read_scan
from pipeline.store.volume import Volume, read_volume

PLAN_FILE, SCAN_FILE, VOLUME_FILE, REGISTRATION_FILE = "plan.h5", "scan.h5", "volume.h5", "registration.json"
STAGE_FILES = {"plan": PLAN_FILE, "scan": SCAN_FILE, "reconstruct": VOLUME_FILE, "register": REGISTRATION_FILE}
RECALIBRATED_DIR = "recalibrated"  # `rbus run --recalibrate`: re-plan and re-scan on the registered pose
RECALIBRATION_STAGES = ("replan", "rescan")  # the stages it adds, into RECALIBRATED_DIR
# Labels that are not breast tissue: the chest wall (muscle, bone) above the breast, air and coupling gel.
NOT_BREAST = tuple(LABEL[name] for name in ("air", "gel", "muscle", "bone"))


def plan_tilt_height(plan: Plan) -> tuple[np.ndarray, np.ndarray]:
    """Per waypoint: tilt (rad), the angle between the probe axis (z, into tissue) and the planning ray
    direction, and height (m), the position along the ray direction; both in the phantom frame. (N,) each."""
    ray = np.asarray(plan.path_params.get("ray_direction", (0.0, 0.0, 1.0)), float)
    ray = ray / np.linalg.norm(ray)
    tilt = np.arccos(np.clip(plan.phantom_T_probe[:, :3, 2] @ ray, -1.0, 1.0))
    return tilt, plan.phantom_T_probe[:, :3, 3] @ ray


def plan_figures(plan: Plan) -> dict:
    """Waypoints, passes, path length (arc length s, and the chords within passes), tilt and height
    ranges (:func:`plan_tilt_height`) of a plan."""
    tilt, height = plan_tilt_height(plan)
    positions = plan.base_T_probe[:, :3, 3]
    same_pass = np.diff(plan.segment) == 0
    chord = np.linalg.norm(np.diff(positions, axis=0), axis=1)
    return {"path_kind": plan.path_kind, "variant": int(plan.variant), "surface": plan.surface_name,
            "waypoints": len(plan), "passes": int(len(np.unique(plan.segment))),
            "path_length_m": float(plan.s[-1] - plan.s[0]),
            "polyline_length_m": float(chord[same_pass].sum()), "rays_missed": int(plan.rays_missed),
            "dropped": dict(plan.dropped),
            "tilt_min_rad": float(tilt.min()), "tilt_max_rad": float(tilt.max()),
            "height_min_m": float(height.min()), "height_max_m": float(height.max())}


def scan_config(scan: Scan) -> dict:
    """The run config the scan was simulated with (its ``@config`` attribute), or {}; a damaged one is a
    StoreError."""
    text = scan.attrs.get("config")
    return json_object(text, f"{scan.path} @config", "the scan file is damaged: rerun `rbus scan`") \
        if isinstance(text, str) else {}


def scan_phase_mask(scan: Scan) -> np.ndarray:
    """Frames of the SCAN phase (the path itself); every frame when phases were not recorded. (N,) bool."""
    phase = scan.frames.get("phase")
    return np.ones(scan.n_frames, bool) if phase is None else np.asarray(phase).astype(int) == int(Phase.SCAN)


def scan_figures(scan: Scan) -> dict:
    """Frames, duration, confidence, contact and force, energy/power peaks against the limits the scan
    ran with, lambda/beta activity and the lowest tank level.

    Averages are over SCAN-phase frames (``*_scan``); maxima over every recorded frame or control row.
    A frame is in contact when its contact force is positive; the indentation is averaged over coupled
    scan lines. lambda is active below 1 (energy limit), beta above 1 (power limit). The arm's closest
    approach to the bed (``arm_bed_clearance_min_mm``, its link and time) is the scan's own over every
    phase (its attributes), else the recorded frames'. ``probe_jitter_scan_mm``: how much the probe shakes
    about its own course along the passes (:func:`probe_jitter_m`). The lowest tank level ``tank_min_j``
    comes with its joint and time; ``tank_low_fraction`` is the share of control rows with a tank below
    the threshold epsilon (that joint's torque scaled down: the controller's authority there reduced).
    """
    frames, control = scan.frames, scan.control
    in_scan = scan_phase_mask(scan)
    saip = scan_config(scan).get("saip", {})
    times = control["time"] if "time" in control and len(control["time"]) else frames["time"]
    out = {"frames": scan.n_frames, "frames_scan": int(in_scan.sum()), "complete": bool(scan.complete),
           "stop_reason": str(scan.attrs.get("stop_reason", "")), "duration_s": float(times[-1] - times[0]),
           "control_rows": int(len(control.get("time", ())))}
    if "c_mean" in frames and in_scan.any():
        out["mean_confidence_scan"] = float(np.mean(frames["c_mean"][in_scan]))
    if "contact_force_n" in frames:
        force = np.asarray(frames["contact_force_n"], float)
        touching = in_scan & (force > 0.0)
        out["contact_fraction_scan"] = float(touching.sum() / max(1, in_scan.sum()))
        out["force_mean_scan_n"] = float(force[touching].mean()) if touching.any() else 0.0
        out["force_max_n"] = float(force.max())
    if "contact_fraction" in frames and in_scan.any():
        out["coupled_lines_scan"] = float(np.mean(frames["contact_fraction"][in_scan]))
    if "indentation_m" in frames and "coupled" in frames and in_scan.any():
        pressed = np.where(frames["coupled"][in_scan], np.maximum(frames["indentation_m"][in_scan], 0.0), np.nan)
        if np.isfinite(pressed).any():
            out["indentation_mean_scan_mm"] = float(np.nanmean(pressed) * 1e3)
    for key, field, limit in (("energy_max_j", "total_energy_j", "max_energy_j"),
                              ("power_max_w", "motion_power_w", "max_power_w")):
        if field in control and len(control[field]):
            out[key] = float(np.max(control[field]))
            if limit in saip:
                out[key.replace("_max_", "_limit_")] = float(saip[limit])
    if "lambda" in control and len(control["lambda"]):
        out["lambda_active_fraction"] = float(np.mean(control["lambda"] < 1.0 - 1e-9))
        out["lambda_min"] = float(np.min(control["lambda"]))
    if "beta" in control and len(control["beta"]):
        out["beta_active_fraction"] = float(np.mean(control["beta"] > 1.0 + 1e-9))
        out["beta_max"] = float(np.max(control["beta"]))
    out.update(_closest_bed_approach(scan))
    out.update(_probe_jitter(scan, in_scan))
    if "tank_energy_j" in control and len(control["tank_energy_j"]):
        tanks = control["tank_energy_j"]
        row, joint = np.unravel_index(np.argmin(tanks), tanks.shape)
        out["tank_min_j"] = float(tanks[row, joint])
        out["tank_min_joint"] = f"A{joint + 1}"
        if "time" in control:
            out["tank_min_time_s"] = float(control["time"][row])
        if "tank_threshold_j" in saip:
            out["tank_threshold_j"] = float(saip["tank_threshold_j"])
            out["tank_low_fraction"] = float(np.mean(np.any(tanks < saip["tank_threshold_j"], axis=1)))
    return out


JITTER_WINDOW_S = 0.5   # the probe path's own course: its moving average over this window


def probe_jitter_m(times_s: np.ndarray, positions_m: np.ndarray, window_s: float = JITTER_WINDOW_S) -> np.ndarray:
    """Deviation (N', 3) of a probe path (N, 3) sampled at ``times_s`` (N,) from its centred moving average
    over ``window_s`` (an odd number of samples, at least 3): the shaking about the path's own course, m.
    The N' samples whose window lies inside the path; empty when the path is shorter than a window."""
    period = float(np.median(np.diff(times_s))) if len(times_s) > 1 else window_s
    k = 2 * max(int(round(window_s / period / 2.0)), 1) + 1 if period > 0 else 3
    if len(positions_m) <= k:
        return np.zeros((0, 3))
    cumulative = np.vstack([np.zeros(3), np.cumsum(positions_m, axis=0)])
    mean = (cumulative[k:] - cumulative[:-k]) / k
    return positions_m[k // 2:k // 2 + len(mean)] - mean


def _probe_jitter(scan: Scan, in_scan: np.ndarray) -> dict:
    """RMS probe jitter (:func:`probe_jitter_m`) over the passes (runs of SCAN frames), mm, from the true
    pose where the scan has it (simulation), else the tracked one (which adds the tracking noise)."""
    source, poses = "true pose", scan.ground_truth.get("base_T_probe")
    if poses is None or len(poses) != scan.n_frames:
        source, poses = "tracked pose", scan.frames.get("base_T_probe")
    if poses is None or not in_scan.any():
        return {}
    index = np.flatnonzero(in_scan)
    passes = np.split(index, np.flatnonzero(np.diff(index) > 1) + 1)
    deviation = np.concatenate([probe_jitter_m(scan.frames["time"][p], poses[p, :3, 3]) for p in passes])
    if not len(deviation):
        return {}
    return {"probe_jitter_scan_mm": float(np.sqrt(np.mean(np.sum(deviation ** 2, axis=1))) * 1e3),
            "probe_jitter_source": source}


def _closest_bed_approach(scan: Scan) -> dict:
    attrs, frames = scan.attrs, scan.frames
    if "arm_bed_clearance_min_m" in attrs:
        return {"arm_bed_clearance_min_mm": float(attrs["arm_bed_clearance_min_m"]) * 1e3,
                "arm_bed_clearance_link": str(attrs["arm_bed_clearance_link"]),
                "arm_bed_clearance_time_s": float(attrs["arm_bed_clearance_time_s"])}
    if "arm_bed_clearance_m" in frames and len(frames["arm_bed_clearance_m"]):
        k = int(np.argmin(frames["arm_bed_clearance_m"]))
        return {"arm_bed_clearance_min_mm": float(frames["arm_bed_clearance_m"][k]) * 1e3,
                "arm_bed_clearance_link": LINK_NAMES[int(frames["arm_bed_link"][k])],
                "arm_bed_clearance_time_s": float(frames["time"][k])}
    return {}


def breast_mask(tissue: TissueModel) -> np.ndarray:
    """Breast-tissue voxels of a tissue model (see the module docstring). (Z, Y, X) bool."""
    below = tissue.origin_m[2] + np.arange(tissue.labels.shape[0]) * tissue.spacing_m[2] < 0.0
    return ~np.isin(tissue.labels, NOT_BREAST) & below[:, None, None]


def tissue_coverage(volume: Volume, tissue: TissueModel, base_T_phantom: np.ndarray) -> dict:
    """Fraction of the breast tissue voxels (at the true pose ``base_T_phantom``) inside the volume's hit
    mask, and inside hit-or-filled voxels: the masks are sampled at the tissue voxel centres within the
    volume's box (nearest volume voxel, ``scipy.ndimage.affine_transform`` of order 0); tissue outside
    the volume is not covered.

    Returns ``{"tissue_voxels", "tissue_volume_m3", "coverage", "coverage_with_filled"}``.
    """
    base_T_phantom = se3.check_rigid(base_T_phantom, "true base_T_phantom")
    breast = breast_mask(tissue)
    n = int(breast.sum())
    volume_T_phantom = se3.inv(volume.base_T_volume) @ base_T_phantom
    # Tissue index (i, j, k) -> volume index: (volume_T_phantom @ (origin + index * spacing)) / volume spacing.
    spacing = np.asarray(volume.spacing_m, float)
    rotation = volume_T_phantom[:3, :3] * tissue.spacing_m[None, :] / spacing[:, None]
    offset = (volume_T_phantom[:3, :3] @ tissue.origin_m + volume_T_phantom[:3, 3]) / spacing
    # Only the tissue voxels in the volume's box (its outer voxel faces), one voxel of margin.
    shape_xyz = np.array(volume.data.shape[::-1])
    corners = np.array([[a, b, c] for a in (0, 1) for b in (0, 1) for c in (0, 1)]) * shape_xyz - 0.5
    box = np.linalg.solve(rotation, (corners - offset).T).T
    lo = np.clip(np.floor(box.min(axis=0)).astype(int) - 1, 0, tissue.shape_xyz)
    hi = np.clip(np.ceil(box.max(axis=0)).astype(int) + 2, 0, tissue.shape_xyz)
    filled = volume.filled if volume.filled is not None else np.zeros(volume.data.shape, bool)
    state = np.where(volume.mask, 2, np.where(filled, 1, 0)).astype(np.uint8)   # 2 hit, 1 filled, 0 neither
    # Arrays are (Z, Y, X): reverse the axes of the (x, y, z) map.
    sampled = ndimage.affine_transform(state, rotation[::-1, ::-1], (rotation @ lo + offset)[::-1],
                                       output_shape=tuple((hi - lo)[::-1]), order=0, mode="grid-constant", cval=0)
    inside = breast[lo[2]:hi[2], lo[1]:hi[1], lo[0]:hi[0]]
    hit, known = (int(np.count_nonzero((sampled >= level) & inside)) for level in (2, 1))
    return {"tissue_voxels": n, "tissue_volume_m3": float(n * np.prod(tissue.spacing_m)),
            "coverage": hit / n if n else 0.0, "coverage_with_filled": known / n if n else 0.0}


def volume_figures(volume: Volume) -> dict:
    """Size, spacing, hit and filled fractions, mean intensity over the hit voxels."""
    filled = volume.filled if volume.filled is not None else np.zeros(volume.data.shape, bool)
    unhit = int((~volume.mask).sum())
    nz, ny, nx = volume.data.shape
    return {"method": volume.method, "voxels_xyz": [nx, ny, nz], "spacing_m": [float(v) for v in volume.spacing_m],
            "extent_m": [float(n * s) for n, s in zip((nx, ny, nz), volume.spacing_m)],
            "frames_used": volume.parameters.get("frames_used"), "frames_total": volume.parameters.get("frames_total"),
            "hit_fraction": float(volume.mask.mean()), "filled_fraction": float(filled.mean()),
            "holes_filled_voxels": int(filled.sum()),
            "holes_filled_of_unhit": float(filled.sum() / unhit) if unhit else 0.0,
            "mean_intensity_hit": float(volume.data[volume.mask].mean()) if volume.mask.any() else 0.0}


def registration_figures(doc: dict) -> dict:
    """The registration's status, errors against truth, TRE and under-constrained directions
    (from ``registration.json``; lengths converted back to metres, angles to radians)."""
    rmse_mm = doc.get("icp", {}).get("inlier_rmse_mm")   # null when undefined (no inliers)
    out = {"status": doc.get("status", ""), "start": doc.get("start", ""),
           "contact_points": doc.get("contact_points", {}).get("n"),
           "icp_inlier_rmse_m": None if rmse_mm is None else 1e-3 * rmse_mm,
           "free_directions": [d.get("description", "") for d in
                               doc.get("observability", {}).get("free_directions", [])]}
    for key in ("pose_error", "initial_pose_error", "correction"):
        if key in doc:
            out[f"{key}_translation_m"] = 1e-3 * doc[key]["translation_mm"]
            out[f"{key}_rotation_rad"] = np.deg2rad(doc[key]["rotation_deg"])
    if "surface_distance_after" in doc:
        out["surface_distance_after_mean_m"] = 1e-3 * doc["surface_distance_after"]["mean_mm"]
    if "tre_mm" in doc:
        out["tre_m"] = {name: 1e-3 * v["tre_mm"] for name, v in doc["tre_mm"].items()}
    if "success" in doc:
        out["success"] = bool(doc["success"])
    return out


def read_registration(path: str | Path) -> dict:
    """``registration.json`` as a dict; a malformed file is a StoreError."""
    try:
        doc = json_object(Path(path).read_text(), str(path), "rerun `rbus register`")
    except OSError as exc:
        raise StoreError(f"{path} is not readable ({exc}); rerun `rbus register`") from exc
    if not str(doc.get("schema", "")).startswith("rbus.registration/"):
        raise StoreError(f"{path} is not an rbus registration file (schema {doc.get('schema')!r})")
    return doc


def _read_run_scan(path: str | Path) -> Scan:
    """The run's scan with its truth; a damaged ``@config`` makes it unreadable here (StoreError)."""
    scan = read_scan(path, with_ground_truth=True)
    scan_config(scan)
    return scan


READERS = {"plan": read_plan, "scan": _read_run_scan,
           "reconstruct": read_volume, "register": read_registration}


def load_run(out_dir: str | Path, stages: tuple[str, ...] = tuple(STAGE_FILES)) -> dict:
    """Each stage's output read once: stage -> Plan / Scan (with truth) / Volume / registration dict,
    None when the file is absent, or the reason (str) it cannot be read."""
    out_dir = Path(out_dir)
    loaded = {}
    for stage in stages:
        path = out_dir / STAGE_FILES[stage]
        try:
            loaded[stage] = READERS[stage](path) if path.is_file() else None
        except (StoreError, OSError) as exc:
            loaded[stage] = f"{type(exc).__name__}: {exc}"
    return loaded


def summarize(loaded: dict, tissue: TissueModel | None = None) -> dict:
    """Key figures of the stages :func:`load_run` read: stage -> dict, None (file absent) or
    ``{"error": reason}``. Coverage needs the scan's true pose and the tissue model it simulated:
    ``tissue``, else the one the scan's ``@config`` names."""
    compute = {"plan": plan_figures, "scan": scan_figures, "register": registration_figures,
               "reconstruct": lambda volume: {**volume_figures(volume),
                                              **_coverage_or_reason(volume, loaded.get("scan"), tissue)}}
    out = {}
    for stage, item in loaded.items():
        if item is None or isinstance(item, str):
            out[stage] = None if item is None else {"error": item}
            continue
        try:
            out[stage] = compute[stage](item)
        except KeyError as exc:
            out[stage] = {"error": f"{STAGE_FILES[stage]} lacks the field {exc}"}
    return out


def stage_figures(out_dir: str | Path, stage: str, tissue: TissueModel | None = None) -> dict | None:
    """Key figures of one stage (a key of :data:`STAGE_FILES`) from the run folder (see :func:`summarize`)."""
    needed = ("scan", "reconstruct") if stage == "reconstruct" else (stage,)
    return summarize(load_run(out_dir, needed), tissue)[stage]


def run_summary(out_dir: str | Path, tissue: TissueModel | None = None) -> dict:
    """Key figures of every stage of the run in ``out_dir``: stage -> dict or None."""
    return summarize(load_run(out_dir), tissue)


def _coverage_or_reason(volume: Volume, scan: Scan | str | None, tissue: TissueModel | None) -> dict:
    if not isinstance(scan, Scan):
        return {"coverage_unavailable": "the true phantom pose is unknown: "
                + (scan or f"no {SCAN_FILE} in the run folder")}
    truth = scan.ground_truth.get("base_T_phantom")
    if truth is None:
        return {"coverage_unavailable": "scan.h5 has no /ground_truth/base_T_phantom (not a simulation)"}
    if tissue is None:
        config = scan_config(scan)
        if not config:
            return {"coverage_unavailable": "scan.h5 names no simulation @config: its tissue model is unknown"}
        from acquisition.tissue_models import load_tissue_model
        from pipeline.config import RunConfig
        from pipeline.params import build
        try:
            tissue = load_tissue_model(build(RunConfig, config, f"{scan.path} @config"))
        except (ValueError, OSError) as exc:
            return {"coverage_unavailable": f"the tissue model of the scan's @config cannot be built: {exc}"}
    return tissue_coverage(volume, tissue, truth)
