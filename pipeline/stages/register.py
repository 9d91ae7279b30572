"""The register stage: ``scan.h5`` + MRI skin mesh -> ``registration.json`` + report + recording.

Inputs and where their defaults come from:

- the scan (tracked poses, confidence maps, measured indentation): ``out_dir/scan.h5``;
- the plan: given, else the scan's ``@plan_file`` when that is an absolute path to a file (a relative one
  was relative to the scan's working folder), else ``out_dir/plan.h5`` if present;
- the MRI skin mesh (phantom = MRI frame, metres): given, else the plan's surface;
- the assumed ``base_T_phantom`` (the start): given, else the plan's, else the scan attribute
  :data:`registration.register.ASSUMED_POSE_ATTR`; none at all starts from a global alignment;
- the reconstructed volume (optional; ``out_dir/volume.h5`` if present): the result then also holds
  ``mri_T_volume`` (volume frame -> MRI, to fuse the two in 3D Slicer) and the report shows the volume
  resliced in MRI coordinates with the MRI skin drawn on it;
- simulation truth for evaluation only: the scan's ``/ground_truth/base_T_phantom`` (else the plan's),
  and landmarks (lesion centroids, fiducials): given, else those of the tissue model named by the
  scan's own ``@config`` (what ``rbus scan`` simulated), else none.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from pipeline import se3
from pipeline.config import RunConfig
from pipeline.params import ConfigError, build
from pipeline.progress import say
from pipeline.recording import stage_recording
from pipeline.store import StoreError, json_object
from pipeline.store.plan import read_plan
from pipeline.store.scan import read_scan
from pipeline.store.volume import read_volume
from registration import report
from registration.register import ASSUMED_POSE_ATTR, evaluate, register_scan
from registration.skin_target import SkinTarget

REGISTRATION_FILE = "registration.json"


def assumed_from_scan(attrs: dict) -> np.ndarray | None:
    """The assumed base_T_phantom a scan carries as a JSON attribute, or None."""
    text = attrs.get(ASSUMED_POSE_ATTR)
    if text is None:
        return None
    try:
        pose = np.array(json.loads(text), float)
    except (TypeError, ValueError) as exc:
        raise StoreError(f"scan @{ASSUMED_POSE_ATTR} is not a 4x4 JSON matrix ({exc}); the scan file is damaged: "
                         f"rerun `rbus scan`, or pass --base-T-phantom") from exc
    return se3.check_rigid(pose, f"scan @{ASSUMED_POSE_ATTR}")


def landmarks_from_scan(attrs: dict) -> tuple[dict[str, np.ndarray] | None, str]:
    """Landmarks of the tissue model the scan was simulated on (the ``[tissue]`` section and seed of its
    ``@config``), and where they came from or why there are none."""
    if "config" not in attrs:
        return None, "the scan names no simulation config; pass --landmarks (JSON mm or tissue .h5)"
    from acquisition.tissue_models import TissueParams, load_tissue_model
    try:
        table = json_object(attrs["config"], "the scan's @config", "the scan file is damaged")
    except StoreError as exc:
        return None, f"{exc}; pass --landmarks"
    try:
        tissue = build(TissueParams, table.get("tissue"), "scan @config", "tissue")
    except ConfigError as exc:
        return None, f"the scan's @config [tissue] is not readable by this rbus ({exc}); pass --landmarks"
    landmarks = load_tissue_model(tissue, seed=int(table.get("seed", 0))).landmarks_m
    return (landmarks or None), f"tissue model of the scan's @config ({tissue.kind})"


def run(config: RunConfig, out_dir: str | Path, *, scan_file: str | Path | None = None,
        plan_file: str | Path | None = None, volume_file: str | Path | None = None, surface: tuple[np.ndarray, np.ndarray] | None = None,
        surface_name: str = "", base_T_phantom: np.ndarray | None = None,
        landmarks_m: dict[str, np.ndarray] | None = None, out_file: str | Path | None = None) -> Path:
    """Register the scan to the MRI skin and write ``registration.json`` (default ``out_dir/``), its
    Markdown report and figures next to it, and the overlay into ``out_dir/run.rrd``. Returns the JSON path."""
    out_dir = Path(out_dir)
    params = config.register
    scan_path = Path(scan_file) if scan_file is not None else out_dir / "scan.h5"
    scan = read_scan(scan_path, with_ground_truth=True)
    recorded = Path(str(scan.attrs.get("plan_file", "")))
    # a relative @plan_file (older scans) was relative to the working folder of the scan, unknown here:
    # taken from this one it may name another plan (another surface and pose), so only absolute ones count
    if plan_file is None and recorded.is_absolute() and recorded.is_file():
        plan_file = recorded
    plan_path = Path(plan_file) if plan_file is not None else out_dir / "plan.h5"
    plan = read_plan(plan_path, with_ground_truth=True) if (plan_file is not None or plan_path.is_file()) else None
    inputs = {"scan": str(scan_path)}
    volume_path = Path(volume_file) if volume_file is not None else out_dir / "volume.h5"
    volume = read_volume(volume_path) if (volume_file is not None or volume_path.is_file()) else None
    if volume is not None:
        inputs["volume"] = str(volume_path)
    if surface is None:
        if plan is None:
            raise FileNotFoundError(f"no MRI skin mesh: {plan_path} does not exist and no --mri was given; "
                                    f"pass --mri FILE (mesh or MRI) or --plan plan.h5")
        surface = (plan.surface_vertices_m, plan.surface_faces)
        inputs["mri_mesh"] = f"{plan_path} /surface"
    else:
        inputs["mri_mesh"] = surface_name or "given"
    if base_T_phantom is not None:
        assumed, inputs["assumed_base_T_phantom"] = se3.check_rigid(base_T_phantom, "assumed base_T_phantom"), "given"
    elif plan is not None:
        assumed, inputs["assumed_base_T_phantom"] = plan.base_T_phantom, f"{plan_path} /base_T_phantom"
    else:
        assumed = assumed_from_scan(scan.attrs)
        inputs["assumed_base_T_phantom"] = f"{scan_path} @{ASSUMED_POSE_ATTR}" if assumed is not None else "none"
    truth = scan.ground_truth.get("base_T_phantom")
    if truth is None and plan is not None:
        truth = plan.true_base_T_phantom
    if landmarks_m:
        inputs["landmarks"] = f"{len(landmarks_m)} given"
    elif truth is not None:
        landmarks_m, inputs["landmarks"] = landmarks_from_scan(scan.attrs)
    target = SkinTarget(*surface, spacing_m=params.target_spacing_m, seed=config.seed)
    say(f"register: {scan.n_frames} frames, skin target of {len(target.cloud.points)} samples")
    registration = register_scan(scan, target, None if assumed is None else se3.inv(assumed), params, seed=config.seed)
    evaluation = evaluate(registration, target, truth, landmarks_m, params)
    json_path = Path(out_file) if out_file is not None else out_dir / REGISTRATION_FILE
    json_path.parent.mkdir(parents=True, exist_ok=True)
    stem = json_path.with_suffix("")
    figures = {"overlay before/after": report.overlay_figure(stem.with_name(stem.name + "_overlay.png"), registration, target),
               "surface distances": report.distance_figure(stem.with_name(stem.name + "_distances.png"), registration, target)}
    if volume is not None:
        evaluation["mri_T_volume"] = (registration.mri_T_base @ volume.base_T_volume).tolist()
        figures["volume in MRI coordinates"] = report.volume_slice_figure(
            stem.with_name(stem.name + "_volume.png"), volume, registration, target)
    evaluation["figures"] = {name: p.name for name, p in figures.items()}
    report.write_json(json_path, evaluation, inputs)
    report.write_markdown(json_path.with_suffix(".md"), evaluation, figures, inputs)
    with stage_recording(out_dir, "register") as rec:
        report.log_overlay(rec, registration, target)
    summary = f"register: {evaluation['status']}, {len(registration.contacts)} contact points"
    if "pose_error" in evaluation:
        summary += (f", calibration error {evaluation['pose_error']['translation_mm']:.2f} mm "
                    f"{evaluation['pose_error']['rotation_deg']:.2f} deg")
    if registration.status != "registered":
        summary += f" ({registration.implausible or registration.observability.reason})"
    say(f"{summary} -> {json_path}")
    return json_path
