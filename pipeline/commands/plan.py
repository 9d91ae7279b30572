"""``rbus plan``: plan the reference probe path on a tissue surface (paper II.B) -> plan.h5 + run.rrd.

Two ways in: ``--config FILE`` plans on the config's tissue model placed by ``[placement]``;
``--surface FILE`` plans on a user's mesh (STL/OBJ/PLY) or MRI (NIfTI/NRRD) with base_T_phantom the
identity unless ``--base-T-phantom`` gives it. Options override the config's ``[plan]`` section.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from acquisition.planning import PATH_KINDS
from acquisition.surface_io import UNIT_SCALE, load_surface
from pipeline import se3
from pipeline.config import load_config
from pipeline.errors import InputError
from pipeline.params import with_command_line
from pipeline.stages import plan as plan_stage

HELP = "plan the probe path on a tissue surface (config's tissue model, or --surface FILE) -> plan.h5"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", type=Path, default=None, help="run config TOML (default: built-in)")
    parser.add_argument("--surface", type=Path, default=None,
                        help="plan on this mesh (STL/OBJ/PLY) or MRI (NIfTI/NRRD) instead of the config's tissue")
    parser.add_argument("--units", choices=tuple(UNIT_SCALE), default="mm",
                        help="length unit of --surface and of --base-T-phantom's translation (default mm)")
    parser.add_argument("--out", type=Path, required=True,
                        help="output folder (gets plan.h5 and run.rrd), or a .h5 file (run.rrd next to it)")
    parser.add_argument("--path", choices=PATH_KINDS, default=None, help="path kind (default: the config's)")
    parser.add_argument("--ray-direction", type=float, nargs=3, metavar=("X", "Y", "Z"), default=None,
                        help="ray direction in the surface frame (default +z: upwards from below)")
    parser.add_argument("--variant", type=int, choices=(1, 2, 3, 4), default=None,
                        help="paper path variant: 1 planned, 2 constant orientation, 3 constant height, 4 both")
    parser.add_argument("--waypoint-spacing-mm", type=float, default=None, help="arc length between waypoints")
    parser.add_argument("--line-spacing-mm", type=float, default=None, help="raster: distance between passes")
    parser.add_argument("--drop-misses", action="store_true", help="drop rays that miss instead of failing")
    parser.add_argument("--base-T-phantom", type=Path, default=None,
                        help="4x4 phantom-to-base pose as text (4 rows of 4 numbers) or a JSON 4x4 list; "
                             "translation in --units")


def run(args: argparse.Namespace) -> int:
    config = load_config(args.config)
    overrides = {"path": args.path, "ray_direction": args.ray_direction, "variant": args.variant,
                 "waypoint_spacing_m": _mm_to_m(args.waypoint_spacing_mm),
                 "line_spacing_m": _mm_to_m(args.line_spacing_mm), "drop_misses": args.drop_misses or None}
    config = with_command_line(config, "plan", overrides)
    base_T_phantom = None
    if args.base_T_phantom is not None:
        base_T_phantom = read_pose(args.base_T_phantom, UNIT_SCALE[args.units])
    surface, name = None, ""
    if args.surface is not None:
        surface, name = load_surface(args.surface, args.units), args.surface.name
    out_dir, plan_file = (args.out.parent, args.out) if args.out.suffix == ".h5" else (args.out, None)
    plan_stage.run(config, out_dir, surface=surface, surface_name=name, base_T_phantom=base_T_phantom,
                   plan_file=plan_file)
    return 0


def _mm_to_m(value: float | None) -> float | None:
    return None if value is None else value * 1e-3


def read_pose(path: Path, metres_per_unit: float) -> np.ndarray:
    """A 4x4 pose from a text (4 rows of 4 numbers) or JSON file; translation scaled to metres."""
    if not path.is_file():
        raise InputError(f"--base-T-phantom file {path} does not exist")
    text = path.read_text()
    if not text.strip():
        raise InputError(f"{path} is empty; write base_T_phantom as 4 rows of 4 numbers or a JSON list of 4 lists")
    try:
        T = np.array(json.loads(text), float) if text.lstrip().startswith("[") else np.loadtxt(path, ndmin=2)
    except ValueError as exc:
        raise InputError(f"{path}: not a 4x4 matrix of numbers ({exc}); write 4 rows of 4 numbers "
                         f"or a JSON list of 4 lists") from exc
    if T.shape != (4, 4):
        raise InputError(f"{path}: base_T_phantom must be 4x4, got shape {T.shape}; write 4 rows of 4 numbers "
                         f"or a JSON list of 4 lists")
    T = T.copy()
    T[:3, 3] *= metres_per_unit
    return se3.check_rigid(T, f"--base-T-phantom {path}")
