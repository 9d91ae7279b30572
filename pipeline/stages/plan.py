"""The plan stage: tissue surface -> ``plan.h5`` (reference probe poses in the robot base frame) + recording.

The plan is computed in the phantom frame and mapped to the base frame with the ASSUMED
``base_T_phantom`` (what a real system measures); in simulation the true pose is stored apart under
``/ground_truth``. With a config, the surface is the config's tissue model and the poses come from
``[placement]``; with a user's surface, ``base_T_phantom`` is given (identity by default) and no truth
is known. With ``plan.drop_unreachable`` the waypoints the robot cannot reach are left out here (each
pass splits where they were), checked exactly as the scan stage will check the plan.
"""

from __future__ import annotations

import zlib
from collections import Counter
from dataclasses import replace
from pathlib import Path

import numpy as np
import rerun as rr

from acquisition.placement import assumed_base_T_phantom, true_base_T_phantom
from acquisition.reachability import ReachabilityError, check_path, reachable_mask
from acquisition.robot_model import HOME_Q, RobotModel
from acquisition.planning import VARIANTS, PlanParams, apply_variant, plan_path
from acquisition.tissue_models import load_tissue_model
from acquisition.trajectory import along_axis
from pipeline import se3
from pipeline.config import RunConfig
from pipeline.params import to_dict
from pipeline.progress import say
from pipeline.recording import stage_recording
from pipeline.store.plan import Plan, write_plan

PLAN_FILE = "plan.h5"
AXIS_LENGTH_M = 0.006      # length of the waypoint frame axes in the recording
_PLACEMENT_STREAM = zlib.crc32(b"placement")   # the placement draws from its own seeded stream


def make_plan(vertices_m: np.ndarray, faces: np.ndarray, params: PlanParams, base_T_phantom: np.ndarray,
              surface_name: str = "", true_base_T_phantom: np.ndarray | None = None) -> Plan:
    """Plan ``params`` (its variant included) on a surface in the phantom frame (metres)."""
    base_T_phantom = se3.check_rigid(base_T_phantom, "assumed base_T_phantom")
    if true_base_T_phantom is not None:
        true_base_T_phantom = se3.check_rigid(true_base_T_phantom, "true base_T_phantom")
    planned = plan_path(vertices_m, faces, params)
    if planned.tilt_dropped:
        say(f"plan: dropped {planned.tilt_dropped} waypoints where the skin tilts more than "
            f"{params.max_tilt_deg:g} deg from the ray direction (plan.max_tilt_deg)")
    phantom_T_probe = apply_variant(planned.phantom_T_probe, params.variant, params.ray_direction)
    dropped = {f"skin tilt over {params.max_tilt_deg:g} deg (plan.max_tilt_deg)": planned.tilt_dropped} if planned.tilt_dropped else {}
    return Plan(base_T_probe=base_T_phantom @ phantom_T_probe, phantom_T_probe=phantom_T_probe, s=planned.s,
                segment=planned.segment, surface_vertices_m=np.asarray(vertices_m, float),
                surface_faces=np.asarray(faces, np.int64), base_T_phantom=base_T_phantom,
                path_kind=params.path, path_params=to_dict(params), variant=params.variant,
                variant_name=VARIANTS[params.variant], predefined_m=planned.predefined_m,
                predefined_pass=planned.predefined_pass, surface_name=surface_name,
                rays_missed=planned.rays_missed, dropped=dropped, true_base_T_phantom=true_base_T_phantom)


def run(config: RunConfig, out_dir: str | Path, *, surface: tuple[np.ndarray, np.ndarray] | None = None,
        surface_name: str = "", base_T_phantom: np.ndarray | None = None,
        plan_file: str | Path | None = None) -> Path:
    """Plan on the config's tissue model (or on ``surface`` = (vertices_m, faces)), write ``plan.h5`` and
    log to ``out_dir/run.rrd``. Returns the plan file's path (default ``out_dir/plan.h5``)."""
    out_dir = Path(out_dir)
    if surface is None:
        tissue = load_tissue_model(config)
        surface = (tissue.surface_vertices_m, tissue.surface_faces)
        surface_name = tissue.name
        rng = np.random.default_rng([config.seed, _PLACEMENT_STREAM])
        assumed = assumed_base_T_phantom(config.placement, rng) if base_T_phantom is None else base_T_phantom
        truth = true_base_T_phantom(config.placement)
    else:
        assumed = np.eye(4) if base_T_phantom is None else base_T_phantom
        truth = None
    plan = make_plan(*surface, config.plan, assumed, surface_name=surface_name, true_base_T_phantom=truth)
    if config.plan.drop_unreachable and truth is None and base_T_phantom is None:
        say("plan: drop_unreachable skipped: the surface's place in the robot base frame is not given "
            "(--base-T-phantom)")
    elif config.plan.drop_unreachable:
        plan = drop_unreachable(plan, config)
    path = write_plan(Path(plan_file) if plan_file is not None else out_dir / PLAN_FILE, plan)
    with stage_recording(out_dir, "plan") as rec:
        log_plan(rec, plan)
    say(f"plan: {len(plan)} waypoints ({plan.path_kind}, variant {plan.variant}: {plan.variant_name}, "
        f"{int(plan.segment.max()) + 1} pass(es), {plan.s[-1] * 1e3:.0f} mm) -> {path}")
    return path


def drop_unreachable(plan: Plan, config: RunConfig) -> Plan:
    """``plan`` without the waypoints the scan stage's reachability check would refuse.

    The scan starts from the inverse kinematics of a start pose above the first waypoint (from the home
    configuration) and walks the path warm-started; a waypoint is refused when it, or it moved by the
    servo's translation bound along the probe axis, is out of reach or within the limit margin of a joint.
    Passes split where waypoints were dropped; pieces shorter than 2 waypoints are dropped too.
    """
    robot = RobotModel()
    bound = config.servo.max_translation_m if config.servo.enabled else 0.0
    reach = replace(config.reachability, check_offsets_m=tuple(sorted({0.0, -bound, bound})))
    clearance = config.trajectory.approach_height_m + config.scan.start_clearance_m
    keep = np.ones(len(plan), bool)
    reasons: list[str] = []
    while keep.any():  # a new first waypoint moves the start pose: check again from there
        first = int(np.argmax(keep))
        start = along_axis(plan.base_T_probe[first], -clearance)
        try:
            q_start = check_path(robot.model, robot.data, robot.probe_frame, start[None], np.zeros(1), HOME_Q,
                                 replace(reach, check_offsets_m=(0.0,)))[0]
        except ReachabilityError as exc:
            keep[first] = False
            reasons.append("its start pose: " + str(exc).split(": ", 1)[1].split(";")[0])
            continue
        mask, why = reachable_mask(robot.model, robot.data, robot.probe_frame, plan.base_T_probe[keep], q_start, reach)
        if mask[0]:
            idx = np.flatnonzero(keep)
            keep[idx[~mask]] = False
            reasons += why
            break
        keep[first] = False
        reasons.append(why[0])
    # passes: split at dropped waypoints, then keep the pieces of 2 or more waypoints
    piece = np.cumsum(np.r_[True, np.diff(plan.segment) != 0] | np.r_[True, ~keep[:-1]])
    sizes = Counter(piece[keep].tolist())
    keep &= np.array([sizes.get(p, 0) >= 2 for p in piece])
    if not keep.any():
        raise ReachabilityError(f"none of the {len(plan)} waypoints is reachable ({Counter(reasons).most_common(1)[0][0]}); "
                                f"move the phantom/patient within reach (placement.translation_m) or replan the path")
    segment = np.unique(piece[keep], return_inverse=True)[1].astype(np.int64)
    dropped = len(plan) - int(keep.sum())
    kinds = Counter(r.split(" (")[0] for r in reasons)
    if dropped > len(reasons):
        kinds["left alone between dropped ones (passes need 2 or more waypoints)"] = dropped - len(reasons)
    if dropped:
        say(f"plan: dropped {dropped} of {len(plan)} waypoints the robot cannot reach: "
            + "; ".join(f"{n} x {k}" for k, n in kinds.most_common()))
    s_kept, s_new, end = plan.s[keep], np.empty(int(keep.sum())), 0.0
    for k in range(int(segment.max()) + 1):  # arc length continues across passes, not across the gaps
        sel = segment == k
        s_new[sel] = end + (s_kept[sel] - s_kept[sel][0])
        end = s_new[sel][-1]
    return replace(plan, base_T_probe=plan.base_T_probe[keep], phantom_T_probe=plan.phantom_T_probe[keep],
                   s=s_new, segment=segment, dropped={**plan.dropped, **dict(kinds.most_common())})


def log_plan(rec: rr.RecordingStream, plan: Plan) -> None:
    """Log the surface at its assumed pose, the path (one line strip per pass), the predefined path and the
    rays cast from it, every waypoint's frame as axes (x red, y green, z blue) and the reference probe
    frame per waypoint on the ``waypoint`` timeline."""
    # the assumed tissue pose as a frame: the plan view looks from it, also in a run that has no scan
    rec.log("world/plan/assumed_phantom", rr.Transform3D(translation=plan.base_T_phantom[:3, 3],
                                                         mat3x3=plan.base_T_phantom[:3, :3]), static=True)
    vertices = se3.apply(plan.base_T_phantom, plan.surface_vertices_m)
    rec.log("world/plan/surface", rr.Mesh3D(vertex_positions=vertices, triangle_indices=plan.surface_faces,
                                            albedo_factor=[230, 190, 160, 160]), static=True)
    positions = plan.base_T_probe[:, :3, 3]
    strips = [positions[plan.segment == k] for k in np.unique(plan.segment)]
    rec.log("world/plan/path", rr.LineStrips3D(strips, colors=[40, 200, 80], radii=0.0005), static=True)
    if plan.predefined_m is not None:
        _log_predefined(rec, plan, positions)
    axes = plan.base_T_probe[:, :3, :3].transpose(0, 2, 1).reshape(-1, 3) * AXIS_LENGTH_M
    colors = np.tile([[230, 40, 40], [40, 200, 40], [40, 80, 230]], (len(plan), 1))
    rec.log("world/plan/frames", rr.Arrows3D(origins=np.repeat(positions, 3, axis=0), vectors=axes,
                                             colors=colors), static=True)
    rec.log("world/plan/waypoints", rr.Points3D(positions, radii=0.0008, colors=[40, 120, 230]), static=True)
    # The reference probe pose stepping through the plan on the `waypoint` timeline.
    rec.log("world/plan/probe", rr.TransformAxes3D(axis_length=2 * AXIS_LENGTH_M), static=True)
    rec.send_columns("world/plan/probe", indexes=[rr.TimeColumn("waypoint", sequence=np.arange(len(plan)))],
                     columns=rr.Transform3D.columns(translation=positions, mat3x3=plan.base_T_probe[:, :3, :3]))


def _log_predefined(rec: rr.RecordingStream, plan: Plan, positions: np.ndarray) -> None:
    """The predefined path in the plane the rays start from, and the ray to each waypoint (paper Fig. 2)."""
    predefined = se3.apply(plan.base_T_phantom, plan.predefined_m)
    rec.log("world/plan/predefined", rr.LineStrips3D(
        [predefined[plan.predefined_pass == k] for k in np.unique(plan.predefined_pass)],
        colors=[150, 150, 150], radii=0.0004), static=True)
    ray = plan.base_T_phantom[:3, :3] @ np.asarray(plan.path_params["ray_direction"], float)
    ray /= np.linalg.norm(ray)
    origins = positions - np.outer((positions - predefined[0]) @ ray, ray)
    rec.log("world/plan/rays", rr.LineStrips3D(np.stack([origins, positions], axis=1), colors=[120, 160, 230],
                                               radii=0.0001), static=True)
