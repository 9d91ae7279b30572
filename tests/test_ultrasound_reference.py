"""The simulator's compiled kernel against the per-line NumPy implementation of the same model
(``pipeline.benchmarks.ultrasound.reference_frame``: label_at lookups, np.interp compression map,
np.convolve PSF) on the paper phantom: full and partial contact, gaps, pressed in 0-3 mm."""

from __future__ import annotations

import numpy as np
import pytest

from acquisition.paper_phantom import build_paper_phantom
from acquisition.ultrasound import UltrasoundSimulator
from pipeline.benchmarks.ultrasound import BASE_T_PHANTOM, reference_frame, scan_poses


@pytest.fixture(scope="module")
def phantom_simulator() -> UltrasoundSimulator:
    return UltrasoundSimulator(build_paper_phantom(), speckle_seed=0)


def test_frames_match_the_per_line_numpy_model(phantom_simulator):
    sim = phantom_simulator
    poses = scan_poses(120)[::10]
    coupled = []
    for i, pose in enumerate(poses):
        frame = sim.frame(BASE_T_PHANTOM, pose, np.random.default_rng(i))
        reference = reference_frame(sim, BASE_T_PHANTOM, pose, np.random.default_rng(i))
        difference = np.abs(frame.image.astype(int) - reference.astype(int))
        assert difference.max() <= 1 and np.mean(difference > 0) < 1e-3, f"pose {i}"
        coupled.append(frame.coupled.mean())
    assert min(coupled) < 1.0 and max(coupled) == 1.0   # partial and full contact among them
