"""The Rerun recording of a run: every stage logs into ``DIR/run.rrd``.

Each stage writes its own ``DIR/rerun/<stage>.rrd`` under one recording id derived from the run folder,
and on closing, all stage files and the layout (:func:`blueprint`) are merged into ``DIR/run.rrd``
(``rerun rrd optimize``: merged and compacted into large chunks), so rerunning one stage replaces only its
own part and the viewer shows one recording with one timeline.

Entity paths (so stages place things in one scene):

- ``world/...``: 3D scene in the robot base frame, metres: ``world/bed``, ``world/phantom`` (the true
  tissue pose as a transform; ``world/phantom/skin`` in tissue coordinates), ``world/robot/<link>``,
  ``world/probe`` (true probe pose; ``world/probe/image_plane`` the live image textured in place),
  ``world/plan/...`` (planned path at the assumed pose), ``world/scan/...`` (executed path, reference and
  servo-adjusted setpoints), ``world/volume/...`` (slices), ``world/registration/...``.
- ``image/...``: 2D ultrasound views; ``plots/...``: time series.
- Timelines: ``time`` (seconds of scan time), ``waypoint`` (plan index).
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
    """The ``rerun`` executable: rerun-sdk's Linux binary itself where present (its Python wrapper would
    leave the viewer running when killed), else the wrapper next to this Python, else ``rerun`` on PATH."""
    import rerun_cli as package

    binary = Path(package.__file__).with_name("rerun")
    if sys.platform.startswith("linux") and binary.is_file():
        return str(binary)
    exe = Path(sys.executable).with_name("rerun")
    return str(exe) if exe.exists() else (shutil.which("rerun") or "rerun")


# The time series: entity under plots/ -> plot title (units in the title; series names in the legend).
PLOTS = (("confidence", "mean confidence (0-1)"), ("servo", "servo adjustments (mm, deg)"),
         ("contact", "contact force (N)"), ("energy", "energy (J)"), ("power", "power (W)"),
         ("saip", "SAIP scalings lambda, beta (0-1)"), ("tanks", "energy tank levels (J)"),
         ("bed", "arm clearance to the bed (mm)"))
# The 3D views look at the tissue from below and to the side, in the tissue's own frame (z up, origin at
# the bed-hole plane), so the camera needs no knowledge of where a run placed it.
SCENE_ORIGIN = "world/phantom"
_EYE = rrb.EyeControls3D(kind=rrb.Eye3DKind.Orbital, position=[0.13, -0.19, -0.075], look_target=[0.0, 0.0, -0.04],
                         eye_up=[0.0, 0.0, 1.0])
_ROOM_EYE = rrb.EyeControls3D(kind=rrb.Eye3DKind.Orbital, position=[0.30, -1.00, -0.50],
                              look_target=[-0.25, 0.0, -0.42], eye_up=[0.0, 0.0, 1.0])
_CLOSE_EYE = rrb.EyeControls3D(kind=rrb.Eye3DKind.Orbital, position=[0.12, -0.16, -0.15],
                               look_target=[0.0, 0.0, -0.03], eye_up=[0.0, 0.0, 1.0])
# What the scan view leaves out at first (each can be switched on in the viewer's blueprint panel): the
# plan's details, the volume and the registration overlay have their own tabs (the volume's slices
# would hide the live image plane inside the tissue).
_SCAN_HIDDEN = ("world/plan/surface", "world/plan/frames", "world/plan/rays", "world/plan/predefined",
                "world/plan/waypoints", "world/plan/probe", "world/registration", "world/volume")


def _scene(name: str, eye: rrb.EyeControls3D, contents: list[str], hidden: tuple[str, ...] = (),
           floor_grid: bool = False, origin: str = SCENE_ORIGIN) -> rrb.Spatial3DView:
    return rrb.Spatial3DView(origin=origin, contents=contents, name=name, eye_controls=eye,
                             overrides={path: rrb.EntityBehavior(visible=False) for path in hidden},
                             background=[24, 26, 30], line_grid=rrb.LineGrid3D(visible=floor_grid))


# The plots' time axis at first: the whole scan. Left to itself, the viewer shows a recording longer than
# 60 s as the 60 s around the time cursor.
WHOLE_SCAN = rr.TimeRange(start=rrb.TimeRangeBoundary.infinite(), end=rrb.TimeRangeBoundary.infinite())


def _plot(entity: str, title: str) -> rrb.TimeSeriesView:
    """A time series over the whole scan. Its time axis is its own (zooming it leaves the other plots; the
    time cursor is shared by all): the blueprint sets a view range only on an axis that is not linked to
    the others, the range the linked axes share has no blueprint API (rerun 0.41)."""
    return rrb.TimeSeriesView(origin=f"plots/{entity}", name=title, plot_legend=rrb.Corner2D.LeftTop,
                              axis_x=rrb.TimeAxis(link="Independent", view_range=WHOLE_SCAN))


def blueprint(active_tab: int = 0) -> rrb.Blueprint:
    """The layout a newcomer sees first (``active_tab`` 0), in tabs on the ``time`` timeline (seconds of scan time):

    - scan: the 3D scene close up (tissue, probe with the live image in place, planned and executed path)
      and as a room (bed, tissue, robot), the ultrasound image and its confidence map, mean confidence and
      contact force;
    - time series: all plots (confidence, servo adjustments, force, energy, power, lambda/beta, tanks);
    - plan: the planned surface, path, waypoint frames and rays (``waypoint`` timeline steps the probe);
    - volume: the reconstruction's slices in the tissue;
    - registration: the MRI skin at the assumed and the registered pose, the contact points.
    """
    plots = dict(PLOTS)
    scan = rrb.Horizontal(
        rrb.Vertical(_scene("probe on the tissue: live image plane, planned (green) and executed (yellow) path",
                            _EYE, ["/world/**"], _SCAN_HIDDEN),
                     _scene("room: bed, tissue under the hole, robot", _ROOM_EYE, ["/world/**"], _SCAN_HIDDEN,
                            floor_grid=True),
                     row_shares=[3, 2]),
        rrb.Vertical(
            rrb.Horizontal(rrb.Spatial2DView(origin="image/ultrasound", name="ultrasound image"),
                           rrb.Spatial2DView(origin="image/confidence", name="confidence map")),
            _plot("confidence", plots["confidence"]), _plot("contact", plots["contact"]),
            row_shares=[2, 1, 1]),
        column_shares=[3, 2], name="scan")
    series = rrb.Grid(*(_plot(entity, title) for entity, title in PLOTS), grid_columns=2, name="time series")
    plan = _scene("plan on the assumed tissue pose: path, probe frames, rays", _CLOSE_EYE, ["/world/plan/**"],
                  origin="world/plan/assumed_phantom")
    volume = _scene("volume: slices through the scanned region (isosurface hidden)", _CLOSE_EYE,
                    ["/world/volume/**", "/world/phantom/**"], ("world/volume/isosurface", "world/volume/bounds"))
    registration = _scene("registration: skin before (red) and after (green), contact points by distance",
                          _CLOSE_EYE, ["/world/registration/**"])
    return rrb.Blueprint(
        rrb.Tabs(scan, series, rrb.Horizontal(plan, name="plan"), rrb.Horizontal(volume, name="volume"),
                 rrb.Horizontal(registration, name="registration"), active_tab=active_tab),
        rrb.TimePanel(timeline="time", state="collapsed"),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
    )


def merge_run(out_dir: str | Path, target: str | Path | None = None, layout: rrb.Blueprint | None = None) -> Path:
    """Merge every finished ``DIR/rerun/*.rrd`` and the layout (default :func:`blueprint`) into ``target``
    (default ``DIR/run.rrd``); return its path."""
    out_dir = Path(out_dir)
    parts = sorted((out_dir / "rerun").glob("*.rrd"))
    target = Path(target) if target is not None else out_dir / "run.rrd"
    if not parts:
        return target
    layout_file = target.with_name(target.stem + ".rbl.partial")
    (layout or blueprint()).save(APPLICATION_ID, layout_file)
    tmp = target.with_name(target.name + ".partial")
    try:
        with tmp.open("wb") as f:
            subprocess.run([rerun_cli(), "rrd", "optimize", *map(str, parts), str(layout_file)], stdout=f,
                           check=True, stderr=subprocess.DEVNULL)
    finally:
        layout_file.unlink(missing_ok=True)
    tmp.replace(target)
    return target
