"""``rbus reconstruct``: compound tracked frames (scan.h5 or a PLUS sequence) into volume.h5.

With ``--plus-config`` the PLUS ``<VolumeReconstruction>`` element sets spacing, extent, clip/fan,
interpolation, compounding and hole filling, and PLUS's own arithmetic is used (``--arithmetic plus``)
so PLUS's results are reproduced; otherwise the ``[reconstruct]`` section of ``--config`` applies.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from pipeline.config import load_config
from pipeline.stages import reconstruct as stage

HELP = "compound tracked frames (scan.h5, .igs.mha, .mha, .seq.nrrd) into volume.h5 (+ .mha/.nrrd export)"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--input", type=Path, required=True, help="scan.h5 or a PLUS sequence file")
    parser.add_argument("--plus-config", type=Path, default=None,
                        help="PLUS configuration XML (CoordinateDefinitions + VolumeReconstruction)")
    parser.add_argument("--out", type=Path, required=True,
                        help="volume.h5 to write, or a folder (gets volume.h5); run.rrd goes next to it")
    parser.add_argument("--export", type=Path, action="append", default=[],
                        help="also write the volume as .mha or .nrrd (repeatable)")
    parser.add_argument("--export-type", choices=("float32", "uint8"), default=None,
                        help="voxel type of the exports (default: uint8 with PLUS arithmetic, else float32)")
    parser.add_argument("--config", type=Path, default=None, help="run config TOML (default: built-in)")
    parser.add_argument("--method", choices=tuple(stage.METHODS), default=None,
                        help="interpolation_compounding (default: the PLUS config's, else [reconstruct] method)")
    parser.add_argument("--spacing-mm", type=float, default=None, help="isotropic voxel size in mm")
    parser.add_argument("--fill-holes", action=argparse.BooleanOptionalAction, default=None,
                        help="fill unhit voxels (default: the PLUS config's FillHoles, else [reconstruct])")
    parser.add_argument("--arithmetic", choices=stage.ARITHMETICS, default=None,
                        help="float (float64 sums, one division) or plus (PLUS's fixed-point/uint8 running "
                             "mean); default plus with --plus-config, else float")
    parser.add_argument("--no-recording", action="store_true", help="do not log to run.rrd")


def run(args: argparse.Namespace) -> int:
    config = load_config(args.config)
    out_dir, out_file = (args.out.parent, args.out) if args.out.suffix == ".h5" else (args.out, None)
    spacing = None if args.spacing_mm is None else args.spacing_mm * 1e-3
    if spacing is not None and not 1e-5 <= spacing <= 1e-2:
        raise ValueError(f"--spacing-mm {args.spacing_mm} is out of range; allowed 0.01 to 10 mm")
    stage.run(config, out_dir, input_file=args.input, out_file=out_file, plus_config_path=args.plus_config,
              exports=tuple(args.export), export_type=args.export_type, method=args.method, spacing_m=spacing,
              fill_holes=args.fill_holes, arithmetic=args.arithmetic, record=not args.no_recording)
    return 0
