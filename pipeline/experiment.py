"""``rbus experiment paper``: the paper's four-path experiment (III.B) on the paper phantom.

The four path variants (1 as planned, 2 orientation constant, 3 height constant, 4 only x and y) are
planned once on the phantom's CAD surface placed at the *assumed* pose: the true pose with an unknown
calibration error of ``calibration_error_mm`` / ``calibration_error_deg`` (drawn once from the seed), as
in the paper's lab. Each is scanned without the servo, with the paper's PD servo and with the PD +
feed-forward servo, ``repetitions`` times. Repetitions differ by seed: electronic noise, tracking
noise, and the phantom placed again by hand (a further ``placement_error_mm`` / ``_deg`` on the true
pose). Scans run in parallel over local processes (:mod:`pipeline.sweep`).

Outputs in DIR: ``table.json`` (the issue's shape; "with" is the paper's PD), ``table_pd_ff.json`` (the
same with the better controller as "with"), ``table.md`` (every setting; :mod:`acquisition.experiment_table`), ``path<k>.png`` (Figs. 4 and 6), the curves in the
recording (``plots/experiment/...`` on the ``distance_mm`` timeline), ``pd_vs_pd_ff/path<k>.png`` (the
two servos side by side) and ``runs.json`` (per-scan stop reasons and frame counts).
"""

from __future__ import annotations

import dataclasses
import functools
import json
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import rerun as rr

from acquisition.experiment_table import MODES, banded, experiment_table, in_paper_shape, plot_figures, write_table
from acquisition.placement import true_base_T_phantom
from acquisition.tissue_models import load_tissue_model
from pipeline import se3
from pipeline.params import param
from pipeline.progress import say
from pipeline.recording import stage_recording
from pipeline.store.plan import read_plan, write_plan
from pipeline.sweep import Task, failures, run_sweep

if TYPE_CHECKING:
    from acquisition.tissue import TissueModel
    from acquisition.tissue_models import TissueParams
    from pipeline.config import RunConfig

CONTROLLER = {"without": None, "with": "pd", "with_pd_ff": "pd_ff"}
_CALIBRATION_STREAM = zlib.crc32(b"experiment-calibration")
_PLACEMENT_STREAM = zlib.crc32(b"experiment-placement")


class ExperimentError(ValueError):
    """The experiment could not produce its table (a scan failed); the message names the scans."""


@dataclass(frozen=True)
class ExperimentParams:
    """The paper's experiment: paths, repetitions, the placement errors and the pool."""

    paths: tuple[int, ...] = param((1, 2, 3, 4), lo=1, hi=4, doc="path variants to scan")
    repetitions: int = param(5, lo=1, hi=100, doc="scans per path and servo setting")
    workers: int = param(2, lo=1, hi=256, doc="local worker processes")
    calibration_error_mm: float = param(3.0, lo=0.0, hi=50.0, doc="unknown error of the phantom's measured pose, mm")
    calibration_error_deg: float = param(1.0, lo=0.0, hi=20.0, doc="unknown rotation error of the measured pose, deg")
    placement_error_mm: float = param(0.5, lo=0.0, hi=20.0, doc="per-repetition placement error, mm")
    placement_error_deg: float = param(0.25, lo=0.0, hi=10.0, doc="per-repetition placement rotation error, deg")
    better_controller: bool = param(True, doc="also scan with the pd_ff servo (reported as with_pd_ff)")
    keep_scans: bool = param(False, doc="keep every scan's scan.h5 under DIR/scans (large)")


def _plans(config: "RunConfig", tissue, out_dir: Path, params: ExperimentParams) -> dict[int, Path]:
    """The four variants planned at the assumed pose (the true one with the unknown calibration error)."""
    from pipeline.stages.plan import make_plan

    truth = true_base_T_phantom(config.placement)
    rng = np.random.default_rng([config.seed, _CALIBRATION_STREAM])
    error = se3.random_perturbation(rng, params.calibration_error_mm * 1e-3, np.deg2rad(params.calibration_error_deg))
    assumed = truth @ error
    files = {}
    for k in params.paths:
        plan = make_plan(tissue.surface_vertices_m, tissue.surface_faces, dataclasses.replace(config.plan, variant=k),
                         assumed, surface_name=tissue.name, true_base_T_phantom=truth)
        files[k] = write_plan(out_dir / "plans" / f"path{k}.h5", plan)
    return files


@functools.lru_cache(maxsize=1)
def _tissue_model(params: "TissueParams", seed: int) -> "TissueModel":
    """The tissue model, loaded once per worker process: its scans share it (and the simulator's
    preparation of it, :func:`acquisition.ultrasound.smoothed_occupancy`)."""
    return load_tissue_model(params, seed)


def scan_one(config: "RunConfig", plan_file: str, path: int, mode: str, repetition: int, placement_mm: float,
             placement_deg: float, scan_file: str | None) -> dict:
    """One scan of the experiment (runs in a worker process); returns its summary."""
    from pipeline.stages.scan import open_scan_file, prepare, scan_to_file

    controller = CONTROLLER[mode]
    servo = dataclasses.replace(config.servo, enabled=controller is not None,
                                controller=controller or config.servo.controller)
    config = dataclasses.replace(config, servo=servo)
    plan = read_plan(plan_file, with_ground_truth=True)
    tissue = _tissue_model(config.tissue, config.seed)
    rng = np.random.default_rng([config.seed, _PLACEMENT_STREAM, repetition])
    placed = plan.true_base_T_phantom @ se3.random_perturbation(rng, placement_mm * 1e-3, np.deg2rad(placement_deg))
    loop = prepare(config, plan, tissue, placed, seed=config.seed * 1000 + repetition)
    if scan_file is not None:
        writer = open_scan_file(scan_file, placed, {"variant": path, "mode": mode, "repetition": repetition},
                                overwrite=True)
        result = scan_to_file(loop, writer)
    else:
        result = loop.run()
    return {"path": path, "mode": mode, "repetition": repetition,
            "stop_reason": result.stop_reason, "n_frames": result.n_frames, **result.summary}


def run_experiment(config: "RunConfig", out_dir: str | Path, params: ExperimentParams | None = None,
                   scheduler: str | None = None) -> dict:
    """Run the experiment into ``out_dir`` and return the table."""
    params = params or config.experiment
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    config = dataclasses.replace(config, tissue=dataclasses.replace(config.tissue, kind="paper_phantom"))
    tissue = load_tissue_model(config)
    plan_files = _plans(config, tissue, out_dir, params)
    modes = [m for m in MODES if m != "with_pd_ff" or params.better_controller]
    tasks = []
    for k in params.paths:
        for mode in modes:
            for r in range(params.repetitions):
                name = f"path{k}_{mode}_rep{r}"
                scan_file = str(out_dir / "scans" / f"{name}.h5") if params.keep_scans else None
                tasks.append(Task(name, scan_one, dict(config=config, plan_file=str(plan_files[k]), path=k, mode=mode,
                                                       repetition=r, placement_mm=params.placement_error_mm,
                                                       placement_deg=params.placement_error_deg,
                                                       scan_file=scan_file)))
    say(f"experiment: {len(tasks)} scans ({len(params.paths)} paths x {len(modes)} settings x "
        f"{params.repetitions} repetitions) on {params.workers} workers")
    outcomes = run_sweep(tasks, workers=params.workers, scheduler=scheduler, label="experiment")
    bad = failures(outcomes)
    if bad:
        raise ExperimentError(f"{len(bad)} scan(s) failed: " + "; ".join(f"{o.name}: {o.error.splitlines()[0]}"
                                                                        for o in bad))
    summaries = [o.result for o in outcomes]
    table = experiment_table(summaries)
    write_table(table, out_dir)
    table = in_paper_shape(table) if not params.better_controller else table
    plot_figures([s for s in summaries if s["mode"] != "with_pd_ff"], out_dir)
    plot_figures([s for s in summaries if s["mode"] != "without"], out_dir / "pd_vs_pd_ff")
    (out_dir / "runs.json").write_text(json.dumps(
        [{k: s[k] for k in ("path", "mode", "repetition", "stop_reason", "n_frames")} for s in summaries], indent=1))
    with stage_recording(out_dir, "experiment") as rec:
        log_curves(rec, summaries)
    return table


def log_curves(rec: rr.RecordingStream, summaries: list[dict]) -> None:
    """Mean and min-max band over repetitions against distance (mm) for each path and setting."""
    for k in sorted({s["path"] for s in summaries}):
        runs = [s for s in summaries if s["path"] == k]
        grid_mm = np.arange(0, int(max(r["s_m"].max() for r in runs if len(r["s_m"])) * 1e3) + 1)
        for mode in MODES:
            group = [r for r in runs if r["mode"] == mode]
            if not group:
                continue
            curves = {f: banded(group, f, grid_mm * 1e-3) for f in ("c_mean", "adj_z_m", "adj_theta_rad")}
            for i, mm in enumerate(grid_mm):
                if not np.isfinite(curves["c_mean"][0][i]):
                    continue
                rec.set_time("distance_mm", sequence=int(mm))
                for field, scale, name in (("c_mean", 1.0, "confidence"), ("adj_z_m", 1e3, "z_mm"),
                                           ("adj_theta_rad", 180 / np.pi, "theta_deg")):
                    mean, lo, hi = curves[field]
                    rec.log(f"plots/experiment/path{k}/{name}/{mode}",
                            rr.Scalars(np.array([mean[i], lo[i], hi[i]]) * scale))

