"""PLUS transform names (``ProbeToTracker``) and their conversion between millimetres and metres.

PLUS names a transform ``<From>To<To>``: the matrix maps ``From`` coordinates to ``To`` coordinates, i.e.
``ProbeToTracker`` is ``tracker_T_probe``. PLUS works in millimetres, with the image frame in pixels;
rbus works in metres, with the image frame in pixels. Converting ``To_T_From`` therefore scales the rows of
a length frame ``To`` by 1e-3 and the columns of a length frame ``From`` by 1e3 (a rigid transform keeps its
rotation and has its translation divided by 1000; ``ImageToProbe`` has its whole 3x4 block divided by 1000).
"""

from __future__ import annotations

import re

import numpy as np

from pipeline.errors import InputError

IMAGE_FRAME = "Image"
_SPLIT = re.compile(r"To(?=[A-Z0-9])")


def split_name(name: str) -> tuple[str, str]:
    """``"ProbeToTracker"`` -> ``("Probe", "Tracker")``; a trailing ``Transform`` is ignored."""
    base = name[:-len("Transform")] if name.endswith("Transform") else name
    parts = _SPLIT.split(base)
    if len(parts) != 2 or not all(parts):
        raise InputError(f"transform name {name!r} is not of the form <From>To<To> (e.g. ProbeToTracker) "
                         f"with exactly one 'To' before a capital letter")
    return parts[0], parts[1]


def _length_scale(frame: str, image_frame: str) -> float:
    return 1.0 if frame == image_frame else 1e-3


def mm_to_m(matrix_mm: np.ndarray, source: str, target: str, image_frame: str = IMAGE_FRAME) -> np.ndarray:
    """``target_T_source`` in PLUS units (mm, image in pixels) -> rbus units (m, image in pixels).

    ``matrix_mm`` may be (4, 4) or (N, 4, 4).
    """
    m = np.array(matrix_mm, dtype=float)
    m[..., :3, :] *= _length_scale(target, image_frame)
    m[..., :, :3] /= _length_scale(source, image_frame)
    return m


def m_to_mm(matrix_m: np.ndarray, source: str, target: str, image_frame: str = IMAGE_FRAME) -> np.ndarray:
    """Inverse of :func:`mm_to_m`."""
    m = np.array(matrix_m, dtype=float)
    m[..., :3, :] /= _length_scale(target, image_frame)
    m[..., :, :3] *= _length_scale(source, image_frame)
    return m
