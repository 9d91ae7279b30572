"""``rbus register``: register the scan's skin contacts to the MRI skin -> registration.json + report.

The MRI skin comes from ``--mri`` (an MRI volume NIfTI/NRRD, segmented, or a mesh STL/OBJ/PLY read in ``--units``) or the run's ``plan.h5``;
the starting pose from ``--base-T-phantom``, the plan, or the scan. Landmarks for the target registration
error (simulation truth) come from ``--landmarks`` (JSON name -> [x, y, z] mm, or an rbus tissue model).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from acquisition.surface_io import UNIT_SCALE, load_surface
from pipeline.commands.plan import read_pose
from pipeline.config import load_config
from pipeline.errors import InputError
from pipeline.params import with_command_line
from pipeline.stages import register as register_stage

HELP = "register the scan's skin contact points to the MRI skin mesh -> registration.json + report"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--scan", type=Path, required=True, help="scan.h5 of the acquisition")
    parser.add_argument("--volume", type=Path, default=None,
                        help="volume.h5 of the reconstruction (optional): adds mri_T_volume and a resliced view")
    parser.add_argument("--mri", type=Path, default=None,
                        help="the MRI (NIfTI/NRRD, skin segmented) or its skin mesh (STL/OBJ/PLY); default: the plan's surface")
    parser.add_argument("--units", choices=tuple(UNIT_SCALE), default="mm",
                        help="length unit of --mri and --base-T-phantom (default mm)")
    parser.add_argument("--plan", type=Path, default=None,
                        help="plan.h5 (surface mesh and assumed base_T_phantom; default: next to --scan)")
    parser.add_argument("--base-T-phantom", type=Path, default=None,
                        help="assumed phantom pose to start from (4x4 text or JSON; translation in --units)")
    parser.add_argument("--landmarks", type=Path, default=None,
                        help="landmarks for TRE: JSON name -> [x, y, z] mm (MRI frame), or an rbus tissue .h5")
    parser.add_argument("--config", type=Path, default=None, help="run config TOML ([register] section)")
    parser.add_argument("--start", choices=("auto", "assumed", "global"), default=None,
                        help="initial alignment (default: the config's)")
    parser.add_argument("--no-indentation", action="store_true",
                        help="do not shift contact points back by the measured indentation")
    parser.add_argument("--out", type=Path, required=True,
                        help="registration.json path (the report and figures go next to it)")


def read_landmarks(path: Path) -> dict[str, np.ndarray]:
    """Landmarks in metres from a JSON file (mm) or an rbus tissue model (.h5, metres)."""
    if not path.is_file():
        raise InputError(f"landmarks file {path} does not exist")
    if path.suffix in (".h5", ".hdf5"):
        from acquisition.tissue import read_tissue
        return read_tissue(path).landmarks_m
    try:
        table = json.loads(path.read_text())
        landmarks = {str(k): np.asarray(v, float) * 1e-3 for k, v in table.items()}
    except (ValueError, AttributeError, TypeError) as exc:
        raise InputError(f"{path}: landmarks must be a JSON object name -> [x, y, z] in mm ({exc})") from exc
    bad = [k for k, v in landmarks.items() if v.shape != (3,) or not np.isfinite(v).all()]
    if bad:
        raise InputError(f"{path}: landmark {bad[0]!r} is not three finite numbers [x, y, z] mm")
    return landmarks


def run(args: argparse.Namespace) -> int:
    config = load_config(args.config)
    overrides = {"start": args.start, "correct_indentation": False if args.no_indentation else None}
    config = with_command_line(config, "register", overrides)
    surface = load_surface(args.mri, args.units) if args.mri is not None else None
    base_T_phantom = read_pose(args.base_T_phantom, UNIT_SCALE[args.units]) if args.base_T_phantom is not None else None
    landmarks = read_landmarks(args.landmarks) if args.landmarks is not None else None
    plan = args.plan if args.plan is not None else args.scan.parent / "plan.h5"
    out = args.out if args.out.suffix == ".json" else args.out / register_stage.REGISTRATION_FILE
    register_stage.run(config, out.parent, scan_file=args.scan, plan_file=plan if plan.is_file() or args.plan else None,
                       volume_file=args.volume,
                       surface=surface, surface_name=str(args.mri or ""), base_T_phantom=base_T_phantom, landmarks_m=landmarks, out_file=out)
    return 0
