"""The linear probe (Siemens VF13-5-like): face geometry, image geometry and ``probe_T_image``.

Probe frame: origin at the centre of the transducer face, z along the beam into tissue, x along the
array, y in elevation. Image: ``rows`` along depth (z), ``columns`` along the array (x); one scan line
per column, pixel (0, 0) at the top-left, i.e. at x = -aperture/2, z = 0.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.params import param


@dataclass(frozen=True)
class ProbeParams:
    """Geometry of the linear array and its image. VF13-5: 38 mm aperture, 5-13 MHz (Siemens data sheet)."""

    aperture_m: float = param(0.038, lo=0.01, hi=0.1, doc="array length along x, m")
    elevation_m: float = param(0.010, lo=0.002, hi=0.03, doc="face width along y, m")
    depth_m: float = param(0.045, lo=0.01, hi=0.15, doc="imaging depth along z, m")
    rows: int = param(145, lo=3, hi=4096, doc="image rows (depth samples); the paper's 145")
    columns: int = param(100, lo=2, hi=4096, doc="image columns (scan lines); the paper's 100")
    center_frequency_hz: float = param(7.5e6, lo=1e6, hi=20e6, doc="transmit centre frequency, Hz")

    @property
    def pixel_spacing_m(self) -> tuple[float, float]:
        """(lateral, axial) pixel spacing in metres: column pitch along x, row pitch along z."""
        return self.aperture_m / self.columns, self.depth_m / self.rows

    def line_x_m(self) -> np.ndarray:
        """x position (m) of each scan line's centre on the face, shape (columns,)."""
        dx, _ = self.pixel_spacing_m
        return (np.arange(self.columns) - (self.columns - 1) / 2) * dx

    def row_z_m(self) -> np.ndarray:
        """Depth z (m) of each row's centre, shape (rows,)."""
        _, dz = self.pixel_spacing_m
        return (np.arange(self.rows) + 0.5) * dz

    def probe_T_image(self) -> np.ndarray:
        """Image pixel coordinates (column, row, 0, 1) to probe metres, like PLUS's ImageToProbe.

        Columns map to +x, rows to +z (row r at depth (r + 0.5) * dz, column c at x of :meth:`line_x_m`);
        image z maps to -y so the linear part has positive determinant. Scaled, hence not rigid.
        """
        dx, dz = self.pixel_spacing_m
        T = np.zeros((4, 4))
        T[0, 0] = dx
        T[0, 3] = -(self.columns - 1) / 2 * dx
        T[2, 1] = dz
        T[2, 3] = 0.5 * dz
        T[1, 2] = -dx
        T[3, 3] = 1.0
        return T

    def face_points_m(self, n_elevation: int = 3) -> np.ndarray:
        """Sample points on the face (z = 0) in the probe frame: one row of ``n_elevation`` points across y
        under each scan line. Shape (columns, n_elevation, 3)."""
        x = self.line_x_m()
        y = (np.linspace(-0.5, 0.5, n_elevation) * self.elevation_m) if n_elevation > 1 else np.zeros(1)
        pts = np.zeros((len(x), len(y), 3))
        pts[..., 0] = x[:, None]
        pts[..., 1] = y[None, :]
        return pts
