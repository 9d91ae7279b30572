"""Stage-wise regression: each stage on a small fixed input, its key figures against golden values.

The fixed input is ``data/configs/golden.toml`` (the paper phantom, a short line, a scan of a few
seconds of simulated time, a coarse volume). The stages run as ``rbus run`` runs them, in order into
one folder, each on the previous one's output, and :mod:`pipeline.summary` gives each stage's key
figures (not bytes). Golden values live in ``data/golden/<stage>.json``, each with its tolerance
(``abs`` or ``rel``, or ``exact`` for counts and names) and a one-line reason for it::

    {"schema": "rbus.golden/1", "stage": "plan", "config": "data/configs/golden.toml",
     "figures": {"waypoints": {"value": 13, "tolerance": {"exact": true}, "reason": "..."}, ...}}

:func:`refresh` recomputes and rewrites them, :func:`compare` lists what differs and by how much.
"""

from __future__ import annotations

import json
import math
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np

from pipeline import summary
from pipeline.config import DATA_DIR, RunConfig, load_config
from pipeline.errors import InputError

SCHEMA = "rbus.golden/1"
GOLDEN_DIR = DATA_DIR / "golden"
GOLDEN_CONFIG = DATA_DIR / "configs" / "golden.toml"
STAGES = ("plan", "scan", "reconstruct", "register")


@dataclass(frozen=True)
class Figure:
    """One golden figure: how to read it from the stage's summary, its tolerance and why."""

    name: str
    read: Callable[[dict], Any]
    tolerance: dict
    reason: str


def _get(key: str, scale: float | None = None) -> Callable[[dict], Any]:
    """Read ``key`` of a stage summary, times ``scale`` (unit conversion) if given."""
    return lambda f: f.get(key) if scale is None or f.get(key) is None else scale * f[key]


EXACT = {"exact": True}
_DEG = 180.0 / math.pi
_CLOSED_LOOP = "closed-loop physics + servo: float rounding (CPU, BLAS, MuJoCo build) can shift it slightly"
FIGURES: dict[str, tuple[Figure, ...]] = {
    "plan": (
        Figure("waypoints", _get("waypoints"), EXACT, "the path length and waypoint spacing fix the count"),
        Figure("passes", _get("passes"), EXACT, "a line has one pass"),
        Figure("path_length_mm", _get("path_length_m", 1e3), {"abs": 0.01}, "ray casting on a fixed mesh: "
               "rounding only"),
        Figure("tilt_max_deg", _get("tilt_max_rad", _DEG), {"abs": 0.01}, "surface normals of a fixed mesh: "
               "rounding only"),
        Figure("height_min_mm", _get("height_min_m", 1e3), {"abs": 0.01}, "ray hits on a fixed mesh"),
        Figure("height_max_mm", _get("height_max_m", 1e3), {"abs": 0.01}, "ray hits on a fixed mesh"),
    ),
    "scan": (
        Figure("frames", _get("frames"), EXACT, "the trajectory's duration and the 24 Hz image rate fix it "
               "(a safety stop would change it)"),
        Figure("frames_scan", _get("frames_scan"), EXACT, "the scan phase's duration fixes it"),
        Figure("stop_reason", _get("stop_reason"), EXACT, "the short line must complete without a safety stop"),
        Figure("mean_confidence", _get("mean_confidence_scan"), {"abs": 0.01}, _CLOSED_LOOP),
        Figure("contact_fraction", _get("contact_fraction_scan"), {"abs": 0.05}, _CLOSED_LOOP + " (a few "
               "frames at the contact edge)"),
        Figure("force_mean_n", _get("force_mean_scan_n"), {"rel": 0.25}, _CLOSED_LOOP + "; the line loses and "
               "regains contact half-way, where it moves most (0.337 N on an AVX-512 CPU; 0.381 and 0.394 N on "
               "AMD Zen 3 from images 48 pixels apart)"),
        Figure("force_max_n", _get("force_max_n"), {"rel": 0.05}, _CLOSED_LOOP),
        Figure("energy_max_j", _get("energy_max_j"), {"rel": 0.02}, "the energy limit caps it at Emax"),
        Figure("power_max_w", _get("power_max_w"), {"rel": 0.02}, "the power limit caps it at Pmax"),
        Figure("lambda_active_fraction", _get("lambda_active_fraction"), {"abs": 0.05}, _CLOSED_LOOP),
        Figure("tank_min_j", _get("tank_min_j"), {"abs": 0.02}, _CLOSED_LOOP),
    ),
    "reconstruct": (
        Figure("voxels", lambda f: int(np.prod(f["voxels_xyz"])), {"rel": 0.03}, "the extent follows the "
               "tracked poses (closed loop + seeded tracking noise)"),
        Figure("hit_fraction", _get("hit_fraction"), {"abs": 0.01}, "follows the tracked poses"),
        Figure("filled_fraction", _get("filled_fraction"), {"abs": 0.01}, "follows the hit mask"),
        Figure("mean_intensity", _get("mean_intensity_hit"), {"rel": 0.02}, "simulated images of a closed "
               "loop; seeded speckle"),
        Figure("coverage", _get("coverage"), {"abs": 0.005}, "breast-tissue voxels inside the hit mask: "
               "follows the tracked poses"),
    ),
    "register": (
        Figure("status", _get("status"), EXACT, "a 20 mm line on the extruded phantom cannot fix all six directions"),
        Figure("free_directions", lambda f: len(f["free_directions"]), EXACT, "the same contact patch leaves the "
               "same directions free"),
        Figure("contact_points", _get("contact_points"), {"rel": 0.05}, "coupled lines of the scan's frames"),
        Figure("translation_error_mm", _get("pose_error_translation_m", 1e3), {"abs": 0.1}, "ICP on the "
               "scan's contact points; seeded skin sampling"),
        Figure("rotation_error_deg", _get("pose_error_rotation_rad", _DEG), {"abs": 0.3}, "ICP on the scan's "
               "contact points; the line fixes one rotation only to ~0.7 deg (0.49-0.66 deg on the CPUs and "
               "images of force_mean_n)"),
        Figure("icp_rmse_mm", _get("icp_inlier_rmse_m", 1e3), {"abs": 0.05}, "ICP residual"),
        Figure("lesion_tre_mm", lambda f: 1e3 * f["tre_m"]["lesion"] if "lesion" in f.get("tre_m", {}) else None,
               {"abs": 0.2}, "follows the pose error (0.81-0.92 mm on those)"),
    ),
}


@dataclass(frozen=True)
class Row:
    """One figure compared: golden (old) and current (new) value, and whether they agree."""

    stage: str
    name: str
    old: Any
    new: Any
    tolerance: dict
    within: bool
    note: str = ""


def stage_runners() -> dict[str, Callable[[RunConfig, Path], None]]:
    """The golden stages as ``rbus run`` runs them (:func:`pipeline.run.main_job`), in order, each on
    the previous one's output in one folder."""
    from pipeline.run import main_job

    runners = {stage.name: stage.run for stage in main_job() if stage.name in STAGES}
    missing = [s for s in STAGES if s not in runners]
    if missing:
        raise RuntimeError(f"golden: `rbus run` has no stage {', '.join(missing)}")
    return runners


def compute(out_dir: str | Path, stages: tuple[str, ...] = STAGES, config: RunConfig | None = None) -> dict:
    """Run the golden input through the stages up to the last of ``stages`` in ``out_dir``; returns
    stage -> {figure name: value} for ``stages``."""
    unknown = sorted(set(stages) - set(STAGES))
    if unknown:
        raise InputError(f"unknown stage {unknown[0]!r}; golden stages are {', '.join(STAGES)}")
    out_dir = Path(out_dir)
    config = load_config(GOLDEN_CONFIG) if config is None else config
    last = max(STAGES.index(s) for s in stages)
    runners = stage_runners()
    results = {}
    for stage in STAGES[:last + 1]:
        try:
            runners[stage](config, out_dir)
        except Exception as exc:
            raise RuntimeError(f"golden: the {stage} stage failed on {GOLDEN_CONFIG.name}: "
                               f"{type(exc).__name__}: {exc}") from exc
        if stage in stages:
            figures = summary.stage_figures(out_dir, stage)
            if figures is None or "error" in figures:
                raise RuntimeError(f"golden {stage}: no readable output ({figures})")
            results[stage] = {f.name: _plain(f.read(figures)) for f in FIGURES[stage]}
    return results


def _plain(value: Any) -> Any:
    if isinstance(value, (np.integer, np.bool_)):
        return value.item()
    if isinstance(value, (float, np.floating)):
        return float(value)
    return value


def golden_path(stage: str, golden_dir: Path = GOLDEN_DIR) -> Path:
    return Path(golden_dir) / f"{stage}.json"


def read_golden(stage: str, golden_dir: Path = GOLDEN_DIR) -> dict | None:
    """The golden figures of ``stage`` (name -> {value, tolerance, reason}), or None without a file."""
    path = golden_path(stage, golden_dir)
    if not path.is_file():
        return None
    try:
        doc = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise InputError(f"{path} is not valid JSON ({exc}); rewrite it with `rbus golden --refresh`") from exc
    if not isinstance(doc, dict) or doc.get("schema") != SCHEMA or doc.get("stage") != stage:
        raise InputError(f"{path} is not a {SCHEMA} file of stage {stage}; rewrite it with `rbus golden --refresh`")
    return doc["figures"]


def within(old: Any, new: Any, tolerance: dict) -> bool:
    """True when ``new`` agrees with ``old`` under ``tolerance`` ({"exact": true}, {"abs": a} or {"rel": r})."""
    if old is None or new is None or tolerance.get("exact") or isinstance(old, (str, bool)):
        return old == new
    if not (math.isfinite(old) and math.isfinite(new)):
        return old == new
    if "abs" in tolerance:
        return abs(new - old) <= tolerance["abs"]
    if "rel" in tolerance:
        return abs(new - old) <= tolerance["rel"] * abs(old)
    raise InputError(f"tolerance {tolerance} names neither exact, abs nor rel")


def compare(current: dict, golden_dir: Path = GOLDEN_DIR) -> list[Row]:
    """Compare current figures (stage -> name -> value) with the golden files, one row per figure;
    a figure missing on either side does not agree."""
    rows = []
    for stage, figures in current.items():
        golden = read_golden(stage, golden_dir)
        if golden is None:
            rows += [Row(stage, name, None, value, {}, False, "no golden file") for name, value in figures.items()]
            continue
        for name in list(golden) + [n for n in figures if n not in golden]:
            if name not in golden:
                rows.append(Row(stage, name, None, figures[name], {}, False, "not in the golden file"))
            elif name not in figures:
                rows.append(Row(stage, name, golden[name]["value"], None, golden[name]["tolerance"], False,
                                "no longer computed"))
            else:
                old, tol = golden[name]["value"], golden[name]["tolerance"]
                rows.append(Row(stage, name, old, figures[name], tol, within(old, figures[name], tol)))
    return rows


def refresh(current: dict, golden_dir: Path = GOLDEN_DIR) -> list[Row]:
    """Rewrite the golden files of the stages in ``current`` with its values and the tolerances of
    :data:`FIGURES`; returns the comparison with the values they replace."""
    rows = compare(current, golden_dir)
    specs = {stage: {f.name: f for f in FIGURES[stage]} for stage in current}
    for stage, figures in current.items():
        doc = {"schema": SCHEMA, "stage": stage, "config": str(GOLDEN_CONFIG.relative_to(DATA_DIR.parent)),
               "figures": {name: {"value": value, "tolerance": specs[stage][name].tolerance,
                                  "reason": specs[stage][name].reason} for name, value in figures.items()}}
        path = golden_path(stage, golden_dir)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(doc, indent=2) + "\n")
    return rows


def run_and_compare(stages: tuple[str, ...] = STAGES, golden_dir: Path = GOLDEN_DIR, keep: Path | None = None,
                    do_refresh: bool = False) -> list[Row]:
    """Compute the golden figures of ``stages`` (in ``keep``, else a temporary folder) and compare them
    with (or, ``do_refresh``, rewrite) the golden files."""
    if keep is not None:
        current = compute(keep, stages)
    else:
        with tempfile.TemporaryDirectory(prefix="rbus-golden-") as tmp:
            current = compute(tmp, stages)
    return refresh(current, golden_dir) if do_refresh else compare(current, golden_dir)


def table(rows: list[Row]) -> str:
    """A plain-text table: stage, figure, golden -> current, tolerance, verdict."""
    def fmt(v):
        return "-" if v is None else (f"{v:.6g}" if isinstance(v, float) else str(v))

    def tol(t):
        return "exact" if t.get("exact") else (f"abs {t['abs']:g}" if "abs" in t else
                                               f"rel {t['rel']:g}" if "rel" in t else "-")

    header = ("stage", "figure", "golden -> current", "tolerance", "")
    body = [(r.stage, r.name, f"{fmt(r.old)} -> {fmt(r.new)}", tol(r.tolerance),
             ("within" if r.within else "OUTSIDE") + (f" ({r.note})" if r.note else "")) for r in rows]
    widths = [max(len(str(x[i])) for x in [header, *body]) for i in range(5)]
    return "\n".join("  ".join(str(c).ljust(w) for c, w in zip(line, widths)).rstrip() for line in [header, *body])
