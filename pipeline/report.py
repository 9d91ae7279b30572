"""``report.md`` of a run: what ran, the key figures of each stage and PNG figures, from the run folder.

Stages share data through files, and so does the report: it reads ``plan.h5``, ``scan.h5``,
``volume.h5``, ``registration.json`` (and its PNGs), the runner's manifests ``.rbus/*.json`` and the
config snapshot ``config.json``; figures go to ``DIR/figures/``. A stage whose file is absent gets a
section saying it was not run; an unreadable file is named with the reason. Millimetres and degrees
here (a report is an edge of the system); the figures themselves come from :mod:`pipeline.summary`.
"""

from __future__ import annotations

import importlib.metadata
import json
import platform
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from pipeline import summary  # noqa: E402
from pipeline.params import to_dict  # noqa: E402
from pipeline.run import MANIFEST_DIR, read_manifest  # noqa: E402
from pipeline import se3  # noqa: E402
from pipeline.store import StoreError, json_object  # noqa: E402
from pipeline.store.plan import read_plan  # noqa: E402
from pipeline.store.scan import Scan, read_scan  # noqa: E402
from registration.report import read_registered_pose  # noqa: E402

REPORT_FILE = "report.md"
CONFIG_FILE = "config.json"
FIGURE_DIR = "figures"
# Distributions whose versions the report lists (import name differs for some: pin is pinocchio).
PACKAGES = ("rbus", "numpy", "scipy", "h5py", "mujoco", "pin", "open3d", "rerun-sdk", "trimesh",
            "opencv-python-headless", "scikit-image", "matplotlib")
DPI = 110


def write_report(out_dir: str | Path, config=None) -> Path:
    """Write ``out_dir/report.md`` and its figures; returns the report's path.

    Parameters
    ----------
    out_dir : the run folder.
    config : the run's RunConfig; when given, its snapshot ``config.json`` is (re)written first. Without
        it the report uses an existing ``config.json``, else the scan's ``@config``.
    """
    out_dir = Path(out_dir)
    if not out_dir.is_dir():
        raise FileNotFoundError(f"run folder {out_dir} does not exist; pass the --out folder of `rbus run`")
    if config is not None:
        write_config_snapshot(out_dir, to_dict(config))
    figures_dir = out_dir / FIGURE_DIR
    figures_dir.mkdir(exist_ok=True)
    loaded = summary.load_run(out_dir)
    figures = summary.summarize(loaded)
    config_doc, config_source = _run_config(out_dir, loaded["scan"])
    lines = ["# rbus run report", "", f"Run folder: `{out_dir}`", ""]
    stale = _stale_recalibration(out_dir)
    lines += _what_ran(out_dir, config_doc, config_source, skip=summary.RECALIBRATION_STAGES if stale else ())
    lines += _plan_section(loaded["plan"], figures["plan"], figures_dir)
    lines += _scan_section(loaded["scan"], figures["scan"], figures_dir)
    lines += _reconstruct_section(loaded["reconstruct"], figures["reconstruct"], figures_dir)
    lines += _register_section(out_dir, loaded["register"], figures["register"])
    lines += _recalibration_section(out_dir, figures["scan"], stale)
    path = out_dir / REPORT_FILE
    tmp = path.with_name(path.name + ".partial")
    tmp.write_text("\n".join(lines) + "\n")
    tmp.replace(path)
    return path


def write_config_snapshot(out_dir: Path, config_dict: dict) -> Path:
    """``out_dir/config.json``: the run's full config (every key, defaults included)."""
    path = out_dir / CONFIG_FILE
    tmp = path.with_name(path.name + ".partial")
    tmp.write_text(json.dumps(config_dict, indent=2, sort_keys=True) + "\n")
    tmp.replace(path)
    return path


def package_versions() -> dict[str, str]:
    """Installed versions of the packages the pipeline rests on (``"not installed"`` if absent)."""
    versions = {"python": platform.python_version()}
    for name in PACKAGES:
        try:
            versions[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            versions[name] = "not installed"
    return versions


def _run_config(out_dir: Path, scan) -> tuple[dict | None, str]:
    """The run's config and where it came from: config.json, else the scan's @config."""
    path = out_dir / CONFIG_FILE
    if path.is_file():
        try:
            return json_object(path.read_text(), str(path), "the scan's @config is used"), CONFIG_FILE
        except StoreError:   # damaged: fall back to the scan's
            pass
    try:
        doc = summary.scan_config(scan) if isinstance(scan, Scan) else {}
    except StoreError:
        doc = {}
    return (doc, f"{summary.SCAN_FILE} @config") if doc else (None, "")


def _manifests(out_dir: Path) -> list[dict]:
    """The runner's stage manifests, in pipeline order (unknown stages last)."""
    found = [m for m in map(read_manifest, (out_dir / MANIFEST_DIR).glob("*.json")) if m is not None]
    order = [*summary.STAGE_FILES, "report"]
    return sorted(found, key=lambda m: (order.index(m["stage"]) if m.get("stage") in order else len(order),
                                        str(m.get("stage"))))


def _what_ran(out_dir: Path, config_doc: dict | None, config_source: str, skip: tuple[str, ...] = ()) -> list[str]:
    lines = ["## What ran", ""]
    manifests = [m for m in _manifests(out_dir) if m.get("stage") not in skip]
    if manifests:
        lines += ["| stage | seconds | outputs |", "|---|---|---|"]
        lines += [f"| {m.get('stage', '?')} | {m.get('seconds', float('nan')):.1f} | "
                  f"{', '.join(f'`{n}`' for n in m.get('outputs', {}))} |" for m in manifests]
    else:
        lines.append("No runner manifests (`.rbus/*.json`): the stages were run one by one.")
    present = [(stage, name) for stage, name in summary.STAGE_FILES.items() if (out_dir / name).is_file()]
    lines += ["", "Files: " + (", ".join(f"`{name}` ({(out_dir / name).stat().st_size / 1e6:.2f} MB)"
                                         for _, name in present) or "none of the stage outputs"), ""]
    if config_doc is None:
        lines += ["Config: unknown (no `config.json` and no scan `@config`).", ""]
    else:
        lines += [f"Seed: **{config_doc.get('seed')}**; tissue: **{config_doc.get('tissue', {}).get('kind')}**; "
                  f"path: **{config_doc.get('plan', {}).get('path')}** (config from `{config_source}`)", "",
                  "<details><summary>Full config</summary>", "", "```json",
                  json.dumps(config_doc, indent=2, sort_keys=True), "```", "", "</details>", ""]
    lines += ["Package versions: " + ", ".join(f"{k} {v}" for k, v in package_versions().items()), ""]
    return lines


def _not_run(title: str, figures: dict | None, file_name: str) -> list[str] | None:
    """The section text for an absent or unreadable stage output, else None."""
    if figures is None:
        return [f"## {title}", "", f"Stage not run: no `{file_name}` in the run folder.", ""]
    if "error" in figures:
        return [f"## {title}", "", f"`{file_name}` could not be read: {figures['error']}", ""]
    return None


def _mm(v: float) -> str:
    return f"{1e3 * v:.1f}"


def _plan_section(plan, f: dict | None, figures_dir: Path) -> list[str]:
    missing = _not_run("Plan", f, summary.PLAN_FILE)
    if missing:
        return missing
    lines = ["## Plan", "", "| | |", "|---|---|",
             f"| path | {f['path_kind']}, variant {f['variant']}, on {f['surface'] or 'a user surface'} |",
             f"| waypoints | {f['waypoints']} in {f['passes']} pass(es) |",
             f"| path length | {_mm(f['path_length_m'])} mm along the surface |",
             f"| tilt from the ray direction | {np.rad2deg(f['tilt_min_rad']):.1f} to "
             f"{np.rad2deg(f['tilt_max_rad']):.1f} deg |",
             f"| height along the rays | {_mm(f['height_min_m'])} to {_mm(f['height_max_m'])} mm |",
             f"| rays that missed | {f['rays_missed']} |",
             f"| waypoints left out | {_dropped(f['dropped'])} |", ""]
    figure = _plan_figure(plan, figures_dir / "plan.png")
    return lines + [f"![plan: waypoints on the surface]({FIGURE_DIR}/{figure.name})", ""]


def _dropped(dropped: dict[str, int]) -> str:
    """'141: 97 x out of reach; ...' from the plan's reason -> count, or 'none'."""
    total = sum(dropped.values())
    return f"{total}: " + "; ".join(f"{n} x {why}" for why, n in dropped.items()) if total else "none"


def _plan_figure(plan, path: Path) -> Path:
    """Waypoints over the surface seen along the rays, coloured by tilt; tilt and height along the path."""
    f = summary.plan_figures(plan)
    tilt_rad, height_m = summary.plan_tilt_height(plan)
    tilt = np.rad2deg(tilt_rad)
    plane = _plane_across(np.asarray(plan.path_params.get("ray_direction", (0.0, 0.0, 1.0)), float))
    p = 1e3 * plan.phantom_T_probe[:, :3, 3] @ plane.T
    fig, (ax0, ax1) = plt.subplots(1, 2, figsize=(11, 4.2))
    v = 1e3 * plan.surface_vertices_m @ plane.T
    ax0.scatter(v[:, 0], v[:, 1], s=0.2, c="0.85")
    for k in np.unique(plan.segment):
        ax0.plot(p[plan.segment == k, 0], p[plan.segment == k, 1], c="0.4", lw=0.8)
    sc = ax0.scatter(p[:, 0], p[:, 1], c=tilt, s=10, cmap="viridis")
    fig.colorbar(sc, ax=ax0, label="tilt (deg)")
    ax0.set(aspect="equal", xlabel="u (mm, phantom x for rays along z)", ylabel="v (mm, phantom y)",
            title=f"{f['waypoints']} waypoints, {f['passes']} pass(es)")
    s = 1e3 * plan.s
    ax1.plot(s, 1e3 * height_m, c="tab:blue")
    ax1.set(xlabel="arc length s (mm)", ylabel="height along the rays (mm)", title="along the path")
    twin = ax1.twinx()
    twin.plot(s, tilt, c="tab:orange")
    twin.set_ylabel("tilt (deg)", color="tab:orange")
    fig.tight_layout()
    fig.savefig(path, dpi=DPI)
    plt.close(fig)
    return path


def _plane_across(ray: np.ndarray) -> np.ndarray:
    """Two orthonormal rows (u, v) across the ray direction: phantom x and y for a ray along +z. (2, 3)."""
    ray = ray / np.linalg.norm(ray)
    seed = np.eye(3)[0] if abs(ray[0]) < 0.9 else np.eye(3)[1]
    u = seed - (seed @ ray) * ray
    u /= np.linalg.norm(u)
    return np.stack([u, np.cross(ray, u)])


def _scan_section(scan, f: dict | None, figures_dir: Path) -> list[str]:
    missing = _not_run("Scan", f, summary.SCAN_FILE)
    if missing:
        return missing

    def get(key, fmt="{:.3f}", scale=1.0):
        return fmt.format(scale * f[key]) if key in f else "not recorded"

    def against(peak, limit, unit):
        if peak not in f:
            return "not recorded"
        text = f"{f[peak]:.3f} {unit}"
        return text + (f" (limit {f[limit]:.3f} {unit}, {100 * f[peak] / f[limit]:.0f} %)" if limit in f else "")

    lines = ["## Scan", "", "| | |", "|---|---|",
             f"| frames | {f['frames']} recorded ({f['frames_scan']} along the path), "
             f"{'complete' if f['complete'] else 'INTERRUPTED'}, stop: {f['stop_reason'] or 'n/a'} |",
             f"| duration | {f['duration_s']:.2f} s simulated ({f['control_rows']} control rows) |",
             f"| mean confidence (top section, along the path) | {get('mean_confidence_scan')} |",
             f"| frames in contact (force > 0, along the path) | {get('contact_fraction_scan', '{:.0f} %', 100)} |",
             f"| coupled scan lines (along the path) | {get('coupled_lines_scan', '{:.0f} %', 100)} |",
             f"| contact force | mean {get('force_mean_scan_n', '{:.2f}')} N in contact, "
             f"max {get('force_max_n', '{:.2f}')} N |",
             f"| closest approach of the arm to the bed (< 0: overlapping) | {_closest_bed(f)} |",
             f"| probe jitter about its 0.5 s course (along the path) | {_jitter(f)} |",
             f"| energy peak E_tot | {against('energy_max_j', 'energy_limit_j', 'J')} |",
             f"| power peak P_m | {against('power_max_w', 'power_limit_w', 'W')} |",
             f"| energy limit active (lambda < 1) | {get('lambda_active_fraction', '{:.1f} %', 100)} of control "
             f"steps, lambda min {get('lambda_min')} |",
             f"| power limit active (beta > 1) | {get('beta_active_fraction', '{:.1f} %', 100)} of control "
             f"steps, beta max {get('beta_max')} |",
             f"| lowest tank level | {_tank_level(f)} |", ""]
    config = summary.scan_config(scan)
    names = [_confidence_force_figure(scan, config, figures_dir / "scan_confidence_force.png")]
    if scan.control.get("time") is not None and len(scan.control["time"]):
        names.append(_energy_power_figure(scan, config, figures_dir / "scan_energy_power.png"))
    return lines + [f"![scan]({FIGURE_DIR}/{p.name})" for p in names] + [""]


def _jitter(f: dict) -> str:
    if "probe_jitter_scan_mm" not in f:
        return "not recorded"
    return f"{f['probe_jitter_scan_mm']:.2f} mm rms ({f['probe_jitter_source']})"


def _closest_bed(f: dict) -> str:
    if "arm_bed_clearance_min_mm" not in f:
        return "not recorded"
    return (f"{f['arm_bed_clearance_min_mm']:.1f} mm, {f['arm_bed_clearance_link']}, "
            f"t = {f['arm_bed_clearance_time_s']:.1f} s")


def _shade_scan_phase(ax, scan) -> None:
    if "phase" not in scan.frames:
        return
    t = scan.frames["time"][summary.scan_phase_mask(scan)]
    if len(t):
        ax.axvspan(t[0], t[-1], color="0.93", zorder=0, label="scan phase")


def _confidence_force_figure(scan, config: dict, path: Path) -> Path:
    """Mean confidence with its set point and contact force along the scan."""
    t = scan.frames["time"]
    fig, (ax0, ax1) = plt.subplots(2, 1, figsize=(9, 5), sharex=True)
    for ax in (ax0, ax1):
        _shade_scan_phase(ax, scan)
    if "c_mean" in scan.frames:
        ax0.plot(t, scan.frames["c_mean"], label="mean confidence (top section)")
        c_set = config.get("servo", {}).get("c_set")
        if c_set is not None:
            ax0.axhline(c_set, ls="--", c="k", lw=0.8, label=f"set point {c_set:g}")
    ax0.set(ylabel="confidence", ylim=(0, 1.02))
    ax0.legend(loc="lower right", fontsize=8)
    if "contact_force_n" in scan.frames:
        ax1.plot(t, scan.frames["contact_force_n"], c="tab:red")
    ax1.set(xlabel="time (s)", ylabel="contact force (N)")
    fig.tight_layout()
    fig.savefig(path, dpi=DPI)
    plt.close(fig)
    return path


def _tank_level(f: dict) -> str:
    """The lowest tank level of the scan figures ``f``, its joint and time, against the threshold epsilon."""
    if "tank_min_j" not in f:
        return "not recorded"
    text = f"{f['tank_min_j']:.3f} J"
    if "tank_min_joint" in f:
        when = f" at {f['tank_min_time_s']:.1f} s" if "tank_min_time_s" in f else ""
        text += f" ({f['tank_min_joint']}{when})"
    if "tank_threshold_j" in f:
        text += f"; threshold {f['tank_threshold_j']:.3f} J"
        if "tank_low_fraction" in f:
            text += f", a tank below it on {100 * f['tank_low_fraction']:.1f} % of control steps"
    return text


def _energy_power_figure(scan, config: dict, path: Path) -> Path:
    """Energy and power against Emax / Pmax, lambda and beta, and the tank levels, at the control rate."""
    c, saip = scan.control, config.get("saip", {})
    t = c["time"]
    fig, axes = plt.subplots(4, 1, figsize=(9, 9), sharex=True)
    rows = ((("total_energy_j", "E_tot"), ("spring_energy_j", "V"), ("kinetic_energy_j", "T")), "energy (J)",
            "max_energy_j", "E_max"), \
           ((("motion_power_w", "P_m"),), "power (W)", "max_power_w", "P_max"), \
           ((("lambda", "lambda"), ("beta", "beta")), "scaling", None, None)
    for ax, (series, label, limit, limit_name) in zip(axes, rows):
        for key, name in series:
            if key in c:
                ax.plot(t, c[key], lw=0.9, label=name)
        if limit and limit in saip:
            ax.axhline(saip[limit], ls="--", c="k", lw=0.8, label=f"{limit_name} {saip[limit]:g}")
        ax.set_ylabel(label)
        ax.legend(loc="upper right", fontsize=8)
    if "tank_energy_j" in c:
        axes[3].plot(t, c["tank_energy_j"], lw=0.8)
        if "tank_threshold_j" in saip:
            axes[3].axhline(saip["tank_threshold_j"], ls="--", c="k", lw=0.8, label="threshold")
            axes[3].legend(loc="upper right", fontsize=8)
    axes[3].set(ylabel="tank energy (J)", xlabel="time (s)")
    fig.tight_layout()
    fig.savefig(path, dpi=DPI)
    plt.close(fig)
    return path


def _reconstruct_section(volume, f: dict | None, figures_dir: Path) -> list[str]:
    missing = _not_run("Reconstruction", f, summary.VOLUME_FILE)
    if missing:
        return missing
    nx, ny, nz = f["voxels_xyz"]
    if "coverage" in f:
        coverage = (f"**{100 * f['coverage']:.1f} %** of the breast tissue ({f['tissue_volume_m3'] * 1e6:.0f} cm^3) "
                    f"lies in hit voxels, {100 * f['coverage_with_filled']:.1f} % with the filled holes")
    else:
        coverage = f"not available: {f['coverage_unavailable']}"
    lines = ["## Reconstruction", "", "| | |", "|---|---|",
             f"| volume | {nx} x {ny} x {nz} voxels of {' x '.join(_mm(s) for s in f['spacing_m'])} mm "
             f"({' x '.join(_mm(e) for e in f['extent_m'])} mm), method {f['method']} |",
             f"| frames used | {f['frames_used']} of {f['frames_total']} |",
             f"| coverage of the breast tissue | {coverage} |",
             f"| voxels hit | {100 * f['hit_fraction']:.1f} % of the volume |",
             f"| holes filled | {f['holes_filled_voxels']} voxels ({100 * f['holes_filled_of_unhit']:.1f} % of the "
             f"voxels not hit) |",
             f"| mean intensity of hit voxels | {f['mean_intensity_hit']:.1f} |", ""]
    figure = _volume_figure(volume, figures_dir / "volume_slices.png")
    return lines + [f"![volume mid-slices]({FIGURE_DIR}/{figure.name})", ""]


def _volume_figure(volume, path: Path) -> Path:
    """Three orthogonal slices through the volume's centre (voids shown dark blue)."""
    data = np.ma.masked_where(~(volume.mask | volume.filled), volume.data)
    nz, ny, nx = data.shape
    sx, sy, sz = 1e3 * np.asarray(volume.spacing_m)
    cmap = plt.get_cmap("gray").with_extremes(bad="midnightblue")
    hi = float(np.percentile(volume.data[volume.mask], 99.5)) if volume.mask.any() else 1.0
    fig, axes = plt.subplots(1, 3, figsize=(12, 4))
    for ax, (title, image, extent, labels) in zip(axes, (
            (f"z = {nz // 2}", data[nz // 2], (0, nx * sx, ny * sy, 0), ("x (mm)", "y (mm)")),
            (f"y = {ny // 2}", data[:, ny // 2, :], (0, nx * sx, nz * sz, 0), ("x (mm)", "z (mm)")),
            (f"x = {nx // 2}", data[:, :, nx // 2], (0, ny * sy, nz * sz, 0), ("y (mm)", "z (mm)")))):
        ax.imshow(image, cmap=cmap, vmin=0, vmax=max(hi, 1e-12), extent=extent, interpolation="nearest")
        ax.set(title=f"mid-slice {title}", xlabel=labels[0], ylabel=labels[1])
    fig.suptitle("volume (volume frame, voxel 0 at the origin)")
    fig.tight_layout()
    fig.savefig(path, dpi=DPI)
    plt.close(fig)
    return path


def _stale_recalibration(out_dir: Path) -> str | None:
    """Why ``DIR/recalibrated/`` does not belong to the current registration, or None when it does (or
    is absent): its plan must have been made on the pose that ``registration.json`` now holds."""
    replan = out_dir / summary.RECALIBRATED_DIR / summary.PLAN_FILE
    registration = out_dir / summary.STAGE_FILES["register"]
    if not replan.is_file():
        return None
    if not registration.is_file():
        return f"there is no `{registration.name}` it could have come from"
    try:
        registered = read_registered_pose(registration)
    except ValueError as exc:
        return f"the current registration is not usable ({exc})"
    translation, rotation = se3.distance(read_plan(replan).base_T_phantom, registered)
    if translation > 1e-9 or rotation > 1e-9:
        return (f"its plan was made on a pose {translation * 1e3:.2f} mm / {np.degrees(rotation):.2f} deg from "
                f"the one `{registration.name}` now holds (an earlier registration)")
    return None


def _recalibration_section(out_dir: Path, before: dict | None, stale: str | None) -> list[str]:
    """Before/after of ``rbus run --recalibrate``: the scan on the assumed pose against the scan re-planned
    on the registered pose (``DIR/recalibrated/``); nothing when no re-scan was made, a note when the
    re-scan is from an earlier registration."""
    rescan = out_dir / summary.RECALIBRATED_DIR / summary.SCAN_FILE
    if not rescan.is_file() or before is None:
        return []
    if stale:
        return ["## Recalibration", "", f"`{summary.RECALIBRATED_DIR}/` is not compared: {stale}. "
                "`rbus run --recalibrate` redoes it on the current registration.", ""]
    after = summary.scan_figures(read_scan(rescan))
    rows = [("mean confidence (top section, along the path)", "mean_confidence_scan", "{:.3f}", 1.0),
            ("frames in contact (along the path)", "contact_fraction_scan", "{:.0f} %", 100.0),
            ("indentation of coupled lines (mm)", "indentation_mean_scan_mm", "{:.2f}", 1.0),
            ("contact force in contact (N)", "force_mean_scan_n", "{:.2f}", 1.0)]

    def cell(f, key, fmt, scale):
        return fmt.format(scale * f[key]) if key in f else "not recorded"

    lines = ["## Recalibration", "",
             f"The path re-planned on the registered phantom pose and scanned again (`{summary.RECALIBRATED_DIR}/`).", "",
             "| | assumed pose | registered pose |", "|---|---|---|"]
    lines += [f"| {title} | {cell(before, key, fmt, scale)} | {cell(after, key, fmt, scale)} |"
              for title, key, fmt, scale in rows]
    errors = [_calibration_error(folder / summary.PLAN_FILE) for folder in (out_dir, out_dir / summary.RECALIBRATED_DIR)]
    if all(e is not None for e in errors):
        lines.append("| plan's phantom pose against the truth | " + " | ".join(
            f"{t * 1e3:.2f} mm, {np.degrees(r):.2f} deg" for t, r in errors) + " |")
    return lines + [""]


def _calibration_error(plan_file: Path) -> tuple[float, float] | None:
    """Translation (m) and rotation (rad) of a plan's assumed base_T_phantom from the true one, if known."""
    if not plan_file.is_file():
        return None
    plan = read_plan(plan_file, with_ground_truth=True)
    if plan.true_base_T_phantom is None:
        return None
    return se3.distance(plan.base_T_phantom, plan.true_base_T_phantom)


def _register_section(out_dir: Path, doc, f: dict | None) -> list[str]:
    missing = _not_run("Registration", f, summary.REGISTRATION_FILE)
    if missing:
        return missing
    lines = ["## Registration", "", f"Status: **{f['status']}** (start: {f['start']}, {f['contact_points']} "
             f"contact points)", ""]
    if f["free_directions"]:
        lines += ["Under-constrained directions (kept at the assumed pose):", ""]
        lines += [f"- {d}" for d in f["free_directions"]] + [""]
    if "pose_error_translation_m" in f:
        lines += ["| against simulation truth | translation (mm) | rotation (deg) |", "|---|---|---|"]
        if "initial_pose_error_translation_m" in f:
            lines.append(f"| calibration error before (assumed pose) | "
                         f"{1e3 * f['initial_pose_error_translation_m']:.3f} | "
                         f"{np.rad2deg(f['initial_pose_error_rotation_rad']):.3f} |")
        lines.append(f"| error after registration | {1e3 * f['pose_error_translation_m']:.3f} | "
                     f"{np.rad2deg(f['pose_error_rotation_rad']):.3f} |")
        if "initial_pose_error_translation_m" in f and f["initial_pose_error_translation_m"] > 0:
            recovered = 1 - f["pose_error_translation_m"] / f["initial_pose_error_translation_m"]
            lines += ["", f"Calibration error recovered (translation): {100 * recovered:.0f} %"
                      + (" (negative: the registration moved away from the truth)" if recovered < 0 else "")]
        lines.append("")
    else:
        lines += ["No simulation truth: pose errors are not available.", ""]
    if "tre_m" in f:
        lines += ["| landmark | TRE (mm) |", "|---|---|"]
        lines += [f"| {name} | {1e3 * v:.3f} |" for name, v in f["tre_m"].items()] + [""]
    if f.get("icp_inlier_rmse_m") is not None:
        lines += [f"ICP inlier RMSE {1e3 * f['icp_inlier_rmse_m']:.3f} mm; mean contact-point distance to the "
                  f"skin after registration {1e3 * f.get('surface_distance_after_mean_m', float('nan')):.3f} mm.", ""]
    pictures = [(name, file) for name, file in doc.get("figures", {}).items() if (out_dir / file).is_file()]
    lines += [f"![registration {name}]({file})" for name, file in pictures]
    details = Path(summary.REGISTRATION_FILE).with_suffix(".md")
    if (out_dir / details).is_file():
        lines += ["", f"Details: [{details}]({details})"]
    return lines + [""]
