"""``rbus bench confidence``: confidence maps per frame, the project's solver against a direct solve.

The project's :class:`acquisition.confidence.ConfidenceMapper` (sparse Cholesky on a nested-dissection
layout computed once per shape, :mod:`acquisition.grid_cholesky`) against MONAI's
``UltrasoundConfidenceMap`` (mode "B", sink mode "all": the same system assembled and solved with
``scipy.sparse.linalg.spsolve``), in the same process, on one core.
Frames: the simulator (:mod:`acquisition.ultrasound`) imaging the paper phantom while the
probe slides 0.4 mm per frame (10 mm/s at the paper's 24 Hz) and tilts off the skin, so the sequence
runs from full to partial contact. Reported at 145 x 100 (the paper's size) and 512 x 512: per-frame
medians over the sequence of both, in wall-clock time and in CPU time of the calling thread (which
leaves out the time other processes hold the core), their ratios, the one-off layout of a new shape,
and the largest difference of any map from the baseline's.
"""

from __future__ import annotations

import math
import statistics
import time

import numpy as np

from acquisition.confidence import ConfidenceMapper
from acquisition.paper_phantom import PaperPhantomParams, build_paper_phantom, surface_depth_m, tilt_rad
from acquisition.probe import ProbeParams
from acquisition.ultrasound import UltrasoundSimulator
from pipeline import se3
from pipeline.bench import note

BASE_T_PHANTOM = np.array([[1.0, 0, 0, 0.55], [0, 1.0, 0, 0.0], [0, 0, 1.0, 0.80], [0, 0, 0, 1.0]])
STEP_M = 0.4e-3  # probe travel per frame: 10 mm/s at 24 Hz
TILT_STEP_RAD = math.radians(0.4)  # the probe rolls off the skin on one side, frame by frame


def scan_frames(shape: tuple[int, int], n: int, seed: int = 0) -> list[np.ndarray]:
    """``n`` consecutive uint8 frames of ``shape`` (rows, columns) along the paper phantom.

    The probe starts pressed 1.5 mm in, normal to the surface, slides along y by :data:`STEP_M` per
    frame and tilts by :data:`TILT_STEP_RAD` per frame while lifting 0.2 mm per frame, so later frames
    lose contact on one side. Electronic noise is drawn from a Generator seeded with ``seed``.
    """
    params = PaperPhantomParams()
    sim = UltrasoundSimulator(build_paper_phantom(params), ProbeParams(rows=shape[0], columns=shape[1]),
                              speckle_seed=seed)
    rng = np.random.default_rng(seed)
    frames = []
    for i in range(n):
        y = -0.03 + STEP_M * i
        phantom_T_probe = np.eye(4)
        phantom_T_probe[:3, :3] = se3.rotation_about(np.array([0.0, 1.0, 0.0]),
                                                     float(tilt_rad(params, np.array(y))) + TILT_STEP_RAD * i)
        phantom_T_probe[:3, 3] = (0.0, y, -float(surface_depth_m(params, np.array(0.0), np.array(y)))
                                  + 1.5e-3 - 0.2e-3 * i)
        frames.append(sim.frame(BASE_T_PHANTOM, BASE_T_PHANTOM @ phantom_T_probe, rng).image)
    return frames


def _timed(fn, frame) -> tuple[np.ndarray, float, float]:
    """fn(frame), its wall time and its CPU time (this thread's) in seconds."""
    wall, cpu = time.perf_counter(), time.thread_time()
    out = fn(frame)
    return out, time.perf_counter() - wall, time.thread_time() - cpu


def _measure(frames: list[np.ndarray], repeat: int) -> dict:
    from monai.data.ultrasound_confidence_map import UltrasoundConfidenceMap
    reference = UltrasoundConfidenceMap(alpha=2.0, beta=90.0, gamma=0.05, mode="B", sink_mode="all")
    mapper = ConfidenceMapper()
    mapper(frames[0])  # compiles (or loads the numba cache)
    _, first_s, _ = _timed(ConfidenceMapper(), frames[0])  # a new mapper lays out the factorisation first
    ours = [[_timed(mapper, frame) for frame in frames] for _ in range(repeat)]
    references = [_timed(reference, frame) for frame in frames]
    diff = max(float(np.abs(run[i][0] - references[i][0]).max()) for run in ours for i in range(len(frames)))
    wall, cpu = (statistics.median(t[k] for run in ours for t in run) for k in (1, 2))
    baseline_wall, baseline_cpu = (statistics.median(t[k] for t in references) for k in (1, 2))
    return {
        "shape": list(frames[0].shape),
        "frames": len(frames),
        "median_ms": round(wall * 1e3, 3),
        "baseline_median_ms": round(baseline_wall * 1e3, 3),
        "speedup": round(baseline_wall / wall, 1),
        "cpu_median_ms": round(cpu * 1e3, 3),
        "baseline_cpu_median_ms": round(baseline_cpu * 1e3, 3),
        "cpu_speedup": round(baseline_cpu / cpu, 1),
        "first_frame_ms": round(first_s * 1e3, 3),
        "max_abs_diff": float(f"{diff:.3g}"),
    }


def run(repeat: int | None = None, quick: bool = False) -> dict:
    repeat = repeat or (1 if quick else 3)
    note("simulating 145 x 100 frames along the paper phantom")
    small = _measure(scan_frames((145, 100), 6 if quick else 24), repeat)
    note(f"145 x 100: {small['median_ms']} ms per frame, baseline {small['baseline_median_ms']} ms")
    note("simulating 512 x 512 frames")
    large = _measure(scan_frames((512, 512), 2 if quick else 4), 1)
    note(f"512 x 512: {large['median_ms']} ms per frame, baseline {large['baseline_median_ms']} ms")
    return {
        "what": "confidence map (Karamalis 2012, alpha 2, beta 90, gamma 0.05) per frame of a simulated "
                "scan sequence (full to partial contact)",
        "baseline": "MONAI UltrasoundConfidenceMap mode B, sink all (scipy spsolve of the same system)",
        **{k: v for k, v in small.items()},
        "512x512": large,
    }
