"""The main job: run the stages in order into one folder, skipping those whose inputs have not changed.

Each :class:`Stage` names its output files, the upstream files it reads and the config sections it
depends on. After a stage finishes, ``DIR/.rbus/<stage>.json`` records a content hash of those inputs
(the code's version, config sections + upstream file contents) and of its outputs. A later run redoes a
stage only when that hash differs, an output is missing or changed, or ``force`` is set; an interrupted
run therefore resumes from the last finished stage, and a half-written output (no manifest) is never
taken as finished.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from pipeline.config import RunConfig
from pipeline.params import to_dict
from pipeline.progress import say
from pipeline.source_version import this_source

MANIFEST_DIR = ".rbus"


@dataclass(frozen=True)
class Stage:
    """One step of the main job: ``run(config, out_dir)`` writes ``outputs`` from ``inputs``."""

    name: str
    run: Callable[[RunConfig, Path], None]
    outputs: tuple[str, ...]
    inputs: tuple[str, ...] = ()
    sections: tuple[str, ...] = ()


def file_digest(path: Path) -> str:
    """SHA-256 of a file's content."""
    h = hashlib.sha256()
    with path.open("rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def input_digest(stage: Stage, config: RunConfig, out_dir: Path) -> str:
    """Hash of what a stage's result depends on: the code (:mod:`pipeline.source_version`), its config
    sections (and seed) and its input files."""
    cfg = to_dict(config)
    h = hashlib.sha256(this_source().encode())
    h.update(json.dumps({"seed": cfg.get("seed"), **{s: cfg.get(s) for s in stage.sections}},
                        sort_keys=True).encode())
    for name in stage.inputs:
        h.update(name.encode())
        h.update(file_digest(out_dir / name).encode())
    return h.hexdigest()


def _manifest_path(out_dir: Path, stage: Stage) -> Path:
    return out_dir / MANIFEST_DIR / f"{stage.name}.json"


def read_manifest(path: Path) -> dict | None:
    """A stage's manifest file, or None when it is damaged (not a JSON object with an ``outputs`` object)."""
    try:
        manifest = json.loads(path.read_text())
    except json.JSONDecodeError:
        return None
    return manifest if isinstance(manifest, dict) and isinstance(manifest.get("outputs", {}), dict) else None


def is_up_to_date(stage: Stage, config: RunConfig, out_dir: Path) -> bool:
    """True when the stage's manifest matches its current inputs and its outputs are unchanged."""
    path = _manifest_path(out_dir, stage)
    manifest = read_manifest(path) if path.is_file() else None
    if manifest is None:   # absent or damaged: redo the stage
        return False
    if manifest.get("inputs") != input_digest(stage, config, out_dir):
        return False
    for name in stage.outputs:
        out = out_dir / name
        if not out.is_file() or manifest.get("outputs", {}).get(name) != file_digest(out):
            return False
    return True


def run_stages(stages: list[Stage], config: RunConfig, out_dir: Path, force: bool = False) -> list[str]:
    """Run ``stages`` in order into ``out_dir``; returns the names of the stages that were (re)done."""
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / MANIFEST_DIR).mkdir(exist_ok=True)
    done = []
    for k, stage in enumerate(stages, 1):
        missing = [n for n in stage.inputs if not (out_dir / n).is_file()]
        if missing:
            raise FileNotFoundError(f"stage {stage.name} needs {', '.join(missing)} in {out_dir}")
        if not force and is_up_to_date(stage, config, out_dir):
            say(f"[{k}/{len(stages)}] {stage.name}: up to date, skipped")
            continue
        _manifest_path(out_dir, stage).unlink(missing_ok=True)
        say(f"[{k}/{len(stages)}] {stage.name} ...")
        start = time.monotonic()
        stage.run(config, out_dir)
        manifest = {"stage": stage.name, "inputs": input_digest(stage, config, out_dir),
                    "outputs": {n: file_digest(out_dir / n) for n in stage.outputs},
                    "seconds": round(time.monotonic() - start, 2)}
        _manifest_path(out_dir, stage).write_text(json.dumps(manifest, indent=2))
        say(f"[{k}/{len(stages)}] {stage.name}: done in {manifest['seconds']:.1f}s")
        done.append(stage.name)
    return done


def main_job(recalibrate: bool = False) -> list[Stage]:
    """The stages of ``rbus run``, in order: plan, scan, reconstruct (+ .mha/.nrrd), register, report.

    ``recalibrate`` adds, before the report, a second plan on the registered ``base_T_phantom`` and a
    second scan of it, into ``DIR/recalibrated/``; the report compares the two scans.
    """
    from pipeline import report
    from pipeline.stages import plan, reconstruct, register, scan
    from pipeline.summary import RECALIBRATED_DIR, RECALIBRATION_STAGES
    from registration.report import read_registered_pose

    def scan_stage(config: RunConfig, out_dir: Path) -> None:
        scan.run(config, out_dir, force=True)  # the runner decided it must be redone

    def reconstruct_stage(config: RunConfig, out_dir: Path) -> None:
        reconstruct.run(config, out_dir, exports=(out_dir / "volume.mha", out_dir / "volume.nrrd"))

    def replan_stage(config: RunConfig, out_dir: Path) -> None:
        registered = read_registered_pose(out_dir / register.REGISTRATION_FILE)
        plan.run(config, out_dir / RECALIBRATED_DIR, base_T_phantom=registered)

    def rescan_stage(config: RunConfig, out_dir: Path) -> None:
        scan.run(config, out_dir / RECALIBRATED_DIR, force=True)

    # The scan reads the plan through plan.h5 and depends on every section but the downstream stages'.
    scan_sections = tuple(f.name for f in dataclasses.fields(RunConfig)
                          if f.name not in ("seed", "plan", "experiment", "reconstruct", "register"))
    # plan.drop_unreachable checks the plan as the scan will: reach, servo bound, start pose
    plan_sections = ("tissue", "plan", "placement", "reachability", "servo", "trajectory", "scan")
    stages = [
        Stage("plan", plan.run, outputs=(plan.PLAN_FILE,), sections=plan_sections),
        Stage("scan", scan_stage, outputs=(scan.SCAN_FILE,), inputs=(plan.PLAN_FILE,), sections=scan_sections),
        Stage("reconstruct", reconstruct_stage, outputs=("volume.h5", "volume.mha", "volume.nrrd"),
              inputs=(scan.SCAN_FILE,), sections=("reconstruct",)),
        Stage("register", register.run, outputs=(register.REGISTRATION_FILE,),
              inputs=(plan.PLAN_FILE, scan.SCAN_FILE, "volume.h5"), sections=("register", "tissue")),
    ]
    report_inputs = (plan.PLAN_FILE, scan.SCAN_FILE, "volume.h5", register.REGISTRATION_FILE)
    if recalibrate:
        replanned = f"{RECALIBRATED_DIR}/{plan.PLAN_FILE}"
        rescanned = f"{RECALIBRATED_DIR}/{scan.SCAN_FILE}"
        stages += [
            Stage(RECALIBRATION_STAGES[0], replan_stage, outputs=(replanned,), inputs=(register.REGISTRATION_FILE,),
                  sections=plan_sections),
            Stage(RECALIBRATION_STAGES[1], rescan_stage, outputs=(rescanned,), inputs=(replanned,), sections=scan_sections),
        ]
        report_inputs += (rescanned,)
    stages.append(Stage("report", lambda config, out_dir: report.write_report(out_dir, config),
                        outputs=("report.md",), inputs=report_inputs))
    return stages
