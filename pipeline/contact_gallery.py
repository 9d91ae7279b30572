"""The contact picture set: simulated frames with full, partial and no contact beside their confidence maps.

:func:`paper_phantom_cases` poses the probe over the paper phantom (pressed in flat, tilted so one end
lifts off, hanging over the block's edge, lifted clear); :func:`contact_gallery` images each case and
computes its confidence map; :func:`log_contact_gallery` logs them to a Rerun recording under
``image/gallery/<case>/{ultrasound,confidence}`` plus one side-by-side mosaic ``image/gallery/mosaic``;
:func:`gallery_mosaic` is the same mosaic as an RGB array for a PNG.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import cv2
import numpy as np
import rerun as rr

from acquisition.paper_phantom import PaperPhantomParams, surface_depth_m
from acquisition.ultrasound import UltrasoundSimulator
from pipeline import se3


@dataclass(frozen=True)
class GalleryCase:
    """One imaged contact state."""

    name: str
    description: str
    image: np.ndarray         # (rows, columns) uint8 B-mode
    confidence: np.ndarray    # (rows, columns) in [0, 1]
    coupled_fraction: float   # share of scan lines coupled into tissue
    mean_confidence: float


def paper_phantom_cases(base_T_phantom: np.ndarray, params: PaperPhantomParams | None = None,
                        aperture_m: float = 0.038) -> list[tuple[str, str, np.ndarray]]:
    """(name, description, base_T_probe) of the gallery's contact states over the paper phantom's flat
    part above the cyst (its height section's first peak)."""
    params = params or PaperPhantomParams()
    h0, h1 = params.height_section_m
    y = h0 + 0.25 * (h1 - h0)
    skin_z = -float(surface_depth_m(params, np.array(0.0), np.array(y)))  # flat there: no lateral tilt
    half = aperture_m / 2
    edge_x = params.width_m / 2 - half + 0.4 * aperture_m

    def pose(x: float, z: float, tilt_deg: float = 0.0) -> np.ndarray:
        phantom_T_probe = np.eye(4)
        phantom_T_probe[:3, :3] = se3.rotation_about(np.array([0.0, 1.0, 0.0]), math.radians(tilt_deg))
        phantom_T_probe[:3, 3] = (x, y, z)
        return base_T_phantom @ phantom_T_probe

    tilt = 8.0
    lift = half * math.sin(math.radians(tilt))
    return [
        ("full", "full contact, pressed in 1.5 mm", pose(0.0, skin_z + 0.0015)),
        ("pressed", "full contact, pressed in 6 mm (compression)", pose(0.0, skin_z + 0.006)),
        ("tilted_minus_x", f"tilted {tilt:.0f} deg: -x end pressed 2 mm, +x end lifted",
         pose(0.0, skin_z + 0.002 - lift, tilt)),
        ("tilted_plus_x", f"tilted -{tilt:.0f} deg: +x end pressed 2 mm, -x end lifted",
         pose(0.0, skin_z + 0.002 - lift, -tilt)),
        ("edge", "40 % of the aperture over the block's edge, in air", pose(edge_x, skin_z + 0.0015)),
        ("none", "lifted 5 mm clear of the skin: no contact", pose(0.0, skin_z - 0.005)),
    ]


def contact_gallery(simulator: UltrasoundSimulator, base_T_phantom: np.ndarray,
                    cases: list[tuple[str, str, np.ndarray]], confidence_map: Callable[[np.ndarray], np.ndarray],
                    seed: int) -> list[GalleryCase]:
    """Image every case (electronic noise from ``seed``) and compute its confidence map."""
    rng = np.random.default_rng(seed)
    out = []
    for name, description, base_T_probe in cases:
        frame = simulator.frame(base_T_phantom, base_T_probe, rng)
        confidence = np.asarray(confidence_map(frame.image), dtype=np.float64)
        out.append(GalleryCase(name, description, frame.image, confidence, float(frame.coupled.mean()),
                               float(confidence.mean())))
    return out


def _confidence_rgb(confidence: np.ndarray) -> np.ndarray:
    grey = (np.clip(confidence, 0.0, 1.0) * 255).astype(np.uint8)
    return cv2.cvtColor(cv2.applyColorMap(grey, cv2.COLORMAP_VIRIDIS), cv2.COLOR_BGR2RGB)


def gallery_mosaic(cases: list[GalleryCase], scale: int = 3) -> np.ndarray:
    """One RGB image: a column per case, B-mode above its confidence map (viridis), titled."""
    tiles = []
    for case in cases:
        bmode = cv2.cvtColor(case.image, cv2.COLOR_GRAY2RGB)
        pair = np.vstack([bmode, np.full((4, bmode.shape[1], 3), 255, np.uint8), _confidence_rgb(case.confidence)])
        pair = cv2.resize(pair, None, fx=scale, fy=scale, interpolation=cv2.INTER_NEAREST)
        title = np.full((36, pair.shape[1], 3), 255, np.uint8)
        cv2.putText(title, case.name, (4, 15), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
        cv2.putText(title, f"coupled {case.coupled_fraction:.0%}  C {case.mean_confidence:.2f}", (4, 31),
                    cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
        tiles.append(np.vstack([title, pair]))
        tiles.append(np.full((tiles[-1].shape[0], 8, 3), 255, np.uint8))
    return np.hstack(tiles[:-1])


def log_contact_gallery(rec: rr.RecordingStream, cases: list[GalleryCase]) -> None:
    """Log each case's frame and confidence map, a description, and the side-by-side mosaic."""
    for case in cases:
        rec.log(f"image/gallery/{case.name}/ultrasound", rr.Image(case.image), static=True)
        rec.log(f"image/gallery/{case.name}/confidence", rr.Image(_confidence_rgb(case.confidence)), static=True)
        rec.log(f"image/gallery/{case.name}/about", rr.TextDocument(
            f"{case.description}\n\ncoupled lines: {case.coupled_fraction:.0%}\n"
            f"mean confidence: {case.mean_confidence:.3f}"), static=True)
    rec.log("image/gallery/mosaic", rr.Image(gallery_mosaic(cases)), static=True)
