"""The scan stage: ``plan.h5`` -> closed-loop acquisition -> ``scan.h5`` (+ recording).

Before the robot moves, every waypoint (and the waypoint moved by the servo's translation bound along
the probe axis) is checked for reach and joint limits on the robot model; the first bad one is named.
The check's postures also give the joint-space transits between the passes of a multi-pass plan
(:mod:`acquisition.joint_transit`).
Then the closed loop (:mod:`acquisition.scan_loop`) runs on the simulated robot and scanner; each frame
is appended to ``scan.h5`` and flushed, so a scan killed mid-way leaves every frame so far readable.
"""

from __future__ import annotations

import zlib
from dataclasses import replace
from pathlib import Path

import numpy as np
import rerun as rr

from acquisition.clearance import BedClearance
from acquisition.confidence import ConfidenceMapper
from acquisition.contact import SimulationUnstableError
from acquisition.faults import FaultSchedule
from acquisition.image_source import ImageSource
from acquisition.joint_transit import joint_transits
from acquisition.placement import true_base_T_phantom
from acquisition.probe import ProbeParams
from acquisition.raycast import SurfaceRaycaster
from acquisition.reachability import check_path
from acquisition.robot_log import log_robot_geometry, log_robot_pose
from acquisition.robot_model import JOINT_NAMES
from acquisition.robot_session import CONTROL_FIELDS, RobotSession
from acquisition.scan_loop import ClosedLoopScan, ScanResult, frame_fields
from acquisition.scene import SceneParams, bed_slabs
from acquisition.servo_features import FEATURE_NAMES
from acquisition.surface_feedforward import SurfaceFeedforward
from acquisition.trajectory import MultiPassTrajectory, Phase, ScanTrajectory, along_axis
from acquisition.ultrasound import UltrasoundSimulator
from pipeline.config import RunConfig
from pipeline.errors import InputError
from pipeline.params import to_dict
from pipeline.progress import say
from pipeline.recording import stage_recording
from pipeline.store.plan import Plan, read_plan
from pipeline.store.scan import ScanWriter, check_replaceable

SCAN_FILE = "scan.h5"
_NOISE_STREAM = zlib.crc32(b"scan-noise")
# The control log goes to the recording at most this often (s); scan.h5 holds every row.
_RECORD_CONTROL_PERIOD_S = 0.02
# Recording look: JPEG quality of the 2D image views, colours of the executed path and the SAIP limits,
# and the series names (with units) the plots' legends show.
_JPEG_QUALITY = 90
_TEXTURE_STEP = 2   # the image plane in 3D shows every 2nd row and column (full size in the 2D view)
_EXECUTED_COLOUR, _LIMIT_COLOUR = [255, 200, 40], [200, 60, 60]
_SERIES_NAMES = {"plots/confidence/c_mean": "mean confidence", "plots/servo/z_mm": "z (mm)",
                 "plots/servo/theta_deg": "theta (deg)", "plots/contact/force_n": "normal force (N)",
                 "plots/energy/total_energy_j": "E_tot = T + V (J)", "plots/energy/kinetic_energy_j": "T kinetic (J)",
                 "plots/energy/spring_energy_j": "V spring (J)", "plots/power/motion_power_w": "P_m motion (W)",
                 "plots/power/controller_power_w": "P_c controller (W)", "plots/saip/lambda": "lambda (energy)",
                 "plots/saip/beta": "beta (power)", "plots/bed/clearance_mm": "closest link to the bed (mm)"}


def prepare(config: RunConfig, plan: Plan, tissue, base_T_phantom: np.ndarray, seed: int) -> ClosedLoopScan:
    """Everything one scan needs, after the reachability check. ``base_T_phantom`` is the TRUE pose."""
    probe = ProbeParams()
    session = RobotSession(tissue, base_T_phantom, probe, saip=config.saip, contact=config.contact,
                           scene=config.scene)
    waypoints = plan.base_T_probe
    start = along_axis(waypoints[0], -(config.trajectory.approach_height_m + config.scan.start_clearance_m))
    bound = config.servo.max_translation_m if config.servo.enabled else 0.0
    reach = replace(config.reachability, check_offsets_m=tuple(sorted({0.0, -bound, bound})))
    m = session.model
    q_start = check_path(m.model, m.data, m.probe_frame, start[None], np.zeros(1), session.q_home,
                         replace(reach, check_offsets_m=(0.0,)))[0]
    waypoint_postures = check_path(m.model, m.data, m.probe_frame, waypoints, plan.s, q_start, reach)
    session.reset(q_start)
    base_T_start = session.forward_kinematics(q_start)
    if len(np.unique(plan.segment)) > 1:
        trajectory = MultiPassTrajectory(waypoints, plan.s, plan.segment, base_T_start, config.trajectory)
        if config.trajectory.joint_transits:
            transits = joint_transits(m, trajectory, q_start, waypoint_postures, session.control_period_s,
                                      config.reachability, config.saip.joint_limit_margin_rad,
                                      BedClearance(config.scene))
            trajectory = MultiPassTrajectory(waypoints, plan.s, plan.segment, base_T_start, config.trajectory,
                                             transits)
    else:
        trajectory = ScanTrajectory(waypoints, plan.s, base_T_start, config.trajectory)
    feedforward = None
    if config.servo.controller == "pd_ff":
        feedforward = SurfaceFeedforward(SurfaceRaycaster(plan.surface_vertices_m, plan.surface_faces),
                                         plan.base_T_phantom, trajectory, probe)
    simulator = UltrasoundSimulator(tissue, probe, config.ultrasound, speckle_seed=config.seed)
    images = ImageSource(simulator, ConfidenceMapper(), black_level=config.scan.black_level)
    return ClosedLoopScan(session, images, trajectory, config.servo, config.scan, probe, base_T_phantom,
                          FaultSchedule(config.faults, trajectory.starts[Phase.SCAN]),
                          np.random.default_rng([seed, _NOISE_STREAM]), feedforward,
                          config.reachability)


def open_scan_file(path: str | Path, base_T_phantom: np.ndarray, attrs: dict, overwrite: bool,
                   probe: ProbeParams = ProbeParams()) -> ScanWriter:
    """A new scan.h5 with this loop's fields; refuses to replace a finished scan unless ``overwrite``."""
    return ScanWriter(path, (probe.rows, probe.columns), probe.probe_T_image(), probe.pixel_spacing_m,
                      frame_fields=frame_fields(probe),
                      control_fields={name: (shape, np.float64) for name, shape in CONTROL_FIELDS.items()},
                      attrs=attrs, ground_truth={"base_T_phantom": base_T_phantom}, overwrite=overwrite)


def scan_to_file(loop: ClosedLoopScan, writer: ScanWriter, rec: rr.RecordingStream | None = None) -> ScanResult:
    """Run ``loop``, appending every frame (in the file when appended) and the control log to ``writer`` (and logging to
    ``rec``); closes the writer, marking the scan complete. Control rows go to the writer in blocks, one
    per frame. If the physics becomes unstable (:class:`acquisition.contact.SimulationUnstableError`), the
    file is closed unfinished with its message as ``stop_reason`` and the error raised; on Ctrl-C (KeyboardInterrupt)
    too, with ``stop_reason`` 'interrupted ...' (the control rows since the last frame are not written)."""
    pending: list[dict] = []
    last_logged = [-np.inf]

    def write_pending() -> None:
        if pending:
            writer.append_control_rows({k: np.array([r[k] for r in pending], float) for k in CONTROL_FIELDS})
            pending.clear()

    def on_control(row: dict) -> None:
        pending.append(row)
        if rec is not None and row["time"] - last_logged[0] >= _RECORD_CONTROL_PERIOD_S:
            last_logged[0] = row["time"]
            log_control(rec, row)

    executed: list[np.ndarray] = []
    executed_times: list[float] = []

    def on_frame(frame: dict) -> None:
        write_pending()
        writer.append_frame(frame)
        if rec is not None:
            log_frame(rec, frame, loop.probe, loop.session)
            executed.append(frame["ground_truth/base_T_probe"][:3, 3])
            executed_times.append(float(frame["time"]))

    with writer:
        try:
            result = loop.run(on_frame=on_frame, on_control=on_control)
        except SimulationUnstableError as exc:   # left unfinished, with every frame and control row so far
            write_pending()
            writer.set_attrs({"stop_reason": str(exc)})
            raise
        except KeyboardInterrupt:   # Ctrl-C may have come inside a write: the buffered rows are left out
            writer.set_attrs({"stop_reason": "interrupted (Ctrl-C / SIGINT)"})
            raise
        write_pending()
        writer.set_attrs({"stop_reason": result.stop_reason, **closest_bed_attrs(result)})
    if rec is not None:
        strips = executed_strips(np.reshape(executed, (-1, 3)), np.array(executed_times),
                                 max_gap_s=2.0 / loop.params.image_rate_hz)
        log_scan_end(rec, strips, loop.session, result.duration_s)
    return result


def executed_strips(positions_m: np.ndarray, times_s: np.ndarray, max_gap_s: float) -> list[np.ndarray]:
    """The executed probe path, positions (N, 3) m at frame times (N,) s, as line strips broken where no
    frame came for more than ``max_gap_s`` (the loop records no frames in the transits between passes: a
    straight line across such a gap is no path the probe took). Strips of one point are left out."""
    breaks = np.flatnonzero(np.diff(times_s) > max_gap_s) + 1
    return [strip for strip in np.split(positions_m, breaks) if len(strip) > 1]


def closest_bed_attrs(result: ScanResult) -> dict:
    """The arm's closest approach to the bed over the whole scan (every phase) as scan.h5 attributes:
    ``arm_bed_clearance_min_m`` (m, < 0 overlapping), ``arm_bed_clearance_link`` and
    ``arm_bed_clearance_time_s``; {} when it was never checked."""
    if result.closest_bed is None:
        return {}
    return {"arm_bed_clearance_min_m": result.closest_bed.distance_m,
            "arm_bed_clearance_link": result.closest_bed.link_name,
            "arm_bed_clearance_time_s": result.closest_bed_time_s}


def check_plan_tissue(plan: Plan, tissue, plan_path: str | Path = "plan.h5") -> None:
    """Refuse a plan made on another surface than the tissue the scan images (the config's ``[tissue]``):
    the robot would follow a path planned on one surface over another, placed by ``[placement]``. A plan
    whose surface has no name is not checked."""
    if plan.surface_name and plan.surface_name != tissue.name:
        raise InputError(
            f"{plan_path} was planned on {plan.surface_name!r}, but the scan images the config's tissue "
            f"{tissue.name!r} ([tissue] kind, path) at [placement]; to scan your own surface, name it in the "
            f"config ([tissue] kind = \"mesh\" or \"mri\", path = the file, [placement] its pose) and pass "
            f"the same --config to rbus plan and rbus scan (or rbus run --config)")


def run(config: RunConfig, out_dir: str | Path, plan_file: str | Path | None = None, force: bool = False,
        scan_file: str | Path | None = None) -> Path:
    """Scan the plan (default ``out_dir/plan.h5``) into ``out_dir/scan.h5`` and the recording."""
    from acquisition.tissue_models import load_tissue_model

    out_dir = Path(out_dir)
    plan_path = Path(plan_file) if plan_file is not None else out_dir / "plan.h5"
    path = Path(scan_file) if scan_file is not None else out_dir / SCAN_FILE
    plan = read_plan(plan_path, with_ground_truth=True)
    truth = plan.true_base_T_phantom if plan.true_base_T_phantom is not None else true_base_T_phantom(config.placement)
    # absolute: a relative path would be read against the reader's working folder, not the scan's
    attrs = {"plan_file": str(plan_path.resolve()), "variant": plan.variant, "servo": bool(config.servo.enabled),
             "controller": config.servo.controller, "seed": config.seed, "config": to_dict(config),
             "feature_names": list(FEATURE_NAMES)}
    tissue = load_tissue_model(config)
    check_replaceable(path, force)   # at once, before the set-up's seconds
    check_plan_tissue(plan, tissue, plan_path)
    loop = prepare(config, plan, tissue, truth, config.seed)   # (its refusals leave an old scan.h5 as it was)
    writer = open_scan_file(path, truth, attrs, overwrite=force)
    say(f"scan: {len(plan)} waypoints, {plan.s[-1] * 1e3:.0f} mm at {config.trajectory.scan_speed_m_s * 1e3:.0f} mm/s, "
        f"servo {'on (' + config.servo.controller + ')' if config.servo.enabled else 'off'} -> {path}")
    if isinstance(loop.trajectory, MultiPassTrajectory) and config.trajectory.joint_transits:
        joint = sum(p.approach is not None for p in loop.trajectory.passes)
        total = len(loop.trajectory.passes) - 1
        say(f"scan: {joint} of {total} transits between the passes in joint space"
            + (" (the others Cartesian: no route clear of the bed, acquisition/joint_transit.py)" if joint < total
               else ""))
    with stage_recording(out_dir, "scan") as rec:
        log_static(rec, tissue, truth, loop.session)
        result = scan_to_file(loop, writer, rec=rec)
    say(f"scan: {result.n_frames} frames, {result.duration_s:.1f} s simulated, stop: {result.stop_reason}")
    return path


def log_static(rec: rr.RecordingStream, tissue, base_T_phantom: np.ndarray, session: RobotSession) -> None:
    """The tissue at its true pose (``world/phantom``, its skin in the phantom frame), the bed, the robot's
    link shapes and the plots' series names with units and the SAIP limits."""
    rec.log("world/phantom", rr.Transform3D(translation=base_T_phantom[:3, 3], mat3x3=base_T_phantom[:3, :3]),
            static=True)
    rec.log("world/phantom/skin", rr.Mesh3D(vertex_positions=tissue.surface_vertices_m,
                                            triangle_indices=tissue.surface_faces,
                                            albedo_factor=[235, 200, 170, 90]), static=True)
    _log_bed(rec, session.scene.params)
    log_robot_geometry(rec)
    for path, name in _SERIES_NAMES.items():
        rec.log(path, rr.SeriesLines(names=name), static=True)
    rec.log("plots/tanks/energy", rr.SeriesLines(names=[f"{joint} (J)" for joint in JOINT_NAMES]), static=True)
    for path, name in (("plots/energy/limit_j", "Emax (J)"), ("plots/power/limit_w", "Pmax (W)")):
        rec.log(path, rr.SeriesLines(names=name, colors=_LIMIT_COLOUR, widths=1.0), static=True)


def log_scan_end(rec: rr.RecordingStream, executed_m: list[np.ndarray], session: RobotSession, end_s: float) -> None:
    """After the loop: the executed probe path (strips of (N, 3) m, :func:`executed_strips`) and the SAIP
    limits Emax, Pmax as lines over the scan."""
    if executed_m:
        rec.log("world/scan/executed_path", rr.LineStrips3D(executed_m, colors=_EXECUTED_COLOUR, radii=0.0005),
                static=True)
    saip = session.controller.params
    for t in (0.0, end_s):
        rec.set_time("time", duration=t)
        rec.log("plots/energy/limit_j", rr.Scalars(saip.max_energy_j))
        rec.log("plots/power/limit_w", rr.Scalars(saip.max_power_w))


def _log_bed(rec: rr.RecordingStream, params: SceneParams) -> None:
    """The bed as four slabs around the breast hole (the scene's geometry, ``acquisition.scene``)."""
    centers, sizes = (np.array(column) for column in zip(*bed_slabs(params)))
    rec.log("world/bed", rr.Boxes3D(centers=centers, half_sizes=sizes / 2, colors=[[80, 115, 150, 110]],
                                    fill_mode="solid"), static=True)


def _quad(probe: ProbeParams) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The image plane in the probe frame: corners, two triangles, texture coordinates."""
    half, depth = probe.aperture_m / 2, probe.depth_m
    corners = np.array([[-half, 0, 0], [half, 0, 0], [half, 0, depth], [-half, 0, depth]])
    return corners, np.array([[0, 1, 2], [0, 2, 3]]), np.array([[0, 0], [1, 0], [1, 1], [0, 1.0]])


def log_frame(rec: rr.RecordingStream, frame: dict, probe: ProbeParams, session: RobotSession) -> None:
    """One frame: the probe and robot moving, the image textured in place, the maps and the time series."""
    rec.set_time("time", duration=float(frame["time"]))
    true_pose = frame["ground_truth/base_T_probe"]
    rec.log("world/probe", rr.Transform3D(translation=true_pose[:3, 3], mat3x3=true_pose[:3, :3]))
    corners, triangles, uv = _quad(probe)
    texture = np.repeat(frame["image"][::_TEXTURE_STEP, ::_TEXTURE_STEP, None], 3, axis=2)   # textures are RGB
    rec.log("world/probe/image_plane", rr.Mesh3D(vertex_positions=corners, triangle_indices=triangles,
                                                 vertex_texcoords=uv, albedo_texture=texture,
                                                 face_rendering="DoubleSided"))
    log_robot_pose(rec, session.model, session.scene.data.qpos.copy())
    rec.log("world/scan/base_T_ref", rr.Points3D([frame["base_T_ref"][:3, 3]], colors=[40, 200, 80], radii=0.0015))
    rec.log("world/scan/base_T_vs", rr.Points3D([frame["base_T_vs"][:3, 3]], colors=[230, 60, 200], radii=0.0015))
    rec.log("image/ultrasound", rr.Image(square_pixels(frame["image"], probe)).compress(jpeg_quality=_JPEG_QUALITY))
    confidence = square_pixels(np.clip(frame["confidence"], 0, 1) * 255, probe)
    rec.log("image/confidence", rr.Image(confidence).compress(jpeg_quality=_JPEG_QUALITY))
    rec.log("plots/confidence/c_mean", rr.Scalars(frame["c_mean"]))
    rec.log("plots/servo/z_mm", rr.Scalars(frame["adj_z_m"] * 1e3))
    rec.log("plots/servo/theta_deg", rr.Scalars(np.rad2deg(frame["adj_theta_rad"])))
    rec.log("plots/contact/force_n", rr.Scalars(frame["contact_force_n"]))
    rec.log("plots/bed/clearance_mm", rr.Scalars(frame["arm_bed_clearance_m"] * 1e3))


def square_pixels(image: np.ndarray, probe: ProbeParams) -> np.ndarray:
    """``image`` (rows, columns) resampled along its columns so that a pixel is as wide as it is deep (the
    viewer draws pixels square; the probe's columns are wider than its rows are deep), as uint8."""
    dx, dz = probe.pixel_spacing_m
    columns = image.shape[1]
    x = np.linspace(0, columns - 1, int(round(columns * dx / dz)))
    left = np.minimum(x.astype(int), columns - 2)
    w = x - left
    return np.clip(image[:, left] * (1 - w) + image[:, left + 1] * w + 0.5, 0, 255).astype(np.uint8)


def log_control(rec: rr.RecordingStream, row: dict) -> None:
    """Energy, power, SAIP scalings and tank levels of one control row."""
    rec.set_time("time", duration=float(row["time"]))
    for path, keys in (("plots/energy", ("total_energy_j", "kinetic_energy_j", "spring_energy_j")),
                       ("plots/power", ("motion_power_w", "controller_power_w")), ("plots/saip", ("lambda", "beta"))):
        for key in keys:
            rec.log(f"{path}/{key}", rr.Scalars(float(row[key])))
    rec.log("plots/tanks/energy", rr.Scalars(np.asarray(row["tank_energy_j"], float)))
