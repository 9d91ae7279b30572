"""The HDF5 store: schema checks, atomic whole-file writes, and scan.h5 appended frame by frame."""

from __future__ import annotations

import os

import h5py
import numpy as np
import pytest

from acquisition.probe import ProbeParams
from pipeline import store
from pipeline.store.scan import CONTROL_BLOCK_ROWS, FRAME_BLOCK, ScanWriter, read_scan


def _writer(path, **kw):
    probe = ProbeParams()
    return ScanWriter(path, (probe.rows, probe.columns), probe.probe_T_image(), probe.pixel_spacing_m,
                      frame_fields={"confidence": ((probe.rows, probe.columns), np.float32),
                                    "ground_truth/base_T_probe": ((4, 4), np.float64)},
                      control_fields={"q": ((7,), np.float64)},
                      ground_truth={"base_T_phantom": np.eye(4)}, **kw)


def _frame(i):
    pose = np.eye(4)
    pose[0, 3] = 0.001 * i
    return {"image": np.full((145, 100), i, np.uint8), "base_T_probe": pose, "time": i / 24,
            "confidence": np.ones((145, 100), np.float32), "ground_truth/base_T_probe": pose}


def test_schema_is_checked(tmp_path):
    path = tmp_path / "x.h5"
    with store.atomic_h5(path, "plan", 1) as f:
        f["a"] = 1
    with store.open_h5(path, "plan", 1) as f:
        assert f["a"][()] == 1
    with pytest.raises(store.StoreError, match="rbus.plan/1 file, not rbus.scan"):
        store.open_h5(path, "scan", 1)
    with h5py.File(path, "a") as f:
        f.attrs["schema"] = "rbus.plan/7"
    with pytest.raises(store.StoreError, match="newer than this rbus reads"):
        store.open_h5(path, "plan", 1)
    with pytest.raises(store.StoreError, match="does not exist"):
        store.open_h5(tmp_path / "missing.h5", "plan", 1)
    (tmp_path / "junk.h5").write_bytes(b"not hdf5")
    with pytest.raises(store.StoreError, match="not a readable HDF5"):
        store.open_h5(tmp_path / "junk.h5", "plan", 1)


def test_atomic_write_leaves_nothing_on_failure(tmp_path):
    path = tmp_path / "v.h5"
    with pytest.raises(RuntimeError):
        with store.atomic_h5(path, "volume", 1) as f:
            f["a"] = 1
            raise RuntimeError("interrupted")
    assert not path.exists() and not list(tmp_path.iterdir())


def test_scan_round_trip_and_ground_truth(tmp_path):
    path = tmp_path / "scan.h5"
    with _writer(path) as w:
        for i in range(5):
            w.append_control({"q": np.full(7, i)})
            w.append_frame(_frame(i))
    scan = read_scan(path, require_complete=True, with_ground_truth=True)
    assert scan.complete and scan.n_frames == 5
    assert scan.images[3].max() == 3 and scan.base_T_probe[4][0, 3] == pytest.approx(0.004)
    assert scan.control["q"].shape == (5, 7)
    assert np.allclose(scan.ground_truth["base_T_phantom"], np.eye(4))
    assert scan.ground_truth["base_T_probe"].shape == (5, 4, 4)
    assert "base_T_phantom" not in read_scan(path).ground_truth
    with h5py.File(path, "r") as f:   # a closed scan's datasets hold exactly the rows written
        assert f["frames/image"].shape == (5, 145, 100) and f["control/q"].shape == (5, 7)
        assert f["ground_truth/base_T_probe"].shape == (5, 4, 4)


def test_frames_and_control_blocks_beyond_the_preallocated_chunks_read_back_exactly(tmp_path):
    path = tmp_path / "scan.h5"
    rng = np.random.default_rng(0)
    n = 2 * FRAME_BLOCK + 3
    frames = [dict(_frame(i), confidence=rng.random((145, 100), np.float32)) for i in range(n)]
    sizes = rng.integers(1, 60, n)   # control blocks crossing chunks (73 rows of q) and allocation blocks
    q = rng.normal(size=(int(sizes.sum()), 7))
    assert len(q) > 2 * CONTROL_BLOCK_ROWS
    with _writer(path) as w:
        done = 0
        for frame, k in zip(frames, sizes):
            w.append_control_rows({"q": q[done:done + k]})
            done += k
            w.append_frame(frame)
    scan = read_scan(path)
    assert scan.n_frames == n
    assert np.array_equal(scan.frames["confidence"], np.stack([f["confidence"] for f in frames]))
    assert np.array_equal(scan.images[:, 0, 0], np.arange(n, dtype=np.uint8))
    assert np.array_equal(scan.frames["time"], np.arange(n) / 24)
    assert np.array_equal(scan.control["q"], q)


def test_unfinished_scan_reads_written_frames_and_refuses_overwrite(tmp_path):
    path = tmp_path / "scan.h5"
    pid = os.fork()
    if pid == 0:   # a writer process that dies half-way through its fourth frame, closing nothing
        code = 1
        try:
            w = _writer(path)
            for i in range(3):
                w.append_control({"q": np.full(7, i)})
                w.append_frame(_frame(i))
            w._datasets["frames", "image"].put(3, np.full((145, 100), 9, np.uint8))
            code = 0
        finally:
            os._exit(code)
    assert os.waitpid(pid, 0)[1] == 0
    # the datasets extend beyond n_frames (chunks are allocated ahead); those rows are ignored
    with h5py.File(path, "r", libver="latest", swmr=True) as f:
        assert len(f["frames/image"]) > 3 and len(f["frames/time"]) > 3 and f["frames/image"][3].max() == 9
    scan = read_scan(path)
    assert scan.images[2].max() == 2 and scan.control["q"][:, 0].tolist() == [0, 1, 2]
    assert not scan.complete and scan.n_frames == 3
    with pytest.raises(store.StoreError, match="unfinished scan"):
        read_scan(path, require_complete=True)
    with _writer(path) as w:  # an unfinished scan may be replaced
        w.append_frame(_frame(0))
    with pytest.raises(store.StoreError, match="--force"):
        _writer(path)
    _writer(path, overwrite=True).close()


def test_scan_field_errors_name_the_field(tmp_path):
    path = tmp_path / "scan.h5"
    with _writer(path) as w:
        with pytest.raises(ValueError, match=r"missing fields \['confidence'\]"):
            frame = _frame(0)
            del frame["confidence"]
            w.append_frame(frame)
        misshaped = _frame(1)
        misshaped["confidence"] = np.ones((10, 10), np.float32)   # refused after the fields before it
        with pytest.raises(ValueError, match="reshape"):
            w.append_frame(misshaped)
        bad = _frame(1)
        bad["base_T_probe"] = np.diag([2.0, 1, 1, 1])
        w.append_frame(bad)
    with h5py.File(path, "r") as f:
        assert len(f["frames/image"]) == 1   # the refused frame left no row
    with pytest.raises(store.StoreError, match="not rigid"):
        read_scan(path)
    empty = tmp_path / "empty.h5"
    _writer(empty).close()
    with pytest.raises(store.StoreError, match="holds no frames"):
        read_scan(empty)


def test_truncated_scan_is_refused_at_once(tmp_path):
    path = tmp_path / "scan.h5"
    with _writer(path) as w:
        for i in range(3):
            w.append_frame(_frame(i))
    path.write_bytes(path.read_bytes()[:2048])
    with pytest.raises(store.StoreError, match="truncated"):
        read_scan(path)


def test_damaged_row_counts_are_refused(tmp_path):
    """/rows_written negative, misshaped, or beyond the control rows present: a StoreError naming it.
    A negative frame count sliced frames off the end (ds[:-3]: 3 of 6 frames read back, silently)."""
    path = tmp_path / "scan.h5"
    with _writer(path) as w:
        for i in range(6):
            w.append_frame(_frame(i))
            w.append_control({"q": np.zeros(7)})
    assert read_scan(path).n_frames == 6
    for counts, message in (([-3, 6], "negative"), ([6, 9], r"/control/q has \d+ rows but the scan has 9 control"),
                            ([6, 6, 6], "must be two integer counts")):
        damaged = tmp_path / f"damaged{len(counts)}{counts[0]}.h5"
        damaged.write_bytes(path.read_bytes())
        with h5py.File(damaged, "r+") as f:
            del f["rows_written"]
            f["rows_written"] = np.array(counts, np.int64)
        with pytest.raises(store.StoreError, match=message):
            read_scan(damaged)
