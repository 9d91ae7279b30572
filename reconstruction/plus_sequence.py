"""PLUS tracked-image sequences: ``.igs.mha`` / ``.mha`` (MetaImage, optionally zlib) and ``.seq.nrrd``.

A sequence holds N frames of one size and, per frame, fields ``Seq_FrameNNNN_<Name>``: transforms
``<From>To<To>Transform`` (16 row-major values, millimetres), their ``...TransformStatus`` (OK or not),
``Timestamp`` (s) and ``ImageStatus``. :func:`read_sequence` converts transforms to metres (the image frame
stays in pixels, see :mod:`reconstruction.frame_names`) and images to the PLUS standard orientation MF
(columns from the marked side, rows from the transducer into the far field); :func:`write_sequence` writes
files PLUS and 3D Slicer read.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pipeline.errors import InputError
from reconstruction import frame_names, metaimage
from reconstruction.nrrd_file import write_nrrd

_FRAME_FIELD = re.compile(r"^Seq_Frame(\d+)_(.+)$")
NRRD_ORIENTATION = "ultrasound image orientation"  # PLUS's key in .nrrd; .mha uses UltrasoundImageOrientation


class SequenceError(InputError):
    """A PLUS sequence is malformed; the message names the file, the frame and the field."""


@dataclass(frozen=True, eq=False)
class PlusSequence:
    """Tracked frames as read from (or to be written to) a PLUS sequence file.

    images : (N, H, W) pixels in MF orientation (row 0 nearest the transducer).
    transforms : ``"ProbeToTracker"`` -> (N, 4, 4) ``tracker_T_probe`` in metres (image frame in pixels).
    transform_ok : same keys -> (N,) bool, the TransformStatus (True when OK or absent).
    timestamps : (N,) seconds; image_ok : (N,) bool, the ImageStatus.
    image_spacing : (2,) ElementSpacing of the frames (image-frame units per pixel; PLUS uses 1).
    fields : other per-frame fields, name -> list of N strings ('' where a frame lacks it).
    """

    images: np.ndarray
    transforms: dict[str, np.ndarray]
    transform_ok: dict[str, np.ndarray]
    timestamps: np.ndarray
    image_ok: np.ndarray
    image_spacing: np.ndarray = field(default_factory=lambda: np.ones(2))
    fields: dict[str, list[str]] = field(default_factory=dict)
    path: Path | None = None

    @property
    def n_frames(self) -> int:
        return len(self.images)


def read_sequence(path: str | Path, image_frame: str = frame_names.IMAGE_FRAME) -> PlusSequence:
    """Read a PLUS sequence (``.mha``, ``.igs.mha``, ``.mhd``, ``.seq.nrrd``, ``.nrrd``).

    ``image_frame`` names the frame whose coordinates are pixels (kept unscaled by the mm -> m conversion).
    Raises SequenceError naming the frame and field when a field is missing or malformed.
    """
    path = Path(path)
    if not path.is_file():
        raise SequenceError(f"{path} does not exist; pass a PLUS sequence (.igs.mha, .mha, .seq.nrrd)")
    if path.suffix.lower() in (".nrrd", ".nhdr"):
        header, images, spacing = _read_nrrd(path)
    else:
        header, data = metaimage.read_metaimage(path)
        images = data if data.ndim == 3 else data[None] if data.ndim == 2 else None
        if images is None:
            raise SequenceError(f"{path}: a sequence holds 2D frames (NDims 2 or 3), got an array of shape "
                                f"{data.shape}")
        spacing = np.array([float(v) for v in header.get("ElementSpacing", "1 1 1").split()[:2]])
    orientation = header.get("UltrasoundImageOrientation", header.get(NRRD_ORIENTATION, "MF")).upper()
    if orientation[:1] == "U":
        images = images[:, :, ::-1]
    if orientation[1:2] == "N":
        images = images[:, ::-1, :]
    return _parse_frames(path, header, np.ascontiguousarray(images), spacing, image_frame)


def _read_nrrd(path: Path) -> tuple[dict, np.ndarray, np.ndarray]:
    import nrrd
    try:
        data, header = nrrd.read(str(path), index_order="C")
    except (nrrd.NRRDError, OSError, ValueError) as exc:
        raise SequenceError(f"{path}: not a readable NRRD file ({exc}); it may be truncated") from exc
    kinds = [str(k) for k in header.get("kinds", [])]
    kinds_c = list(reversed(kinds))  # C order: the list (frame) axis comes first
    if "list" in kinds_c:
        axis = kinds_c.index("list")
        data = np.moveaxis(data, axis, 0)
    elif data.ndim == 2:
        data = data[None]
    data = data.reshape((data.shape[0],) + tuple(n for n in data.shape[1:] if n != 1))
    if data.ndim != 3:
        raise SequenceError(f"{path}: expected 2D frames along a 'list' axis, got an array of shape {data.shape}")
    spacing = np.ones(2)
    if "space directions" in header:
        dirs = [d for d in header["space directions"] if d is not None and np.all(np.isfinite(d))]
        if len(dirs) >= 2:
            spacing = np.array([np.linalg.norm(dirs[0]), np.linalg.norm(dirs[1])])
    text = {k: (" ".join(map(str, v)) if isinstance(v, (list, tuple)) else str(v)) for k, v in header.items()}
    return text, data, spacing


def _parse_frames(path: Path, header: dict, images: np.ndarray, spacing: np.ndarray,
                  image_frame: str) -> PlusSequence:
    n = len(images)
    per_frame: dict[str, dict[int, str]] = {}
    for key, value in header.items():
        m = _FRAME_FIELD.match(key)
        if m:
            index = int(m.group(1))
            if index >= n:
                raise SequenceError(f"{path}: field {key} refers to frame {index} but the file holds {n} frames "
                                    f"(DimSize); the header and the pixel data disagree")
            per_frame.setdefault(m.group(2), {})[index] = str(value).strip()
    if n == 0:
        raise SequenceError(f"{path} holds no frames")
    transforms, transform_ok = {}, {}
    for name in sorted(k for k in per_frame if k.endswith("Transform")):
        values = per_frame[name]
        source, target = frame_names.split_name(name)
        statuses = per_frame.get(name + "Status", {})
        mats = np.empty((n, 4, 4))
        ok = np.ones(n, bool)
        for i in range(n):
            if i not in values:
                raise SequenceError(f"{path}: frame {i} lacks the field Seq_Frame{i:04d}_{name} that other frames "
                                    f"have; every frame needs every transform (mark it INVALID instead)")
            try:
                numbers = [float(v) for v in values[i].split()]
            except ValueError as exc:
                raise SequenceError(f"{path}: frame {i} field {name} is not 16 numbers: {values[i][:60]!r}") from exc
            if len(numbers) != 16:
                raise SequenceError(f"{path}: frame {i} field {name} has {len(numbers)} values, expected 16 "
                                    f"(a row-major 4x4 matrix in mm)")
            mats[i] = np.reshape(numbers, (4, 4))
            status = statuses.get(i, "OK").upper()
            ok[i] = status == "OK"
            if ok[i] and not np.isfinite(mats[i]).all():
                raise SequenceError(f"{path}: frame {i} field {name} contains NaN or inf but its status is OK; "
                                    f"mark the frame's transform INVALID or fix the value")
        name = name[:-len("Transform")]
        transforms[name] = frame_names.mm_to_m(mats, source, target, image_frame)
        transform_ok[name] = ok
    stamps = per_frame.get("Timestamp", {})
    missing = [i for i in range(n) if i not in stamps]
    if missing:
        raise SequenceError(f"{path}: frame {missing[0]} lacks the field Seq_Frame{missing[0]:04d}_Timestamp "
                            f"({len(missing)} of {n} frames lack it)")
    try:
        timestamps = np.array([float(stamps[i]) for i in range(n)])
    except ValueError as exc:
        raise SequenceError(f"{path}: a Timestamp is not a number ({exc})") from exc
    image_status = per_frame.get("ImageStatus", {})
    image_ok = np.array([image_status.get(i, "OK").upper() == "OK" for i in range(n)])
    used = {k for k in per_frame if k.endswith("Transform") or k.endswith("TransformStatus")}
    used |= {"Timestamp", "ImageStatus"}
    other = {k: [v.get(i, "") for i in range(n)] for k, v in per_frame.items() if k not in used}
    return PlusSequence(images=images, transforms=transforms, transform_ok=transform_ok, timestamps=timestamps,
                        image_ok=image_ok, image_spacing=spacing, fields=other, path=path)


def _number(v: float) -> str:
    return repr(float(v))


def frame_header(seq: PlusSequence, image_frame: str = frame_names.IMAGE_FRAME) -> dict[str, str]:
    """The ``Seq_FrameNNNN_*`` fields of ``seq`` (transforms in mm), in PLUS's order."""
    out = {}
    mm = {}
    for name, mats in seq.transforms.items():
        source, target = frame_names.split_name(name)
        mm[name] = frame_names.m_to_mm(mats, source, target, image_frame)
    for i in range(seq.n_frames):
        prefix = f"Seq_Frame{i:04d}_"
        for name in seq.transforms:
            out[prefix + name + "Transform"] = " ".join(_number(v) for v in mm[name][i].ravel())
            out[prefix + name + "TransformStatus"] = "OK" if seq.transform_ok[name][i] else "INVALID"
        for key, values in seq.fields.items():
            if values[i]:
                out[prefix + key] = values[i]
        out[prefix + "Timestamp"] = _number(seq.timestamps[i])
        out[prefix + "ImageStatus"] = "OK" if seq.image_ok[i] else "INVALID"
    return out


def write_sequence(path: str | Path, seq: PlusSequence, compress: bool = True,
                   image_frame: str = frame_names.IMAGE_FRAME) -> Path:
    """Write ``seq`` as ``.igs.mha``/``.mha`` (MetaImage) or ``.seq.nrrd`` (NRRD), transforms in mm."""
    path = Path(path)
    if path.suffix.lower() not in (".mha", ".nrrd"):
        raise SequenceError(f"{path}: unknown sequence format {path.suffix or '(no suffix)'!r}; name the file "
                            f".igs.mha, .mha (MetaImage) or .seq.nrrd (NRRD), which PLUS and 3D Slicer read")
    images = np.ascontiguousarray(seq.images)
    if images.ndim != 3:
        raise SequenceError(f"{path}: frames must be (N, H, W), got shape {images.shape}")
    fields = frame_header(seq, image_frame)
    sx, sy = (float(v) for v in seq.image_spacing)
    if path.suffix.lower() == ".nrrd":
        # PLUS's and Slicer's sequence layout: 3 spatial axes (the third of size 1) and a 'list' axis of frames
        n, h, w = images.shape
        header = {"type": str(images.dtype), "dimension": 4, "space": "left-posterior-superior",
                  "sizes": [w, h, 1, n], "kinds": ["domain", "domain", "domain", "list"],
                  "space directions": [[sx, 0.0, 0.0], [0.0, sy, 0.0], [0.0, 0.0, 1.0], [np.nan] * 3],
                  "space origin": [0.0, 0.0, 0.0], "encoding": "gzip" if compress else "raw",
                  NRRD_ORIENTATION: "MF", "ultrasound image type": "BRIGHTNESS", **fields}
        return write_nrrd(path, images[:, None], header)
    header = {"AnatomicalOrientation": "RAI", "CenterOfRotation": "0 0 0", "Kinds": "domain domain list",
              "ElementSpacing": f"{sx!r} {sy!r} 1", "Offset": "0 0 0", "TransformMatrix": "1 0 0 0 1 0 0 0 1",
              "UltrasoundImageOrientation": "MFA", **fields}
    return metaimage.write_metaimage(path, images, header, compress=compress)
