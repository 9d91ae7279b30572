"""PLUS ``<PlusConfiguration>`` XML: ``<CoordinateDefinitions>`` and ``<VolumeReconstruction>``.

Values are converted to rbus units at the reader: spacing and origin in metres, static transforms via
:func:`reconstruction.frame_names.mm_to_m`; clip rectangle, fan origin and fan radii stay in pixels (PLUS
gives them in pixels of a unit-spacing image). An unknown enumeration value or a malformed number is a
:class:`PlusConfigError` naming the attribute and the file.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pipeline.errors import InputError
from pipeline.params import param
from reconstruction import frame_names

INTERPOLATIONS = ("NEAREST_NEIGHBOR", "LINEAR")
COMPOUNDING_MODES = ("MEAN", "MAXIMUM", "LATEST")
HOLE_FILLING_TYPES = ("STICK", "NEAREST_NEIGHBOR", "GAUSSIAN", "GAUSSIAN_ACCUMULATION", "DISTANCE_WEIGHT_INVERSE")


class PlusConfigError(InputError):
    """A PLUS configuration file is malformed; the message names the element, the attribute and the file."""


@dataclass(frozen=True)
class HoleFillingElement:
    """One PLUS hole-filling element; elements are tried in order until one fills the hole
    (see :mod:`reconstruction.hole_filling`). Sizes and sigma are in voxels."""

    type: str = param("STICK", choices=HOLE_FILLING_TYPES, doc="element kind")
    size: int = param(3, lo=3, hi=31, doc="cube edge in voxels (odd) for the windowed elements")
    stdev: float = param(1.0, lo=1e-3, hi=100.0, doc="Gaussian sigma in voxels")
    min_ratio: float = param(0.0, lo=0.0, hi=0.999, doc="known voxels must be more than this fraction of the cube")
    stick_length_limit: int = param(9, lo=2, hi=255, doc="STICK: longest stick, voxels")
    sticks_to_use: int = param(1, lo=1, hi=13, doc="STICK: number of shortest sticks averaged")

    def validate(self) -> None:
        if self.size % 2 == 0:
            raise ValueError(f"hole-filling size {self.size} must be odd (voxels)")


@dataclass(frozen=True)
class VolumeReconstructionConfig:
    """The ``<VolumeReconstruction>`` element (PLUS attribute names in the comments)."""

    output_spacing_m: tuple[float, float, float]            # OutputSpacing (mm in the file)
    output_origin_m: tuple[float, float, float] | None = None  # OutputOrigin
    output_extent: tuple[int, int, int, int, int, int] | None = None  # OutputExtent (voxel indices)
    clip_rectangle_origin: tuple[int, int] | None = None    # ClipRectangleOrigin (pixels)
    clip_rectangle_size: tuple[int, int] | None = None      # ClipRectangleSize (pixels)
    fan_angles_deg: tuple[float, float] = (0.0, 0.0)        # FanAnglesDeg; (0, 0) disables fan clipping
    fan_origin_pixel: tuple[float, float] = (0.0, 0.0)      # FanOriginPixel
    fan_radius_start_pixel: float = 0.0                     # FanRadiusStartPixel
    fan_radius_stop_pixel: float = 500.0                    # FanRadiusStopPixel
    interpolation: str = "NEAREST_NEIGHBOR"                 # Interpolation
    compounding: str = "MEAN"                               # CompoundingMode
    optimization: str = "FULL"                              # Optimization (FULL: fixed-point arithmetic)
    fill_holes: bool = False                                # FillHoles
    hole_filling: tuple[HoleFillingElement, ...] = ()       # <HoleFilling><HoleFillingElement .../>
    reference_frame: str = "Reference"                      # ReferenceCoordinateFrame
    image_frame: str = "Image"                              # ImageCoordinateFrame
    skip_interval: int = 1                                  # SkipInterval


@dataclass(frozen=True, eq=False)
class PlusConfig:
    """A parsed PLUS configuration: static transforms (``"ImageToProbe"`` -> 4x4 in rbus units) and the
    volume reconstruction element (None when the file has none)."""

    path: Path
    transforms: dict[str, np.ndarray] = field(default_factory=dict)
    volume_reconstruction: VolumeReconstructionConfig | None = None


def read_plus_config(path: str | Path) -> PlusConfig:
    """Parse a PLUS configuration XML file."""
    path = Path(path)
    if not path.is_file():
        raise PlusConfigError(f"{path} does not exist; pass a PLUS configuration .xml file")
    try:
        root = ET.parse(path).getroot()
    except ET.ParseError as exc:
        raise PlusConfigError(f"{path}: not well-formed XML ({exc})") from exc
    if root.tag != "PlusConfiguration":
        raise PlusConfigError(f"{path}: root element is <{root.tag}>, expected <PlusConfiguration>")
    recon_el = root.find("VolumeReconstruction")
    if recon_el is None:
        recon_el = root.find(".//VolumeReconstruction")
    recon = _volume_reconstruction(recon_el, path) if recon_el is not None else None
    image_frame = recon.image_frame if recon else frame_names.IMAGE_FRAME
    transforms = {}
    for el in root.iterfind("CoordinateDefinitions/Transform"):
        source, target = el.get("From"), el.get("To")
        if not source or not target:
            raise PlusConfigError(f"{path}: a <Transform> in CoordinateDefinitions lacks From or To")
        values = _numbers(el, "Matrix", path, float, 16)
        matrix = np.reshape(values, (4, 4))
        if not np.isfinite(matrix).all():
            raise PlusConfigError(f"{path}: Transform {source}To{target} Matrix contains NaN or inf")
        transforms[f"{source}To{target}"] = frame_names.mm_to_m(matrix, source, target, image_frame)
    return PlusConfig(path=path, transforms=transforms, volume_reconstruction=recon)


def _numbers(el: ET.Element, name: str, path: Path, kind: type, count: int | None):
    text = el.get(name)
    if text is None:
        return None
    try:
        values = [kind(v) if kind is float else int(float(v)) for v in text.split()]
    except ValueError as exc:
        raise PlusConfigError(f"{path}: <{el.tag}> {name}={text!r} is not a list of numbers") from exc
    if kind is int and any(float(v) != int(float(v)) for v in text.split()):
        raise PlusConfigError(f"{path}: <{el.tag}> {name}={text!r} must hold integers")
    if count is not None and len(values) != count:
        raise PlusConfigError(f"{path}: <{el.tag}> {name} has {len(values)} values, expected {count}")
    return values


def _choice(el: ET.Element, name: str, allowed: tuple, default: str, path: Path) -> str:
    value = el.get(name, default).strip().upper()
    if value not in allowed:
        raise PlusConfigError(f"{path}: <{el.tag}> {name}={value!r} is not supported; allowed: {', '.join(allowed)}")
    return value


def _volume_reconstruction(el: ET.Element, path: Path) -> VolumeReconstructionConfig:
    spacing = _numbers(el, "OutputSpacing", path, float, 3)
    if spacing is None:
        raise PlusConfigError(f"{path}: <VolumeReconstruction> lacks the required OutputSpacing (mm)")
    if min(spacing) <= 0:
        raise PlusConfigError(f"{path}: OutputSpacing {spacing} must be positive (mm)")
    origin = _numbers(el, "OutputOrigin", path, float, 3)
    extent = _numbers(el, "OutputExtent", path, int, 6)
    if extent is not None and any(extent[2 * i + 1] < extent[2 * i] for i in range(3)):
        raise PlusConfigError(f"{path}: OutputExtent {extent} has a max below its min")
    clip_origin = _numbers(el, "ClipRectangleOrigin", path, int, 2)
    clip_size = _numbers(el, "ClipRectangleSize", path, int, 2)
    fan_angles = _numbers(el, "FanAnglesDeg", path, float, 2) or _numbers(el, "FanAngles", path, float, 2)
    fan_origin = _numbers(el, "FanOriginPixel", path, float, 2) or _numbers(el, "FanOrigin", path, float, 2)
    radius_start = _numbers(el, "FanRadiusStartPixel", path, float, 1)
    radius_stop = _numbers(el, "FanRadiusStopPixel", path, float, 1) or _numbers(el, "FanDepth", path, float, 1)
    skip = _numbers(el, "SkipInterval", path, int, 1)
    fill = _choice(el, "FillHoles", ("ON", "OFF"), "OFF", path) == "ON"
    if el.get("CompoundingMode", "").upper() == "IMPORTANCE_MASK":
        raise PlusConfigError(f"{path}: CompoundingMode=IMPORTANCE_MASK needs a PNG mask; rbus weights pixels by "
                              f"their confidence instead (rbus reconstruct --method confidence_mean)")
    elements = []
    if fill:
        hole = el.find("HoleFilling")
        if hole is None:
            raise PlusConfigError(f"{path}: FillHoles=ON but <VolumeReconstruction> has no <HoleFilling> element")
        for i, item in enumerate(hole.iterfind("HoleFillingElement")):
            elements.append(_hole_filling_element(item, i, path))
        if not elements:
            raise PlusConfigError(f"{path}: <HoleFilling> has no <HoleFillingElement>")
    return VolumeReconstructionConfig(
        output_spacing_m=tuple(v * 1e-3 for v in spacing),
        output_origin_m=tuple(v * 1e-3 for v in origin) if origin else None,
        output_extent=tuple(extent) if extent else None,
        clip_rectangle_origin=tuple(clip_origin) if clip_origin else None,
        clip_rectangle_size=tuple(clip_size) if clip_size else None,
        fan_angles_deg=tuple(fan_angles) if fan_angles else (0.0, 0.0),
        fan_origin_pixel=tuple(fan_origin) if fan_origin else (0.0, 0.0),
        fan_radius_start_pixel=radius_start[0] if radius_start else 0.0,
        fan_radius_stop_pixel=radius_stop[0] if radius_stop else 500.0,
        interpolation=_choice(el, "Interpolation", INTERPOLATIONS, "NEAREST_NEIGHBOR", path),
        compounding=_choice(el, "CompoundingMode", COMPOUNDING_MODES, "MEAN", path),
        optimization=_choice(el, "Optimization", ("FULL", "PARTIAL", "NONE", "GPU"), "FULL", path),
        fill_holes=fill, hole_filling=tuple(elements),
        reference_frame=el.get("ReferenceCoordinateFrame", "Reference"),
        image_frame=el.get("ImageCoordinateFrame", "Image"),
        skip_interval=max(1, skip[0]) if skip else 1)


def _hole_filling_element(el: ET.Element, index: int, path: Path) -> HoleFillingElement:
    kind = _choice(el, "Type", HOLE_FILLING_TYPES, "", path)
    where = f"{path}: HoleFillingElement[{index}] ({kind})"

    def need(name: str, conv: type):
        values = _numbers(el, name, path, conv, 1)
        if values is None:
            raise PlusConfigError(f"{where} lacks the required attribute {name}")
        return values[0]

    if kind == "STICK":
        length, sticks = need("StickLengthLimit", int), need("NumberOfSticksToUse", int)
        if length < 2 or sticks < 1:
            raise PlusConfigError(f"{where}: StickLengthLimit must be >= 2 and NumberOfSticksToUse >= 1")
        return HoleFillingElement(type=kind, stick_length_limit=length, sticks_to_use=sticks)
    size = need("Size", int)
    if size < 3 or size % 2 == 0:
        raise PlusConfigError(f"{where}: Size={size} must be an odd number >= 3 (voxels)")
    ratio = need("MinimumKnownVoxelsRatio", float)
    if not 0.0 <= ratio < 1.0:
        raise PlusConfigError(f"{where}: MinimumKnownVoxelsRatio={ratio} must be in [0, 1)")
    stdev = need("Stdev", float) if kind.startswith("GAUSSIAN") else 1.0
    if stdev <= 0:
        raise PlusConfigError(f"{where}: Stdev={stdev} must be positive (voxels)")
    return HoleFillingElement(type=kind, size=size, stdev=stdev, min_ratio=ratio)
