"""MetaImage (``.mha`` / ``.mhd``) files: an ASCII header of ``Key = Value`` lines, then raw or zlib data.

This is the container of PLUS sequences (``.igs.mha``) and of the volumes PLUS and 3D Slicer exchange.
:func:`read_metaimage` returns the header (in file order) and the pixel array with the axes reversed to
C order (a file with ``DimSize = X Y Z`` gives an array of shape (Z, Y, X)).
"""

from __future__ import annotations

import zlib
from pathlib import Path

import numpy as np

from pipeline.errors import InputError

ELEMENT_TYPES = {
    "MET_UCHAR": np.uint8, "MET_CHAR": np.int8, "MET_USHORT": np.uint16, "MET_SHORT": np.int16,
    "MET_UINT": np.uint32, "MET_INT": np.int32, "MET_FLOAT": np.float32, "MET_DOUBLE": np.float64,
}
TYPE_NAMES = {np.dtype(v): k for k, v in ELEMENT_TYPES.items()}


class MetaImageError(InputError):
    """A MetaImage file is malformed or truncated; the message names the file and the field."""


def read_metaimage(path: str | Path) -> tuple[dict[str, str], np.ndarray]:
    """Read a MetaImage file.

    Returns
    -------
    header : dict of the header's keys to their (stripped) string values, in file order.
    data : array of shape reversed(DimSize) (plus a trailing channel axis if ElementNumberOfChannels > 1).
    """
    path = Path(path)
    if not path.is_file():
        raise MetaImageError(f"{path} does not exist; pass an existing .mha/.mhd file")
    raw = path.read_bytes()
    header: dict[str, str] = {}
    pos = 0
    while True:
        end = raw.find(b"\n", pos)
        if end < 0:
            raise MetaImageError(f"{path}: header has no ElementDataFile line; the file is truncated or not "
                                 f"a MetaImage")
        line = raw[pos:end].decode("latin-1").strip()
        pos = end + 1
        if not line:
            continue
        key, sep, value = line.partition("=")
        if not sep:
            raise MetaImageError(f"{path}: header line {line[:60]!r} is not 'Key = Value'")
        header[key.strip()] = value.strip()
        if key.strip() == "ElementDataFile":
            break
    dims = [int(v) for v in _field(header, "DimSize", path).split()]
    if int(_field(header, "NDims", path)) != len(dims):
        raise MetaImageError(f"{path}: NDims = {header['NDims']} but DimSize has {len(dims)} values")
    type_name = _field(header, "ElementType", path)
    if type_name not in ELEMENT_TYPES:
        raise MetaImageError(f"{path}: ElementType {type_name} is not supported; use one of "
                             f"{', '.join(ELEMENT_TYPES)}")
    dtype = np.dtype(ELEMENT_TYPES[type_name])
    if header.get("BinaryDataByteOrderMSB", header.get("ElementByteOrderMSB", "False")).lower() == "true":
        dtype = dtype.newbyteorder(">")
    channels = int(header.get("ElementNumberOfChannels", "1"))
    data_file = header["ElementDataFile"]
    payload = raw[pos:] if data_file == "LOCAL" else _external(path, data_file)
    if header.get("CompressedData", "False").lower() == "true":
        try:
            payload = zlib.decompress(payload)
        except zlib.error as exc:
            raise MetaImageError(f"{path}: zlib data cannot be decompressed ({exc}); the file is truncated "
                                 f"or corrupt") from exc
    shape = tuple(reversed(dims)) + ((channels,) if channels > 1 else ())
    need = int(np.prod(shape)) * dtype.itemsize
    if len(payload) < need:
        raise MetaImageError(f"{path}: pixel data holds {len(payload)} bytes but DimSize {' '.join(map(str, dims))} "
                             f"of {type_name} needs {need}; the file is truncated")
    data = np.frombuffer(payload, dtype=dtype, count=need // dtype.itemsize).reshape(shape)
    return header, data.astype(dtype.newbyteorder("="), copy=True)


def _field(header: dict, key: str, path: Path) -> str:
    if key not in header:
        raise MetaImageError(f"{path}: header lacks the required field {key}")
    return header[key]


def _external(path: Path, name: str) -> bytes:
    target = path.parent / name
    if not target.is_file():
        raise MetaImageError(f"{path}: ElementDataFile {name} does not exist next to the header")
    return target.read_bytes()


def write_metaimage(path: str | Path, data: np.ndarray, header: dict[str, str], compress: bool = True) -> Path:
    """Write ``data`` (C order, e.g. (Z, Y, X)) as a single-file MetaImage.

    ``header`` gives the extra fields (``ElementSpacing``, ``Offset``, ``TransformMatrix``, per-frame
    ``Seq_Frame...`` fields, ...) in order; NDims, DimSize, ElementType and the data fields are set here.
    """
    path = Path(path)
    data = np.ascontiguousarray(data)
    if data.dtype not in TYPE_NAMES:
        raise MetaImageError(f"{path}: cannot write pixel type {data.dtype}; use one of "
                             f"{', '.join(str(np.dtype(t)) for t in ELEMENT_TYPES.values())}")
    payload = data.astype(data.dtype.newbyteorder("<"), copy=False).tobytes()
    if compress:
        payload = zlib.compress(payload, 6)
    fields = {"ObjectType": "Image", "NDims": str(data.ndim),
              "BinaryData": "True", "BinaryDataByteOrderMSB": "False",
              "CompressedData": "True" if compress else "False"}
    if compress:
        fields["CompressedDataSize"] = str(len(payload))
    fields["DimSize"] = " ".join(str(n) for n in reversed(data.shape))
    fields["ElementType"] = TYPE_NAMES[data.dtype]
    fields.update({k: v for k, v in header.items() if k not in fields and k != "ElementDataFile"})
    text = "".join(f"{k} = {v}\n" for k, v in fields.items()) + "ElementDataFile = LOCAL\n"
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".partial")
    tmp.write_bytes(text.encode("latin-1") + payload)
    tmp.replace(path)
    return path
