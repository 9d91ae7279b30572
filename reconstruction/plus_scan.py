"""Between PLUS sequences and ``scan.h5``: the base frame of the scan is the sequence's reference frame.

Import: ``base_T_probe`` = ProbeToReference and ``probe_T_image`` = ImageToProbe (times the image
spacing), both found through the sequence's and the configuration's transforms (PLUS's rule, e.g.
ProbeToReference = inv(ReferenceToTracker) @ ProbeToTracker); tracker rotations, written by PLUS with 6
digits, are re-orthonormalised. Frames whose path has an invalid transform, or whose image status is not
OK, are kept with ``/frames/pose_valid`` = False and an identity pose. Export writes ProbeToReference,
ImageToProbe and ImageToReference per frame, which PLUS and 3D Slicer's volume reconstruction read.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from pipeline.errors import InputError
from pipeline.store.scan import ScanWriter, read_scan
from reconstruction import transform_graph
from reconstruction.plus_sequence import PlusSequence
from reconstruction.tracked_frames import check_tracking, orthonormalize

CALIBRATION_RTOL = 1e-9  # ImageToProbe must be the same in every frame


def sequence_to_scan(seq: PlusSequence, out: str | Path, static: dict[str, np.ndarray] | None = None,
                     image_frame: str = "Image", probe_frame: str = "Probe", reference_frame: str = "Reference",
                     overwrite: bool = False) -> Path:
    """Write ``seq`` as a ``scan.h5`` at ``out``; returns the path."""
    static = static or {}
    check_tracking(seq, image_frame)
    n = seq.n_frames
    ref_T_probe, ok_probe = transform_graph.compose(probe_frame, reference_frame, seq.transforms,
                                                    seq.transform_ok, static, n)
    probe_T_image, ok_image = transform_graph.compose(image_frame, probe_frame, seq.transforms, seq.transform_ok,
                                                      static, n)
    ok = ok_probe & ok_image & seq.image_ok
    if not ok.any():
        raise InputError(f"{seq.path}: no frame has valid {probe_frame}To{reference_frame} and "
                         f"{image_frame}To{probe_frame} transforms and an OK image; nothing to import")
    first = int(np.argmax(ok))
    calibration = probe_T_image[first]
    spread = np.abs(probe_T_image[ok] - calibration).max()
    if spread > CALIBRATION_RTOL * max(1.0, np.abs(calibration).max()):
        raise InputError(f"{seq.path}: {image_frame}To{probe_frame} changes between frames (by {spread:.3g}); "
                         f"scan.h5 holds one calibration, so give it in the config's CoordinateDefinitions")
    calibration = calibration @ np.diag([seq.image_spacing[0], seq.image_spacing[1], 1.0, 1.0])
    spacing = (float(np.linalg.norm(calibration[:3, 0])), float(np.linalg.norm(calibration[:3, 1])))
    base_T_probe = np.where(ok[:, None, None], orthonormalize(np.where(ok[:, None, None], ref_T_probe, np.eye(4))),
                            np.eye(4))
    _, h, w = seq.images.shape
    attrs = {"source": str(seq.path), "base_frame": reference_frame, "probe_frame": probe_frame,
             "imported_from": "PLUS sequence"}
    with ScanWriter(out, (h, w), calibration, spacing, frame_fields={"pose_valid": ((), np.bool_)}, attrs=attrs,
                    overwrite=overwrite) as writer:
        for i in range(n):
            writer.append_frame({"image": seq.images[i], "base_T_probe": base_T_probe[i],
                                 "time": float(seq.timestamps[i]), "pose_valid": bool(ok[i])})
    return Path(out)


def scan_to_sequence(path: str | Path) -> PlusSequence:
    """A ``scan.h5`` as a PLUS sequence (base frame named Reference, metres; writers convert to mm)."""
    scan = read_scan(path)
    n = scan.n_frames
    ok = scan.frames["pose_valid"].astype(bool) if "pose_valid" in scan.frames else np.ones(n, bool)
    probe_T_image = np.broadcast_to(scan.probe_T_image, (n, 4, 4)).copy()
    transforms = {"ProbeToReference": scan.base_T_probe, "ImageToProbe": probe_T_image,
                  "ImageToReference": scan.base_T_probe @ probe_T_image}
    images = scan.images
    if images.dtype != np.uint8:
        raise InputError(f"{path}: /frames/image is {images.dtype}; PLUS sequences here are written as uint8")
    return PlusSequence(images=images, transforms=transforms,
                        transform_ok={"ProbeToReference": ok, "ImageToProbe": np.ones(n, bool), "ImageToReference": ok},
                        timestamps=scan.frames["time"], image_ok=np.ones(n, bool), path=Path(path))
