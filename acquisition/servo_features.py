"""Visual-servoing features from the top section of a confidence map (paper II.D, eqs. 2 and 3).

Only the top section P of the map (skin and fat, ``top_rows`` rows) is used, so that the features do
not depend on the deeper anatomy. From it:

- the confidence-weighted barycentre (eq. 2) in pixel indices, converted to probe metres
  (``mu_x_m`` along the array, ``mu_z_m`` along the beam) with the probe's image geometry;
- ``e_theta_rad = atan(mu_x / mu_z)``: the angle between the central scan line (x = 0) and the line
  from the probe origin through the barycentre; positive when the confidence lies on the +x side;
- ``c_mean``: the mean confidence of P (eq. 3, normalised by the number of pixels of P, in [0, 1]) and
  ``e_c = c_set - c_mean`` (positive: too little contact, push further in).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from acquisition.probe import ProbeParams


class FeatureError(ValueError):
    """A confidence map or a top-section size that features cannot be computed from."""


@dataclass(frozen=True)
class ServoFeatures:
    """Features of one confidence map (SI units; errors dimensionless or rad)."""

    mu_row: float        # barycentre row index (fractional), eq. 2's mu_i
    mu_column: float     # barycentre column index (fractional), eq. 2's mu_j
    mu_x_m: float        # barycentre along the array, probe frame, m
    mu_z_m: float        # barycentre along the beam, probe frame, m
    e_theta_rad: float   # atan(mu_x / mu_z), rad
    c_mean: float        # mean confidence of the top section, [0, 1]
    e_c: float           # c_set - c_mean


# The features a frame records (scan.h5), fields of :class:`ServoFeatures`.
FEATURE_NAMES = ("mu_x_m", "mu_z_m", "e_theta_rad", "c_mean", "e_c")


def top_section_rows(probe: ProbeParams, depth_m: float) -> int:
    """Number of image rows whose centre lies within ``depth_m`` of the face (at least 1)."""
    if not depth_m > 0:
        raise FeatureError(f"top-section depth {depth_m} m must be > 0; set servo.top_section_depth_m")
    _, dz = probe.pixel_spacing_m
    rows = int(np.floor(depth_m / dz + 0.5))
    if rows > probe.rows:
        raise FeatureError(f"top-section depth {depth_m * 1e3:.1f} mm exceeds the image depth "
                           f"{probe.depth_m * 1e3:.1f} mm; lower servo.top_section_depth_m")
    return max(1, rows)


def barycentre(section: np.ndarray) -> tuple[float, float, float]:
    """Confidence-weighted barycentre (eq. 2) of a (rows, columns) section.

    Returns (mu_row, mu_column, total confidence C_P). A section with no confidence at all has no
    barycentre; its centre is returned (no preferred side) with C_P = 0.
    """
    section = np.asarray(section, dtype=np.float64)
    total = float(section.sum())
    rows, cols = section.shape
    if total <= 0.0:
        return (rows - 1) / 2, (cols - 1) / 2, 0.0
    mu_row = float(section.sum(axis=1) @ np.arange(rows)) / total
    mu_col = float(section.sum(axis=0) @ np.arange(cols)) / total
    return mu_row, mu_col, total


def servo_features(confidence: np.ndarray, probe: ProbeParams, top_rows: int, c_set: float) -> ServoFeatures:
    """Features of one confidence map (rows, columns) with values in [0, 1]; see the module docstring."""
    confidence = np.asarray(confidence)
    if confidence.shape != (probe.rows, probe.columns):
        raise FeatureError(f"confidence map has shape {confidence.shape}, the probe images "
                           f"{(probe.rows, probe.columns)}; compute it from this probe's images")
    if not 1 <= top_rows <= probe.rows:
        raise FeatureError(f"top section of {top_rows} rows is outside [1, {probe.rows}]")
    section = confidence[:top_rows]
    mu_row, mu_col, _ = barycentre(section)
    dx, dz = probe.pixel_spacing_m
    mu_x = (mu_col - (probe.columns - 1) / 2) * dx
    mu_z = (mu_row + 0.5) * dz
    c_mean = float(np.mean(section, dtype=np.float64))
    return ServoFeatures(mu_row=mu_row, mu_column=mu_col, mu_x_m=mu_x, mu_z_m=mu_z,
                         e_theta_rad=float(np.arctan2(mu_x, mu_z)), c_mean=c_mean, e_c=c_set - c_mean)
