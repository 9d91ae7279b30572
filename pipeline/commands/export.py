"""``rbus export``: a scan.h5 -> a PLUS sequence (.igs.mha / .mha / .seq.nrrd) for PLUS and 3D Slicer."""

from __future__ import annotations

import argparse
from pathlib import Path

from pipeline.progress import say
from reconstruction.plus_scan import scan_to_sequence
from reconstruction.plus_sequence import write_sequence

HELP = "write a scan.h5 as a PLUS sequence (.igs.mha, .mha or .seq.nrrd; transforms in mm)"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("scan", type=Path, help="scan.h5 to export")
    parser.add_argument("--out", type=Path, required=True, help="sequence file (.igs.mha, .mha, .seq.nrrd)")
    parser.add_argument("--no-compression", action="store_true", help="write the pixels uncompressed")


def run(args: argparse.Namespace) -> int:
    seq = scan_to_sequence(args.scan)
    path = write_sequence(args.out, seq, compress=not args.no_compression)
    say(f"export: {seq.n_frames} frames -> {path}")
    return 0
