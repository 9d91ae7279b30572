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
    /rows_written (2,) int64  frames and control rows completely written (a killed writer can leave up to
                              a chunk of unwritten rows beyond these)
    @n_frames, @n_control     the same, set when the writer closes; @complete  True once it closed normally

:class:`ScanWriter` appends frame by frame in SWMR mode, flushes after each frame and then rewrites
/rows_written in place (raw data, no metadata: a count attribute rewritten per frame made each flush
rewrite the root's object header too), so a crash leaves every frame written so far readable (and the
control log up to about a second before the last frame); :func:`read_scan` reads only the rows counted
as written.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import h5py
import numpy as np

from pipeline import se3, store

KIND, VERSION = "scan", 1
REQUIRED_FRAME_FIELDS = ("image", "base_T_probe", "time")
# Chunks hold up to this many bytes (at most 256 rows, at least one): every append rewrites its chunk, so
# small chunks keep the per-frame writing small (in the scan loop, where the cache is cold, 4 kB against
# 64 kB chunks: 13.1 -> 10.3 ms per simulated second; read_scan of 801 frames 45 -> 50 ms). Images and
# confidence maps are stored raw: gzip level 1 made a 145 x 100 image 7.9 kB instead of 14.5 kB for 0.15 ms
# per frame, a sixth of the writing, and the raw float32 confidence maps (58 kB per frame) are most of the
# file anyway.
CHUNK_BYTES = 1 << 12
# Control rows are written in blocks of at least this many (1 s at the 200 Hz control rate), when a
# frame is appended; a killed writer loses at most these rows after the frames it wrote.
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
    """One dataset appended row by row. The rows of the current chunk are kept in memory, and the chunk is
    written whole (H5Dwrite_chunk: 3 us per dataset, against 10 us through a hyperslab selection and 70 us
    through h5py's slicing) when it fills and on :meth:`write`. The extent grows a chunk at a time;
    :meth:`trim` cuts it to the rows appended. A killed writer leaves up to a chunk of zero rows beyond
    ``n_frames`` / ``n_control``, never read back.
    """

    def __init__(self, dataset: h5py.Dataset):
        self.dataset = dataset
        self.row_shape = dataset.shape[1:]
        self.rows = 0
        self._unwritten = 0
        self._extent = 0
        self._chunk = np.zeros(dataset.chunks, dataset.dtype)
        self._chunk_rows = len(self._chunk)
        self._write_chunk = dataset.id.write_direct_chunk   # h5py's .id is a property: bound once
        self._origin = (0,) * len(self.row_shape)

    def append_row(self, value, write: bool = False) -> None:
        """Append one row ``value`` (shaped ``row_shape``, or reshapable to it), cast to the dataset's dtype;
        ``write``: and write its chunk now (as :meth:`write`)."""
        if np.shape(value) != self.row_shape:
            value = np.reshape(value, self.row_shape)
        at = self.rows % self._chunk_rows
        if at == 0:
            self._new_chunk()
        self._chunk[at] = value
        self.rows += 1
        self._unwritten += 1
        if write or at + 1 == self._chunk_rows:
            self.write()

    def append(self, values: np.ndarray) -> None:
        """Append rows ``values`` (k, *row_shape), cast to the dataset's dtype."""
        size, k, done = self._chunk_rows, len(values), 0
        while done < k:
            at = self.rows % size
            if at == 0:
                self._new_chunk()
            n = min(size - at, k - done)
            self._chunk[at:at + n] = values[done:done + n]
            self.rows += n
            self._unwritten += n
            if at + n == size:
                self.write()
            done += n

    def write(self) -> None:
        """Write the current chunk if it holds rows not written yet."""
        if self._unwritten:
            last = self.rows - 1
            self._write_chunk((last - last % self._chunk_rows, *self._origin), self._chunk)
            self._unwritten = 0

    def _new_chunk(self) -> None:
        """Start the next chunk: zeroed, with the extent grown to hold it."""
        self._chunk[:] = 0
        self._extent = self.rows + self._chunk_rows
        self.dataset.id.set_extent((self._extent, *self.row_shape))

    def trim(self) -> None:
        """Cut the extent to the rows appended."""
        if self._extent != self.rows:
            self.dataset.id.set_extent((self.rows, *self.row_shape))
            self._extent = self.rows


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

    Every frame is written and flushed before :meth:`append_frame` returns; control rows are written
    with a frame once :data:`CONTROL_BLOCK_ROWS` have come since the last block, and on :meth:`close`.
    """

    def __init__(self, path: str | Path, image_shape: tuple[int, int], probe_T_image: np.ndarray,
                 pixel_spacing_m: tuple[float, float], frame_fields: dict | None = None,
                 control_fields: dict | None = None, attrs: dict | None = None,
                 ground_truth: dict | None = None, overwrite: bool = False):
        self.path = Path(path)
        if self.path.exists() and not overwrite and _is_complete(self.path):
            raise store.StoreError(f"{self.path} holds a finished scan; pass --force (overwrite=True) to replace it")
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
        truth = f.create_group("ground_truth")
        for name, value in (ground_truth or {}).items():
            truth[name] = np.asarray(value)
        self._datasets: dict[tuple[str, str], _Rows] = {}
        for group, fields in (("frames", specs), ("control", control_fields or {})):
            g = f.require_group(group)
            for name, (shape, dtype) in fields.items():
                shape = tuple(shape)
                row_bytes = max(1, int(np.prod(shape)) * np.dtype(dtype).itemsize)
                chunk_rows = max(1, min(256, CHUNK_BYTES // row_bytes))
                where = f if name.startswith("ground_truth/") else g
                dataset = where.create_dataset(name, shape=(0, *shape), maxshape=(None, *shape), dtype=dtype,
                                               chunks=(chunk_rows, *shape))
                self._datasets[group, name] = _Rows(dataset)
        self._frame_rows = tuple(self._datasets["frames", name] for name in self._frame_names)
        self._n_frames = 0
        self._n_control = 0
        self._n_control_written = 0
        # one chunk, allocated here: rewriting it never moves it, so a reader sees each count once written
        rows_written = f.create_dataset("rows_written", data=np.zeros(2, np.int64), chunks=(2,))
        self._write_rows_written = rows_written.id.write_direct_chunk
        f.swmr_mode = True

    def append_frame(self, values: dict[str, np.ndarray]) -> None:
        """Append one frame; every declared frame field must be given. Flushed before returning."""
        self._check("frames", self._frame_names, values, self._n_frames)
        for name, rows in zip(self._frame_names, self._frame_rows):
            rows.append_row(values[name], write=True)
        self._n_frames += 1
        if self._n_control - self._n_control_written >= CONTROL_BLOCK_ROWS:
            self._write_control()
        self._f.flush()
        self._set_rows_written()

    def append_control(self, values: dict[str, np.ndarray]) -> None:
        """Append one control-rate row (flushed with the next frame)."""
        self._check("control", self._control_names, values, self._n_control)
        self.append_control_rows({name: np.asarray(values[name])[None] for name in self._control_names})

    def append_control_rows(self, rows: dict[str, np.ndarray]) -> None:
        """Append a block of control-rate rows at once, each field (k, ...) (one write per field, so a
        200 Hz log costs little); written in blocks (see :data:`CONTROL_BLOCK_ROWS`)."""
        missing = set(self._control_names) ^ set(rows)
        if missing:
            raise ValueError(f"{self.path}: control block: fields {sorted(missing)} missing or undeclared")
        k = len(rows[self._control_names[0]]) if self._control_names else 0
        if k == 0:
            return
        for name in self._control_names:
            column = self._datasets["control", name]
            column.append(np.reshape(rows[name], (k, *column.row_shape)))
        self._n_control += k

    def _write_control(self) -> None:
        """Write the control rows appended so far (counted in /rows_written after the next flush)."""
        for name in self._control_names:
            self._datasets["control", name].write()
        self._n_control_written = self._n_control

    def _check(self, group: str, names: tuple, values: dict, row: int) -> None:
        if len(values) != len(names) or not all(name in values for name in names):
            missing = set(names) - set(values)
            extra = set(values) - set(names)
            raise ValueError(f"{self.path}: {group} row {row}: missing fields {sorted(missing)}, "
                             f"undeclared fields {sorted(extra)}")

    def _set_rows_written(self) -> None:
        """Count the frames and control rows written so far in /rows_written (after they are flushed)."""
        self._write_rows_written((0,), np.array([self._n_frames, self._n_control_written], np.int64))

    def set_attrs(self, values: dict) -> None:
        """Set root attributes (e.g. why the scan stopped) while writing."""
        for key, value in values.items():
            self._f.attrs[key] = json.dumps(value) if isinstance(value, (dict, list, tuple)) else value

    def close(self, complete: bool = True) -> None:
        """Close the file; ``complete`` marks the scan finished (a crash leaves it False)."""
        if self._f.id.valid:
            self._write_control()
            for rows in self._datasets.values():
                rows.trim()
            self._f.flush()
            self._set_rows_written()
            self._f.attrs.update(n_frames=self._n_frames, n_control=self._n_control, complete=bool(complete))
            self._f.close()

    def __enter__(self) -> "ScanWriter":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        self.close(complete=exc_type is None)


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
            n, m = (int(count) for count in f["rows_written"][()])
        else:   # written before /rows_written existed: the attributes were the counts
            n, m = int(f.attrs.get("n_frames", len(f["frames/time"]))), int(f.attrs.get("n_control", 0))
        frames = {}
        for name, ds in f["frames"].items():
            if len(ds) < n:
                raise store.StoreError(f"{path}: /frames/{name} has {len(ds)} rows but the scan has {n} frames")
            frames[name] = ds[:n]
        control = {name: ds[:m] for name, ds in f["control"].items()} if "control" in f else {}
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
