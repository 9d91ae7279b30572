"""The recording a newcomer opens: every view of the layout shows entities the stages really log, the scene
holds what issue 8 lists, 2D frames are compressed, and the size per frame keeps a full scan under 200 MB.

One short real chain (plan -> scan -> reconstruct on the golden input with a 6 mm line) is read back with
``rerun rrd print``; the registration overlay is checked by tests/test_register_cli.py's stage.
"""

from __future__ import annotations

import dataclasses
import subprocess
from pathlib import Path

import h5py
import numpy as np
import pytest
import rerun.blueprint as rrb

from acquisition.probe import ProbeParams
from pipeline import golden
from pipeline.config import load_config
from pipeline.recording import PLOTS, SCENE_ORIGIN, blueprint, merge_run, rerun_cli
from pipeline.stages.scan import executed_strips, square_pixels

# The register stage is not run here (it alone would double the test's time).
NOT_RUN = ("world/registration",)
# A full scan: ~4 minutes of scan time at the simulator's ~21 frames/s, and the size budget.
FULL_SCAN_FRAMES = 5000
FULL_SCAN_BUDGET_BYTES = 200e6


def logged_entities(rrd: Path) -> dict[str, set[str]]:
    """Entity path -> component columns of the recording (not the layout) in ``rrd``."""
    printed = subprocess.run([rerun_cli(), "rrd", "print", str(rrd)], capture_output=True, text=True,
                             check=True).stdout
    entities: dict[str, set[str]] = {}
    store = None
    for line in printed.splitlines():
        if line.strip() in ("Blueprint,", "Recording,"):
            store = line.strip()[:-1]
        elif line.startswith("Chunk(") and store == "Recording":
            _, path, columns = line.split(" - ", 2)
            entities.setdefault(path.strip().lstrip("/"), set()).update(
                columns.removeprefix("data columns: [").rstrip("]").split())
    return entities


def views(container) -> list[rrb.View]:
    if isinstance(container, rrb.View):
        return [container]
    return [view for part in container.contents for view in views(part)]


def under(entities, path: str) -> bool:
    path = path.strip("/").removesuffix("/**")
    return any(e == path or e.startswith(path + "/") for e in entities)


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory) -> Path:
    config = load_config(golden.GOLDEN_CONFIG)
    config = dataclasses.replace(config, plan=dataclasses.replace(config.plan, length_m=0.006))
    out = tmp_path_factory.mktemp("run")
    golden.compute(out, ("plan", "scan", "reconstruct"), config=config)
    return out


@pytest.fixture(scope="module")
def entities(run_dir) -> dict[str, set[str]]:
    return logged_entities(run_dir / "run.rrd")


def test_every_view_of_the_layout_shows_logged_entities(entities):
    all_views = views(blueprint().root_container)
    assert len(all_views) >= 10
    for view in all_views:
        roots = [c for c in view.contents if not c.startswith("-")] if isinstance(view.contents, list) \
            else [f"{view.origin}/**"]
        roots = [r.replace("$origin", view.origin) for r in roots]
        shown = [r for r in roots if not r.strip("/").startswith(NOT_RUN)]
        for root in shown:
            assert under(entities, root), f"view {view.name!r} shows {root}, which no stage logs"
        for hidden in view.visualizer_overrides:
            if not hidden.startswith(NOT_RUN):
                assert under(entities, hidden), f"view {view.name!r} hides {hidden}, which no stage logs"
    assert under(entities, SCENE_ORIGIN)
    for entity, _ in PLOTS:
        assert under(entities, f"plots/{entity}")


def _boundary_kind(union) -> str:
    """The kind (CursorRelative, Absolute, Infinite) of a one-element TimeRangeBoundary union array."""
    code = union.type_codes.to_pylist()[0]
    return union.type.field(union.type.type_codes.index(code)).name


def test_plots_open_on_the_whole_scan():
    """Left to itself the viewer shows a recording longer than 60 s as the 60 s around the time cursor:
    every plot's time axis is its own and set to the whole timeline (both ends unbounded)."""
    plots = [view for view in views(blueprint().root_container) if isinstance(view, rrb.TimeSeriesView)]
    assert len(plots) == len(PLOTS) + 2                  # the time-series tab and the scan tab's two
    for view in plots:
        axis = view.properties["TimeAxis"]
        view_range = axis.view_range.as_arrow_array()
        assert [_boundary_kind(view_range.field(end)) for end in ("start", "end")] == ["Infinite", "Infinite"]
        assert axis.link.as_arrow_array().to_pylist() == [rrb.components.LinkAxis.Independent.value]


def test_scene_holds_what_a_newcomer_needs(entities):
    needed = {"world/bed": "Boxes3D:half_sizes", "world/phantom": "Transform3D:translation",
              "world/phantom/skin": "Mesh3D:triangle_indices", "world/robot/link_3/shape": "Cylinders3D:radii",
              "world/robot/link_3": "Transform3D:mat3x3", "world/probe": "Transform3D:mat3x3",
              "world/probe/image_plane": "Mesh3D:albedo_texture_buffer", "world/plan/path": "LineStrips3D:strips",
              "world/scan/executed_path": "LineStrips3D:strips", "world/volume/slice_xz": "Mesh3D:vertex_colors",
              "image/ultrasound": "EncodedImage:blob", "image/confidence": "EncodedImage:blob",
              "plots/confidence/c_mean": "Scalars:scalars", "plots/servo/z_mm": "Scalars:scalars",
              "plots/contact/force_n": "Scalars:scalars", "plots/energy/total_energy_j": "Scalars:scalars",
              "plots/energy/limit_j": "Scalars:scalars", "plots/power/motion_power_w": "Scalars:scalars",
              "plots/power/limit_w": "Scalars:scalars", "plots/saip/lambda": "Scalars:scalars",
              "plots/saip/beta": "Scalars:scalars", "plots/tanks/energy": "Scalars:scalars"}
    for path, column in needed.items():
        assert column in entities.get(path, set()), f"{path} lacks {column}: has {sorted(entities.get(path, []))}"
    for path in ("plots/confidence/c_mean", "plots/contact/force_n", "plots/tanks/energy", "plots/bed/clearance_mm"):
        assert "SeriesLines:names" in entities[path], f"{path} has no series name (with units) for the legend"


def test_size_per_frame_keeps_a_full_scan_under_200_mb(run_dir):
    with h5py.File(run_dir / "scan.h5", "r") as f:
        n_frames = len(f["frames/time"])
    scan_only = run_dir / "scan_only.rrd"
    with scan_only.open("wb") as out:
        subprocess.run([rerun_cli(), "rrd", "optimize", str(run_dir / "rerun" / "scan.rrd")], stdout=out,
                       check=True, stderr=subprocess.DEVNULL)
    per_frame = scan_only.stat().st_size / n_frames   # static parts included: an upper bound
    assert n_frames > 20
    assert per_frame * FULL_SCAN_FRAMES < FULL_SCAN_BUDGET_BYTES, f"{per_frame / 1e3:.1f} kB per frame"


def test_merge_into_another_file_with_another_layout(run_dir):
    before = (run_dir / "run.rrd").read_bytes()
    other = merge_run(run_dir, run_dir / "series.rrd", blueprint(active_tab=1))
    assert other.is_file() and (run_dir / "run.rrd").read_bytes() == before
    assert logged_entities(other).keys() == logged_entities(run_dir / "run.rrd").keys()
    assert not list(run_dir.glob("*.partial"))


def test_2d_views_get_pixels_as_wide_as_deep():
    probe = ProbeParams()
    dx, dz = probe.pixel_spacing_m
    ramp = np.tile(np.linspace(0.0, 255.0, probe.columns), (probe.rows, 1))   # brightness linear in x
    square = square_pixels(ramp, probe)
    assert square.dtype == np.uint8 and square.shape[0] == probe.rows
    assert square.shape[1] * dz == pytest.approx(probe.columns * dx, abs=dz)  # same aperture, square pixels
    expected = np.linspace(0.0, 255.0, square.shape[1])
    assert np.abs(square[0].astype(float) - expected).max() <= 0.5 + 1e-9   # linear interpolation


def test_the_executed_path_breaks_where_no_frame_was_recorded():
    """Two passes 4 s apart (the transit records no frames): two strips, no straight line across the gap."""
    times = np.r_[np.arange(5) * 0.04, 4.0 + np.arange(3) * 0.04]
    positions = np.c_[times * 0.01, np.zeros((8, 2))]
    strips = executed_strips(positions, times, max_gap_s=2.0 / 24.0)
    assert [len(strip) for strip in strips] == [5, 3]
    assert np.array_equal(np.vstack(strips), positions)
    assert executed_strips(positions[:1], times[:1], max_gap_s=0.1) == []
