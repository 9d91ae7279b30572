"""The paper's PVC-plastisol phantom (Welleweerd et al. 2020, III.A and Fig. 2), defined parametrically.

A block ``width_m`` across (x) and ``length_m`` along the scan (y) hangs from the attachment plane
(z = 0 of the phantom frame) with its scanned surface facing down (-z). The surface's depth below the
attachment plane is

    depth(x, y) = thickness_m + rise(y) + x * tan(tilt(y)),

where along y a *tilting section* tilts the surface laterally 0 -> +max_tilt -> -max_tilt -> 0 (the
probe must rotate in-plane) and a *height section* moves it 0 -> +amplitude -> -amplitude -> 0 towards
and away from the probe (it must translate along its axis). Transitions are quintic smoothsteps, so the
surface is C2. Inside the PVC-plastisol body sit an anechoic cyst, a solid lesion (spheres under the
height section's peaks) and a stiffer graphite-loaded cylinder along y under the tilting section.

``write_phantom_stl`` exports the watertight CAD mesh in millimetres (``data/phantoms/paper_phantom.stl``
is its output for the defaults: ``python -m acquisition.paper_phantom`` regenerates it);
``build_paper_phantom`` gives the :class:`~acquisition.tissue.TissueModel` (labels at ``voxel_size_m``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import trimesh

from acquisition.tissue import LABEL, TissueModel
from pipeline.params import param

PHANTOM_DIR = Path(__file__).resolve().parent.parent / "data" / "phantoms"
PHANTOM_STL = PHANTOM_DIR / "paper_phantom.stl"
AIR_MARGIN_M = 0.002  # air around the block in the label volume, m
TILT_PLATEAU_FRACTION = 0.10  # share of the tilting section held at each of +-max_tilt


@dataclass(frozen=True)
class PaperPhantomParams:
    """Shape, inclusions and sampling of the paper phantom (phantom frame, metres)."""

    width_m: float = param(0.080, lo=0.02, hi=0.3, doc="block size across the scan (x), m")
    length_m: float = param(0.200, lo=0.05, hi=0.5, doc="block size along the scan (y), m")
    thickness_m: float = param(0.050, lo=0.02, hi=0.2, doc="attachment plane to the flat scanned surface, m")
    max_tilt_rad: float = param(math.radians(20.0), lo=0.0, hi=math.radians(40.0),
                                doc="lateral tilt of the tilting section's plateaus, rad")
    height_amplitude_m: float = param(0.015, lo=0.0, hi=0.04, doc="rise and fall of the height section, m")
    tilt_section_m: tuple[float, float] = param((-0.097, -0.022), lo=-0.25, hi=0.25,
                                                doc="y range (start, end) of the tilting section, m")
    height_section_m: tuple[float, float] = param((-0.015, 0.097), lo=-0.25, hi=0.25,
                                                  doc="y range (start, end) of the height section, m")
    inclusion_depth_m: float = param(0.015, lo=0.003, hi=0.1, doc="inclusion centres below the scanned surface, m")
    cyst_radius_m: float = param(0.005, lo=0.001, hi=0.02, doc="anechoic cyst sphere radius, m")
    lesion_radius_m: float = param(0.006, lo=0.001, hi=0.02, doc="solid lesion sphere radius, m")
    graphite_radius_m: float = param(0.004, lo=0.001, hi=0.02, doc="graphite-loaded cylinder radius, m")
    mesh_spacing_m: float = param(0.001, lo=0.0002, hi=0.01, doc="grid step of the scanned surface mesh, m")
    voxel_size_m: float = param(0.0005, lo=0.0002, hi=0.004, doc="label volume voxel size, m")

    def validate(self) -> None:
        half = self.length_m / 2
        for name in ("tilt_section_m", "height_section_m"):
            start, end = getattr(self, name)
            if not -half <= start < end <= half:
                raise ValueError(f"{name} = ({start}, {end}) must be an increasing range inside the block's "
                                 f"y extent [{-half}, {half}] m")
        (t0, t1), (h0, h1) = self.tilt_section_m, self.height_section_m
        if t1 > h0 and h1 > t0:
            raise ValueError("tilt_section_m and height_section_m overlap; give each its own y range")
        thinnest = self.thickness_m - max_offset_m(self)
        if thinnest < 0.005:
            raise ValueError(f"the block would be {thinnest * 1e3:.1f} mm thick at its thinnest; increase "
                             f"thickness_m or reduce height_amplitude_m / max_tilt_rad / width_m")
        for name, radius in (("cyst", self.cyst_radius_m), ("lesion", self.lesion_radius_m)):
            if not radius < self.inclusion_depth_m < thinnest - radius:
                raise ValueError(f"the {name} (radius {radius} m, {self.inclusion_depth_m} m deep) would cut "
                                 f"the block's surface; choose inclusion_depth_m in ({radius}, {thinnest - radius}) m")
        lowest_graphite_gap = self.inclusion_depth_m - self.width_m / 6 * math.tan(self.max_tilt_rad)
        reaches_top = self.inclusion_depth_m + self.graphite_radius_m >= self.thickness_m
        if not self.graphite_radius_m < lowest_graphite_gap or reaches_top:
            raise ValueError("the graphite cylinder would cut the block's surface; increase inclusion_depth_m "
                             "or thickness_m, or reduce graphite_radius_m or max_tilt_rad")


def max_offset_m(params: PaperPhantomParams) -> float:
    """Largest |depth - thickness_m| over the surface (m): the sections do not overlap."""
    return max(params.height_amplitude_m, params.width_m / 2 * math.tan(params.max_tilt_rad))


def smootherstep(u: np.ndarray) -> np.ndarray:
    """Quintic smoothstep: 0 for u <= 0, 1 for u >= 1, C2 in between."""
    u = np.clip(u, 0.0, 1.0)
    return u ** 3 * (u * (6 * u - 15) + 10)


def up_down_up(u: np.ndarray, plateau: float) -> np.ndarray:
    """Profile on u in [0, 1]: 0 -> +1 -> -1 -> 0 with plateaus of ``plateau`` at +-1; 0 outside [0, 1].

    The rises take a quarter and the fall half of what the plateaus leave, so all slopes are equal.
    """
    w = (1.0 - 2.0 * plateau) / 4.0
    return (smootherstep(u / w) - 2.0 * smootherstep((u - w - plateau) / (2 * w))
            + smootherstep((u - 3 * w - 2 * plateau) / w))


def _section_u(y: np.ndarray, section: tuple[float, float]) -> np.ndarray:
    return (np.asarray(y, float) - section[0]) / (section[1] - section[0])


def tilt_rad(params: PaperPhantomParams, y: np.ndarray) -> np.ndarray:
    """Lateral tilt (rad) of the scanned surface at y (m); positive: deeper towards +x."""
    return params.max_tilt_rad * up_down_up(_section_u(y, params.tilt_section_m), TILT_PLATEAU_FRACTION)


def rise_m(params: PaperPhantomParams, y: np.ndarray) -> np.ndarray:
    """Depth offset (m) of the height section at y (m); positive: towards the probe (further down)."""
    return params.height_amplitude_m * up_down_up(_section_u(y, params.height_section_m), 0.0)


def surface_depth_m(params: PaperPhantomParams, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Depth (m) of the scanned surface below the attachment plane at (x, y); the surface is z = -depth."""
    x, y = np.asarray(x, float), np.asarray(y, float)
    return params.thickness_m + rise_m(params, y) + x * np.tan(tilt_rad(params, y))


def phantom_mesh(params: PaperPhantomParams) -> tuple[np.ndarray, np.ndarray]:
    """The closed, outward-oriented block surface in the phantom frame.

    Returns
    -------
    vertices_m : (V, 3) float64, metres.
    faces : (F, 3) int64; the scanned face is a regular grid of step ~``mesh_spacing_m``, the side walls
        join its rim to the top rim at z = 0 and the top is a fan around the origin.
    """
    nx = int(math.ceil(params.width_m / params.mesh_spacing_m)) + 1
    ny = int(math.ceil(params.length_m / params.mesh_spacing_m)) + 1
    xs = np.linspace(-params.width_m / 2, params.width_m / 2, nx)
    ys = np.linspace(-params.length_m / 2, params.length_m / 2, ny)
    gx, gy = np.meshgrid(xs, ys)  # (ny, nx)
    bottom = np.column_stack([gx.ravel(), gy.ravel(), -surface_depth_m(params, gx, gy).ravel()])
    index = np.arange(nx * ny).reshape(ny, nx)
    v00, v10 = index[:-1, :-1].ravel(), index[:-1, 1:].ravel()
    v01, v11 = index[1:, :-1].ravel(), index[1:, 1:].ravel()
    # Counter-clockwise seen from above is +z; the scanned face points down, so reverse it.
    bottom_faces = np.concatenate([np.column_stack([v00, v01, v11]), np.column_stack([v00, v11, v10])])

    # Rim of the grid, counter-clockwise seen from above (outward is to the right of travel).
    rim = np.concatenate([index[0, :-1], index[:-1, -1], index[-1, :0:-1], index[:0:-1, 0]])
    n_bottom = len(bottom)
    top = np.column_stack([bottom[rim, :2], np.zeros(len(rim))])
    top_index = n_bottom + np.arange(len(rim))
    centre = n_bottom + len(rim)
    a, b = rim, np.roll(rim, -1)
    ta, tb = top_index, np.roll(top_index, -1)
    wall_faces = np.concatenate([np.column_stack([a, b, tb]), np.column_stack([a, tb, ta])])
    top_faces = np.column_stack([np.full(len(rim), centre), ta, tb])
    vertices = np.concatenate([bottom, top, np.zeros((1, 3))])
    faces = np.concatenate([bottom_faces, wall_faces, top_faces]).astype(np.int64)
    return vertices, faces


def write_phantom_stl(path: str | Path = PHANTOM_STL, params: PaperPhantomParams | None = None) -> Path:
    """Write the phantom mesh as a binary STL in millimetres (what CAD tools write); return the path."""
    params = params or PaperPhantomParams()
    vertices_m, faces = phantom_mesh(params)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    mesh = trimesh.Trimesh(vertices_m * 1e3, faces, process=False)
    path.write_bytes(mesh.export(file_type="stl"))
    return path


def inclusion_centres_m(params: PaperPhantomParams) -> dict[str, np.ndarray]:
    """Centres (m) of the cyst, the lesion and the graphite cylinder (mid-length of its axis)."""
    depth = params.inclusion_depth_m
    (h0, h1), (t0, t1) = params.height_section_m, params.tilt_section_m
    y_cyst, y_lesion = h0 + 0.25 * (h1 - h0), h0 + 0.75 * (h1 - h0)  # the +amplitude and -amplitude peaks
    centres = {}
    for name, y in (("cyst", y_cyst), ("lesion", y_lesion)):
        centres[name] = np.array([0.0, y, -float(surface_depth_m(params, 0.0, y)) + depth])
    centres["pvc_graphite"] = np.array([params.width_m / 6, (t0 + t1) / 2, -params.thickness_m + depth])
    return centres


def phantom_labels(params: PaperPhantomParams) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The label volume of the phantom: PVC-plastisol body with its inclusions, air around.

    Returns
    -------
    labels : (Z, Y, X) uint8 indexing TISSUE_NAMES.
    spacing_m, origin_m : (3,) voxel size and the centre of voxel (0, 0, 0), x, y, z order.
    """
    h = params.voxel_size_m
    deepest = params.thickness_m + max_offset_m(params)
    lo = np.array([-params.width_m / 2, -params.length_m / 2, -deepest]) - AIR_MARGIN_M
    hi = np.array([params.width_m / 2, params.length_m / 2, 0.0]) + AIR_MARGIN_M
    counts = np.ceil((hi - lo) / h).astype(int)
    origin = lo + h / 2
    x, y, z = (origin[a] + h * np.arange(counts[a]) for a in range(3))

    depth = surface_depth_m(params, x[None, :], y[:, None])  # (Y, X)
    in_footprint = (np.abs(x[None, :]) <= params.width_m / 2) & (np.abs(y[:, None]) <= params.length_m / 2)
    body = (z[:, None, None] <= 0.0) & (z[:, None, None] >= -depth[None]) & in_footprint[None]
    labels = np.where(body, np.uint8(LABEL["pvc_plastisol"]), np.uint8(LABEL["air"]))

    centres = inclusion_centres_m(params)
    for name, radius in (("cyst", params.cyst_radius_m), ("lesion", params.lesion_radius_m)):
        c = centres[name]
        sl = tuple(_index_range(axis_coords, c[a] - radius, c[a] + radius)
                   for a, axis_coords in reversed(list(enumerate((x, y, z)))))
        zz, yy, xx = np.meshgrid(z[sl[0]], y[sl[1]], x[sl[2]], indexing="ij")
        inside = (xx - c[0]) ** 2 + (yy - c[1]) ** 2 + (zz - c[2]) ** 2 <= radius ** 2
        labels[sl][inside] = LABEL[name]
    c, radius = centres["pvc_graphite"], params.graphite_radius_m
    sl = (_index_range(z, c[2] - radius, c[2] + radius), _index_range(y, *params.tilt_section_m),
          _index_range(x, c[0] - radius, c[0] + radius))
    zz, xx = np.meshgrid(z[sl[0]], x[sl[2]], indexing="ij")
    disc = (xx - c[0]) ** 2 + (zz - c[2]) ** 2 <= radius ** 2  # (Z, X), the same for every y
    labels[sl][np.broadcast_to(disc[:, None, :], labels[sl].shape)] = LABEL["pvc_graphite"]
    return labels, np.full(3, h), origin


def _index_range(coords: np.ndarray, lo: float, hi: float) -> slice:
    """Slice of the sorted ``coords`` within [lo, hi]."""
    return slice(int(np.searchsorted(coords, lo, "left")), int(np.searchsorted(coords, hi, "right")))


def build_paper_phantom(params: PaperPhantomParams | None = None) -> TissueModel:
    """The paper phantom as a tissue model: its CAD mesh as the skin surface, labels, inclusion centres."""
    params = params or PaperPhantomParams()
    vertices, faces = phantom_mesh(params)
    labels, spacing, origin = phantom_labels(params)
    return TissueModel(name="paper_phantom", labels=labels, spacing_m=spacing, origin_m=origin,
                       surface_vertices_m=vertices, surface_faces=faces,
                       landmarks_m=inclusion_centres_m(params))


if __name__ == "__main__":
    print(write_phantom_stl())
