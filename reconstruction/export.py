"""Volume files for 3D Slicer and PLUS: MetaImage (``.mha``) and NRRD (``.nrrd``), millimetres at the writer.

:func:`export_volume` writes a :class:`pipeline.store.volume.Volume`; :func:`read_volume_image` reads such a
file (or a PLUS reference volume) back as (data (Z, Y, X), spacing_m, origin_m).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from pipeline.errors import InputError
from pipeline.store.volume import Volume
from reconstruction import metaimage
from reconstruction.nrrd_file import write_nrrd

DTYPES = {"float32": np.float32, "uint8": np.uint8}


def _cast(data: np.ndarray, dtype: str) -> np.ndarray:
    if dtype not in DTYPES:
        raise InputError(f"export type {dtype!r} is not supported; use one of {', '.join(DTYPES)}")
    if dtype == "uint8":
        return np.clip(np.floor(data + 0.5), 0, 255).astype(np.uint8)
    return data.astype(np.float32)


def export_volume(path: str | Path, volume: Volume, dtype: str = "float32") -> Path:
    """Write ``volume.data`` to ``path`` (.mha or .nrrd) with spacing and origin in mm."""
    path = Path(path)
    data = _cast(np.asarray(volume.data), dtype)
    spacing_mm = np.asarray(volume.spacing_m) * 1e3
    origin_mm = np.asarray(volume.origin_m) * 1e3
    direction = np.asarray(volume.direction, float)
    suffix = path.suffix.lower()
    if suffix in (".mha", ".mhd"):
        header = {"AnatomicalOrientation": "RAI", "CenterOfRotation": "0 0 0",
                  "ElementSpacing": " ".join(repr(float(v)) for v in spacing_mm),
                  "Offset": " ".join(repr(float(v)) for v in origin_mm),
                  "TransformMatrix": " ".join(repr(float(v)) for v in direction.T.ravel()),
                  "ElementNumberOfChannels": "1"}
        return metaimage.write_metaimage(path.with_suffix(".mha") if suffix == ".mhd" else path, data, header)
    if suffix == ".nrrd":
        header = {"type": str(data.dtype), "dimension": 3, "space": "left-posterior-superior",
                  "sizes": list(reversed(data.shape)), "kinds": ["domain"] * 3,
                  "space directions": (direction * spacing_mm[None, :]).T.tolist(),
                  "space origin": origin_mm.tolist(), "encoding": "gzip"}
        return write_nrrd(path, data, header)
    raise InputError(f"{path}: unknown volume format {suffix!r}; use .mha or .nrrd")


def read_volume_image(path: str | Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Read a .mha or .nrrd volume: (data (Z, Y, X), spacing_m (3,), origin_m (3,))."""
    path = Path(path)
    if path.suffix.lower() == ".nrrd":
        import nrrd
        data, header = nrrd.read(str(path), index_order="C")
        dirs = np.asarray(header["space directions"], float)
        return data, np.linalg.norm(dirs, axis=1) * 1e-3, np.asarray(header["space origin"], float) * 1e-3
    header, data = metaimage.read_metaimage(path)
    if data.ndim != 3:
        raise InputError(f"{path}: expected a 3D volume, got an array of shape {data.shape}")
    spacing = np.array([float(v) for v in header.get("ElementSpacing", "1 1 1").split()]) * 1e-3
    origin = np.array([float(v) for v in header.get("Offset", header.get("Origin", "0 0 0")).split()]) * 1e-3
    return data, spacing, origin
