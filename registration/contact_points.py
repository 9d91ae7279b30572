"""What the ultrasound knows of the skin: where the probe face touched it, in the robot base frame.

A scan line couples when the top of its confidence map is confident (the face is on the skin, not in
air). Its face point — from the tracked ``base_T_probe`` and the calibration ``probe_T_image`` — lies on
the *compressed* skin, ``indentation_m`` below the undeformed skin that the MRI saw. As scan.h5 defines it
(the contact model's depth of the face point below the undeformed skin), that depth is measured to the
nearest skin point, i.e. along the skin normal; here the point is first shifted back along the probe
axis (the skin normal's best guess before registration), and :func:`shift_along_normals` re-shifts it
along the MRI skin's normal once a registration estimate exists. Scans that record no indentation give
the face points as they are, and the result says so.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from pipeline.errors import InputError
from pipeline.store.scan import Scan

INDENTATION_FIELDS = ("indentation_m", "indentation")  # /frames/<name>: (N,) per frame or (N, W) per line, m
INDENTATION_LIMIT_M = 0.02   # |indentation| beyond this is no measurement (e.g. a -1 "not in contact" marker)


class ContactError(InputError):
    """The scan cannot give contact points (no confidence maps, mis-shaped fields, nothing coupled)."""


@dataclass(frozen=True, eq=False)
class ContactPoints:
    """Skin points seen by the probe, in the base frame.

    points_m (N, 3): rest-skin points; face_m (N, 3): the face points they came from (compressed skin);
    probe_axis (N, 3): unit probe z (into tissue) at each point;
    frame (N,), line (N,): the frame and scan line each came from; indentation_m (N,): the shift applied;
    indentation_source: ``"line"``, ``"frame"`` or ``"none"``; coupled_fraction: coupled lines / all lines.
    """

    points_m: np.ndarray
    face_m: np.ndarray
    probe_axis: np.ndarray
    frame: np.ndarray
    line: np.ndarray
    indentation_m: np.ndarray
    indentation_source: str
    coupled_fraction: float

    def __len__(self) -> int:
        return len(self.points_m)

    def subset(self, keep: np.ndarray) -> "ContactPoints":
        """The contact points selected by the index or mask ``keep``."""
        return replace(self, points_m=self.points_m[keep], face_m=self.face_m[keep], probe_axis=self.probe_axis[keep],
                       frame=self.frame[keep], line=self.line[keep], indentation_m=self.indentation_m[keep])


def shift_along_normals(contacts: ContactPoints, outward_normals: np.ndarray) -> ContactPoints:
    """Rest-skin points re-estimated as face point + indentation x outward skin normal (N, 3, base frame),
    the direction in which scan.h5's indentation is measured."""
    return replace(contacts, points_m=contacts.face_m + contacts.indentation_m[:, None] * outward_normals)


def face_points(probe_T_image: np.ndarray, columns: int) -> np.ndarray:
    """Probe-frame point (W, 3) where each image column's scan line leaves the transducer face (z = 0)."""
    T = np.asarray(probe_T_image, float)
    if abs(T[2, 1]) < 1e-12:
        raise ContactError("probe_T_image maps image rows to no depth (its [2, 1] entry is 0); pass the "
                           "calibration that maps rows along the probe's z axis")
    c = np.arange(columns, dtype=float)
    row_at_face = -(T[2, 0] * c + T[2, 3]) / T[2, 1]
    pixels = np.stack([c, row_at_face, np.zeros(columns), np.ones(columns)], axis=1)
    return (pixels @ T.T)[:, :3]


def line_coupling(confidence: np.ndarray, probe_T_image: np.ndarray, band_m: tuple[float, float],
                  threshold: float) -> np.ndarray:
    """Which scan lines touch the skin: mean confidence of the rows between depths ``band_m`` (m under
    the face), per column, above ``threshold``. ``confidence`` (N, H, W) in [0, 1]; returns (N, W) bool.

    The band starts below the face because a confidence map is ~1 at the top of every line, coupled or
    not (the transducer is its boundary condition); an uncoupled line's confidence falls off within
    millimetres, a coupled one's keeps high through the skin and fat.
    """
    if confidence.ndim != 3:
        raise ContactError(f"/frames/confidence must be (frames, rows, columns), got shape {confidence.shape}")
    row_pitch_m = float(np.linalg.norm(np.asarray(probe_T_image, float)[:3, 1]))
    first = int(np.clip(np.floor(band_m[0] / row_pitch_m), 0, confidence.shape[1] - 1))
    last = int(np.clip(np.ceil(band_m[1] / row_pitch_m), first + 1, confidence.shape[1]))
    return confidence[:, first:last, :].mean(axis=1) > threshold


def measured_indentation(frames: dict[str, np.ndarray], n_frames: int, columns: int) -> tuple[np.ndarray, str]:
    """Indentation per frame and line (N, W) metres from ``/frames/indentation_m`` (or ``indentation``)
    and its source: ``"line"`` (stored per line), ``"frame"`` (one per frame, used for every line),
    ``"none"`` (zeros). Negative values are gaps the gel bridged; values that are not finite or beyond
    :data:`INDENTATION_LIMIT_M` are NaN (unknown)."""
    for name in INDENTATION_FIELDS:
        if name in frames:
            d = np.asarray(frames[name], float)
            d = np.where(np.isfinite(d) & (np.abs(d) <= INDENTATION_LIMIT_M), d, np.nan)
            if d.shape == (n_frames,):
                return np.repeat(d[:, None], columns, axis=1), "frame"
            if d.shape == (n_frames, columns):
                return d, "line"
            raise ContactError(f"/frames/{name} has shape {d.shape}; expected ({n_frames},) per frame or "
                               f"({n_frames}, {columns}) per scan line, in metres")
    return np.zeros((n_frames, columns)), "none"


def contact_points(scan: Scan, band_m: tuple[float, float] = (0.005, 0.015), threshold: float = 0.9, line_stride: int = 1,
                   correct_indentation: bool = True) -> ContactPoints:
    """Rest-skin points of every coupled scan line of ``scan`` (base frame, metres).

    Parameters
    ----------
    scan : a scan read by :func:`pipeline.store.scan.read_scan`; needs ``/frames/confidence``.
    band_m : depths (m) between which the mean confidence decides coupling (:func:`line_coupling`).
    threshold : mean confidence above which a line is coupled.
    line_stride : use every ``line_stride``-th scan line (the face is sampled finer than ICP needs).
    correct_indentation : shift each point back along the probe axis by the measured indentation;
        coupled lines whose indentation is unknown are left out.
    """
    if "confidence" not in scan.frames:
        raise ContactError(f"{scan.path}: no /frames/confidence; registration needs the confidence maps to "
                           f"tell which scan lines touched the skin (rerun `rbus scan`)")
    confidence = scan.frames["confidence"]
    n, _, columns = confidence.shape
    coupled = line_coupling(confidence, scan.probe_T_image, band_m, threshold)
    keep = np.zeros(columns, bool)
    keep[::line_stride] = True
    coupled &= keep[None, :]
    depth, source = measured_indentation(scan.frames, n, columns)
    if not correct_indentation:
        depth, source = np.zeros_like(depth), "none"
    coupled &= np.isfinite(depth)
    frame, line = np.nonzero(coupled)
    base_T_probe = scan.base_T_probe[frame]
    face = np.einsum("nij,nj->ni", base_T_probe[:, :3, :3], face_points(scan.probe_T_image, columns)[line]) \
        + base_T_probe[:, :3, 3]
    axis = base_T_probe[:, :3, 2]
    return ContactPoints(points_m=face - depth[frame, line][:, None] * axis, face_m=face, probe_axis=axis,
                         frame=frame, line=line,
                         indentation_m=depth[frame, line], indentation_source=source,
                         coupled_fraction=float(coupled.sum() / max(1, keep.sum() * n)))
