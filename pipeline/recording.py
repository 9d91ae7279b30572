"""The Rerun recording of a run: every stage logs into ``DIR/run.rrd``.

Each stage writes its own ``DIR/rerun/<stage>.rrd`` under one recording id derived from the run folder,
and on closing, all stage files are merged into ``DIR/run.rrd`` (``rerun rrd merge``), so rerunning one
stage replaces only its own part and the viewer shows one recording with one timeline.

Entity paths (so stages place things in one scene):

- ``world/...``: 3D scene in the robot base frame, metres (``world/phantom``, ``world/plan``,
  ``world/robot``, ``world/probe``, ``world/volume``).
- ``image/...``: 2D ultrasound views; ``plots/...``: time series.
- Timelines: ``time`` (seconds of scan time), ``frame`` (image index), ``waypoint`` (plan index).
"""

from __future__ import annotations

import contextlib
import hashlib
import shutil
import subprocess
import sys
import uuid
from pathlib import Path
from typing import Iterator

import rerun as rr
import rerun.blueprint as rrb

APPLICATION_ID = "rbus"


def recording_id(out_dir: str | Path) -> str:
    """A stable recording id for a run folder: the same folder always gives the same id."""
    digest = hashlib.sha256(str(Path(out_dir).resolve()).encode()).digest()[:16]
    return str(uuid.UUID(bytes=digest))


@contextlib.contextmanager
def stage_recording(out_dir: str | Path, stage: str) -> Iterator[rr.RecordingStream]:
    """A recording stream for ``stage`` of the run in ``out_dir``; merged into run.rrd on exit."""
    out_dir = Path(out_dir)
    parts = out_dir / "rerun"
    parts.mkdir(parents=True, exist_ok=True)
    rec = rr.RecordingStream(APPLICATION_ID, recording_id=recording_id(out_dir))
    part = parts / f"{stage}.rrd"
    partial = parts / f"{stage}.rrd.partial"
    rec.save(partial)
    rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    try:
        yield rec
    finally:
        rec.flush()
        rec.disconnect()
        partial.replace(part)
        merge_run(out_dir)


def rerun_cli() -> str:
    exe = Path(sys.executable).with_name("rerun")
    return str(exe) if exe.exists() else (shutil.which("rerun") or "rerun")


def blueprint() -> rrb.Blueprint:
    """The layout a newcomer sees first: the 3D scene left; image, confidence map and time series right."""
    plots = [rrb.TimeSeriesView(origin=f"plots/{name}", name=title) for name, title in (
        ("confidence", "mean confidence"), ("servo", "servo adjustments"), ("contact", "contact force (N)"),
        ("energy", "energy (J)"), ("power", "power (W)"), ("saip", "lambda, beta"), ("tanks", "tank energy (J)"))]
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Spatial3DView(origin="world", name="scene (robot base frame)"),
            rrb.Vertical(
                rrb.Horizontal(rrb.Spatial2DView(origin="image/ultrasound", name="ultrasound"),
                               rrb.Spatial2DView(origin="image/confidence", name="confidence map")),
                rrb.Tabs(*plots),
                row_shares=[1, 1],
            ),
            column_shares=[3, 2],
        ),
        collapse_panels=False,
    )


def merge_run(out_dir: str | Path) -> Path:
    """Merge every finished ``DIR/rerun/*.rrd`` (and the layout) into ``DIR/run.rrd``; return its path."""
    out_dir = Path(out_dir)
    parts = sorted((out_dir / "rerun").glob("*.rrd"))
    target = out_dir / "run.rrd"
    if not parts:
        return target
    layout = out_dir / "rerun" / "layout.rbl"
    blueprint().save(APPLICATION_ID, layout)
    parts.append(layout)
    tmp = target.with_name("run.rrd.partial")
    with tmp.open("wb") as f:
        subprocess.run([rerun_cli(), "rrd", "merge", *map(str, parts)], stdout=f, check=True,
                       stderr=subprocess.DEVNULL)
    tmp.replace(target)
    return target
