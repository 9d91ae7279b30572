"""Conformance with PLUS: the four reference volumes of IGSIO's VolumeReconstruction tests.

Each case runs ``rbus reconstruct --input SpinePhantomFreehand.igs.mha --plus-config CONFIG --out vol.h5
--export vol.mha`` in-process and compares the export with PLUS's reference volume: same extent, origin
(the reference stores 6 significant digits) and spacing, and at least 99.9 % of the voxels within 2 grey
levels (PLUS's own regression tolerance). Also the withheld-frames test on these real frames.
Skipped when ../shared/plus-reference is absent.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.ndimage import map_coordinates

from pipeline.cli import main
from pipeline.store.volume import read_volume
from reconstruction import compounding
from reconstruction.export import read_volume_image
from reconstruction.hole_filling import fill_holes
from reconstruction.plus_config import HoleFillingElement, read_plus_config
from reconstruction.tracked_frames import load_tracked_frames
from reconstruction.volume_extent import grid_from_frames

CASES = {  # name -> (config, reference volume)
    case: (f"Config_VolumeReconstruction_{config}.xml", f"VolumeReconstructorTest{case.replace('_', '')}volumeRef.mha")
    for case, config in (("NN_LATE", "SonixRP_TRUS_D70mm_NN_LATE"), ("LN_MAXI", "SpinePhantom_LN_MAXI"),
                         ("NN_MEAN", "SpinePhantom_NN_MEAN"), ("LN_MEAN", "SonixRP_TRUS_D70mm_LN_MEAN"))
}
ORIGIN_TOL_M = 1e-6   # 1 um: the reference's Offset has 6 significant digits


def compare(ours_path, reference_path):
    data, spacing, origin = read_volume_image(ours_path)
    ref, ref_spacing, ref_origin = read_volume_image(reference_path)
    assert data.shape == ref.shape
    assert np.allclose(spacing, ref_spacing, rtol=0, atol=1e-12)
    assert np.abs(origin - ref_origin).max() < ORIGIN_TOL_M
    diff = np.abs(data.astype(int) - ref.astype(int))
    return 100.0 * (diff <= 2).mean(), int(diff.max())


@pytest.mark.parametrize("case", list(CASES))
def test_matches_plus_reference(plus_reference, tmp_path, case, capsys):
    config, reference = CASES[case]
    out, export = tmp_path / "vol.h5", tmp_path / "vol.mha"
    code = main(["reconstruct", "--input", str(plus_reference / "SpinePhantomFreehand.igs.mha"), "--plus-config",
                 str(plus_reference / config), "--out", str(out), "--export", str(export), "--no-recording"])
    assert code == 0
    within, worst = compare(export, plus_reference / reference)
    volume = read_volume(out)
    with capsys.disabled():
        print(f"\nPLUS {case}: {within:.4f} % of voxels within 2 grey levels, max difference {worst} "
              f"({volume.method}, {volume.parameters['arithmetic']} arithmetic)")
    assert within >= 99.9
    assert volume.parameters["frames_used"] == 21


def test_imported_scan_reconstructs_like_the_sequence(plus_reference, tmp_path, capsys):
    """import-plus -> scan.h5 -> reconstruct: the same volume up to the re-orthonormalised tracker poses."""
    config, reference = CASES["NN_MEAN"]
    scan = tmp_path / "scan.h5"
    assert main(["import-plus", str(plus_reference / "SpinePhantomFreehand.igs.mha"), "--plus-config",
                 str(plus_reference / config), "--out", str(scan)]) == 0
    assert main(["reconstruct", "--input", str(scan), "--plus-config", str(plus_reference / config), "--out",
                 str(tmp_path / "vol.h5"), "--export", str(tmp_path / "vol.mha"), "--no-recording"]) == 0
    within, worst = compare(tmp_path / "vol.mha", plus_reference / reference)
    with capsys.disabled():
        print(f"\nPLUS NN_MEAN via import-plus/scan.h5: {within:.4f} % within 2, max difference {worst}")
    assert within >= 99.9


def test_float_arithmetic_differs_from_plus_only_where_plus_rounds(plus_reference, tmp_path, capsys):
    """The rbus default arithmetic (float64, one division) on a config without holes: hit voxels agree with
    PLUS's nearest-neighbour LATEST except where rounding to the 2**-14 grid moves a pixel to a neighbour."""
    config, reference = CASES["NN_LATE"]
    export = tmp_path / "vol.mha"
    assert main(["reconstruct", "--input", str(plus_reference / "SpinePhantomFreehand.igs.mha"), "--plus-config",
                 str(plus_reference / config), "--out", str(tmp_path / "vol.h5"), "--export", str(export),
                 "--arithmetic", "float", "--export-type", "uint8", "--no-recording"]) == 0
    within, worst = compare(export, plus_reference / reference)
    with capsys.disabled():
        print(f"\nfloat arithmetic vs PLUS NN_LATE: {within:.4f} % within 2, max difference {worst}")
    assert within > 98.0


def test_withheld_frames_on_plus_data(plus_reference, capsys):
    """Real frames: withhold every 2nd of the 21 (about 3 mm gaps), reconstruct the rest (float arithmetic),
    compare with the withheld frames' pixels (every 4th row and column) where the volume is known."""
    config = read_plus_config(plus_reference / CASES["NN_MEAN"][0])
    frames = load_tracked_frames(plus_reference / "SpinePhantomFreehand.igs.mha", config)
    withheld = np.arange(frames.n_frames) % 2 == 1
    grid = grid_from_frames(frames.base_T_pixel, frames.frame_ok, frames.images.shape[1:], (5e-4,) * 3)
    voxel_T_pixel = grid.voxel_T_base() @ frames.base_T_pixel
    rows, cols = np.mgrid[0:frames.images.shape[1]:4, 0:frames.images.shape[2]:4]
    pixels = np.stack([cols.ravel(), rows.ravel(), np.zeros(rows.size), np.ones(rows.size)])
    coords = np.concatenate([(m[:3] @ pixels)[::-1] for m in voxel_T_pixel[withheld]], axis=1)
    expected = np.concatenate([img[rows, cols].ravel() for img in frames.images[withheld]]).astype(float)
    elements = {"STICK": HoleFillingElement(type="STICK", stick_length_limit=9),
                "NEAREST_NEIGHBOR": HoleFillingElement(type="NEAREST_NEIGHBOR", size=5),
                "GAUSSIAN": HoleFillingElement(type="GAUSSIAN", size=5, stdev=1.0),
                "DISTANCE_WEIGHT_INVERSE": HoleFillingElement(type="DISTANCE_WEIGHT_INVERSE", size=5)}
    lines = []
    for interpolation in ("nearest", "linear"):
        acc = compounding.paste_frames(frames.images, voxel_T_pixel, frames.frame_ok & ~withheld,
                                       np.ones(frames.images.shape[1:], np.uint8), grid.shape, interpolation)
        data, weight = compounding.finish(acc)
        for name, element in elements.items():
            filled, done = fill_holes(data, weight > 0, (element,))
            covered = map_coordinates(((weight > 0) | done).astype(float), coords, order=1) > 0.999
            sampled = map_coordinates(filled, coords, order=1)
            rms = float(np.sqrt(np.mean((sampled - expected)[covered] ** 2)))
            lines.append(f"  {interpolation}_mean {name:24s} RMS {rms:5.1f} grey levels, {covered.mean():.2f} covered")
            if name == "STICK":
                assert covered.mean() > 0.95 and rms < 30
    with capsys.disabled():
        print("\nPLUS data, every 2nd frame withheld:\n" + "\n".join(lines))
