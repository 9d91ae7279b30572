"""Tracked frames for compounding, from a ``scan.h5`` or a PLUS sequence, with their checks.

Both sources become :class:`TrackedFrames`: images, the pixel -> base pose of every frame
(``base_T_pixel`` = base_T_probe @ probe_T_image, or PLUS's ImageToReference with the image spacing),
per-frame validity and, for scans, the confidence maps. The base frame of a PLUS sequence is its
reference frame.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline import se3
from pipeline.errors import InputError
from pipeline.store.scan import read_scan
from reconstruction import frame_names, transform_graph
from reconstruction.plus_config import PlusConfig
from reconstruction.plus_sequence import PlusSequence, read_sequence

# PLUS writes matrices with 6 significant digits: rotations are orthonormal to ~1e-6 only.
PLUS_RIGID_ATOL = 1e-4
SEQUENCE_SUFFIXES = (".mha", ".mhd", ".nrrd", ".nhdr")


@dataclass(frozen=True, eq=False)
class TrackedFrames:
    """images (N, H, W); base_T_pixel (N, 4, 4) pixel (column, row, 0, 1) -> base metres; frame_ok (N,) bool;
    confidence (N, H, W) in [0, 1] or None; base_frame names the base (``base`` or PLUS's reference)."""

    images: np.ndarray
    base_T_pixel: np.ndarray
    frame_ok: np.ndarray
    source: Path
    base_frame: str = "base"
    confidence: np.ndarray | None = None

    @property
    def n_frames(self) -> int:
        return len(self.images)


def load_tracked_frames(path: str | Path, plus_config: PlusConfig | None = None) -> TrackedFrames:
    """Read ``scan.h5`` or a PLUS sequence (``.igs.mha``, ``.mha``, ``.seq.nrrd``) as tracked frames."""
    path = Path(path)
    if path.suffix.lower() in (".h5", ".hdf5"):
        return _from_scan(path)
    if path.suffix.lower() in SEQUENCE_SUFFIXES:
        recon = plus_config.volume_reconstruction if plus_config else None
        image_frame = recon.image_frame if recon else frame_names.IMAGE_FRAME
        reference_frame = recon.reference_frame if recon else "Reference"
        seq = read_sequence(path, image_frame=image_frame)
        return from_sequence(seq, plus_config.transforms if plus_config else {}, image_frame, reference_frame)
    raise InputError(f"{path}: unknown input kind {path.suffix!r}; pass a scan.h5 or a PLUS sequence "
                     f"(.igs.mha, .mha, .seq.nrrd)")


def _from_scan(path: Path) -> TrackedFrames:
    scan = read_scan(path)
    frames = scan.frames
    n = scan.n_frames  # read_scan has checked that every frame field has n rows
    probe_T_image = np.asarray(scan.probe_T_image, float)
    if not np.isfinite(probe_T_image).all() or abs(np.linalg.det(probe_T_image[:3, :3])) < 1e-30:
        raise InputError(f"{path}: /calibration/probe_T_image is not an invertible finite matrix; recalibrate")
    ok = np.ones(n, bool)
    if "pose_valid" in frames:
        ok &= frames["pose_valid"].astype(bool)
    confidence = frames.get("confidence")
    if confidence is not None and confidence.shape != frames["image"].shape:
        raise InputError(f"{path}: /frames/confidence shape {confidence.shape} differs from /frames/image "
                         f"{frames['image'].shape}")
    return TrackedFrames(images=frames["image"], base_T_pixel=frames["base_T_probe"] @ probe_T_image, frame_ok=ok,
                         source=path, base_frame="base", confidence=confidence)


def from_sequence(seq: PlusSequence, static: dict[str, np.ndarray], image_frame: str = frame_names.IMAGE_FRAME,
                  reference_frame: str = "Reference") -> TrackedFrames:
    """ImageToReference per frame through the sequence's and the config's transforms (PLUS's rule)."""
    check_tracking(seq, image_frame)
    ref_T_image, ok = transform_graph.compose(image_frame, reference_frame, seq.transforms, seq.transform_ok,
                                              static, seq.n_frames)
    scale = np.diag([seq.image_spacing[0], seq.image_spacing[1], 1.0, 1.0])
    return TrackedFrames(images=seq.images, base_T_pixel=ref_T_image @ scale, frame_ok=ok & seq.image_ok,
                         source=seq.path, base_frame=reference_frame)


def check_tracking(seq: PlusSequence, image_frame: str) -> None:
    """Every valid tracker transform (one not involving the image frame) must be rigid; names the frame."""
    for name, mats in seq.transforms.items():
        if image_frame in frame_names.split_name(name):
            continue
        ok = seq.transform_ok[name]
        for i in np.flatnonzero(ok):
            try:
                se3.check_rigid(mats[i], f"{seq.path}: frame {i} {name}Transform", atol=PLUS_RIGID_ATOL)
            except se3.TransformError as exc:
                raise InputError(f"{exc} (set its TransformStatus to INVALID to skip the frame)") from exc


def orthonormalize(T: np.ndarray) -> np.ndarray:
    """Nearest rigid transforms (rotation by SVD) of nearly rigid (..., 4, 4) matrices."""
    T = np.array(T, float)
    u, _, vt = np.linalg.svd(T[..., :3, :3])
    d = np.sign(np.linalg.det(u @ vt))
    u[..., :, 2] *= d[..., None]
    T[..., :3, :3] = u @ vt
    T[..., 3, :] = (0.0, 0.0, 0.0, 1.0)
    return T
