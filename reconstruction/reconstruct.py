"""Reconstruction of one volume from tracked frames: settings, grid, compounding, hole filling.

Settings come from :class:`ReconstructParams` (``[reconstruct]``), or, with a PLUS configuration, from its
``<VolumeReconstruction>`` element (spacing, origin/extent, clip rectangle, fan, interpolation,
compounding, hole filling); explicit overrides beat both. Two arithmetics:

- ``float`` (the rbus default): float64 sums and weights, one division at the end, confidence weights;
- ``plus``: PLUS's own fixed-point/uint8 arithmetic (:mod:`reconstruction.plus_compounding`), the default
  with a PLUS configuration so that PLUS's reference volumes are reproduced.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from pipeline.params import param, to_dict
from pipeline.store.volume import Volume
from reconstruction import compounding, plus_compounding
from reconstruction.frame_mask import pixel_mask
from reconstruction.hole_filling import fill_holes
from reconstruction.plus_config import HoleFillingElement, PlusConfig
from reconstruction.tracked_frames import TrackedFrames
from reconstruction.volume_extent import check_memory, grid_from_extent, grid_from_frames

# method -> (interpolation, compounding, weighted by confidence)
METHODS = {
    "nearest_mean": ("nearest", "mean", False), "nearest_max": ("nearest", "maximum", False),
    "nearest_latest": ("nearest", "latest", False), "linear_mean": ("linear", "mean", False),
    "linear_max": ("linear", "maximum", False), "linear_latest": ("linear", "latest", False),
    "confidence_mean": ("nearest", "mean", True), "confidence_linear_mean": ("linear", "mean", True),
}
ARITHMETICS = ("float", "plus")
_PLUS_INTERPOLATION = {"NEAREST_NEIGHBOR": "nearest", "LINEAR": "linear"}
_PLUS_MODE = {"MEAN": "mean", "MAXIMUM": "max", "LATEST": "latest"}


@dataclass(frozen=True)
class ReconstructParams:
    """Compounding of a scan into a volume (``[reconstruct]``)."""

    method: str = param("confidence_mean", choices=tuple(METHODS),
                        doc="interpolation_compounding; confidence_* weights pixels by their confidence")
    spacing_m: float = param(0.0005, lo=1e-5, hi=0.01, doc="isotropic voxel size, m")
    fill_holes: bool = param(True, doc="fill unhit voxels with the hole_filling elements")
    hole_filling: tuple[HoleFillingElement, ...] = param(
        (HoleFillingElement(type="STICK", stick_length_limit=9, sticks_to_use=1),
         HoleFillingElement(type="NEAREST_NEIGHBOR", size=5, min_ratio=0.0)),
        doc="elements tried in order for each hole")
    max_memory_gb: float = param(8.0, lo=0.001, hi=4096.0, doc="refuse volumes needing more memory, GiB")
    isosurface_percentile: float = param(90.0, lo=1.0, hi=99.9,
                                         doc="recording: isosurface at this percentile of the hit voxels")


@dataclass(frozen=True)
class Settings:
    """What one reconstruction does, after merging the params and a PLUS config."""

    method: str
    spacing_m: tuple[float, float, float]
    fill_holes: bool
    hole_filling: tuple[HoleFillingElement, ...]
    arithmetic: str
    clip_origin: tuple | None = None
    clip_size: tuple | None = None
    fan: dict = dataclasses.field(default_factory=dict)
    origin_m: tuple | None = None
    extent: tuple | None = None
    skip_interval: int = 1


def settings_for(params: ReconstructParams, plus_config: PlusConfig | None, *, method: str | None = None,
                 spacing_m: float | None = None, fill_holes: bool | None = None,
                 arithmetic: str | None = None) -> Settings:
    """Merge ``params``, a PLUS config's ``<VolumeReconstruction>`` and explicit overrides (in that order)."""
    recon = plus_config.volume_reconstruction if plus_config else None
    chosen = params.method
    spacing = (params.spacing_m,) * 3
    holes, elements = params.fill_holes, params.hole_filling
    extra = {}
    if recon is not None:
        chosen = f"{_PLUS_INTERPOLATION[recon.interpolation]}_{_PLUS_MODE[recon.compounding]}"
        spacing = recon.output_spacing_m
        holes, elements = recon.fill_holes, recon.hole_filling
        extra = dict(clip_origin=recon.clip_rectangle_origin, clip_size=recon.clip_rectangle_size,
                     fan=dict(fan_angles_deg=recon.fan_angles_deg, fan_origin_pixel=recon.fan_origin_pixel,
                              fan_radius_start_pixel=recon.fan_radius_start_pixel,
                              fan_radius_stop_pixel=recon.fan_radius_stop_pixel),
                     origin_m=recon.output_origin_m, extent=recon.output_extent, skip_interval=recon.skip_interval)
    chosen = method or chosen
    if chosen not in METHODS:
        raise ValueError(f"unknown method {chosen!r}; use one of {', '.join(METHODS)}")
    arith = arithmetic or ("plus" if recon is not None else "float")
    if arith not in ARITHMETICS:
        raise ValueError(f"unknown arithmetic {arith!r}; use one of {', '.join(ARITHMETICS)}")
    if arith == "plus" and METHODS[chosen][2]:
        raise ValueError(f"method {chosen} weights by confidence, which PLUS's arithmetic cannot; use "
                         f"--arithmetic float")
    return Settings(method=chosen, spacing_m=tuple(spacing_m for _ in range(3)) if spacing_m else tuple(spacing),
                    fill_holes=holes if fill_holes is None else fill_holes,
                    hole_filling=elements or params.hole_filling, arithmetic=arith, **extra)


def reconstruct(frames: TrackedFrames, settings: Settings, max_memory_gb: float = 8.0) -> Volume:
    """Compound ``frames`` into a :class:`Volume` as ``settings`` say (no files written)."""
    interpolation, mode, weighted = METHODS[settings.method]
    keep = np.zeros(frames.n_frames, bool)
    keep[::settings.skip_interval] = True
    ok = frames.frame_ok & keep
    if not ok.any():
        raise ValueError(f"{frames.source}: none of the {frames.n_frames} frames has a valid pose and image "
                         f"(statuses), nothing to reconstruct")
    if weighted and frames.confidence is None:
        raise ValueError(f"{frames.source} has no /frames/confidence, needed by method {settings.method}; "
                         f"use nearest_mean or linear_mean")
    image_shape = frames.images.shape[1:]
    if settings.origin_m is not None and settings.extent is not None:
        grid = grid_from_extent(settings.origin_m, settings.spacing_m, settings.extent)
    else:
        grid = grid_from_frames(frames.base_T_pixel, frames.frame_ok, image_shape, settings.spacing_m,
                                settings.clip_origin, settings.clip_size)
    check_memory(grid, max_memory_gb * 2**30)
    mask = pixel_mask(image_shape, settings.clip_origin, settings.clip_size, **settings.fan)
    voxel_T_pixel = grid.voxel_T_base() @ frames.base_T_pixel
    if settings.arithmetic == "plus":
        volume_u8, acc = plus_compounding.paste_frames_plus(frames.images, voxel_T_pixel, ok, mask, grid.shape,
                                                            interpolation, mode)
        data, weight = volume_u8.astype(np.float32), acc / np.float32(plus_compounding.ACC_UNIT)
    else:
        acc = compounding.paste_frames(frames.images, voxel_T_pixel, ok, mask, grid.shape, interpolation, mode,
                                       pixel_weights=frames.confidence if weighted else None)
        data, weight = compounding.finish(acc, mode)
    hit = weight > 0
    filled = np.zeros(grid.shape, bool)
    if settings.fill_holes and settings.hole_filling:
        data, filled = fill_holes(data, hit, settings.hole_filling, voxel_weight=weight,
                                  plus_compatible=settings.arithmetic == "plus")
    parameters = {"arithmetic": settings.arithmetic, "interpolation": interpolation, "compounding": mode,
                  "confidence_weighted": weighted, "fill_holes": settings.fill_holes,
                  "hole_filling": [to_dict(e) for e in settings.hole_filling] if settings.fill_holes else [],
                  "clip_rectangle_origin": settings.clip_origin, "clip_rectangle_size": settings.clip_size,
                  **settings.fan, "skip_interval": settings.skip_interval,
                  "frames_used": int(ok.sum()), "frames_total": int(frames.n_frames)}
    return Volume(data=data.astype(np.float32), weight=weight.astype(np.float32), mask=hit, filled=filled,
                  spacing_m=np.asarray(grid.spacing_m), origin_m=np.asarray(grid.origin_m), method=settings.method,
                  parameters=parameters, source=str(frames.source), base_frame=frames.base_frame)


