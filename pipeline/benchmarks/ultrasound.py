"""``rbus bench ultrasound``: simulated frames per second at 145 x 100, contact and compression included.

The project's simulator (:class:`acquisition.ultrasound.UltrasoundSimulator`: one numba pass over the
scan lines, OpenCV PSF) against the obvious implementation of the same model: a Python loop over the
lines doing NumPy per line (label lookups through ``TissueModel.label_at``, ``np.interp`` for the
compression map, ``np.convolve`` for the PSF). Both image the paper phantom along a scan over its
tilting and height sections with seeded pose jitter (full and partial contact, pressed in 0-3 mm); the
JSON also reports how closely the two agree (grey levels).
"""

from __future__ import annotations

import math
import time

import cv2
import numpy as np

from acquisition.compression import column_compression
from acquisition.paper_phantom import PaperPhantomParams, build_paper_phantom, surface_depth_m, tilt_rad
from acquisition.speckle import scatterer_field
from acquisition.ultrasound import AIR, BONE, GEL, UltrasoundSimulator
from pipeline import se3
from pipeline.bench import median_seconds, note

BASE_T_PHANTOM = np.array([[1.0, 0, 0, 0.55], [0, 1.0, 0, 0.0], [0, 0, 1.0, 0.80], [0, 0, 0, 1.0]])


def scan_poses(n: int, seed: int = 0) -> list[np.ndarray]:
    """``n`` probe poses along the paper phantom (y from -90 to +90 mm), normal to the surface but for
    a seeded +-4 deg in-plane jitter and -1..+3 mm along the beam: full and partial contact."""
    params = PaperPhantomParams()
    rng = np.random.default_rng(seed)
    poses = []
    for y in np.linspace(-0.09, 0.09, n):
        tilt = float(tilt_rad(params, np.array(y))) + rng.uniform(-1, 1) * math.radians(4.0)
        phantom_T_probe = np.eye(4)
        phantom_T_probe[:3, :3] = se3.rotation_about(np.array([0.0, 1.0, 0.0]), tilt)
        phantom_T_probe[:3, 3] = (0.0, y, -float(surface_depth_m(params, np.array(0.0), np.array(y)))
                                  + rng.uniform(-0.001, 0.003))
        poses.append(BASE_T_PHANTOM @ phantom_T_probe)
    return poses


def _reference_line(sim: UltrasoundSimulator, point: np.ndarray, direction: np.ndarray, ind: float,
                    re: np.ndarray, im: np.ndarray, c: int) -> None:
    """One scan line of the model in plain NumPy (the per-line alternative)."""
    p, dz = sim.params, sim.dz
    n_display = re.shape[0]
    z = (np.arange(n_display) + 0.5) * dz

    def reverberation(front: int) -> None:
        lens = p.lens_impedance_mrayl
        r_front = abs(sim.impedance[front] - lens) / (sim.impedance[front] + lens)
        m = np.arange(1, int(n_display * dz / sim.lens_spacing_m) + 2)
        depth = m * sim.lens_spacing_m
        amplitude = r_front * (r_front * p.lens_back_reflection) ** (m - 1)
        keep = (depth < n_display * dz) & (amplitude > 1e-7)
        np.add.at(re[:, c], (depth[keep] / dz).astype(int), amplitude[keep] * np.cos(sim.two_k0 * depth[keep]))
        np.add.at(im[:, c], (depth[keep] / dz).astype(int), -amplitude[keep] * np.sin(sim.two_k0 * depth[keep]))

    if not ind >= -p.gel_gap_m:
        reverberation(AIR)
        return
    gap, delta = max(-ind, 0.0), max(ind, 0.0)
    n_u = min(sim.n_material, int((max(p.support_depth_m, 1.15 * n_display * dz) + delta) / dz) + 2)
    u = np.arange(n_u) * dz
    labels = sim.tissue.label_at(point + np.outer(-ind + u + 0.5 * dz, direction))
    tissue = np.flatnonzero(labels != AIR)
    first = tissue[0] if len(tissue) else n_u
    if first * dz > sim.surface_tolerance_m:  # air under a face the contact model calls pressed in
        reverberation(AIR)
        return
    lead = np.arange(n_u) < first
    labels[lead & (u <= sim.surface_tolerance_m)] = labels[first] if (delta > 0 and first < n_u) else GEL
    beyond = np.flatnonzero(((labels == AIR) & ~lead) | (labels == BONE))
    support = min(beyond[0] if len(beyond) else n_u, int(p.support_depth_m / dz) + 1, n_u)
    strain = np.zeros(n_u)
    strain[:support] = column_compression(1.0 / sim.compliance[labels[:support]], dz, delta, p.max_strain)[0] \
        if support > 0 else 0.0
    zd = np.concatenate(([gap * p.assumed_speed_m_s / sim.speed[GEL]],
                         gap * p.assumed_speed_m_s / sim.speed[GEL]
                         + np.cumsum((1.0 - strain) * dz * p.assumed_speed_m_s / sim.speed[labels])))
    inside = (z >= zd[0]) & (z < zd[-1])
    k = np.clip(np.searchsorted(zd, z, side="right") - 1, 0, n_u - 1)
    sample_labels = np.where(z < zd[0], GEL, labels[k])
    sample_u = np.interp(z, zd, np.arange(n_u + 1) * dz)
    valid = (z < zd[0]) | inside
    sample_labels, sample_u, zv = sample_labels[valid], sample_u[valid], z[valid]
    front = GEL if gap > 0 else labels[0]
    reverberation(front)
    previous = np.concatenate(([front], sample_labels[:-1]))
    r = np.where(sample_labels != previous,
                 (sim.impedance[sample_labels] - sim.impedance[previous])
                 / (sim.impedance[sample_labels] + sim.impedance[previous]), 0.0)
    factor = (1.0 - r * r) * sim.attenuation_step[sample_labels]
    gain_before = np.concatenate(([1.0], np.cumprod(factor)[:-1]))
    specular = gain_before * r
    points = point + np.outer(-ind + sample_u, direction)
    diffuse = np.zeros(len(zv), complex)
    for lab in np.unique(sample_labels):
        sel = (sample_labels == lab) & (zv >= zd[0])
        if sim.amplitude[lab] > 0 and sel.any():
            diffuse[sel] = scatterer_field(points[sel], p.scatterer_cell_m, int(sim.speckle_seed),
                                           float(sim.occupancy[lab])) * sim.amplitude[lab]
    # Specular echoes before the interface's transmission loss, diffuse ones after it.
    diffuse *= gain_before * (1.0 - r * r)
    n = len(zv)
    re[:n, c] += specular * np.cos(sim.two_k0 * zv) + diffuse.real
    im[:n, c] += -specular * np.sin(sim.two_k0 * zv) + diffuse.imag


def reference_frame(sim: UltrasoundSimulator, base_T_phantom: np.ndarray, base_T_probe: np.ndarray,
                    rng: np.random.Generator) -> np.ndarray:
    """The same frame as ``sim.frame(...).image`` from a per-line NumPy implementation of the model."""
    points, direction = sim._lines(base_T_phantom, base_T_probe)
    indentation = sim.indentation(base_T_phantom, base_T_probe, 2.0 * sim.params.gel_gap_m + sim.surface_step_m)
    columns = sim.probe.columns
    re = np.zeros((sim.n_display, columns))
    im = np.zeros((sim.n_display, columns))
    for c in range(columns):
        _reference_line(sim, points[c], direction, min(indentation[c], sim.params.support_depth_m), re, im, c)
    pulse = (sim.axial_re + 1j * sim.axial_im)[:, 0]
    half = len(pulse) // 2
    rf = re + 1j * im
    axial = np.stack([np.convolve(rf[:, c], pulse[::-1])[half:half + sim.n_display] for c in range(columns)], 1)
    beam = sim.lateral[0]
    lateral = np.stack([np.convolve(axial[n], beam)[len(beam) // 2:len(beam) // 2 + columns]
                        for n in range(sim.n_display)])
    envelope = np.abs(lateral).reshape(sim.probe.rows, sim.params.oversampling, columns).mean(axis=1)
    return sim.display(envelope.astype(np.float32), rng)


def run(repeat: int | None = None, quick: bool = False) -> dict:
    cv2.setNumThreads(1)
    repeat = repeat or (3 if quick else 7)
    n_poses = 24 if quick else 120
    note("building the paper phantom")
    sim = UltrasoundSimulator(build_paper_phantom(), speckle_seed=0)
    poses = scan_poses(n_poses)
    rng = np.random.default_rng(0)
    coupled = [sim.frame(BASE_T_PHANTOM, pose, rng).coupled.mean() for pose in poses]  # also compiles

    def simulator_sequence() -> None:
        for pose in poses:
            sim.frame(BASE_T_PHANTOM, pose, rng)

    note(f"simulator: {n_poses} poses x {repeat}")
    seconds = median_seconds(simulator_sequence, repeat=repeat)
    # CPU time of this process too: on a shared machine, wall time also counts waiting for a core.
    cpu_start = time.process_time()
    for _ in range(repeat):
        simulator_sequence()
    cpu_seconds = (time.process_time() - cpu_start) / repeat
    subset = poses[:: max(1, n_poses // (4 if quick else 12))]

    def reference_sequence() -> None:
        for pose in subset:
            reference_frame(sim, BASE_T_PHANTOM, pose, rng)

    note(f"per-line NumPy reference: {len(subset)} poses x {max(1, repeat // 2)}")
    reference_seconds = median_seconds(reference_sequence, repeat=max(1, repeat // 2))
    diffs = []
    for i, pose in enumerate(subset):
        ours = sim.frame(BASE_T_PHANTOM, pose, np.random.default_rng(i)).image.astype(int)
        theirs = reference_frame(sim, BASE_T_PHANTOM, pose, np.random.default_rng(i)).astype(int)
        diffs.append(np.abs(ours - theirs))
    diffs = np.stack(diffs)
    frames_per_s = n_poses / seconds
    baseline_frames_per_s = len(subset) / reference_seconds
    return {
        "frames_per_s": round(frames_per_s, 1),
        "median_ms": round(1e3 * seconds / n_poses, 3),
        "frames_per_cpu_s": round(n_poses / cpu_seconds, 1),
        "baseline_frames_per_s": round(baseline_frames_per_s, 2),
        "baseline_median_ms": round(1e3 * reference_seconds / len(subset), 2),
        "speedup": round(frames_per_s / baseline_frames_per_s, 1),
        "image_shape": [sim.probe.rows, sim.probe.columns],
        "poses": n_poses,
        "coupled_fraction_mean": round(float(np.mean(coupled)), 3),
        "frames_partly_coupled": int(sum(0 < c < 1 for c in coupled)),
        "pressed_in_max_mm": 3.0,
        "agreement_max_abs_grey": int(diffs.max()),
        "agreement_mean_abs_grey": round(float(diffs.mean()), 4),
        "agreement_within_2_grey": round(float(np.mean(diffs <= 2)), 5),
        "baseline": "per-line Python loop, NumPy per line (label_at, np.interp, np.convolve)",
    }
