"""``rbus import-plus``: a PLUS sequence (.igs.mha, .mha, .seq.nrrd) -> scan.h5 (base frame = Reference)."""

from __future__ import annotations

import argparse
from pathlib import Path

from pipeline.progress import say
from reconstruction.plus_config import read_plus_config
from reconstruction.plus_scan import sequence_to_scan
from reconstruction.plus_sequence import read_sequence

HELP = "convert a PLUS sequence (.igs.mha, .mha, .seq.nrrd) to scan.h5; the base frame is the reference frame"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("sequence", type=Path, help="PLUS sequence file")
    parser.add_argument("--out", type=Path, required=True, help="scan.h5 to write")
    parser.add_argument("--plus-config", type=Path, default=None,
                        help="PLUS configuration XML giving static transforms (e.g. ImageToProbe) and frame names")
    parser.add_argument("--image-frame", default=None, help="image frame name (default: config's or Image)")
    parser.add_argument("--probe-frame", default="Probe", help="probe frame name (default Probe)")
    parser.add_argument("--reference-frame", default=None, help="reference frame (default: config's or Reference)")
    parser.add_argument("--force", action="store_true", help="overwrite an existing finished scan.h5")


def run(args: argparse.Namespace) -> int:
    config = read_plus_config(args.plus_config) if args.plus_config is not None else None
    recon = config.volume_reconstruction if config else None
    image_frame = args.image_frame or (recon.image_frame if recon else "Image")
    reference_frame = args.reference_frame or (recon.reference_frame if recon else "Reference")
    seq = read_sequence(args.sequence, image_frame=image_frame)
    out = sequence_to_scan(seq, args.out, config.transforms if config else {}, image_frame=image_frame,
                           probe_frame=args.probe_frame, reference_frame=reference_frame, overwrite=args.force)
    say(f"import-plus: {seq.n_frames} frames of {seq.images.shape[2]} x {seq.images.shape[1]} pixels -> {out}")
    return 0
