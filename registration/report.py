"""The registration report: ``registration.json``, a Markdown page with PNG figures, and the overlay in the
Rerun recording (the MRI skin at the assumed and at the registered pose, with the contact points).

Figures in millimetres and degrees. When there is no simulation truth the page lists what it cannot give.
"""

from __future__ import annotations

import json
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import rerun as rr  # noqa: E402

from pipeline import se3  # noqa: E402
from pipeline.errors import InputError  # noqa: E402
from registration.register import Registration  # noqa: E402
from registration.skin_target import SkinTarget  # noqa: E402

SCHEMA = "rbus.registration/1"


def write_json(path: Path, evaluation: dict, inputs: dict) -> Path:
    """``registration.json``: the evaluation (``mri_T_base`` first) plus the inputs it came from; a figure
    that is not a finite number (the ICP's inlier RMSE without inliers) is written as null, since JSON has
    no NaN or infinity (other readers, jq or JavaScript, refuse them)."""
    doc = {"schema": SCHEMA, "mri_T_base": evaluation["mri_T_base"], "frames": "mri_T_base maps base (robot) "
           "coordinates, metres, to phantom = MRI coordinates, metres", **evaluation, "inputs": inputs}
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".partial")
    tmp.write_text(json.dumps(_json_value(doc), indent=2, allow_nan=False) + "\n")
    tmp.replace(path)
    return path


def read_registered_pose(path: str | Path) -> np.ndarray:
    """The registered phantom pose base_T_phantom = inv(mri_T_base) from ``registration.json``, e.g. to
    re-plan with it. An under-constrained result is usable (its free directions are the assumed pose's);
    an implausible one is refused."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path} does not exist; run `rbus register` first")
    try:
        doc = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise InputError(f"{path} is not JSON ({exc}); rerun `rbus register`") from exc
    if not isinstance(doc, dict) or doc.get("schema") != SCHEMA:
        schema = doc.get("schema") if isinstance(doc, dict) else f"none: a JSON {type(doc).__name__}"
        raise InputError(f"{path} is not a {SCHEMA} file (schema {schema!r}); rerun `rbus register`")
    if "mri_T_base" not in doc:
        raise InputError(f"{path} has no mri_T_base; rerun `rbus register`")
    if doc.get("status") == "implausible":
        raise InputError(f"{path}: the registration is implausible ({doc.get('implausible')}); not using it")
    try:
        mri_T_base = np.array(doc["mri_T_base"], float)
    except (TypeError, ValueError) as exc:
        raise InputError(f"{path}: mri_T_base is not a 4x4 matrix of numbers ({exc}); rerun `rbus register`") from exc
    mri_T_base = se3.check_rigid(mri_T_base, f"{path}: mri_T_base")
    return se3.inv(mri_T_base)


def _json_value(value):
    """``value`` in JSON's types: numpy arrays and scalars as lists and Python numbers, paths as strings, a
    NaN or infinite float as None (JSON has neither); other types are left for json.dumps to refuse."""
    if isinstance(value, dict):
        return {k: _json_value(v) for k, v in value.items()}
    if isinstance(value, np.ndarray):
        value = value.tolist()
    if isinstance(value, (list, tuple)):
        return [_json_value(v) for v in value]
    if isinstance(value, (np.floating, np.integer, np.bool_)):
        value = value.item()
    if isinstance(value, Path):
        return str(value)
    if isinstance(value, float) and not np.isfinite(value):
        return None
    return value


def _colour_scale_mm(distances_mm: np.ndarray) -> float:
    """The colour scale (mm) of signed distances: their 95th percentile of |d|, at least 1 mm (1 mm for none)."""
    return max(1.0, float(np.percentile(np.abs(distances_mm), 95))) if len(distances_mm) else 1.0


def signed_distance_mm(points_base_m: np.ndarray, mri_T_base: np.ndarray, target: SkinTarget) -> np.ndarray:
    """Signed distance (mm, + outside the skin) of base-frame points mapped by ``mri_T_base``."""
    p = se3.apply(mri_T_base, points_base_m)
    closest, normals = target.closest(p)
    return 1e3 * ((p - closest) * normals).sum(axis=1)


def overlay_figure(path: Path, registration: Registration, target: SkinTarget) -> Path:
    """Contact points on the MRI skin before (assumed pose) and after registration, two views each,
    coloured by signed distance to the skin."""
    stages = [("after registration", registration.mri_T_base)]
    if registration.assumed_mri_T_base is not None:
        stages.insert(0, ("before (assumed pose)", registration.assumed_mri_T_base))
    fig, axes = plt.subplots(len(stages), 2, figsize=(10, 4.2 * len(stages)), squeeze=False)
    skin = 1e3 * target.vertices_m
    points = registration.contacts.points_m
    for row, (title, T) in enumerate(stages):
        p = 1e3 * se3.apply(T, points)
        d = signed_distance_mm(points, T, target)
        lim = _colour_scale_mm(d)
        for col, (i, j, view) in enumerate(((0, 2, "side (x-z)"), (0, 1, "from below (x-y)"))):
            ax = axes[row, col]
            ax.scatter(skin[:, i], skin[:, j], s=0.3, c="0.8")
            sc = ax.scatter(p[:, i], p[:, j], s=1.5, c=d, cmap="coolwarm", vmin=-lim, vmax=lim)
            ax.set_aspect("equal")
            ax.set_xlabel(f"MRI {'xyz'[i]} (mm)")
            ax.set_ylabel(f"MRI {'xyz'[j]} (mm)")
            ax.set_title(f"{title}: {view}")
            fig.colorbar(sc, ax=ax, shrink=0.8, label="signed distance to skin (mm)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def distance_figure(path: Path, registration: Registration, target: SkinTarget) -> Path:
    """Histogram of contact-point distances to the skin before and after."""
    fig, ax = plt.subplots(figsize=(6, 3.6))
    points = registration.contacts.points_m
    if registration.assumed_mri_T_base is not None:
        before = signed_distance_mm(points, registration.assumed_mri_T_base, target)
        ax.hist(before, bins=80, alpha=0.6, label="before (assumed pose)")
    after = signed_distance_mm(points, registration.mri_T_base, target)
    ax.hist(after, bins=80, alpha=0.6, label="after registration")
    ax.set_xlabel("signed distance of contact points to the MRI skin (mm)")
    ax.set_ylabel("points")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def volume_slice_figure(path: Path, volume, registration: Registration, target: SkinTarget,
                        spacing_m: float = 0.0005) -> Path:
    """The ultrasound volume resliced in MRI coordinates (the x-z plane through the centre of its
    compounded voxels) with the MRI skin's cut drawn on top, at the assumed pose and after registration."""
    import trimesh
    from scipy import ndimage

    stages = [("after registration", registration.mri_T_base)]
    if registration.assumed_mri_T_base is not None:
        stages.insert(0, ("before (assumed pose)", registration.assumed_mri_T_base))
    voxel_T_base = np.linalg.inv(volume.base_T_voxel())      # scaled, hence not se3.inv
    hit = np.argwhere(volume.mask)[:, ::-1]                 # (x, y, z) indices of compounded voxels
    fig, axes = plt.subplots(1, len(stages), figsize=(6 * len(stages), 4.8), squeeze=False)
    for ax, (title, mri_T_base) in zip(axes[0], stages):
        corners = se3.apply(mri_T_base @ volume.base_T_voxel(), hit.astype(float))
        lo, hi = corners.min(axis=0), corners.max(axis=0)
        y = float(np.median(corners[:, 1]))
        xs = np.arange(lo[0], hi[0], spacing_m)
        zs = np.arange(lo[2], hi[2], spacing_m)
        X, Z = np.meshgrid(xs, zs)
        mri_points = np.stack([X.ravel(), np.full(X.size, y), Z.ravel()], axis=1)
        ijk = se3.apply(voxel_T_base @ se3.inv(mri_T_base), mri_points)
        image = ndimage.map_coordinates(volume.data, ijk[:, ::-1].T, order=1, cval=0.0).reshape(X.shape)
        ax.imshow(image, extent=(1e3 * xs[0], 1e3 * xs[-1], 1e3 * zs[0], 1e3 * zs[-1]), origin="lower", cmap="gray")
        cut = trimesh.intersections.mesh_plane(trimesh.Trimesh(target.vertices_m, target.faces, process=False),
                                               [0.0, 1.0, 0.0], [0.0, y, 0.0])
        for a, b in 1e3 * cut:
            ax.plot([a[0], b[0]], [a[2], b[2]], color="tab:orange", lw=1.2)
        ax.set_xlim(1e3 * xs[0], 1e3 * xs[-1])
        ax.set_ylim(1e3 * zs[0], 1e3 * zs[-1])
        ax.set_xlabel("MRI x (mm)")
        ax.set_ylabel("MRI z (mm)")
        ax.set_title(f"{title}: US volume at MRI y = {1e3 * y:.1f} mm, MRI skin in orange", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _matrix_md(T: list) -> str:
    rows = ["| " + " | ".join(f"{v:+.6f}" for v in row) + " |" for row in T]
    return "| | | | |\n|---|---|---|---|\n" + "\n".join(rows)


def write_markdown(path: Path, evaluation: dict, figures: dict[str, Path], inputs: dict) -> Path:
    """The readable report next to ``registration.json``."""
    e = evaluation
    lines = ["# Registration report", "", f"Status: **{e['status']}** (start: {e['start']})", ""]
    obs = e["observability"]
    if e["implausible"]:
        lines += [f"**Implausible result**: {e['implausible']}.", ""]
    if e["status"] == "under-constrained":
        lines += [f"**The contact points do not fix all six degrees of freedom**: {obs['reason']}.", "",
                  "Free directions (kept at the assumed pose):", ""]
        lines += [f"- {d['description']} (eigenvalue {d['eigenvalue']:.2e})" for d in obs["free_directions"]] or ["- (none: too few points)"]
        lines.append("")
    lines += ["## Estimated mri_T_base (base -> MRI, metres)", "", _matrix_md(e["mri_T_base"]), "",
              "## Fit", "", f"- contact points: {e['contact_points']['n']} (indentation correction: "
              f"{e['contact_points']['indentation']}, coupled lines {100 * e['contact_points']['coupled_fraction']:.0f}%)",
              f"- ICP fitness {e['icp']['fitness']:.4f}, inlier RMSE {e['icp']['inlier_rmse_mm']:.3f} mm "
              f"(open3d, to the sampled skin, at {e['icp']['correspondence_mm']:.1f} mm)",
              *([f"- correction of the assumed pose: {e['correction']['translation_mm']:.2f} mm, "
                 f"{e['correction']['rotation_deg']:.2f} deg"] if e["correction"] else []),
              f"- Hessian eigenvalues (normalised): {', '.join(f'{v:.2e}' for v in obs['eigenvalues'])}; "
              f"condition number {'infinite' if obs['condition_number'] is None else format(obs['condition_number'], '.3g')}", ""]
    if "mri_T_volume" in e:
        lines += ["## Ultrasound volume in MRI coordinates: mri_T_volume (volume frame -> MRI, metres)", "",
                  _matrix_md(e["mri_T_volume"]), ""]
    if "surface_distance_after" in e:
        lines += ["## Surface distances (contact points to MRI skin, mm)", "", "| | mean | 95th pct | max |",
                  "|---|---|---|---|"]
        for key, name in (("surface_distance_before", "before"), ("surface_distance_after", "after")):
            if key in e:
                d = e[key]
                lines.append(f"| {name} | {d['mean_mm']:.3f} | {d['p95_mm']:.3f} | {d['max_mm']:.3f} |")
        lines.append("")
    if "pose_error" in e:
        lines += ["## Against simulation truth", "", "| | translation (mm) | rotation (deg) |", "|---|---|---|"]
        if "initial_pose_error" in e:
            i = e["initial_pose_error"]
            lines.append(f"| assumed (initial) calibration error | {i['translation_mm']:.3f} | {i['rotation_deg']:.3f} |")
        p = e["pose_error"]
        lines += [f"| recovered calibration error | {p['translation_mm']:.3f} | {p['rotation_deg']:.3f} |", ""]
    if "tre_mm" in e:
        lines += ["| landmark | kind | TRE (mm) |", "|---|---|---|"]
        lines += [f"| {name} | {v['kind']} | {v['tre_mm']:.3f} |" for name, v in e["tre_mm"].items()]
        lines.append("")
    if "success" in e:
        lines += [f"Success (registered, within the tolerances, lesion TRE): **{e['success']}**", ""]
    if e["unavailable"]:
        lines += ["## Not available", ""] + [f"- `{k}`: {why}" for k, why in e["unavailable"].items()] + [""]
    lines += ["## Figures", ""] + [f"![{name}]({p.name})" for name, p in figures.items()] + [""]
    lines += ["## Inputs", ""] + [f"- {k}: `{v}`" for k, v in inputs.items()] + [""]
    path.write_text("\n".join(lines))
    return path


def log_overlay(rec: rr.RecordingStream, registration: Registration, target: SkinTarget) -> None:
    """The MRI skin at the assumed and the registered pose and the contact points, in the base frame."""
    faces = target.faces
    if registration.assumed_mri_T_base is not None:
        rec.log("world/registration/mri_before", rr.Mesh3D(
            vertex_positions=se3.apply(se3.inv(registration.assumed_mri_T_base), target.vertices_m),
            triangle_indices=faces, albedo_factor=[200, 120, 120, 90]), static=True)
    rec.log("world/registration/mri_after", rr.Mesh3D(
        vertex_positions=se3.apply(se3.inv(registration.mri_T_base), target.vertices_m),
        triangle_indices=faces, albedo_factor=[120, 200, 140, 110]), static=True)
    points = registration.contacts.points_m
    if len(points):
        d = signed_distance_mm(points, registration.mri_T_base, target)
        lim = _colour_scale_mm(d)
        colours = (255 * plt.get_cmap("coolwarm")((d / lim + 1) / 2)[:, :3]).astype(np.uint8)
        rec.log("world/registration/contact_points", rr.Points3D(points, colors=colours, radii=0.0004), static=True)
