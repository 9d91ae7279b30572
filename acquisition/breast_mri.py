"""A synthetic prone breast MRI: a T1-weighted volume and its label volume, written as NIfTI.

The MRI frame follows the scene conventions: z up, origin at the centre of the bed-hole plane. The body
lies on the bed (z >= 0: skin, fat, pectoral muscle, chest wall with ribs) and the breast hangs through
the hole (z < 0) as a teardrop

    (x / a_x)^2 + (y / a_y)^2 + (-z / c)^q <= 1,    z <= 0,

(``q`` < 2 narrows the lower part like a hanging breast; ``q`` = 2 is a half-ellipsoid). Layers come
from a first-order signed distance to that surface: skin (``skin_thickness_m``), subcutaneous fat, and
inside a shrunken teardrop irregular fibroglandular tissue (a smooth random field thresholded to
``fibroglandular_fraction``), a spherical cyst and a lobulated solid lesion.

The image is MR-like T1: fat bright, fibroglandular intermediate, muscle darker, cyst dark, air ~0,
blurred by a point-spread function, times a smooth multiplicative bias field, with Rician noise. Every
random draw comes from the ``numpy.random.Generator`` seeded by ``seed``; the random fields live on a
fixed physical grid, so a seed gives the same anatomy at every voxel size.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import nibabel as nib
import numpy as np
from scipy import ndimage

from acquisition.tissue import LABEL, TISSUE_NAMES
from acquisition.tissue_rerun import TISSUE_COLOURS
from pipeline.params import param

# T1-weighted intensities (arbitrary units) per tissue: fat bright, glandular intermediate, muscle darker,
# fluid (cyst) dark, cortical bone with marrow intermediate-dark, air 0.
T1_INTENSITY = {"air": 0.0, "skin": 520.0, "fat": 900.0, "fibroglandular": 430.0, "cyst": 120.0,
                "lesion": 360.0, "muscle": 300.0, "bone": 220.0}
RANDOM_FIELD_SPACING_M = 0.003  # grid of the fibroglandular random field
RANDOM_FIELD_SMOOTHING_M = 0.0045  # its correlation length
PSF_SIGMA_M = 0.0004  # image blur (point-spread function), Gaussian sigma
RIB_GAP_M = 0.002  # intercostal muscle between the pectoral muscle and the ribs


@dataclass(frozen=True)
class BreastMRIParams:
    """Anatomy, sampling and image formation of the synthetic breast MRI (MRI frame, metres)."""

    voxel_size_m: float = param(0.001, lo=0.0005, hi=0.003, doc="isotropic voxel size, m")
    field_of_view_m: tuple[float, float] = param((0.18, 0.18), lo=0.05, hi=0.5,
                                                 doc="(x, y) extent of the volume, m")
    chest_depth_m: float = param(0.036, lo=0.02, hi=0.1, doc="extent of the volume above the bed plane, m")
    breast_width_m: float = param(0.12, lo=0.04, hi=0.2, doc="breast diameter at the chest along x, m")
    breast_length_m: float = param(0.11, lo=0.04, hi=0.2, doc="breast diameter at the chest along y, m")
    breast_depth_m: float = param(0.11, lo=0.03, hi=0.2, doc="how far the breast hangs below the bed plane, m")
    shape_exponent: float = param(1.6, lo=1.1, hi=3.0, doc="q of the teardrop; 2 is a half-ellipsoid")
    skin_thickness_m: float = param(0.0015, lo=0.0005, hi=0.005, doc="skin thickness, m")
    fat_thickness_m: float = param(0.010, lo=0.002, hi=0.03, doc="subcutaneous fat around the glandular region, m")
    fibroglandular_fraction: float = param(0.4, lo=0.05, hi=0.95, doc="share of the inner region that is glandular")
    cyst_center_m: tuple[float, float, float] = param((0.015, -0.010, -0.045), lo=-0.25, hi=0.25,
                                                      doc="cyst centre, m")
    cyst_radius_m: float = param(0.007, lo=0.002, hi=0.02, doc="cyst radius, m")
    lesion_center_m: tuple[float, float, float] = param((-0.018, 0.012, -0.062), lo=-0.25, hi=0.25,
                                                        doc="solid lesion centre, m")
    lesion_radius_m: float = param(0.006, lo=0.002, hi=0.02, doc="solid lesion mean radius, m")
    chest_fat_m: float = param(0.004, lo=0.0, hi=0.02, doc="fat between the chest skin and the pectoral muscle, m")
    pectoral_thickness_m: float = param(0.010, lo=0.003, hi=0.03, doc="pectoral muscle thickness, m")
    rib_radius_m: float = param(0.006, lo=0.002, hi=0.012, doc="rib radius (ribs run along x), m")
    rib_spacing_m: float = param(0.024, lo=0.01, hi=0.05, doc="rib pitch along y, m")
    noise_fraction: float = param(0.02, lo=0.0, hi=0.2, doc="Rician noise sigma as a share of the fat intensity")
    bias_amplitude: float = param(0.15, lo=0.0, hi=0.5, doc="std of the log bias field's coefficients")

    def validate(self) -> None:
        for name in ("cyst", "lesion"):
            centre, radius = np.array(getattr(self, f"{name}_center_m")), getattr(self, f"{name}_radius_m")
            if _inner_level(self, *centre) > 1.0 or centre[2] + radius > 0:
                raise ValueError(f"{name}_center_m {tuple(centre)} must lie in the glandular region, at least "
                                 f"{self.fat_thickness_m} m inside the skin and {radius} m below the bed plane")
        if self.breast_width_m > self.field_of_view_m[0] or self.breast_length_m > self.field_of_view_m[1]:
            raise ValueError("the breast must fit in field_of_view_m; enlarge it or shrink the breast")
        if self.chest_fat_m + self.pectoral_thickness_m + self.skin_thickness_m >= self.chest_depth_m:
            raise ValueError("chest_depth_m must exceed skin + chest fat + pectoral muscle")


@dataclass(frozen=True, eq=False)
class BreastMRI:
    """A synthetic MRI: ``image`` (Z, Y, X) float32 T1 and ``labels`` (Z, Y, X) uint8 (TISSUE_NAMES).

    Voxel ``[k, j, i]`` has its centre at ``origin_m + (i, j, k) * spacing_m`` (MRI frame, metres).
    """

    image: np.ndarray
    labels: np.ndarray
    spacing_m: np.ndarray
    origin_m: np.ndarray
    landmarks_m: dict[str, np.ndarray] = field(default_factory=dict)

    @property
    def affine_mm(self) -> np.ndarray:
        """4x4 map from voxel indices (i, j, k) = (x, y, z) order to MRI-frame millimetres (NIfTI's affine)."""
        return voxel_affine_mm(self.spacing_m, self.origin_m)


@dataclass(frozen=True)
class BreastMRIFiles:
    """Paths written by :func:`write_breast_mri`."""

    image: Path
    labels: Path
    color_table: Path
    landmarks: Path


def voxel_affine_mm(spacing_m: np.ndarray, origin_m: np.ndarray) -> np.ndarray:
    """Affine from (i, j, k) voxel indices to millimetres for an axis-aligned grid."""
    affine = np.diag([*(np.asarray(spacing_m, float) * 1e3), 1.0])
    affine[:3, 3] = np.asarray(origin_m, float) * 1e3
    return affine


def _level(params: BreastMRIParams, x: np.ndarray, y: np.ndarray, z: np.ndarray,
           shrink_m: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Teardrop level function G (< 1 inside) and |grad G| (1/m) at broadcastable coordinates (m)."""
    ax, ay = params.breast_width_m / 2 - shrink_m, params.breast_length_m / 2 - shrink_m
    c, q = params.breast_depth_m - shrink_m, params.shape_exponent
    t = np.maximum(-z, 0.0) / c
    value = (x / ax) ** 2 + (y / ay) ** 2 + t ** q
    gradient = np.sqrt((2 * x / ax ** 2) ** 2 + (2 * y / ay ** 2) ** 2 + (q * t ** (q - 1) / c) ** 2)
    return value, gradient


def _inner_level(params: BreastMRIParams, x: np.ndarray, y: np.ndarray, z: np.ndarray) -> np.ndarray:
    return _level(params, x, y, z, params.fat_thickness_m)[0]


def body_signed_distance_m(params: BreastMRIParams, x: np.ndarray, y: np.ndarray, z: np.ndarray) -> np.ndarray:
    """Approximate signed distance (m, negative inside) to the skin of breast + body (z >= 0).

    First order, (G - 1) / |grad G|: accurate within the skin and fat layers (a few mm), whose radius of
    curvature is centimetres. Coordinates broadcast.
    """
    value, gradient = _level(params, x, y, z)
    return np.minimum((value - 1.0) / np.maximum(gradient, 1e-6), -z)


def skin_point_m(params: BreastMRIParams, depth_fraction: float, azimuth_rad: float) -> np.ndarray:
    """The point on the outer skin at ``-z = depth_fraction * breast_depth_m`` and azimuth (from +x)."""
    radius = math.sqrt(1.0 - depth_fraction ** params.shape_exponent)
    return np.array([params.breast_width_m / 2 * radius * math.cos(azimuth_rad),
                     params.breast_length_m / 2 * radius * math.sin(azimuth_rad),
                     -depth_fraction * params.breast_depth_m])


def _grid(params: BreastMRIParams) -> tuple[np.ndarray, np.ndarray]:
    h = params.voxel_size_m
    lo = np.array([-params.field_of_view_m[0] / 2, -params.field_of_view_m[1] / 2,
                   -params.breast_depth_m - 0.01])
    hi = np.array([params.field_of_view_m[0] / 2, params.field_of_view_m[1] / 2, params.chest_depth_m])
    counts = np.round((hi - lo) / h).astype(int)
    return lo + h / 2, counts


def _random_field(rng: np.random.Generator, params: BreastMRIParams, x: np.ndarray, y: np.ndarray,
                  z: np.ndarray) -> np.ndarray:
    """A smooth, unit-variance random field over the glandular region's box, sampled at (x, y, z) (m).

    It lives on a fixed grid of RANDOM_FIELD_SPACING_M anchored to the breast, so the same draw gives the
    same tissue at every voxel size.
    """
    step, shrink = RANDOM_FIELD_SPACING_M, params.fat_thickness_m
    lo = np.array([-params.breast_width_m / 2, -params.breast_length_m / 2, -params.breast_depth_m]) + shrink
    lo -= step
    shape = tuple(int(n) for n in np.ceil(-2 * lo / step).astype(int)[::-1] + 2)  # (Z, Y, X), covers [lo, -lo]
    coarse = ndimage.gaussian_filter(rng.standard_normal(shape), RANDOM_FIELD_SMOOTHING_M / step, mode="wrap")
    coarse /= coarse.std()
    coords = np.broadcast_arrays((z - lo[2]) / step, (y - lo[1]) / step, (x - lo[0]) / step)
    return ndimage.map_coordinates(coarse, coords, order=1, mode="nearest")


def _draw_lesion(labels: np.ndarray, params: BreastMRIParams, rng: np.random.Generator,
                 axes: tuple[np.ndarray, np.ndarray, np.ndarray]) -> None:
    """Label the lobulated solid lesion: radius R (1 + 0.25 ripple(direction)), a sum of random cosines."""
    directions = rng.standard_normal((6, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    waves, phases = rng.integers(2, 5, 6), rng.uniform(0, 2 * math.pi, 6)
    weights = rng.uniform(0.5, 1.0, 6)
    centre, reach = np.array(params.lesion_center_m), 1.25 * params.lesion_radius_m
    box = tuple(slice(int(np.searchsorted(a, c - reach)), int(np.searchsorted(a, c + reach)))
                for a, c in zip(axes[::-1], centre[::-1]))  # (z, y, x) slices
    x, y, z = (a[sl] for a, sl in zip(axes, box[::-1]))
    offset = np.stack(np.broadcast_arrays(x[None, None, :], y[None, :, None], z[:, None, None]), -1) - centre
    distance = np.linalg.norm(offset, axis=-1)
    cosines = np.tensordot(offset / np.maximum(distance, 1e-12)[..., None], directions.T, axes=1)
    ripple = np.sum(weights * np.cos(waves * math.pi * cosines + phases), axis=-1) / weights.sum()
    labels[box][distance <= params.lesion_radius_m * (1.0 + 0.25 * ripple)] = LABEL["lesion"]


def synthesize_breast_mri(params: BreastMRIParams | None = None, seed: int = 0) -> BreastMRI:
    """Build the labels and the T1 image of the synthetic breast for ``seed``."""
    params = params or BreastMRIParams()
    rng = np.random.default_rng(seed)
    h = params.voxel_size_m
    origin, counts = _grid(params)
    x, y, z = (origin[a] + h * np.arange(counts[a]) for a in range(3))
    zz, yy, xx = z[:, None, None], y[None, :, None], x[None, None, :]
    shape = (len(z), len(y), len(x))

    labels = np.zeros(shape, np.uint8)
    distance = body_signed_distance_m(params, xx, yy, zz)
    labels[distance < 0] = LABEL["fat"]
    labels[(distance < 0) & (distance >= -params.skin_thickness_m)] = LABEL["skin"]
    del distance

    # chest (z > 0): skin, fat, pectoral muscle, then the chest wall: intercostal muscle with ribs
    muscle_from = params.skin_thickness_m + params.chest_fat_m
    wall_from = muscle_from + params.pectoral_thickness_m
    labels[np.broadcast_to(zz >= muscle_from, shape)] = LABEL["muscle"]
    rib_z = wall_from + params.rib_radius_m + RIB_GAP_M
    rib_y = np.round(yy / params.rib_spacing_m) * params.rib_spacing_m
    ribs = (yy - rib_y) ** 2 + (zz - rib_z) ** 2 <= params.rib_radius_m ** 2
    labels[np.broadcast_to(ribs, shape)] = LABEL["bone"]

    # glandular tissue: the shrunken teardrop, below the retromammary fat, where a smooth field is high
    inner = (_inner_level(params, xx, yy, zz) < 1.0) & (zz < -params.chest_fat_m)
    k, j, i = (np.flatnonzero(np.any(inner, axis=axes)) for axes in ((1, 2), (0, 2), (0, 1)))
    box = (slice(k[0], k[-1] + 1), slice(j[0], j[-1] + 1), slice(i[0], i[-1] + 1))
    bx, by, bz = xx[..., box[2]], yy[:, box[1]], zz[box[0]]
    noise = _random_field(rng, params, bx, by, bz)
    in_box = inner[box]
    threshold = np.quantile(noise[in_box], 1.0 - params.fibroglandular_fraction)
    region = labels[box]
    region[in_box & (noise > threshold)] = LABEL["fibroglandular"]
    cx, cy, cz = params.cyst_center_m
    region[(bx - cx) ** 2 + (by - cy) ** 2 + (bz - cz) ** 2 <= params.cyst_radius_m ** 2] = LABEL["cyst"]
    _draw_lesion(labels, params, rng, (x, y, z))

    image = _t1_image(params, labels, (xx, yy, zz), rng)
    landmarks = {"cyst": _centroid(labels, "cyst", origin, h), "lesion": _centroid(labels, "lesion", origin, h),
                 "nipple": skin_point_m(params, 1.0, 0.0)}
    for n, azimuth in enumerate((0.0, 0.5 * math.pi, math.pi, 1.5 * math.pi), 1):
        landmarks[f"fiducial_{n}"] = skin_point_m(params, 0.35, azimuth)
    return BreastMRI(image=image, labels=labels, spacing_m=np.full(3, h), origin_m=origin, landmarks_m=landmarks)


def _centroid(labels: np.ndarray, name: str, origin: np.ndarray, h: float) -> np.ndarray:
    kji = np.argwhere(labels == LABEL[name])
    return origin + h * kji.mean(axis=0)[::-1]


def _t1_image(params: BreastMRIParams, labels: np.ndarray, coordinates: tuple[np.ndarray, ...],
              rng: np.random.Generator) -> np.ndarray:
    """T1 intensities of the labels, blurred, times a smooth bias field, with Rician noise (float32).

    ``coordinates`` are the broadcastable voxel-centre (x, y, z) in metres.
    """
    table = np.zeros(len(TISSUE_NAMES), np.float32)
    for name, value in T1_INTENSITY.items():
        table[LABEL[name]] = value
    signal = ndimage.gaussian_filter(table[labels], PSF_SIGMA_M / params.voxel_size_m)
    # log bias: a random polynomial of degree <= 2 in the coordinates scaled to [-1, 1] over the volume
    u = [(2 * (c - c.min()) / (c.max() - c.min()) - 1).astype(np.float32) for c in coordinates]
    monomials = [u[0], u[1], u[2], u[0] * u[1], u[1] * u[2], u[0] * u[2], u[0] ** 2, u[1] ** 2, u[2] ** 2]
    coefficients = rng.normal(0.0, params.bias_amplitude, len(monomials)) * np.r_[np.ones(3), 0.5 * np.ones(6)]
    log_bias = sum(np.float32(c) * m for c, m in zip(coefficients, monomials))
    signal *= np.exp(log_bias)
    sigma = np.float32(params.noise_fraction * T1_INTENSITY["fat"])
    real = signal + sigma * rng.standard_normal(signal.shape, dtype=np.float32)
    imaginary = sigma * rng.standard_normal(signal.shape, dtype=np.float32)
    return np.sqrt(real ** 2 + imaginary ** 2)


def write_breast_mri(out_dir: str | Path, params: BreastMRIParams | None = None, seed: int = 0) -> BreastMRIFiles:
    """Write the synthetic MRI as NIfTI (what MRI tools open) with its labels, colour table and landmarks.

    Files: ``breast_mri.nii.gz`` (int16 T1), ``breast_mri_labels.nii.gz`` (uint8, values index
    TISSUE_NAMES), ``breast_mri_labels.txt`` (3D Slicer colour table: value name R G B A) and
    ``breast_mri_landmarks.json`` (name -> [x, y, z] mm). The NIfTI world coordinates are the MRI frame
    in millimetres (z up, origin at the bed-hole plane).
    """
    mri = synthesize_breast_mri(params, seed)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    files = BreastMRIFiles(out_dir / "breast_mri.nii.gz", out_dir / "breast_mri_labels.nii.gz",
                           out_dir / "breast_mri_labels.txt", out_dir / "breast_mri_landmarks.json")
    for path, data in ((files.image, np.rint(mri.image).astype(np.int16)), (files.labels, mri.labels)):
        img = nib.Nifti1Image(np.ascontiguousarray(data.transpose(2, 1, 0)), mri.affine_mm)
        img.header.set_xyzt_units("mm")
        img.set_qform(mri.affine_mm, code="scanner")
        img.set_sform(mri.affine_mm, code="scanner")
        nib.save(img, path)
    lines = ["# rbus synthetic breast MRI labels: value name R G B A"]
    for value in np.unique(mri.labels):
        name = TISSUE_NAMES[value]
        r, g, b = TISSUE_COLOURS[name]
        lines.append(f"{value} {name} {r} {g} {b} {0 if name == 'air' else 255}")
    files.color_table.write_text("\n".join(lines) + "\n")
    files.landmarks.write_text(json.dumps({k: [round(float(c) * 1e3, 4) for c in v]
                                           for k, v in mri.landmarks_m.items()}, indent=1) + "\n")
    return files
