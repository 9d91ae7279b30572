"""Patient-specific path planning (paper II.B): a predefined path in a plane, cast onto the skin.

A line, an Archimedean spiral, a raster (parallel lines) or radial passes (diameters through the
centre at evenly spaced angles: on a hanging breast, meridians over the tip from the chest wall on one
side to the other, which cover the breast with the probe array held horizontal) is laid out in a
plane perpendicular to the ray direction (default +z of the surface frame: upwards from below, as the
robot scans a prone patient from underneath). Rays cast along that direction meet the surface; the
hits are the probe positions. Orientation per the paper:

- z: the normal of the intersected triangle, from its vertices, pointing into the tissue; or, with
  ``normal_radius_m`` > 0, the area-weighted mean normal of the skin within that radius of the hit
  (:meth:`acquisition.raycast.SurfaceRaycaster.mean_normal_in`): on an MRI surface the single triangles
  carry the voxel staircase, several degrees from one 2 mm waypoint to the next;
- x = z × (unit vector to the next waypoint), normalised; y = z × x (right-handed);
- the last waypoint of a pass keeps the previous direction;
- with ``continuous_roll``, a pass whose x would point against the previous pass's last x takes
  x = -(z × t), y = z × x instead (the image is mirrored; the wrist does not turn half a turn, which
  boustrophedon passes otherwise ask for at every transit).

Waypoints are spaced evenly in arc length along the surface (``waypoint_spacing_m``). A raster is a
set of separate passes run boustrophedon (alternate passes reversed, so each starts near where the
last ended); every waypoint carries the index of its pass (``segment``), and the scan moves between
passes off the skin. Waypoints where the skin tilts more than ``max_tilt_deg`` from the ray direction
are dropped (the pass ends there, or splits into two); how many is reported. Everything here is in the phantom (surface) frame, metres.

The paper's four path variants come from one plan (:func:`apply_variant`):
1. as planned; 2. orientation held constant; 3. height along the ray held constant;
4. only the in-plane position (x, y) from the plan: constant orientation and constant height.
The constant values are those of the FIRST waypoint, the pose where the probe first makes contact:
the variants start exactly where the plan does, and the choice is well defined for every path kind,
including a raster whose passes run in opposite directions (a mean rotation over opposite headings is
meaningless).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from acquisition.raycast import RayHits, SurfaceRaycaster
from pipeline.errors import InputError
from pipeline.params import param

PATH_KINDS = ("line", "spiral", "raster", "radial")
VARIANTS = {1: "as planned", 2: "orientation constant", 3: "height along the ray constant",
            4: "only in-plane position from the plan"}

# Rays and plan are sampled this many times finer than the waypoint spacing before even resampling.
_DENSE_FACTOR = 8
# The ray origins sit this far before the surface's nearest point along the ray (m).
_ORIGIN_CLEARANCE_M = 0.01


class PlanError(InputError):
    """The path cannot be planned on this surface; the message says where and what to change."""


@dataclass(frozen=True)
class PlanParams:
    """The predefined path and how it is cast onto the surface (section ``[plan]``).

    In-plane coordinates (u, v) are along the plane axes: for rays along +z these are the surface
    frame's x and y. Lengths left unset (``None``) span the surface's extent seen along the ray.
    """

    path: str = param("line", choices=PATH_KINDS, doc="predefined path kind")
    centre_m: tuple[float, float] | None = param(None, lo=-10.0, hi=10.0,
                                                 doc="path centre (u, v) in the plane, m; unset: extent centre")
    direction_deg: float | None = param(None, lo=-360.0, hi=360.0,
                                        doc="line/raster direction from the u axis, deg; unset: longer side")
    length_m: float | None = param(None, lo=1e-3, hi=10.0, doc="line/raster pass length, m; unset: extent")
    width_m: float | None = param(None, lo=0.0, hi=10.0, doc="raster extent across the passes, m; unset: extent")
    radius_m: float | None = param(None, lo=1e-3, hi=10.0, doc="spiral outer radius, m; unset: fits the extent")
    turns: float = param(3.0, lo=0.25, hi=100.0, doc="spiral turns")
    radial_passes: int = param(4, lo=1, hi=64, doc="radial: number of diameters through the centre, "
                                                   "evenly spaced over 180 deg from direction_deg")
    line_spacing_m: float = param(0.01, lo=1e-4, hi=1.0, doc="raster distance between passes, m")
    margin_m: float = param(0.005, lo=0.0, hi=1.0, doc="inset from the extent's edge for unset lengths, m")
    waypoint_spacing_m: float = param(0.002, lo=1e-5, hi=0.1, doc="arc length between waypoints, m")
    normal_radius_m: float = param(0.0, lo=0.0, hi=0.05,
                                   doc="probe z from the mean skin normal within this radius of the hit, m "
                                       "(0: the intersected triangle's normal, the paper's choice)")
    ray_direction: tuple[float, float, float] = param((0.0, 0.0, 1.0), lo=-1.0, hi=1.0,
                                                      doc="ray direction in the surface frame (normalised)")
    drop_misses: bool = param(False, doc="drop rays that miss the surface instead of failing")
    drop_unreachable: bool = param(False, doc="drop waypoints the robot cannot reach (checked on the robot model "
                                              "as the scan checks them, servo bound included) instead of failing "
                                              "at the scan")
    continuous_roll: bool = param(False, doc="flip x and y (x = -(z × t), the image mirrored) on a pass whose first "
                                             "x axis points against the previous pass's last, so the transit "
                                             "between passes turns the probe less than 90 deg about its axis")
    max_tilt_deg: float = param(90.0, lo=0.0, hi=90.0,
                                doc="drop waypoints whose surface normal tilts more than this from the ray "
                                    "direction, deg (90: keep all)")
    variant: int = param(1, lo=1, hi=4, doc="paper path variant: 1 planned, 2 constant orientation, "
                                            "3 constant height, 4 both")

    def validate(self) -> None:
        if np.linalg.norm(self.ray_direction) < 1e-6:
            raise ValueError("ray_direction must be a non-zero vector, e.g. [0, 0, 1] (upwards from below)")


@dataclass(frozen=True, eq=False)
class PlannedPath:
    """Waypoints on the surface, in the phantom frame.

    Attributes
    ----------
    phantom_T_probe : (N, 4, 4) probe poses (variant 1: as planned).
    s : (N,) arc length along the surface path at which each waypoint was placed, m (even steps of
        ``waypoint_spacing_m`` within a pass); continues across passes without counting transits.
    segment : (N,) int pass index (0 for line and spiral unless misses split the path).
    triangle : (N,) int surface triangle each waypoint lies on.
    predefined_m : (M, 3) the predefined path before casting: its polyline vertices in the plane where
        the rays start (phantom frame), the paper's Fig. 2 "projected trajectory".
    predefined_pass : (M,) int pass index of each predefined vertex.
    rays_missed : number of sample rays that missed the surface (dropped).
    tilt_dropped : number of evenly spaced waypoints dropped for tilting more than ``max_tilt_deg``.
    """

    phantom_T_probe: np.ndarray
    s: np.ndarray
    segment: np.ndarray
    triangle: np.ndarray
    predefined_m: np.ndarray
    predefined_pass: np.ndarray
    rays_missed: int
    tilt_dropped: int = 0

    def __len__(self) -> int:
        return len(self.s)


def plane_frame(ray_direction: np.ndarray) -> np.ndarray:
    """Rotation (3, 3) with columns (u, v, d): d the unit ray direction, u the phantom x axis projected
    into the plane (y when x is nearly along the ray), v = d × u."""
    d = np.asarray(ray_direction, float)
    d = d / np.linalg.norm(d)
    ref = np.array([1.0, 0, 0]) if abs(d[0]) < 0.9 else np.array([0, 1.0, 0])
    u = ref - (ref @ d) * d
    u /= np.linalg.norm(u)
    return np.column_stack([u, np.cross(d, u), d])


def plan_path(vertices_m: np.ndarray, faces: np.ndarray, params: PlanParams,
              raycaster: SurfaceRaycaster | None = None) -> PlannedPath:
    """Plan ``params.path`` on the surface (phantom frame, metres) and return the planned waypoints.

    Raises :class:`PlanError` when rays miss (with how many and where) unless ``params.drop_misses``.
    """
    raycaster = raycaster or SurfaceRaycaster(vertices_m, faces)
    R = plane_frame(params.ray_direction)
    in_plane = raycaster.vertices_m @ R            # (u, v, height along the ray) of every vertex
    origin_height = in_plane[:, 2].min() - _ORIGIN_CLEARANCE_M
    passes = _planned_passes(in_plane[:, :2], params)
    dense_step = params.waypoint_spacing_m / _DENSE_FACTOR

    def to_phantom(uv: np.ndarray) -> np.ndarray:
        return uv @ R[:, :2].T + R[:, 2] * origin_height

    def cast(uv: np.ndarray) -> RayHits:
        return raycaster.cast(to_phantom(uv), R[:, 2])

    poses, s, segment, triangle = [], [], [], []
    missed: list[np.ndarray] = []
    s_end, n_rays, tilt_dropped = 0.0, 0, 0
    cos_max_tilt = np.cos(np.deg2rad(params.max_tilt_deg))
    for planned in passes:
        uv, hits = _dense_surface_samples(_resample_polyline(planned, dense_step), cast, dense_step)
        n_rays += len(uv)
        missed.append(uv[~hits.hit])
        for run in _hit_runs(hits.hit):
            uv_even, s_even = _even_in_arc_length(uv[run], hits.points_m[run], params.waypoint_spacing_m)
            if len(uv_even) < 2:
                continue
            even = cast(uv_even)
            missed.append(uv_even[~even.hit])
            _check_entering(even, R[:, 2], params)
            normal_in = even.normal_in
            if params.normal_radius_m > 0 and even.hit.any():
                normal_in = normal_in.copy()
                normal_in[even.hit] = raycaster.mean_normal_in(even.points_m[even.hit], even.triangle[even.hit],
                                                               params.normal_radius_m)
            steep = even.hit & (normal_in @ R[:, 2] < cos_max_tilt - 1e-12)
            tilt_dropped += int(steep.sum())
            for sub in _hit_runs(even.hit & ~steep):
                if len(sub) < 2:
                    continue
                pose = _oriented_poses(even.points_m[sub], normal_in[sub])
                if params.continuous_roll and poses and pose[0, :3, 0] @ poses[-1][-1, :3, 0] < 0:
                    pose[:, :3, :2] *= -1      # x = -(z × t): the probe does not turn half a turn between passes
                poses.append(pose)
                # (s_end + s_k) - s_k can round below s_end; clamping keeps s non-decreasing and the bits
                # of every value that did not round below it
                s.append(np.maximum(s_end + s_even[sub] - s_even[sub[0]], s_end))
                s_end = s[-1][-1]
                segment.append(np.full(len(sub), len(segment), dtype=np.int64))
                triangle.append(even.triangle[sub])
    missed_uv = np.concatenate(missed)
    if len(missed_uv) and not params.drop_misses:
        raise PlanError(_miss_message(to_phantom(missed_uv), n_rays, params))
    if not poses:
        raise PlanError(f"no waypoints: the {params.path} path does not meet the surface in two consecutive "
                        f"points (tilted at most {params.max_tilt_deg} deg); check ray_direction "
                        f"{params.ray_direction}, the path's centre and size, and plan.max_tilt_deg")
    return PlannedPath(phantom_T_probe=np.concatenate(poses), s=np.concatenate(s),
                       segment=np.concatenate(segment), triangle=np.concatenate(triangle),
                       predefined_m=to_phantom(np.concatenate(passes)),
                       predefined_pass=np.repeat(np.arange(len(passes)), [len(p) for p in passes]),
                       rays_missed=len(missed_uv), tilt_dropped=tilt_dropped)


def apply_variant(phantom_T_probe: np.ndarray, variant: int, ray_direction: np.ndarray) -> np.ndarray:
    """The paper's path ``variant`` (1-4) of planned poses (N, 4, 4); constants are the first waypoint's.

    2 holds the rotation constant, 3 holds the position component along ``ray_direction`` constant,
    4 does both (only the in-plane position follows the plan).
    """
    if variant not in VARIANTS:
        raise PlanError(f"path variant {variant} does not exist; choose 1 (as planned), 2 (orientation "
                        f"constant), 3 (height constant) or 4 (both constant)")
    out = np.array(phantom_T_probe, dtype=float, copy=True)
    if variant in (2, 4):
        out[:, :3, :3] = out[0, :3, :3]
    if variant in (3, 4):
        d = np.asarray(ray_direction, float) / np.linalg.norm(ray_direction)
        height = (out[:, :3, 3] - out[0, :3, 3]) @ d
        out[:, :3, 3] -= height[:, None] * d
    return out


def _planned_passes(uv_vertices: np.ndarray, params: PlanParams) -> list[np.ndarray]:
    """The predefined path as polylines (each (M, 2), plane coordinates), one per pass."""
    lo, hi = uv_vertices.min(axis=0), uv_vertices.max(axis=0)
    centre = np.asarray(params.centre_m, float) if params.centre_m is not None else 0.5 * (lo + hi)
    margin = params.margin_m
    if params.path in ("spiral", "radial"):
        half = np.minimum(centre - lo, hi - centre).min()
        radius = params.radius_m if params.radius_m is not None else half - margin
        if radius <= 0:
            raise PlanError(f"{params.path} radius {radius * 1e3:.1f} mm: the centre is outside the surface's "
                            f"extent or the margin is larger than it; set plan.radius_m or plan.centre_m")
    if params.path == "radial":
        return _radial_passes(centre, radius, params)
    if params.path == "spiral":
        theta = np.linspace(0.0, 2 * np.pi * params.turns, max(64, int(2000 * params.turns)))
        r = radius * theta / theta[-1]
        return [centre + np.column_stack([r * np.cos(theta), r * np.sin(theta)])]
    if params.direction_deg is None:
        angle = 0.0 if (hi - lo)[0] >= (hi - lo)[1] else np.pi / 2
    else:
        angle = np.deg2rad(params.direction_deg)
    along = np.array([np.cos(angle), np.sin(angle)])
    across = np.array([-along[1], along[0]])
    a, b = (uv_vertices - centre) @ along, (uv_vertices - centre) @ across
    if params.length_m is not None:
        a_range = np.array([-0.5, 0.5]) * params.length_m
    else:
        a_range = np.array([a.min() + margin, a.max() - margin])
    if a_range[1] - a_range[0] <= 0:
        raise PlanError(f"the path length is not positive: the surface extent along the path "
                        f"({np.ptp(a) * 1e3:.1f} mm) is not larger than twice the margin; set plan.length_m")
    if params.path == "line":
        offsets = np.array([0.0])
    else:
        b_lo, b_hi = ((-0.5 * params.width_m, 0.5 * params.width_m) if params.width_m is not None
                      else (b.min() + margin, b.max() - margin))
        n = int(np.floor(max(b_hi - b_lo, 0.0) / params.line_spacing_m + 1e-9)) + 1
        offsets = 0.5 * (b_lo + b_hi) + (np.arange(n) - (n - 1) / 2) * params.line_spacing_m
    passes = []
    for k, offset in enumerate(offsets):
        ends = a_range if k % 2 == 0 else a_range[::-1]
        passes.append(centre + np.outer(ends, along) + offset * across)
    return passes


def _radial_passes(centre: np.ndarray, radius: float, params: PlanParams) -> list[np.ndarray]:
    """Diameters of length 2 ``radius`` through ``centre`` at ``radial_passes`` angles evenly spaced over
    180 deg from ``direction_deg`` (default 0); each (2, 2) starts at the end nearer the previous one's end."""
    first = np.deg2rad(params.direction_deg or 0.0)
    passes: list[np.ndarray] = []
    for angle in first + np.pi * np.arange(params.radial_passes) / params.radial_passes:
        end = radius * np.array([np.cos(angle), np.sin(angle)])
        ends = np.array([centre - end, centre + end])
        if passes and np.linalg.norm(ends[1] - passes[-1][-1]) < np.linalg.norm(ends[0] - passes[-1][-1]):
            ends = ends[::-1]
        passes.append(ends)
    return passes


def _resample_polyline(points: np.ndarray, step: float) -> np.ndarray:
    """Points along a polyline (M, D) at even arc length ``step`` from its start, plus its end."""
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))])
    n = int(np.floor(s[-1] / step + 1e-9))
    query = np.append(np.arange(n + 1) * step, s[-1]) if s[-1] - n * step > 1e-3 * step else np.arange(n + 1) * step
    return np.column_stack([np.interp(query, s, points[:, k]) for k in range(points.shape[1])])


def _hit_runs(hit: np.ndarray) -> list[np.ndarray]:
    """Index arrays of the maximal runs of consecutive True values."""
    idx = np.flatnonzero(hit)
    if len(idx) == 0:
        return []
    breaks = np.flatnonzero(np.diff(idx) > 1) + 1
    return np.split(idx, breaks)


def _even_in_arc_length(uv: np.ndarray, points_m: np.ndarray, spacing_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Plane coordinates (K, 2) of points ``spacing_m`` apart along the surface polyline ``points_m``
    (sampled at ``uv``), and their arc lengths (K,) from its start."""
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(points_m, axis=0), axis=1))])
    query = np.arange(int(np.floor(s[-1] / spacing_m + 1e-9)) + 1) * spacing_m
    return np.column_stack([np.interp(query, s, uv[:, 0]), np.interp(query, s, uv[:, 1])]), query


def _dense_surface_samples(uv: np.ndarray, cast, step: float, rounds: int = 6) -> tuple[np.ndarray, RayHits]:
    """Ray-cast plane points ``uv`` (M, 2), subdividing wherever consecutive hits lie more than ``step``
    apart on the surface (steep or grazing regions), so the surface polyline is fine in 3D too."""
    hits = cast(uv)
    for _ in range(rounds):
        both = hits.hit[:-1] & hits.hit[1:]
        gap = np.where(both, np.linalg.norm(np.diff(np.nan_to_num(hits.points_m), axis=0), axis=1), 0.0)
        parts = np.maximum(np.ceil(gap / step - 1e-9).astype(np.int64), 1)
        if (parts == 1).all():
            break
        start = np.repeat(np.arange(len(uv) - 1), parts)
        frac = (np.arange(parts.sum()) - np.repeat(np.cumsum(parts) - parts, parts)) / np.repeat(parts, parts)
        uv = np.vstack([uv[start] + frac[:, None] * (uv[start + 1] - uv[start]), uv[-1:]])
        hits = cast(uv)
    return uv, hits


def _oriented_poses(points_m: np.ndarray, normal_in: np.ndarray) -> np.ndarray:
    """Probe poses (N, 4, 4) of one pass: z = normal into tissue, x = z × t, y = z × x."""
    travel = np.diff(points_m, axis=0)
    travel = np.vstack([travel, travel[-1:]])          # the last waypoint keeps the previous direction
    travel /= np.linalg.norm(travel, axis=1, keepdims=True)
    z = normal_in
    x = np.cross(z, travel)
    norm = np.linalg.norm(x, axis=1)
    if (norm < 1e-9).any():
        i = int(np.argmax(norm < 1e-9))
        raise PlanError(f"at waypoint {i} ({points_m[i] * 1e3} mm) the direction to the next waypoint is along "
                        f"the surface normal, so the probe x axis is undefined; change the path direction")
    x /= norm[:, None]
    y = np.cross(z, x)
    poses = np.tile(np.eye(4), (len(points_m), 1, 1))
    poses[:, :3, 0], poses[:, :3, 1], poses[:, :3, 2], poses[:, :3, 3] = x, y, z, points_m
    return poses


def _check_entering(hits: RayHits, ray_direction: np.ndarray, params: PlanParams) -> None:
    """Refuse hits on back faces: the ray must enter the tissue there (normal into tissue along the ray)."""
    back = hits.hit & (hits.normal_in @ ray_direction <= 0)
    if back.any():
        p = hits.points_m[np.argmax(back)] * 1e3
        raise PlanError(f"{int(back.sum())} {params.path} path rays along {tuple(params.ray_direction)} meet the "
                        f"surface from inside (first at phantom ({p[0]:.1f}, {p[1]:.1f}, {p[2]:.1f}) mm): its "
                        f"triangles face inwards or the rays start inside it; load the mesh through "
                        f"acquisition.surface_io.load_surface (which orients it outwards) or reverse ray_direction")


def _miss_message(where: np.ndarray, n_rays: int, params: PlanParams) -> str:
    first = ", ".join("(" + ", ".join(f"{c:.1f}" for c in p) + ")" for p in where[:3] * 1e3)
    lo, hi = where.min(axis=0) * 1e3, where.max(axis=0) * 1e3
    box = " x ".join(f"[{a:.1f}, {b:.1f}]" for a, b in zip(lo, hi))
    return (f"{len(where)} of {n_rays} {params.path} path rays along {tuple(params.ray_direction)} "
            f"missed the surface; ray origins (phantom mm) e.g. {first}, all within {box}; make the path "
            f"smaller or move it (plan.length_m / width_m / radius_m / centre_m), check the ray direction, "
            f"or set plan.drop_misses = true (--drop-misses) to drop them")
