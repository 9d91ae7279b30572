"""The contact picture set: the cases show what their names say, and land in the recording and PNGs."""

from __future__ import annotations

import argparse
import subprocess

import cv2
import numpy as np
import pytest

from acquisition.confidence import confidence_map
from acquisition.paper_phantom import build_paper_phantom
from acquisition.ultrasound import UltrasoundSimulator
from pipeline.commands import simulate
from pipeline.contact_gallery import contact_gallery, gallery_mosaic, paper_phantom_cases
from pipeline.recording import rerun_cli

BASE_T_PHANTOM = np.array([[1.0, 0, 0, 0.55], [0, 1.0, 0, 0.0], [0, 0, 1.0, 0.80], [0, 0, 0, 1.0]])


@pytest.fixture(scope="module")
def cases():
    sim = UltrasoundSimulator(build_paper_phantom(), speckle_seed=0)
    return {c.name: c for c in contact_gallery(sim, BASE_T_PHANTOM, paper_phantom_cases(BASE_T_PHANTOM),
                                               confidence_map, seed=0)}


def test_cases_show_full_partial_and_no_contact(cases):
    assert cases["full"].coupled_fraction == 1.0 and cases["pressed"].coupled_fraction == 1.0
    assert cases["none"].coupled_fraction == 0.0
    for name in ("tilted_minus_x", "tilted_plus_x", "edge"):
        assert 0.2 < cases[name].coupled_fraction < 0.8
        assert cases["none"].mean_confidence < cases[name].mean_confidence < cases["full"].mean_confidence
    for case in cases.values():
        assert case.image.shape == case.confidence.shape == (145, 100)
        assert 0.0 <= case.confidence.min() and case.confidence.max() <= 1.0


def test_mosaic_places_cases_side_by_side(cases):
    mosaic = gallery_mosaic(list(cases.values()), scale=2)
    assert mosaic.ndim == 3 and mosaic.shape[2] == 3
    assert mosaic.shape[1] > len(cases) * 2 * 100 and mosaic.shape[0] > 2 * 2 * 145


def test_simulate_command_writes_recording_and_pngs(tmp_path):
    parser = argparse.ArgumentParser()
    simulate.add_arguments(parser)
    assert simulate.run(parser.parse_args(["--out", str(tmp_path)])) == 0
    assert (tmp_path / "run.rrd").stat().st_size > 10_000
    mosaic = cv2.imread(str(tmp_path / "gallery" / "mosaic.png"))
    assert mosaic is not None and mosaic.shape[1] > 6 * 100
    assert (tmp_path / "gallery" / "none.png").is_file()
    listing = subprocess.run([rerun_cli(), "rrd", "print", str(tmp_path / "run.rrd")], capture_output=True,
                             text=True, check=True).stdout
    for entity in ("image/gallery/mosaic", "image/gallery/full/ultrasound", "image/gallery/none/confidence"):
        assert entity in listing
