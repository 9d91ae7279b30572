"""``scan.h5`` (schema ``rbus.scan/1``): tracked ultrasound frames, the control log and simulation truth.

Layout::

    /frames/image         (N, H, W) uint8     required
    /frames/base_T_probe  (N, 4, 4) float64   required: the measured (tracked) probe pose
    /frames/time          (N,) float64 s      required
    /frames/<field>       (N, ...)            optional per-frame fields (confidence, base_T_ref, ...)
    /control/<field>      (M, ...)            control-rate log (time, q, dq, tau, energy, ...)
    /calibration/probe_T_image (4, 4)         pixel (column, row, 0, 1) -> probe metres; attr pixel_spacing_m
    /ground_truth/<name>                      simulation truth; only evaluation reads it (static, or
                                              per frame when declared as a frame field "ground_truth/<name>")
    /rows_written (2,) int64  frames and control rows completely written (a killed writer leaves the rest
                              of the chunks allocated ahead beyond these: zeros, or a row half written)
    @n_frames, @n_control     the same, set when the writer closes; @complete  True once it closed normally

:class:`ScanWriter` appends in SWMR mode. The chunks of the next :data:`FRAME_BLOCK` frames (and
:data:`CONTROL_BLOCK_ROWS` control rows) are allocated ahead through HDF5 and the file flushed, so its
metadata (chunk index, extents) already holds them; each row is then stored straight into its chunk
through a memory map of the file, and /rows_written rewritten in place after it (one ``os.pwrite``). A
process killed after :meth:`ScanWriter.append_frame` returned leaves that frame and every control row
appended before it in the file (the kernel's page cache holds what the memory map stored; only a crash
of the machine itself could lose it, as it could a flushed HDF5 write); :func:`read_scan` reads only the
rows counted as written. A concurrent SWMR reader that refreshes its datasets (or opens the file anew)
sees each frame as soon as it is counted.
"""

from __future__ import annotations

import json
import mmap
import os
from dataclasses import dataclass, field
from pathlib import Path

import h5py
import numpy as np

from pipeline import se3, store

KIND, VERSION = "scan", 1
REQUIRED_FRAME_FIELDS = ("image", "base_T_probe", "time")
# Chunks hold up to this many bytes (at most 256 rows), and at least a block of rows (FRAME_BLOCK frames,
# CONTROL_BLOCK_ROWS control rows), so that a block's allocation adds about one chunk per field: each new
# chunk costs an H5Dwrite_chunk and an H5Dget_chunk_info_by_coord, which walks the dataset's chunks (0.1 us
# each: 110 us with 1000). Images and confidence maps are stored raw: gzip level 1 made a 145 x 100 image
# 7.9 kB instead of 14.5 kB for 0.15 ms per frame, and the raw float32 confidence maps (58 kB per frame) are
# most of the file anyway.
CHUNK_BYTES = 1 << 12
# Chunks are allocated (and the file flushed) for this many frames at a time, and for control rows in
# blocks of this many (1 s at the 200 Hz control rate). On close the extents are cut to the rows written;
# the last chunk of each field keeps its full size (up to FRAME_BLOCK - 1 unused frames: 1.1 MB with
# 145 x 100 images and confidence maps).
FRAME_BLOCK = 16
CONTROL_BLOCK_ROWS = 200


@dataclass(frozen=True, eq=False)
class Scan:
    """A scan read back: per-frame and control-rate arrays keyed by field name."""

    path: Path
    frames: dict[str, np.ndarray]
    control: dict[str, np.ndarray]
    probe_T_image: np.ndarray
    pixel_spacing_m: np.ndarray
    attrs: dict
    complete: bool
    ground_truth: dict[str, np.ndarray] = field(default_factory=dict)

    @property
    def n_frames(self) -> int:
        return len(self.frames["time"])

    @property
    def images(self) -> np.ndarray:
        return self.frames["image"]

    @property
    def base_T_probe(self) -> np.ndarray:
        return self.frames["base_T_probe"]


class _Rows:
    """One dataset (unfiltered: rows are stored as their bytes) written row by row in place in the file.

    Its chunks are allocated ahead, many rows at a time (:meth:`allocate`: the extent grown and each new
    chunk written once as zeros with H5Dwrite_chunk, which gives it its place in the file and in the chunk
    index; chunks never move after); :meth:`attach` hands over views of those chunks in a memory map of the
    file, and :meth:`put` stores rows straight into them: no HDF5 call, metadata change or flush per row. The
    chunk cache is never used (H5Dwrite_chunk bypasses it), so HDF5 holds no copy of a chunk that it could
    write back over the rows stored; :meth:`trim`'s fill of the last chunk's unused rows reads the chunk
    through the file, i.e. the page cache the map writes into.
    """

    def __init__(self, dataset: h5py.Dataset):
        self.dataset = dataset
        self.row_shape = dataset.shape[1:]
        self.dtype = dataset.dtype
        self.allocated = 0
        self._chunk_shape = dataset.chunks
        self._zeros = np.zeros(self._chunk_shape, self.dtype)
        self.chunk_bytes = self._zeros.nbytes
        self._chunk_rows = self._chunk_shape[0]
        self._origin = (0,) * len(self.row_shape)
        self._chunks: dict[int, np.ndarray] = {}   # chunk number -> its rows in the memory map

    def allocate(self, rows: int) -> list[tuple[int, int]]:
        """Grow to whole chunks holding at least ``rows`` rows; returns the new chunks' (chunk number, file
        offset in bytes)."""
        size = self._chunk_rows
        if rows <= self.allocated:
            return []
        end = -(-rows // size) * size
        ds = self.dataset.id
        ds.set_extent((end, *self.row_shape))
        new = []
        for row in range(self.allocated, end, size):
            ds.write_direct_chunk((row, *self._origin), self._zeros)
            new.append((row // size, ds.get_chunk_info_by_coord((row, *self._origin)).byte_offset))
        self.allocated = end
        return new

    def attach(self, number: int, chunk: np.ndarray, done_rows: int) -> None:
        """Write chunk ``number`` through ``chunk`` (a writable view of it, flat); the views of chunks wholly
        below ``done_rows`` (rows never written again) are let go."""
        for old in [n for n in self._chunks if (n + 1) * self._chunk_rows <= done_rows]:
            del self._chunks[old]
        self._chunks[number] = chunk.reshape(self._chunk_shape)

    def put(self, row: int, value) -> None:
        """Store row ``row`` (allocated): ``value`` shaped ``row_shape`` (or reshapable to it), cast to the
        dataset's dtype."""
        # a Python number is a scalar row (np.shape of one converts it to an array: 1.4 us)
        if (() if isinstance(value, (int, float)) else np.shape(value)) != self.row_shape:
            value = np.reshape(value, self.row_shape)
        self._chunks[row // self._chunk_rows][row % self._chunk_rows] = value

    def put_rows(self, row: int, values: np.ndarray) -> None:
        """Store rows ``values`` (k, *row_shape) from row ``row`` on (allocated), cast to the dataset's dtype."""
        size, k, done = self._chunk_rows, len(values), 0
        while done < k:
            number, at = divmod(row + done, size)
            n = min(size - at, k - done)
            self._chunks[number][at:at + n] = values[done:done + n]
            done += n

    def release(self) -> None:
        """Let go of the memory-map views (before the file is trimmed and closed)."""
        self._chunks.clear()

    def trim(self, rows: int) -> None:
        """Cut the extent to ``rows`` rows."""
        if self.allocated != rows:
            self.dataset.id.set_extent((rows, *self.row_shape))
            self.allocated = rows


def check_replaceable(path: str | Path, overwrite: bool) -> None:
    """Refuse (StoreError) to replace a finished scan at ``path`` unless ``overwrite``."""
    path = Path(path)
    if path.exists() and not overwrite and _is_complete(path):
        raise store.StoreError(f"{path} holds a finished scan; pass --force (overwrite=True) to replace it")


class ScanWriter:
    """Append frames and control rows to a new ``scan.h5``.

    Parameters
    ----------
    path : the file to create; an existing *complete* scan is refused unless ``overwrite``.
    image_shape : (H, W) of every frame.
    probe_T_image : (4, 4) pixel-to-probe calibration; ``pixel_spacing_m`` its (lateral, axial) spacing.
    frame_fields : extra per-frame fields, name -> (shape of one frame's value, dtype); a name
        ``"ground_truth/<name>"`` is stored as per-frame truth under /ground_truth.
    control_fields : control-rate fields, name -> (shape of one row, dtype).
    attrs : metadata stored as root attributes (strings, numbers) or JSON (dicts/lists).
    ground_truth : static simulation truth, name -> array (e.g. ``base_T_phantom``).

    Every frame is in the file and counted before :meth:`append_frame` returns, with the control rows
    appended before it.
    """

    def __init__(self, path: str | Path, image_shape: tuple[int, int], probe_T_image: np.ndarray,
                 pixel_spacing_m: tuple[float, float], frame_fields: dict | None = None,
                 control_fields: dict | None = None, attrs: dict | None = None,
                 ground_truth: dict | None = None, overwrite: bool = False):
        self.path = Path(path)
        check_replaceable(self.path, overwrite)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._f = h5py.File(self.path, "w", libver="latest")
        f = self._f
        f.attrs["schema"] = store.schema_name(KIND, VERSION)
        f.attrs["complete"] = False
        f.attrs["n_frames"] = 0
        f.attrs["n_control"] = 0
        for key, value in (attrs or {}).items():
            f.attrs[key] = json.dumps(value) if isinstance(value, (dict, list, tuple)) else value
        cal = f.create_group("calibration")
        cal["probe_T_image"] = np.asarray(probe_T_image, float)
        cal.attrs["pixel_spacing_m"] = np.asarray(pixel_spacing_m, float)
        specs = {"image": (tuple(image_shape), np.uint8), "base_T_probe": ((4, 4), np.float64),
                 "time": ((), np.float64), **(frame_fields or {})}
        self._frame_names = tuple(specs)
        self._control_names = tuple(control_fields or {})
        self._declared = {"frames": frozenset(self._frame_names), "control": frozenset(self._control_names)}
        truth = f.create_group("ground_truth")
        for name, value in (ground_truth or {}).items():
            truth[name] = np.asarray(value)
        self._datasets: dict[tuple[str, str], _Rows] = {}
        for group, fields in (("frames", specs), ("control", control_fields or {})):
            g = f.require_group(group)
            for name, (shape, dtype) in fields.items():
                shape = tuple(shape)
                row_bytes = max(1, int(np.prod(shape)) * np.dtype(dtype).itemsize)
                block_rows = FRAME_BLOCK if group == "frames" else CONTROL_BLOCK_ROWS
                chunk_rows = max(block_rows, min(256, CHUNK_BYTES // row_bytes))
                where = f if name.startswith("ground_truth/") else g
                dataset = where.create_dataset(name, shape=(0, *shape), maxshape=(None, *shape), dtype=dtype,
                                               chunks=(chunk_rows, *shape))
                self._datasets[group, name] = _Rows(dataset)
        self._frame_rows = tuple(self._datasets["frames", name] for name in self._frame_names)
        self._control_rows = tuple(self._datasets["control", name] for name in self._control_names)
        self._n_frames = self._frames_allocated = 0
        self._n_control = self._control_allocated = 0
        # one chunk, allocated here and then rewritten in place (os.pwrite), so a reader sees each count
        rows_written = f.create_dataset("rows_written", shape=(2,), dtype=np.int64, chunks=(2,))
        rows_written.id.write_direct_chunk((0,), np.zeros(2, np.int64))
        self._rows_written_offset = rows_written.id.get_chunk_info_by_coord((0,)).byte_offset
        f.swmr_mode = True
        self._fd = os.open(self.path, os.O_RDWR)

    def append_frame(self, values: dict[str, np.ndarray]) -> None:
        """Append one frame; every declared frame field must be given. In the file (and counted) before
        returning."""
        self._check("frames", values, self._n_frames)
        row = self._n_frames
        if row == self._frames_allocated:
            self._frames_allocated = row + FRAME_BLOCK
            self._allocate(self._frame_rows, self._frames_allocated, row)
        for name, rows in zip(self._frame_names, self._frame_rows):
            rows.put(row, values[name])
        self._n_frames += 1
        self._set_rows_written()

    def append_control(self, values: dict[str, np.ndarray]) -> None:
        """Append one control-rate row (counted with the next frame)."""
        self._check("control", values, self._n_control)
        self.append_control_rows({name: np.asarray(values[name])[None] for name in self._control_names})

    def append_control_rows(self, rows: dict[str, np.ndarray]) -> None:
        """Append a block of control-rate rows at once, each field (k, ...) (one copy per field, so a
        200 Hz log costs little); counted in /rows_written with the next frame."""
        self._check("control", rows, self._n_control)
        k = len(rows[self._control_names[0]]) if self._control_names else 0
        if k == 0:
            return
        row = self._n_control
        if row + k > self._control_allocated:
            self._control_allocated = -(-(row + k) // CONTROL_BLOCK_ROWS) * CONTROL_BLOCK_ROWS
            self._allocate(self._control_rows, self._control_allocated, row)
        for name, column in zip(self._control_names, self._control_rows):
            values = rows[name]
            if not (isinstance(values, np.ndarray) and values.shape == (k, *column.row_shape)):
                values = np.reshape(values, (k, *column.row_shape))
            column.put_rows(row, values)
        self._n_control += k

    def _allocate(self, columns: tuple[_Rows, ...], rows: int, done_rows: int) -> None:
        """Allocate ``columns``' chunks for ``rows`` rows, flush (the chunk index and extents are then in the
        file) and map the new chunks; rows below ``done_rows`` are never written again."""
        new = [(column, number, offset) for column in columns for number, offset in column.allocate(rows)]
        if not new:
            return
        self._f.flush()
        start = min(offset for _, _, offset in new) // mmap.ALLOCATIONGRANULARITY * mmap.ALLOCATIONGRANULARITY
        end = max(offset + column.chunk_bytes for column, _, offset in new)
        mapped = mmap.mmap(self._fd, end - start, offset=start)
        for column, number, offset in new:
            column.attach(number, np.frombuffer(mapped, column.dtype, column.chunk_bytes // column.dtype.itemsize,
                                                offset - start), done_rows)

    def _check(self, group: str, values: dict, row: int) -> None:
        names = self._declared[group]
        if values.keys() != names:
            missing = names - set(values)
            extra = set(values) - names
            raise ValueError(f"{self.path}: {group} row {row}: missing fields {sorted(missing)}, "
                             f"undeclared fields {sorted(extra)}")

    def _set_rows_written(self) -> None:
        """Count the frames and control rows in the file so far in /rows_written (after they are stored)."""
        counts = np.array([self._n_frames, self._n_control], np.int64)
        os.pwrite(self._fd, counts.tobytes(), self._rows_written_offset)

    def set_attrs(self, values: dict) -> None:
        """Set root attributes (e.g. why the scan stopped) while writing."""
        for key, value in values.items():
            self._f.attrs[key] = json.dumps(value) if isinstance(value, (dict, list, tuple)) else value

    def close(self, complete: bool = True) -> None:
        """Close the file; ``complete`` marks the scan finished (a crash leaves it False)."""
        if self._f.id.valid:
            for rows in self._datasets.values():
                rows.release()
            for rows in self._frame_rows:
                rows.trim(self._n_frames)
            for rows in self._control_rows:
                rows.trim(self._n_control)
            self._f.flush()
            self._set_rows_written()
            self._f.attrs.update(n_frames=self._n_frames, n_control=self._n_control, complete=bool(complete))
            self._f.close()
            os.close(self._fd)

    def __enter__(self) -> "ScanWriter":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        self.close(complete=exc_type is None)


def _counted_rows(path: Path, group: h5py.Group, count: int, rows: str) -> dict[str, np.ndarray]:
    """The first ``count`` rows of each dataset of ``group``; a dataset with fewer is a StoreError."""
    out = {}
    for name, ds in group.items():
        if len(ds) < count:
            raise store.StoreError(f"{path}: {ds.name} has {len(ds)} rows but the scan has {count} {rows}")
        out[name] = ds[:count]
    return out


def _is_complete(path: Path) -> bool:
    try:
        with h5py.File(path, "r") as f:
            return bool(f.attrs.get("complete", False))
    except OSError:
        return False


def read_scan(path: str | Path, require_complete: bool = False, with_ground_truth: bool = False) -> Scan:
    """Read a scan; only fully written rows are returned, so an interrupted scan reads back cleanly.

    Raises StoreError when a required field is missing, counts disagree, or a pose is not rigid.
    """
    path = Path(path)
    with store.open_h5(path, KIND, VERSION, swmr=True) as f:
        complete = bool(f.attrs.get("complete", False))
        if require_complete and not complete:
            raise store.StoreError(f"{path} is an unfinished scan (the writer was interrupted); rerun "
                                   f"`rbus scan` or pass an interrupted scan explicitly")
        for name in REQUIRED_FRAME_FIELDS:
            if f"frames/{name}" not in f:
                raise store.StoreError(f"{path}: missing frame field /frames/{name}")
        if "rows_written" in f:
            counts = np.asarray(f["rows_written"][()])
            if counts.shape != (2,) or counts.dtype.kind not in "iu":
                raise store.StoreError(f"{path}: /rows_written must be two integer counts (frames, control rows), "
                                       f"got {counts.dtype} {counts.shape}; the file is damaged")
            n, m = (int(count) for count in counts)
        else:   # written before /rows_written existed: the attributes were the counts
            n, m = int(f.attrs.get("n_frames", len(f["frames/time"]))), int(f.attrs.get("n_control", 0))
        if n < 0 or m < 0:   # a negative count would slice rows off the end ([:-3]) instead of failing
            raise store.StoreError(f"{path}: the row counts ({n} frames, {m} control rows) are negative; "
                                   f"the file is damaged")
        frames = _counted_rows(path, f["frames"], n, "frames")
        control = _counted_rows(path, f["control"], m, "control rows") if "control" in f else {}
        if n == 0:
            raise store.StoreError(f"{path} holds no frames; the scan stopped before its first image")
        try:
            se3.check_rigid(frames["base_T_probe"], f"{path}:/frames/base_T_probe")
        except se3.TransformError as exc:
            raise store.StoreError(str(exc)) from exc
        probe_T_image = store.dataset(f, "calibration/probe_T_image", (4, 4))
        spacing = np.asarray(f["calibration"].attrs.get("pixel_spacing_m", [np.nan, np.nan]), float)
        attrs = {k: (v.decode() if isinstance(v, bytes) else v) for k, v in f.attrs.items()}
        truth = {}
        if with_ground_truth and "ground_truth" in f:
            for name, ds in f["ground_truth"].items():
                per_frame = ds.maxshape and ds.maxshape[0] is None
                truth[name] = ds[:n] if per_frame else ds[()]
    return Scan(path=path, frames=frames, control=control, probe_T_image=probe_T_image,
                pixel_spacing_m=spacing, attrs=attrs, complete=complete, ground_truth=truth)
