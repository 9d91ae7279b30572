"""HDF5 files with versioned schemas, shared by every stage.

Each file kind has one module here with one writer and one reader (``plan.py``: ``write_plan`` /
``read_plan``, ...). The root attribute ``schema`` is ``"rbus.<kind>/<version>"``; a reader refuses a
file of another kind or of a newer version with a message that says what to do.

Whole-file writers go through :func:`atomic_h5`: the file appears under its name only once complete,
so an interrupted stage never leaves a half-written output that looks finished.  Files appended to while
running (``scan.h5``) carry ``complete = False`` until their writer closes them.
"""

from __future__ import annotations

import contextlib
import json
import os
from pathlib import Path
from typing import Iterator

import h5py
import numpy as np

from pipeline import se3


class StoreError(ValueError):
    """A file is missing, of the wrong kind or version, or lacks a field; the message names it."""


def schema_name(kind: str, version: int) -> str:
    return f"rbus.{kind}/{version}"


@contextlib.contextmanager
def atomic_h5(path: str | Path, kind: str, version: int) -> Iterator[h5py.File]:
    """Open ``path`` for writing a whole file of ``kind``; it is renamed into place only on success."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f"{path.name}.{os.getpid()}.partial")  # one per writer process
    try:
        with h5py.File(tmp, "w") as f:
            f.attrs["schema"] = schema_name(kind, version)
            yield f
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def open_h5(path: str | Path, kind: str, version: int, mode: str = "r", swmr: bool = False) -> h5py.File:
    """Open an existing file of ``kind`` and check its schema (versions up to ``version`` are read).

    ``swmr=True`` reads a file appended in SWMR mode, also one whose writer was killed (its superblock
    still says "open for write", which a plain open refuses)."""
    path = Path(path)
    if not path.is_file():
        raise StoreError(f"{path} does not exist; run the stage that writes it (rbus {kind}) or pass the right path")
    try:
        f = _open_swmr(path) if swmr and mode == "r" else h5py.File(path, mode)
    except OSError as exc:
        raise StoreError(f"{path} is not a readable HDF5 file ({exc}); it may be truncated: "
                         f"rerun the stage that wrote it") from exc
    found = f.attrs.get("schema")
    if isinstance(found, bytes):
        found = found.decode()
    if found is None:
        f.close()
        raise StoreError(f"{path} has no 'schema' attribute; it was not written by rbus "
                         f"(expected {schema_name(kind, version)})")
    name, _, ver = str(found).partition("/")
    if name != f"rbus.{kind}":
        f.close()
        raise StoreError(f"{path} is a {found} file, not rbus.{kind}; pass the {kind} file here")
    if not ver.isdigit() or int(ver) > version:
        f.close()
        raise StoreError(f"{path} has schema {found}, newer than this rbus reads ({schema_name(kind, version)}); "
                         f"upgrade rbus to read it")
    return f


def _open_swmr(path: Path) -> h5py.File:
    """A plain read when the file allows one; a SWMR read for a file whose SWMR writer is still open or was
    killed (its superblock says "open for write"). A truncated file is refused at once: a SWMR reader
    would keep retrying its metadata reads, waiting for a writer that will never come."""
    try:
        return h5py.File(path, "r")
    except OSError as exc:
        if "truncated" in str(exc):
            raise
    return h5py.File(path, "r", libver="latest", swmr=True)


def dataset(f: h5py.File, name: str, shape_tail: tuple | None = None) -> np.ndarray:
    """Read dataset ``name`` as an array, with a clear error if it is missing or mis-shaped."""
    if name not in f:
        raise StoreError(f"{f.filename}: missing field {name}; the file is incomplete or from another tool")
    data = f[name][()]
    if shape_tail is not None and tuple(np.shape(data)[-len(shape_tail):]) != tuple(shape_tail):
        raise StoreError(f"{f.filename}: field {name} has shape {np.shape(data)}, expected (..., "
                         f"{', '.join(map(str, shape_tail))})")
    return data


def transforms(f: h5py.File, name: str) -> np.ndarray:
    """Read 4x4 transform(s) ``name`` and check they are rigid and finite."""
    T = dataset(f, name, (4, 4))
    try:
        return se3.check_rigid(T, f"{f.filename}:{name}")
    except se3.TransformError as exc:
        raise StoreError(str(exc)) from exc


def json_object(text: str | bytes, where: str, fix: str) -> dict:
    """``text`` parsed as a JSON object; anything else (not JSON, or a list or number) is a StoreError
    naming ``where`` (the file or attribute) and ``fix``."""
    try:
        value = json.loads(text)
    except (TypeError, ValueError) as exc:
        raise StoreError(f"{where} is not valid JSON ({exc}); {fix}") from exc
    if not isinstance(value, dict):
        raise StoreError(f"{where} is not a JSON object (it holds a {type(value).__name__}); {fix}")
    return value


def text_attr(f: h5py.File | h5py.Group, name: str, default: str | None = None) -> str:
    """A string attribute (decoded), or ``default``; missing without default is a StoreError."""
    if name not in f.attrs:
        if default is not None:
            return default
        raise StoreError(f"{f.file.filename}: missing attribute {f.name}@{name}")
    value = f.attrs[name]
    return value.decode() if isinstance(value, bytes) else str(value)
