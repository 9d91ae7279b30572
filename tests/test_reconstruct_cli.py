"""``rbus reconstruct`` / ``import-plus`` / ``export`` in-process: outputs, recording, and bad input."""

from __future__ import annotations

import subprocess

import h5py
import numpy as np
import pytest

from pipeline.cli import main
from pipeline.recording import rerun_cli
from pipeline.store.scan import ScanWriter, read_scan
from pipeline.store.volume import read_volume
from reconstruction.export import read_volume_image
from reconstruction.plus_sequence import PlusSequence, read_sequence, write_sequence
from tests.test_compounding import PROBE, pixel_points, sphere_field, sweep


def write_scan(path, n=40, with_confidence=True, poses=None, confidence=0.8):
    base_T_pixel = sweep(n, step_m=0.5e-3)
    base_T_probe = base_T_pixel @ np.linalg.inv(PROBE.probe_T_image()) if poses is None else poses
    images = sphere_field(pixel_points(base_T_pixel)).astype(np.uint8)
    fields = {"confidence": ((PROBE.rows, PROBE.columns), np.float32)} if with_confidence else {}
    with ScanWriter(path, (PROBE.rows, PROBE.columns), PROBE.probe_T_image(), PROBE.pixel_spacing_m,
                    frame_fields=fields) as writer:
        for i in range(len(base_T_probe)):
            frame = {"image": images[i % n], "base_T_probe": base_T_probe[i], "time": 0.04 * i}
            if with_confidence:
                frame["confidence"] = np.full((PROBE.rows, PROBE.columns), confidence, np.float32)
            writer.append_frame(frame)
    return path


def test_reconstruct_scan_with_recording_and_exports(tmp_path):
    scan = write_scan(tmp_path / "scan.h5")
    out = tmp_path / "run"
    assert main(["reconstruct", "--input", str(scan), "--out", str(out), "--export", str(out / "v.nrrd"),
                 "--export", str(out / "v.mha")]) == 0
    volume = read_volume(out / "volume.h5")
    assert volume.method == "confidence_mean" and volume.parameters["arithmetic"] == "float"
    assert volume.mask.mean() > 0.3 and (volume.mask | volume.filled).mean() > volume.mask.mean()
    assert volume.data[volume.mask].max() == pytest.approx(200.0, abs=1e-3)
    for name in ("v.nrrd", "v.mha"):
        data, spacing, origin = read_volume_image(out / name)
        assert np.allclose(data, volume.data) and spacing == pytest.approx(volume.spacing_m)
    assert (out / "run.rrd").stat().st_size > 10_000
    printed = subprocess.run([rerun_cli(), "rrd", "print", str(out / "rerun" / "reconstruct.rrd")],
                             capture_output=True, text=True, check=True).stdout
    for entity in ("slice_xy", "slice_xz", "slice_yz", "isosurface"):
        assert f"world/volume/{entity}" in printed


def test_an_empty_volume_says_why(tmp_path, capsys):
    """Confidence 0 everywhere (the probe never coupled): the confidence-weighted volume has no hit voxel,
    and the stage says so with the way out (it wrote the empty volume without a word before)."""
    scan = write_scan(tmp_path / "scan.h5", n=5, confidence=0.0)
    assert main(["reconstruct", "--input", str(scan), "--out", str(tmp_path / "run"), "--no-recording"]) == 0
    assert not read_volume(tmp_path / "run" / "volume.h5").mask.any()
    err = capsys.readouterr().err
    assert "no voxel was hit" in err and "never coupled" in err and "nearest_mean" in err


def test_methods_and_spacing_override(tmp_path):
    scan = write_scan(tmp_path / "scan.h5", with_confidence=False)
    assert main(["reconstruct", "--input", str(scan), "--out", str(tmp_path / "v.h5"), "--method", "linear_max",
                 "--spacing-mm", "1.0", "--no-fill-holes", "--no-recording"]) == 0
    volume = read_volume(tmp_path / "v.h5")
    assert volume.method == "linear_max" and volume.spacing_m == pytest.approx([1e-3] * 3)
    assert not volume.filled.any() and set(np.unique(volume.data[volume.mask])) <= {40.0, 200.0}


def run_error(capsys, argv):
    code = main(argv)
    return code, capsys.readouterr().err


def test_bad_scans_give_one_line_errors(tmp_path, capsys):
    def reconstruct(path, *extra):
        return run_error(capsys, ["reconstruct", "--input", str(path), "--out", str(tmp_path / "o.h5"),
                                  "--no-recording", *extra])

    empty = tmp_path / "empty.h5"
    ScanWriter(empty, (PROBE.rows, PROBE.columns), PROBE.probe_T_image(), PROBE.pixel_spacing_m).close()
    code, err = reconstruct(empty)
    assert code == 2 and "holds no frames" in err

    good = np.repeat(np.eye(4)[None], 5, axis=0)
    nan = good.copy()
    nan[3, 0, 3] = np.nan
    code, err = reconstruct(write_scan(tmp_path / "nan.h5", n=5, poses=nan))
    assert code == 2 and "matrix 3 contains NaN" in err
    scaled = good.copy()
    scaled[2, :3, :3] *= 1.01
    code, err = reconstruct(write_scan(tmp_path / "scaled.h5", n=5, poses=scaled))
    assert code == 2 and "matrix 2 is not rigid" in err

    short = write_scan(tmp_path / "short.h5", n=5)
    with h5py.File(short, "a") as f:
        f["frames/base_T_probe"].resize(3, axis=0)
    code, err = reconstruct(short)
    assert code == 2 and "/frames/base_T_probe has 3 rows but the scan has 5 frames" in err

    no_time = write_scan(tmp_path / "no_time.h5", n=5)
    with h5py.File(no_time, "a") as f:
        del f["frames/time"]
    code, err = reconstruct(no_time)
    assert code == 2 and "missing frame field /frames/time" in err

    truncated = write_scan(tmp_path / "cut.h5", n=5)
    truncated.write_bytes(truncated.read_bytes()[:2048])
    code, err = reconstruct(truncated)
    assert code == 2 and "truncated" in err

    plain = write_scan(tmp_path / "plain.h5", n=5, with_confidence=False)
    code, err = reconstruct(plain)
    assert code == 2 and "no /frames/confidence" in err
    code, err = reconstruct(plain, "--method", "nearest_mean", "--spacing-mm", "0.01")
    assert code == 2 and "GiB" in err and "use a spacing of at least" in err
    assert err.count("\n") == 1


def test_import_plus_and_export_round_trip(tmp_path):
    n = 6
    rng = np.random.default_rng(2)
    probe_to_tracker = np.repeat(np.eye(4)[None], n, axis=0)
    probe_to_tracker[:, :3, 3] = rng.normal(size=(n, 3)) * 0.01
    reference_to_tracker = np.repeat(np.eye(4)[None], n, axis=0)
    reference_to_tracker[:, :3, 3] = (0.1, 0.0, 0.0)
    ok = np.ones(n, bool)
    ok[4] = False
    seq = PlusSequence(images=rng.integers(0, 256, (n, 8, 9), dtype=np.uint8),
                       transforms={"ProbeToTracker": probe_to_tracker, "ReferenceToTracker": reference_to_tracker},
                       transform_ok={"ProbeToTracker": ok, "ReferenceToTracker": np.ones(n, bool)},
                       timestamps=np.arange(n) * 0.05, image_ok=np.ones(n, bool))
    seq_path = write_sequence(tmp_path / "in.seq.nrrd", seq)
    config = tmp_path / "c.xml"
    config.write_text('<PlusConfiguration><CoordinateDefinitions><Transform From="Image" To="Probe" '
                      'Matrix="0.2 0 0 -1  0 0.3 0 0  0 0 0.2 0  0 0 0 1"/></CoordinateDefinitions>'
                      '</PlusConfiguration>')
    scan_path = tmp_path / "scan.h5"
    assert main(["import-plus", str(seq_path), "--plus-config", str(config), "--out", str(scan_path)]) == 0
    scan = read_scan(scan_path)
    assert scan.frames["pose_valid"].tolist() == ok.tolist()
    expected = probe_to_tracker[:, :3, 3] - (0.1, 0.0, 0.0)
    assert np.allclose(scan.base_T_probe[ok, :3, 3], expected[ok])
    assert scan.pixel_spacing_m == pytest.approx([2e-4, 3e-4])
    out = tmp_path / "out.igs.mha"
    assert main(["export", str(scan_path), "--out", str(out)]) == 0
    back = read_sequence(out)
    assert np.array_equal(back.images, seq.images)
    assert np.allclose(back.transforms["ProbeToReference"][ok], scan.base_T_probe[ok])
    assert back.transform_ok["ImageToReference"].tolist() == ok.tolist()
    assert np.allclose(back.transforms["ImageToProbe"][0], scan.probe_T_image)


def test_import_plus_needs_a_path_to_the_probe(tmp_path, capsys):
    seq = PlusSequence(images=np.zeros((2, 4, 4), np.uint8), transforms={"ProbeToTracker": np.repeat(
        np.eye(4)[None], 2, axis=0)}, transform_ok={"ProbeToTracker": np.ones(2, bool)},
        timestamps=np.arange(2.0), image_ok=np.ones(2, bool))
    path = write_sequence(tmp_path / "s.mha", seq)
    code, err = run_error(capsys, ["import-plus", str(path), "--out", str(tmp_path / "scan.h5")])
    assert code == 2 and "no chain of transforms leads from Probe to Reference" in err
