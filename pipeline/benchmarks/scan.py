"""``rbus bench scan``: real-time factor of the full closed loop on the paper phantom.

One scan of a 40 mm stretch of the paper phantom's tilting section (path 1, the PD servo on), with
every part the real loop runs: MuJoCo physics at 1 kHz with the probe-tissue contact every step, the
SAIP controller on pinocchio every 5 ms behind the FRI-like interface, at 24 Hz the ultrasound frame
(contact indentation and compression), its confidence map, the servo features and the servo, and every
frame and control row appended to a ``scan.h5`` (each frame in the file before the next) in a temporary directory, as
``rbus scan`` writes it (the recording, which ``rbus scan`` also writes, is not included).

``realtime_factor`` is simulated seconds over wall-clock seconds (median over the runs; the phases
approach, descend, settle, scan, lift, retract and the final hold included); ``realtime_factor_cpu``
the same over the process's CPU time, which other jobs on a shared machine disturb less. Those runs
are plain; each alternates with a timed run of the same scan, whose parts are wrapped in timers (their
clock reads cost ~3 ms per simulated second): ``breakdown_ms_per_sim_s`` splits its wall time per
simulated second (of the fastest timed run), and ``breakdown_cpu_ms_per_sim_s`` the main thread's CPU
time (``time.thread_time``, median over the timed runs per part; what a shared machine disturbs least),
into

- ``physics``: MuJoCo stepping behind the FRI-like interface with the probe-tissue contact wrench every
  physics step (one compiled loop per control period, :class:`acquisition.contact.ContactStepper`),
  without the contact's nearest-point queries,
- ``contact``: the contact's nearest-point queries (open3d),
- ``saip``: the SAIP controller (pinocchio dynamics, spatial spring, energy/power limits, tanks),
- ``ultrasound``: the simulated frame (geometric gap, reflectivity, PSF, display),
- ``confidence``: the confidence map,
- ``servo``: the servo features and the PD step,
- ``storage``: appending frames and control rows to ``scan.h5``,
- ``other``: the rest (trajectory, control-row bookkeeping, tracking noise, frame assembly).

The obvious alternative is the same loop with the reference confidence map (MONAI's
``UltrasoundConfidenceMap``, a scipy spsolve per frame) instead of the project's solver; ``speedup``
is their ratio.
"""

from __future__ import annotations

import dataclasses
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

import acquisition.scan_loop
from acquisition.placement import true_base_T_phantom
from acquisition.tissue_models import load_tissue_model
from pipeline.bench import note
from pipeline.config import PHANTOM_CONFIG, load_config
from pipeline.stages.plan import make_plan
from pipeline.stages.scan import open_scan_file, prepare, scan_to_file

START_Y_M = -0.095   # the path starts where the paper phantom's tilting section begins (phantom y)


class _Timed:
    """Wraps a callable and adds its wall time to ``self.seconds``, its thread CPU time to ``self.cpu_seconds``."""

    def __init__(self, fn):
        self.fn = fn
        self.seconds = 0.0
        self.cpu_seconds = 0.0

    def __call__(self, *args, **kwargs):
        t0, c0 = time.perf_counter(), time.thread_time()
        try:
            return self.fn(*args, **kwargs)
        finally:
            self.seconds += time.perf_counter() - t0
            self.cpu_seconds += time.thread_time() - c0


def _setup(length_m: float, reference_confidence: bool):
    cfg = load_config(PHANTOM_CONFIG)
    cfg = dataclasses.replace(cfg, plan=dataclasses.replace(cfg.plan, length_m=length_m,
                                                            centre_m=(0.0, START_Y_M + length_m / 2)))
    tissue = load_tissue_model(cfg)
    truth = true_base_T_phantom(cfg.placement)
    plan = make_plan(tissue.surface_vertices_m, tissue.surface_faces, cfg.plan, truth, true_base_T_phantom=truth)
    loop = prepare(cfg, plan, tissue, truth, seed=0)
    if reference_confidence:
        from monai.data.ultrasound_confidence_map import UltrasoundConfidenceMap
        monai_map = UltrasoundConfidenceMap(alpha=2.0, beta=90.0, gamma=0.05, mode="B", sink_mode="all")
        loop.images.confidence = lambda image: monai_map(image.astype(np.float64))
    return truth, loop


def _one_run(length_m: float, reference_confidence: bool = False, timed: bool = True) -> dict:
    """One scan of ``length_m``; ``timed``: with each part wrapped in a timer (the breakdown; the
    wrappers' clock reads cost ~2.5 us each, ~3 ms per simulated second), else plain (the real-time factor)."""
    truth, loop = _setup(length_m, reference_confidence)
    timers = _wrap_parts(loop) if timed else {}
    try:
        with tempfile.TemporaryDirectory() as tmp:
            writer = open_scan_file(Path(tmp) / "scan.h5", truth, {}, overwrite=True)
            if timed:
                timers["frames"], timers["rows"] = _Timed(writer.append_frame), _Timed(writer.append_control_rows)
                writer.append_frame, writer.append_control_rows = timers["frames"], timers["rows"]
            cpu0, thread0, t0 = time.process_time(), time.thread_time(), time.perf_counter()
            result = scan_to_file(loop, writer)
            wall, cpu = time.perf_counter() - t0, time.process_time() - cpu0
            thread_cpu = time.thread_time() - thread0
    finally:
        if timed:
            acquisition.scan_loop.servo_features = timers["features"].fn
    sim = result.duration_s
    out = {"simulated_s": round(sim, 3), "wall_s": round(wall, 3), "realtime_factor": sim / wall,
           "realtime_factor_cpu": sim / cpu, "frames": result.n_frames, "stop_reason": result.stop_reason}
    if timed:
        seconds = _parts({k: v.seconds for k, v in timers.items()}, wall)
        cpu_seconds = _parts({k: v.cpu_seconds for k, v in timers.items()}, thread_cpu)
        out.update({"breakdown_ms_per_sim_s": {k: round(v / sim * 1e3, 2) for k, v in seconds.items()},
                    "breakdown_cpu_ms_per_sim_s": {k: round(v / sim * 1e3, 2) for k, v in cpu_seconds.items()},
                    "storage_ms_per_frame": round(seconds["storage"] / max(1, result.n_frames) * 1e3, 3)})
    return out


def _wrap_parts(loop) -> dict[str, _Timed]:
    """Wrap the loop's parts (physics, contact, SAIP, ultrasound, confidence, servo) in timers."""
    session, images = loop.session, loop.images
    fri, contact = session.fri, session.fri.contact_model
    timers = {"command": _Timed(fri.command), "contact": _Timed(contact.requery),
              "saip": _Timed(session.controller.step), "frame": _Timed(images.simulator.frame),
              "gap": _Timed(images.simulator.indentation), "confidence": _Timed(images.confidence),
              "servo_step": _Timed(loop.servo.step)}
    fri.command, contact.requery = timers["command"], timers["contact"]
    session.controller.step, loop.servo.step = timers["saip"], timers["servo_step"]
    images.simulator.frame, images.simulator.indentation = timers["frame"], timers["gap"]
    images.confidence = timers["confidence"]
    # the servo features are a module global of the scan loop: timed while this scan runs
    timers["features"] = acquisition.scan_loop.servo_features = _Timed(acquisition.scan_loop.servo_features)
    return timers


def _parts(s: dict, total: float) -> dict:
    """The timers' seconds ``s`` grouped into the breakdown's parts; 'other' is the rest of ``total``."""
    parts = {"physics": s["command"] - s["contact"], "contact": s["contact"], "saip": s["saip"],
             "ultrasound": s["frame"] + s["gap"], "confidence": s["confidence"],
             "servo": s["servo_step"] + s["features"], "storage": s["frames"] + s["rows"]}
    parts["other"] = total - sum(parts.values())
    return parts


def run(repeat: int | None = None, quick: bool = False) -> dict:
    repeat = repeat or (1 if quick else 3)
    length = 0.015 if quick else 0.04
    note("warm-up scan (numba caches, 10 mm)")
    _one_run(0.01)
    runs, timed = [], []
    for i in range(repeat):   # plain and timed runs alternating
        runs.append(_one_run(length, timed=False))
        timed.append(_one_run(length))
        note(f"run {i + 1}/{repeat}: {runs[-1]['simulated_s']} s simulated in {runs[-1]['wall_s']} s "
             f"(x{runs[-1]['realtime_factor']:.2f}; CPU x{runs[-1]['realtime_factor_cpu']:.2f}); timed parts: "
             f"x{timed[-1]['realtime_factor']:.2f}")
    note("baseline: the same loop with the reference (spsolve) confidence map")
    baseline = _one_run(length, reference_confidence=True)
    note(f"baseline: x{baseline['realtime_factor']:.2f}")
    median = statistics.median(r["realtime_factor"] for r in runs)
    best = max(timed, key=lambda r: r["realtime_factor"])
    return {
        "what": f"full closed loop, {length * 1e3:.0f} mm of the paper phantom's tilting section, path 1, PD servo: "
                "1 kHz physics + contact, 5 ms SAIP, 24 Hz ultrasound + confidence + servo, scan.h5 written "
                "(one core)",
        "realtime_factor": round(median, 3),
        "realtime_factor_cpu": round(statistics.median(r["realtime_factor_cpu"] for r in runs), 3),
        "best_realtime_factor": round(max(r["realtime_factor"] for r in runs), 3),
        "simulated_s": runs[0]["simulated_s"],
        "frames": runs[0]["frames"],
        "breakdown_ms_per_sim_s": best["breakdown_ms_per_sim_s"],
        "breakdown_cpu_ms_per_sim_s": {k: round(statistics.median(r["breakdown_cpu_ms_per_sim_s"][k] for r in timed), 2)
                                       for k in best["breakdown_cpu_ms_per_sim_s"]},
        "storage_ms_per_frame": best["storage_ms_per_frame"],
        "baseline": "same loop, confidence maps by MONAI UltrasoundConfidenceMap (scipy spsolve per frame)",
        "baseline_realtime_factor": round(baseline["realtime_factor"], 3),
        "baseline_breakdown_ms_per_sim_s": baseline["breakdown_ms_per_sim_s"],
        "speedup": round(median / baseline["realtime_factor"], 2),
        "target_realtime_factor": 10.0,
    }
