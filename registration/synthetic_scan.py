"""A synthetic contact scan: the ``scan.h5`` a raster over a known skin mesh would give, with known truth.

This is registration's own test input while no simulated scan is at hand (and the "default-like scan"
of ``rbus bench register``). It does not simulate ultrasound: it places the probe on the skin along a
raster, presses it in by a known indentation, and records what the registration reads from a scan —
the tracked ``base_T_probe`` (with tracking noise), a confidence map whose top rows say which scan lines
touch the skin, and the measured per-line indentation (with noise) — plus the truth under
``/ground_truth``. Geometry per line is exact: the indentation of a line is its face point's depth below
the rest (undeformed) skin, to the nearest skin point (Embree signed distance), and a line couples where
the flat face reaches past the rest skin.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import open3d as o3d

from acquisition.probe import ProbeParams
from pipeline import se3
from pipeline.store.scan import REQUIRED_FRAME_FIELDS, Scan, ScanWriter
from registration.register import ASSUMED_POSE_ATTR

TRUE_BASE_T_PHANTOM = se3.make(translation=(0.55, 0.0, 0.80))  # the scene's default true pose


def breast_like_mesh(width_m: float = 0.14, height_m: float = 0.12, depth_m: float = 0.085,
                     ptosis_m: float = 0.012, rings: int = 48, sectors: int = 96) -> tuple[np.ndarray, np.ndarray]:
    """A prone breast-like closed surface in the phantom frame: a half-ellipsoid hanging below z = 0.

    The tip sags by ``ptosis_m`` towards +x (quadratic in depth), which breaks the ellipsoid's
    symmetries the way a real breast does; the chest-wall side is closed by a flat disk at z = 0.

    Returns
    -------
    vertices (V, 3) metres, faces (F, 3): watertight, outward oriented.
    """
    a, b, c = width_m / 2, height_m / 2, depth_m
    theta = np.linspace(0.0, np.pi / 2, rings + 1)[1:]        # polar angle from the tip
    phi = np.linspace(0.0, 2 * np.pi, sectors, endpoint=False)
    th, ph = np.meshgrid(theta, phi, indexing="ij")
    ring = np.stack([a * np.sin(th) * np.cos(ph), b * np.sin(th) * np.sin(ph), -c * np.cos(th)], axis=-1)
    ring[..., 0] += ptosis_m * (ring[..., 2] / c) ** 2
    cap_scale = np.linspace(1.0, 0.0, rings // 2 + 1)[1:-1]   # rings of the chest-wall disk, inwards
    cap = ring[-1][None] * cap_scale[:, None, None]
    rows = np.concatenate([ring.reshape(-1, sectors, 3), cap], axis=0)
    vertices = np.concatenate([[[ptosis_m, 0.0, -c]], rows.reshape(-1, 3), [[0.0, 0.0, 0.0]]])
    tip, centre = 0, len(vertices) - 1
    j = np.arange(sectors)
    jn = (j + 1) % sectors
    faces = [np.stack([np.full(sectors, tip), 1 + jn, 1 + j], axis=1)]
    for r in range(len(rows) - 1):
        lo, hi = 1 + r * sectors, 1 + (r + 1) * sectors
        faces.append(np.stack([lo + j, lo + jn, hi + jn], axis=1))
        faces.append(np.stack([lo + j, hi + jn, hi + j], axis=1))
    last = 1 + (len(rows) - 1) * sectors
    faces.append(np.stack([last + j, last + jn, np.full(sectors, centre)], axis=1))
    return vertices, np.concatenate(faces).astype(np.int64)


@dataclass(frozen=True)
class SyntheticScanParams:
    """How the synthetic raster is laid out and how noisy its measurements are (SI units)."""

    coverage: float = 0.75                             # raster spans this share of the footprint's half-widths
    line_spacing_m: float = 0.010
    frame_spacing_m: float = 0.001
    indentation_m: tuple[float, float] = (0.001, 0.003)  # centre-line indentation, uniform per frame
    tracking_noise_m: float = 0.0002                   # per-frame tracking translation error, std per axis
    tracking_noise_rad: float = np.deg2rad(0.05)       # per-frame tracking rotation error, std per axis
    indentation_noise_m: float = 0.0002                # measured indentation error, std
    speed_m_s: float = 0.010                           # probe speed along the raster (sets /frames/time)


def _raycast_scene(vertices: np.ndarray, faces: np.ndarray) -> o3d.t.geometry.RaycastingScene:
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(np.asarray(vertices, np.float32)), o3d.core.Tensor(np.asarray(faces, np.uint32)))
    return scene


def _first_hit(scene: o3d.t.geometry.RaycastingScene, origins: np.ndarray, directions: np.ndarray):
    """Distance along each unit ray to the first surface hit (inf on a miss) and the hit's outward normal."""
    rays = np.concatenate([origins, directions], axis=-1).astype(np.float32)
    hit = scene.cast_rays(o3d.core.Tensor(rays))
    return hit["t_hit"].numpy().astype(float), hit["primitive_normals"].numpy().astype(float)


def raster_poses(vertices: np.ndarray, faces: np.ndarray, params: SyntheticScanParams,
                 rng: np.random.Generator) -> np.ndarray:
    """True probe poses ``phantom_T_probe`` (N, 4, 4) of a raster pressed into the mesh by a centre-line
    indentation drawn from ``params.indentation_m`` per frame. The raster covers ``params.coverage`` of the mesh's x-y
    footprint (the lower breast, seen from below): passes along y, spaced along x.

    Rays travel +z (up, into the hanging tissue) from below; the probe's z is the inward surface normal,
    its x is z cross the direction of travel (the image plane is across the line), as the planner does.
    """
    scene = _raycast_scene(vertices, faces)
    lo, hi = np.min(vertices, axis=0), np.max(vertices, axis=0)
    centre, half = (lo + hi) / 2, params.coverage * (hi - lo) / 2
    xs = np.arange(centre[0] - half[0], centre[0] + half[0] + 1e-9, params.line_spacing_m)
    ys = np.arange(centre[1] - half[1], centre[1] + half[1] + 1e-9, params.frame_spacing_m)
    poses = []
    for i, x in enumerate(xs):
        line_y = ys if i % 2 == 0 else ys[::-1]            # boustrophedon
        travel = np.array([0.0, 1.0 if i % 2 == 0 else -1.0, 0.0])
        origins = np.stack([np.full_like(line_y, x), line_y, np.full_like(line_y, -1.0)], axis=1)
        t, normal = _first_hit(scene, origins, np.tile([0.0, 0.0, 1.0], (len(line_y), 1)))
        for o, ti, n in zip(origins, t, normal):
            if not np.isfinite(ti):
                continue
            z = -n / np.linalg.norm(n)
            xa = np.cross(z, travel)
            xa /= np.linalg.norm(xa)
            d = rng.uniform(*params.indentation_m)
            poses.append(se3.make(np.column_stack([xa, np.cross(z, xa), z]), o + ti * np.array([0, 0, 1.0]) + d * z))
    if not poses:
        raise ValueError("the synthetic raster misses the mesh; increase coverage")
    return np.array(poses)


def line_indentation(vertices: np.ndarray, faces: np.ndarray, phantom_T_probe: np.ndarray,
                     line_x_m: np.ndarray) -> np.ndarray:
    """Per scan line, the depth of its face point below the rest skin, to the nearest skin point (as the
    scan loop's contact model measures it), (N, W) m; negative outside the skin (a gap: no coupling)."""
    scene = _raycast_scene(vertices, faces)
    face = np.zeros((len(line_x_m), 3))
    face[:, 0] = line_x_m
    points = np.einsum("nij,wj->nwi", phantom_T_probe[:, :3, :3], face) + phantom_T_probe[:, None, :3, 3]
    signed = scene.compute_signed_distance(o3d.core.Tensor(points.reshape(-1, 3).astype(np.float32))).numpy()
    return -signed.astype(float).reshape(points.shape[:2])


def confidence_from_coupling(coupled: np.ndarray, probe: ProbeParams) -> np.ndarray:
    """Confidence maps (N, H, W) float32 shaped like a random-walk confidence map's: 1 under the face on
    every line, falling off slowly with depth on coupled lines and within millimetres on uncoupled ones."""
    depth = probe.row_z_m()[None, :, None]
    return np.where(coupled[:, None, :], np.exp(-depth / 0.15), np.exp(-depth / 0.01)).astype(np.float32)


def synthetic_scan(vertices: np.ndarray, faces: np.ndarray, assumed_base_T_phantom: np.ndarray,
                   rng: np.random.Generator, true_base_T_phantom: np.ndarray = TRUE_BASE_T_PHANTOM,
                   params: SyntheticScanParams = SyntheticScanParams(), probe: ProbeParams = ProbeParams(),
                   indentation: str = "line") -> Scan:
    """A synthetic scan (in memory, as :func:`pipeline.store.scan.read_scan` returns it, truth included)
    of a raster over the mesh (phantom metres) placed at the true pose.

    ``indentation``: ``"line"`` records the measured indentation per scan line (N, W), ``"frame"`` one per
    frame (the centre line's, N), ``"none"`` records none (a scanner that does not measure it).
    The assumed pose is the attribute :data:`ASSUMED_POSE_ATTR`.
    """
    if indentation not in ("line", "frame", "none"):
        raise ValueError(f"indentation must be 'line', 'frame' or 'none', got {indentation!r}")
    phantom_T_probe = raster_poses(vertices, faces, params, rng)
    depth = line_indentation(vertices, faces, phantom_T_probe, probe.line_x_m())
    coupled = depth > 0.0
    confidence = confidence_from_coupling(coupled, probe)
    base_T_probe_true = true_base_T_phantom @ phantom_T_probe
    n = len(phantom_T_probe)
    noise = np.array([se3.exp(np.concatenate([rng.normal(0.0, params.tracking_noise_m, 3),
                                              rng.normal(0.0, params.tracking_noise_rad, 3)])) for _ in range(n)])
    measured_depth = np.where(coupled, depth, 0.0) + rng.normal(0.0, params.indentation_noise_m, depth.shape)
    frames = {"image": np.round(confidence * 200).astype(np.uint8), "confidence": confidence,
              "base_T_probe": base_T_probe_true @ noise, "time": np.arange(n) * params.frame_spacing_m / params.speed_m_s}
    if indentation == "line":
        frames["indentation_m"] = measured_depth
    elif indentation == "frame":
        frames["indentation_m"] = measured_depth[:, probe.columns // 2]
    return Scan(path=Path("<synthetic>"), frames=frames, control={}, probe_T_image=probe.probe_T_image(),
                pixel_spacing_m=np.array(probe.pixel_spacing_m),
                attrs={ASSUMED_POSE_ATTR: json.dumps(np.asarray(assumed_base_T_phantom, float).tolist()),
                       "source": "registration.synthetic_scan"},
                complete=True, ground_truth={"base_T_phantom": true_base_T_phantom, "base_T_probe": base_T_probe_true})


def write_scan(path: str | Path, scan: Scan) -> Path:
    """Write a scan held in memory (e.g. from :func:`synthetic_scan`) to ``path`` as ``rbus.scan/1``."""
    per_frame_truth = {k: v for k, v in scan.ground_truth.items() if len(v) == scan.n_frames and v.ndim == 3}
    fields = {name: (v.shape[1:], v.dtype) for name, v in scan.frames.items() if name not in REQUIRED_FRAME_FIELDS}
    fields.update({f"ground_truth/{name}": (v.shape[1:], v.dtype) for name, v in per_frame_truth.items()})
    static_truth = {k: v for k, v in scan.ground_truth.items() if k not in per_frame_truth}
    attrs = {k: v for k, v in scan.attrs.items() if k not in ("schema", "complete", "n_frames", "n_control")}
    with ScanWriter(path, scan.images.shape[1:], scan.probe_T_image, tuple(scan.pixel_spacing_m), frame_fields=fields,
                    attrs=attrs, ground_truth=static_truth, overwrite=True) as writer:
        for k in range(scan.n_frames):
            row = {name: v[k] for name, v in scan.frames.items()}
            row.update({f"ground_truth/{name}": v[k] for name, v in per_frame_truth.items()})
            writer.append_frame(row)
    return Path(path)


def breast_like_landmarks() -> dict[str, np.ndarray]:
    """Evaluation landmarks inside :func:`breast_like_mesh` (phantom metres): a lesion and a cyst
    centroid, and two skin fiducials (nipple, lateral)."""
    return {"lesion_1": np.array([0.015, 0.010, -0.055]), "cyst_1": np.array([-0.020, -0.012, -0.040]),
            "fiducial_nipple": np.array([0.012, 0.0, -0.085]), "fiducial_lateral": np.array([0.070, 0.0, -0.005])}


@dataclass(frozen=True, eq=False)
class SyntheticCase:
    """A synthetic registration problem: the scan (truth included), the MRI skin and its landmarks."""

    scan: Scan
    vertices_m: np.ndarray
    faces: np.ndarray
    landmarks_m: dict[str, np.ndarray]
    true_base_T_phantom: np.ndarray
    surface_name: str


def breast_mri_skin(seed: int = 0) -> tuple[np.ndarray, np.ndarray, dict[str, np.ndarray]]:
    """The synthetic breast MRI's skin, segmented from its image (acquisition.skin_surface), cropped just
    below the bed plane, with the MRI's landmarks: (vertices_m, faces, landmarks_m)."""
    from acquisition.breast_mri import synthesize_breast_mri
    from acquisition.skin_surface import SkinSurfaceParams, extract_skin_surface
    mri = synthesize_breast_mri(seed=seed)
    skin = extract_skin_surface(mri.image.transpose(2, 1, 0), mri.affine_mm, SkinSurfaceParams(crop_z_m=-0.002))
    return skin.vertices_m, skin.faces, mri.landmarks_m


def default_case(rng: np.random.Generator, surface: str = "ellipsoid", params: SyntheticScanParams = SyntheticScanParams(),
                 assumed_base_T_phantom: np.ndarray | None = None, indentation: str = "line") -> SyntheticCase:
    """The default-like registration case: a raster over the lower breast at the scene's true pose.

    ``surface``: ``"ellipsoid"`` (:func:`breast_like_mesh`, fast) or ``"mri"`` (the synthetic breast
    MRI's segmented skin, :func:`breast_mri_skin`). The assumed pose defaults to the true one.
    """
    if surface == "ellipsoid":
        (vertices, faces), landmarks = breast_like_mesh(), breast_like_landmarks()
    elif surface == "mri":
        vertices, faces, landmarks = breast_mri_skin()
    else:
        raise ValueError(f"unknown synthetic surface {surface!r}; use 'ellipsoid' or 'mri'")
    true = TRUE_BASE_T_PHANTOM
    scan = synthetic_scan(vertices, faces, true if assumed_base_T_phantom is None else assumed_base_T_phantom, rng,
                          true, params, indentation=indentation)
    return SyntheticCase(scan, vertices, faces, landmarks, true, surface)
