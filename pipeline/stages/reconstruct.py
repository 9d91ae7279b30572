"""The reconstruct stage: tracked frames (``scan.h5`` or a PLUS sequence) -> ``volume.h5`` + recording.

The compounding itself is :func:`reconstruction.reconstruct.reconstruct`; this stage reads the inputs,
writes ``volume.h5`` (and .mha/.nrrd exports) and logs the volume into the run's recording: three
orthogonal slices through its centre and an isosurface, placed in the base frame by ``base_T_volume``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import rerun as rr

from pipeline.config import RunConfig
from pipeline.progress import say
from pipeline.recording import stage_recording
from pipeline.store.volume import Volume, write_volume
from reconstruction.export import export_volume
from reconstruction.plus_config import read_plus_config
from reconstruction.reconstruct import ARITHMETICS, METHODS, reconstruct, settings_for
from reconstruction.tracked_frames import load_tracked_frames

__all__ = ["ARITHMETICS", "METHODS", "VOLUME_FILE", "run", "log_volume"]
VOLUME_FILE = "volume.h5"
SCAN_FILE = "scan.h5"         # the scan stage's output (not imported: that stage pulls in the simulator)
SLICE_MAX_SIDE = 256          # recording: slice planes are subsampled to at most this many vertices a side


def run(config: RunConfig, out_dir: str | Path, *, input_file: str | Path | None = None,
        out_file: str | Path | None = None, plus_config_path: str | Path | None = None, exports: tuple = (),
        export_type: str | None = None, method: str | None = None, spacing_m: float | None = None,
        fill_holes: bool | None = None, arithmetic: str | None = None, record: bool = True) -> Path:
    """Reconstruct ``input_file`` (default ``out_dir/scan.h5``) into ``out_file`` (default
    ``out_dir/volume.h5``), optionally export .mha/.nrrd, and log the volume to ``out_dir/run.rrd``.
    Returns the volume file's path."""
    out_dir = Path(out_dir)
    input_file = Path(input_file) if input_file is not None else out_dir / SCAN_FILE
    out_file = Path(out_file) if out_file is not None else out_dir / VOLUME_FILE
    params = config.reconstruct
    plus_config = read_plus_config(plus_config_path) if plus_config_path is not None else None
    settings = settings_for(params, plus_config, method=method, spacing_m=spacing_m, fill_holes=fill_holes,
                            arithmetic=arithmetic)
    frames = load_tracked_frames(input_file, plus_config)
    volume = reconstruct(frames, settings, params.max_memory_gb)
    write_volume(out_file, volume)
    kind = export_type or ("uint8" if settings.arithmetic == "plus" else "float32")
    for target in exports:
        export_volume(target, volume, kind)
    if record:
        with stage_recording(out_dir, "reconstruct") as rec:
            log_volume(rec, volume, params.isosurface_percentile)
    shape = volume.data.shape
    say(f"reconstruct: {volume.parameters['frames_used']}/{volume.parameters['frames_total']} frames, "
        f"{shape[2]} x {shape[1]} x {shape[0]} voxels of {volume.spacing_m[0] * 1e3:g} mm, "
        f"{100 * volume.mask.mean():.1f} % hit, {100 * volume.filled.mean():.1f} % filled ({settings.method}, "
        f"{settings.arithmetic}) -> {out_file}")
    if not volume.mask.any():
        say(f"reconstruct: no voxel was hit, the volume is empty: {_why_empty(volume)}")
    return out_file


def _why_empty(volume: Volume) -> str:
    """Why no frame reached a voxel, from the volume's parameters, with what to do."""
    p = volume.parameters
    if p["frames_used"] == 0:
        return f"none of the {p['frames_total']} frames was usable (tracking invalid, or all skipped)"
    if p["confidence_weighted"]:
        return ("every pixel's confidence weight was 0 (the probe never coupled to the skin); "
                "--method nearest_mean compounds the images unweighted")
    return ("no frame's pixels lie inside the PLUS config's clip rectangle and fan and its output extent; "
            "check those in --plus-config")


def log_volume(rec: rr.RecordingStream, volume: Volume, isosurface_percentile: float = 90.0) -> None:
    """Log three orthogonal slices through the scanned region (only where frames reached) and an isosurface
    under world/volume (base frame)."""
    data = volume.data
    known = volume.mask | volume.filled
    base_T_voxel = volume.base_T_voxel()
    hi = float(np.percentile(data[known], 99.5)) if known.any() else 1.0
    nz, ny, nx = data.shape
    size = (nx, ny, nz)
    # the slices cross at the median voxel the scan reached (x, y, z index), else at the box centre
    middle = np.median(np.argwhere(known), axis=0)[::-1].astype(int) if known.any() else np.array(size) // 2
    # plane name -> (in-plane axis u, in-plane axis v, fixed axis); voxel axes 0, 1, 2 = x, y, z
    for name, (u, v, w) in {"xy": (0, 1, 2), "xz": (0, 2, 1), "yz": (1, 2, 0)}.items():
        grid = np.zeros((size[u], size[v], 3), np.int64)
        grid[..., u] = np.arange(size[u])[:, None]
        grid[..., v] = np.arange(size[v])[None, :]
        grid[..., w] = middle[w]
        step = max(1, int(np.ceil(max(grid.shape[:2]) / SLICE_MAX_SIDE)))
        grid = grid[::step, ::step]
        a, b = grid.shape[:2]
        if a < 2 or b < 2:
            continue
        idx = grid.reshape(-1, 3)
        points = idx @ base_T_voxel[:3, :3].T + base_T_voxel[:3, 3]
        grey = np.clip(data[idx[:, 2], idx[:, 1], idx[:, 0]] / max(hi, 1e-12) * 255, 0, 255).astype(np.uint8)
        colors = np.stack([grey, grey, grey], -1)
        k = np.arange(a * b).reshape(a, b)[:-1, :-1].ravel()
        tri = np.concatenate([np.stack([k, k + b, k + 1], 1), np.stack([k + 1, k + b, k + b + 1], 1)])
        # Only where the scan reached: the viewer draws mesh colours opaque, so voxels no frame hit are left out.
        tri = tri[known[idx[:, 2], idx[:, 1], idx[:, 0]][tri].all(axis=1)]
        if not len(tri):
            continue
        rec.log(f"world/volume/slice_{name}", rr.Mesh3D(vertex_positions=points, triangle_indices=tri,
                                                        vertex_colors=colors), static=True)
    values = data[known]
    if values.size > 8 and min(data.shape) >= 2:
        from skimage.measure import marching_cubes
        level = float(np.percentile(values, isosurface_percentile))
        if not values.min() < level < values.max():   # e.g. two-valued data: take the middle of the range
            level = 0.5 * float(np.percentile(values, 1) + np.percentile(values, 99))
        if values.min() < level < values.max():
            verts, faces, _, _ = marching_cubes(data, level=level, mask=known,
                                                step_size=max(1, max(data.shape) // 160))
            points = verts[:, ::-1] @ base_T_voxel[:3, :3].T + base_T_voxel[:3, 3]
            rec.log("world/volume/isosurface", rr.Mesh3D(vertex_positions=points, triangle_indices=faces,
                                                         albedo_factor=[120, 200, 255, 200]), static=True)
    rec.log("world/volume/bounds", rr.Boxes3D(
        centers=[base_T_voxel[:3, :3] @ (np.array([nx, ny, nz]) - 1) / 2 + base_T_voxel[:3, 3]],
        half_sizes=[np.abs(base_T_voxel[:3, :3] @ np.array([nx, ny, nz])) / 2]), static=True)
